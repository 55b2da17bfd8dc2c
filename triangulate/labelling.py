"""Fitting a marker set's distances to tracks: the search behind :func:`triangulate.label_tracks`.

Tracks are compared pair by pair: the median and the spread of each pair's
distance over the frames both are seen (:func:`pair_stats`). A track pair
*fits* a rigid pair of the set's markers when the median is within the set's
tolerance of the expected distance, and within its own spread (but never
less than a quarter of the tolerance: the fit follows the noise), and the
spread within twice the tolerance; it
*contradicts* it when the two tracks are seen together and do not fit.

:func:`label_set` names tracks after one set's markers, in two steps that
repeat until neither labels anything:

1. **seed**: for a group of markers joined by rigid pairs (a segment), the
   assignment of up to four of its mutually rigid markers to free tracks with
   the most markers, then the smallest mean error, where no two tracks
   contradict and each fits one chosen before it (:func:`best_assignment`, a
   depth-first search over a few markers: it does not grow with the set);
   of the seeds tried (up to six fours, each from one marker on in degree
   order: all five of a 5-marker cluster), the one of the least mean error;
   when no segment gives one, a marker with free candidates and its rigid
   neighbours, the labelled ones held to their tracks (ties growth cannot
   break alone);
2. **grow**: every free track is scored as every marker by its *support*, the
   number of labelled tracks it fits as that marker, and its conflicts, the
   number it contradicts; a track is named when it has no conflict, at least
   ``min_support`` supports (fewer when the marker has fewer rigid
   partners), does not overlap in time the marker's other tracks, and is
   both the marker's clear best (more support than any other candidate
   seen with it) and has that marker as its clear best. One pair a step,
   the best first; when none is left, the clear best pair with a single
   support (soft-tissue segments such as a thigh have few rigid pairs),
   then the first rule again. Counts are updated incrementally, so a step
   costs O(markers x tracks).

A marker tracked in pieces (occluded longer than the tracker waits) gets its
label on each piece from its rigid neighbours: labels are kept across gaps.
A track whose best marker is tied is left unlabelled: never a name when
unsure.

Distances cannot tell a rigid set from its mirror image, and a set whose
relabelling keeps every distance within the tolerance (a near-symmetric
cluster: two markers at nearly the same distances from the others) is
labelled by distances either way. With the set's positions,
:func:`resolve_mirrors` tries those relabellings (:func:`near_symmetries`)
against a proper rigid fit of the positions, frame by frame, and keeps the
labels the fit prefers.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.sparse.csgraph import connected_components

__all__ = ["best_assignment", "label_set", "near_symmetries", "pair_stats", "pair_stats_blocks",
           "resolve_mirrors", "resolve_mirrors_blocks"]

log = logging.getLogger(__name__)

_SEED_SIZE = 4  # markers of a seed
_SEED_TRIES = 6  # seeds tried per segment and round
_PAIR_BATCH_BYTES = 8 * 2**20  # an (F, pairs, 3) float64 array of pair_stats' exact percentiles

def pair_stats(pos: np.ndarray, min_overlap: int, distances_m: np.ndarray, tol_m: float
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
    p = pos - centre  # (F, T, 3), 0 where unseen (in place: one (F, T, 3) array, not two)
    p[~seen] = 0.0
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
    del p, s, m, seen  # the (F, T) arrays: the percentiles below need only pos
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
    # exact percentiles, a batch of pairs at a time: at most 256, and (F, batch, 3) within
    # _PAIR_BATCH_BYTES (a batch's few (F, batch, 3) arrays were 370 bytes a point of a long take)
    batch = int(max(1, min(256, _PAIR_BATCH_BYTES // max(24 * pos.shape[0], 1))))
    for lo in range(0, len(i), batch):
        ii, jj = i[lo:lo + batch], j[lo:lo + batch]
        d = np.sort(np.linalg.norm(pos[:, ii] - pos[:, jj], axis=2), axis=0)  # NaN sorts last
        cnt = np.sum(np.isfinite(d), axis=0)
        pick = [np.take_along_axis(d, np.round(f * (cnt - 1)).astype(np.int64)[None], 0)[0]
                for f in (0.1, 0.5, 0.9)]
        med[ii, jj] = med[jj, ii] = pick[1]
        spread[ii, jj] = spread[jj, ii] = pick[2] - pick[0]
    return med, spread


def best_assignment(err: np.ndarray, allowed: np.ndarray, min_markers: int, new: np.ndarray,
                    scored: bool = False):
    """Depth-first search of labels -> tracks.

    err : (n, n, T, T) float: distance error of track ``i`` as label ``a`` with
    track ``j`` as label ``b``; NaN where that pair does not fit; inf where it
    contradicts (seen together at a wrong distance). allowed : (n, T) bool.
    new : (T,) bool, tracks not labelled yet: the assignment must take one.
    Every assigned pair must not contradict, and each track after the first
    must fit one chosen before it (so tracks never seen together cannot
    combine freely). Most labels win, then the least mean error.
    Returns the track index per label (-1 = none), or None; with ``scored``
    a tuple (that, its count, its mean error in m).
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
    return (best["choice"], best["k"], best["err"]) if scored else best["choice"]



