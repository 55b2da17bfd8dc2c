"""The board renderer: true corners where the board is drawn, a hidden face not drawn."""

from __future__ import annotations

import numpy as np
import pytest

from calib import Camera, Charuco, Chessboard
from calib.board_corners import board_corners, board_object_points
from datasets.board_render import board_texture, render_board, wave_board
from datasets.errors import SceneError

CHARUCO = Charuco((7, 5), 0.1, 0.06)
CAM = Camera.look_at("cam0", (800, 600), 700.0, (0.0, 0.0, -2.0), (0.0, 0.0, 0.0),
                     up=(0.0, -1.0, 0.0), dist=(-0.08, 0.02, 1e-4, -2e-4, 0.0),
                     principal_point=(403.0, 296.0))


def _facing_pose(board, tilt_deg=20.0):
    """Board centred at the origin, its printed face (-z) towards the camera at z = -2 m, tilted."""
    obj = board_object_points(board)
    a = np.radians(tilt_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ obj.mean(axis=0)
    return T


@pytest.mark.parametrize("board", [CHARUCO, Chessboard((8, 5), 0.08)])
def test_rendered_corners_are_found_at_the_true_pixels(board):
    T = _facing_pose(board)
    img, ids, uv = render_board(CAM, T, board, noise=1.0)
    assert img.dtype == np.uint8 and img.shape == (600, 800)
    assert len(ids) == len(board_object_points(board))
    det = board_corners({"cam0": [img]}, board)
    assert len(det) == len(ids)
    truth = dict(zip(ids, uv))
    err = [np.hypot(r.x - truth[r.corner_id][0], r.y - truth[r.corner_id][1])
           for r in det.itertuples()]
    # the detector, not the renderer, limits this (the same with 5x5 samples per pixel);
    # a half-pixel or texture-orientation fault would be >= 0.5 px
    assert np.max(err) < 0.25 and np.median(err) < 0.08


def test_the_back_of_the_board_is_not_drawn_nor_its_corners_given():
    T = _facing_pose(CHARUCO)
    T[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # turned over: the print faces away
    img, ids, uv = render_board(CAM, T, CHARUCO, noise=0.0, blur_px=0.0, background=60.0)
    assert len(ids) == 0 and uv.shape == (0, 2)
    assert np.all(img == 60)


def test_texture_scale_and_origin():
    img, ppm, origin = board_texture(CHARUCO, 40)
    assert img.shape == (5 * 40 + 40, 7 * 40 + 40)  # half a square of white all round
    assert ppm == pytest.approx(400.0) and origin == pytest.approx((-0.05, -0.05))
    assert img[0, 0] == 255 and img[20, 20] == 0  # margin white; first square black


def test_wave_board_frames_are_seen_by_several_cameras():
    from datasets.rigs import default_studio

    cams = list(default_studio())
    sc = wave_board(cams, CHARUCO, 8, seed=3, render=False)
    n_obj = len(board_object_points(CHARUCO))
    full = sc.corners.groupby(["frame", "camera"]).size() == n_obj
    assert (full.groupby("frame").sum() >= 2).all()
    assert sc.world_from_board.shape == (8, 4, 4) and sc.images == {}
    with pytest.raises(SceneError, match="board poses"):
        wave_board(cams[:1], CHARUCO, 2, min_cameras=2, render=False)
