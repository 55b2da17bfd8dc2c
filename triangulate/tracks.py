"""Trajectories: link 3D points frame to frame, fill short gaps, label with marker sets.

The input is the 3D points table (docs/conventions.md) (``frame``, ``point``, ``x``,
``y``, ``z`` in metres, ``n_cams``, ``rms_px``, and any other per-point
columns, such as the blobs each point used). :func:`link_tracks` adds a
``track`` column: each track follows one marker through the take, across
brief occlusions. :func:`triangulate.gaps.fill_gaps` adds interpolated rows for the frames a
track misses (``filled = True``) where the two sides of the gap agree within
a stated error (``max_fill_error_m``). :func:`label_tracks` adds a ``label``
column from :class:`MarkerSet` s, named lists of markers with known
inter-marker distances (a calibration wand, the study's bar, a rigid
cluster). :func:`track_points` does all three.

Linking, per frame (see :class:`TrackerConfig` for the settings):

1. every track that may still take a point is predicted at constant velocity
   (a track seen once: where it was). Its gate grows with the frames ``k``
   since it was seen and allows for its own measured acceleration,
   ``gate_m * k + a (k dt)**2 / 2``; and it is never wider than
   ``spacing_fraction`` (1/2) of the distance to the nearest other track's
   prediction, nor is a point taken farther than that fraction of its
   distance to the nearest other point: a track and a point pair only when
   each is the other's nearest, so a track whose marker vanished cannot take
   a neighbour's point;
2. the tracks seen in the previous frame (live) are assigned first, by an
   assignment that never forces a match (a track left unmatched and a point
   left free each have a finite cost; a pair outside its gate is never
   made);
3. a crowded live track (one whose gate the spacing narrowed: its
   extrapolation may miss by more than half the distance to the next
   track, as in a rigid cluster on an accelerating hand) is predicted again
   by its own prediction plus the median miss of its nearest matched
   neighbours that are at least ``group_ratio`` times as sparse (markers of
   one segment miss alike, and the sparser ones matched unambiguously), and
   these tracks are assigned again to the points the others left;
4. a live track still left out is predicted again from its nearest matched
   neighbours' motion and offered the points still free, its gate capped by
   half the distance to the points taken and to the other such tracks;
5. then the lost tracks (confirmed tracks, ``min_length`` points or more,
   unseen for up to ``max_missed`` frames; younger tracks may skip one frame
   only), their gates capped by the live tracks too; a crowded lost track is
   first moved by the median drift, since the frame it was last seen, of its
   sparser live neighbours (their points now against their constant-velocity
   extrapolations from that frame); a point inside the gate
   of a live track that was left out is not theirs: lost tracks never outrank
   live ones;
6. every point still free starts a new track.

Every gate is at most ``max_gate_m``. The loop runs in :mod:`triangulate.track_step`
(compiled, ``triangulate/_track.c``, when built).

:func:`trajectories` arranges a tracked table as the suite's
:class:`mocap.trajectories.Trajectories` (re-exported here).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from mocap.errors import MocapError
from mocap.options import option, validate
from mocap.trajectories import MarkerDataError, Trajectories, check_points_table, check_rate
from triangulate.track_step import _Tracks, link_frames

__all__ = [
    "TrackLinker",
    "TrackerConfig",
    "TrackingError",
    "link_tracks",
    "trajectories",
    "Trajectories",
]

log = logging.getLogger(__name__)

_XYZ = ["x", "y", "z"]


class TrackingError(MocapError):
    """A points table, a setting or a marker set that tracking cannot use."""


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :func:`link_tracks` and :func:`fill_gaps`.

    Attributes
    ----------
    gate_m : float
        Distance from the prediction always accepted a frame since the track
        was last seen, metres: the reconstruction noise (0.1 to 1 mm) of a
        velocity extrapolated from two noisy points, and small glitches.
    accel_max_mps2 : float
        Largest acceleration a gate allows for, m/s^2 (the real Qualisys walk:
        constant-velocity extrapolation misses by up to what 60 to 200 m/s^2
        would give); also the gate of a track that has no measured
        acceleration yet.
    accel_gain : float
        A track's gate allows for this many times its own measured
        acceleration (the largest recent one), between ``accel_min_mps2`` and
        ``accel_max_mps2``.
    accel_min_mps2 : float
        Least acceleration a gate allows for, m/s^2.
    spacing_fraction : float
        A gate is never wider than this fraction of the distance from the
        track's prediction to the nearest other track's, nor a point taken
        farther than this fraction of its distance to the nearest other point
        of its frame: at 0.5 a track and a point can pair only when each is
        the other's nearest, so a track whose marker vanished cannot take a
        neighbour's point.
    max_gate_m : float
        Largest gate, metres, however long a track has been lost.
    speed_max_mps : float
        Largest speed, m/s: the gate of a track seen only once (whose
        velocity is unknown) is ``gate_m + speed_max_mps * k dt``.
    neighbours : int
        A live track the assignment left out is predicted again from the
        motion of this many nearest matched tracks (within
        ``neighbour_radius_m``) and offered the points still free: markers
        of one body segment miss their own extrapolations alike. 0: never.
    neighbour_radius_m : float
        Farthest neighbour used, metres.
    group_ratio : float
        A crowded live track (its motion gate narrowed by ``spacing_fraction``)
        is predicted again from the median miss of its ``neighbours`` nearest
        matched tracks (within ``neighbour_radius_m``) whose own spacing is at
        least this many times its own, and assigned again: a rigid cluster
        whose segment accelerates keeps its identities. 0: never.
    max_missed : int
        Frames a track may go unseen and still take a point again.
    min_length : int
        Tracks with fewer measured points than this get ``track = -1``
        (spurious points, ghosts).
    start_views : int
        A track is kept only if one of its points was seen by at least this
        many cameras (the points table's ``n_cams``; no such column: not
        applied). Two-view points are where chance pairs of stray blobs live
        (their rays always meet within the tolerance of some pair of cameras);
        real markers are seen by three cameras somewhere along their track,
        so two-view points only continue tracks, as commercial systems do.
    max_gap : int
        Longest run of missing frames :func:`fill_gaps` fills, frames.
    max_fill_error_m : float
        Largest predicted error of a filled position, metres: a gap is filled
        only where the constant-velocity extrapolations from its two sides
        (velocities fitted on ``fill_context`` frames) stay within twice this
        of each other over the gap and its two ends.
    fill : {"spline", "linear"}
        Interpolation of a gap: a cubic spline through up to ``fill_context``
        measured frames on each side, or a straight line.
    fill_context : int
        Measured frames used on each side of a gap by the spline.

    Notes
    -----
    The gate of a track ``k`` frames after it was last seen is
    ``gate_m * k + a * (k dt)**2 / 2`` with ``a`` its allowed acceleration,
    capped by ``max_gate_m`` and by ``spacing_fraction``.
    """

    gate_m: float = option(0.015, "distance from the prediction always accepted a frame, metres",
                           gt=0.0)
    accel_max_mps2: float = option(100.0, "largest acceleration a gate allows for, m/s^2", gt=0.0)
    accel_gain: float = option(3.0, "gate acceleration as a multiple of the track's measured one",
                               gt=0.0)
    accel_min_mps2: float = option(20.0, "least acceleration a gate allows for, m/s^2", ge=0.0)
    spacing_fraction: float = option(0.5, "largest gate as a fraction of the distance to the "
                                     "nearest other track or point", gt=0.0, le=1.0)
    max_gate_m: float = option(0.15, "largest gate however long a track was lost, metres", gt=0.0)
    speed_max_mps: float = option(8.0, "largest speed of a marker, m/s", gt=0.0)
    max_missed: int = option(10, "frames a track may go unseen and still take a point", ge=0)
    min_length: int = option(3, "tracks with fewer measured points are dropped (track -1)", ge=0)
    start_views: int = option(3, "tracks none of whose points was seen by this many cameras are dropped "
                              "(two-view points only continue tracks: chance pairs of stray blobs start "
                              "none; needs the points' n_cams; 0: off)", ge=0)
    max_gap: int = option(10, "longest gap filled by interpolation, frames", ge=0)
    max_fill_error_m: float = option(0.01, "largest predicted error of a filled position, metres",
                                     gt=0.0)
    neighbours: int = option(3, "matched neighbours whose motion re-predicts a track left out "
                             "(0: none)", ge=0)
    neighbour_radius_m: float = option(0.3, "farthest neighbour used to re-predict a track, metres",
                                       gt=0.0)
    group_ratio: float = option(1.5, "a crowded track (its gate narrowed by the spacing) is predicted "
                                "again from matched neighbours at least this many times as sparse "
                                "(0: never)", ge=0.0)
    fill: str = option("spline", "gap interpolation: 'spline' or 'linear'", choices=("spline", "linear"))
    fill_context: int = option(4, "measured frames each side of a gap for the spline", ge=1)

    def __post_init__(self) -> None:
        validate(self)
        if self.accel_min_mps2 > self.accel_max_mps2:
            raise TrackingError(f"accel_min_mps2 ({self.accel_min_mps2}) must not exceed "
                                f"accel_max_mps2 ({self.accel_max_mps2})")


