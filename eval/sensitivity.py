"""How the cross-ratio's spread follows the spread of the marker positions: Monte-Carlo and spacing.

The study translated a cross-ratio standard deviation into pixels of marker
position by simulation: normal noise on the four image positions of the bar,
the standard deviation of the resulting cross-ratios, roughly linear below
1 px. :func:`cr_std_curve` does that for the bar as the study camera images it
(:func:`bar_image_points`), at any distance; :func:`position_std_px` inverts
the curve; :func:`mm_per_px` turns pixels into millimetres at the bar.

The noise is isotropic: each image coordinate of each marker gets an
independent ``N(0, sigma^2)``, so ``sigma`` is the per-coordinate standard
deviation (px).

:func:`spacing_study` checks the study's claim that equal spacing is the
arrangement least sensitive to position errors, by the first-order
(linearised) spread of the cross-ratio of markers at ``0, a, b, 1`` with
independent errors along the bar, over a grid of ``a < b``, in three measures
(absolute, relative to CR, relative to ``CR - 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.camera import Camera
from mocap.errors import MocapError

__all__ = ["SensitivityCurve", "SensitivityInputError", "SpacingStudy", "bar_image_points",
           "cr_gradient_1d", "cr_std_curve", "mm_per_px", "position_std_px", "spacing_study"]


class SensitivityInputError(MocapError):
    """An input to the sensitivity study is invalid (the message names it)."""


@dataclass(frozen=True, eq=False)
class SensitivityCurve:
    """Monte-Carlo standard deviation of the cross-ratio against position noise.

    Attributes
    ----------
    sigma_px : (k,) float64
        Per-coordinate standard deviation of the image positions, px, increasing.
    cr_std : (k,) float64
        Standard deviation of the cross-ratio at each ``sigma_px``.
    slope : float
        Least-squares slope through the origin of ``cr_std`` on ``sigma_px``
        over ``sigma_px <= 1`` (CR per px): the linear translation factor.
    n_poses, n_trials : int
        Bar poses and noise draws per pose and per ``sigma``.
    span_px : float
        Mean image length of the bar over the poses, px.
    """

    sigma_px: np.ndarray
    cr_std: np.ndarray
    slope: float
    n_poses: int
    n_trials: int
    span_px: float


def _cross_ratio(p: np.ndarray) -> np.ndarray:
    from detect.pattern import cross_ratio

    return cross_ratio(p)


def bar_image_points(camera: Camera, distance_m: float, n_poses: int = 200, seed: int = 0,
                     offsets_m=(0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0),
                     min_angle_to_axis_deg: float = 40.0) -> np.ndarray:
    """Noise-free image positions of the bar at random orientations, as in the study scene.

    The bar's centre is on the camera's optical axis ``distance_m`` in front of
    it; its direction is uniform on the sphere among those at least
    ``min_angle_to_axis_deg`` from the line of sight (as
    :func:`datasets.scenes.study_scene` turns it).

    Parameters
    ----------
    camera : Camera
    distance_m : float
        Distance of the bar's centre from the camera, m.
    n_poses : int
    seed : int
    offsets_m : (4,) float
        Marker offsets along the bar, m.
    min_angle_to_axis_deg : float

    Returns
    -------
    (n_poses, 4, 2) float64
        Projected marker centres, px, in bar order.
    """
    if not (np.isfinite(distance_m) and distance_m > 0):
        raise SensitivityInputError(f"distance_m must be positive, got {distance_m}")
    if int(n_poses) != n_poses or n_poses < 1:
        raise SensitivityInputError(f"n_poses must be a positive integer, got {n_poses}")
    off = np.asarray(offsets_m, dtype=np.float64)
    if off.shape != (4,) or np.any(np.diff(off) <= 0):
        raise SensitivityInputError(f"offsets_m must be 4 increasing values, got {offsets_m!r}")
    rng = np.random.default_rng(seed)
    axis_cam = np.array([0.0, 0.0, 1.0])
    cos_max = np.cos(np.radians(min_angle_to_axis_deg))
    dirs = np.zeros((0, 3))
    while len(dirs) < n_poses:  # rejection sampling, in the camera frame
        u = rng.standard_normal((2 * n_poses, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        dirs = np.vstack([dirs, u[np.abs(u @ axis_cam) <= cos_max]])
    dirs = dirs[:n_poses]
    centre_cam = distance_m * axis_cam
    pts_cam = centre_cam + (off - 0.5 * (off[0] + off[-1]))[None, :, None] * dirs[:, None, :]
    pts_world = (pts_cam.reshape(-1, 3) - camera.t) @ camera.R  # X_w = R^T (X_c - t)
    return camera.project(pts_world).reshape(n_poses, 4, 2)


def cr_std_curve(points_px: np.ndarray, sigma_px, n_trials: int = 50, seed: int = 0,
                 fit_max_px: float = 1.0) -> SensitivityCurve:
    """Standard deviation of the cross-ratio when the image positions get normal noise.

    Parameters
    ----------
    points_px : (n_poses, 4, 2) float
        True image positions of the bar's markers, px, in bar order.
    sigma_px : (k,) float
        Per-coordinate noise standard deviations to try, px, non-negative.
    n_trials : int
        Noise draws per pose and per sigma.
    seed : int
        Seed of the noise (the same for every sigma: the curve is smooth).
    fit_max_px : float
        The slope is fitted over ``sigma_px <= fit_max_px``.

    Returns
    -------
    SensitivityCurve
        ``cr_std`` is the standard deviation over all poses and draws about
        the true cross-ratio of each pose (RMS of ``CR - CR_true``).
    """
    p = np.asarray(points_px, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 2) or not np.all(np.isfinite(p)):
        raise SensitivityInputError(f"points_px must be finite (n_poses, 4, 2), got shape {p.shape}")
    s = np.asarray(sigma_px, dtype=np.float64).ravel()
    if s.size == 0 or np.any(~np.isfinite(s)) or np.any(s < 0):
        raise SensitivityInputError("sigma_px must be non-negative finite values")
    if int(n_trials) != n_trials or n_trials < 2:
        raise SensitivityInputError(f"n_trials must be an integer of at least 2, got {n_trials}")
    s = np.sort(s)
    rng = np.random.default_rng(seed)
    unit = rng.standard_normal((int(n_trials),) + p.shape)  # (T, P, 4, 2)
    truth = _cross_ratio(p)                                  # (P,)
    noisy = p[None, None] + s[:, None, None, None, None] * unit[None]  # (k, T, P, 4, 2)
    err = _cross_ratio(noisy) - truth[None, None, :]
    std = np.sqrt(np.nanmean(err.reshape(len(s), -1) ** 2, axis=1))
    fit = (s <= fit_max_px) & (s > 0)
    slope = float((s[fit] @ std[fit]) / (s[fit] @ s[fit])) if fit.any() else float("nan")
    span = float(np.linalg.norm(p[:, -1] - p[:, 0], axis=1).mean())
    return SensitivityCurve(sigma_px=s, cr_std=std, slope=slope, n_poses=len(p),
                            n_trials=int(n_trials), span_px=span)


def position_std_px(cr_std, curve: SensitivityCurve) -> np.ndarray:
    """Per-coordinate position std (px) that gives a cross-ratio std, by the Monte-Carlo curve.

    Parameters
    ----------
    cr_std : float or (k,) float
        Observed standard deviations of the cross-ratio.
    curve : SensitivityCurve

    Returns
    -------
    float or (k,) float64
        Interpolated on the curve (which increases with sigma); beyond its
        last point, extrapolated with the slope (NaN for NaN input).
    """
    c = np.asarray(cr_std, dtype=np.float64)
    x = np.interp(c, curve.cr_std, curve.sigma_px)
    beyond = c > curve.cr_std[-1]
    x = np.where(beyond, curve.sigma_px[-1] + (c - curve.cr_std[-1]) / curve.slope, x)
    x = np.where(np.isfinite(c), x, np.nan)
    return float(x) if x.ndim == 0 else x


def mm_per_px(camera: Camera, distance_m: float) -> float:
    """Millimetres in the plane facing the camera at ``distance_m`` that image onto one pixel.

    ``1000 * distance_m / f`` with ``f`` the mean focal length in px.
    """
    if not (np.isfinite(distance_m) and distance_m > 0):
        raise SensitivityInputError(f"distance_m must be positive, got {distance_m}")
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    return float(1000.0 * distance_m / f)


# ---------------------------------------------------------------------- spacing
def cr_gradient_1d(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cross-ratio of four points on a line and its gradient, analytically.

    Parameters
    ----------
    positions : (..., 4) float
        Positions along the line, increasing (bar order), any length unit.

    Returns
    -------
    cr : (...) float64
        ``(x3 - x1)(x4 - x2) / ((x4 - x1)(x3 - x2))``.
    grad : (..., 4) float64
        ``d CR / d x_i`` (per unit of the positions).
    """
    x = np.asarray(positions, dtype=np.float64)
    if x.shape[-1:] != (4,):
        raise SensitivityInputError(f"positions must be (..., 4), got shape {x.shape}")
    x1, x2, x3, x4 = np.moveaxis(x, -1, 0)
    a, b, c, d = x3 - x1, x4 - x2, x4 - x1, x3 - x2
    cr = a * b / (c * d)
    # d log CR / d x_i from log CR = log a + log b - log c - log d
    g1 = -1 / a + 1 / c
    g2 = -1 / b + 1 / d
    g3 = 1 / a - 1 / d
    g4 = 1 / b - 1 / c
    return cr, cr[..., None] * np.stack([g1, g2, g3, g4], axis=-1)


