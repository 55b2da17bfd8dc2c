"""``mocap calibrate TAKE --board board.toml``: a rendered ChArUco take calibrated end to end."""

from __future__ import annotations

import cv2
import numpy as np

from calib import Charuco, Rig
from calib.board_floor import floor_from_board
from datasets.board_render import floor_board_pose, wave_board
from datasets.rigs import default_studio
from studio.cli import main


def test_calibrate_from_a_folder_of_camera_image_folders(tmp_path, capsys):
    board = Charuco((7, 5), 0.15, 0.09)
    cams = [default_studio()[i] for i in (1, 2, 3)]
    # 14 waved poses, then the board lying still on the floor (5 mm thick) for 2 frames
    floor = floor_board_pose(board, -0.4, 0.3, -30.0, 0.005)
    sc = wave_board(cams, board, 14, seed=4, tilt_deg=35.0, supersample=2, floor_frames=2,
                    floor_pose=floor)
    take = tmp_path / "take"
    for name, imgs in sc.images.items():
        (take / name).mkdir(parents=True)
        for f, img in enumerate(imgs):
            cv2.imwrite(str(take / name / f"{name}_{f:04d}.png"), 255 - img)  # printed inverted
    (tmp_path / "board.toml").write_text('type = "charuco"\ncolumns = 7\nrows = 5\nsquare_m = 0.15\n'
                                         'marker_m = 0.09\ninverted = true\n')
    out = tmp_path / "cal.toml"
    rc = main(["calibrate", str(take), "--board", str(tmp_path / "board.toml"), "--out", str(out),
               "--focal-px", "1180", "--floor-frames", "14:16", "--board-thickness", "0.005", "--quiet"])
    assert rc == 0
    assert "3 cameras, 16 board frames" in capsys.readouterr().out
    rig = Rig.load(out)
    # the world is the floor under the board: the true cameras seen from there, within 10 mm
    floor_from_world = floor_from_board(0.005) @ np.linalg.inv(floor)
    for c in cams:
        true_centre = floor_from_world[:3, :3] @ c.center + floor_from_world[:3, 3]
        assert np.linalg.norm(rig[c.name].center - true_centre) < 0.01
        assert abs(rig[c.name].center[2] - 2.6) < 0.01
    # the report: a certificate named after --out, with its figures
    text = (tmp_path / "cal_report.md").read_text()
    assert "## Certificate" in text and "mocap-suite" in text
    assert "PASS board corner spacing std board:" in text
    assert "PASS reprojection RMS cam1:" in text and "world: floor under the board" in text
    for fig in ("coverage", "residuals", "spacing", "volume"):
        assert (tmp_path / f"cal_report_{fig}.png").stat().st_size > 1000
    true_d = [np.linalg.norm(a.center - b.center) for a, b in zip(cams, cams[1:])]
    est_d = [np.linalg.norm(rig[a.name].center - rig[b.name].center) for a, b in zip(cams, cams[1:])]
    assert np.allclose(est_d, true_d, atol=5e-3)  # baselines within 5 mm from 14 frames
    for c in cams:
        assert abs(rig[c.name].K[0, 0] / c.K[0, 0] - 1) < 2e-3


def test_world_and_floor_frames_are_take_frames():
    from types import SimpleNamespace

    import pytest

    from mocap.errors import MocapError
    from studio.cmd_calibrate import _frame_indices

    take = SimpleNamespace(frames=list(range(100, 120)))
    assert _frame_indices(take, range(105, 108), "--floor-frames") == (5, 6, 7)
    assert _frame_indices(take, None, "--floor-frames") == ()
    with pytest.raises(MocapError, match=r"--world-frame 7:8: no such frames in the take \(its frames run "
                                         r"100-119\)"):
        _frame_indices(take, range(7, 8), "--world-frame")
