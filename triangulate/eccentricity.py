"""The sphere's perspective eccentricity: the image centre is not the projected centre.

A sphere of radius ``R`` at camera-frame ``(X, Y, Z)`` images as an ellipse
centred on ``(X/Z, Y/Z) Z^2 / (Z^2 - R^2)`` in normalised coordinates: radially
outward of the projected centre ``(X/Z, Y/Z)`` by the factor ``R^2 / (Z^2 - R^2)``,
``r_p R^2 / (Z^2 - R^2)`` px for a projected centre ``r_p`` px from the
principal point (:func:`datasets.silhouette.perspective_offset_px`). An
estimator of the ellipse's centre (ellipse and circle fits, the
two-hypothesis fit) triangulates a point slightly off the sphere's centre.
After a first triangulation the offset of every view is known; removing it
and triangulating again leaves an error of second order in the offset.

It matters where ``r_p R^2 / Z^2`` approaches the centre's noise: in the
default studio (25 mm markers, 3-6 m, f = 1200 px) it is at most 0.01 px; at
1.5 m with a wide lens and 40 mm markers it passes 0.2 px (see
``benchmarks/bench_triangulate.py``).
"""

from __future__ import annotations

import numpy as np

from calib import Rig, distort_normalized
from triangulate.linear import (
    RigArrays,
    Triangulation,
    TriangulationInputError,
    _to_cameras,
    check_points2d,
    rig_arrays,
    triangulate_full,
)

__all__ = ["correct_eccentricity", "eccentricity_px", "triangulate_spheres"]


def _radius(radius_m, n: int) -> np.ndarray:
    try:
        r = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), (n,))
    except ValueError:
        raise TriangulationInputError(
            f"radius_m must be a scalar or of shape ({n},), got {np.shape(radius_m)}") from None
    if not np.all(r[np.isfinite(r)] > 0):
        raise TriangulationInputError("radius_m must be positive")
    return r


def eccentricity_px(cams: RigArrays, points3d: np.ndarray, radius_m) -> np.ndarray:
    """Image-centre minus projected-centre of spheres, in distorted pixels.

    Parameters
    ----------
    cams : RigArrays
    points3d : (N, 3) float, m
        Sphere centres, world frame.
    radius_m : float or (N,) float, m
        Sphere radii.

    Returns
    -------
    (n_cams, N, 2) float, px
        The offset in every camera (the ellipse's centre, distorted, minus the
        projected centre, distorted); NaN where a sphere is not wholly in
        front of a camera.
    """
    X = np.asarray(points3d, dtype=np.float64)
    R = _radius(radius_m, len(X))
    Xc = _to_cameras(cams, np.nan_to_num(X))
    z = Xc[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        xn = Xc[..., :2] / z[..., None]
        k = R[None] ** 2 / (z**2 - R[None] ** 2)
    k = np.where(z > R[None], k, np.nan)
    K = cams.K
    f = np.stack([K[:, 0, 0], K[:, 1, 1]], axis=-1)[:, None, :]
    ell = distort_normalized(xn * (1.0 + k[..., None]), cams.dist)
    proj = distort_normalized(xn, cams.dist)
    out = (ell - proj) * f
    out[:, ~np.isfinite(X).all(axis=1)] = np.nan
    return out


def correct_eccentricity(rig: Rig, points2d: np.ndarray, points3d: np.ndarray, radius_m,
                         _cams: RigArrays | None = None) -> np.ndarray:
    """Move image centres of spheres onto their projected centres.

    Parameters
    ----------
    rig : Rig
    points2d : (n_cams, N, 2) float, px
        Measured centres of the sphere images (ellipse centres), NaN = unseen.
    points3d : (N, 3) float, m
        A first estimate of the sphere centres (from ``points2d``).
    radius_m : float or (N,) float, m
        Sphere radii.

    Returns
    -------
    (n_cams, N, 2) float, px
        ``points2d`` less the eccentricity of each view at ``points3d``;
        unchanged where ``points3d`` is NaN.
    """
    cams = rig_arrays(rig) if _cams is None else _cams
    p = check_points2d(rig, points2d)
    X = np.asarray(points3d, dtype=np.float64)
    if X.shape != (p.shape[1], 3):
        raise TriangulationInputError(f"points3d must have shape {(p.shape[1], 3)}, got {X.shape}")
    off = eccentricity_px(cams, X, radius_m)
    return p - np.nan_to_num(off)


def triangulate_spheres(rig: Rig, points2d: np.ndarray, radius_m, *, iterations: int = 1,
                        **options) -> Triangulation:
    """Triangulate sphere centres from the centres of their images.

    Triangulate, remove each view's eccentricity at the point found, and
    triangulate again (``iterations`` times; one leaves a residual of second
    order in the offset, about 1e-4 of it).

    Parameters
    ----------
    rig : Rig
    points2d : (n_cams, N, 2) float, px
        Centres of the spheres' image ellipses, NaN = unseen.
    radius_m : float or (N,) float, m
        Sphere radii.
    iterations : int
        Corrections after the first triangulation.
    **options
        Passed to :func:`triangulate.triangulate_full`. With ``robust=True``
        the views kept by the first solution are kept.

    Returns
    -------
    Triangulation

    Examples
    --------
    >>> from datasets.rigs import default_studio
    >>> rig = default_studio()
    >>> cams = rig_arrays(rig)
    >>> X = np.array([[0.8, 0.6, 0.3]])
    >>> ellipse_centres = rig.project(X) + eccentricity_px(cams, X, 0.02)
    >>> plain = triangulate_full(rig, ellipse_centres).points
    >>> fixed = triangulate_spheres(rig, ellipse_centres, 0.02).points
    >>> bool(np.abs(fixed - X).max() < 1e-3 * np.abs(plain - X).max())
    True
    """
    cams = rig_arrays(rig)
    p = check_points2d(rig, points2d)
    tri = triangulate_full(rig, p, _cams=cams, **options)
    options = {k: v for k, v in options.items() if k != "robust"}
    for _ in range(int(iterations)):
        q = correct_eccentricity(rig, np.where(tri.used[..., None], p, np.nan), tri.points, radius_m,
                                 _cams=cams)
        tri = triangulate_full(rig, q, _cams=cams, **options)
    return tri
