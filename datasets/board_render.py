"""A calibration board (ChArUco or chessboard) rendered into the cameras of a rig, with truth.

The board is a plane textured with its printed image. Its frame is OpenCV's:
origin at the printed board's top-left outer corner (ChArUco) or at the first
inner corner (chessboard), x along the columns, y down the rows, z into the
board, so the printed face looks towards the board's -z. Every image pixel is
rendered by the inverse map: each of its ``supersample**2`` sample points is
undistorted and back-projected to a ray, the ray meets the board plane (an
inverse homography in normalised coordinates), the texture is sampled there
(``cv2.remap``), and the samples are averaged; the image is then blurred and
given sensor noise. The true corner pixels are the board's chessboard corners
projected with the same camera model (:meth:`calib.Camera.project`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import pandas as pd

from calib.board import Charuco, Chessboard
from calib.board_corners import board_object_points
from calib.camera import Camera
from datasets.errors import SceneError

__all__ = ["BoardScene", "board_texture", "floor_board_pose", "render_board", "wave_board"]

log = logging.getLogger(__name__)

_MARGIN_SQUARES = 0.5  # white border printed around the board, in squares
_FACING_COS = np.cos(np.radians(80.0))  # a camera sees the printed face below this obliquity


@dataclass(frozen=True)
class _Texture:
    image: np.ndarray  # (h, w) uint8
    px_per_m: float
    origin_m: tuple[float, float]  # board-frame (x, y) of the texture's top-left outer edge


def board_texture(board: Chessboard | Charuco, px_per_square: int = 64) -> tuple[np.ndarray, float,
                                                                                   tuple[float, float]]:
    """The printed board, a white margin of half a square around it.

    Parameters
    ----------
    board : Chessboard or Charuco
    px_per_square : int
        Texture pixels per square.

    Returns
    -------
    image : (h, w) uint8
        0 black, 255 white.
    px_per_m : float
        Texture pixels per metre of the board.
    origin_m : (float, float)
        Board-frame ``(x, y)`` of the texture's top-left outer edge, metres.
    """
    t = _texture(board, px_per_square)
    return t.image, t.px_per_m, t.origin_m


def _texture(board: Chessboard | Charuco, pps: int) -> _Texture:
    if pps < 4:
        raise SceneError(f"px_per_square must be >= 4, got {pps}")
    m = int(round(_MARGIN_SQUARES * pps))
    if isinstance(board, Charuco):
        cols, rows = board.squares
        img = board.board().generateImage((cols * pps, rows * pps), marginSize=0, borderBits=1)
        origin = (0.0, 0.0)
    elif isinstance(board, Chessboard):
        nx, ny = board.inner_corners
        cols, rows = nx + 1, ny + 1
        jj, ii = np.indices((rows * pps, cols * pps)) // pps
        img = np.where((ii + jj) % 2 == 0, 0, 255).astype(np.uint8)
        origin = (-board.square_m, -board.square_m)
    else:
        raise SceneError(f"board must be a Chessboard or a Charuco, got {type(board).__name__}")
    img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
    ppm = pps / board.square_m
    return _Texture(img, ppm, (origin[0] - m / ppm, origin[1] - m / ppm))


def _outline(tex: _Texture) -> np.ndarray:
    """(4, 3) board-frame corners of the printed sheet, metres."""
    h, w = tex.image.shape
    x0, y0 = tex.origin_m
    x1, y1 = x0 + w / tex.px_per_m, y0 + h / tex.px_per_m
    return np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])


def _facing(cam: Camera, world_from_board: np.ndarray) -> bool:
    """Whether the camera sees the printed face (-z of the board) at a usable obliquity."""
    centre = world_from_board[:3, 3]
    normal = -world_from_board[:3, 2]
    v = cam.center - centre
    return float(normal @ v / np.linalg.norm(v)) > _FACING_COS


def render_board(cam: Camera, world_from_board: np.ndarray, board: Chessboard | Charuco, *,
                 supersample: int = 3, blur_px: float = 0.6, noise: float = 2.0,
                 black: float = 25.0, white: float = 215.0, background: float = 60.0,
                 px_per_square: int = 96, rng: np.random.Generator | None = None,
                 texture: _Texture | None = None,
                 grid: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One camera's image of the board, and the board's true corner pixels.

    Parameters
    ----------
    cam : Camera
        Intrinsics, distortion and pose (cam_from_world).
    world_from_board : (4, 4) float
        Board pose, metres.
    board : Chessboard or Charuco
    supersample : int
        Samples per pixel along each axis (anti-aliasing).
    blur_px : float
        Standard deviation of the Gaussian optical blur, px (0: none).
    noise : float
        Standard deviation of the additive Gaussian noise, grey levels.
    black, white, background : float
        Grey levels of the print's black and white and of the scene behind it.
    px_per_square : int
        Texture resolution, pixels per square.
    rng : numpy Generator, optional
        Noise source (default a fixed seed).
    texture, grid : optional
        The board's texture and the camera's undistortion grid, when rendering
        many images (computed when not given).

    Returns
    -------
    image : (height, width) uint8
    corner_ids : (n,) int
        Ids (:func:`calib.board_bundle.board_object_points` order) of the corners
        inside the image on the printed face; empty when the camera sees the
        board's back or edge-on.
    corners_px : (n, 2) float
        Their true pixel positions.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    tex = texture if texture is not None else _texture(board, px_per_square)
    w, h = cam.size
    img = np.full((h, w), background, np.float64)
    T = np.asarray(world_from_board, dtype=np.float64)
    cam_from_board = cam.cam_from_world @ T
    empty = np.zeros(0, int), np.zeros((0, 2))
    ids_px = empty
    if _facing(cam, T):
        ids_px = _true_corners(cam, T, board)
        box = _bbox(cam, T, tex)
        if box is not None:
            x0, y0, x1, y1 = box
            img[y0:y1, x0:x1] = _render_box(cam, cam_from_board, tex, box, supersample, black,
                                            white, background, grid)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), ids_px[0], ids_px[1]


def _true_corners(cam: Camera, T: np.ndarray, board) -> tuple[np.ndarray, np.ndarray]:
    obj = board_object_points(board)
    X = obj @ T[:3, :3].T + T[:3, 3]
    uv = cam.project(X)
    ok = np.all(np.isfinite(uv), axis=1)
    ok[ok] = cam.in_image(uv[ok], margin_px=2.0)
    return np.flatnonzero(ok), uv[ok]


def _bbox(cam: Camera, T: np.ndarray, tex: _Texture):
    """Pixel box ``(x0, y0, x1, y1)`` (exclusive ends) holding the sheet, or None."""
    out = _outline(tex)
    s = np.linspace(0.0, 1.0, 17)[:, None]
    edge = np.concatenate([out[i] + s * (out[(i + 1) % 4] - out[i]) for i in range(4)])
    uv = cam.project(edge @ T[:3, :3].T + T[:3, 3])
    if not np.all(np.isfinite(uv)):
        return None  # partly behind the camera: not a view a calibration would use
    w, h = cam.size
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 3
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 4
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


_GRID_STEP = 2  # px between the points where the undistortion is computed exactly


def _undistortion_grid(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised ``(x, y)`` on a grid every ``_GRID_STEP`` px, from -2 steps.

    The map is smooth: bilinear interpolation of it is within 1e-3 px of the
    exact inverse for the studio's lenses.
    """
    w, h = cam.size
    s = _GRID_STEP
    gu = np.arange(-2 * s, w + 3 * s, s, dtype=np.float64)
    gv = np.arange(-2 * s, h + 3 * s, s, dtype=np.float64)
    uu, vv = np.meshgrid(gu, gv)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-14)
    xy = cv2.undistortPoints(pts, cam.K, cam.dist, None, None, None, crit).reshape(uu.shape + (2,))
    return xy[..., 0].copy(), xy[..., 1].copy()