@dataclass(frozen=True, eq=False)
class SpacingStudy:
    """First-order spread of the cross-ratio for markers at ``0, a, b, 1`` of the bar.

    Attributes
    ----------
    a, b : (g,) float64
        Inner marker positions (fractions of the bar), ``a < b``, each gap at
        least ``min_gap``.
    cr : (g,) float64
        Cross-ratio of each arrangement.
    abs_std, rel_std, rel_excess_std : (g,) float64
        Standard deviation of CR per unit position error (in bar lengths):
        ``|grad CR|``, ``|grad CR| / CR`` and ``|grad CR| / (CR - 1)`` (the
        last is scale-free in the arrangement: CR tends to 1, the degenerate
        value, as the inner markers approach the ends).
    best : dict of str to (float, float, float)
        For each measure, the ``(a, b, value)`` minimising it.
    equal : dict of str to float
        Each measure at equal spacing (1/3, 2/3).
    min_gap : float
    """

    a: np.ndarray
    b: np.ndarray
    cr: np.ndarray
    abs_std: np.ndarray
    rel_std: np.ndarray
    rel_excess_std: np.ndarray
    best: dict
    equal: dict
    min_gap: float


_MEASURES = ("abs_std", "rel_std", "rel_excess_std")


def _measures(a, b):
    x = np.stack([np.zeros_like(a), a, b, np.ones_like(a)], axis=-1)
    cr, g = cr_gradient_1d(x)
    n = np.linalg.norm(g, axis=-1)
    return cr, {"abs_std": n, "rel_std": n / cr, "rel_excess_std": n / (cr - 1)}


