"""The take's 2D noise, measured from its own residuals, and the views judged in its units.

A fixed threshold in pixels suits one noise level only: 0.3 px drops half
the good views of a camera whose centres scatter by 0.2 px, and keeps a
partly hidden blob 0.2 px off on one whose centres scatter by 0.02. So
:func:`triangulate.reconstruct` triangulates once with the search's loose
tolerance, measures the noise from the residuals of the points seen by three
or more views (:func:`estimate_noise`), and then drops, worst first, the
views that are off by more than ``k`` of that noise
(:func:`drop_inconsistent_views`).

The residuals of a least-squares point seen in ``n`` views are smaller than
the noise: they sum to ``(2n - 3) sigma^2`` over the ``2n`` coordinates, so
each is scaled by ``sqrt(2n / (2n - 3))`` before the robust scale
(1.4826 times the median absolute value, which half the residuals may
exceed without moving it: partly hidden blobs do not inflate the estimate).

When the detections report ``sigma_px``, what is measured is the ratio of
the scatter to it (a detector's sigma may be optimistic); the views are then
weighted by the reported sigma and judged by the reported sigma times that
ratio.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from triangulate.linear import Triangulation, triangulate_full

__all__ = ["FALLBACK_SIGMA_PX", "MIN_RESIDUALS", "FirstPass", "NoiseEstimate", "drop_inconsistent_views",
           "estimate_noise", "first_pass", "inconsistent_pairs"]

log = logging.getLogger(__name__)

MIN_RESIDUALS = 40
"""Fewest residual coordinates of a camera for its own estimate (else the take's is used)."""

FALLBACK_SIGMA_PX = 0.1
"""The 2D noise assumed when a take has too few points of 3+ views to measure it, px."""

_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class NoiseEstimate:
    """The 2D noise :func:`triangulate.reconstruct` measured and used.

    Attributes
    ----------
    scale : (n_cams,) float64
        Measured scatter over the assumed sigma, per camera: with the
        detections' ``sigma_px`` the ratio of the measured scatter to it
        (1 = honest), without it the measured noise itself in px (the
        assumed sigma being 1 px).
    n_residuals : (n_cams,) int64
        Residual coordinates each camera's estimate rests on (0: the take's
        estimate was used for it).
    source : str
        ``"measured"`` (from the residuals), ``"fixed"`` (``sigma_px`` given:
        nothing measured), ``"given"`` (a scale measured before) or
        ``"fallback"`` (too few residuals in the take:
        the fallback sigma was used).
    """

    scale: np.ndarray
    n_residuals: np.ndarray
    source: str

    def sigma_px(self, relative: np.ndarray, cam: np.ndarray) -> np.ndarray:
        """The sigma of views of relative sigma ``relative`` in cameras ``cam`` (same shape), px."""
        return relative * self.scale[cam]


def _scaled_residuals(tri: Triangulation, relative: np.ndarray) -> np.ndarray:
    """(n_cams, N, 2) residuals over their relative sigma, dof-corrected; NaN but for views of 3+ views."""
    n = tri.n_views.astype(np.float64)
    good = tri.ok & (tri.n_views >= 3)
    dof = np.where(good, np.sqrt(2 * n / np.maximum(2 * n - 3, 1.0)), np.nan)
    use = tri.used & good[None, :]
    z = tri.residuals_px / relative[..., None] * dof[None, :, None]
    return np.where(use[..., None], z, np.nan)


def inconsistent_pairs(tri: Triangulation, sigma: np.ndarray, k: float, which: np.ndarray) -> np.ndarray:
    """Which two-view points' rays miss each other by more than ``k`` sigmas.

    A point of two views has one degree of freedom left: the sum of its four
    squared residuals over their variances is chi-square with one degree, so
    its square root is the size of one standard normal. A chance pair of
    stray blobs matched within the search's tolerance is far more often off
    by more than ``k`` of the measured noise than a marker.

    Parameters
    ----------
    tri : Triangulation
    sigma : (n_cams, N) float64, px
        The views' standard deviations per coordinate.
    k : float
        Threshold, in sigmas.
    which : (n,) int
        The points to judge (indices into ``tri``).

    Returns
    -------
    (n,) bool
        True for the two-view points of ``which`` beyond ``k``.
    """
    two = tri.n_views[which] == 2
    if not two.any():
        return two
    idx = which[two]
    r = tri.residuals_px[:, idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        chi2 = np.where(tri.used[:, idx], (r[..., 0] ** 2 + r[..., 1] ** 2) / sigma[:, idx] ** 2, 0.0)
    out = np.zeros(len(which), dtype=bool)
    out[np.flatnonzero(two)] = np.sqrt(np.nan_to_num(chi2, nan=0.0).sum(axis=0)) > k
    return out


def _row_medians(a: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Median of the finite values of each row of ``a`` (m, n), ``counts`` (m,) of them (>= 1) a row."""
    srt = np.sort(a, axis=1)  # NaN last
    rows = np.arange(len(a))
    return 0.5 * (srt[rows, (counts - 1) // 2] + srt[rows, counts // 2])


def estimate_noise(tri: Triangulation, relative: np.ndarray, fallback: float,
                   min_residuals: int = MIN_RESIDUALS) -> NoiseEstimate:
    """Measure each camera's 2D noise, relative to the views' assumed sigma, from a triangulation.

    Parameters
    ----------
    tri : Triangulation
        Points solved from the views (``used`` and ``residuals_px`` read).
    relative : (n_cams, N) float64
        Each view's assumed sigma: the detections' ``sigma_px``, or 1.
    fallback : float
        The scale used when the whole take has fewer than ``min_residuals``
        residual coordinates.
    min_residuals : int
        Fewest residual coordinates of a camera for an estimate of its own.

    Returns
    -------
    NoiseEstimate
    """
    z = _scaled_residuals(tri, relative)
    n_cams = z.shape[0]
    a = np.abs(z.reshape(n_cams, -1))
    counts = np.isfinite(a).sum(axis=1)
    total = int(counts.sum())
    if total < min_residuals:
        return NoiseEstimate(np.full(n_cams, float(fallback)), np.zeros(n_cams, np.int64), "fallback")
    v = np.sort(a[np.isfinite(a)])  # the median as np.median takes it, without its per-call cost
    take = _MAD_TO_SIGMA * float(0.5 * (v[(total - 1) // 2] + v[total // 2]))
    scale = np.full(n_cams, take)
    own = counts >= min_residuals
    if own.any():
        scale[own] = _MAD_TO_SIGMA * _row_medians(a[own], counts[own])
    scale = np.where(scale > 0, scale, take if take > 0 else fallback)
    return NoiseEstimate(scale, np.where(own, counts, 0).astype(np.int64), "measured")


def drop_inconsistent_views(rig, cams, tri: Triangulation, obs: np.ndarray, sigma: np.ndarray,
                            k: float, refine: bool) -> Triangulation:
    """Drop, the worst first, the views of points off by more than ``k`` of their sigma.

    Each view's residual is measured in its own sigma (its length over
    sigma, corrected for the degrees of freedom as in :func:`estimate_noise`);
    points with a view beyond ``k`` and more than two views lose their worst
    view and are solved again, round after round (a few calls, each over the
    points concerned only).

    Parameters
    ----------
    rig : Rig
    cams : RigArrays
    tri : Triangulation
        The points solved from ``obs``.
    obs : (n_cams, N, 2) float64, px
        The observations ``tri`` was solved from.
    sigma : (n_cams, N) float64, px
        Their standard deviations per coordinate.
    k : float
        Threshold, in sigmas.
    refine : bool
        Gauss-Newton refinement of the points solved again.

    Returns
    -------
    Triangulation
        Covariance not computed.
    """
    X, rms, n_views = tri.points.copy(), tri.rms_px.copy(), tri.n_views.copy()
    used, res, status = tri.used.copy(), tri.residuals_px.copy(), tri.status.copy()
    obs = np.where(used[..., None], obs, np.nan)
    for _ in range(len(cams.names) - 2):
        n = n_views.astype(np.float64)
        dof = np.sqrt(2 * n / np.maximum(2 * n - 3, 1.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(used, np.hypot(res[..., 0], res[..., 1]) / sigma * dof[None, :], 0.0)
        z = np.nan_to_num(z, nan=0.0)
        bad = np.flatnonzero((z.max(axis=0) > k) & (n_views > 2))
        if not len(bad):
            break
        obs[np.argmax(z[:, bad], axis=0), bad] = np.nan
        sub = triangulate_full(rig, obs[:, bad], refine=refine, sigma_px=sigma[:, bad], _cams=cams,
                               _covariance=False)
        X[bad], rms[bad], n_views[bad], status[bad] = sub.points, sub.rms_px, sub.n_views, sub.status
        used[:, bad], res[:, bad] = sub.used, sub.residuals_px
    return replace(tri, points=X, rms_px=rms, n_views=n_views, used=used, residuals_px=res, status=status)


@dataclass(frozen=True, eq=False)
class FirstPass:
    """The first triangulation of :func:`triangulate.reconstruct` and the noise it measured.

    Attributes
    ----------
    tri : Triangulation
        Points solved robustly with the search's tolerance.
    sigma : (n_cams, N) float64, px
        Each view's standard deviation per coordinate, in the measured noise.
    estimate : NoiseEstimate
    """

    tri: Triangulation
    sigma: np.ndarray
    estimate: NoiseEstimate


def first_pass(rig, cams, obs: np.ndarray, normalized: np.ndarray, reported: np.ndarray | None,
               *, threshold_px: float, sigma_px: float, measure: bool, refine: bool,
               scale: tuple[float, ...] | np.ndarray | None = None) -> FirstPass:
    """Triangulate once with a loose threshold and measure the views' noise from the residuals.

    Parameters
    ----------
    rig : Rig
    cams : RigArrays
    obs, normalized : (n_cams, N, 2) float64
        The observations, px, and their undistorted normalised coordinates.
    reported : (n_cams, N) float64 px, or None
        The detections' own sigma (floor included) of each view, or None when
        the detections report none.
    threshold_px : float
        The robust threshold of this first triangulation, px.
    sigma_px : float
        A fixed noise for detections without a sigma, px; 0: measure it.
    measure : bool
        Measure the reported sigma's scale (with ``reported``), or the noise
        (without, when ``sigma_px`` is 0).
    refine : bool
        Gauss-Newton refinement.
    scale : (n_cams,) float, optional
        The noise scale of each camera measured before (on a sample of the
        take, so that every chunk of a take is judged alike): used instead of
        measuring it here (``source`` ``"given"``).

    Returns
    -------
    FirstPass
    """
    n_cams = obs.shape[0]
    if reported is not None:
        relative = reported
    elif sigma_px > 0:
        relative = np.full(obs.shape[:2], float(sigma_px))
    else:
        relative = np.ones(obs.shape[:2])
    tri = triangulate_full(rig, obs, refine=refine, robust=True, threshold_px=threshold_px,
                           sigma_px=relative, _cams=cams, _normalized=normalized, _covariance=False)
    if scale is not None:
        scale = np.asarray(scale, dtype=np.float64)
        if scale.shape != (n_cams,):
            raise ValueError(f"scale must have one value per camera ({n_cams}), got {scale.shape}")
        est = NoiseEstimate(scale, np.zeros(n_cams, np.int64), "given")
    else:
        fixed = reported is None and sigma_px > 0  # ``relative`` is the noise itself
        # the scale of ``relative`` when nothing is measured: 1, or the fallback noise for ones
        unit = FALLBACK_SIGMA_PX if reported is None and not fixed else 1.0
        if fixed or not measure:
            est = NoiseEstimate(np.full(n_cams, unit), np.zeros(n_cams, np.int64), "fixed")
        else:
            est = estimate_noise(tri, relative, fallback=unit)
    sigma = relative * est.scale[:, None]
    if est.source == "measured" and log.isEnabledFor(logging.INFO):
        unit = " x the reported sigma" if reported is not None else " px"
        log.info("reconstruct: 2D noise measured from %d residual coordinates: %s%s",
                 int(est.n_residuals.sum()), ", ".join(f"{s:.3g}" for s in est.scale), unit)
    lo, hi = float(est.scale.min()), float(est.scale.max())
    if hi > 1.5 * lo:  # cameras differ: weigh them again
        tri = triangulate_full(rig, obs, refine=refine, robust=True, threshold_px=threshold_px,
                               sigma_px=sigma, _cams=cams, _normalized=normalized, _covariance=False)
    return FirstPass(tri, sigma, est)
