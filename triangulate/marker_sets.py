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
from triangulate.tracks import (
    _XYZ,
    TrackerConfig,
    TrackingError,
    _check_points,
    link_tracks,
    trajectories,
)

__all__ = ["MarkerSet", "label_tracks", "track_points"]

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

    Raises
    ------
    TrackingError
        If the labels are not unique, the matrix is not (n, n), symmetric,
        non-negative, or no pair has a distance.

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
                or np.any(d[fin & off] <= 0) or not fin[off].any():
            raise TrackingError(f"marker set {self.name!r}: distances_m must be symmetric and positive "
                                "off the diagonal, with at least one finite pair")
        tol = float(self.tolerance_m)
        if not (np.isfinite(tol) and tol > 0):
            raise TrackingError(f"marker set {self.name!r}: tolerance_m must be positive, got {tol!r}")
        np.fill_diagonal(d, 0.0)
        d.setflags(write=False)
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
        return cls(name, tuple(labels), np.linalg.norm(p[:, None] - p[None], axis=2), tolerance_m)

    @classmethod
    def from_offsets(cls, name: str, labels: Sequence[str], offsets_m, tolerance_m: float = 0.005
                     ) -> MarkerSet:
        """A collinear set (a bar, a wand) from offsets along it: (n,) float, metres."""
        o = np.asarray(offsets_m, dtype=np.float64)
        if o.ndim != 1:
            raise TrackingError(f"marker set {name!r}: offsets_m must be 1-D, got shape {o.shape}")
        return cls(name, tuple(labels), np.abs(o[:, None] - o[None]), tolerance_m)


