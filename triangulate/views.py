"""The rig as stacked arrays, and the observations' two spaces: distorted pixels and normalised rays.

:class:`RigArrays` holds a rig's cameras stacked for batched use, with the
per-rig quantities the triangulation and the correspondence search reuse
every frame computed once and cached on it (focal lengths, the bases of the
linear and Gauss-Newton normal equations, the seed camera pairs).
:func:`rig_arrays` builds it, once per :class:`calib.Rig` (cached). The
rest moves observations between the spaces: undistortion of distorted
pixels to normalised coordinates (all cameras in one call), and projection
of world points into every camera.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from calib import Rig, undistort_normalized
from mocap.errors import MocapError

__all__ = ["RigArrays", "TriangulationInputError", "check_points2d", "project_views", "rig_arrays",
           "undistort_normalized_fast", "undistort_rows", "undistort_views"]

_NEWTON_STEPS = 3  # Newton steps of the undistortion before its check (3 reach 1e-15 in the studio)

try:
    from triangulate import _solve  # the compiled kernel (triangulate/_solve.c): same arithmetic
except ImportError:  # not built: numpy
    _solve = None


class TriangulationInputError(MocapError):
    """Bad input to triangulation or reconstruction (the message names it)."""


def _einsum_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products over the last axis."""
    return np.einsum("...i,...i->...", a, b)


_dot = getattr(np, "vecdot", _einsum_dot)
"""Dot products over the last axis: ``np.vecdot`` where numpy has it (a sum over a short last
axis costs several times more)."""


def _sym(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetrised outer products of row vectors, ``a b^T + b a^T``: (C, 3), (C, 3) -> (C, 9)."""
    o = a[:, :, None] * b[:, None, :]
    return (o + o.transpose(0, 2, 1)).reshape(len(a), 9)


def _outer(a: np.ndarray) -> np.ndarray:
    """Outer products ``a a^T`` of row vectors: (C, 3) -> (C, 9)."""
    return (a[:, :, None] * a[:, None, :]).reshape(len(a), 9)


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

    The derived quantities (``focal``, ``dlt_basis``, ``gn_basis``,
    ``seed_pairs``, ...) are computed on first use and cached.
    """

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    centers: np.ndarray
    names: list

    @cached_property
    def focal(self) -> np.ndarray:
        """Mean focal length of each camera, (n_cams,) float, px."""
        return 0.5 * (self.K[:, 0, 0] + self.K[:, 1, 1])

    @cached_property
    def R_stacked(self) -> np.ndarray:
        """(3, 3 n_cams) float: every camera's ``R`` side by side, transposed.

        One product with it maps world points into all cameras.
        """
        return self.R.reshape(3 * len(self.R), 3).T.copy()

    @cached_property
    def dlt_basis(self) -> np.ndarray:
        """(4 n_cams, 12) float: the linear triangulation's normal equations as a linear map.

        For a view with weight ``w`` and normalised observation ``(x, y)``,
        the rows ``x r3 - r1``, ``y r3 - r2`` (right-hand sides ``t1 - x t3``,
        ``t2 - y t3``) add to ``[A | b]`` (A flattened, 9 + 3 values)
        ``w (x^2 + y^2) B0 + w x B1 + w y B2 + w B3``, the ``B`` being fixed
        per camera: the rows of this matrix, block by block.
        """
        r1, r2, r3 = self.R[:, 0], self.R[:, 1], self.R[:, 2]
        t1, t2, t3 = self.t[:, 0:1], self.t[:, 1:2], self.t[:, 2:3]
        b0 = np.hstack([_outer(r3), -t3 * r3])
        b1 = np.hstack([-_sym(r1, r3), t1 * r3 + t3 * r1])
        b2 = np.hstack([-_sym(r2, r3), t2 * r3 + t3 * r2])
        b3 = np.hstack([_outer(r1) + _outer(r2), -(t1 * r1 + t2 * r2)])
        return np.concatenate([b0, b1, b2, b3])

    @cached_property
    def gn_basis(self) -> np.ndarray:
        """(9 n_cams, 12) float: the Gauss-Newton normal equations ``[H | g]`` as a linear map.

        ``H`` (flattened) is the product of six per-view coefficient blocks
        with the outer products ``r1 r1^T, r2 r2^T, sym(r1 r2), r3 r3^T,
        sym(r1 r3), sym(r2 r3)``; ``g`` of three more with ``r1, r2, r3``
        (block diagonal).
        """
        r1, r2, r3 = self.R[:, 0], self.R[:, 1], self.R[:, 2]
        h = np.concatenate([_outer(r1), _outer(r2), _sym(r1, r2), _outer(r3), _sym(r1, r3), _sym(r2, r3)])
        g = np.concatenate([r1, r2, r3])
        out = np.zeros((len(h) + len(g), 12))
        out[:len(h), :9] = h
        out[len(h):, 9:] = g
        return out

    @cached_property
    def baselines(self) -> np.ndarray:
        """(n_cams, n_cams, 3) float, m: ``centers[b] - centers[a]`` at ``[a, b]``."""
        return self.centers[None, :, :] - self.centers[:, None, :]

    @cached_property
    def baselines_by_axis(self) -> np.ndarray:
        """(3, n_cams, n_cams) float, m: ``[k, b, a]`` is component k of ``centers[b] - centers[a]``."""
        return np.ascontiguousarray(self.baselines.transpose(2, 1, 0))

    @cached_property
    def seed_pairs(self) -> np.ndarray:
        """(n_cams, n_cams) bool, symmetric: each camera and its partner nearest 90 degrees."""
        axis = self.R[:, 2, :]  # optical axes, world frame
        cos = np.abs(axis @ axis.T)
        np.fill_diagonal(cos, np.inf)
        best = np.argmin(cos, axis=1)
        pair = np.zeros(cos.shape, dtype=bool)
        pair[np.arange(len(best)), best] = True
        return pair | pair.T

    @cached_property
    def kernel_params(self) -> np.ndarray:
        """(n_cams, 21) float: R (9), t, fx, fy, cx, cy, k1, k2, p1, p2, k3 of each camera.

        The layout the compiled kernel :mod:`triangulate._solve` reads.
        """
        K = self.K
        return np.ascontiguousarray(np.column_stack([
            self.R.reshape(-1, 9), self.t, K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2],
            self.dist[:, :, 0].T]), dtype=np.float64)

    @cached_property
    def name_strings(self):
        """The camera names as the string array a pandas DataFrame makes of them (its column's array)."""
        import pandas as pd

        return pd.DataFrame({"camera": np.asarray(self.names, dtype=object)})["camera"].array

    @cached_property
    def match_params(self) -> tuple:
        """R, t, centers, focal, dlt_basis, seed_pairs as the kernel :mod:`triangulate._match` reads them."""
        f8 = np.float64
        return (np.ascontiguousarray(self.R, f8), np.ascontiguousarray(self.t, f8),
                np.ascontiguousarray(self.centers, f8), np.ascontiguousarray(self.focal, f8),
                np.ascontiguousarray(self.dlt_basis, f8), np.ascontiguousarray(self.seed_pairs, np.bool_))

    def take(self, idx: np.ndarray) -> "RigArrays":
        """The cameras ``idx`` (in that order)."""
        return RigArrays(self.R[idx], self.t[idx], self.K[idx], self.dist[:, idx],
                         self.centers[idx], [self.names[i] for i in idx])


