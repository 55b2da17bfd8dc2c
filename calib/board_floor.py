"""The floor from a board lying on it: its geometry, and the floor for a calibration made before.

:func:`floor_from_board` is the floor world's pose of a board lying face up
at its origin, :func:`floor_from_poses` the floor under a board's poses in a
few still frames (their mean; :func:`calib.calibrate_board` with ``world=
"floor"`` uses it). :func:`board_floor` moves a calibration made before (a
wand's, a board's) onto the floor under a board lying on it:

the board lies still, face up, in a few frames of a take; every calibrated
camera that sees it gives its corners. One board pose is fitted to all of them
(every camera, every frame: the frames average their noise): a PnP start from
the camera that sees the most corners, then a robust least-squares fit of the
pose's six parameters to the corners' pixels with the cameras held. The floor
world is then :func:`floor_from_board`'s: z up, the origin
under the board's origin, x along its columns, the printed face
``thickness_m`` above the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calib.board import Charuco, Chessboard
from calib.board_corners import BoardCalibrationError, board_object_points, check_corners
from calib.floor import transform_rig
from calib.rig import Rig

__all__ = ["BoardFloor", "board_floor", "floor_from_board", "floor_from_poses"]

_MIN_CORNERS = 6


@dataclass(frozen=True, eq=False)
class BoardFloor:
    """The floor a board lying on it gives.

    Attributes
    ----------
    floor_from_world : (4, 4) float
        The calibration's world into the floor's (``X_floor = R X + t``), metres.
    world_from_board : (4, 4) float
        The board's pose in the calibration's world, metres.
    rms_px : dict of str to float
        Each camera's reprojection RMS of the board's corners, px.
    n_corners : dict of str to int
        Corners of each camera used.
    camera_heights_m : dict of str to float
        Each camera centre's height above the floor, metres.
    """

    floor_from_world: np.ndarray
    world_from_board: np.ndarray
    rms_px: dict[str, float]
    n_corners: dict[str, int]
    camera_heights_m: dict[str, float]


def floor_from_board(thickness_m: float = 0.0) -> np.ndarray:
    """The floor world's pose of a board lying face up at its origin, ``(4, 4)`` float, metres.

    The board's z (into the board) points down, its y (down the rows) along
    the floor's -y, its x along the floor's x; the printed face
    ``thickness_m`` above the floor.
    """
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = thickness_m
    return T


def floor_from_poses(world_from_board, thickness_m: float = 0.0) -> tuple[np.ndarray, tuple[float, float]]:
    """The floor under a board lying still in several frames: their mean pose's.

    Parameters
    ----------
    world_from_board : sequence of (4, 4) float
        The board's poses in the calibration's world, metres.
    thickness_m : float
        Height of the printed face above the floor, metres.

    Returns
    -------
    floor_from_world : (4, 4) float
        The calibration's world into the floor's, metres.
    spread : (float, float)
        The largest rotation (degrees) and shift (mm) of a pose from the mean.
    """
    Ts = np.asarray(world_from_board, dtype=np.float64).reshape(-1, 4, 4)
    U, _, Vt = np.linalg.svd(Ts[:, :3, :3].sum(axis=0))  # chordal mean rotation
    mean = np.eye(4)
    mean[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    mean[:3, 3] = Ts[:, :3, 3].mean(axis=0)
    rot = max(float(np.degrees(Rotation.from_matrix(mean[:3, :3].T @ T[:3, :3]).magnitude())) for T in Ts)
    mm = float(1e3 * np.linalg.norm(Ts[:, :3, 3] - mean[:3, 3], axis=1).max())
    return floor_from_board(thickness_m) @ np.linalg.inv(mean), (rot, mm)


def _pose_matrix(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix()
    T[:3, 3] = p[3:]
    return T


def board_floor(rig: Rig, corners: pd.DataFrame, board: Chessboard | Charuco, *,
                frames=None, thickness_m: float = 0.0) -> tuple[Rig, BoardFloor]:
    """Move a calibration's world onto the floor under a board lying still on it.

    Parameters
    ----------
    rig : Rig
        The calibration (any world).
    corners : pandas.DataFrame
        The board's corners (``frame, camera, corner_id, x, y``; px) in frames
        where it lies still, face up, on the floor.
    board : Chessboard or Charuco
    frames : sequence of int, optional
        The frames to use (default every frame of ``corners``).
    thickness_m : float
        Height of the printed face above the floor, metres.

    Returns
    -------
    rig : Rig
        Every camera in the floor's world.
    floor : BoardFloor

    Raises
    ------
    BoardCalibrationError
        A malformed table, no camera with enough corners, or a fit that puts
        a camera below the floor (the board face down, or the wrong board).
    """
    names = [c.name for c in rig]
    obj = board_object_points(board)
    df = check_corners(corners, names, len(obj))
    if frames is not None:
        df = df[df["frame"].isin(list(frames))]
    if not 0.0 <= thickness_m < 0.5:
        raise BoardCalibrationError(f"thickness_m must be in [0, 0.5) m, got {thickness_m}")
    views = [(rig[cam], g) for cam, g in df.groupby("camera", sort=True) if len(g) >= _MIN_CORNERS]
    if not views:
        raise BoardCalibrationError(f"no camera sees >= {_MIN_CORNERS} corners of the board in the "
                                    f"floor frames ({df['frame'].nunique()} frames with corners)")
    cam0, g0 = max(views, key=lambda v: len(v[1]))
    first = g0[g0["frame"] == g0["frame"].iloc[0]]
    ok, rvec, tvec = cv2.solvePnP(obj[first["corner_id"].to_numpy()], first[["x", "y"]].to_numpy(np.float64),
                                  cam0.K, cam0.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise BoardCalibrationError(f"camera {cam0.name!r}: no board pose from its corners (PnP failed)")
    cam_from_board = np.eye(4)
    cam_from_board[:3, :3] = cv2.Rodrigues(rvec)[0]
    cam_from_board[:3, 3] = tvec.ravel()
    W0 = cam0.world_from_cam @ cam_from_board
    p0 = np.concatenate([Rotation.from_matrix(W0[:3, :3]).as_rotvec(), W0[:3, 3]])
    data = [(c, obj[g["corner_id"].to_numpy()], g[["x", "y"]].to_numpy(np.float64)) for c, g in views]

    def residuals(p):
        T = _pose_matrix(p)
        return np.concatenate([(c.project(P @ T[:3, :3].T + T[:3, 3]) - uv).ravel() for c, P, uv in data])

    sol = least_squares(residuals, p0, loss="soft_l1", f_scale=1.0, x_scale="jac")
    W = _pose_matrix(sol.x)
    rms, n = {}, {}
    for c, P, uv in data:
        r = c.project(P @ W[:3, :3].T + W[:3, 3]) - uv
        rms[c.name] = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
        n[c.name] = len(uv)
    floor_from_world = floor_from_board(thickness_m) @ np.linalg.inv(W)
    moved = transform_rig(rig, floor_from_world)
    heights = {c.name: float(c.center[2]) for c in moved}
    below = [k for k, h in heights.items() if k in n and h < 0]
    if below:
        raise BoardCalibrationError(f"camera(s) {below} would be below the floor: is the board lying "
                                    "face up?")
    return moved, BoardFloor(floor_from_world, W, rms, n, heights)
