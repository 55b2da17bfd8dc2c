"""The floor from a board lying on it, for an existing calibration: against the truth; bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import BoardCalibrationError, Charuco, Rig
from calib.board_floor import board_floor, floor_from_board
from calib.floor import transform_rig
from datasets.board_render import floor_board_pose, wave_board
from datasets.rigs import default_studio

BOARD = Charuco((7, 5), 0.15, 0.09)
THICK = 0.003


@pytest.fixture(scope="module")
def scene():
    cams = [default_studio()[i] for i in (0, 2, 4, 6)]
    pose = floor_board_pose(BOARD, 0.5, -0.3, 40.0, THICK)
    sc = wave_board(cams, BOARD, 0, floor_frames=3, floor_pose=pose, render=False)
    T = np.eye(4)  # the calibration's world: rotated and moved away from the floor
    T[:3, :3] = Rotation.from_euler("xyz", [15, -30, 100], degrees=True).as_matrix()
    T[:3, 3] = [1.2, -0.4, 2.0]
    return cams, sc, pose, transform_rig(Rig(tuple(cams)), T)


def _truth(cams, pose):
    """The true cameras in the floor world of the board."""
    return transform_rig(Rig(tuple(cams)), floor_from_board(THICK) @ np.linalg.inv(pose))


def test_exact_corners_give_the_exact_floor(scene):
    cams, sc, pose, shifted = scene
    moved, fl = board_floor(shifted, sc.corners, BOARD, thickness_m=THICK)
    for t, e in zip(_truth(cams, pose), moved):
        assert np.allclose(e.R, t.R, atol=1e-8) and np.allclose(e.t, t.t, atol=1e-7)
    assert max(fl.rms_px.values()) < 1e-6 and set(fl.n_corners.values()) == {72}
    assert all(2.5 < h < 2.7 for h in fl.camera_heights_m.values())  # the studio's 2.6 m


def test_noisy_corners_put_the_cameras_within_a_millimetre(scene):
    cams, sc, pose, shifted = scene
    rng = np.random.default_rng(1)
    noisy = sc.corners.assign(x=sc.corners.x + rng.normal(0, 0.05, len(sc.corners)),
                              y=sc.corners.y + rng.normal(0, 0.05, len(sc.corners)))
    moved, fl = board_floor(shifted, noisy, BOARD, frames=[sc.floor_frames[0], sc.floor_frames[1]],
                            thickness_m=THICK)
    err = [1e3 * np.linalg.norm(e.center - t.center) for t, e in zip(_truth(cams, pose), moved)]
    assert max(err) < 1.0, err
    assert 0.03 < max(fl.rms_px.values()) < 0.1 and set(fl.n_corners.values()) == {48}


def test_bad_input_is_named(scene):
    cams, sc, _, shifted = scene
    with pytest.raises(BoardCalibrationError, match="no camera sees >= 6 corners"):
        board_floor(shifted, sc.corners, BOARD, frames=[99])
    with pytest.raises(BoardCalibrationError, match="not among the cameras"):
        board_floor(Rig(tuple(shifted.cameras[:2])), sc.corners, BOARD)
    with pytest.raises(BoardCalibrationError, match="thickness_m"):
        board_floor(shifted, sc.corners, BOARD, thickness_m=-0.01)