_CACHE: "weakref.WeakKeyDictionary[Rig, RigArrays]" = weakref.WeakKeyDictionary()


def rig_arrays(rig: Rig) -> RigArrays:
    """Stack a rig's cameras into :class:`RigArrays` (once per rig object: the result is cached).

    Raises
    ------
    TriangulationInputError
        If ``rig`` is not a :class:`calib.Rig`. (A camera with NaN or infinite
        parameters cannot be built: :class:`calib.Camera` rejects it.)
    """
    if not isinstance(rig, Rig):
        raise TriangulationInputError(f"rig must be a calib.Rig, got {type(rig).__name__}")
    try:
        return _CACHE[rig]
    except (KeyError, TypeError):
        pass
    cams = rig.cameras
    R = np.stack([c.R for c in cams])
    t = np.stack([c.t for c in cams])
    K = np.stack([c.K for c in cams])
    dist = np.stack([c.dist for c in cams]).T[:, :, None].copy()
    centers = -np.einsum("cji,cj->ci", R, t)
    out = RigArrays(R, t, K, dist, centers, list(rig.names))
    try:
        _CACHE[rig] = out
    except TypeError:  # a rig that cannot be weakly referenced: not cached
        pass
    return out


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
    # A view with one NaN coordinate is unseen: both NaN (copyto: half the cost of a masked store).
    np.copyto(p[..., 0], np.nan, where=np.isnan(p[..., 1]))
    np.copyto(p[..., 1], np.nan, where=np.isnan(p[..., 0]))
    return p


