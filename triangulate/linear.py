"""Labelled triangulation: many views of many points at once.

``points2d`` is ``(n_cams, N, 2)`` distorted pixels with NaN where a camera
does not see a point (aniposelib's layout). The steps, each batched over all
points and cameras (no Python loop over points):

1. undistort every observation to normalised coordinates (Newton's method of
   :func:`calib.undistort_normalized`, all cameras in one call);
2. the linear solution: the inhomogeneous DLT rows ``(x r3 - r1) . X = t1 - x t3``
   of every view, summed into 3x3 normal equations per point and solved in
   closed form;
3. Gauss-Newton on the reprojection error in distorted pixels (the space the
   detector's noise lives in), a few iterations;
4. per point: reprojection RMS, the views used, and the 3D covariance
   ``(J^T W J)^-1`` from the 2D noise ``sigma_px``;
5. optionally (``robust=True``) the points with a view off by more than
   ``threshold_px`` are solved again from the best pair of views (the pair
   whose point has most views within ``threshold_px``: ``n_cams (n_cams - 1) / 2``
   linear solves, not the ``2^n_cams`` subsets) and those inliers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from calib import Rig, distort_normalized, undistort_normalized

__all__ = ["STATUS", "Triangulation", "TriangulationInputError", "check_points2d",
           "linear_points", "project_views", "rig_arrays", "triangulate", "triangulate_full",
           "undistort_normalized_fast", "undistort_views"]

log = logging.getLogger(__name__)

STATUS = {0: "ok", 1: "seen by fewer than 2 cameras", 2: "degenerate geometry (parallel rays)",
          3: "no 2 consistent views"}
"""Meaning of :attr:`Triangulation.status`."""

_MIN_DET = 1e-12  # relative determinant below which the normal equations are degenerate
_NEWTON_STEPS = 4  # Newton steps of the undistortion before its check
_SMALL = 512  # below this many points, linear_points uses batched matrix products
_BLOCK = 2048  # points solved together (arrays of a block stay in the cache)


class TriangulationInputError(ValueError):
    """Bad input to triangulation or reconstruction (the message names it)."""


@dataclass(frozen=True, eq=False)
class RigArrays:
    """A rig's parameters stacked for batched use.

    Attributes
    ----------
    R : (n_cams, 3, 3) float
        Rotations camera-from-world.
    t : (n_cams, 3) float, m
        Translations camera-from-world.
    K : (n_cams, 3, 3) float, px
        Intrinsic matrices.
    dist : (5, n_cams, 1) float
        Distortion ``(k1, k2, p1, p2, k3)``, laid out to broadcast over (n_cams, N).
    centers : (n_cams, 3) float, m
        Camera centres, world frame.
    names : list of str
    """

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    centers: np.ndarray
    names: list

    @property
    def focal(self) -> np.ndarray:
        """Mean focal length of each camera, (n_cams,) float, px."""
        return 0.5 * (self.K[:, 0, 0] + self.K[:, 1, 1])

    def take(self, idx: np.ndarray) -> "RigArrays":
        """The cameras ``idx`` (in that order)."""
        return RigArrays(self.R[idx], self.t[idx], self.K[idx], self.dist[:, idx],
                         self.centers[idx], [self.names[i] for i in idx])


def rig_arrays(rig: Rig) -> RigArrays:
    """Stack a rig's cameras into :class:`RigArrays`.

    Raises
    ------
    TriangulationInputError
        If ``rig`` is not a :class:`calib.Rig`. (A camera with NaN or infinite
        parameters cannot be built: :class:`calib.Camera` rejects it.)
    """
    if not isinstance(rig, Rig):
        raise TriangulationInputError(f"rig must be a calib.Rig, got {type(rig).__name__}")
    cams = rig.cameras
    R = np.stack([c.R for c in cams])
    t = np.stack([c.t for c in cams])
    K = np.stack([c.K for c in cams])
    dist = np.stack([c.dist for c in cams]).T[:, :, None].copy()
    centers = -np.einsum("cji,cj->ci", R, t)
    return RigArrays(R, t, K, dist, centers, list(rig.names))


def check_points2d(rig: Rig, points2d: np.ndarray, name: str = "points2d") -> np.ndarray:
    """Validate ``(n_cams, N, 2)`` pixel observations against a rig.

    Returns the array as float64; a point with one NaN coordinate is unseen
    in that view (both set to NaN).

    Raises
    ------
    TriangulationInputError
        Wrong shape, a camera count other than the rig's, non-numeric or
        infinite values.
    """
    try:
        p = np.array(points2d, dtype=np.float64)
    except (TypeError, ValueError):
        raise TriangulationInputError(f"{name} must be numeric, got {type(points2d).__name__}") from None
    if p.ndim == 2 and p.shape[-1] == 2:
        p = p[:, None, :]
    if p.ndim != 3 or p.shape[2] != 2:
        raise TriangulationInputError(
            f"{name} must have shape (n_cams, N, 2), got {np.shape(points2d)}")
    if p.shape[0] != len(rig):
        raise TriangulationInputError(
            f"{name} has {p.shape[0]} cameras but the rig has {len(rig)} ({rig.names})")
    if np.isinf(p).any():
        raise TriangulationInputError(f"{name} has infinite values (use NaN for unseen)")
    p[np.isnan(p).any(axis=2)] = np.nan
    return p


def undistort_normalized_fast(xy_d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Invert OpenCV's distortion by a fixed number of Newton steps, checked.

    The arithmetic of :func:`calib.undistort_normalized` with the distortion
    and its Jacobian sharing their terms and no convergence test per step:
    about a quarter of its cost on a frame's few hundred blobs. Four steps
    from the distorted point reach machine precision for the studio's lenses
    (|k1| < 0.1); where the residual is still above 1e-12 the result is
    recomputed by :func:`calib.undistort_normalized` (NaN where that does not
    converge either).

    Parameters
    ----------
    xy_d : (..., 2) float
        Distorted normalised coordinates.
    dist : (5, ...) float
        ``(k1, k2, p1, p2, k3)``, each broadcasting against ``xy_d[..., 0]``.

    Returns
    -------
    (..., 2) float
        Undistorted normalised coordinates.
    """
    k1, k2, p1, p2, k3 = dist
    xd, yd = xy_d[..., 0], xy_d[..., 1]
    x, y = xd, yd
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for step in range(_NEWTON_STEPS + 1):
            x2, y2, xy = x * x, y * y, x * y
            r2 = x2 + y2
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            ex = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2) - xd
            ey = y * radial + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy - yd
            if step == _NEWTON_STEPS:
                break
            drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            a = radial + 2.0 * x2 * drad + 2.0 * p1 * y + 6.0 * p2 * x
            b = 2.0 * xy * drad + 2.0 * p1 * x + 2.0 * p2 * y
            d = radial + 2.0 * y2 * drad + 6.0 * p1 * y + 2.0 * p2 * x
            det = a * d - b * b
            x = x - (d * ex - b * ey) / det
            y = y - (a * ey - b * ex) / det
    out = np.stack([x, y], axis=-1)
    slow = ~(np.abs(ex) + np.abs(ey) <= 1e-12) & np.isfinite(xd) & np.isfinite(yd)
    if slow.any():
        idx = np.nonzero(slow)
        coef = np.stack([np.broadcast_to(c, slow.shape)[idx] for c in dist])
        out[idx] = undistort_normalized(xy_d[idx], coef)
    return out


