"""Labelled triangulation: many views of many points at once.

``points2d`` is ``(n_cams, N, 2)`` distorted pixels with NaN where a camera
does not see a point (aniposelib's layout). The steps, each batched over all
points and cameras (no Python loop over points):

1. undistort every observation to normalised coordinates (Newton's method of
   :func:`calib.undistort_normalized`, all cameras in one call;
   :mod:`triangulate.views`, which also holds the stacked rig and the projection);
2. the linear solution: the inhomogeneous DLT rows ``(x r3 - r1) . X = t1 - x t3``
   of every view, summed into 3x3 normal equations per point (one matrix
   product with the rig's cached basis) and solved in closed form;
3. Gauss-Newton on the reprojection error in distorted pixels (the space the
   detector's noise lives in), a few iterations, its normal equations again
   two matrix products with cached bases;
4. per point: reprojection RMS, the views used, and the 3D covariance
   ``(J^T W J)^-1`` from the 2D noise ``sigma_px``;
5. optionally (``robust=True``) the points with a view off by more than
   ``threshold_px`` are solved again from the best pair of views (the pair
   whose point has most views within ``threshold_px``: ``n_cams (n_cams - 1) / 2``
   linear solves, not the ``2^n_cams`` subsets) and those inliers.

With the compiled kernel :mod:`triangulate._solve` (built at install; C,
``triangulate/_solve.c``) steps 1-5 run as one loop over points, each over the
cameras, on the per-camera parameters: the same arithmetic, without numpy's
call overhead on small arrays (a frame's ~50 points) and without its
temporaries on large batches. The numpy functions below are the fallback
(without a compiler) and the reference the kernel is tested against
(``tests/triangulate/test_solve_compiled.py``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from calib import Rig
from triangulate.views import (
    RigArrays,
    TriangulationInputError,
    _dot,
    _to_cameras,
    check_points2d,
    project_views,
    rig_arrays,
    undistort_normalized_fast,
    undistort_rows,
    undistort_views,
)

__all__ = ["STATUS", "RigArrays", "Triangulation", "TriangulationInputError", "check_points2d",
           "linear_points", "project_views", "rig_arrays", "triangulate", "triangulate_full",
           "undistort_normalized_fast", "undistort_rows", "undistort_views"]

try:
    from triangulate import _solve
except ImportError:  # not built: the numpy path
    _solve = None

log = logging.getLogger(__name__)

STATUS = {0: "ok", 1: "seen by fewer than 2 cameras", 2: "degenerate geometry (parallel rays)",
          3: "no 2 consistent views"}
"""Meaning of :attr:`Triangulation.status`."""

_MIN_DET = 1e-12  # relative determinant below which the normal equations are degenerate
_BLOCK = 2048  # points solved together (arrays of a block stay in the cache)


# Cofactor of entry (i, j) of a row-major flattened 3x3 matrix a: a[P] a[Q] - a[U] a[V], with
# P, U and Q, V side by side so that one product makes both terms.
_ROW = np.repeat(np.arange(3), 3)
_COL = np.tile(np.arange(3), 3)
_PU = np.r_[3 * ((_ROW + 1) % 3) + (_COL + 1) % 3, 3 * ((_ROW + 1) % 3) + (_COL + 2) % 3]
_QV = np.r_[3 * ((_ROW + 2) % 3) + (_COL + 2) % 3, 3 * ((_ROW + 2) % 3) + (_COL + 1) % 3]


def _solve_sym3(A: np.ndarray, b: np.ndarray | None, inverse: bool = True):
    """Solve symmetric 3x3 systems in closed form (the adjugate over the determinant).

    ``A`` : (N, 3, 3) or (N, 9) row-major; ``b`` : (N, 3) or None. Returns the
    solutions (N, 3) (None without ``b``; not finite where not ``ok``),
    ``ok`` (N,) bool (well conditioned) and, if ``inverse``, the inverses
    (N, 3, 3), NaN where not ``ok`` (else None).
    """
    n = len(A)
    a = A.reshape(n, 9)
    t = a[:, _PU] * a[:, _QV]
    cof = t[:, :9] - t[:, 9:]  # symmetric: the adjugate
    det = _dot(a[:, :3], cof[:, :3])
    tr = a[:, 0] + a[:, 4] + a[:, 8]
    ok = np.abs(det) > _MIN_DET * (tr * tr * tr)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = None if b is None else _dot(cof.reshape(n, 3, 3), b[:, None, :]) / det[:, None]
        adj = (cof * np.where(ok, 1.0 / det, np.nan)[:, None]).reshape(n, 3, 3) if inverse else None
    return x, ok, adj


def linear_points(cams: RigArrays, normalized: np.ndarray, weights: np.ndarray | None = None):
    """Linear multi-view triangulation of all points at once.

    The normal equations of the DLT rows of every view are one matrix
    product of four per-view coefficients with the rig's fixed
    :attr:`RigArrays.dlt_basis`; each 3x3 system is solved in closed form.

    Parameters
    ----------
    cams : RigArrays
    normalized : (n_cams, N, 2) float
        Undistorted normalised coordinates, NaN = unseen.
    weights : (n_cams, N) float, optional
        Weight of each view's two rows (0 drops a view); default 1 where seen.

    Returns
    -------
    points : (N, 3) float, m
        NaN where fewer than 2 views or the rays are parallel.
    ok : (N,) bool
        The normal equations were well conditioned.
    """
    seen = np.isfinite(normalized[..., 0])
    w = seen.astype(np.float64) if weights is None else np.where(seen, weights, 0.0)
    x = np.where(seen, normalized[..., 0], 0.0)
    y = np.where(seen, normalized[..., 1], 0.0)
    return _linear_xyw(cams, x, y, w)


def _linear_xyw(cams: RigArrays, x: np.ndarray, y: np.ndarray, w: np.ndarray):
    """:func:`linear_points` of finite ``x, y`` (n_cams, N) with weights ``w`` (0: not seen)."""
    wx, wy = w * x, w * y
    coef = np.concatenate([wx * x + wy * y, wx, wy, w])  # (4 n_cams, N)
    Ab = coef.T @ cams.dlt_basis  # (N, 12): A flattened, then b
    X, ok, _ = _solve_sym3(Ab[:, :9], Ab[:, 9:], inverse=False)
    ok &= (w > 0).sum(axis=0) >= 2
    X[~ok] = np.nan
    return X, ok


def _pixel_metric(cams, normalized, inv_var):
    """Per-view 2x2 weight of normalised residuals that makes them pixel residuals / sigma.

    ``W = (F D)^T (F D) / sigma^2`` with ``D`` the distortion's Jacobian at the
    observation and ``F = diag(fx, fy)``: to first order the squared
    reprojection error in distorted pixels, without the distortion polynomial
    in the loop. Returns ``(w00, w01, w11)``, each (n_cams, N).
    """
    k1, k2, p1, p2, k3 = cams.dist
    x = np.where(np.isnan(normalized[..., 0]), 0.0, normalized[..., 0])
    y = np.where(np.isnan(normalized[..., 1]), 0.0, normalized[..., 1])
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    fx, fy = cams.K[:, 0, 0, None], cams.K[:, 1, 1, None]
    a = fx * (radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x)
    b0 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    b, c = fx * b0, fy * b0
    d = fy * (radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x)
    return (a * a + c * c) * inv_var, (a * b + c * d) * inv_var, (b * b + d * d) * inv_var


def _normal_equations(cams, normalized, X, use, W):
    """Gauss-Newton system of the weighted normalised residuals: H (N, 9) flattened, g (N, 3).

    ``normalized`` (n_cams, N, 2) with zeros, not NaN, where unseen (``use``
    False there). With ``J`` the rows ``iz (r1 - x r3)``, ``iz (r2 - y r3)``
    of a view, ``J^T W J`` and ``J^T W e`` are linear in nine per-view
    coefficients: one matrix product with :attr:`RigArrays.gn_basis`.
    """
    Xc = _to_cameras(cams, X)
    z = Xc[..., 2]
    ok = use & (z > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(ok, 1.0 / z, 0.0)
    x, y = Xc[..., 0] * iz, Xc[..., 1] * iz
    e0 = normalized[..., 0] - x  # a view not used has iz = 0: no weight, whatever e
    e1 = normalized[..., 1] - y
    w00, w01, w11 = W  # finite
    iz2 = iz * iz
    a, c, d = iz2 * w00, iz2 * w01, iz2 * w11
    ax, dy = a * x + c * y, c * x + d * y
    a0 = (w00 * e0 + w01 * e1) * iz
    a1 = (w01 * e0 + w11 * e1) * iz
    Hg = np.concatenate([a, d, c, ax * x + dy * y, -ax, -dy, a0, a1, -(a0 * x + a1 * y)]).T @ cams.gn_basis
    return Hg[:, :9], Hg[:, 9:]


def _gauss_newton(cams, normalized, X, use, W, iterations, tol_m=1e-7):
    """Refine X by Gauss-Newton on the (pixel-weighted) reprojection error, all points at once.

    ``normalized`` (n_cams, N, 2) with zeros where unseen.
    """
    for _ in range(iterations):
        H, g = _normal_equations(cams, normalized, X, use, W)
        dx, ok, _ = _solve_sym3(H, g, inverse=False)
        dx[~ok] = 0.0
        X = X + dx
        if not np.fmax.reduce(np.abs(dx), axis=None, initial=0.0) > tol_m:  # NaN ignored
            break
    return X


@dataclass(frozen=True, eq=False)
class Triangulation:
    """Result of :func:`triangulate_full`.

    Attributes
    ----------
    points : (N, 3) float, m
        World points; NaN where not triangulated (see ``status``).
    rms_px : (N,) float, px
        RMS over the views used of the reprojection error's length.
    n_views : (N,) int
        Views used.
    used : (n_cams, N) bool
        Which views each point used (False for unseen and rejected views).
    residuals_px : (n_cams, N, 2) float, px
        Observation minus reprojection, every seen view (used or not); NaN where unseen.
    cov_m2 : (N, 3, 3) float, m^2
        Covariance of each point from independent 2D noise of ``sigma_px`` per coordinate.
    status : (N,) int8
        Code of :data:`STATUS` (0 = ok).
    """

    points: np.ndarray
    rms_px: np.ndarray
    n_views: np.ndarray
    used: np.ndarray
    residuals_px: np.ndarray
    cov_m2: np.ndarray
    status: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: the point was triangulated."""
        return self.status == 0

    @property
    def sigma_m(self) -> np.ndarray:
        """(N,) float, m: RMS over the three axes of the point's standard deviation."""
        return np.sqrt(np.trace(self.cov_m2, axis1=1, axis2=2) / 3)

    def __len__(self) -> int:
        return len(self.points)