# ---------------------------------------------------------------------- input checks
def _check_points(points: pd.DataFrame, need: Sequence[str] = ("frame", *_XYZ)) -> None:
    check_points_table(points, need, TrackingError)


def _rate(rate_hz: float) -> float:
    """``rate_hz`` as a positive finite float, or a TrackingError naming it."""
    return check_rate(rate_hz, TrackingError)


# ---------------------------------------------------------------------- linking
class TrackLinker:
    """The linking of :func:`link_tracks` fed frame blocks in order, its state carried between calls.

    Feeding a take's points in consecutive blocks of whole frames gives the
    same raw track of every point as one call on the whole take (the state,
    the tracks that may still take a point, is kept between calls).

    Parameters
    ----------
    rate_hz : float
        Frame rate, Hz.
    config : TrackerConfig

    Raises
    ------
    TrackingError
        ``rate_hz`` not positive.
    """

    def __init__(self, rate_hz: float, config: TrackerConfig = TrackerConfig()) -> None:
        self.dt = 1.0 / _rate(rate_hz)
        self.config = config
        self.state = _Tracks(history=min(config.max_missed + 2, 32))
        self.alive = np.zeros(0, dtype=np.int64)  # tracks that may still take a point
        self.last_frame: int | None = None
        self._views = np.zeros(0, dtype=np.int64)  # most views of a point of each raw track
        self._has_views = False

    @property
    def counts(self) -> np.ndarray:
        """(n_tracks,) int64: measured points of each raw track so far."""
        return self.state.count[:self.state.n]

    @property
    def last_seen(self) -> np.ndarray:
        """(n_tracks,) int64: the last frame each raw track took a point."""
        return self.state.last[:self.state.n]

    def link(self, frames: np.ndarray, xyz: np.ndarray, n_views: np.ndarray | None = None) -> np.ndarray:
        """Raw track of each point of a block of frames (numbered by start, from 0 for the take).

        Parameters
        ----------
        frames : (N,) int64
            Frame of each point, sorted, all after the frames fed before.
        xyz : (N, 3) float64, m
        n_views : (N,) int, optional
            Cameras each point was seen by (for ``config.start_views``).

        Returns
        -------
        (N,) int64
            Each point's raw track (every point gets one; :meth:`renumbering`
            drops the short ones).

        Raises
        ------
        TrackingError
            Frames not sorted, or not after the last block's.
        """
        frames = np.asarray(frames, dtype=np.int64)
        track = np.full(len(frames), -1, dtype=np.int64)
        if not len(frames):
            return track
        if np.any(np.diff(frames) < 0) or (self.last_frame is not None and frames[0] <= self.last_frame):
            raise TrackingError(f"frame blocks must come in frame order: block from frame {int(frames[0])} "
                                f"after frame {self.last_frame}")
        self.last_frame = int(frames[-1])
        self.alive = link_frames(self.state, self.alive, frames, np.asarray(xyz, dtype=np.float64), track,
                                 self.dt, self.config)
        if n_views is not None:
            self._has_views = True
            n = self.state.n
            if len(self._views) < n:
                grown = np.zeros(max(n, 2 * len(self._views)), dtype=np.int64)
                grown[:len(self._views)] = self._views
                self._views = grown
            np.maximum.at(self._views, track, np.asarray(n_views, dtype=np.int64))
        return track

    def renumbering(self) -> np.ndarray:
        """(n_tracks,) int64: each raw track's final number (-1: dropped).

        A track is dropped when shorter than ``min_length``, or (when the
        points' views were given) none of its points had ``start_views``.
        The kept tracks numbered 0, 1, ... in order of first appearance (raw
        tracks start in that order), as :func:`link_tracks` numbers them.
        """
        keep = self.counts >= max(self.config.min_length, 1)
        if self._has_views and self.config.start_views > 0:
            keep &= self._views[:len(keep)] >= self.config.start_views
        renum = np.full(len(keep), -1, dtype=np.int64)
        renum[keep] = np.arange(int(keep.sum()))
        return renum