def undistort_views(cams: RigArrays, points2d: np.ndarray) -> np.ndarray:
    """Distorted pixels to undistorted normalised coordinates, all cameras at once.

    Parameters
    ----------
    cams : RigArrays
    points2d : (n_cams, N, 2) float, px, NaN = unseen

    Returns
    -------
    (n_cams, N, 2) float
        ``(X/Z, Y/Z)``; NaN where unseen or where the undistortion does not converge.
    """
    K = cams.K
    xd = (points2d[..., 0] - K[:, 0, 2, None]) / K[:, 0, 0, None]
    yd = (points2d[..., 1] - K[:, 1, 2, None]) / K[:, 1, 1, None]
    return undistort_normalized_fast(np.stack([xd, yd], axis=-1), cams.dist)


def _to_cameras(cams: RigArrays, points3d: np.ndarray) -> np.ndarray:
    """World points (N, 3) to every camera's frame, (n_cams, N, 3), one matrix product."""
    n_cams = len(cams.R)
    Xc = (points3d @ cams.R.reshape(3 * n_cams, 3).T).reshape(len(points3d), n_cams, 3)
    return Xc.transpose(1, 0, 2) + cams.t[:, None, :]


def project_views(cams: RigArrays, points3d: np.ndarray) -> np.ndarray:
    """Project points into every camera, with distortion.

    Parameters
    ----------
    cams : RigArrays
    points3d : (N, 3) float, m

    Returns
    -------
    (n_cams, N, 2) float, px
        NaN where a point is at or behind a camera.
    """
    Xc = _to_cameras(cams, points3d)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(z > 0, 1.0 / z, np.nan)
    x = Xc[..., 0] * iz
    y = Xc[..., 1] * iz
    d = distort_normalized(np.stack([x, y], axis=-1), cams.dist)
    fx, fy = cams.K[:, 0, 0, None], cams.K[:, 1, 1, None]
    px = np.stack([fx * d[..., 0] + cams.K[:, 0, 2, None], fy * d[..., 1] + cams.K[:, 1, 2, None]],
                  axis=-1)
    return px


