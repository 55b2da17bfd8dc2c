"""The exact image of a sphere under a pinhole: the silhouette cone and its ellipse.

A sphere of radius ``R`` whose centre is at ``C`` in the camera frame is seen
inside the cone of unit directions ``d`` with ``d . C / |C| >= cos(beta)``,
``sin(beta) = R / |C|``. That cone cuts the image plane in an ellipse (the
silhouette). Its centre is *not* the projection of the sphere's centre: it lies
radially outward by ``r_p R^2 / (Z^2 - R^2)`` px, ``r_p`` the distance of the
projected centre from the principal point and ``Z`` the depth. Ideal
(undistorted) pixel coordinates throughout; distortion is applied by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets.errors import SceneError

__all__ = ["SilhouetteEllipse", "perspective_offset_px", "silhouette_boundary", "silhouette_ellipse"]


@dataclass(frozen=True)
class SilhouetteEllipse:
    """Silhouette ellipses of spheres in ideal pixel coordinates.

    Attributes
    ----------
    center : (n, 2) float, px
        Ellipse centres ``(x, y)``.
    semi_axes : (n, 2) float, px
        ``(major, minor)`` semi-axes.
    angle_rad : (n,) float
        Angle of the major axis from the +x axis, radians, in ``(-pi/2, pi/2]``.
    conic : (n, 3, 3) float
        The conic matrix ``Q`` in pixel coordinates: ``[x, y, 1] Q [x, y, 1]^T = 0``
        on the boundary, negative inside.
    """

    center: np.ndarray
    semi_axes: np.ndarray
    angle_rad: np.ndarray
    conic: np.ndarray


def _check(centers_cam: np.ndarray, radius_m: np.ndarray):
    C = np.asarray(centers_cam, dtype=np.float64).reshape(-1, 3)
    R = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), (len(C),))
    dist = np.linalg.norm(C, axis=1)
    if np.any(~(dist > R)):
        raise SceneError("silhouette: the camera centre lies inside or on a sphere")
    return C, R, dist


def silhouette_ellipse(K: np.ndarray, centers_cam: np.ndarray, radius_m: np.ndarray) -> SilhouetteEllipse:
    """Exact silhouette ellipses of spheres.

    Parameters
    ----------
    K : (3, 3) float
        Intrinsic matrix, px.
    centers_cam : (n, 3) float
        Sphere centres in the camera frame, metres. Each sphere must lie wholly
        in front of the camera plane (``Z > R``) for its silhouette to be an ellipse.
    radius_m : (n,) or scalar float
        Sphere radii, metres.

    Returns
    -------
    SilhouetteEllipse
    """
    C, R, dist = _check(centers_cam, radius_m)
    u = C / dist[:, None]
    cos2 = 1.0 - (R / dist) ** 2
    # Normalised-coordinate conic: (x . u)^2 - cos^2(beta) |x|^2 = 0, sign flipped so inside < 0.
    Qn = cos2[:, None, None] * np.eye(3) - u[:, :, None] * u[:, None, :]
    Kinv = np.linalg.inv(K)
    Q = np.einsum("ji,njk,kl->nil", Kinv, Qn, Kinv)  # K^-T Qn K^-1
    A = Q[:, :2, :2]
    b = Q[:, :2, 2]
    c = Q[:, 2, 2]
    Ainv = np.linalg.inv(A)
    center = -np.einsum("nij,nj->ni", Ainv, b)
    k = np.einsum("ni,nij,nj->n", b, Ainv, b) - c  # (x-x0)^T A (x-x0) = k on the boundary
    a11, a12, a22 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
    mean = 0.5 * (a11 + a22)
    half = np.sqrt(0.25 * (a11 - a22) ** 2 + a12**2)
    lam_small, lam_big = mean - half, mean + half  # small eigenvalue <-> major axis
    semi = np.stack([np.sqrt(k / lam_small), np.sqrt(k / lam_big)], axis=1)
    # Eigenvector of the small eigenvalue gives the major-axis direction.
    angle = 0.5 * np.arctan2(-2 * a12, a22 - a11)
    angle = np.where(angle <= -np.pi / 2, angle + np.pi, angle)
    return SilhouetteEllipse(center=center, semi_axes=semi, angle_rad=angle, conic=Q)


def silhouette_boundary(centers_cam: np.ndarray, radius_m: np.ndarray, n_points: int = 24) -> np.ndarray:
    """Points on the silhouette boundary in normalised image coordinates.

    Parameters
    ----------
    centers_cam : (n, 3) float, metres, camera frame.
    radius_m : (n,) or scalar float, metres.
    n_points : int
        Points per sphere, evenly spaced around the cone.

    Returns
    -------
    (n, n_points, 2) float
        ``(X/Z, Y/Z)`` of the tangent rays; NaN where the cone reaches behind
        the camera plane.
    """
    C, R, dist = _check(centers_cam, radius_m)
    u = C / dist[:, None]
    sin_b = R / dist
    cos_b = np.sqrt(1.0 - sin_b**2)
    # Orthonormal basis (e1, e2) perpendicular to u.
    helper = np.where(np.abs(u[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    phi = np.linspace(0.0, 2 * np.pi, n_points, endpoint=False)
    d = (cos_b[:, None, None] * u[:, None, :]
         + sin_b[:, None, None] * (np.cos(phi)[None, :, None] * e1[:, None, :]
                                   + np.sin(phi)[None, :, None] * e2[:, None, :]))
    z = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = d[..., :2] / z[..., None]
    xy[~(z > 1e-6)] = np.nan
    return xy


def perspective_offset_px(r_p: np.ndarray, depth_m: np.ndarray, radius_m: np.ndarray) -> np.ndarray:
    """Radial offset of the silhouette centre from the projected sphere centre.

    Parameters
    ----------
    r_p : (n,) float, px
        Distance of the projected centre from the principal point (ideal pixels,
        square pixels assumed).
    depth_m : (n,) float
        Depth ``Z`` of the sphere centre, metres.
    radius_m : (n,) float
        Sphere radius, metres.

    Returns
    -------
    (n,) float, px, outward from the principal point: ``r_p R^2 / (Z^2 - R^2)``.
    """
    r_p, Z, R = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (r_p, depth_m, radius_m)))
    return r_p * R**2 / (Z**2 - R**2)
