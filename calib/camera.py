"""The camera model every stage trusts: OpenCV's pinhole with 5 distortion terms.

Conventions (docs/conventions.md):

- pixels: x = column, y = row, the centre of the top-left pixel is (0, 0);
- extrinsics are camera-from-world, ``X_cam = R @ X_world + t`` in metres;
- the camera frame is x right, y down, z forward (Rerun's RDF);
- distortion is OpenCV's ``(k1, k2, p1, p2, k3)`` applied to normalised
  coordinates ``(X/Z, Y/Z)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from calib.errors import CameraModelError
from calib.limits import check_camera_name, check_camera_values, check_size

__all__ = ["Camera", "distort_normalized", "undistort_normalized"]

_UNDISTORT_ITERATIONS = 20
_UNDISTORT_TOL = 1e-14


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV's radial-tangential distortion to normalised coordinates.

    Parameters
    ----------
    xy : (..., 2) float
        Undistorted normalised coordinates ``(X/Z, Y/Z)``, no unit.
    dist : (5,) float
        ``(k1, k2, p1, p2, k3)``.

    Returns
    -------
    (..., 2) float
        Distorted normalised coordinates.
    """
    k1, k2, p1, p2, k3 = dist
    x = xy[..., 0]
    y = xy[..., 1]
    x2 = x * x
    y2 = y * y
    xy2 = 2.0 * x * y
    r2 = x2 + y2
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x2)
    yd = y * radial + p1 * (r2 + 2.0 * y2) + p2 * xy2
    return np.stack([xd, yd], axis=-1)


def _distortion_jacobian(x: np.ndarray, y: np.ndarray, dist: np.ndarray):
    """Partial derivatives of the distorted coordinates (element-wise arrays)."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    dxd_dx = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
    dxd_dy = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dx = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dy = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
    return dxd_dx, dxd_dy, dyd_dx, dyd_dy


def undistort_normalized(xy_d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton's method, vectorised.

    Unlike ``cv2.undistortPoints`` (a fixed number of fixed-point steps), this
    converges to machine precision over the whole image of a mildly distorted
    lens.

    Parameters
    ----------
    xy_d : (..., 2) float
        Distorted normalised coordinates.
    dist : (5,) float
        ``(k1, k2, p1, p2, k3)``.

    Returns
    -------
    (..., 2) float
        Undistorted normalised coordinates; NaN where Newton's method did not
        converge (far outside the lens's valid field).
    """
    xy_d = np.asarray(xy_d, dtype=np.float64)
    if not np.any(dist):
        return xy_d.copy()
    x = xy_d[..., 0].copy()
    y = xy_d[..., 1].copy()
    for _ in range(_UNDISTORT_ITERATIONS):
        est = distort_normalized(np.stack([x, y], axis=-1), dist)
        ex = est[..., 0] - xy_d[..., 0]
        ey = est[..., 1] - xy_d[..., 1]
        a, b, c, d = _distortion_jacobian(x, y, dist)
        det = a * d - b * c
        dx = (d * ex - b * ey) / det
        dy = (a * ey - c * ex) / det
        x -= dx
        y -= dy
        if np.nanmax(np.abs(dx) + np.abs(dy), initial=0.0) < _UNDISTORT_TOL:
            break
    out = np.stack([x, y], axis=-1)
    resid = np.abs(distort_normalized(out, dist) - xy_d).sum(axis=-1)
    out[~(resid < 1e-9)] = np.nan
    return out


