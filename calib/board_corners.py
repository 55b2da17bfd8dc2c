"""Board corners: the board's corner geometry, the corners table and its check, corners from images.

The corners table (what :func:`calib.calibrate_board` takes) has one row per
corner seen: ``frame`` (int), ``camera`` (str), ``corner_id`` (int, the row of
:func:`board_object_points`), ``x``, ``y`` (float, px, distorted image).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from calib.board import Charuco, Chessboard, find_corners
from mocap.errors import MocapError

__all__ = ["BoardCalibrationError", "board_corners", "board_object_points", "check_corners",
           "corner_views"]

_COLUMNS = ("frame", "camera", "corner_id", "x", "y")


class BoardCalibrationError(MocapError):
    """The corners cannot calibrate the cameras (the message names the camera or the input)."""


def board_object_points(board: Chessboard | Charuco) -> np.ndarray:
    """The board's chessboard corners in its own frame, ``(n_corners, 3)`` float, metres.

    Row ``i`` is corner id ``i``: OpenCV's ChArUco corner ids, or the
    chessboard's inner corners row by row (``findChessboardCorners`` order).
    """
    if isinstance(board, Charuco):
        return np.asarray(board.board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
    if isinstance(board, Chessboard):
        return board.object_points().astype(np.float64)
    raise BoardCalibrationError(f"board must be a Chessboard or a Charuco, got {type(board).__name__}")


def check_corners(corners: pd.DataFrame, names: list[str], n_ids: int) -> pd.DataFrame:
    """The corners table checked (columns, cameras, ids, finite pixels, no repeats); a copy.

    Raises
    ------
    BoardCalibrationError
        Naming the column, camera or corner at fault.
    """
    if not isinstance(corners, pd.DataFrame):
        raise BoardCalibrationError(f"corners must be a pandas DataFrame, got {type(corners).__name__}")
    missing = [c for c in _COLUMNS if c not in corners.columns]
    if missing:
        raise BoardCalibrationError(f"corners table: missing column(s) {missing}; expected "
                                    f"{list(_COLUMNS)}, got {list(corners.columns)}")
    df = corners.loc[:, list(_COLUMNS)].copy()
    df["camera"] = df["camera"].astype(str)
    unknown = sorted(set(df["camera"]) - set(names))
    if unknown:
        raise BoardCalibrationError(f"corners table: camera(s) {unknown} not among the cameras "
                                    f"given {names}")
    for col in ("frame", "corner_id"):
        if not pd.api.types.is_integer_dtype(df[col]):
            raise BoardCalibrationError(f"corners table: column {col!r} must hold integers, got "
                                        f"{df[col].dtype}")
    bad = (df["corner_id"] < 0) | (df["corner_id"] >= n_ids)
    if bad.any():
        raise BoardCalibrationError(f"corners table: corner_id must be in [0, {n_ids}) for this "
                                    f"board, got {int(df.loc[bad, 'corner_id'].iloc[0])}")
    if not np.all(np.isfinite(df[["x", "y"]].to_numpy(dtype=np.float64))):
        raise BoardCalibrationError("corners table: x and y must be finite pixel positions")
    dup = df.duplicated(["frame", "camera", "corner_id"])
    if dup.any():
        r = df[dup].iloc[0]
        raise BoardCalibrationError(f"corners table: corner {int(r.corner_id)} of camera "
                                    f"{r.camera!r} appears twice in frame {int(r.frame)}")
    return df


def corner_views(df: pd.DataFrame, names: list[str], min_corners: int) -> dict[tuple[int, int], tuple]:
    """``(camera index, frame) -> (corner ids (n,), pixels (n, 2))`` of views with enough corners."""
    out = {}
    for (cam, frame), g in df.groupby(["camera", "frame"], sort=True):
        if len(g) >= min_corners:
            out[(names.index(cam), int(frame))] = (g["corner_id"].to_numpy(),
                                                   g[["x", "y"]].to_numpy(dtype=np.float64))
    return out


def board_corners(images_by_camera: Mapping[str, Sequence[np.ndarray]],
                  board: Chessboard | Charuco, *, inverted: bool = False) -> pd.DataFrame:
    """The corners table of :func:`calibrate_board` from each camera's images.

    Parameters
    ----------
    images_by_camera : mapping of str to sequence of (height, width) uint8
        Each camera's grey images; position in the sequence = frame (the
        cameras synchronised by frame index).
    board : Chessboard or Charuco
    inverted : bool
        The print is white on black: images are inverted before detection.
        False: an image where the board is not found is tried inverted.

    Returns
    -------
    pandas.DataFrame
        Columns ``frame`` (int), ``camera`` (str), ``corner_id`` (int), ``x``,
        ``y`` (float, px); views with fewer than the board's ``min_corners``
        (ChArUco) or an incomplete chessboard are left out. Corners refined
        by :func:`calib.board.find_corners` (window scaled to the squares).
    """
    rows = []
    for cam, images in images_by_camera.items():
        for f, img in enumerate(images):
            img = np.asarray(img)
            if img.ndim != 2 or img.dtype != np.uint8:
                raise BoardCalibrationError(f"camera {cam!r}, frame {f}: expected a 2-D uint8 grey "
                                            f"image, got {img.dtype} {img.shape}")
            found = find_corners(img, board, True if inverted else None)
            if found is None:
                continue
            ids, uv = found.ids, found.uv
            rows += [(f, str(cam), int(i), float(x), float(y)) for i, (x, y) in zip(ids, uv)]
    table = pd.DataFrame(rows, columns=list(_COLUMNS))
    return table.astype({"frame": np.int64, "corner_id": np.int64})
