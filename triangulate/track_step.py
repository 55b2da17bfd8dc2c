"""The frame loop of :class:`triangulate.tracks.TrackLinker`: gates, assignments, new tracks.

:func:`link_frames` links a block of frames, the tracks' state (:class:`_Tracks`)
carried in and out; the steps are listed in :mod:`triangulate.tracks`. With the
compiled kernel :mod:`triangulate._track` (built at install; C,
``triangulate/_track.c``) the whole loop runs in C, step for step the numpy code
below, which stays as the fallback (the same tracks:
``tests/triangulate/test_track_compiled.py``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

if TYPE_CHECKING:
    from triangulate.tracks import TrackerConfig

try:
    from triangulate import _track
except ImportError:  # not built: the numpy path
    _track = None

__all__ = ["link_frames"]

_ACC_DECAY = 0.8  # a track's acceleration estimate: the largest recent one, decaying by this a frame
_MAX_NEIGHBOURS_C = 64  # the kernel's limit on TrackerConfig.neighbours (more: the numpy path)

class _Tracks:
    """Growing state of all tracks.

    Last position (m), velocity (m/frame), acceleration magnitude (m/frame^2,
    the largest recent one, decaying), last frame seen, number of points; and
    the position, velocity and frame after each of the last ``history``
    frames, by frame modulo ``history`` (frame -1: none).
    """

    def __init__(self, capacity: int = 64, history: int = 12) -> None:
        self.n = 0
        self.h = history
        self.hpos = np.zeros((capacity, history, 3))
        self.hvel = np.zeros((capacity, history, 3))
        self.hf = np.full((capacity, history), -1, dtype=np.int64)
        self.pos = np.zeros((capacity, 3))
        self.vel = np.zeros((capacity, 3))
        self.acc = np.zeros(capacity)
        self.last = np.zeros(capacity, dtype=np.int64)
        self.count = np.zeros(capacity, dtype=np.int64)

    def reserve(self, need: int) -> None:
        """Room for ``need`` tracks (grown by doubling: amortised O(1) a track)."""
        if need > len(self.last):
            cap = max(need, 2 * len(self.last))
            for name in ("pos", "vel", "acc", "last", "count", "hpos", "hvel", "hf"):
                old = getattr(self, name)
                new = np.full((cap, *old.shape[1:]), -1 if name == "hf" else 0, dtype=old.dtype)
                new[:self.n] = old[:self.n]
                setattr(self, name, new)

    def start(self, p: np.ndarray, frame: int) -> np.ndarray:
        first, need = self.n, self.n + len(p)
        self.reserve(need)
        self.pos[first:need] = p
        self.vel[first:need] = 0.0
        self.acc[first:need] = 0.0
        self.last[first:need] = frame
        self.count[first:need] = 1
        self.hpos[first:need, frame % self.h] = p
        self.hvel[first:need, frame % self.h] = 0.0
        self.hf[first:need, frame % self.h] = frame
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
        self.hpos[ids, frame % self.h] = p
        self.hvel[ids, frame % self.h] = vel
        self.hf[ids, frame % self.h] = frame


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


def _lost_gates(state: _Tracks, alive: np.ndarray, lost: np.ndarray, sel: np.ndarray, matched: np.ndarray,
                f: int, pred: np.ndarray, gate2: np.ndarray, space2: np.ndarray, d2: np.ndarray, t_n: int,
                p: np.ndarray, free: np.ndarray, cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The lost tracks' squared distances (L, F) m^2 to the free points and their squared gates (L,) m^2.

    Gates capped at ``spacing_fraction`` of the distance to the nearest other
    prediction. A crowded lost track (its gate narrowed by the cap; with a
    velocity) is first moved by the median drift of its ``cfg.neighbours``
    nearest live tracks matched this frame (``matched``, indices into
    ``sel``; within ``cfg.neighbour_radius_m``, spacing ``space2`` at least
    ``group_ratio`` times its own) that were also seen in the frame it was
    last seen: each one's point now against its constant-velocity
    extrapolation from that frame (the markers of one segment drift from
    their extrapolations alike while one of them is hidden).
    """
    frac2 = cfg.spacing_fraction ** 2
    space_l = d2[lost, :t_n].min(axis=1)
    g2 = np.minimum(gate2[lost], frac2 * space_l)
    d2l = d2[np.ix_(lost, t_n + free)]
    if cfg.group_ratio <= 0 or len(matched) == 0:
        return d2l, g2
    ids_l, ids_r = alive[lost], alive[sel[matched]]
    new_pred = pred[lost].copy()
    moved = np.zeros(len(lost), dtype=bool)
    for c in np.flatnonzero((g2 < gate2[lost]) & (state.count[ids_l] >= 2)):
        seen = int(state.last[ids_l[c]])
        slot = seen % state.h
        ok = (state.hf[ids_r, slot] == seen) & (space2[matched] >= cfg.group_ratio ** 2 * space_l[c])
        if not ok.any():
            continue
        dd = np.where(ok, d2[lost[c], sel[matched]], np.inf)
        drift = state.pos[ids_r] - (state.hpos[ids_r, slot] + state.hvel[ids_r, slot] * float(f - seen))
        has, med = _median_shift(dd[None], drift[None], max(cfg.neighbours, 1), cfg.neighbour_radius_m ** 2)
        if has[0]:
            new_pred[c] += med[0]
            moved[c] = True
    if not moved.any():
        return d2l, g2
    every = pred.copy()
    every[lost] = new_pred
    m = np.flatnonzero(moved)
    dd = cdist(new_pred[m], every, "sqeuclidean")
    dd[np.arange(len(m)), lost[m]] = np.inf
    g2[m] = np.minimum(gate2[lost[m]], frac2 * dd.min(axis=1))
    d2l[m] = cdist(new_pred[m], p[free], "sqeuclidean")
    return d2l, g2


