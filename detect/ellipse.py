"""Ellipse fitting to sub-pixel level crossings: the study's third estimator.

A marker images as concentric ellipses of falling brightness, so the points
where the image crosses one level (about half of the blob's maximum) lie on
an ellipse with the marker's centre. They are found along every row and
every column of the blob's window by linear interpolation between the two
adjacent pixels that straddle the level (the study's example: level 20,
pixel x=6 has 10 and x=7 has 40, so the crossing is at x = 6.33), and an
ellipse is fitted to them by direct least squares (Fitzgibbon, Pilu and
Fisher 1999) in the numerically stable form of Halir and Flusser (1998).

Everything is vectorised over blobs (the fit itself compiled, group by group, in
:mod:`detect._ellipse` where it was built: the same fits within 1e-12 px): the
crossings of all blobs of one size group at once (``numpy.flatnonzero`` on the stacked windows and their
transposes), the per-blob scatter matrices by segment sums
(``numpy.add.reduceat``) and the 3x3 generalised eigen problems batched (a
closed-form cubic over ``(n, 3, 3)``, checked against ``numpy.linalg.eig``).

- the rim points come from :mod:`detect.rim`;
- :func:`fit_ellipses`: batched direct ellipse fit;
- the ``ellipse`` estimator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detect.centres import Centres, register
from detect.errors import DetectionInputError
from detect.pixel_noise import PixelNoise, pixel_noise_of
from detect.regions import Blobs
from detect.rim import (  # noqa: F401  (level_crossings, rim_points: re-exported)
    MAX_RADIUS_SPREAD,
    RIM_RATIO,
    RimPoints,
    check_level,
    level_crossings,
    rim_points,
)

try:
    from detect import _ellipse
except ImportError:  # the kernel did not compile: the numpy path (same fits, slower)
    _ellipse = None

__all__ = ["EllipseFit", "ellipse", "fit_ellipses", "level_crossings", "rim_points", "rim_sigma"]

# ---------------------------------------------------------------------- ellipse fit
@dataclass(frozen=True, eq=False)
class EllipseFit:
    """Ellipses fitted to ``n`` groups of points (see :func:`fit_ellipses`).

    Attributes
    ----------
    x, y : (n,) float64
        Centre, px; NaN where the fit failed.
    semi_major, semi_minor : (n,) float64
        Semi-axes, px.
    angle_rad : (n,) float64
        Direction of the major axis, radians from +x towards +y (image rows
        point down), in (-pi/2, pi/2].
    rms_px : (n,) float64
        RMS first-order geometric (Sampson) distance of the points from the
        ellipse, px.
    n_points : (n,) int64
        Points of each group.
    ok : (n,) bool
        The fit succeeded (at least ``min_points`` points, not degenerate,
        an ellipse and not another conic).
    """

    x: np.ndarray
    y: np.ndarray
    semi_major: np.ndarray
    semi_minor: np.ndarray
    angle_rad: np.ndarray
    rms_px: np.ndarray
    n_points: np.ndarray
    ok: np.ndarray

    @property
    def sigma(self) -> np.ndarray:
        """(n,) float64: 1-sigma uncertainty of each centre coordinate, px.

        ``rms_px * sqrt(2 / (n_points - 5))``: a circle's centre fitted to
        ``n`` points spread around it with independent radial errors of RMS
        ``rms`` has ``var(x) = var(y) = 2 rms^2 / n``; five of the ``n``
        degrees of freedom go to the fit. Crossings of one row and one
        column share pixels, so this is a lower estimate.
        """
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.ok, self.rms_px * np.sqrt(2.0 / np.maximum(self.n_points - 5, 1)),
                            np.nan)


def _check_points(x, y, group, n_groups) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Validate points and their groups at a public entry."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    group = np.asarray(group)
    if x.ndim != 1 or y.shape != x.shape or group.shape != x.shape:
        raise DetectionInputError(f"x, y and group must be 1-D of one length, got shapes "
                                  f"{x.shape}, {y.shape}, {group.shape}")
    if group.size and not np.issubdtype(group.dtype, np.integer):
        raise DetectionInputError(f"group must be integers, got dtype {group.dtype}")
    n_groups = int(n_groups)
    if n_groups < 0 or (group.size and (group.min() < 0 or group.max() >= n_groups)):
        raise DetectionInputError(f"group must lie in 0 .. n_groups-1 = {n_groups - 1}, "
                                  f"got {group.min()} .. {group.max()}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise DetectionInputError("x and y must be finite")
    return x, y, group.astype(np.int64), n_groups


def centred_points(x, y, group, n_groups):
    """Centre and scale each group's points for conditioning.

    Returns ``u, v`` (m,) (unit RMS radius per group), the counts (n,), the
    group means ``mx, my`` (n,) and scales ``s`` (n,), with ``x = mx + s u``.
    """
    cnt = np.bincount(group, minlength=n_groups)
    c = np.maximum(cnt, 1)
    mx = np.bincount(group, x, n_groups) / c
    my = np.bincount(group, y, n_groups) / c
    u = x - mx[group]
    v = y - my[group]
    s = np.sqrt(np.bincount(group, u * u + v * v, n_groups) / c)
    s[~(s > 0)] = 1.0
    sg = s[group]
    return u / sg, v / sg, cnt, mx, my, s


def segment_sums(group: np.ndarray, columns: np.ndarray, n_groups: int) -> np.ndarray:
    """Per-group sums of the columns of an (m, c) array: (n_groups, c).

    ``numpy.add.reduceat`` when ``group`` is sorted (the rim points are), one
    ``numpy.bincount`` otherwise.
    """
    m, c = columns.shape
    if m == 0:  # float zeros (numpy's bincount of nothing would give int64 ones' dtype)
        return np.zeros((n_groups, c), np.result_type(columns.dtype, np.float64))
    if (group[1:] >= group[:-1]).all():
        cnt = np.bincount(group, minlength=n_groups)
        starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        out = np.add.reduceat(columns, np.minimum(starts, m - 1), axis=0)
        out[cnt == 0] = 0.0
        return out
    key = (group[:, None] * c + np.arange(c)[None, :]).ravel()
    return np.bincount(key, columns.ravel(), n_groups * c).reshape(n_groups, c)


def _segment_sums_rows(group: np.ndarray, rows: np.ndarray, n_groups: int) -> np.ndarray:
    """Per-group sums of the rows' entries, (c, m) -> (n_groups, c).

    :func:`segment_sums` for data laid out by rows (contiguous per quantity,
    which ``reduceat`` runs faster on).
    """
    c, m = rows.shape
    if m and (group[1:] >= group[:-1]).all():
        cnt = np.bincount(group, minlength=n_groups)
        starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        out = np.add.reduceat(rows, np.minimum(starts, m - 1), axis=1).T
        out[cnt == 0] = 0.0
        return out
    return segment_sums(group, rows.T, n_groups)


# Powers of u and v of the monomials (uuuu uuuv uuvv uvvv vvvv uuu uuv uvv vvv uu uv vv u v 1)
_MONO_U = np.array([4, 3, 2, 1, 0, 3, 2, 1, 0, 2, 1, 0, 1, 0, 0])
_MONO_V = np.array([0, 1, 2, 3, 4, 0, 1, 2, 3, 0, 1, 2, 0, 1, 0])
# Columns of the monomials (uuuu uuuv uuvv uvvv vvvv uuu uuv uvv vvv uu uv vv u v 1), and
# the monomial of each entry of D'D, D = [uu, uv, vv, u, v, 1].
_SCATTER = np.array([[0, 1, 2, 5, 6, 9], [1, 2, 3, 6, 7, 10], [2, 3, 4, 7, 8, 11],
                     [5, 6, 7, 9, 10, 12], [6, 7, 8, 10, 11, 13], [9, 10, 11, 12, 13, 14]])
_C1_INV_ROWS = np.array([2, 1, 0])
_C1_INV_SCALE = np.array([0.5, -1.0, 0.5])[None, :, None]
_PAIR_A, _PAIR_B = np.array([0, 0, 1]), np.array([1, 2, 2])
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


def _positive_eigenvector(M: np.ndarray) -> np.ndarray:
    """Eigenvector of the largest eigenvalue of each of (n, 3, 3) matrices with real eigenvalues.

    ``M = C1^-1 (S1 - S2 S3^-1 S2')`` has real eigenvalues, exactly one of
    them non-negative, whose eigenvector is the ellipse (Fitzgibbon et al.):
    the largest root of the characteristic cubic (trigonometric solution,
    polished by two Newton steps), its eigenvector the longest cross product
    of two rows of ``M - lambda I``. Elementwise over the batch, a few times
    faster than ``numpy.linalg.eig`` on (50, 3, 3), and equal to it (1e-9).
    """
    b = -np.trace(M, axis1=1, axis2=2)  # lambda^3 + b lambda^2 + c lambda + d = 0
    c = 0.5 * (b * b - np.trace(M @ M, axis1=1, axis2=2))
    d = -np.linalg.det(M)
    p = c - b * b / 3
    q = (2 * b * b / 27 - c / 3) * b + d
    rp = np.sqrt(np.maximum(-p / 3, 0.0))
    with np.errstate(all="ignore"):
        arg = np.clip(-q / (2 * rp**3), -1.0, 1.0)
        lam = 2 * rp * np.cos(np.arccos(np.where(rp > 0, arg, 0.0)) / 3) - b / 3
        for _ in range(2):
            df = (3 * lam + 2 * b) * lam + c
            step = (((lam + b) * lam + c) * lam + d) / df
            lam = lam - np.where(np.isfinite(step), step, 0.0)
        N = M - lam[:, None, None] * np.eye(3)
        A, B = N[:, _PAIR_A], N[:, _PAIR_B]  # (n, 3 pairs, 3)
        cands = A[..., _NEXT] * B[..., _PREV] - A[..., _PREV] * B[..., _NEXT]
        norm2 = np.einsum("npi,npi->np", cands, cands)
        best = np.argmax(norm2, axis=1)
        k = np.arange(len(M))
        return cands[k, best] / np.sqrt(norm2[k, best])[:, None]


def fit_ellipses(x: np.ndarray, y: np.ndarray, group: np.ndarray, n_groups: int,
                 min_points: int = 6) -> EllipseFit:
    """Direct least-squares ellipse fits to many groups of points at once.

    Halir and Flusser's (1998) numerically stable form of the direct fit of
    Fitzgibbon, Pilu and Fisher (1999): the conic ``a = (A, B, C, D, E, F)``
    minimising ``sum (A u^2 + B uv + C v^2 + D u + E v + F)^2`` subject to
    ``4AC - B^2 = 1``, with the linear part eliminated so that only a 3x3
    eigen problem remains. Each group's points are first centred on their
    mean and scaled to unit RMS radius (the fit is not translation
    invariant otherwise, and the fourth powers lose precision). The scatter
    matrix ``D'D`` of every group, ``D = [u^2, uv, v^2, u, v, 1]``, is a
    segment sum over the points; the eigen problems are solved batched, in
    closed form (see :func:`_positive_eigenvector`; ``numpy.linalg.eig`` on
    the (n, 3, 3) stack gives the same vectors, slower); the eigenvector
    with ``4AC - B^2 > 0`` is the ellipse.

    Parameters
    ----------
    x, y : (m,) float
        Points, px.
    group : (m,) int
        Group of each point, in ``0 .. n_groups - 1`` (any order; sorted is faster).
    n_groups : int
        Number of groups ``n``.
    min_points : int
        Groups with fewer points (at least 5 are needed) fail.

    Returns
    -------
    EllipseFit
        NaN for failed groups: too few points, collinear points, a conic
        that is not an ellipse, or an ellipse whose semi-major axis exceeds
        :data:`MAX_RADIUS_SPREAD` times the RMS distance of its points from
        their mean (an arc of less than about 70 degrees, or noise).

    Raises
    ------
    DetectionInputError
        For shapes that differ, groups out of range or non-finite points.

    Examples
    --------
    >>> t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    >>> f = fit_ellipses(3 + 2 * np.cos(t), -1 + np.sin(t), np.zeros(20, int), 1)
    >>> np.round([f.x[0], f.y[0], f.semi_major[0], f.semi_minor[0]], 9).tolist()
    [3.0, -1.0, 2.0, 1.0]
    """
    x, y, group, n = _check_points(x, y, group, n_groups)
    return _fit_ellipses(x, y, group, n, min_points)


def _fit_ellipses(x: np.ndarray, y: np.ndarray, group: np.ndarray, n: int,
                  min_points: int = 6) -> EllipseFit:
    """:func:`fit_ellipses` without the input checks (for the estimators' hot path)."""
    compiled = _ellipse is not None and n > 0 and bool((group[1:] >= group[:-1]).all())
    if compiled:
        # The compiled fit, group by group (laid out in order, as the rim points are).
        cnt = np.bincount(group, minlength=n)
        starts = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
        res = np.empty((n, 7))
        _ellipse.fit(np.ascontiguousarray(x, np.float64), np.ascontiguousarray(y, np.float64),
                     starts, int(min_points), float(MAX_RADIUS_SPREAD), res)
        return EllipseFit(*(np.ascontiguousarray(res[:, j]) for j in range(6)), n_points=cnt,
                          ok=res[:, 6] > 0)
    u, v, cnt, mx, my, s = centred_points(x, y, group, n)
    if n == 0:
        e = np.zeros(0)
        return EllipseFit(e, e, e, e, e, e, cnt, np.zeros(0, bool))
    # The 15 distinct monomials u^i v^j of D'D (degree <= 4), D = [uu, uv, vv, u, v, 1],
    # from the powers of u and v, as rows; then the (n, 6, 6) matrices.
    m = len(u)
    up, vp = np.empty((5, m)), np.empty((5, m))
    up[0] = vp[0] = 1.0
    up[1], vp[1] = u, v
    for k in range(2, 5):
        np.multiply(up[k - 1], u, out=up[k])
        np.multiply(vp[k - 1], v, out=vp[k])
    mono = up[_MONO_U] * vp[_MONO_V]  # (15, m)
    S = _segment_sums_rows(group, mono, n)[:, _SCATTER]
    S1, S2, S3 = S[:, :3, :3], S[:, :3, 3:], S[:, 3:, 3:]
    # Collinear or too few points make S3 singular: keep them out of the solve.
    good = (cnt >= max(int(min_points), 5)) & (np.linalg.det(S3) > 1e-10 * np.maximum(cnt, 1) ** 3)
    S3 = np.where(good[:, None, None], S3, np.eye(3))
    T = -np.linalg.solve(S3, np.swapaxes(S2, 1, 2))  # (n, 3, 3): linear part = T @ quadratic part
    M = (S1 + S2 @ T)[:, _C1_INV_ROWS] * _C1_INV_SCALE  # C1^-1 M
    M = np.where(good[:, None, None], M, np.eye(3))
    with np.errstate(all="ignore"):
        a1 = _positive_eigenvector(M)  # (n, 3): A, B, C
        a2 = np.einsum("nij,nj->ni", T, a1)  # D, E, F
        conic = np.concatenate([a1, a2], axis=1)
        conic *= np.where(a1[:, 0] + a1[:, 2] < 0, -1.0, 1.0)[:, None]  # quadratic part > 0
        A, B, C, Dl, E, F = conic.T
        den = 4 * A * C - B * B
        u0 = (B * E - 2 * C * Dl) / den
        v0 = (B * Dl - 2 * A * E) / den
        F0 = F + 0.5 * (Dl * u0 + E * v0)  # the conic's value at its centre
        half = np.hypot(A - C, B) / 2
        lam_small = (A + C) / 2 - half
        semi_major = s * np.sqrt(-F0 / lam_small)
        semi_minor = s * np.sqrt(-F0 / (lam_small + 2 * half))
        angle = 0.5 * np.arctan2(B, A - C) + np.pi / 2  # the larger eigenvalue's axis + 90 deg
        angle = np.where(angle > np.pi / 2, angle - np.pi, angle)
        # Sampson distance of each point: |Q(p)| / |grad Q(p)|.
        cg = conic[group]
        q = (cg[:, 0] * mono[9] + cg[:, 1] * mono[10] + cg[:, 2] * mono[11]  # the conic at p
             + cg[:, 3] * mono[12] + cg[:, 4] * mono[13] + cg[:, 5])
        gx = 2 * cg[:, 0] * u + cg[:, 1] * v + cg[:, 3]
        gy = cg[:, 1] * u + 2 * cg[:, 2] * v + cg[:, 4]
        rms = s * np.sqrt(np.bincount(group, q * q / (gx * gx + gy * gy), n) / np.maximum(cnt, 1))
        cx = mx + s * u0
        cy = my + s * v0
        good &= (den > 0) & (F0 < 0) & (lam_small > 0) & np.isfinite(cx + cy + rms)
        # An ellipse much larger than its points' spread rests on a short arc or on noise.
        good &= semi_major <= MAX_RADIUS_SPREAD * s
    out = [np.where(good, a, np.nan) for a in (cx, cy, semi_major, semi_minor, angle, rms)]
    return EllipseFit(*out, n_points=cnt, ok=good)


@register("ellipse")
def ellipse(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
            min_points: int = 6, **_) -> Centres:
    """Centre of the ellipse fitted to the blob's level crossings (the study's estimator).

    Parameters
    ----------
    blobs : Blobs
    level : float
        Fraction in (0, 1) of the blob's contrast at which to cut (0.5: half
        of the maximum above the background).
    relative_to : {"background", "zero"}
        Level ``bg + level * (peak - bg)`` with the local background (default)
        or ``level * peak`` (the study's plain half maximum; biased by the
        background).
    min_points : int
        Blobs with fewer crossings get NaN.

    Returns
    -------
    Centres
        ``sigma`` is the image's pixel noise (:mod:`detect.pixel_noise`) propagated
        through the crossings to the centre (:func:`rim_sigma`).

    Raises
    ------
    DetectionInputError
        For a bad ``level`` or ``relative_to``.
    """
    check_level(level, relative_to)
    if blobs.n == 0:
        return Centres.empty()
    rim = rim_points(blobs, level, relative_to)
    fit = _fit_ellipses(rim.x, rim.y, rim.blob, blobs.n, min_points)
    return Centres.simple(fit.x, fit.y, rim_sigma(rim, fit.x, fit.y, pixel_noise_of(blobs)))


def rim_sigma(rim: RimPoints, x: np.ndarray, y: np.ndarray, noise: PixelNoise) -> np.ndarray:
    """The pixel noise propagated to the centre of a fit to ``rim``'s crossings, px (per axis).

    A crossing between pixels of values ``v1`` and ``v2`` (``delta = |v2 - v1|``)
    at the fraction ``t`` from the first moves along its row (or column) by
    ``((1 - t) e1 - t e2) / delta`` for pixel errors ``e1, e2``: a variance of
    ``((1 - t)^2 + t^2) var_L / delta^2``, ``2/3 var_L / delta^2`` on average
    over ``t``, with ``var_L`` the pixel noise at the crossed level. Its radial
    part (``cos`` of the angle between the row and the direction from the
    centre) is what a circle's centre feels; the centre's covariance is that of
    the weighted least squares of ``(cos phi, sin phi, 1)``.
    """
    n = rim.n
    if n == 0 or len(rim.x) == 0:
        return np.full(n, np.nan)
    b = rim.blob
    var_l = noise.variance(rim.level_dn - rim.background)[b]
    with np.errstate(invalid="ignore", divide="ignore"):
        var_pt = (2.0 / 3.0) * var_l / rim.delta**2
        dx, dy = rim.x - x[b], rim.y - y[b]
        rho = np.hypot(dx, dy)
        c, s = dx / rho, dy / rho
        along_row = np.abs(rim.y - np.round(rim.y)) < 1e-9  # a crossing along a row sits on it
        proj = np.where(along_row, c, s)
        wgt = np.where(np.isfinite(var_pt) & (rho > 0), proj**2 / var_pt, 0.0)
        wgt = np.where(np.isfinite(wgt), wgt, 0.0)
    c, s = np.nan_to_num(c), np.nan_to_num(s)
    sums = [np.bincount(b, wgt * t, n) for t in (c * c, c * s, c, s * s, s, np.ones_like(c))]
    m = np.empty((n, 3, 3))
    m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = sums[0], sums[1], sums[2]
    m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = sums[1], sums[3], sums[4]
    m[:, 2, 0], m[:, 2, 1], m[:, 2, 2] = sums[2], sums[4], sums[5]
    good = np.isfinite(m).all(axis=(1, 2)) & (np.abs(np.linalg.det(np.where(np.isfinite(m), m, 0))) > 0)
    inv = np.linalg.inv(np.where(good[:, None, None], m, np.eye(3)))
    out = np.sqrt(np.maximum(0.5 * (inv[:, 0, 0] + inv[:, 1, 1]), 0.0))
    return np.where(good & np.isfinite(x), out, np.nan)