def spacing_study(step: float = 0.005, min_gap: float = 0.05) -> SpacingStudy:
    """Search the inner markers' positions for the least sensitive arrangement.

    Parameters
    ----------
    step : float
        Grid step of ``a`` and ``b``, fractions of the bar.
    min_gap : float
        Smallest gap between neighbouring markers, fractions of the bar (the
        markers must stay apart in the image).

    Returns
    -------
    SpacingStudy
    """
    if not (0 < step <= 0.1):
        raise SensitivityInputError(f"step must be in (0, 0.1], got {step}")
    if not (0 < min_gap < 1 / 3):
        raise SensitivityInputError(f"min_gap must be in (0, 1/3), got {min_gap}")
    g = np.arange(step, 1.0, step)
    A, B = np.meshgrid(g, g, indexing="ij")
    ok = (A >= min_gap - 1e-12) & (B - A >= min_gap - 1e-12) & (1 - B >= min_gap - 1e-12)
    a, b = A[ok], B[ok]
    cr, m = _measures(a, b)
    best = {}
    for k in _MEASURES:
        i = int(np.argmin(m[k]))
        best[k] = (float(a[i]), float(b[i]), float(m[k][i]))
    _, eq = _measures(np.array([1 / 3]), np.array([2 / 3]))
    return SpacingStudy(a=a, b=b, cr=cr, abs_std=m["abs_std"], rel_std=m["rel_std"],
                        rel_excess_std=m["rel_excess_std"], best=best,
                        equal={k: float(v[0]) for k, v in eq.items()}, min_gap=float(min_gap))