class _Fit:
    """The growing labelling of one marker set's candidate tracks, with its support counts.

    ``M`` (C, C) m: median distance of the candidate track pairs (NaN: not
    seen together long enough); ``S`` (C, C) bool: steady (spread within
    twice the tolerance); ``tog`` (C, C) bool: seen together in some frame.
    ``F[a, t]``: labelled tracks track ``t`` fits as marker ``a``; ``K[a, t]``:
    those it contradicts; ``E[a, t]``: sum of the fitting pairs' errors, m;
    ``clash[a, t]``: ``t`` overlaps in time a track labelled ``a``.
    """

    def __init__(self, e: np.ndarray, tol: float, M: np.ndarray, S: np.ndarray, tog: np.ndarray,
                 ptol: np.ndarray | None = None) -> None:
        n, c = len(e), len(M)
        self.e, self.tol, self.M, self.S, self.tog = e, tol, M, S, tog
        self.ptol = np.full((c, c), tol) if ptol is None else ptol  # each pair's own tolerance, m
        self.rigid = np.isfinite(e) & ~np.eye(n, dtype=bool)
        self.known = np.isfinite(M)
        self.lab = np.full(c, -1, dtype=np.int64)
        self.F = np.zeros((n, c), dtype=np.int64)
        self.K = np.zeros((n, c), dtype=np.int64)
        self.E = np.zeros((n, c))
        self.clash = np.zeros((n, c), dtype=bool)

    def assign(self, a: int, t: int) -> None:
        err = np.abs(self.M[t][None, :] - self.e[a][:, None])  # (n, C): track u as marker b
        with np.errstate(invalid="ignore"):
            fit = self.rigid[a][:, None] & self.S[t][None, :] & (err <= self.ptol[t][None, :])
        self.lab[t] = a
        self.F += fit
        self.K += self.rigid[a][:, None] & self.known[t][None, :] & ~fit
        self.E += np.where(fit, err, 0.0)
        self.clash[a] |= self.tog[t]

    def _best(self, min_support: np.ndarray) -> tuple[int, int] | None:
        """The clear best (marker, track) pair with ``min_support`` supports and no conflict, or None."""
        ok = (self.lab < 0)[None, :] & ~self.clash & (3 * self.K <= self.F) & (self.F >= min_support[:, None])
        if not ok.any():
            return None
        fa = np.where(ok, self.F, -1)
        # The track's clear best marker: more support than as any other marker.
        top = np.sort(fa, axis=0)
        second = np.where(fa == top[-1][None, :], top[-2][None, :], top[-1][None, :])
        good = ok & (fa > second)
        # The marker's clear best track among the candidates seen with it in time.
        for a in np.flatnonzero(good.any(axis=1)):
            rival = np.where(self.tog, fa[a][None, :], -1).max(axis=1)  # (C,)
            good[a] &= fa[a] > rival
        if not good.any():
            return None
        score = np.where(good, self.F - self.E / np.maximum(self.F, 1) / self.tol * 0.5, -np.inf)
        a, t = np.unravel_index(int(np.argmax(score)), score.shape)
        return int(a), int(t)

    def grow(self, min_support: np.ndarray) -> int:
        """Name free tracks one at a time while a clear best pair is left; return how many.

        Pairs with ``min_support`` supports first; when none is left, the
        clear best pair with one support (a steady fit to one labelled
        partner, no conflict, no rival), then the first rule again.
        """
        added = 0
        one = np.ones_like(min_support)
        while True:
            pick = self._best(min_support)
            if pick is None:
                pick = self._best(one)
            if pick is None:
                return added
            self.assign(*pick)
            added += 1

    def _try(self, group: list[int], allowed: np.ndarray, need: int) -> bool:
        """Depth-first search of markers ``group`` over ``allowed`` (k, C) tracks; assign the free ones."""
        found = self._search(group, allowed, need)
        if found is None:
            return False
        self._apply(group, found[0])
        return True

    def _apply(self, group: list[int], choice: list[int]) -> None:
        for a, t in zip(group, choice):
            if t >= 0 and self.lab[t] < 0:
                self.assign(a, int(t))

    def _search(self, group: list[int], allowed: np.ndarray, need: int):
        """The best assignment of ``group`` to ``allowed`` (k, C) tracks: (choice, count, error), or None."""
        sub = self.e[np.ix_(group, group)]
        err = np.abs(self.M[None, None] - sub[:, :, None, None])  # (k, k, C, C)
        with np.errstate(invalid="ignore"):
            fit = (err <= self.ptol[None, None]) & self.S[None, None]
        err = np.where(fit, err, np.where(np.isnan(self.M)[None, None], np.nan, np.inf))
        err = np.where(self.rigid[np.ix_(group, group)][:, :, None, None], err, np.nan)
        allowed = allowed & np.isfinite(err).any(axis=(1, 3))
        if np.sum(allowed.any(axis=1)) < need:
            return None
        choice, k, mean = best_assignment(err, allowed, need, self.lab < 0, scored=True)
        return None if choice is None else (choice, k, mean)

    def seed(self, need: int) -> bool:
        """Label a seed of markers by a joint search; False if none is found.

        First up to four mutually rigid markers of a segment, on free tracks
        only; else a marker with free candidates and its rigid neighbours
        (up to five markers, breadth first), the labelled ones on their own
        tracks: a tie that growth cannot break one track at a time (two
        markers of a thigh at nearly the same distance from a third) is
        broken by the assignment that explains the most markers.
        """
        deg = self.rigid.sum(axis=1)
        free = self.lab < 0
        open_ = free[None, :] & ~self.clash & (3 * self.K <= self.F)
        _, comp = connected_components(self.rigid, directed=False)
        for c in sorted(set(comp.tolist()), key=lambda c: -int(np.sum(comp == c))):
            members = np.flatnonzero(comp == c)
            if len(members) < need:
                continue
            by_degree = members[np.argsort(-deg[members], kind="stable")]
            # every seed's best assignment; the one of the least mean error wins (the first seed to
            # fit may be a wrong one within the tolerance: hand clusters at 30 Hz, 0.2 px, 3 of a
            # 5-marker cluster's tracks named wrongly by its first four markers, 21 of 566 rows;
            # the most markers first instead: worse at 0.5 px, a set taking the other's tracks)
            best, tried = None, set()
            for i, s in enumerate(by_degree[:_SEED_TRIES]):
                clique = [int(s)]
                for b in np.roll(by_degree, -i):  # from s on: a 5-marker set's seeds are its 5 fours
                    if len(clique) == _SEED_SIZE:
                        break
                    if b not in clique and self.rigid[b, clique].all():
                        clique.append(int(b))
                key = tuple(sorted(clique))
                if len(clique) < need or key in tried:
                    continue
                tried.add(key)
                found = self._search(clique, open_[clique], need)
                if found is not None and (best is None or found[2] < best[1][2]):
                    best = (clique, found)
            if best is not None:
                self._apply(best[0], best[1][0])
                return True
        labelled = np.zeros(len(self.e), dtype=bool)
        labelled[self.lab[self.lab >= 0]] = True
        for a in np.flatnonzero(open_.any(axis=1) & (self.rigid[:, labelled].any(axis=1))):
            group = [int(a)]
            for g in group:  # breadth first over rigid partners
                for b in np.flatnonzero(self.rigid[g]):
                    if len(group) < _SEED_SIZE + 1 and b not in group:
                        group.append(int(b))
            if len(group) < need:
                continue
            allowed = np.where(labelled[group][:, None], self.lab[None, :] == np.array(group)[:, None],
                               open_[group])
            if self._try(group, allowed, need):
                return True
        return False