def _robust_views(cams, points2d, normalized, X, used, threshold_px):
    """Re-choose the views of points with an outlier view: best pair of views and its inliers.

    Returns the views used (n_cams, N) bool and the projections of ``X`` (n_cams, N, 2) px.
    """
    n_cams = len(cams.names)
    pred = project_views(cams, X)
    r = points2d - pred
    res_norm = np.sqrt(r[..., 0] ** 2 + r[..., 1] ** 2)
    # A used view with a NaN residual (the point behind that camera: it has no weight) is skipped,
    # so that the other views are still checked.
    bad = np.where(used & np.isfinite(res_norm), res_norm, 0.0).max(axis=0) > threshold_px
    bad |= ~np.isfinite(X).all(axis=1) & (used.sum(axis=0) >= 2)
    bad &= used.sum(axis=0) >= 2  # two views that disagree are dropped: which one is wrong is unknown
    idx = np.flatnonzero(bad)
    if not len(idx):
        return used, pred
    ia, ib = np.triu_indices(n_cams, 1)
    n_pairs, m = len(ia), len(idx)
    seen = used[:, idx]
    # Every pair of views as one (n_pairs * m) batch of two-view solves.
    pick = np.zeros((n_cams, n_pairs, m), dtype=bool)
    pick[ia, np.arange(n_pairs)] = True
    pick[ib, np.arange(n_pairs)] = True
    pick &= seen[:, None, :]
    nrm = np.broadcast_to(normalized[:, None, idx], (n_cams, n_pairs, m, 2)).reshape(n_cams, -1, 2)
    Xp, ok = linear_points(cams, nrm, pick.reshape(n_cams, -1).astype(np.float64))
    pair_pred = project_views(cams, Xp).reshape(n_cams, n_pairs, m, 2)
    err = np.linalg.norm(points2d[:, None, idx] - pair_pred, axis=3)
    inl = (err <= threshold_px) & seen[:, None, :] & ok.reshape(n_pairs, m)[None]
    count = inl.sum(axis=0)
    cost = np.where(inl, err**2, 0.0).sum(axis=0)
    score = count - cost / (threshold_px**2 * (n_cams + 1))  # most inliers, then smallest error
    score[count < 2] = -1.0
    best = np.argmax(score, axis=0)
    cols = np.arange(m)
    keep = inl[:, best, cols]
    keep[:, score[best, cols] < 0] = False
    used = used.copy()
    used[:, idx] = keep
    return used, pred