def link_tracks(points: pd.DataFrame, rate_hz: float, config: TrackerConfig = TrackerConfig()
                ) -> pd.DataFrame:
    """Link 3D points frame to frame into tracks.

    Parameters
    ----------
    points : pandas.DataFrame
        3D points table: ``frame`` (int) and ``x``, ``y``, ``z`` (float, m,
        finite), one row per point, any other columns; any row order.
    rate_hz : float
        Frame rate, Hz (frame numbers are ``rate_hz`` per second).
    config : TrackerConfig
        Gates, how long a lost track waits, shortest track kept.

    Returns
    -------
    pandas.DataFrame
        ``points`` sorted by frame (then by its original order), with a new
        ``track`` column (int64): the same number for the points of one
        marker, numbered 0, 1, ... in order of first appearance; -1 for
        points of tracks shorter than ``config.min_length``.

    Raises
    ------
    TrackingError
        If a column is missing, a frame is not an integer, a coordinate is
        not finite, or ``rate_hz`` is not positive.

    Examples
    --------
    >>> pts = pd.DataFrame({"frame": [0, 0, 1, 1], "x": [0.0, 1.0, 1.001, 0.001],
    ...                     "y": 0.0, "z": 1.0})
    >>> link_tracks(pts, 100.0, TrackerConfig(min_length=1))["track"].tolist()
    [0, 1, 1, 0]
    """
    _check_points(points)
    linker = TrackLinker(rate_hz, config)
    out = points.sort_values("frame", kind="stable").reset_index(drop=True)
    frames = out["frame"].to_numpy(np.int64)
    views = out["n_cams"].to_numpy(np.int64) if "n_cams" in out.columns else None
    track = linker.link(frames, out[_XYZ].to_numpy(np.float64), views)
    renum = linker.renumbering()
    out["track"] = renum[track] if len(track) else track
    n_kept = int((renum >= 0).sum())
    log.info("linked %d points of %d frames into %d tracks (%d points left out)", len(out),
             len(np.unique(frames)), n_kept, int((out["track"].to_numpy() < 0).sum()))
    return out