def label_set(e: np.ndarray, tol: float, med: np.ndarray, spread: np.ndarray, together: np.ndarray,
              free: np.ndarray, need: int, min_support: int = 2) -> tuple[np.ndarray, int]:
    """Marker index of every track for one marker set (seeds, then growth; see the module).

    Parameters
    ----------
    e : (n, n) float64
        The set's expected distances, metres (NaN: not rigid).
    tol : float
        The set's tolerance, metres.
    med, spread : (T, T) float64
        Median and spread of every track pair's distance, metres (NaN: not
        seen together long enough), from :func:`pair_stats`.
    together : (T, T) bool
        The two tracks are seen in a common frame.
    free : (T,) bool
        Tracks no other set has labelled.
    need : int
        Least markers of a seed.
    min_support : int
        Least labelled rigid partners a track must fit to grow the labelling
        (a marker with fewer rigid partners needs them all).

    Returns
    -------
    (T,) int64
        The marker (index into the set's labels) of each track, -1 = none.
    int
        Candidate tracks left unlabelled because two markers (or two tracks
        seen together) fit them equally well.
    """
    n_tracks = len(med)
    out = np.full(n_tracks, -1, dtype=np.int64)
    rigid = np.isfinite(e) & ~np.eye(len(e), dtype=bool)
    steady = np.nan_to_num(spread, nan=np.inf) <= 2 * tol
    # Each pair's tolerance in its own scatter: a pair whose distance scatters by 0.4 mm does not
    # fit a distance 2 mm off, whatever the set's tolerance (at most that; not under a quarter of it)
    ptol = np.minimum(tol, np.maximum(np.nan_to_num(spread, nan=tol), tol / 4))
    near = np.zeros((n_tracks, n_tracks), dtype=bool)
    with np.errstate(invalid="ignore"):
        for dist in np.unique(e[rigid]):
            near |= steady & (np.abs(med - dist) <= ptol)
    cand = np.flatnonzero(free & near.any(axis=1))
    if len(cand) < max(need, 2):
        return out, 0
    ix = np.ix_(cand, cand)
    fit = _Fit(e, tol, med[ix], steady[ix], together[ix], ptol[ix])
    support = np.minimum(min_support, rigid.sum(axis=1))
    support = np.maximum(support, 1)
    while fit.seed(need):
        fit.grow(support)
    out[cand] = fit.lab
    ok = (fit.lab < 0)[None, :] & ~fit.clash & (fit.K == 0) & (fit.F >= support[:, None])
    return out, int(ok.any(axis=0).sum())


