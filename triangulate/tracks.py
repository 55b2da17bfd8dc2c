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
3. a live track left out is predicted again from its nearest matched
   neighbours' motion (markers of one segment miss their extrapolations
   alike) and offered the points still free;
4. then the lost tracks (confirmed tracks, ``min_length`` points or more,
   unseen for up to ``max_missed`` frames; younger tracks may skip one frame
   only), their gates capped by the live tracks too; a point inside the gate
   of a live track that was left out is not theirs: lost tracks never outrank
   live ones;
5. every point still free starts a new track.

Every gate is at most ``max_gate_m``.

:func:`trajectories` arranges a tracked table as the suite's
:class:`mocap.trajectories.Trajectories` (re-exported here).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from mocap.errors import MocapError
from mocap.options import option, validate
from mocap.trajectories import MarkerDataError, Trajectories, check_points_table, check_rate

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
_ACC_DECAY = 0.8  # a track's acceleration estimate: the largest recent one, decaying by this a frame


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
class _Tracks:
    """Growing state of all tracks.

    Last position (m), velocity (m/frame), acceleration magnitude (m/frame^2,
    the largest recent one, decaying), last frame seen, number of points.
    """

    def __init__(self, capacity: int = 64) -> None:
        self.n = 0
        self.pos = np.zeros((capacity, 3))
        self.vel = np.zeros((capacity, 3))
        self.acc = np.zeros(capacity)
        self.last = np.zeros(capacity, dtype=np.int64)
        self.count = np.zeros(capacity, dtype=np.int64)

    def start(self, p: np.ndarray, frame: int) -> np.ndarray:
        first, need = self.n, self.n + len(p)
        if need > len(self.last):  # grow by doubling: amortised O(1) a track
            cap = max(need, 2 * len(self.last))
            for name in ("pos", "vel", "acc", "last", "count"):
                old = getattr(self, name)
                new = np.zeros((cap, *old.shape[1:]), dtype=old.dtype)
                new[:first] = old[:first]
                setattr(self, name, new)
        self.pos[first:need] = p
        self.vel[first:need] = 0.0
        self.acc[first:need] = 0.0
        self.last[first:need] = frame
        self.count[first:need] = 1
        self.n = need
        return np.arange(first, need)

    def update(self, ids: np.ndarray, p: np.ndarray, frame: int) -> None:
        k = (frame - self.last[ids]).astype(np.float64)
        vel = p - self.pos[ids]
        vel /= k[:, None]
        dv = vel - self.vel[ids]
        acc = np.sqrt(np.einsum("ij,ij->i", dv, dv))
        acc /= k
        self.acc[ids] = np.where(self.count[ids] >= 2, np.maximum(acc, _ACC_DECAY * self.acc[ids]), 0.0)
        self.vel[ids] = vel
        self.pos[ids] = p
        self.last[ids] = frame
        self.count[ids] += 1


