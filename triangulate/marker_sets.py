"""Marker sets: named lists of markers with known distances, and labelling tracks with them.

A :class:`MarkerSet` (a calibration wand, the study's bar, a rigid cluster)
says which distances its markers keep. :func:`label_tracks` compares every
pair of tracks' distance over the frames they share with those distances
and finds the assignment of tracks to the set's markers that fits best,
adding ``label`` and ``marker_set`` columns to a tracked points table.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from triangulate.gaps import fill_gaps
from triangulate.labelling import (
    label_set,
    pair_stats,
    pair_stats_blocks,
    resolve_mirrors,
    resolve_mirrors_blocks,
)
from triangulate.tracks import (
    _XYZ,
    TrackerConfig,
    TrackingError,
    _check_points,
    link_tracks,
    trajectories,
)

__all__ = ["MarkerSet", "label_position_blocks", "label_positions", "label_tracks", "track_points"]

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------- marker sets
@dataclass(frozen=True, eq=False)
class MarkerSet:
    """A named list of markers with the distances expected between them.

    Attributes
    ----------
    name : str
        E.g. ``"wand"``.
    labels : tuple of str
        One per marker, unique across the marker sets used together.
    distances_m : (n, n) float64
        Expected distance between markers ``i`` and ``j``, metres; symmetric,
        NaN where the pair is not rigid (not used to label).
    tolerance_m : float
        Largest difference between a measured and an expected distance, metres.
    segments : tuple of (str, tuple of str)
        Named groups of markers that move together (a pelvis, a thigh): their
        distances are the known ones; empty when the set does not say.
        :mod:`triangulate.marker_set_files` reads and writes them.
    positions_m : (n, 3) float64 or None
        The markers' positions in any frame of the set (a rigid cluster made
        by :meth:`from_positions`), metres; None when only distances are
        known. Distances cannot tell a set from its mirror image: where a
        relabelling of the set keeps every distance within the tolerance
        (a near-symmetric cluster), the positions decide by a rigid fit
        (:func:`triangulate.labelling.resolve_mirrors`).

    Raises
    ------
    TrackingError
        If the labels are not unique, the matrix is not (n, n), symmetric,
        non-negative, a segment names a marker that is not in ``labels``, or
        ``positions_m`` is not (n, 3) finite.
        A set may have no finite distance yet (a file whose segments'
        distances are to be learned); :func:`label_tracks` refuses it.

    Examples
    --------
    >>> wand = MarkerSet.from_offsets("wand", ("w0", "w1", "w2"), (0.0, 0.15, 0.5))
    >>> float(wand.distances_m[0, 2])
    0.5
    """

    name: str
    labels: tuple[str, ...]
    distances_m: np.ndarray
    tolerance_m: float = 0.005
    segments: tuple[tuple[str, tuple[str, ...]], ...] = ()
    positions_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        labels = tuple(str(s) for s in self.labels)
        d = np.array(self.distances_m, dtype=np.float64)
        n = len(labels)
        if n < 2 or len(set(labels)) != n:
            raise TrackingError(f"marker set {self.name!r}: needs 2 or more unique labels, got {labels}")
        if d.shape != (n, n):
            raise TrackingError(f"marker set {self.name!r}: distances_m must be ({n}, {n}), got {d.shape}")
        off = ~np.eye(n, dtype=bool)
        fin = np.isfinite(d)
        if not np.array_equal(fin, fin.T) or not np.allclose(d[fin], d.T[fin], atol=1e-9) \
                or np.any(d[fin & off] <= 0):
            raise TrackingError(f"marker set {self.name!r}: distances_m must be symmetric and positive "
                                "off the diagonal")
        tol = float(self.tolerance_m)
        if not (np.isfinite(tol) and tol > 0):
            raise TrackingError(f"marker set {self.name!r}: tolerance_m must be positive, got {tol!r}")
        segments = tuple((str(seg), tuple(str(m) for m in members)) for seg, members in self.segments)
        for seg, members in segments:
            missing = [m for m in members if m not in labels]
            if missing or len(set(members)) != len(members):
                raise TrackingError(f"marker set {self.name!r}: segment {seg!r} must name distinct "
                                    f"markers of the set, got {members} (not in the set: {missing})")
        if self.positions_m is not None:
            pos = np.array(self.positions_m, dtype=np.float64)
            if pos.shape != (n, 3) or not np.isfinite(pos).all():
                raise TrackingError(f"marker set {self.name!r}: positions_m must be ({n}, 3) finite, metres, "
                                    f"got shape {pos.shape}")
            pos.setflags(write=False)
            object.__setattr__(self, "positions_m", pos)
        np.fill_diagonal(d, 0.0)
        d.setflags(write=False)
        object.__setattr__(self, "segments", segments)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "distances_m", d)
        object.__setattr__(self, "tolerance_m", tol)

    @classmethod
    def from_positions(cls, name: str, labels: Sequence[str], positions_m, tolerance_m: float = 0.005
                       ) -> MarkerSet:
        """A rigid set from marker positions in any frame: (n, 3) float, metres."""
        p = np.asarray(positions_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise TrackingError(f"marker set {name!r}: positions_m must be (n, 3), got {p.shape}")
        return cls(name, tuple(labels), np.linalg.norm(p[:, None] - p[None], axis=2), tolerance_m,
                   positions_m=p)

    @classmethod
    def from_offsets(cls, name: str, labels: Sequence[str], offsets_m, tolerance_m: float = 0.005
                     ) -> MarkerSet:
        """A collinear set (a bar, a wand) from offsets along it: (n,) float, metres."""
        o = np.asarray(offsets_m, dtype=np.float64)
        if o.ndim != 1:
            raise TrackingError(f"marker set {name!r}: offsets_m must be 1-D, got shape {o.shape}")
        return cls(name, tuple(labels), np.abs(o[:, None] - o[None]), tolerance_m)


def label_tracks(points: pd.DataFrame, marker_sets: Sequence[MarkerSet], *, min_overlap: int = 10,
                 min_markers: int | None = None, min_support: int = 2) -> pd.DataFrame:
    """Name tracks after the markers of marker sets, from their inter-marker distances.

    For each pair of tracks, the median and the spread (10th to 90th
    percentile) of their distance over the frames they share (at least
    ``min_overlap``); a pair fits an expected distance when the median is
    within the set's tolerance of it and the spread within twice that
    (:mod:`triangulate.labelling`). For each set, seeds (up to four
    mutually rigid markers of a segment: the assignment with the most
    markers, then the smallest error, no two tracks contradicting) and then
    growth one track at a time: a free track is named after the marker whose
    labelled rigid partners it fits most (at least ``min_support``, none it
    contradicts), when that marker is its clear best and it is the marker's
    clear best among the tracks seen with it. A piece of a marker tracked in
    pieces gets the label from its rigid neighbours, provided it does not
    overlap in time the label's other pieces: labels are kept across gaps.
    Tied candidates stay unlabelled (their count is logged): never a name
    when unsure. The cost grows with markers x tracks a step, not with the
    number of possible assignments: 55 markers label in well under a second.

    A set with a symmetry (the study's bar, equally spaced) gets one of its
    equivalent labellings; a set with positions (:meth:`MarkerSet.from_positions`)
    whose mirror image fits the distances too is told from it by a rigid fit
    of the positions, frame by frame. One instance of each set is looked for.

    Parameters
    ----------
    points : pandas.DataFrame
        Output of :func:`link_tracks` or :func:`fill_gaps` (filled rows are
        not used to decide, but are labelled with their track).
    marker_sets : sequence of MarkerSet
    min_overlap : int
        Frames two tracks must share for their distance to count.
    min_markers : int, optional
        Least number of a set's markers to label at once; default
        ``min(3, n)`` for a set of ``n``.
    min_support : int
        Labelled rigid partners a track must fit to be named by growth (a
        marker with fewer rigid partners needs all of them).

    Returns
    -------
    pandas.DataFrame
        ``points`` with a ``label`` column (str; ``""`` where unlabelled) and
        ``marker_set`` (str; the set's name, ``""`` where unlabelled).

    Raises
    ------
    TrackingError
        If the table has no ``track`` column, labels repeat across sets or a
        set has no distance.
    """
    _check_points(points, ("frame", "track", *_XYZ))
    measured = points[~points["filled"].to_numpy(bool)] if "filled" in points.columns else points
    tr = trajectories(measured, by="track")
    n_tracks = len(tr.tracks)
    track_ids = np.array([m[0] for m in tr.tracks], dtype=np.int64)
    label_of, set_of = label_positions(tr.positions, marker_sets, min_overlap=min_overlap,
                                       min_markers=min_markers, min_support=min_support)
    out = points.copy()
    index = np.full(int(track_ids.max()) + 2 if n_tracks else 1, -1, dtype=np.int64)
    index[track_ids] = np.arange(n_tracks)
    trk = out["track"].to_numpy(np.int64)
    row = np.where(trk >= 0, index[np.clip(trk, 0, len(index) - 1)], -1)
    lab_ext, set_ext = np.append(label_of, ""), np.append(set_of, "")
    out["label"] = lab_ext[row].astype(str)
    out["marker_set"] = set_ext[row].astype(str)
    return out


def label_positions(positions: np.ndarray, marker_sets: Sequence[MarkerSet], *, min_overlap: int = 10,
                    min_markers: int | None = None, min_support: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The labels of :func:`label_tracks` for trajectories one column a track (the search, no table).

    Parameters
    ----------
    positions : (n_frames, n_tracks, 3) float64
        Metres, NaN where a track is not measured; the columns are the
        tracks in track order, the rows consecutive frames (as
        ``trajectories(measured, by="track").positions``).
    marker_sets, min_overlap, min_markers, min_support
        As :func:`label_tracks`.

    Returns
    -------
    labels : (n_tracks,) object
        Each column's label (str, ``""`` where unlabelled).
    marker_sets : (n_tracks,) object
        Each column's marker set name (str, ``""`` where unlabelled).

    Raises
    ------
    TrackingError
        Labels repeat across sets, or a set has no distance.
    """
    sets = _check_sets(marker_sets)
    n_tracks = positions.shape[1]
    label_of = np.full(n_tracks, "", dtype=object)
    set_of = np.full(n_tracks, "", dtype=object)
    if n_tracks >= 2 and sets:
        seen = np.isfinite(positions[..., 0]).astype(np.float64)  # (F, T)
        together = (seen.T @ seen) > 0
        np.fill_diagonal(together, False)
        del seen
        expected = np.concatenate([s.distances_m[np.isfinite(s.distances_m) & (s.distances_m > 0)]
                                   for s in sets])
        med, spread = pair_stats(positions, min_overlap, expected, max(s.tolerance_m for s in sets))
        for ms in sets:
            need = min(3, len(ms.labels)) if min_markers is None else int(min_markers)
            marker, unsure = label_set(ms.distances_m, ms.tolerance_m, med, spread, together,
                                       label_of == "", need, min_support)
            if ms.positions_m is not None:
                marker = resolve_mirrors(marker, positions, ms.positions_m, ms.distances_m, ms.tolerance_m)
            got = marker >= 0
            label_of[got] = np.asarray(ms.labels, dtype=object)[marker[got]]
            set_of[got] = ms.name
            log.info("marker set %s: %d of %d markers labelled on %d tracks; %d candidate tracks left "
                     "unlabelled (two markers fit them alike)", ms.name, len(set(marker[got].tolist())),
                     len(ms.labels), int(got.sum()), unsure)
    return label_of, set_of


def _check_sets(marker_sets: Sequence[MarkerSet]) -> list[MarkerSet]:
    sets = list(marker_sets)
    if not all(isinstance(s, MarkerSet) for s in sets):
        raise TrackingError("marker_sets must be a sequence of MarkerSet")
    all_labels = [lab for s in sets for lab in s.labels]
    if len(set(all_labels)) != len(all_labels):
        raise TrackingError(f"labels repeat across the marker sets: {all_labels}")
    for s in sets:
        if not np.isfinite(s.distances_m[~np.eye(len(s.labels), dtype=bool)]).any():
            raise TrackingError(f"marker set {s.name!r} has no distance to label by (learn its "
                                "segments' distances first: learn_marker_set(..., template=))")
    return sets


def label_position_blocks(blocks, n_tracks: int, marker_sets: Sequence[MarkerSet], *, min_overlap: int = 10,
                          min_markers: int | None = None, min_support: int = 2
                          ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`label_positions` of trajectories given in blocks of frames: memory flat with the take.

    Parameters
    ----------
    blocks : callable
        ``blocks()`` gives a new iterator over the trajectories' blocks,
        (B, n_tracks, 3) float64 m (NaN where unseen), consecutive frames in
        order (put together: ``label_positions``' ``positions``); called a few
        times (the pair statistics' three passes, the mirror fit's two or three).
    n_tracks : int
    marker_sets, min_overlap, min_markers, min_support
        As :func:`label_tracks`.

    Returns
    -------
    labels, marker_sets : (n_tracks,) object
        As :func:`label_positions` (the same labels: the pairs' exact
        percentiles found again in two passes,
        :func:`triangulate.labelling.pair_stats_blocks`; the mirror fits' runs
        carried across blocks, :func:`triangulate.labelling.resolve_mirrors_blocks`).

    Raises
    ------
    TrackingError
        Labels repeat across sets, or a set has no distance.
    """
    sets = _check_sets(marker_sets)
    label_of = np.full(n_tracks, "", dtype=object)
    set_of = np.full(n_tracks, "", dtype=object)
    if n_tracks >= 2 and sets:
        expected = np.concatenate([s.distances_m[np.isfinite(s.distances_m) & (s.distances_m > 0)]
                                   for s in sets])
        med, spread, together = pair_stats_blocks(blocks, n_tracks, min_overlap, expected,
                                                  max(s.tolerance_m for s in sets))
        for ms in sets:
            need = min(3, len(ms.labels)) if min_markers is None else int(min_markers)
            marker, unsure = label_set(ms.distances_m, ms.tolerance_m, med, spread, together,
                                       label_of == "", need, min_support)
            if ms.positions_m is not None:
                marker = resolve_mirrors_blocks(marker, blocks, ms.positions_m, ms.distances_m,
                                                ms.tolerance_m)
            got = marker >= 0
            label_of[got] = np.asarray(ms.labels, dtype=object)[marker[got]]
            set_of[got] = ms.name
            log.info("marker set %s: %d of %d markers labelled on %d tracks (in blocks); %d candidate "
                     "tracks left unlabelled", ms.name, len(set(marker[got].tolist())), len(ms.labels),
                     int(got.sum()), unsure)
    return label_of, set_of


def track_points(points: pd.DataFrame, rate_hz: float, config: TrackerConfig | None = None,
                 marker_sets: Sequence[MarkerSet] = ()) -> pd.DataFrame:
    """Link, fill gaps, and (with marker sets) label: the tracking stage in one call.

    Parameters
    ----------
    points : pandas.DataFrame
        3D points table (``frame``, ``x``, ``y``, ``z`` m, ...).
    rate_hz : float
        Frame rate, Hz.
    config : TrackerConfig
    marker_sets : sequence of MarkerSet
        When given, a ``label`` and a ``marker_set`` column are added.

    Returns
    -------
    pandas.DataFrame
        Columns of ``points`` plus ``track``, ``filled`` (and ``label``,
        ``marker_set``); see :func:`link_tracks`, :func:`fill_gaps`,
        :func:`label_tracks`.
    """
    config = config if config is not None else TrackerConfig()
    out = fill_gaps(link_tracks(points, rate_hz, config), config)
    if marker_sets:
        out = label_tracks(out, marker_sets)
    return out
