"""calibrate_board on a ChArUco board rendered into the studio, against the truth; bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from calib import BoardCalibrationError, Charuco, calibrate_board
from calib.board_bundle import BoardCalibrationOptions
from calib.board_corners import board_corners, board_object_points
from calib.board_floor import floor_from_board
from datasets.board_render import floor_board_pose, wave_board
from datasets.rigs import default_studio

BOARD = Charuco((7, 5), 0.15, 0.09)
THICK = 0.004
FLOOR = (30, 31, 32)


def _guesses(cams, off=0.03):
    """Focal guesses 3 % off (alternating sign), principal point at the centre, no distortion."""
    out = []
    for i, c in enumerate(cams):
        f = c.K[0, 0] * (1 + off * (-1) ** i)
        w, h = c.size
        K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
        out.append(c.replace(K=K, dist=np.zeros(5), R=np.eye(3), t=np.zeros(3)))
    return out


def similarity(src: np.ndarray, dst: np.ndarray):
    """Umeyama: (s, R, t) with dst ~ s R src + t; src, dst (n, 3)."""
    ms, md = src.mean(0), dst.mean(0)
    U, S, Vt = np.linalg.svd((dst - md).T @ (src - ms))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum((src - ms) ** 2)
    return s, R, md - s * R @ ms


def errors(true_cams, est_rig):
    """Centre (mm), rotation (deg) and focal (%) errors after a similarity fit of the centres."""
    ct = np.array([c.center for c in true_cams])
    ce = np.array([c.center for c in est_rig])
    s, R, t = similarity(ce, ct)
    dc = 1e3 * np.linalg.norm(s * ce @ R.T + t - ct, axis=1)
    dr = np.array([np.degrees(Rotation.from_matrix(e.R @ R.T @ c.R.T).magnitude())
                   for c, e in zip(true_cams, est_rig)])
    df = np.array([100 * abs(e.K[0, 0] / c.K[0, 0] - 1) for c, e in zip(true_cams, est_rig)])
    return dc, dr, df, s


@pytest.fixture(scope="module")
def scene():
    cams = [default_studio()[i] for i in (0, 1, 2, 3)]
    # 30 waved poses, then 3 frames of the board lying still on the floor (4 mm thick)
    sc = wave_board(cams, BOARD, 30, seed=1, tilt_deg=35.0, supersample=2, floor_frames=3,
                    floor_pose=floor_board_pose(BOARD, 0.3, -0.2, 20.0, THICK))
    return cams, sc, board_corners(sc.images, BOARD)


def test_detected_corners_match_the_rendered_truth(scene):
    _, sc, det = scene
    m = det.merge(sc.corners, on=["frame", "camera", "corner_id"], suffixes=("", "_t"))
    e = np.hypot(m.x - m.x_t, m.y - m.y_t)
    assert len(m) > 0.7 * len(sc.corners)
    assert np.median(e) < 0.06 and np.percentile(e, 95) < 0.2


def test_calibrate_board_finds_the_studio(scene):
    cams, sc, det = scene
    rig, rep = calibrate_board(det[det.frame < 30], BOARD, _guesses(cams))  # the waved board
    dc, dr, df, s = errors(cams, rig)
    assert rig.names == [c.name for c in cams]
    assert abs(s - 1) < 5e-4  # the board's size sets the scale
    assert dc.max() < 1.0, dc
    # 0.06-0.08 deg measured here: each camera's rotation trades against its principal
    # point (1 px ~ 0.05 deg), which 30 views of a board 3-5 m away fix to about 1 px
    # (with ideal corners + 0.03 px noise too); the 0.02 deg goal is not met by this scene.
    assert dr.max() < 0.12, dr
    assert df.max() < 0.1, df
    assert max(rep.rms_px.values()) < 0.1
    assert 0.01 < rep.noise_px < 0.06
    assert all(0 < v < 3 for v in rep.centre_std_mm.values())
    # the rotations' marginal std: the errors above are of their size (noise-limited)
    assert all(0.005 < v < 0.1 for v in rep.rotation_std_deg.values())
    assert dr.max() < 4 * max(rep.rotation_std_deg.values())
    assert rep.frames_used == 30 and not rep.warnings


def test_true_corners_give_the_exact_rig_in_the_world_board_frame(scene):
    cams, sc, _ = scene
    rig, rep = calibrate_board(sc.corners, BOARD, _guesses(cams))
    Tb = sc.world_from_board[rep.world_frame]
    for c, e in zip(cams, rig):
        T = c.cam_from_world @ Tb  # the truth in the world board's frame
        assert np.allclose(e.R, T[:3, :3], atol=1e-7)
        assert np.allclose(e.t, T[:3, 3], atol=1e-6)
        assert np.allclose(e.K, c.K, atol=1e-4)
        assert np.allclose(e.dist[:4], c.dist[:4], atol=1e-6)
    counts = sc.corners.groupby("frame").camera.nunique()
    assert rep.world_frame == counts.idxmax()


def _table(rows):
    return pd.DataFrame(rows, columns=["frame", "camera", "corner_id", "x", "y"])


def test_a_camera_that_never_sees_the_board_is_named(scene):
    cams, sc, _ = scene
    table = sc.corners[sc.corners.camera != "cam2"]
    with pytest.raises(BoardCalibrationError, match="'cam2' never sees the board"):
        calibrate_board(table, BOARD, _guesses(cams))


def test_cameras_without_shared_frames_are_named_in_groups(scene):
    cams, sc, _ = scene
    t = sc.corners
    # cam0 and cam1 keep the even frames, cam2 and cam3 the odd ones: two groups
    keep = np.where(t.camera.isin(["cam0", "cam1"]), t.frame % 2 == 0, t.frame % 2 == 1)
    with pytest.raises(BoardCalibrationError, match=r"\['cam0', 'cam1'\] \| \['cam2', 'cam3'\]"):
        calibrate_board(t[keep], BOARD, _guesses(cams))


def test_too_few_frames(scene):
    cams, sc, _ = scene
    t = sc.corners[sc.corners.frame < 2]
    with pytest.raises(BoardCalibrationError, match="too few frames: 2"):
        calibrate_board(t, BOARD, _guesses(cams))


def test_malformed_tables():
    cams = _guesses([default_studio()[0]])
    with pytest.raises(BoardCalibrationError, match="missing column"):
        calibrate_board(pd.DataFrame({"frame": [0]}), BOARD, cams)
    with pytest.raises(BoardCalibrationError, match="'camX'.*not among"):
        calibrate_board(_table([(0, "camX", 0, 1.0, 2.0)]), BOARD, cams)
    n = len(board_object_points(BOARD))
    with pytest.raises(BoardCalibrationError, match=rf"corner_id must be in \[0, {n}\)"):
        calibrate_board(_table([(0, "cam0", n, 1.0, 2.0)]), BOARD, cams)


def _in_floor_world(cam, sc):
    """The true camera in the floor world of the board lying in the scene's floor frames."""
    T = cam.cam_from_world @ sc.world_from_board[FLOOR[0]] @ np.linalg.inv(floor_from_board(THICK))
    return T[:3, :3], T[:3, 3]


