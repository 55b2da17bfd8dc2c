"""Marker trajectories: the one array form of labelled 3D marker paths the suite passes around.

A :class:`Trajectories` is one row per frame and one column per marker:
what the tracking stage produces (:func:`triangulate.tracks.trajectories`),
what the C3D and TRC readers return (:mod:`mocap.motion_files`), and what
the simulator's walking take is driven by (:mod:`datasets.walking`).

:meth:`Trajectories.from_table` arranges the suite's tracked 3D points table
(``frame``, ``track``, ``x``, ``y``, ``z`` in metres, optional ``label`` and
``filled``; one row per point) into that form.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from mocap.errors import MocapError

__all__ = ["MarkerDataError", "Trajectories", "check_points_table", "check_rate"]

_XYZ = ["x", "y", "z"]


class MarkerDataError(MocapError):
    """Marker data (trajectories, a points table, a rate, a motion file) that cannot be used."""


def check_rate(rate_hz: float, error: type[ValueError] = MarkerDataError, name: str = "rate_hz") -> float:
    """``rate_hz`` as a positive finite float, or ``error`` naming it.

    Parameters
    ----------
    rate_hz : float
        A frame rate, Hz.
    error : type of ValueError
        The error raised for a value that is not a positive finite number.
    name : str
        The name the message gives the value.

    Returns
    -------
    float
        ``float(rate_hz)``.
    """
    try:
        r = float(rate_hz)
    except (TypeError, ValueError):
        r = np.nan
    if not (np.isfinite(r) and r > 0):
        raise error(f"{name} must be positive and finite, got {rate_hz!r}")
    return r


def check_points_table(points: pd.DataFrame, need: Sequence[str] = ("frame", *_XYZ),
                       error: type[ValueError] = MarkerDataError) -> None:
    """Check a 3D points table: a DataFrame with columns ``need``, finite x/y/z, integer frames.

    Parameters
    ----------
    points : pandas.DataFrame
        ``frame`` (int) and ``x``, ``y``, ``z`` (float, m), other columns as ``need`` asks.
    need : sequence of str
        Columns the table must have.
    error : type of ValueError
        The error raised, naming the fault.
    """
    if not isinstance(points, pd.DataFrame):
        raise error(f"points must be a pandas DataFrame, got {type(points).__name__}")
    missing = [c for c in need if c not in points.columns]
    if missing:
        raise error(f"points table lacks column(s) {missing}; it has {list(points.columns)}")
    if len(points) and not np.all(np.isfinite(points[_XYZ].to_numpy(np.float64))):
        raise error("points table has non-finite x, y or z (drop unreconstructed points first)")
    frame = points["frame"].to_numpy()
    if len(frame) and not (np.issubdtype(frame.dtype, np.integer)
                           or (np.issubdtype(frame.dtype, np.floating) and np.all(frame == np.round(frame)))):
        raise error(f"points table's frame column must hold integers, got dtype {frame.dtype}")


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Trajectories:
    """Labelled 3D marker trajectories: one row per frame, one column per marker.

    Built from arrays (copied, read-only) and validated when built.

    Parameters
    ----------
    labels : tuple of str
        One per marker (column): a marker's label, or ``"track<N>"`` for an
        unlabelled track.
    positions : (n_frames, n_markers, 3) float64
        Marker centres, metres; NaN where a marker is missing.
    rate_hz : float or None
        Frame rate, Hz; None where unknown (a points table carries none).
    frames : (n_frames,) int64, optional
        Frame numbers, 0-based (a file's first frame is 0 when it is C3D
        frame 1); default ``0 .. n_frames - 1``.
    filled : (n_frames, n_markers) bool, optional
        True where a position was interpolated, not measured; default all False.
    residual_mm : (n_frames, n_markers) float64, optional
        Per-sample residual, mm, the C3D way: -1 missing, 0 filled, positive
        measured; None when not known.
    tracks : tuple of tuple of int, optional
        The track numbers merged into each column (several for a label whose
        marker was tracked in pieces); None when not from tracking.
    source : str
        Where the data came from (a file path, a generator and its seed).

    Raises
    ------
    MarkerDataError
        If a shape does not match the labels and frames, the frames are not
        integers, or the rate is not positive.
    """

    labels: tuple[str, ...]
    positions: np.ndarray
    rate_hz: float | None = None
    frames: np.ndarray | None = None
    filled: np.ndarray | None = None
    residual_mm: np.ndarray | None = None
    tracks: tuple[tuple[int, ...], ...] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        labels = tuple(str(s) for s in self.labels)
        pos = np.array(self.positions, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[1:] != (len(labels), 3):
            raise MarkerDataError(f"Trajectories.positions must have shape (n_frames, {len(labels)}, 3) "
                                  f"for {len(labels)} labels, got {pos.shape}")
        shape = pos.shape[:2]
        frames = np.arange(shape[0]) if self.frames is None else np.asarray(self.frames)
        if frames.shape != (shape[0],) or (len(frames) and not np.issubdtype(frames.dtype, np.integer)):
            raise MarkerDataError(f"Trajectories.frames must be ({shape[0]},) integers for positions "
                                  f"{pos.shape}, got {frames.dtype} of shape {frames.shape}")
        filled = np.zeros(shape, dtype=bool) if self.filled is None else np.array(self.filled, dtype=bool)
        if filled.shape != shape:
            raise MarkerDataError(f"Trajectories.filled must be {shape}, got {filled.shape}")
        res = self.residual_mm
        if res is not None:
            res = np.array(res, dtype=np.float64)
            if res.shape != shape:
                raise MarkerDataError(f"Trajectories.residual_mm must be {shape}, got {res.shape}")
            res = _frozen(res)
        tracks = self.tracks
        if tracks is not None:
            tracks = tuple(tuple(int(t) for t in m) for m in tracks)
            if len(tracks) != len(labels):
                raise MarkerDataError(f"Trajectories.tracks must hold one tuple per label ({len(labels)}), "
                                      f"got {len(tracks)}")
        rate = None if self.rate_hz is None else check_rate(self.rate_hz, MarkerDataError,
                                                            "Trajectories.rate_hz")
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "positions", _frozen(pos))
        object.__setattr__(self, "rate_hz", rate)
        object.__setattr__(self, "frames", _frozen(frames.astype(np.int64)))
        object.__setattr__(self, "filled", _frozen(filled))
        object.__setattr__(self, "residual_mm", res)
        object.__setattr__(self, "tracks", tracks)
        object.__setattr__(self, "source", str(self.source))

    @property
    def n_frames(self) -> int:
        """Number of frames (rows)."""
        return self.positions.shape[0]

    @property
    def n_markers(self) -> int:
        """Number of markers (columns)."""
        return self.positions.shape[1]

    def marker(self, label: str) -> np.ndarray:
        """(n_frames, 3) float64, metres: the trajectory of the marker named ``label``."""
        try:
            return self.positions[:, self.labels.index(label)]
        except ValueError:
            where = f" in {self.source}" if self.source else ""
            raise MarkerDataError(f"no marker labelled {label!r}{where}; labels: {self.labels[:10]}"
                                  + (" ..." if len(self.labels) > 10 else "")) from None

    @classmethod
    def from_table(cls, points: pd.DataFrame, by: str = "auto", order: Sequence[str] = (),
                   rate_hz: float | None = None) -> Trajectories:
        """Arrange a tracked points table as trajectories.

        Parameters
        ----------
        points : pandas.DataFrame
            ``frame`` (int), ``track`` (int; rows with -1 are left out),
            ``x``, ``y``, ``z`` (float, m), optional ``label`` (str, ``""``
            unlabelled) and ``filled`` (bool); one row per point, any order.
        by : {"auto", "track", "label"}
            One column per track, or per label (tracks of one label merged; the
            labels ordered by their first frame, then by name; then unlabelled
            tracks one column each, by track number); ``"auto"`` uses labels
            when the table has a ``label`` column.
        order : sequence of str
            Labels to put first, in this order (for example a marker set's);
            labels not in the table are skipped.
        rate_hz : float, optional
            Frame rate of the table, Hz, kept in the result.

        Returns
        -------
        Trajectories
            Frames consecutive from the table's first to its last; labels the
            table's or ``"track<N>"``; ``tracks`` the track numbers of each column.

        Raises
        ------
        MarkerDataError
            If the table has no ``track`` column, or two rows of one column fall
            on the same frame.
        """
        check_points_table(points, ("frame", "track", *_XYZ))
        if by not in ("auto", "track", "label"):
            raise MarkerDataError(f"by must be 'auto', 'track' or 'label', got {by!r}")
        use_label = "label" in points.columns if by == "auto" else by == "label"
        if use_label and "label" not in points.columns:
            raise MarkerDataError("by='label' needs a 'label' column (see triangulate.tracks.label_tracks)")
        df = points[points["track"].to_numpy() >= 0].sort_values("frame", kind="stable")
        trk = df["track"].to_numpy(np.int64)
        lab = (df["label"].fillna("").astype(str).to_numpy(object) if use_label
               else np.full(len(df), "", dtype=object))
        is_lab = lab != ""
        # Columns: labels by first frame (then name), then unlabelled tracks in track order.
        lab_names, lab_first, lab_col = np.unique(lab[is_lab].astype(str), return_index=True,
                                                  return_inverse=True)
        first_frame = df["frame"].to_numpy(np.int64)[is_lab][lab_first]
        wanted = {str(s): i for i, s in enumerate(order)}
        key = np.array([wanted.get(s, len(wanted)) for s in lab_names], dtype=np.int64)
        rank = np.empty(len(lab_names), dtype=np.int64)
        rank[np.lexsort((first_frame, key))] = np.arange(len(lab_names))  # ties: by name
        trk_ids, trk_col = np.unique(trk[~is_lab], return_inverse=True)
        col = np.empty(len(df), dtype=np.int64)
        col[is_lab] = rank[lab_col]
        col[~is_lab] = len(lab_names) + trk_col
        names = tuple(str(s) for s in lab_names[np.argsort(rank)]) + tuple(f"track{t}" for t in trk_ids)
        fr = df["frame"].to_numpy(np.int64)
        lo, hi = (int(fr.min()), int(fr.max())) if len(fr) else (0, -1)
        frames = np.arange(lo, hi + 1, dtype=np.int64)
        pos = np.full((len(frames), len(names), 3), np.nan)
        row = fr - lo
        flat = row * len(names) + col
        if len(np.unique(flat)) != len(flat):
            raise MarkerDataError("two points of one trajectory fall on the same frame")
        pos[row, col] = df[_XYZ].to_numpy(np.float64)
        filled = np.zeros(pos.shape[:2], dtype=bool)
        if "filled" in df.columns:
            filled[row, col] = df["filled"].to_numpy(bool)
        pairs = np.unique(np.column_stack([col, trk]), axis=0)  # (column, track), sorted by column
        split = np.split(pairs[:, 1], np.flatnonzero(np.diff(pairs[:, 0])) + 1) if len(pairs) else []
        members = tuple(tuple(int(t) for t in s) for s in split)
        return cls(names, pos, rate_hz, frames=frames, filled=filled, tracks=members)