def undistort_normalized_fast(xy_d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Invert OpenCV's distortion by a fixed number of Newton steps, checked.

    The arithmetic of :func:`calib.undistort_normalized` with the distortion
    and its Jacobian sharing their terms and no convergence test per step:
    about a quarter of its cost on a frame's few hundred blobs. Three steps
    from the distorted point reach machine precision for the studio's lenses
    (|k1| < 0.1, over the whole image: error below 4e-16); where the
    residual is still above 1e-12 the result is recomputed by
    :func:`calib.undistort_normalized` (NaN where that does not converge either).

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
    tp1, tp2, sp1, sp2, tk2, hk3 = 2.0 * p1, 2.0 * p2, 6.0 * p1, 6.0 * p2, 2.0 * k2, 3.0 * k3
    xd, yd = xy_d[..., 0], xy_d[..., 1]
    x, y = xd, yd
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for step in range(_NEWTON_STEPS + 1):
            x2, y2, xy = x * x, y * y, x * y
            r2 = x2 + y2
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            ex = x * radial + tp1 * xy + p2 * r2 + tp2 * x2 - xd
            ey = y * radial + p1 * r2 + tp1 * y2 + tp2 * xy - yd
            if step == _NEWTON_STEPS:
                break
            drad2 = 2.0 * (k1 + r2 * (tk2 + hk3 * r2))
            a = radial + x2 * drad2 + tp1 * y + sp2 * x
            b = xy * drad2 + tp1 * x + tp2 * y
            d = radial + y2 * drad2 + sp1 * y + tp2 * x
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
    if _solve is not None and points2d.size:
        p = np.ascontiguousarray(points2d, dtype=np.float64)
        out = np.empty(p.shape)
        slow = np.empty(p.shape[:2], dtype=bool)
        if _solve.undistort(cams.kernel_params, p, out, slow):
            c, i = np.nonzero(slow)
            out[c, i] = _undistort_again(cams, c, p[c, i])
        return out
    K = cams.K
    xd = (points2d[..., 0] - K[:, 0, 2, None]) / K[:, 0, 0, None]
    yd = (points2d[..., 1] - K[:, 1, 2, None]) / K[:, 1, 1, None]
    return undistort_normalized_fast(np.stack([xd, yd], axis=-1), cams.dist)


def _undistort_again(cams: RigArrays, cam: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The kernel's unconverged observations by :func:`calib.undistort_normalized` (NaN if it fails too).

    ``cam`` (M,) int, ``xy`` (M, 2) px; as :func:`undistort_normalized_fast` does for its own.
    """
    K = np.take(cams.K, cam, axis=0)
    xd = np.column_stack([(xy[:, 0] - K[:, 0, 2]) / K[:, 0, 0], (xy[:, 1] - K[:, 1, 2]) / K[:, 1, 1]])
    return undistort_normalized(xd, cams.dist[:, cam, 0])


def undistort_rows(cams: RigArrays, cam: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Distorted pixels of mixed cameras to normalised coordinates.

    Parameters
    ----------
    cams : RigArrays
    cam : (M,) int
        Camera index of each observation.
    xy : (M, 2) float, px

    Returns
    -------
    (M, 2) float
        Undistorted normalised coordinates; NaN where ``xy`` is NaN or the undistortion fails.
    """
    if _solve is not None and len(cam):
        cam_i = np.ascontiguousarray(cam, dtype=np.int64)
        xy_c = np.ascontiguousarray(xy, dtype=np.float64)
        out = np.empty((len(cam_i), 2))
        slow = np.empty(len(cam_i), dtype=np.uint8)
        if _solve.undistort_rows(cams.kernel_params, cam_i, xy_c, out, slow):
            i = np.flatnonzero(slow)
            out[i] = _undistort_again(cams, cam_i[i], xy_c[i])
        return out
    K = np.take(cams.K, cam, axis=0)
    xd = (xy[:, 0] - K[:, 0, 2]) / K[:, 0, 0]
    yd = (xy[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    return undistort_normalized_fast(np.stack([xd, yd], axis=-1), cams.dist[:, cam, 0])


def _to_cameras(cams: RigArrays, points3d: np.ndarray) -> np.ndarray:
    """World points (N, 3) to every camera's frame, (n_cams, N, 3), one matrix product."""
    n_cams = len(cams.R)
    Xc = (points3d @ cams.R_stacked).reshape(len(points3d), n_cams, 3)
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
    # calib.distort_normalized's arithmetic, written into the pixel array directly.
    k1, k2, p1, p2, k3 = cams.dist
    x2 = x * x
    y2 = y * y
    xy2 = 2.0 * x * y
    r2 = x2 + y2
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    K = cams.K
    px = np.empty(x.shape + (2,))
    px[..., 0] = K[:, 0, 0, None] * (x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x2)) + K[:, 0, 2, None]
    px[..., 1] = K[:, 1, 1, None] * (y * radial + p1 * (r2 + 2.0 * y2) + p2 * xy2) + K[:, 1, 2, None]
    return px
