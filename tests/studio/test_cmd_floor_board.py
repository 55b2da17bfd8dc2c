"""``mocap floor CAL TAKE --board board.toml``: a calibration moved onto the floor under a rendered board."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import Charuco, Rig
from calib.board_floor import floor_from_board
from calib.floor import transform_rig
from datasets.board_render import floor_board_pose, wave_board
from datasets.rigs import default_studio
from studio.cli import main


def test_floor_from_a_board_lying_on_it(tmp_path, capsys):
    board = Charuco((7, 5), 0.15, 0.09)
    cams = [default_studio()[i] for i in (1, 3, 6)]
    pose = floor_board_pose(board, -0.2, 0.4, 75.0, 0.004)
    sc = wave_board(cams, board, 0, floor_frames=2, floor_pose=pose, supersample=2)
    take = tmp_path / "floor"
    for name, imgs in sc.images.items():
        (take / name).mkdir(parents=True)
        for f, img in enumerate(imgs):
            cv2.imwrite(str(take / name / f"{name}_{f:04d}.png"), img)
    (tmp_path / "board.toml").write_text('type = "charuco"\ncolumns = 7\nrows = 5\nsquare_m = 0.15\n'
                                         'marker_m = 0.09\n')
    T = np.eye(4)  # an earlier calibration's world: far from the floor
    T[:3, :3] = Rotation.from_euler("xyz", [-20, 10, 60], degrees=True).as_matrix()
    T[:3, 3] = [0.3, 2.0, -1.0]
    transform_rig(Rig(tuple(cams)), T).save(tmp_path / "cal.toml")
    out = tmp_path / "floor.toml"
    assert main(["floor", str(tmp_path / "cal.toml"), str(take), "--board", str(tmp_path / "board.toml"),
                 "--board-thickness", "0.004", "--out", str(out), "--quiet"]) == 0
    assert "3 cameras see it" in capsys.readouterr().out
    rig = Rig.load(out)
    truth = transform_rig(Rig(tuple(cams)), floor_from_board(0.004) @ np.linalg.inv(pose))
    for t in truth:
        assert np.linalg.norm(rig[t.name].center - t.center) < 2e-3
        assert np.degrees(Rotation.from_matrix(rig[t.name].R @ t.R.T).magnitude()) < 0.02
    assert rig.metadata["floor"]["method"] == "board"
    # a board file of another board: nothing found, named
    (tmp_path / "other.toml").write_text('type = "charuco"\ncolumns = 5\nrows = 4\nsquare_m = 0.1\n'
                                         'marker_m = 0.07\ndictionary = "DICT_6X6_50"\n')
    assert main(["floor", str(tmp_path / "cal.toml"), str(take), "--board", str(tmp_path / "other.toml"),
                 "--out", str(out), "--quiet"]) == 2
    assert "no camera sees >= 6 corners" in capsys.readouterr().err


@pytest.mark.parametrize("value, says", [("-0.1", "must be in [0, 0.5) m, got -0.1"),
                                         ("abc", "expected a thickness in metres, got 'abc'")])
def test_a_bad_thickness_is_refused(value, says, capsys):
    with pytest.raises(SystemExit):
        main(["floor", "cal.toml", "take", "--board", "b.toml", "--board-thickness", value, "--out", "x"])
    assert says in capsys.readouterr().err