def _assign(d2: np.ndarray, gate2: np.ndarray, cap2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gated assignment of T tracks to N points that never forces a match.

    ``d2`` (T, N) m^2: squared distance of each track's prediction to each point;
    ``gate2`` (T,) m^2: each track's squared gate; ``cap2`` (N,) m^2: how far
    from each point a prediction may be, squared. A pair is allowed when its
    distance is within both. Among the allowed pairs the assignment minimises
    the sum of ``d2 / gate2`` over the pairs made plus 1/2 for every track left
    unmatched and 1/2 for every point left free: a pair is never made because
    it is the only one left, only because it is inside its gate. Pairs without
    a rival (the track's only candidate, whose only candidate it is) are taken
    directly; the others go to ``scipy.optimize.linear_sum_assignment`` on the
    (T + N, N + T) matrix with the unmatched costs. Returns matched track
    indices and point indices.
    """
    near = d2 <= np.minimum(gate2[:, None], cap2[None, :])
    per_track, per_point = near.sum(axis=1), near.sum(axis=0)
    if per_track.max(initial=0) <= 1 and per_point.max(initial=0) <= 1:
        return np.nonzero(near)  # no rivals: the gates decide alone
    lone = near & (per_track[:, None] == 1) & (per_point[None, :] == 1)
    ti, pi = np.nonzero(lone)
    rival = near & ~lone  # rows and columns of competing pairs (a closed block)
    rows, cols = np.flatnonzero(rival.any(axis=1)), np.flatnonzero(rival.any(axis=0))
    t, n = len(rows), len(cols)
    sub_near = near[np.ix_(rows, cols)]
    big = 1e9
    cost = np.full((t + n, n + t), big)
    cost[:t, :n] = np.where(sub_near, d2[np.ix_(rows, cols)] / gate2[rows, None], big)
    cost[np.arange(t), n + np.arange(t)] = 0.5  # track left unmatched
    cost[t + np.arange(n), np.arange(n)] = 0.5  # point left free
    cost[t:, n:] = 0.0
    r, c = linear_sum_assignment(cost)
    ok = (r < t) & (c < n)
    ok[ok] = sub_near[r[ok], c[ok]]
    return np.r_[ti, rows[r[ok]]], np.r_[pi, cols[c[ok]]]


def _sq_distances(x: np.ndarray) -> np.ndarray:
    """(n, n) squared distances, m^2, between the rows of ``x`` (n, 3) m; inf on the diagonal."""
    d2 = cdist(x, x, "sqeuclidean")
    d2.flat[::len(x) + 1] = np.inf
    return d2


def _gates(state: _Tracks, ids: np.ndarray, k: np.ndarray, dt: float, cfg: TrackerConfig
           ) -> tuple[np.ndarray, np.ndarray]:
    """Predictions (T, 3) m and motion gates (T,) m of tracks ``ids`` ``k`` frames after last seen."""
    kf = k.astype(np.float64)
    count = state.count[ids]
    pred = state.pos[ids] + state.vel[ids] * kf[:, None]
    accel = np.where(count >= 3, np.clip(cfg.accel_gain * state.acc[ids] / dt ** 2,
                                         cfg.accel_min_mps2, cfg.accel_max_mps2), cfg.accel_max_mps2)
    gate = np.where(count >= 2, cfg.gate_m * kf + 0.5 * accel * (kf * dt) ** 2,
                    cfg.gate_m + cfg.speed_max_mps * kf * dt)
    return pred, np.minimum(gate, cfg.max_gate_m)


def _with_neighbours(state: _Tracks, alive: np.ndarray, sel: np.ndarray, ti: np.ndarray, pi: np.ndarray,
                     missed: np.ndarray, pred: np.ndarray, gate: np.ndarray, p: np.ndarray,
                     cap2: np.ndarray, taken: np.ndarray, k: np.ndarray, dt: float, cfg: TrackerConfig,
                     frame_d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Second chance for the live tracks the first assignment left out, from their neighbours' motion.

    A marker's own extrapolation misses most when its body segment
    accelerates, and then its neighbours on the segment miss alike. Each left
    -out track is predicted again: a track with a velocity moves by its own
    prediction plus the median miss (point minus prediction) of its
    ``cfg.neighbours`` nearest matched tracks with a velocity within
    ``cfg.neighbour_radius_m``; a track seen once moves by their median
    displacement. Gates as in the first pass (a track seen once: as a track
    with no measured acceleration), capped at ``spacing_fraction`` of the
    distance to the nearest point and to the other re-predicted tracks; only
    points no track took. ``frame_d2``: the frame's squared distances, m^2,
    predictions first (as in ``pred``). Returns ``ti`` and ``pi`` with the new pairs added.
    """
    ids = alive[sel]
    ref = ti[state.count[ids[ti]] >= 2]  # matched, with a velocity before this frame
    ref_pt = pi[state.count[ids[ti]] >= 2]
    usable = ~taken
    usable[pi] = False
    free = np.flatnonzero(usable)
    m = np.flatnonzero(missed)
    if len(ref) == 0 or len(free) == 0:
        return ti, pi
    d2 = frame_d2[np.ix_(sel[m], sel[ref])]  # predictions of left-out and of matched tracks
    near_any = (d2 <= cfg.neighbour_radius_m ** 2).any(axis=1)
    if not near_any.any():
        return ti, pi
    m, d2 = m[near_any], d2[near_any]
    pr = pred[sel[ref]]
    n_nb = min(cfg.neighbours, len(ref))
    nb = np.argpartition(d2, n_nb - 1, axis=1)[:, :n_nb]  # (M, n_nb) nearest matched tracks
    close = np.take_along_axis(d2, nb, axis=1) <= cfg.neighbour_radius_m ** 2
    has = close.any(axis=1)
    if not has.any():
        return ti, pi
    miss = p[ref_pt] - pr  # (R, 3) how far each neighbour's own prediction missed
    moved = p[ref_pt] - state.pos[ids[ref]]  # (R, 3) how far it moved
    young = state.count[ids[m]] < 2
    shift = np.where(young[:, None, None], moved[nb], miss[nb])  # (M, n_nb, 3)
    shift = np.where(close[..., None], shift, np.nan)
    m, shift, cnt = m[has], np.sort(shift[has], axis=1), close[has].sum(axis=1)  # NaN sort last
    lo, hi = ((cnt - 1) // 2)[:, None, None], (cnt // 2)[:, None, None]
    median = 0.5 * (np.take_along_axis(shift, np.broadcast_to(lo, (len(m), 1, 3)), axis=1)
                    + np.take_along_axis(shift, np.broadcast_to(hi, (len(m), 1, 3)), axis=1))[:, 0]
    new_pred = pred[sel[m]] + median
    kf = k[sel[m]].astype(np.float64)
    g = np.where(young[has], cfg.gate_m * kf + 0.5 * cfg.accel_max_mps2 * (kf * dt) ** 2, gate[sel[m]])
    g = np.minimum(g, cfg.max_gate_m)
    dd = _sq_distances(np.concatenate([new_pred, p[pi]]))[:len(m)]  # the others and the points taken
    g2 = np.minimum(g * g, cfg.spacing_fraction ** 2 * dd.min(axis=1))
    d2p = np.sum((new_pred[:, None, :] - p[None, free, :]) ** 2, axis=2)
    t2, p2 = _assign(d2p, g2, cap2[free])
    return np.r_[ti, m[t2]], np.r_[pi, free[p2]]


def _median_shift(d2: np.ndarray, shift: np.ndarray, n_nb: int, radius2: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Median shift of each row's ``n_nb`` nearest references within the radius.

    ``d2`` (M, R) m^2: squared distances to the references, inf where one may not
    be used; ``shift`` (M, R, 3) m: what each reference says for each row.
    Returns ``has`` (M,) bool (a reference in reach) and the (M, 3) medians of
    those rows, coordinate by coordinate.
    """
    n_nb = min(n_nb, d2.shape[1])
    nb = np.argpartition(d2, n_nb - 1, axis=1)[:, :n_nb]
    close = np.take_along_axis(d2, nb, axis=1) <= radius2
    has = close.any(axis=1)
    sh = np.take_along_axis(shift, nb[..., None], axis=1)
    sh = np.where(close[..., None], sh, np.nan)[has]
    sh, cnt = np.sort(sh, axis=1), close[has].sum(axis=1)  # NaN sort last
    m = len(sh)
    lo, hi = ((cnt - 1) // 2)[:, None, None], (cnt // 2)[:, None, None]
    median = 0.5 * (np.take_along_axis(sh, np.broadcast_to(lo, (m, 1, 3)), axis=1)
                    + np.take_along_axis(sh, np.broadcast_to(hi, (m, 1, 3)), axis=1))[:, 0]
    return has, median


def _group_pass(state: _Tracks, alive: np.ndarray, sel: np.ndarray, ti: np.ndarray, pi: np.ndarray,
                pred: np.ndarray, gate: np.ndarray, g2: np.ndarray, space2: np.ndarray, p: np.ndarray,
                cap2: np.ndarray, k: np.ndarray, dt: float, cfg: TrackerConfig, frame_d2: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The crowded live tracks assigned again, predicted from their sparser neighbours' motion.

    A track is crowded when the spacing cap narrows its motion gate (its
    extrapolation may miss by more than half the distance to the next
    track: a rigid cluster whose segment accelerates can slide onto its
    neighbours' points). Each crowded track is predicted again by its own
    prediction plus the median miss (point minus prediction; a track seen
    once: the median displacement) of its ``cfg.neighbours`` nearest tracks
    matched in the first assignment, with a velocity, within
    ``cfg.neighbour_radius_m``, whose spacing is at least ``cfg.group_ratio``
    times its own (markers of one segment miss alike, and the sparser ones
    were matched without ambiguity). Those tracks then give up their first
    matches and are assigned again to the points the others left, their
    gates capped by the new predictions' spacing. Returns ``ti``, ``pi``.
    """
    ids = alive[sel]
    crowded = np.flatnonzero(g2 < gate[sel] ** 2)
    ok = state.count[ids[ti]] >= 2
    ref, ref_pt = ti[ok], pi[ok]
    if len(ref) == 0:
        return ti, pi
    d2 = frame_d2[np.ix_(sel[crowded], sel[ref])]
    d2 = np.where((space2[ref][None, :] >= cfg.group_ratio ** 2 * space2[crowded][:, None])
                  & (ref[None, :] != crowded[:, None]), d2, np.inf)
    young = state.count[ids[crowded]] < 2
    miss = p[ref_pt] - pred[sel[ref]]
    moved = p[ref_pt] - state.pos[ids[ref]]
    shift = np.where(young[:, None, None], moved[None], miss[None])
    has, median = _median_shift(d2, shift, max(cfg.neighbours, 1), cfg.neighbour_radius_m ** 2)
    if not has.any():
        return ti, pi
    g, young = crowded[has], young[has]
    new_pred = pred[sel].copy()
    new_pred[g] += median
    again = np.zeros(len(sel), dtype=bool)
    again[g] = True
    keep = ~again[ti]
    ti, pi = ti[keep], pi[keep]
    usable = np.ones(len(p), dtype=bool)
    usable[pi] = False
    free = np.flatnonzero(usable)
    if len(free) == 0:
        return ti, pi
    kf = k[sel[g]].astype(np.float64)
    gg = np.where(young, cfg.gate_m * kf + 0.5 * cfg.accel_max_mps2 * (kf * dt) ** 2, gate[sel[g]])
    gg = np.minimum(gg, cfg.max_gate_m)
    dd = cdist(new_pred[g], new_pred, "sqeuclidean")
    dd[np.arange(len(g)), g] = np.inf
    g2n = np.minimum(gg * gg, cfg.spacing_fraction ** 2 * dd.min(axis=1))
    d2p = cdist(new_pred[g], p[free], "sqeuclidean")
    t2, p2 = _assign(d2p, g2n, cap2[free])
    return np.r_[ti, g[t2]], np.r_[pi, free[p2]]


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
        self.state = _Tracks()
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
        state, cfg, dt, alive = self.state, self.config, self.dt, self.alive
        starts = np.flatnonzero(np.r_[True, frames[1:] != frames[:-1]])
        stops = np.r_[starts[1:], len(frames)]
        frac = cfg.spacing_fraction
        confirm = max(cfg.min_length, 2)
        frac2 = frac * frac
        xyz = np.asarray(xyz, dtype=np.float64)
        for a, b in zip(starts, stops):
            f = int(frames[a])
            p = xyz[a:b]
            k = f - state.last[alive]  # frames since each track was last seen
            alive = alive[np.where(state.count[alive] >= confirm, k <= cfg.max_missed + 1, k <= 2)]
            k = f - state.last[alive]
            t_n = len(alive)
            pred, gate = _gates(state, alive, k, dt, cfg)
            d2 = _sq_distances(np.concatenate([pred, p]))  # predictions and points together
            cap2 = frac2 * d2[t_n:, t_n:].min(axis=1)  # half the distance to the nearest other point
            gate2 = gate * gate
            taken = np.zeros(len(p), dtype=bool)
            live = k == 1
            lost = np.flatnonzero(~live)
            # Live tracks first, their gates capped by the other live tracks only: a lost
            # track never takes a point a live one can have, nor narrows a live one's gate.
            sel = np.flatnonzero(live) if len(lost) else np.arange(t_n)
            missed = np.zeros(len(sel), dtype=bool)
            if len(sel):
                dd = d2[np.ix_(sel, sel)] if len(lost) else d2[:t_n, :t_n]
                space2 = dd.min(axis=1)
                g2 = np.minimum(gate2[sel], frac2 * space2)
                ti, pi = _assign(d2[sel, t_n:], g2, cap2)
                if cfg.group_ratio > 0 and len(ti) and (g2 < gate2[sel]).any():
                    ti, pi = _group_pass(state, alive, sel, ti, pi, pred, gate, g2, space2, p, cap2, k,
                                         dt, cfg, d2)
                missed[:] = True
                missed[ti] = False
                if missed.any() and cfg.neighbours and len(ti):
                    ti, pi = _with_neighbours(state, alive, sel, ti, pi, missed, pred, gate, p, cap2, taken,
                                              k, dt, cfg, d2)
                    missed[:] = True
                    missed[ti] = False
                ids = alive[sel[ti]]
                state.update(ids, p[pi], f)
                track[a + pi] = ids
                taken[pi] = True
            if len(lost):
                usable = ~taken
                if missed.any():  # a point in the gate of a live track left out: no lost track's
                    m = sel[missed]
                    usable &= ~(d2[m, t_n:] <= gate2[m, None]).any(axis=0)
                free = np.flatnonzero(usable)
                if len(free):
                    g2 = np.minimum(gate2[lost], frac2 * d2[lost, :t_n].min(axis=1))
                    ti, pi = _assign(d2[np.ix_(lost, t_n + free)], g2, cap2[free])
                    ids = alive[lost[ti]]
                    state.update(ids, p[free[pi]], f)
                    track[a + free[pi]] = ids
                    taken[free[pi]] = True
            free = np.flatnonzero(~taken)
            if len(free):
                new = state.start(p[free], f)
                track[a + free] = new
                alive = np.concatenate([alive, new])
        self.alive = alive
        if n_views is not None:
            self._has_views = True
            n = state.n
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