_MAX_NODES = 20000  # search nodes of near_symmetries (a set with many alike distances: give up)


def near_symmetries(distances_m: np.ndarray, tol_m: float) -> list[np.ndarray]:
    """Relabellings of a set that keep every known distance within ``tol_m``, identity excluded.

    ``distances_m`` (n, n) m, NaN where unknown. Returns permutations ``p``
    ((n,) int: marker ``i`` relabelled ``p[i]``) with
    ``|d[p[i], p[j]] - d[i, j]| <= tol_m`` wherever both are known; empty
    when there is none or the search would not end in ``_MAX_NODES`` steps.
    """
    d = np.asarray(distances_m, dtype=np.float64)
    n = len(d)
    known = np.isfinite(d)
    out: list[np.ndarray] = []
    nodes = 0

    def ok(i: int, j: int, pi: int, pj: int) -> bool:
        return not (known[i, j] and known[pi, pj]) or abs(d[pi, pj] - d[i, j]) <= tol_m

    def search(i: int, perm: list[int], used: set) -> bool:
        nonlocal nodes
        nodes += 1
        if nodes > _MAX_NODES:
            return False
        if i == n:
            if perm != list(range(n)):
                out.append(np.array(perm, dtype=np.int64))
            return True
        for c in range(n):
            if c in used or not all(ok(i, j, c, perm[j]) for j in range(i)):
                continue
            perm.append(c)
            used.add(c)
            if not search(i + 1, perm, used):
                return False
            perm.pop()
            used.discard(c)
        return True

    return out if search(0, [], set()) else []


