"""Robust circle fits to the level crossings of the blobs: the ``circle_ransac`` estimator.

A marker seen head-on images as a circle (off-axis, as an ellipse within a
few parts in a thousand of one at the suite's fields of view); a circle has
three parameters instead of five, so it needs fewer rim points and tolerates
the loss of part of the rim. The rim points are the level crossings of
:func:`detect.ellipse.rim_points`.

- :func:`fit_circles`: batched least squares: the algebraic fit of Kasa
  (linear, in centred and scaled coordinates) then Gauss-Newton steps on the
  geometric distance ``|p - c| - r``, with optional point weights and an
  optional soft prior on the radius; the covariance of ``(x, y, r)`` from
  the last Jacobian;
- :func:`ransac_circles`: RANSAC over random triples of each blob's points,
  all blobs at once (points padded to ``(n, max_points)``), scored by the
  truncated squared residual (MSAC), then least squares on the inliers;
- the ``circle_ransac`` estimator.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from detect.centres import Centres, register
from detect.ellipse import _check_points, _fit_ellipses, centred_points, rim_sigma, segment_sums
from detect.errors import DetectionInputError
from detect.pixel_noise import pixel_noise_of
from detect.regions import MAX_FIT_AREA_PX, Blobs
from detect.rim import MAX_RADIUS_SPREAD, RIM_RATIO, check_level, rim_points

__all__ = ["MODEL_GATE_SIGMA", "CircleFit", "circle_ransac", "fit_circles", "in_box", "nan_reasons",
           "ransac_circles"]

log = logging.getLogger(__name__)

MODEL_GATE_SIGMA = 4.0
"""``circle_ransac`` adds the circle-ellipse difference to ``sigma`` beyond this many sigma."""


@dataclass(frozen=True, eq=False)
class CircleFit:
    """Circles fitted to ``n`` groups of points.

    Attributes
    ----------
    x, y : (n,) float64
        Centre, px; NaN where the fit failed.
    radius : (n,) float64
        Radius, px.
    rms_px : (n,) float64
        Weighted RMS geometric residual ``|p - c| - r`` of the points, px.
    cov : (n, 3, 3) float64
        Covariance of ``(x, y, radius)``, px^2: ``s^2 (J'WJ)^-1`` with
        ``s^2 = sum w d^2 / (n_points - 3)``.
    n_points : (n,) float64
        Sum of the weights of each group's points (their number when unweighted).
    ok : (n,) bool
        The fit succeeded.
    """

    x: np.ndarray
    y: np.ndarray
    radius: np.ndarray
    rms_px: np.ndarray
    cov: np.ndarray
    n_points: np.ndarray
    ok: np.ndarray

    @property
    def sigma(self) -> np.ndarray:
        """(n,) float64: 1-sigma uncertainty of each centre coordinate, px (from :attr:`cov`)."""
        with np.errstate(invalid="ignore"):
            return np.sqrt(0.5 * (self.cov[:, 0, 0] + self.cov[:, 1, 1]))


def _solve3(A: np.ndarray, b: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Batched solve of (n, 3, 3) systems, the ``good`` ones only (others give NaN)."""
    eye = np.broadcast_to(np.eye(3), A.shape)
    good = good & np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)
    A = np.where(good[:, None, None], A, eye)
    b = np.where(good[:, None], b, 0.0)
    det = np.linalg.det(A)
    good &= np.abs(det) > 1e-13 * np.abs(A).max(axis=(1, 2)) ** 3
    A = np.where(good[:, None, None], A, eye)
    out = np.linalg.solve(A, b[..., None])[..., 0]
    out[~good] = np.nan
    return out


def _sym3(s: np.ndarray) -> np.ndarray:
    """(n, 6) sums of (xx, xy, xz, yy, yz, zz) -> (n, 3, 3) symmetric matrices."""
    i = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
    return s[:, i]