def test_true_corners_give_the_exact_rig_on_the_floor(scene):
    cams, sc, _ = scene
    assert sc.floor_frames == FLOOR
    opt = BoardCalibrationOptions(world="floor", floor_frames=FLOOR, board_thickness_m=THICK)
    rig, rep = calibrate_board(sc.corners, BOARD, _guesses(cams), options=opt)
    for c, e in zip(cams, rig):
        R, t = _in_floor_world(c, sc)
        assert np.allclose(e.R, R, atol=1e-7) and np.allclose(e.t, t, atol=1e-6)
        assert 2.0 < e.center[2] < 3.0  # the studio's cameras are 2.6 m above the floor
    assert rep.world.startswith("floor") and rig.metadata["world"] == rep.world
    # the board on the floor: its printed face THICK above z = 0, its normal up
    Tf = rep.world_from_board[list(rep.frames).index(FLOOR[0])]
    assert np.allclose(Tf, floor_from_board(THICK), atol=1e-7)
    assert not rep.warnings


def test_rendered_floor_board_sets_the_floor(scene):
    cams, sc, det = scene
    opt = BoardCalibrationOptions(world="floor", floor_frames=FLOOR, board_thickness_m=THICK)
    rig, rep = calibrate_board(det, BOARD, _guesses(cams), options=opt)
    dc, dz, dr = [], [], []
    for c, e in zip(cams, rig):
        R, t = _in_floor_world(c, sc)
        centre = -R.T @ t
        dc.append(1e3 * np.linalg.norm(e.center - centre))
        dz.append(1e3 * (e.center[2] - centre[2]))
        dr.append(np.degrees(Rotation.from_matrix(e.R @ R.T).magnitude()))
    # no similarity fit: the floor board alone fixes origin, axes and height
    assert max(dc) < 3.0, dc
    assert max(np.abs(dz)) < 2.0, dz
    assert max(dr) < 0.12, dr  # as the waved board's rotations (principal point coupling)
    assert not rep.warnings


def test_floor_options_are_checked(scene):
    cams, sc, det = scene
    with pytest.raises(BoardCalibrationError, match="needs floor_frames"):
        calibrate_board(sc.corners, BOARD, _guesses(cams), options=BoardCalibrationOptions(world="floor"))
    opt = BoardCalibrationOptions(world="floor", floor_frames=(31, 99))
    with pytest.raises(BoardCalibrationError, match=r"floor_frames \[99\]"):
        calibrate_board(sc.corners, BOARD, _guesses(cams), options=opt)
    # a frame of the waved board among the floor frames: the board "moved", said
    opt = BoardCalibrationOptions(world="floor", floor_frames=(0, 30), marginals=False)
    _, rep = calibrate_board(det, BOARD, _guesses(cams), options=opt)
    assert any("board moved during floor_frames" in w for w in rep.warnings)