def _as_points(points: np.ndarray, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise CameraModelError(
            f"{name} must have shape (N, {dim}), got {np.shape(points)}"
        )
    return arr


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera: OpenCV pinhole, 5 distortion terms, pose.

    Parameters
    ----------
    name : str
        Camera name, unique within a rig; also a folder name, so 1 to 64 ASCII
        letters, digits, ``_``, ``-``, ``.``, not starting with ``.``, no ``..``.
    size : (int, int)
        Image ``(width, height)`` in px, each in ``[1, 65535]``; floats with an
        integral value are accepted, booleans are not.
    K : (3, 3) float
        Intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in px. No skew;
        ``fx``, ``fy`` in ``[1e-3, 1e6]``; ``cx`` in ``[-2 w, 3 w]``, ``cy`` in
        ``[-2 h, 3 h]``.
    dist : (5,) float
        Distortion ``(k1, k2, p1, p2, k3)``: ``|k| <= 1e3``, ``|p| <= 1``.
    R : (3, 3) float
        Rotation camera-from-world.
    t : (3,) float
        Translation camera-from-world, metres: ``X_cam = R @ X_world + t``;
        ``|t| <= 1e4`` m.

    Raises
    ------
    CameraModelError
        For an unsafe name, any field of the wrong shape, non-finite values,
        skew, ``R`` not a proper rotation, or a value outside the plausible
        ranges of :mod:`calib.limits` (the message names the camera, the
        field, the value and the range).

    Examples
    --------
    >>> cam = Camera.look_at("cam0", (1280, 1024), focal_px=1200.0,
    ...                      position=(4.5, 0.0, 2.6), target=(0.0, 0.0, 1.0))
    >>> cam.project([[0.0, 0.0, 1.0]]).round(6)
    array([[639.5, 511.5]])
    """

    name: str
    size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        check_camera_name(self.name)
        where = f"camera {self.name!r}"
        object.__setattr__(self, "size", check_size(self.size, where))
        for fname, shape in (("K", (3, 3)), ("dist", (5,)), ("R", (3, 3)), ("t", (3,))):
            try:
                value = np.asarray(getattr(self, fname), dtype=np.float64)
            except (TypeError, ValueError):
                raise CameraModelError(f"{where}: {fname} is not numeric") from None
            if value.shape != shape:
                raise CameraModelError(
                    f"{where}: {fname} must have shape {shape}, got {value.shape}"
                )
            if not np.all(np.isfinite(value)):
                raise CameraModelError(f"{where}: {fname} has non-finite values")
            object.__setattr__(self, fname, _readonly(value))
        check_camera_values(self.size, self.K, self.dist, self.R, self.t, where)

    # ------------------------------------------------------------------ construction
    @classmethod
    def look_at(
        cls,
        name: str,
        size: tuple[int, int],
        focal_px: float,
        position: Sequence[float],
        target: Sequence[float],
        up: Sequence[float] = (0.0, 0.0, 1.0),
        dist: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0),
        principal_point: Sequence[float] | None = None,
    ) -> "Camera":
        """Build a camera at ``position`` whose optical axis passes through ``target``.

        Parameters
        ----------
        name : str
            Camera name.
        size : (int, int)
            Image ``(width, height)`` in px.
        focal_px : float
            Focal length in px (square pixels).
        position, target : (3,) float
            Camera centre and aim point in world coordinates, metres.
        up : (3,) float
            World direction that appears up in the image (default world z).
        dist : (5,) float
            Distortion ``(k1, k2, p1, p2, k3)``.
        principal_point : (2,) float, optional
            ``(cx, cy)`` in px; default the image centre ``((w-1)/2, (h-1)/2)``.

        Raises
        ------
        CameraModelError
            If target equals position or the view direction is parallel to ``up``.
        """
        c = np.asarray(position, dtype=np.float64)
        forward = np.asarray(target, dtype=np.float64) - c
        norm = np.linalg.norm(forward)
        if not norm > 0:
            raise CameraModelError(f"camera {name!r}: target equals position")
        z = forward / norm
        x = np.cross(z, np.asarray(up, dtype=np.float64))  # right = forward x up
        if np.linalg.norm(x) < 1e-9:
            raise CameraModelError(f"camera {name!r}: view direction is parallel to up")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)  # down
        R = np.stack([x, y, z])
        w, h = size
        cx, cy = principal_point if principal_point is not None else ((w - 1) / 2, (h - 1) / 2)
        K = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
        return cls(name=name, size=size, K=K, dist=np.asarray(dist, dtype=float), R=R, t=-R @ c)

    def replace(self, **changes) -> "Camera":
        """Return a copy with some fields changed (validated again)."""
        fields = dict(name=self.name, size=self.size, K=self.K, dist=self.dist, R=self.R, t=self.t)
        fields.update(changes)
        return Camera(**fields)

    # ------------------------------------------------------------------ properties
    @property
    def width(self) -> int:
        """Image width in px."""
        return self.size[0]

    @property
    def height(self) -> int:
        """Image height in px."""
        return self.size[1]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, (3,) float, metres."""
        return -self.R.T @ self.t

    @property
    def cam_from_world(self) -> np.ndarray:
        """(4, 4) float homogeneous transform, camera-from-world."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def world_from_cam(self) -> np.ndarray:
        """(4, 4) float homogeneous transform, world-from-camera."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = self.center
        return T

    @property
    def rvec(self) -> np.ndarray:
        """Rodrigues vector of ``R``, (3,) float, radians."""
        # Not cv2.Rodrigues: within ~1e-5 rad of a half turn it snaps the angle
        # to pi, losing up to 1e-5 rad; scipy's quaternion route stays ~1e-15.
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.R).as_rotvec()

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view of the pinhole, degrees (distortion ignored)."""
        w, h = self.size
        fx, fy = self.K[0, 0], self.K[1, 1]
        return (
            float(np.degrees(2 * np.arctan(w / (2 * fx)))),
            float(np.degrees(2 * np.arctan(h / (2 * fy)))),
        )

    # ------------------------------------------------------------------ geometry
    def to_camera(self, points3d: np.ndarray) -> np.ndarray:
        """World points to the camera frame.

        Parameters
        ----------
        points3d : (N, 3) float, metres, world frame.

        Returns
        -------
        (N, 3) float, metres, camera frame (x right, y down, z forward).
        """
        p = _as_points(points3d, 3, "points3d")
        return p @ self.R.T + self.t

    def normalized_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Apply distortion and ``K`` to normalised coordinates: (N, 2) -> (N, 2) px."""
        xy = _as_points(xy, 2, "xy")
        d = distort_normalized(xy, self.dist)
        K = self.K
        return np.stack([K[0, 0] * d[:, 0] + K[0, 2], K[1, 1] * d[:, 1] + K[1, 2]], axis=-1)

    def pixels_to_normalized(self, points2d: np.ndarray) -> np.ndarray:
        """Remove ``K`` and distortion: (N, 2) px -> (N, 2) undistorted normalised coordinates."""
        p = _as_points(points2d, 2, "points2d")
        K = self.K
        xy_d = np.stack([(p[:, 0] - K[0, 2]) / K[0, 0], (p[:, 1] - K[1, 2]) / K[1, 1]], axis=-1)
        return undistort_normalized(xy_d, self.dist)

    def project(self, points3d: np.ndarray) -> np.ndarray:
        """Project world points to distorted pixel coordinates.

        Parameters
        ----------
        points3d : (N, 3) float
            World points, metres.

        Returns
        -------
        (N, 2) float
            Pixel coordinates ``(x, y)``; NaN for points at or behind the
            camera plane (``Z <= 0``), where OpenCV would return a mirrored
            point.
        """
        pc = self.to_camera(points3d)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[:, :2] / z[:, None]
        xy[~(z > 0)] = np.nan
        return self.normalized_to_pixels(xy)

    def undistort_points(self, points2d: np.ndarray, normalized: bool = False) -> np.ndarray:
        """Remove lens distortion from pixel coordinates.

        Parameters
        ----------
        points2d : (N, 2) float
            Distorted pixel coordinates.
        normalized : bool
            If True return normalised coordinates ``(X/Z, Y/Z)``; otherwise
            ideal (undistorted) pixel coordinates ``K @ (X/Z, Y/Z, 1)``.

        Returns
        -------
        (N, 2) float
        """
        xy = self.pixels_to_normalized(points2d)
        if normalized:
            return xy
        K = self.K
        return np.stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], axis=-1)

    def pixel_rays(self, points2d: np.ndarray, frame: str = "world") -> np.ndarray:
        """Unit ray directions through pixel positions.

        Parameters
        ----------
        points2d : (N, 2) float
            Distorted pixel coordinates.
        frame : {"world", "camera"}
            Frame of the returned directions. Rays start at :attr:`center`.

        Returns
        -------
        (N, 3) float
            Unit direction vectors.
        """
        xy = self.pixels_to_normalized(points2d)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        if frame == "camera":
            return d
        if frame != "world":
            raise CameraModelError(f"frame must be 'world' or 'camera', got {frame!r}")
        return d @ self.R

    def in_image(self, points2d: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Whether pixel positions lie inside the image, (N,) bool.

        The image spans ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``; ``margin_px``
        shrinks it on every side.
        """
        p = _as_points(points2d, 2, "points2d")
        w, h = self.size
        lo = -0.5 + margin_px
        return (
            (p[:, 0] >= lo) & (p[:, 1] >= lo)
            & (p[:, 0] <= w - 0.5 - margin_px) & (p[:, 1] <= h - 0.5 - margin_px)
        )

    def __repr__(self) -> str:
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        c = self.center
        return (
            f"Camera({self.name!r}, size={self.size}, f=({fx:.1f}, {fy:.1f}) px, "
            f"c=({cx:.1f}, {cy:.1f}) px, centre=({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m)"
        )