def fit_circles(x: np.ndarray, y: np.ndarray, group: np.ndarray, n_groups: int,
                weights: np.ndarray | None = None, radius_prior: np.ndarray | float | None = None,
                prior_weight: np.ndarray | float = 0.0, iterations: int = 4,
                min_points: int = 3) -> CircleFit:
    """Least-squares circles fitted to many groups of points at once.

    Minimises ``sum_i w_i (|p_i - c| - r)^2 + lambda (r - r0)^2`` per group:
    Kasa's algebraic fit as the start (exact for points on a circle), then
    ``iterations`` Gauss-Newton steps on the geometric distance. The normal
    equations of every group are segment sums over the points, solved
    batched as (n, 3, 3) systems.

    Parameters
    ----------
    x, y : (m,) float
        Points, px.
    group : (m,) int
        Group of each point, ``0 .. n_groups - 1``.
    n_groups : int
    weights : (m,) float, optional
        Non-negative point weights (0 leaves a point out), default 1.
    radius_prior : float or (n,) float, optional
        Prior radius ``r0``, px; NaN for groups without one.
    prior_weight : float or (n,) float
        ``lambda``: the prior counts as much as that many points lying
        ``|r - r0|`` off the circle.
    iterations : int
        Gauss-Newton steps.
    min_points : int
        Groups whose weights sum to less (at least 3) fail.

    Returns
    -------
    CircleFit
        NaN for failed groups: too few points, a singular system, or a
        radius above :data:`detect.ellipse.MAX_RADIUS_SPREAD` times the RMS
        distance of the points from their mean (a short arc or noise).

    Raises
    ------
    DetectionInputError
        For mismatched shapes, groups out of range, or negative weights.

    Examples
    --------
    >>> t = np.linspace(0, 2, 7)
    >>> f = fit_circles(1 + 3 * np.cos(t), 2 + 3 * np.sin(t), np.zeros(7, int), 1)
    >>> np.round([f.x[0], f.y[0], f.radius[0]], 9).tolist()
    [1.0, 2.0, 3.0]
    """
    x, y, group, n = _check_points(x, y, group, n_groups)
    w = np.ones_like(x) if weights is None else np.asarray(weights, np.float64)
    if w.shape != x.shape or not (w >= 0).all():
        raise DetectionInputError(f"weights must be non-negative with shape {x.shape}")
    r0 = np.broadcast_to(np.nan if radius_prior is None else np.asarray(radius_prior, np.float64),
                         (n,))
    lam = np.broadcast_to(np.asarray(prior_weight, np.float64), (n,))
    lam = np.where(np.isfinite(r0) & (lam > 0), lam, 0.0)
    r0 = np.where(lam > 0, r0, 0.0)
    sw = np.bincount(group, w, n)
    good = sw >= max(float(min_points), 3.0)
    u, v, _, mx, my, s = centred_points(x, y, group, n)
    g = group
    # Kasa: u^2 + v^2 + D u + E v + F = 0 in least squares (weighted).
    z = u * u + v * v
    cols = np.stack([u * u, u * v, u, v * v, v, np.ones_like(u), z * u, z * v, z], axis=1)
    S = segment_sums(g, cols * w[:, None], n)
    sol = _solve3(_sym3(S[:, :6]), -S[:, 6:], good)
    a = -sol[:, 0] / 2
    b = -sol[:, 1] / 2
    with np.errstate(invalid="ignore"):
        r = np.sqrt(a * a + b * b - sol[:, 2])
    good &= np.isfinite(r)
    # Geometric refinement in px, centred on the group means.
    uc = u * s[g]
    vc = v * s[g]
    a, b, r = a * s, b * s, r * s
    for it in range(iterations + 1):
        du = uc - a[g]
        dv = vc - b[g]
        rho = np.hypot(du, dv)
        rho_safe = np.where(rho > 0, rho, 1.0)
        ju = -du / rho_safe
        jv = -dv / rho_safe
        d = rho - r[g]
        cols = np.stack([ju * ju, ju * jv, -ju, jv * jv, -jv, np.ones_like(ju),
                         ju * d, jv * d, -d, d * d], axis=1)
        S = segment_sums(g, cols * w[:, None], n)
        JtJ = _sym3(S[:, :6])
        JtJ[:, 2, 2] += lam
        Jtd = S[:, 6:9].copy()
        Jtd[:, 2] += lam * (r - r0)
        if it == iterations:
            break
        step = _solve3(JtJ, -Jtd, good)
        good &= np.isfinite(step).all(axis=1)
        step = np.where(good[:, None], step, 0.0)
        a, b, r = a + step[:, 0], b + step[:, 1], r + step[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        ssr = S[:, 9]
        rms = np.sqrt(ssr / sw)
        s2 = ssr / np.maximum(sw - 3, 1)
        eye = np.broadcast_to(np.eye(3), JtJ.shape)
        inv = np.linalg.inv(np.where(good[:, None, None], JtJ, eye))
    cov = s2[:, None, None] * inv
    good &= (r > 0) & np.isfinite(a) & np.isfinite(b) & (r <= MAX_RADIUS_SPREAD * s)
    nan = np.where(good, 0.0, np.nan)
    cov = cov + nan[:, None, None]
    return CircleFit(x=mx + a + nan, y=my + b + nan, radius=r + nan, rms_px=rms + nan, cov=cov,
                     n_points=sw, ok=good)


def _pad(values: np.ndarray, group: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(m,) values sorted by group -> (n, max count) array, NaN-padded."""
    n = len(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(len(group)) - starts[group]
    out = np.full((n, max(int(counts.max(initial=0)), 1)), np.nan)
    out[group, pos] = values
    return out


def ransac_circles(x: np.ndarray, y: np.ndarray, group: np.ndarray, n_groups: int,
                   rng: np.random.Generator, n_trials: int = 64, threshold_px: float = 0.3,
                   expected_radius_px: np.ndarray | float | None = None,
                   radius_tolerance: float = 0.35, min_points: int = 6,
                   ) -> tuple[CircleFit, np.ndarray]:
    """RANSAC circle fits to many groups of points at once, then least squares on the inliers.

    For every group, ``n_trials`` random triples of its points (the same
    draws for every call with the same generator state) each give the circle
    through them; circles with a radius larger than the group's extent, or
    off ``expected_radius_px`` by more than ``radius_tolerance`` of it, are
    rejected. The circle with the lowest truncated squared residual
    ``sum min(d^2, threshold^2)`` wins; its inliers (``|d| < threshold``) are
    fitted by :func:`fit_circles`, the inliers recomputed from that circle
    and fitted once more. The group fails if fewer than ``min_points``
    inliers remain or the final circle is off the expected radius.

    Parameters
    ----------
    x, y : (m,) float
        Points, px, sorted by group.
    group : (m,) int
        Non-decreasing group of each point.
    n_groups : int
    rng : numpy.random.Generator
    n_trials : int
        Triples per group.
    threshold_px : float
        Inlier distance, px.
    expected_radius_px : float or (n,) float, optional
        Expected circle radius, px (NaN: none for that group).
    radius_tolerance : float
        Allowed relative deviation from ``expected_radius_px``.
    min_points : int
        Groups with fewer points, or fewer inliers, fail.

    Returns
    -------
    fit : CircleFit
    inlier : (m,) bool

    Raises
    ------
    DetectionInputError
        For bad shapes, unsorted groups or non-positive ``threshold_px`` / ``n_trials``.
    """
    x, y, group, n = _check_points(x, y, group, n_groups)
    if len(group) and (np.diff(group) < 0).any():
        raise DetectionInputError("group must be sorted (non-decreasing) for ransac_circles")
    if not threshold_px > 0:
        raise DetectionInputError(f"threshold_px must be positive, got {threshold_px}")
    if int(n_trials) < 1:
        raise DetectionInputError(f"n_trials must be at least 1, got {n_trials}")
    cnt = np.bincount(group, minlength=n)
    # Work relative to each group's mean: the result then shifts exactly with the points.
    mx = np.bincount(group, x, n) / np.maximum(cnt, 1)
    my = np.bincount(group, y, n) / np.maximum(cnt, 1)
    X = _pad(x - mx[group], group, cnt)
    Y = _pad(y - my[group], group, cnt)
    valid = np.isfinite(X)
    X0, Y0 = np.where(valid, X, 0.0), np.where(valid, Y, 0.0)
    ext = np.maximum(np.where(valid, X, -np.inf).max(axis=1) - np.where(valid, X, np.inf).min(axis=1),
                     np.where(valid, Y, -np.inf).max(axis=1) - np.where(valid, Y, np.inf).min(axis=1))
    pick = np.floor(rng.random((n, int(n_trials), 3)) * cnt[:, None, None]).astype(np.int64)
    pick = np.minimum(pick, np.maximum(cnt[:, None, None] - 1, 0))
    rows = np.arange(n)[:, None, None]
    px, py = X0[rows, pick], Y0[rows, pick]  # (n, T, 3)
    bx, by = px[..., 1] - px[..., 0], py[..., 1] - py[..., 0]
    cx, cy = px[..., 2] - px[..., 0], py[..., 2] - py[..., 0]
    den = 2 * (bx * cy - by * cx)
    b2, c2 = bx * bx + by * by, cx * cx + cy * cy
    ok = np.abs(den) > 1e-9  # not collinear (nor a repeated point)
    den = np.where(ok, den, 1.0)
    ux = (cy * b2 - by * c2) / den
    uy = (bx * c2 - cx * b2) / den
    ccx, ccy = px[..., 0] + ux, py[..., 0] + uy
    rad = np.hypot(ux, uy)
    ok &= rad <= ext[:, None]
    r_exp = np.broadcast_to(np.nan if expected_radius_px is None
                            else np.asarray(expected_radius_px, np.float64), (n,))
    has_exp = np.isfinite(r_exp)
    if has_exp.any():
        off = np.abs(rad - r_exp[:, None]) <= radius_tolerance * r_exp[:, None]
        ok &= np.where(has_exp[:, None], off, True)
    d = np.hypot(X0[:, None, :] - ccx[..., None], Y0[:, None, :] - ccy[..., None]) - rad[..., None]
    thr2 = threshold_px * threshold_px
    cost = np.where(valid[:, None, :], np.minimum(d * d, thr2), 0.0).sum(axis=2)
    cost = np.where(ok, cost, np.inf)
    best = np.argmin(cost, axis=1)
    found = np.isfinite(cost[np.arange(n), best]) & (cnt >= min_points)
    bi = np.arange(n)
    inl = (np.abs(d[bi, best]) < threshold_px) & valid  # (n, max)
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    pos = np.arange(len(group)) - starts[group]
    gx, gy = x - mx[group], y - my[group]
    for _ in range(2):
        wt = (inl[group, pos] & found[group]).astype(np.float64)
        fit = fit_circles(gx, gy, group, n, weights=wt, iterations=3, min_points=max(min_points, 3))
        dd = np.hypot(gx - fit.x[group], gy - fit.y[group]) - fit.radius[group]
        new = np.zeros_like(inl)
        new[group, pos] = np.abs(dd) < threshold_px
        inl = new
    ok = fit.ok & found & (fit.n_points >= min_points) & (fit.radius <= ext)
    with np.errstate(invalid="ignore"):  # the final circle must be plausible too
        ok &= ~has_exp | (np.abs(fit.radius - r_exp) <= radius_tolerance * r_exp)
    inlier = inl[group, pos] & ok[group]
    nan = np.where(ok, 0.0, np.nan)
    shift = CircleFit(x=fit.x + mx + nan, y=fit.y + my + nan, radius=fit.radius + nan,
                      rms_px=fit.rms_px + nan, cov=fit.cov + nan[:, None, None],
                      n_points=fit.n_points, ok=ok)
    return shift, inlier


@register("circle_ransac")
def circle_ransac(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
                  threshold_px: float = 0.3, n_trials: int = 64, seed: int = 0,
                  expected_radius_px: np.ndarray | float | None = None,
                  radius_tolerance: float = 0.35, rim_ratio: float = RIM_RATIO,
                  min_points: int = 6, **_) -> Centres:
    """Centre of a robust circle fit to the blob's level crossings.

    Parameters
    ----------
    blobs : Blobs
    level, relative_to
        The level crossed, as for the ``ellipse`` estimator.
    threshold_px : float
        RANSAC inlier distance, px.
    n_trials : int
        Random triples per blob.
    seed : int
        Seed of the ``numpy.random.Generator`` drawing the triples (same
        image, same result).
    expected_radius_px : float or (n,) float, optional
        Expected radius of each marker's image (silhouette), px (NaN:
        unknown); RANSAC circles whose radius is off ``rim_ratio *
        expected_radius_px`` by more than ``radius_tolerance`` of it are
        rejected.
    radius_tolerance : float
        Relative tolerance on the radius.
    rim_ratio : float
        Radius of the level crossings over the image radius
        (:data:`detect.ellipse.RIM_RATIO`).
    min_points : int
        Blobs with fewer crossings or inliers get NaN.

    Returns
    -------
    Centres
        ``sigma``: the image's pixel noise (:mod:`detect.pixel_noise`)
        propagated through the inlier crossings
        (:func:`detect.ellipse.rim_sigma`), and the difference between the
        circle's centre and that of an ellipse through the same crossings
        when it exceeds :data:`MODEL_GATE_SIGMA` of it (a rim that is no
        circle: motion blur, an oblique view). NaN
        where no circle is found, or where its centre lies more than 1 px
        outside the blob's bounding box (a circle fitted to junk; the
        centre of a marker hidden by more than half can lie outside too).
        A blob with fewer than ``min_points`` rim points (a 1-pixel blob, a
        saturated region that fills its window or the image, with no
        brightness falling through the level) gets NaN, never an error; the
        reasons are counted in one log message (``logging.INFO``, see
        :func:`nan_reasons`).

    Raises
    ------
    DetectionInputError
        For bad options (``level``, ``threshold_px``, ``n_trials``, the shape
        of ``expected_radius_px``).
    """
    check_level(level, relative_to)
    if not threshold_px > 0:
        raise DetectionInputError(f"threshold_px must be positive, got {threshold_px}")
    if blobs.n == 0:
        return Centres.empty()
    if not rim_ratio > 0:
        raise DetectionInputError(f"rim_ratio must be positive, got {rim_ratio}")
    r_exp = _expected(expected_radius_px, blobs.n)
    r_exp = None if r_exp is None else rim_ratio * r_exp
    rim = rim_points(blobs, level, relative_to)
    small = blobs.area[rim.blob] <= MAX_FIT_AREA_PX  # huge regions are not markers: NaN
    rim_x, rim_y, rim_b = rim.x[small], rim.y[small], rim.blob[small]
    fit, inlier = ransac_circles(rim_x, rim_y, rim_b, blobs.n, np.random.default_rng(seed),
                                 n_trials, threshold_px, r_exp, radius_tolerance, min_points)
    inside = in_box(fit.x, fit.y, blobs.bbox, 1.0)
    used = rim.select(small).select(inlier)
    sig = rim_sigma(used, fit.x, fit.y, pixel_noise_of(blobs))
    # A rim that is no circle (a moving marker's, an oblique one's) draws the circle's centre
    # off: its difference from the ellipse through the same points, when significant.
    ell = _fit_ellipses(used.x, used.y, used.blob, blobs.n, 6)
    with np.errstate(invalid="ignore"):
        d2 = 0.5 * ((fit.x - ell.x) ** 2 + (fit.y - ell.y) ** 2)
        sig = np.sqrt(sig**2 + np.where(d2 > MODEL_GATE_SIGMA**2 * sig**2, d2 - sig**2, 0.0))
    x, y, sigma = (np.where(inside, a, np.nan) for a in (fit.x, fit.y, sig))
    if np.isnan(x).any():
        counts = np.bincount(rim_b, minlength=blobs.n)
        log.info("circle_ransac: %s", nan_reasons(blobs.area > MAX_FIT_AREA_PX, counts < min_points,
                                                  ~fit.ok, ~inside & fit.ok))
    return Centres.simple(x, y, sigma)


def nan_reasons(huge: np.ndarray, few_points: np.ndarray, no_fit: np.ndarray,
                outside: np.ndarray) -> str:
    """Why blobs got no centre, counted: each argument is (n,) bool, the first reason that applies wins.

    >>> no, yes = np.array([False, False]), np.array([True, True])
    >>> nan_reasons(no, np.array([True, False]), yes, no).split(": ")[1].split(", ")
    ['1 with too few rim points (no brightness falling through the level)', '1 with no circle found']
    """
    left = np.ones(len(huge), bool)
    parts = []
    for flag, why in ((huge, f"larger than {MAX_FIT_AREA_PX} px (not a marker)"),
                      (few_points, "with too few rim points (no brightness falling through the level)"),
                      (no_fit, "with no circle found"),
                      (outside, "whose circle's centre lies outside the blob")):
        hit = left & flag
        if hit.any():
            parts.append(f"{int(hit.sum())} {why}")
        left &= ~hit
    n = len(huge) - int(left.sum())
    return f"NaN for {n} blob(s): " + ", ".join(parts)


def in_box(x: np.ndarray, y: np.ndarray, bbox: np.ndarray, margin: np.ndarray | float) -> np.ndarray:
    """(n,) bool: ``(x, y)`` inside the boxes ``(n, 4)`` = ``(x0, y0, x1, y1)`` grown by ``margin`` px."""
    with np.errstate(invalid="ignore"):
        return ((x >= bbox[:, 0] - margin) & (x <= bbox[:, 2] + margin)
                & (y >= bbox[:, 1] - margin) & (y <= bbox[:, 3] + margin))


def _expected(expected_radius_px, n: int) -> np.ndarray | None:
    """Validate ``expected_radius_px``: None, a scalar or (n,) -> None or (n,) float64."""
    if expected_radius_px is None:
        return None
    r = np.asarray(expected_radius_px, np.float64)
    if r.ndim == 0:
        r = np.full(n, float(r))
    if r.shape != (n,):
        raise DetectionInputError(
            f"expected_radius_px must be a scalar or have shape ({n},), got {r.shape}")
    if (r[np.isfinite(r)] <= 0).any():
        raise DetectionInputError("expected_radius_px must be positive (NaN: unknown)")
    return r