def _solve_block(cams, p, inv_var, refine, iterations, robust, threshold_px, nrm=None, covariance=True):
    """Triangulate one block of points: points, rms, used views, residuals, covariance."""
    if nrm is None:
        nrm = undistort_views(cams, p)
    used = np.isfinite(nrm[..., 0])
    X, _ = linear_points(cams, nrm)
    W = _pixel_metric(cams, nrm, inv_var)
    nz = np.where(used[..., None], nrm, 0.0)  # the Gauss-Newton systems take zeros where unseen
    if refine:
        X = _gauss_newton(cams, nz, X, used, W, iterations)
    pred = None
    if robust:
        new_used, pred = _robust_views(cams, p, nrm, X, used, threshold_px)
        changed = np.flatnonzero((new_used != used).any(axis=0))
        if len(changed):
            sub = nrm[:, changed]
            Xc, _ = linear_points(cams, sub, new_used[:, changed].astype(np.float64))
            if refine:
                Wc = tuple(w[:, changed] for w in W)
                Xc = _gauss_newton(cams, nz[:, changed], Xc, new_used[:, changed], Wc, iterations)
            X[changed] = Xc
            pred[:, changed] = project_views(cams, Xc)
            used = new_used
    res = p - (project_views(cams, X) if pred is None else pred)
    use = used & np.isfinite(res[..., 0]) & np.isfinite(res[..., 1])
    n = use.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.where(use, res[..., 0] ** 2 + res[..., 1] ** 2, 0.0).sum(axis=0) / n)
    if covariance:
        H, _ = _normal_equations(cams, nz, np.where(np.isnan(X), 0.0, X), use, W)
        _, ok, cov = _solve_sym3(H, None)
        cov[~ok] = np.nan
    else:
        cov = np.full((len(X), 3, 3), np.nan)
    return X, rms, use, res, cov