# ---------------------------------------------------------------------- trajectories
def trajectories(points: pd.DataFrame, by: str = "auto", order: Sequence[str] = (),
                 rate_hz: float | None = None) -> Trajectories:
    """Arrange a tracked points table as (n_frames, n_markers, 3) trajectories.

    :meth:`mocap.trajectories.Trajectories.from_table` with this stage's error.

    Parameters
    ----------
    points : pandas.DataFrame
        Output of :func:`link_tracks` (or :func:`fill_gaps` /
        :func:`label_tracks`); rows with ``track = -1`` are left out.
    by : {"auto", "track", "label"}
        One column per track, or per label (tracks of one label merged; the
        labels ordered by their first frame, then by name; then unlabelled
        tracks one column each, by track number); ``"auto"`` uses labels
        when the table has a ``label`` column.
    order : sequence of str
        Labels to put first, in this order (for example a marker set's);
        labels not in the table are skipped.
    rate_hz : float, optional
        Frame rate, Hz, kept in the result.

    Returns
    -------
    Trajectories
        ``labels`` (the label, or ``"track<N>"``), ``frames`` consecutive
        from the table's first to its last, ``positions`` (n_frames,
        n_markers, 3) m with NaN where missing, ``filled`` and ``tracks``.

    Raises
    ------
    TrackingError
        If the table has no ``track`` column, or two rows of one column fall
        on the same frame.
    """
    try:
        return Trajectories.from_table(points, by=by, order=order, rate_hz=rate_hz)
    except MarkerDataError as e:
        raise TrackingError(str(e)) from None