def _proper_fit_sq(model: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Squared residual sums of the proper rigid fits of ``model`` to ``obs``, frame by frame.

    ``model``, ``obs`` : (F, k, 3) m, NaN rows where a marker is unseen (left out).
    Returns (F,) m^2 (NaN for a frame of fewer than 4 seen).
    """
    seen = np.isfinite(obs[..., 0]) & np.isfinite(model[..., 0])
    cnt = seen.sum(axis=1)
    w = seen[..., None].astype(np.float64)
    m = np.where(seen[..., None], model, 0.0)
    o = np.where(seen[..., None], obs, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mc = m - (m * w).sum(axis=1, keepdims=True) / cnt[:, None, None]
        oc = o - (o * w).sum(axis=1, keepdims=True) / cnt[:, None, None]
    mc, oc = mc * w, oc * w
    H = np.einsum("fki,fkj->fij", mc, oc)
    H = np.where(np.isfinite(H), H, 0.0)
    U, S, Vt = np.linalg.svd(H)
    sign = np.sign(np.linalg.det(U @ Vt))
    S = S.copy()
    S[:, 2] *= np.where(sign == 0, 1.0, sign)  # proper rotations only: the mirror pays
    res = (mc ** 2).sum(axis=(1, 2)) + (oc ** 2).sum(axis=(1, 2)) - 2 * S.sum(axis=1)
    return np.where(cnt >= 4, np.maximum(res, 0.0), np.nan)


def _mean_error(measured: np.ndarray, expected: np.ndarray) -> float:
    """Mean absolute difference of measured and expected distances where both are known (inf: none)."""
    e = np.abs(measured - expected)
    return float(np.nanmean(e)) if np.isfinite(e).any() else np.inf


def _by_distances(which: np.ndarray, marker: np.ndarray, positions: np.ndarray, distances_m: np.ndarray,
                  perms: list[np.ndarray], margin: float) -> np.ndarray:
    """Markers of tracks ``which`` that no rigid fit judged, by their distances to the labelled tracks.

    A track seen with fewer than three labelled partners cannot be told from
    its mirror image; its marker ``a`` is compared with the markers a
    near-symmetry maps it to, by the mean error of the median distances to
    its partners seen with it: another marker is taken when its error is
    below ``margin`` times ``a``'s (and no track of it is seen with the
    track), the track is unlabelled (-1) when one is below ``a``'s but not
    clearly, else ``a`` is kept.
    """
    out = marker[which].copy()
    lab = np.flatnonzero(marker >= 0)
    seen = np.isfinite(positions[..., 0])
    for n, k in enumerate(which):
        a = int(marker[k])
        partners = [j for j in lab if j != k and np.isfinite(distances_m[a, marker[j]])]
        alts = sorted({int(p[a]) for p in perms} - {a})
        if not partners or not alts:
            continue
        both = seen[:, [k]] & seen[:, partners]  # (F, P)
        use = both.any(axis=0)
        if not use.any():
            continue
        partners = [j for j, u in zip(partners, use) if u]
        d = np.linalg.norm(positions[:, partners] - positions[:, [k]], axis=2)  # (F, P), NaN unseen
        med = np.nanmedian(np.where(both[:, use], d, np.nan), axis=0)
        pm = marker[partners]

        e_a = _mean_error(med, distances_m[a, pm])
        busy = {int(marker[j]) for j in lab if j != k and (seen[:, k] & seen[:, j]).any()}
        scored = [(_mean_error(med, distances_m[b, pm]), b) for b in alts if b not in busy]
        if not scored:
            continue
        e_b, b = min(scored)
        if e_b < margin * e_a:
            out[n] = b
        elif e_b < e_a:
            out[n] = -1
    return out


def resolve_mirrors(marker: np.ndarray, positions: np.ndarray, model_m: np.ndarray, distances_m: np.ndarray,
                    tol_m: float, margin: float = 0.5) -> np.ndarray:
    """Relabel a set's tracks where its positions fit a near-symmetric relabelling better.

    Parameters
    ----------
    marker : (T,) int
        Each track's marker of the set (-1 none), as :func:`label_set` gives it.
    positions : (F, T, 3) float, m
        The tracks' positions (NaN where unseen).
    model_m : (n, 3) float, m
        The set's marker positions in its own frame.
    distances_m : (n, n) float, m
        The set's distances (NaN where not rigid).
    tol_m : float
        The set's tolerance: relabellings keeping the distances within twice it are tried.
    margin : float
        A relabelling is taken on a run of frames only when its fit's squared
        residuals are below ``margin`` times the labelling's.

    Returns
    -------
    (T,) int64
        The markers, each track's the one the runs of frames it is seen in
        prefer (by frames), -1 for tracks that would then share a marker in
        a frame (never a name when unsure).

    Notes
    -----
    The frames are cut into runs in which the same labelled tracks are seen;
    in each run of 4 or more tracks every relabelling (and the identity) is
    fitted to the tracks' positions by a proper rotation, frame by frame.
    """
    marker = np.asarray(marker, dtype=np.int64)
    idx = np.flatnonzero(marker >= 0)
    if len(idx) < 4:
        return marker
    perms = near_symmetries(distances_m, 2 * tol_m)
    if not perms:
        return marker
    cand = [np.arange(len(model_m))] + perms
    obs = positions[:, idx]  # (F, k, 3)
    seen = np.isfinite(obs[..., 0])
    keep = seen.sum(axis=1) >= 4
    if not keep.any():
        return marker
    frames = np.flatnonzero(keep)
    pattern = seen[frames]
    new_run = np.r_[True, (pattern[1:] != pattern[:-1]).any(axis=1) | (np.diff(frames) > 1)]
    run = np.cumsum(new_run) - 1
    a = marker[idx]
    cost = np.stack([_proper_fit_sq(np.broadcast_to(model_m[p[a]], obs[frames].shape), obs[frames])
                     for p in cand])  # (P, n_frames)
    n_runs = int(run[-1]) + 1
    per_run = np.stack([np.bincount(run, weights=np.nan_to_num(c), minlength=n_runs) for c in cost])
    choice = np.argmin(per_run, axis=0)
    choice = np.where(per_run[choice, np.arange(n_runs)] < margin * per_run[0], choice, 0)
    votes = np.zeros((len(idx), len(model_m)))
    chosen = choice[run]  # (n_frames,)
    for k in range(len(idx)):
        on = pattern[:, k]
        votes[k] = np.bincount(np.array([cand[c][a[k]] for c in chosen[on]], dtype=np.int64),
                               minlength=len(model_m))
    out = marker.copy()
    judged = votes.max(axis=1) > 0
    out[idx] = np.where(judged, np.argmax(votes, axis=1), a)
    out[idx[~judged]] = _by_distances(idx[~judged], out, positions, distances_m, perms, margin)
    # two tracks of one marker seen in one frame: neither keeps it
    lab_seen = np.where(seen, out[idx][None, :], -1)
    for m in np.unique(out[idx]):
        both = (lab_seen == m).sum(axis=1) > 1
        if both.any():
            clash = np.flatnonzero((lab_seen[both] == m).any(axis=0))
            out[idx[clash]] = -1
    changed = int(np.sum(out[idx] != a))
    if changed:
        log.info("marker set: %d track(s) relabelled or unlabelled by the rigid fit of the positions "
                 "(a near-mirror relabelling fits the distances)", changed)
    return out


# ---------------------------------------------------------------------- in blocks of frames
_BINS = 1024  # a pair's bins across 16 standard deviations of its distance (and one below, one above)
_SUB_BINS = 256  # sub-bins of the bin a percentile falls in


def _block_moments(pos: np.ndarray):
    """(n, sum d^2, sum d^4, together) of a block's track pairs (pair_stats' sums, the block's own centre)."""
    seen = np.all(np.isfinite(pos), axis=2)
    m = seen.astype(np.float64)
    centre = pos[seen].mean(axis=0) if seen.any() else np.zeros(3)
    p = pos - centre
    p[~seen] = 0.0
    s = np.sum(p * p, axis=2)
    n = m.T @ m
    q = sum(p[..., k].T @ p[..., k] for k in range(3))
    a = s.T @ m
    sum_d2 = a + a.T - 2 * q
    b = (s * s).T @ m
    sq = sum((s * p[..., k]).T @ p[..., k] for k in range(3))
    q2 = sum((1 if k == j else 2) * (p[..., k] * p[..., j]).T @ (p[..., k] * p[..., j])
             for k in range(3) for j in range(k, 3))
    sum_d4 = b + b.T + 2 * (s.T @ s) + 4 * q2 - 4 * sq - 4 * sq.T
    return n, sum_d2, sum_d4