_GN_TOL_M = 1e-7  # Gauss-Newton stop: _gauss_newton's default
_PER_POINT_STOP = False  # the kernel's Gauss-Newton stop test: per block, as numpy (False), or per point


def _sigma_shape_error(sigma_px, n_cams, n):
    return TriangulationInputError(
        f"sigma_px must be a scalar or of shape {(n_cams, n)}, got {np.shape(sigma_px)}")


def _threshold_error(threshold_px):
    return TriangulationInputError(f"threshold_px must be positive, got {threshold_px}")


def _solve_compiled(cams, p, sigma_px, refine, iterations, robust, threshold_px, nrm=None, covariance=True):
    """:func:`_solve_blocks` and :func:`_status` in one call of the kernel :mod:`triangulate._solve`.

    The kernel checks ``sigma_px`` (then ``threshold_px``) before computing, and
    takes the blocks of ``_BLOCK`` points of the numpy path, so that the
    Gauss-Newton stop test sees the same points (results equal to rounding).
    Returns points, rms, n_views, used, residuals, covariance, status, the
    number of points not ok and of those seen by fewer than 2 cameras.
    """
    par = cams.kernel_params
    p = np.ascontiguousarray(p)  # (check_points2d keeps the input's layout)
    n_cams, n = p.shape[:2]
    sig = np.asarray(sigma_px, dtype=np.float64)
    if sig.ndim == 0:
        sig = sig.reshape(1)  # one value for all
    else:
        if sig.shape != (n_cams, n):  # (broadcast_to costs more than a frame's kernel call)
            try:
                sig = np.broadcast_to(sig, (n_cams, n))
            except ValueError:
                raise _sigma_shape_error(sigma_px, n_cams, n) from None
        sig = np.ascontiguousarray(sig)
    thr = float(threshold_px) if threshold_px > 0 else np.nan  # (a TypeError as the numpy path's)
    nrm = undistort_views(cams, p) if nrm is None else np.ascontiguousarray(nrm, dtype=np.float64)
    X = np.empty((n, 3))
    rms = np.empty(n)
    n_views = np.empty(n, dtype=np.int64)
    used = np.empty((n_cams, n), dtype=bool)
    res = np.empty((n_cams, n, 2))
    cov = np.empty((n, 3, 3))
    status = np.empty(n, dtype=np.int8)
    n_bad, n_one = _solve.solve(par, p, nrm, sig, bool(refine), int(iterations), _GN_TOL_M, bool(robust), thr,
                                bool(covariance), _BLOCK, _PER_POINT_STOP, X, rms, used, res, cov, n_views,
                                status)
    if n_bad == -1:
        raise TriangulationInputError("sigma_px must be positive")
    if n_bad == -2:
        raise _threshold_error(threshold_px)
    return X, rms, n_views, used, res, cov, status, n_bad, n_one