def _interp_grid(g: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a grid map at the tensor grid ``u`` (columns) x ``v`` (rows), px."""
    s = float(_GRID_STEP)
    fu, fv = (u + 2 * s) / s, (v + 2 * s) / s
    iu = np.clip(np.floor(fu).astype(int), 0, g.shape[1] - 2)
    iv = np.clip(np.floor(fv).astype(int), 0, g.shape[0] - 2)
    au, av = (fu - iu)[None, :], (fv - iv)[:, None]
    g = g.astype(np.float64)
    top = g[iv][:, iu] * (1 - au) + g[iv][:, iu + 1] * au
    bot = g[iv + 1][:, iu] * (1 - au) + g[iv + 1][:, iu + 1] * au
    return top * (1 - av) + bot * av


def _render_box(cam, cam_from_board, tex: _Texture, box, ss: int, black, white, background,
                grid=None):
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    gx, gy = grid if grid is not None else _undistortion_grid(cam)
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (x0 + np.arange(bw)[:, None] + off[None, :]).ravel()
    v = (y0 + np.arange(bh)[:, None] + off[None, :]).ravel()
    x, y = _interp_grid(gx, u, v), _interp_grid(gy, u, v)
    # normalised image point ~ H @ (bx, by, 1) with H = [r1 r2 t] of cam_from_board
    H = np.column_stack([cam_from_board[:3, 0], cam_from_board[:3, 1], cam_from_board[:3, 3]])
    A = np.linalg.inv(H)
    qz = A[2, 0] * x + A[2, 1] * y + A[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        bx = (A[0, 0] * x + A[0, 1] * y + A[0, 2]) / qz
        by = (A[1, 0] * x + A[1, 1] * y + A[1, 2]) / qz
    ppm = tex.px_per_m
    mx = ((bx - tex.origin_m[0]) * ppm - 0.5).astype(np.float32)
    my = ((by - tex.origin_m[1]) * ppm - 0.5).astype(np.float32)
    bad = ~(np.isfinite(mx) & np.isfinite(my))
    mx[bad], my[bad] = -1e4, -1e4
    grey = tex.image.astype(np.float32) * ((white - black) / 255.0) + black
    samp = cv2.remap(grey, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=float(background))
    return samp.reshape(bh, ss, bw, ss).mean(axis=(1, 3))


@dataclass(frozen=True, eq=False)
class BoardScene:
    """A board waved through a rig's volume, rendered, with truth.

    Attributes
    ----------
    cameras : tuple of str
        Camera names, rig order.
    images : dict of str to (n_frames, height, width) uint8
        Each camera's images, frame by frame.
    world_from_board : (n_frames, 4, 4) float
        True board poses, metres.
    corners : pandas.DataFrame
        True corner pixels: columns ``frame``, ``camera``, ``corner_id``, ``x``, ``y``
        (px) of the corners each camera sees on the printed face.
    floor_frames : tuple of int
        Frames in which the board lies still on the floor (the last ones).
    """

    cameras: tuple[str, ...]
    images: dict[str, np.ndarray]
    world_from_board: np.ndarray
    corners: pd.DataFrame
    floor_frames: tuple[int, ...] = ()


def floor_board_pose(board: Chessboard | Charuco, x_m: float = 0.0, y_m: float = 0.0,
                     yaw_deg: float = 0.0, thickness_m: float = 0.0) -> np.ndarray:
    """World-from-board pose of a board lying face up on the floor (world z up, floor z = 0).

    Parameters
    ----------
    board : Chessboard or Charuco
    x_m, y_m : float
        Floor position of the board's centre (the middle of its corners), metres.
    yaw_deg : float
        Turn of the board's x axis from the world's x axis about z, degrees.
    thickness_m : float
        Height of the printed face above the floor, metres.

    Returns
    -------
    (4, 4) float
        The board's z (into the board) points down: its printed face looks up.
    """
    a = np.radians(yaw_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = Rz @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.array([x_m, y_m, thickness_m]) - T[:3, :3] @ board_object_points(board).mean(axis=0)
    return T


def _look_rotation(normal: np.ndarray, spin: float) -> np.ndarray:
    """World-from-board rotation whose -z is ``normal``, turned by ``spin`` rad about it."""
    z = -normal / np.linalg.norm(normal)
    a = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(spin), np.sin(spin)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


def wave_board(cameras: Sequence[Camera], board: Chessboard | Charuco, n_frames: int = 25, *,
               seed: int = 0, centre=(0.0, 0.0, 1.2), radius_m: float = 1.0,
               height_m: float = 0.6, tilt_deg: float = 25.0, min_cameras: int = 2,
               floor_frames: int = 0, floor_pose: np.ndarray | None = None,
               render: bool = True, **render_options) -> BoardScene:
    """Poses of a board waved through the volume, each seen by several cameras, rendered.

    Each pose faces the mean direction of a random run of neighbouring cameras
    (so that several see its printed face), tilted by up to ``tilt_deg`` and
    spun at random about its normal; poses seen (printed face, whole board
    in the image) by fewer than ``min_cameras`` cameras are drawn again.

    Parameters
    ----------
    cameras : sequence of Camera
        The rig (true cameras).
    board : Chessboard or Charuco
    n_frames : int
        Board poses.
    seed : int
        Seed of the poses and of the noise.
    centre : (3,) float
        Centre of the volume, metres.
    radius_m, height_m : float
        Horizontal radius and vertical half-extent of the volume the board's
        centre is drawn in, metres.
    tilt_deg : float
        Largest random tilt of the board's normal, degrees.
    min_cameras : int
        Cameras that must see the whole board in every waved frame.
    floor_frames : int
        Frames appended after the waved ones in which the board lies still at
        ``floor_pose`` (each rendered with its own noise).
    floor_pose : (4, 4) float, optional
        World-from-board pose of the board on the floor; default
        :func:`floor_board_pose` at the floor's centre.
    render : bool
        False: poses and true corners only (``images`` empty).
    **render_options
        Passed to :func:`render_board`.

    Returns
    -------
    BoardScene

    Raises
    ------
    SceneError
        If no pose seen by ``min_cameras`` cameras is found.
    """
    rng = np.random.default_rng(seed)
    cams = list(cameras)
    obj = board_object_points(board)
    mid = obj.mean(axis=0)
    poses: list[np.ndarray] = []
    tries = 0
    while len(poses) < n_frames:
        tries += 1
        if tries > 200 * n_frames:
            raise SceneError(f"found {len(poses)} of {n_frames} board poses seen by "
                               f"{min_cameras} cameras in {tries} tries")
        r = radius_m * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        c = np.asarray(centre, float) + [r * np.cos(a), r * np.sin(a), rng.uniform(-1, 1) * height_m]
        k = rng.integers(len(cams))
        run = [cams[(k + j) % len(cams)] for j in range(rng.integers(1, 4))]
        d = np.mean([(q.center - c) / np.linalg.norm(q.center - c) for q in run], axis=0)
        d /= np.linalg.norm(d)
        tilt = np.radians(tilt_deg) * np.sqrt(rng.uniform())
        perp = np.cross(d, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        n = np.cos(tilt) * d + np.sin(tilt) * perp
        T = np.eye(4)
        T[:3, :3] = _look_rotation(n, rng.uniform(0, 2 * np.pi))
        T[:3, 3] = c - T[:3, :3] @ mid
        seen = sum(_facing(q, T) and len(_true_corners(q, T, board)[0]) == len(obj) for q in cams)
        if seen >= min_cameras:
            poses.append(T)
    if floor_frames:
        F = floor_pose if floor_pose is not None else floor_board_pose(board)
        poses += [np.asarray(F, dtype=np.float64)] * floor_frames
    tex = _texture(board, render_options.pop("px_per_square", 96))
    images: dict[str, np.ndarray] = {}
    rows = []
    for q in cams:
        stack = []
        grid = _undistortion_grid(q) if render else None
        for f, T in enumerate(poses):
            if render:
                img, ids, uv = render_board(q, T, board, rng=rng, texture=tex, grid=grid,
                                             **render_options)
                stack.append(img)
            else:
                ids, uv = _true_corners(q, T, board) if _facing(q, T) else (np.zeros(0, int),
                                                                             np.zeros((0, 2)))
            rows += [(f, q.name, int(i), float(x), float(y)) for i, (x, y) in zip(ids, uv)]
        if render:
            images[q.name] = np.stack(stack)
    log.info("board scene: %d poses (%d tries), %d true corners", n_frames, tries, len(rows))
    table = pd.DataFrame(rows, columns=["frame", "camera", "corner_id", "x", "y"])
    return BoardScene(tuple(q.name for q in cams), images, np.stack(poses), table,
                      tuple(range(n_frames, n_frames + floor_frames)))
