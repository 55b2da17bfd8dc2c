"""What a recording holds and how it draws (:class:`RecordingOptions`), and the checks of what is logged.

Split from :mod:`studio.recording` (which re-exports :class:`RecordingOptions`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from mocap.options import option, validate
from studio.rrd import RecordingError

__all__ = ["RecordingOptions"]


def _require(table: pd.DataFrame, columns: Sequence[str], what: str) -> None:
    if not isinstance(table, pd.DataFrame):
        raise RecordingError(f"{what} must be a DataFrame, got {type(table).__name__}")
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise RecordingError(f"{what} table lacks column(s) {missing} (has {list(table.columns)})")


def _counts(frame_col: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Rows of each of ``frames`` in a sorted frame column."""
    return np.searchsorted(frame_col, frames, side="right") - np.searchsorted(frame_col, frames, side="left")


def _frame_numbers(frames, what: str) -> np.ndarray:
    """A sequence of frame numbers as sorted unique (n,) int64; RecordingError if it is not one."""
    arr = np.asarray(frames)
    if arr.ndim != 1 or not (arr.size == 0 or np.issubdtype(arr.dtype, np.integer)):
        raise RecordingError(f"{what} must be a 1-D sequence of integer frame numbers, got "
                             f"{arr.dtype} of shape {arr.shape}")
    return np.unique(arr.astype(np.int64))


@dataclass(frozen=True)
class RecordingOptions:
    """What a recording holds and how it draws (the run config's ``[recording]`` table)."""

    enabled: bool = option(True, "write recording.rrd")
    images: bool = option(True, "include the camera images (the bulk of the file)")
    image_format: str = option("jpeg", "'jpeg' or 'png' (lossless; always used for 16-bit images)",
                               choices=("jpeg", "png"))
    jpeg_quality: int = option(90, "JPEG quality, 1-100", ge=1, le=100)
    track_history_frames: int = option(30, "frames of recent positions drawn behind each track", ge=1)
    detection_radius_px: float = option(2.0, "radius of a drawn detection, pixels", gt=0.0)

    def __post_init__(self) -> None:
        validate(self)