def link_frames(state: _Tracks, alive: np.ndarray, frames: np.ndarray, xyz: np.ndarray, track: np.ndarray,
                dt: float, cfg: TrackerConfig) -> np.ndarray:
    """Link a block of frames: each point's raw track written into ``track``; the tracks still alive.

    Parameters
    ----------
    state : _Tracks
        The tracks so far, updated in place.
    alive : (A,) int64
        Tracks that may still take a point.
    frames : (N,) int64
        Frame of each point, sorted ascending, after the state's frames.
    xyz : (N, 3) float64, m
    track : (N,) int64
        Out: each point's raw track.
    dt : float
        Frame period, s.
    cfg : TrackerConfig

    Returns
    -------
    (A',) int64
        The tracks that may still take a point after the block.
    """
    if _track is not None and cfg.neighbours <= _MAX_NEIGHBOURS_C:
        return _link_compiled(state, alive, frames, xyz, track, dt, cfg)
    return _link_numpy(state, alive, frames, xyz, track, dt, cfg)


def _link_compiled(state, alive, frames, xyz, track, dt, cfg):
    """:func:`link_frames` by the kernel :mod:`triangulate._track`."""
    state.reserve(state.n + len(frames))
    alive_out = np.empty(len(alive) + len(frames), dtype=np.int64)
    alive_out[:len(alive)] = alive
    par = np.array([cfg.gate_m, cfg.accel_max_mps2, cfg.accel_gain, cfg.accel_min_mps2, cfg.spacing_fraction,
                    cfg.max_gate_m, cfg.speed_max_mps, cfg.neighbour_radius_m, cfg.group_ratio, dt])
    ipar = np.array([cfg.max_missed, max(cfg.min_length, 2), cfg.neighbours, state.h], dtype=np.int64)
    frames = np.ascontiguousarray(frames, dtype=np.int64)
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    state.n, n_alive = _track.link(frames, xyz, state.pos, state.vel, state.acc, state.last, state.count,
                                   state.n, alive_out, len(alive), track, par, ipar, state.hpos, state.hvel,
                                   state.hf)
    return alive_out[:n_alive].copy()


def _link_numpy(state, alive, frames, xyz, track, dt, cfg):
    """:func:`link_frames` in numpy (the fallback, and the reference of the kernel)."""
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
        matched_sel = np.zeros(0, dtype=np.int64)
        space2_sel = np.zeros(len(sel))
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
            matched_sel, space2_sel = ti, space2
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
                d2l, g2 = _lost_gates(state, alive, lost, sel, matched_sel, f, pred, gate2, space2_sel, d2,
                                      t_n, p, free, cfg)
                ti, pi = _assign(d2l, g2, cap2[free])
                ids = alive[lost[ti]]
                state.update(ids, p[free[pi]], f)
                track[a + free[pi]] = ids
                taken[free[pi]] = True
        free = np.flatnonzero(~taken)
        if len(free):
            new = state.start(p[free], f)
            track[a + free] = new
            alive = np.concatenate([alive, new])
    return alive