def pair_stats_blocks(blocks, n_tracks: int, min_overlap: int, distances_m: np.ndarray, tol_m: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pair_stats` (and the pairs seen together) over blocks of frames, in bounded memory.

    Parameters
    ----------
    blocks : callable
        ``blocks()`` gives a new iterator over the take's (B, T, 3) float64
        position blocks (m, NaN = missing), consecutive frames in order; it is
        called four times (moments; the percentiles' bins, sub-bins and values).
    n_tracks : int
        T.
    min_overlap, distances_m, tol_m
        As :func:`pair_stats`.

    Returns
    -------
    med, spread : (T, T) float64
        As :func:`pair_stats`: the exact percentiles of the pairs near an
        expected distance are the same values (each pair's distances counted
        in 1,024 bins across 16 of its moment standard deviations, then in 256
        sub-bins of the bins its 10th, 50th and 90th percentiles fall in, then
        only the values of those sub-bins kept); the moment estimates of the
        others agree to rounding (the sums are gathered block by block).
    together : (T, T) bool
        Seen in a common frame (diagonal False).

    Notes
    -----
    Memory holds a block (a batch of pairs of it at a time), a few (T, T)
    arrays, the counts (1,026 + 3 x 256 a near pair, whatever the take's
    length) and the values of three sub-bins a pair (some 1 / 40,000 of a
    pair's frames for a bell-shaped spread: a few at 100,000 frames).
    """
    t = int(n_tracks)
    n = np.zeros((t, t))
    sum_d2 = np.zeros((t, t))
    sum_d4 = np.zeros((t, t))
    for pos in blocks():
        bn, b2, b4 = _block_moments(pos)
        n += bn
        sum_d2 += b2
        sum_d4 += b4
    together = n > 0
    np.fill_diagonal(together, False)
    ok = n >= max(min_overlap, 1)
    np.fill_diagonal(ok, False)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_d2 = np.where(ok, sum_d2 / n, np.nan)
        var_d2 = np.maximum(np.where(ok, sum_d4 / n, np.nan) - mean_d2 ** 2, 0.0)
        med = np.sqrt(np.maximum(mean_d2, 0.0))
        spread = 2.56 * np.sqrt(var_d2) / np.maximum(2 * med, 1e-9)
    del sum_d2, sum_d4, mean_d2, var_d2
    near = np.zeros_like(ok)
    for dist in np.unique(distances_m):
        near |= ok & (np.abs(med - dist) <= 2 * tol_m)
    i, j = np.nonzero(np.triu(near))
    if not len(i):
        return med, spread, together
    n_pairs = len(i)
    cnt = n[i, j].astype(np.int64)
    ranks = np.stack([np.round(f * (cnt - 1)).astype(np.int64) for f in (0.1, 0.5, 0.9)])  # (3, P)
    # each pair's bins: _BINS across 8 (moment) standard deviations either side of its moment
    # median, one bin below and one above; then _SUB_BINS inside each bin a percentile falls in
    std = np.maximum(spread[i, j] / 2.56, 1e-7)
    low = med[i, j] - 8 * std
    width = 16 * std / _BINS

    def distances():
        """(pair, distance) of the near pairs' finite distances: a block and a batch of pairs at a time."""
        for pos in blocks():
            batch = int(max(1, _PAIR_BATCH_BYTES // max(24 * len(pos), 1)))
            for lo in range(0, n_pairs, batch):
                sl = slice(lo, lo + batch)
                d = np.linalg.norm(pos[:, i[sl]] - pos[:, j[sl]], axis=2)
                fin = np.isfinite(d)
                yield np.broadcast_to(np.arange(lo, min(lo + batch, n_pairs)), d.shape)[fin], d[fin]

    def bin_of(p: np.ndarray, d: np.ndarray) -> np.ndarray:
        """0 below the range, 1.._BINS inside, _BINS + 1 above."""
        with np.errstate(invalid="ignore"):
            k = np.floor((d - low[p]) / width[p])
        return (np.clip(k, -1, _BINS) + 1).astype(np.int64)

    def sub_of(p: np.ndarray, d: np.ndarray, b: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            k = np.floor((d - (low[p] + (b - 1) * width[p])) / width[p] * _SUB_BINS)
        return np.clip(k, 0, _SUB_BINS - 1).astype(np.int64)

    nb = _BINS + 2
    # pass 2: the bins' counts
    counts = np.zeros(n_pairs * nb, np.int64)
    for p, d in distances():
        counts += np.bincount(p * nb + bin_of(p, d), minlength=n_pairs * nb)
    cum = np.cumsum(counts.reshape(n_pairs, nb), axis=1)  # (P, nb)
    del counts
    target = np.stack([np.argmax(cum > r[:, None], axis=1) for r in ranks])  # (3, P): the bins
    below = np.where(target > 0, np.take_along_axis(cum, np.maximum(target - 1, 0).T, axis=1).T, 0)
    del cum
    inner = (target > 0) & (target < nb - 1)
    # pass 3: the sub-bins' counts in the target bins (an open-ended bin: all its values kept)
    sub = np.zeros((3, n_pairs * _SUB_BINS), np.int64)
    for p, d in distances():
        b = bin_of(p, d)
        for q in range(3):
            sel = (b == target[q, p]) & inner[q, p]
            if sel.any():
                sub[q] += np.bincount(p[sel] * _SUB_BINS + sub_of(p[sel], d[sel], b[sel]),
                                      minlength=n_pairs * _SUB_BINS)
    scum = np.cumsum(sub.reshape(3, n_pairs, _SUB_BINS), axis=2)
    del sub
    rel = ranks - below  # the rank within the target bin
    starget = np.argmax(scum > rel[..., None], axis=2)  # (3, P)
    sbelow = np.where(starget > 0, np.take_along_axis(scum, np.maximum(starget - 1, 0)[..., None],
                                                       axis=2)[..., 0], 0)
    del scum
    starget = np.where(inner, starget, -1)
    sbelow = np.where(inner, sbelow, 0)
    # pass 4: the values of the target sub-bins (or open-ended bins)
    kept: list[list[tuple[np.ndarray, np.ndarray]]] = [[], [], []]
    for p, d in distances():
        b = bin_of(p, d)
        for q in range(3):
            sel = b == target[q, p]
            if not sel.any():
                continue
            ps, ds = p[sel], d[sel]
            keep = ~inner[q, ps] | (sub_of(ps, ds, b[sel]) == starget[q, ps])
            kept[q].append((ps[keep], ds[keep]))
    pick = np.zeros((3, n_pairs))
    for q in range(3):
        ps = np.concatenate([k for k, _ in kept[q]])
        ds = np.concatenate([v for _, v in kept[q]])
        order = np.lexsort((ds, ps))
        ps, ds = ps[order], ds[order]
        start = np.searchsorted(ps, np.arange(n_pairs))
        pick[q] = ds[start + rel[q] - sbelow[q]]
    med[i, j] = med[j, i] = pick[1]
    spread[i, j] = spread[j, i] = pick[2] - pick[0]
    return med, spread, together


def resolve_mirrors_blocks(marker: np.ndarray, blocks, model_m: np.ndarray, distances_m: np.ndarray,
                           tol_m: float, margin: float = 0.5) -> np.ndarray:
    """:func:`resolve_mirrors` over blocks of frames (``blocks()``: as :func:`pair_stats_blocks`').

    The runs of frames are carried across block borders (a run's fit costs
    summed in frame order, as in one pass), each run's votes counted when
    it ends. The tracks no run judged are decided as :func:`_by_distances`
    does, from their own frames (gathered in a second pass).
    """
    marker = np.asarray(marker, dtype=np.int64)
    idx = np.flatnonzero(marker >= 0)
    if len(idx) < 4:
        return marker
    perms = near_symmetries(distances_m, 2 * tol_m)
    if not perms:
        return marker
    cand = [np.arange(len(model_m))] + perms
    a = marker[idx]
    n_model = len(model_m)
    votes = np.zeros((len(idx), n_model))
    maps = np.stack([c[a] for c in cand])  # (P, k): each track's marker under each relabelling
    state = {"pattern": None, "cost": None, "last": -2, "len": 0}
    offset = 0
    any_kept = False

    def close_run() -> None:
        if state["pattern"] is None:
            return
        per = state["cost"]
        c = int(np.argmin(per))
        c = c if per[c] < margin * per[0] else 0
        on = state["pattern"]
        votes[np.flatnonzero(on), maps[c][on]] += state["len"]
        state["pattern"] = None

    for pos in blocks():
        obs = pos[:, idx]
        seen = np.isfinite(obs[..., 0])
        keep = seen.sum(axis=1) >= 4
        frames = np.flatnonzero(keep)
        if len(frames):
            any_kept = True
            pattern = seen[frames]
            g = frames + offset
            new_run = np.r_[True, (pattern[1:] != pattern[:-1]).any(axis=1) | (np.diff(g) > 1)]
            cont = (state["pattern"] is not None and g[0] == state["last"] + 1
                    and np.array_equal(pattern[0], state["pattern"]))
            if not cont:
                close_run()
            new_run[0] = not cont
            run = np.cumsum(new_run) - (0 if cont else 1)  # run 0: the carried one when it goes on
            cost = np.stack([np.nan_to_num(_proper_fit_sq(np.broadcast_to(model_m[p[a]], obs[frames].shape),
                                                          obs[frames])) for p in cand])  # (P, n)
            n_runs = int(run[-1]) + 1
            if cont:  # the carried run's sums go on in frame order: its partial sum first
                w_run = np.r_[0, run]
                per_run = np.stack([np.bincount(w_run, weights=np.r_[state["cost"][q], c], minlength=n_runs)
                                    for q, c in enumerate(cost)])
                length0 = state["len"]
            else:
                per_run = np.stack([np.bincount(run, weights=c, minlength=n_runs) for c in cost])
                length0 = 0
            lengths = np.bincount(run, minlength=n_runs)
            lengths[0] += length0
            starts = np.flatnonzero(np.r_[True, np.diff(run) > 0])
            for r in range(n_runs - 1):  # the runs that end in this block
                state.update(pattern=pattern[starts[r]], cost=per_run[:, r], len=int(lengths[r]))
                close_run()
            state.update(pattern=pattern[-1], cost=per_run[:, -1], len=int(lengths[-1]), last=int(g[-1]))
        offset += len(pos)
    close_run()
    if not any_kept:
        return marker
    out = marker.copy()
    judged = votes.max(axis=1) > 0
    out[idx] = np.where(judged, np.argmax(votes, axis=1), a)
    if (~judged).any():
        out[idx[~judged]] = _by_distances_blocks(idx[~judged], out, blocks, distances_m, perms, margin)
    # two tracks of one marker seen in one frame: neither keeps it
    clash = np.zeros(len(idx), bool)
    lab_idx = out[idx]
    for pos in blocks():
        seen = np.isfinite(pos[:, idx, 0])
        lab_seen = np.where(seen, lab_idx[None, :], -1)
        for m in np.unique(lab_idx):
            both = (lab_seen == m).sum(axis=1) > 1
            if both.any():
                clash |= (lab_seen[both] == m).any(axis=0)
    out[idx[clash]] = -1
    changed = int(np.sum(out[idx] != a))
    if changed:
        log.info("marker set: %d track(s) relabelled or unlabelled by the rigid fit of the positions "
                 "(a near-mirror relabelling fits the distances)", changed)
    return out


def _by_distances_blocks(which: np.ndarray, marker: np.ndarray, blocks, distances_m: np.ndarray,
                         perms: list[np.ndarray], margin: float) -> np.ndarray:
    """:func:`_by_distances` of tracks ``which`` from the frames they are seen in (read from the blocks)."""
    sub = []
    for pos in blocks():
        here = np.isfinite(pos[:, which, 0]).any(axis=1)
        if here.any():
            sub.append(pos[here])
    if not sub:
        return marker[which].copy()
    return _by_distances(which, marker, np.concatenate(sub), distances_m, perms, margin)