def _solve_sym3(A: np.ndarray, b: np.ndarray):
    """Solve symmetric 3x3 systems in closed form: (N, 3, 3), (N, 3) -> (N, 3), ok (N,)."""
    a00, a01, a02 = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    a11, a12, a22 = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    scale = (a00 + a11 + a22) ** 3
    ok = np.abs(det) > _MIN_DET * scale
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / det, np.nan)
    x0 = (c00 * b[:, 0] + c01 * b[:, 1] + c02 * b[:, 2]) * inv
    x1 = (c01 * b[:, 0] + c11 * b[:, 1] + c12 * b[:, 2]) * inv
    x2 = (c02 * b[:, 0] + c12 * b[:, 1] + c22 * b[:, 2]) * inv
    adj = np.stack([np.stack([c00, c01, c02], -1), np.stack([c01, c11, c12], -1),
                    np.stack([c02, c12, c22], -1)], -2)
    return np.stack([x0, x1, x2], axis=-1), ok, adj * inv[:, None, None]


def _accumulate(j0, j1, w00, w01, w11, e0, e1):
    """Sum over views of the 2-row weighted least-squares systems, component-wise.

    ``j0, j1`` : (n_cams, N, 3) the two rows of each view; ``w00, w01, w11`` :
    (n_cams, N) the symmetric 2x2 weight (0 drops a view); ``e0, e1`` :
    (n_cams, N) the right-hand sides. Returns ``H = sum J^T W J`` (N, 3, 3)
    and ``g = sum J^T W e`` (N, 3). (Explicit products: ``einsum`` and
    batched 2x3 ``matmul`` are several times slower at this size.)
    """
    a0 = w00 * e0 + w01 * e1
    a1 = w01 * e0 + w11 * e1
    g = np.stack([(a0 * j0[..., i] + a1 * j1[..., i]).sum(axis=0) for i in range(3)], axis=-1)
    # W J, row by row: (w00 j0 + w01 j1) and (w01 j0 + w11 j1).
    wj0 = w00[..., None] * j0 + w01[..., None] * j1
    wj1 = w01[..., None] * j0 + w11[..., None] * j1
    H = np.empty((j0.shape[1], 3, 3))
    for i in range(3):
        for k in range(i, 3):
            H[:, i, k] = H[:, k, i] = (j0[..., i] * wj0[..., k] + j1[..., i] * wj1[..., k]).sum(axis=0)
    return H, g