def _pair_stats(pos: np.ndarray, min_overlap: int, distances_m: np.ndarray, tol_m: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Median and spread (90th - 10th percentile) of every track pair's distance, metres.

    pos : (F, T, 3) m, NaN = missing. Returns two (T, T) arrays, NaN where the
    pair shares fewer than ``min_overlap`` frames (and on the diagonal).
    First, for all pairs at once, the mean and standard deviation of the
    distance from sums of ``d**2`` and ``d**4`` over the shared frames (matrix
    products of the (F, T) coordinate arrays, no (F, T, T) array); then exact
    percentiles for the pairs whose mean lies within ``2 tol_m`` of one of
    ``distances_m`` (the others keep the moment estimates, spread = 2.56 std).
    """
    seen = np.all(np.isfinite(pos), axis=2)
    m = seen.astype(np.float64)
    centre = pos[seen].mean(axis=0) if seen.any() else np.zeros(3)
    p = np.where(seen[..., None], pos - centre, 0.0)  # (F, T, 3), 0 where unseen
    s = np.sum(p * p, axis=2)  # (F, T)
    n = m.T @ m
    q = sum(p[..., k].T @ p[..., k] for k in range(3))  # sum_t p_i . p_j
    a = s.T @ m  # sum_t |p_i|^2 over frames j is seen
    sum_d2 = a + a.T - 2 * q
    b = (s * s).T @ m
    sq = sum((s * p[..., k]).T @ p[..., k] for k in range(3))  # sum_t |p_i|^2 (p_i . p_j)
    q2 = sum((1 if k == j else 2) * (p[..., k] * p[..., j]).T @ (p[..., k] * p[..., j])
             for k in range(3) for j in range(k, 3))  # sum_t (p_i . p_j)^2
    sum_d4 = b + b.T + 2 * (s.T @ s) + 4 * q2 - 4 * sq - 4 * sq.T
    ok = n >= max(min_overlap, 1)
    np.fill_diagonal(ok, False)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_d2 = np.where(ok, sum_d2 / n, np.nan)
        var_d2 = np.maximum(np.where(ok, sum_d4 / n, np.nan) - mean_d2 ** 2, 0.0)
        med = np.sqrt(np.maximum(mean_d2, 0.0))
        spread = 2.56 * np.sqrt(var_d2) / np.maximum(2 * med, 1e-9)
    near = np.zeros_like(ok)
    for dist in np.unique(distances_m):
        near |= ok & (np.abs(med - dist) <= 2 * tol_m)
    i, j = np.nonzero(np.triu(near))
    for lo in range(0, len(i), 256):  # exact percentiles, 256 pairs at a time
        ii, jj = i[lo:lo + 256], j[lo:lo + 256]
        d = np.sort(np.linalg.norm(pos[:, ii] - pos[:, jj], axis=2), axis=0)  # NaN sorts last
        cnt = np.sum(np.isfinite(d), axis=0)
        pick = [np.take_along_axis(d, np.round(f * (cnt - 1)).astype(np.int64)[None], 0)[0]
                for f in (0.1, 0.5, 0.9)]
        med[ii, jj] = med[jj, ii] = pick[1]
        spread[ii, jj] = spread[jj, ii] = pick[2] - pick[0]
    return med, spread


def _best_assignment(err: np.ndarray, allowed: np.ndarray, min_markers: int, new: np.ndarray
                     ) -> list[int] | None:
    """Depth-first search of labels -> tracks.

    err : (n, n, T, T) float: distance error of track ``i`` as label ``a`` with
    track ``j`` as label ``b``; NaN where that pair does not fit; inf where it
    contradicts (seen together at a wrong distance). allowed : (n, T) bool.
    new : (T,) bool, tracks not labelled yet: the assignment must take one.
    Every assigned pair must not contradict, and each track after the first
    must fit one chosen before it (so tracks never seen together cannot
    combine freely). Most labels win, then the least mean error.
    Returns the track index per label (-1 = none), or None.
    """
    n = allowed.shape[0]
    best: dict = {"choice": None, "k": 0, "err": np.inf}

    def search(a: int, chosen: list[int]) -> None:
        used = [(b, u) for b, u in enumerate(chosen) if u >= 0]
        if a == n:
            if len(used) < max(min_markers, 1) or not any(new[u] for _, u in used):
                return
            e = np.array([[err[b, c, u, v] for c, v in used] for b, u in used])
            fits = np.isfinite(e)
            if not fits.any(axis=1).all():
                return  # a track joined only through pairs never seen together
            mean = float(e[fits].mean())
            if len(used) > best["k"] or (len(used) == best["k"] and mean < best["err"]):
                best.update(choice=list(chosen), k=len(used), err=mean)
            return
        if len(used) + (n - a) < max(min_markers, best["k"]):
            return  # cannot reach the best count any more
        cand = allowed[a].copy()
        if used:
            fits_one = np.zeros_like(cand)
            for b, u in used:
                cand &= ~np.isinf(err[b, a, u])
                fits_one |= np.isfinite(err[b, a, u])
                cand[u] = False
            cand &= fits_one  # grow connected: a new track fits one already chosen
        for t in np.flatnonzero(cand):
            search(a + 1, chosen + [int(t)])
        search(a + 1, chosen + [-1])

    search(0, [])
    return best["choice"]


def label_tracks(points: pd.DataFrame, marker_sets: Sequence[MarkerSet], *, min_overlap: int = 10,
                 min_markers: int | None = None) -> pd.DataFrame:
    """Name tracks after the markers of marker sets, from their inter-marker distances.

    For each pair of tracks, the median and the spread (10th to 90th
    percentile) of their distance over the frames they share (at least
    ``min_overlap``); a pair fits an expected distance when the median is
    within the set's tolerance of it and the spread within twice that. For
    each set, the assignment of its labels to tracks with the most labels,
    then the smallest mean distance error, is taken, where no two chosen
    tracks seen together contradict the set and every chosen track fits
    another. The search repeats to label further pieces of a marker tracked
    in pieces: a piece is fitted against the tracks already labelled and must
    not overlap in time with the other pieces of its label.

    A set with a symmetry (the study's bar, equally spaced) gets one of its
    equivalent labellings. One instance of each set is looked for.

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

    Returns
    -------
    pandas.DataFrame
        ``points`` with a ``label`` column (str; ``""`` where unlabelled) and
        ``marker_set`` (str; the set's name, ``""`` where unlabelled).

    Raises
    ------
    TrackingError
        If the table has no ``track`` column or labels repeat across sets.
    """
    _check_points(points, ("frame", "track", *_XYZ))
    sets = list(marker_sets)
    if not all(isinstance(s, MarkerSet) for s in sets):
        raise TrackingError("marker_sets must be a sequence of MarkerSet")
    all_labels = [lab for s in sets for lab in s.labels]
    if len(set(all_labels)) != len(all_labels):
        raise TrackingError(f"labels repeat across the marker sets: {all_labels}")
    measured = points[~points["filled"].to_numpy(bool)] if "filled" in points.columns else points
    tr = trajectories(measured, by="track")
    n_tracks = len(tr.tracks)
    track_ids = np.array([m[0] for m in tr.tracks], dtype=np.int64)
    label_of = np.full(n_tracks, "", dtype=object)
    set_of = np.full(n_tracks, "", dtype=object)
    if n_tracks >= 2 and sets:
        seen = np.isfinite(tr.positions[..., 0]).astype(np.int64)  # (F, T)
        overlap = (seen.T @ seen) > 0
        expected = np.concatenate([s.distances_m[np.isfinite(s.distances_m) & (s.distances_m > 0)]
                                   for s in sets])
        med, spread = _pair_stats(tr.positions, min_overlap, expected, max(s.tolerance_m for s in sets))
        for ms in sets:
            tol, n = ms.tolerance_m, len(ms.labels)
            need = min(3, n) if min_markers is None else int(min_markers)
            e = ms.distances_m
            rigid = np.isfinite(e) & ~np.eye(n, dtype=bool)
            # Candidate tracks: those with a pair fitting one of the set's distances.
            steady = spread <= 2 * tol
            near = np.zeros((n_tracks, n_tracks), dtype=bool)
            for dist in np.unique(e[rigid]):
                near |= steady & (np.abs(med - dist) <= tol)
            cand = np.flatnonzero(near.any(axis=1))
            if len(cand) < need:
                continue
            m, s = med[np.ix_(cand, cand)], spread[np.ix_(cand, cand)]
            err = np.abs(m[None, None] - e[:, :, None, None])  # (n, n, C, C)
            fit = (err <= tol) & (s[None, None] <= 2 * tol)
            err = np.where(fit, err, np.where(np.isnan(m)[None, None], np.nan, np.inf))
            err = np.where(rigid[:, :, None, None], err, np.nan)  # non-rigid pairs: no evidence
            while True:
                free = label_of[cand] == ""
                allowed = np.zeros((n, len(cand)), dtype=bool)
                for a, lab in enumerate(ms.labels):
                    mine = label_of[cand] == lab
                    clash = overlap[np.ix_(cand, cand)][:, mine].any(axis=1)
                    allowed[a] = mine | (free & ~clash)
                allowed &= np.isfinite(err).any(axis=(1, 3))  # fits some pair as this label
                choice = _best_assignment(err, allowed, need, free)
                if choice is None or not any(t >= 0 and free[t] for t in choice):
                    break
                for a, t in enumerate(choice):
                    if t >= 0:
                        label_of[cand[t]], set_of[cand[t]] = ms.labels[a], ms.name
                log.info("marker set %s: labelled tracks %s", ms.name,
                         {ms.labels[a]: int(track_ids[cand[t]]) for a, t in enumerate(choice) if t >= 0})
    out = points.copy()
    index = np.full(int(track_ids.max()) + 2 if n_tracks else 1, -1, dtype=np.int64)
    index[track_ids] = np.arange(n_tracks)
    trk = out["track"].to_numpy(np.int64)
    row = np.where(trk >= 0, index[np.clip(trk, 0, len(index) - 1)], -1)
    lab_ext, set_ext = np.append(label_of, ""), np.append(set_of, "")
    out["label"] = lab_ext[row].astype(str)
    out["marker_set"] = set_ext[row].astype(str)
    return out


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
