"""``mocap intrinsics``: Pose2Sim's camera 1 photos to a one-camera file and its report; bad input."""

import shutil
from pathlib import Path

import pytest

from calib import read_calibration
from studio.cli import main

DATA = Path(__file__).resolve().parents[1] / "data" / "pose2sim" / "intrinsics" / "int_cam01_img"
BOARD = 'type = "chessboard"\ncolumns = 5\nrows = 8\nsquare_m = 0.06\n'


@pytest.fixture()
def board(tmp_path):
    p = tmp_path / "board.toml"
    p.write_text(BOARD)
    return p


def test_a_folder_of_photos_gives_the_camera_and_its_report(tmp_path, board, capsys):
    out = tmp_path / "cam01.toml"
    assert main(["intrinsics", str(DATA), "--board", str(board), "--out", str(out),
                 "--camera", "cam01"]) == 0
    (cam,) = list(read_calibration(out))
    assert cam.name == "cam01" and cam.size == (1088, 1920)
    assert abs(cam.K[0, 0] - 1671.5) < 5 and cam.dist[4] == 0
    text = (tmp_path / "cam01_report.md").read_text()
    assert "| fx |" in text and "cam01_03_int.jpg" in text and "## Board not found" in text
    assert "cam01_02_int.jpg: no chessboard of 4 x 7" in text and "convex hull" in text
    assert "fx 167" in capsys.readouterr().out


def test_opencvs_model_by_option(tmp_path, board):
    out = tmp_path / "cam01.toml"
    assert main(["intrinsics", str(DATA), "--board", str(board), "--out", str(out), "--k3", "free"]) == 0
    (cam,) = list(read_calibration(out))
    # OpenCV tuned by hand (11 px half-window, k3 free): fx 1671.4 px
    assert cam.dist[4] != 0 and abs(cam.K[0, 0] - 1671.4) < 1.0
    assert "k3: adjusted" in (tmp_path / "cam01_report.md").read_text()


def test_bad_input_is_one_line(tmp_path, board, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = str(tmp_path / "c.toml")
    assert main(["intrinsics", str(empty), "--board", str(board), "--out", out]) == 2
    assert "no images" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.jpg").write_bytes(b"not a jpeg")
    assert main(["intrinsics", str(bad), "--board", str(board), "--out", out]) == 2
    assert "not a readable image" in capsys.readouterr().err
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(BOARD.replace("columns = 5", "columns = 6"))
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(DATA.glob("*.jpg"))[:3]:
        shutil.copy(p, few)
    assert main(["intrinsics", str(few), "--board", str(wrong), "--out", out]) == 2
    err = capsys.readouterr().err
    assert "found in 0 of 3 images" in err and "off by one" in err and err.count("\n") == 1
    assert main(["intrinsics", str(tmp_path / "nothing"), "--board", str(board), "--out", out]) == 2
    assert "no such folder or video" in capsys.readouterr().err
    assert not Path(out).exists()