def linear_points(cams: RigArrays, normalized: np.ndarray, weights: np.ndarray | None = None):
    """Linear multi-view triangulation of all points at once.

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
    R, t = cams.R, cams.t
    # Rows x r3 - r1 and y r3 - r2, right-hand sides t1 - x t3 and t2 - y t3.
    r3 = R[:, None, 2, :]
    ax = x[..., None] * r3 - R[:, None, 0, :]
    ay = y[..., None] * r3 - R[:, None, 1, :]
    bx = t[:, None, 0] - x * t[:, None, 2]
    by = t[:, None, 1] - y * t[:, None, 2]
    if x.shape[1] <= _SMALL:  # few points: one batched product has less overhead
        rows = np.concatenate([ax, ay], axis=0).transpose(1, 0, 2)  # (N, 2 n_cams, 3)
        ww = np.concatenate([w, w], axis=0).T[..., None]
        rhs = np.concatenate([bx, by], axis=0).T[..., None]
        wr = rows * ww
        A = wr.transpose(0, 2, 1) @ rows
        b = (wr.transpose(0, 2, 1) @ rhs)[..., 0]
    else:
        A, b = _accumulate(ax, ay, w, np.zeros_like(w), w, bx, by)
    X, ok, _ = _solve_sym3(A, b)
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
    """Gauss-Newton system of the weighted normalised residuals: H (N, 3, 3), g (N, 3)."""
    R = cams.R
    Xc = _to_cameras(cams, X)
    z = Xc[..., 2]
    ok = use & (z > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(ok, 1.0 / z, 0.0)
    x, y = Xc[..., 0] * iz, Xc[..., 1] * iz
    e0 = np.where(ok, normalized[..., 0] - x, 0.0)
    e1 = np.where(ok, normalized[..., 1] - y, 0.0)
    # d(x, y)/dX = iz (r1 - x r3), iz (r2 - y r3).
    r3 = R[:, None, 2, :]
    j0 = iz[..., None] * (R[:, None, 0, :] - x[..., None] * r3)
    j1 = iz[..., None] * (R[:, None, 1, :] - y[..., None] * r3)
    w00, w01, w11 = (np.where(ok, w, 0.0) for w in W)
    return _accumulate(j0, j1, w00, w01, w11, e0, e1)


def _gauss_newton(cams, normalized, X, use, W, iterations, tol_m=1e-7):
    """Refine X by Gauss-Newton on the (pixel-weighted) reprojection error, all points at once."""
    for _ in range(iterations):
        H, g = _normal_equations(cams, normalized, X, use, W)
        dx, ok, _ = _solve_sym3(H, g)
        dx[~ok] = 0.0
        X = X + dx
        if not np.nanmax(np.abs(dx), initial=0.0) > tol_m:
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
    """Re-choose the views of points with an outlier view: best pair of views and its inliers."""
    n_cams = len(cams.names)
    res_norm = np.linalg.norm(points2d - project_views(cams, X), axis=2)
    bad = np.where(used, res_norm, 0.0).max(axis=0) > threshold_px
    bad |= ~np.isfinite(X).all(axis=1) & (used.sum(axis=0) >= 2)
    bad &= used.sum(axis=0) >= 2  # two views that disagree are dropped: which one is wrong is unknown
    idx = np.flatnonzero(bad)
    if not len(idx):
        return used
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
    pred = project_views(cams, Xp).reshape(n_cams, n_pairs, m, 2)
    err = np.linalg.norm(points2d[:, None, idx] - pred, axis=3)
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
    return used


def _solve_block(cams, p, inv_var, refine, iterations, robust, threshold_px, nrm=None):
    """Triangulate one block of points: points, rms, used views, residuals, covariance."""
    if nrm is None:
        nrm = undistort_views(cams, p)
    used = np.isfinite(nrm[..., 0])
    X, _ = linear_points(cams, nrm)
    W = _pixel_metric(cams, nrm, inv_var)
    if refine:
        X = _gauss_newton(cams, nrm, X, used, W, iterations)
    if robust:
        new_used = _robust_views(cams, p, nrm, X, used, threshold_px)
        changed = np.flatnonzero((new_used != used).any(axis=0))
        if len(changed):
            sub = nrm[:, changed]
            Xc, _ = linear_points(cams, sub, new_used[:, changed].astype(np.float64))
            if refine:
                Wc = tuple(w[:, changed] for w in W)
                Xc = _gauss_newton(cams, sub, Xc, new_used[:, changed], Wc, iterations)
            X[changed] = Xc
            used = new_used
    res = p - project_views(cams, X)
    use = used & np.isfinite(res).all(axis=2)
    n = use.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.where(use, (res**2).sum(axis=2), 0.0).sum(axis=0) / n)
    H, _ = _normal_equations(cams, nrm, np.where(np.isnan(X), 0.0, X), use, W)
    _, ok, cov = _solve_sym3(H, np.zeros((len(X), 3)))
    cov[~ok] = np.nan
    return X, rms, use, res, cov


def triangulate_full(rig: Rig, points2d: np.ndarray, *, refine: bool = True, iterations: int = 5,
                     robust: bool = False, threshold_px: float = 2.0,
                     sigma_px: float | np.ndarray = 0.1, _cams: RigArrays | None = None,
                     _normalized: np.ndarray | None = None) -> Triangulation:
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
    try:
        sig = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (n_cams, n))
    except ValueError:
        raise TriangulationInputError(
            f"sigma_px must be a scalar or of shape {(n_cams, n)}, got {np.shape(sigma_px)}") from None
    if not np.all(sig > 0):
        raise TriangulationInputError("sigma_px must be positive")
    if not threshold_px > 0:
        raise TriangulationInputError(f"threshold_px must be positive, got {threshold_px}")
    inv_var = 1.0 / sig**2
    X = np.full((n, 3), np.nan)
    rms = np.full(n, np.nan)
    used = np.zeros((n_cams, n), dtype=bool)
    res = np.full((n_cams, n, 2), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    for s in range(0, n, _BLOCK):  # blocks that fit the cache: 3-4x faster than one pass
        sl = slice(s, s + _BLOCK)
        X[sl], rms[sl], used[:, sl], res[:, sl], cov[sl] = _solve_block(
            cams, p[:, sl], inv_var[:, sl], refine, iterations, robust, threshold_px,
            None if _normalized is None else _normalized[:, sl])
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
    if bad.any():
        log.info("triangulate: %d of %d points not triangulated (%d seen by fewer than 2 cameras)",
                 int(bad.sum()), n, int((status == 1).sum()))
    return Triangulation(points=X, rms_px=rms, n_views=n_views, used=used, residuals_px=res,
                         cov_m2=cov, status=status)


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