def triangulate_full(rig: Rig, points2d: np.ndarray, *, refine: bool = True, iterations: int = 5,
                     robust: bool = False, threshold_px: float = 2.0,
                     sigma_px: float | np.ndarray = 0.1, _cams: RigArrays | None = None,
                     _normalized: np.ndarray | None = None, _covariance: bool = True) -> Triangulation:
    """Triangulate labelled points seen by several cameras, with quality figures.

    Parameters
    ----------
    rig : Rig
    points2d : (n_cams, N, 2) float, px
        Distorted pixel coordinates, rig order; NaN = unseen.
    refine : bool
        Gauss-Newton on the reprojection error after the linear solution.
    iterations : int
        Gauss-Newton iterations at most (it stops after a step under 1e-7 m: the next would be
        under 1e-10 m).
    robust : bool
        Drop views inconsistent with the rest: points with a view off by more
        than ``threshold_px`` are solved again from the pair of views with
        the most views within ``threshold_px``, and those views; a point with
        no such pair (two views that disagree) is not triangulated (status 3).
    threshold_px : float
        Reprojection error beyond which a view is an outlier (``robust`` only).
    sigma_px : float or (n_cams, N) float, px
        Standard deviation of each 2D coordinate: the weights of the
        refinement and the scale of the covariance.

    Returns
    -------
    Triangulation
        Points seen by fewer than two cameras are NaN with ``status`` 1 (and
        logged), never invented.

    Raises
    ------
    TriangulationInputError
        For a ``points2d`` whose shape does not match the rig, infinite values,
        or a non-positive ``sigma_px`` or ``threshold_px``.

    Examples
    --------
    >>> from datasets.rigs import default_studio
    >>> rig = default_studio()
    >>> X = np.array([[0.1, -0.2, 1.0], [0.5, 0.3, 1.5]])
    >>> tri = triangulate_full(rig, rig.project(X))
    >>> bool(np.allclose(tri.points, X, atol=1e-9)), tri.n_views.tolist()
    (True, [8, 8])
    """
    cams = rig_arrays(rig) if _cams is None else _cams
    p = check_points2d(rig, points2d)
    n_cams, n = p.shape[:2]
    if _solve is not None:
        X, rms, n_views, used, res, cov, status, n_bad, n_one = _solve_compiled(
            cams, p, sigma_px, refine, iterations, robust, threshold_px, _normalized, _covariance)
    else:
        try:
            sig = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (n_cams, n))
        except ValueError:
            raise _sigma_shape_error(sigma_px, n_cams, n) from None
        if not np.all(sig > 0):
            raise TriangulationInputError("sigma_px must be positive")
        if not threshold_px > 0:
            raise _threshold_error(threshold_px)
        inv_var = 1.0 / sig**2
        X, rms, used, res, cov = _solve_blocks(cams, p, inv_var, refine, iterations, robust, threshold_px,
                                               _normalized, _covariance)
        n_views, status = _status(p, X, rms, used, cov)
        n_bad, n_one = n - int(np.count_nonzero(status == 0)), int(np.count_nonzero(status == 1))
    if n_bad:
        log.info("triangulate: %d of %d points not triangulated (%d seen by fewer than 2 cameras)",
                 n_bad, n, n_one)
    return Triangulation(points=X, rms_px=rms, n_views=n_views, used=used, residuals_px=res,
                         cov_m2=cov, status=status)


