"""Board files: the suite's ``board.toml`` and caliscope's ``charuco.toml``.

The suite's file::

    type = "charuco"          # or "chessboard"
    columns = 7               # squares across
    rows = 5                  # squares down
    square_m = 0.15
    marker_m = 0.09           # charuco only
    dictionary = "DICT_4X4_50"  # charuco only (default DICT_4X4_50)
    inverted = false          # white-on-black print (default false)

caliscope's (top level or under ``[charuco]``): ``columns``, ``rows``,
``board_height``, ``board_width``, ``units`` ("inch" or "cm"),
``aruco_scale``, ``square_size_overide_cm`` (sic; optional), ``dictionary``,
``inverted``. Its square is ``square_size_overide_cm`` when given, else
the largest that fits ``board_width x board_height``.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calib.board import BoardError, Charuco, Chessboard

__all__ = ["BoardFile", "BoardFileError", "read_board"]

_UNITS_M = {"inch": 0.0254, "cm": 0.01, "mm": 0.001, "m": 1.0}


class BoardFileError(BoardError):
    """A board file is unreadable or a field is missing or wrong (the message names it)."""


@dataclass(frozen=True)
class BoardFile:
    """A board read from a file.

    Attributes
    ----------
    board : Chessboard or Charuco
    inverted : bool
        The print is white on black (images are inverted before detection).
    """

    board: Chessboard | Charuco
    inverted: bool = False


def _get(d: dict, key: str, kind, path: Path, default: Any = ...) -> Any:
    if key not in d:
        if default is ...:
            raise BoardFileError(f"{path}: missing field {key!r}")
        return default
    v = d[key]
    ok = (isinstance(v, bool) if kind is bool else
          isinstance(v, kind) and not isinstance(v, bool))
    if not ok:
        raise BoardFileError(f"{path}: field {key!r} must be {kind.__name__}, got {v!r}")
    return v


def _positive(v, key: str, path: Path):
    if not v > 0:
        raise BoardFileError(f"{path}: field {key!r} must be positive, got {v!r}")
    return v


def read_board(path: str | os.PathLike) -> BoardFile:
    """Read a board file (the suite's ``board.toml`` or caliscope's ``charuco.toml``).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    BoardFileError
        Not TOML, a missing or mistyped field, an unknown type or dictionary.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"board file not found: {path}")
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise BoardFileError(f"{path}: not a valid TOML file ({e})") from None
    if isinstance(d.get("charuco"), dict):
        d = d["charuco"]
    num = (int, float)
    try:
        if "type" not in d and "aruco_scale" in d:  # caliscope
            cols = _positive(_get(d, "columns", int, path), "columns", path)
            rows = _positive(_get(d, "rows", int, path), "rows", path)
            override = d.get("square_size_overide_cm")
            if override:
                square = _positive(float(_get(d, "square_size_overide_cm", num, path)),
                                   "square_size_overide_cm", path) / 100.0
            else:
                units = _get(d, "units", str, path, "inch")
                if units not in _UNITS_M:
                    raise BoardFileError(f"{path}: field 'units' must be one of {list(_UNITS_M)}, "
                                         f"got {units!r}")
                square = _UNITS_M[units] * min(_get(d, "board_width", num, path) / cols,
                                               _get(d, "board_height", num, path) / rows)
            scale = _get(d, "aruco_scale", num, path)
            board: Chessboard | Charuco = Charuco((cols, rows), square, square * scale,
                                                  _get(d, "dictionary", str, path, "DICT_4X4_50"))
        else:
            kind = _get(d, "type", str, path)
            cols = _positive(_get(d, "columns", int, path), "columns", path)
            rows = _positive(_get(d, "rows", int, path), "rows", path)
            square = _positive(float(_get(d, "square_m", num, path)), "square_m", path)
            if kind == "charuco":
                board = Charuco((cols, rows), square, float(_get(d, "marker_m", num, path)),
                                _get(d, "dictionary", str, path, "DICT_4X4_50"))
            elif kind == "chessboard":
                board = Chessboard((cols - 1, rows - 1), square)
            else:
                raise BoardFileError(f"{path}: field 'type' must be 'charuco' or 'chessboard', "
                                     f"got {kind!r}")
    except BoardFileError:
        raise
    except BoardError as e:  # the board's own checks (dictionary, sizes)
        raise BoardFileError(f"{path}: {e}") from None
    return BoardFile(board, bool(_get(d, "inverted", bool, path, False)))
