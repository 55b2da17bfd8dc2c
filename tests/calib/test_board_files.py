"""Board files: the suite's board.toml and caliscope's charuco.toml; bad fields named."""

from __future__ import annotations

import pytest

from calib import Charuco, Chessboard
from calib.board_files import BoardFileError, read_board


def _write(tmp_path, text, name="board.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_charuco_board_file(tmp_path):
    spec = read_board(_write(tmp_path, 'type = "charuco"\ncolumns = 7\nrows = 5\nsquare_m = 0.15\n'
                                       'marker_m = 0.09\ndictionary = "DICT_5X5_100"\ninverted = true\n'))
    assert spec.board == Charuco((7, 5), 0.15, 0.09, "DICT_5X5_100") and spec.inverted


def test_chessboard_file_counts_squares(tmp_path):
    spec = read_board(_write(tmp_path, 'type = "chessboard"\ncolumns = 8\nrows = 5\nsquare_m = 0.06\n'))
    assert spec.board == Chessboard((7, 4), 0.06) and not spec.inverted


def test_caliscope_charuco_file(tmp_path):
    text = ('[charuco]\ncolumns = 4\nrows = 5\nboard_height = 11.0\nboard_width = 8.5\n'
            'dictionary = "DICT_4X4_50"\nunits = "inch"\naruco_scale = 0.75\n'
            'square_size_overide_cm = 5.25\ninverted = true\n')
    spec = read_board(_write(tmp_path, text, "config.toml"))
    assert spec.board.squares == (4, 5) and spec.inverted
    assert spec.board.square_m == pytest.approx(0.0525)
    assert spec.board.marker_m == pytest.approx(0.75 * 0.0525)
    no_override = text.replace("square_size_overide_cm = 5.25\n", "")
    spec = read_board(_write(tmp_path, no_override, "charuco.toml"))
    assert spec.board.square_m == pytest.approx(min(8.5 / 4, 11.0 / 5) * 0.0254)


@pytest.mark.parametrize("text, match", [
    ('type = "charuco"\ncolumns = 7\nrows = 5\nsquare_m = 0.15\n', "missing field 'marker_m'"),
    ('type = "charuco"\ncolumns = 7\nrows = 5\nsquare_m = 0.15\nmarker_m = 0.1\ndictionary = "DICT_X"\n',
     "unknown ArUco dictionary 'DICT_X'"),
    ('type = "circles"\ncolumns = 7\nrows = 5\nsquare_m = 0.15\n', "field 'type' must be"),
    ('type = "chessboard"\ncolumns = "7"\nrows = 5\nsquare_m = 0.15\n', "field 'columns' must be int"),
    ('type = "chessboard"\ncolumns = 7\nrows = 5\nsquare_m = -1.0\n', "'square_m' must be positive"),
    ('type = "chessboard"\ncolumns = 7\nrows = 5\nsquare_m = 0.1\ninverted = 1\n', "'inverted' must be bool"),
    ("columns = [", "not a valid TOML file"),
])
def test_bad_board_files_name_the_field(tmp_path, text, match):
    with pytest.raises(BoardFileError, match=match):
        read_board(_write(tmp_path, text))


def test_missing_board_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="board file not found"):
        read_board(tmp_path / "nope.toml")