def _solve_blocks(cams, p, inv_var, refine, iterations, robust, threshold_px, nrm, covariance):
    """:func:`_solve_block` over all points, in blocks of ``_BLOCK`` (the numpy path)."""
    n_cams, n = p.shape[:2]
    if n <= _BLOCK:
        return _solve_block(cams, p, inv_var, refine, iterations, robust, threshold_px, nrm, covariance)
    X = np.full((n, 3), np.nan)
    rms = np.full(n, np.nan)
    used = np.zeros((n_cams, n), dtype=bool)
    res = np.full((n_cams, n, 2), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    for s in range(0, n, _BLOCK):  # blocks that fit the cache: 3-4x faster than one pass
        sl = slice(s, s + _BLOCK)
        X[sl], rms[sl], used[:, sl], res[:, sl], cov[sl] = _solve_block(
            cams, p[:, sl], inv_var[:, sl], refine, iterations, robust, threshold_px,
            None if nrm is None else nrm[:, sl], covariance)
    return X, rms, used, res, cov


def _status(p, X, rms, used, cov):
    """Views used (N,) and :data:`STATUS` codes (N,) int8; the points not ok are blanked in place."""
    n = len(X)
    n_views = used.sum(axis=0)
    status = np.zeros(n, dtype=np.int8)
    seen = np.isfinite(p[..., 0]).sum(axis=0)
    status[~np.isfinite(X).all(axis=1)] = 2
    status[(seen >= 2) & (n_views < 2)] = 3
    status[seen < 2] = 1
    bad = status != 0
    X[bad] = np.nan
    rms[bad] = np.nan
    cov[bad] = np.nan
    used[:, bad] = False
    n_views[bad] = 0
    return n_views, status


def triangulate(rig: Rig, points2d: np.ndarray, **options) -> np.ndarray:
    """Triangulate labelled points: ``(n_cams, N, 2)`` px -> ``(N, 3)`` m (aniposelib's shapes).

    Parameters
    ----------
    rig : Rig
    points2d : (n_cams, N, 2) float, px
        Distorted pixel coordinates, rig order; NaN = unseen.
    **options
        As :func:`triangulate_full` (``refine``, ``robust``, ``threshold_px``, ...).

    Returns
    -------
    (N, 3) float, m
        NaN for points seen by fewer than two cameras (see :func:`triangulate_full`
        for the reasons, RMS, views and covariance).

    Raises
    ------
    TriangulationInputError
        As :func:`triangulate_full`.
    """
    return triangulate_full(rig, points2d, **options).points
