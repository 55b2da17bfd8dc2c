"""One frame's correspondence: which unlabelled blobs of different views are the same marker.

Every blob of a frame (and the second centre of a blob judged occluded) is an
*observation*: a ray from its camera. The search, vectorised over
observations and candidates (a few hundred numpy calls a frame, each over all
of them; the per-rig quantities come cached on :class:`RigArrays`):

1. **Epipolar candidates.** The distance of every observation's ray from the
   epipolar plane of every observation of another camera (the two centres and
   its ray), in pixels of its camera; pairs within ``tol_px`` whose rays meet
   at more than ``min_angle_deg`` in front of both cameras are seeds. A first
   search seeds from each camera's partner nearest 90 degrees (the best
   baseline: about one seed a marker instead of one for every pair of its
   views), a second from every camera pair among the blobs left.
2. **Seed points.** Each seed pair's two rays meet (closest approach) in a 3D
   point; it is projected into every camera and takes the nearest
   observation within ``tol_px`` in each (the verification in the other
   views), then is solved again from those views, dropping views off by
   more than ``tol_px``. Seeds of one marker find the same views and are
   merged; a seed's score is its number of views less its RMS over
   ``tol_px``.
3. **Each blob once.** Rounds of a parallel greedy choice: a candidate is
   accepted when it is the best-scoring candidate of every blob it uses
   (the best candidate overall always is); the blobs it used are removed
   from the others, which are solved and scored again. Candidates need
   ``min_support`` views (3: a chance alignment of two rays is common, of
   three rare), which suppresses ghosts.
4. **Two-view points** (``min_views=2``): among the blobs left, a pair of
   epipolar partners within ``pair_tol_px`` that have no other such partner.
   :func:`match_frames` can instead return every such candidate pair with
   its epipolar distance, for :func:`triangulate.reconstruct` to choose the
   lone pairs (:func:`lone_candidates`) within a tolerance from the noise it
   measures on the points of three or more views.

:func:`match_frames` runs the search on every frame of a table in one call of
the kernel (the per-frame Python cost is then none).

With the compiled kernel :mod:`triangulate._match` (built at install; C, see
``_match.c``) :func:`match_frame` runs the same search, formula for formula,
in plain loops over the frame's observations (about a tenth of the numpy
path's cost, which is numpy's per-call overhead on a few hundred elements;
both grow as M^2 in the epipolar step): the same rows in the same order;
floats may differ in the last bits where numpy's matrix products round
otherwise. The numpy code below is the fallback and the reference.
"""

from __future__ import annotations

import numpy as np

from triangulate.linear import _linear_xyw
from triangulate.views import RigArrays, TriangulationInputError, _dot, _to_cameras

try:
    from triangulate import _match
except ImportError:  # not compiled: the numpy path
    _match = None

__all__ = ["best_candidates", "lone_candidates", "match_frame", "match_frames"]

_NEAR = 1.25  # epipolar neighbours searched in verification, in tol_px (the distance is approximate)


def _nonzero2(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.nonzero`` of a 2-D mask, by its flat indices (an order of magnitude faster in numpy 2)."""
    flat = np.flatnonzero(mask)
    i = flat // mask.shape[1]
    return i, flat - i * mask.shape[1]


def _changes(a: np.ndarray) -> np.ndarray:
    """(n,) bool: where a value differs from the one before (the first always; ``np.r_`` is slow)."""
    out = np.empty(len(a), dtype=bool)
    if len(a):
        out[0] = True
        np.not_equal(a[1:], a[:-1], out=out[1:])
    return out


def _smallest_of_runs(key: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Index of the smallest ``value`` in each run of equal ``key`` (the first of equal values).

    ``key`` : (n,) int, equal keys adjacent; ``value`` : (n,) float. Returns (n_runs,) int.
    """
    if not len(key):
        return np.zeros(0, dtype=np.int64)
    new_run = _changes(key)
    run = np.cumsum(new_run) - 1
    at_min = np.flatnonzero(value == np.minimum.reduceat(value, np.flatnonzero(new_run))[run])
    return at_min[_changes(run[at_min])]


def _rays(cams: RigArrays, cam: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Unit world directions of observations: (M,) camera index, (M, 2) normalised -> (M, 3)."""
    R = np.take(cams.R, cam, axis=0)  # np.take: several times faster than R[cam] for rows
    x, y = nrm[:, 0:1], nrm[:, 1:2]
    return (x * R[:, 0] + y * R[:, 1] + R[:, 2]) / np.sqrt(1.0 + x * x + y * y)  # R^T (x, y, 1)


def _epipolar(cams: RigArrays, cam: np.ndarray, d: np.ndarray, starts: np.ndarray, tol_px: float,
              near_px: float):
    """Epipolar neighbours of every observation, and the seed pairs among them.

    The epipolar distance of observations p, q of cameras ``cam[p] < cam[q]``:
    the angle of ray q from the plane of ray p and the two camera centres,
    times q's focal length (about the distance in q's image of q from p's
    epipolar line). Observations are sorted by camera, camera ``b`` holding
    ``starts[b]:starts[b+1]``; each camera's block against all earlier
    cameras is one matrix product.

    Returns
    -------
    near : (M, M) bool
        Symmetric: pairs of different cameras within ``near_px``.
    p, q : (n,) int
        The pairs within ``tol_px``, ``cam[p] < cam[q]``, sorted by ``(p, q)``.
    e : (n,) float, px
        Their epipolar distances.
    """
    M = len(cam)
    f = cams.focal
    near = np.zeros((M, M), dtype=bool)
    E = np.full((M, M), np.inf)
    # Normals of the epipolar planes of every ray towards every camera, scaled by 1 / their
    # length and that camera's focal length, component by component (np.cross and sums over a
    # last axis of 3 cost ten times more): (n_cams, M, 3).
    ux, uy, uz = np.take(cams.baselines_by_axis, cam, axis=2)  # (n_cams, M) each
    dT = d.T.copy()
    dx, dy, dz = dT[0], dT[1], dT[2]
    n0, n1, n2 = uy * dz - uz * dy, uz * dx - ux * dz, ux * dy - uy * dx
    with np.errstate(invalid="ignore", divide="ignore"):
        s = f[:, None] / np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        nv = np.stack([n0 * s, n1 * s, n2 * s], axis=-1)
    for b in range(1, len(f)):
        lo, hi = starts[b], starts[b + 1]
        if lo == hi or lo == 0:
            continue
        blk = np.abs(nv[b, :lo] @ dT[:, lo:hi])  # NaN (a ray through a centre): never near
        E[:lo, lo:hi] = blk
        m = blk <= near_px
        near[:lo, lo:hi] = m
        near[lo:hi, :lo] = m.T
    p, q = _nonzero2(E <= tol_px)
    return near, p, q, E[p, q]


def _seed_rays(C: np.ndarray, cam: np.ndarray, d: np.ndarray, p: np.ndarray, q: np.ndarray,
               min_sin2: float):
    """Closest approach of ray pairs (p, q): distances along each ray (n,), (n,) m and validity (n,).

    Valid: the rays meet at more than the angle whose squared sine is ``min_sin2``,
    in front of both cameras.
    """
    dp, dq = np.take(d, p, axis=0), np.take(d, q, axis=0)
    w = np.take(C, cam[p], axis=0) - np.take(C, cam[q], axis=0)
    b = _dot(dp, dq)
    e1 = _dot(dp, w)
    e2 = _dot(dq, w)
    den = 1.0 - b * b
    ok = den > min_sin2
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (b * e2 - e1) / den
        u = (e2 - b * e1) / den
    ok &= (s > 0) & (u > 0)
    return s, u, ok


def _seed_points(C: np.ndarray, cam: np.ndarray, d: np.ndarray, p: np.ndarray, q: np.ndarray,
                 s: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The midpoints of the closest approach of ray pairs (p, q) at distances s, u: (n, 3) m."""
    dp, dq = np.take(d, p, axis=0), np.take(d, q, axis=0)
    cp, cq = np.take(C, cam[p], axis=0), np.take(C, cam[q], axis=0)
    return 0.5 * (cp + s[:, None] * dp + cq + u[:, None] * dq)


class _Frame:
    """The observations of one frame, grouped by camera, and the search's working arrays."""

    def __init__(self, cams: RigArrays, cam: np.ndarray, nrm: np.ndarray, blob: np.ndarray):
        self.cams = cams
        self.cam, self.nrm, self.blob = cam, nrm, blob
        n_cams = len(cams.names)
        self.starts = np.searchsorted(cam, np.arange(n_cams + 1))
        self.f2 = cams.focal ** 2  # (n_cams,) px^2
        self.nrm_pad = np.concatenate([nrm, np.zeros((1, 2))])  # index -1: a zero row

    def verify(self, p: np.ndarray, q: np.ndarray, X: np.ndarray, near: np.ndarray,
               used_blob: np.ndarray, tol_px: float) -> np.ndarray:
        """The views of seed points: the nearest observation within ``tol_px`` in each camera.

        Parameters
        ----------
        p, q : (n,) int
            The seed pairs' observations.
        X : (n, 3) float, m
            Their points.
        near : (M, M) bool
            Epipolar neighbours: only observations near the epipolar lines of
            both seeds are projected against (the others cannot be within
            ``tol_px`` of the point's image).
        used_blob : (n_blobs,) bool
            Blobs already taken (not offered).

        Returns
        -------
        (n, n_cams) int
            Observation per camera, -1 none; the seed's own two included.
        """
        n, n_cams = len(p), len(self.cams.names)
        h, r = _nonzero2(near[p] & near[q])
        if used_blob.any():
            free = ~used_blob[self.blob[r]]
            h, r = h[free], r[free]
        c = self.cam[r]
        Xc = np.take(_to_cameras(self.cams, X).reshape(-1, 3), c * n + h, axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            e = Xc[:, :2] / Xc[:, 2:3] - np.take(self.nrm, r, axis=0)
        d2 = _dot(e, e) * self.f2[c]
        good = (d2 <= tol_px**2) & (Xc[:, 2] > 0)
        h, r, c, d2 = h[good], r[good], c[good], d2[good]
        # The nearest of each (seed, camera), ties to the earlier observation. The pairs come
        # sorted by seed, then observation, so by camera too (observations are sorted by camera):
        # each (seed, camera) is a run.
        sel = _smallest_of_runs(h * n_cams + c, d2)
        S = np.full((n, n_cams), -1)
        S[h[sel], c[sel]] = r[sel]
        S[np.arange(n), self.cam[p]] = p
        S[np.arange(n), self.cam[q]] = q
        return S

    def solve(self, S: np.ndarray, tol_px: float):
        """Solve candidates from their views, drop views off by more than ``tol_px``, score them.

        ``S`` : (n, n_cams) observation per camera (-1 none). Returns the
        cleaned ``S``, the points (n, 3), their RMS (n,) px and views (n,).
        """
        f2 = self.f2[:, None]
        rows = None  # the candidates solved in this pass: all, then those that lost a view
        for _ in range(2):
            Sr = S if rows is None else S[rows]
            seen = (Sr >= 0).T  # (n_cams, n)
            xy = np.take(self.nrm_pad, Sr.T, axis=0)  # (n_cams, n, 2), zeros where unseen
            x, y = xy[..., 0], xy[..., 1]
            Xr, ok = _linear_xyw(self.cams, x, y, seen.astype(np.float64))
            Xc = _to_cameras(self.cams, np.where(ok[:, None], Xr, 0.0))
            with np.errstate(invalid="ignore", divide="ignore"):
                iz = 1.0 / Xc[..., 2]
                ex, ey = Xc[..., 0] * iz - x, Xc[..., 1] * iz - y
            e2r = (ex * ex + ey * ey) * f2  # (n_cams, n) px^2
            gr = (e2r <= tol_px**2) & (Xc[..., 2] > 0) & (seen & ok)
            lost = np.flatnonzero((gr != seen).any(axis=0))  # the others would not change
            if rows is None:
                X, good, e2 = Xr, gr, e2r
                S = np.where(gr.T, S, -1)
                rows = lost
            else:
                X[rows], good[:, rows], e2[:, rows] = Xr, gr, e2r
                S[rows] = np.where(gr.T, Sr, -1)
                rows = rows[lost]
            if not len(rows):
                break
        nv = good.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(np.where(good, e2, 0.0).sum(axis=0) / nv)
        return S, X, rms, nv


def _unique_rows(S: np.ndarray) -> np.ndarray:
    """Index of the first of each distinct row of an int array (n, k) >= -1, in sorted row order.

    The rows are packed into as few int64 keys as hold them (``S + 1`` in fixed-width bit
    fields, the first column highest), so the lexicographic sort has a key or two, not k.
    """
    n, k = S.shape
    if n < 2:
        return np.arange(n)
    bits = (int(S.max()) + 2).bit_length()
    per = max(1, 63 // bits)
    v = S + 1
    keys = []
    for j in range(0, k, per):
        cols = v[:, j:j + per]
        keys.append(cols @ (np.int64(1) << (bits * np.arange(cols.shape[1] - 1, -1, -1, dtype=np.int64))))
    order = np.lexsort(keys[::-1]) if len(keys) > 1 else np.argsort(keys[0], kind="stable")
    new = np.zeros(n, dtype=bool)
    new[0] = True
    for key in keys:
        ks = key[order]
        new[1:] |= ks[1:] != ks[:-1]
    return order[new]


def _seed_camera_pairs(cams: RigArrays) -> np.ndarray:
    """The camera pairs that seed the first search: each camera's partner nearest 90 degrees.

    Returns (n_cams, n_cams) bool, symmetric. The second search seeds from
    every pair, among the blobs the first one left.
    """
    return cams.seed_pairs  # computed once per rig


def _search(fr: "_Frame", p, q, X, near, used_blob, opts, found: list) -> None:
    """Verified candidates from seed pairs, chosen greedily, each blob once (appends to found)."""
    blob = fr.blob
    S = fr.verify(p, q, X, near, used_blob, opts.tol_px)
    S = S[(S >= 0).sum(axis=1) >= opts.min_support]
    S = S[_unique_rows(S)]
    if not len(S):
        return
    S, _, rms, nv = fr.solve(S, opts.tol_px)
    for _ in range(opts.max_rounds):
        keep = nv >= opts.min_support
        S, rms, nv = S[keep], rms[keep], nv[keep]
        first = _unique_rows(S)
        S, rms, nv = S[first], rms[first], nv[first]
        if not len(S):
            break
        win = _winners(S, blob, nv - rms / opts.tol_px)
        found.append(S[win])
        used_blob[blob[S[win][S[win] >= 0]]] = True
        S, rms, nv = S[~win], rms[~win], nv[~win]
        hit = (S >= 0) & used_blob[blob[np.maximum(S, 0)]]
        touched = np.flatnonzero(hit.any(axis=1))
        if len(touched):
            S, rms, nv = S.copy(), rms.copy(), nv.copy()
            S[touched], _, rms[touched], nv[touched] = fr.solve(
                np.where(hit[touched], -1, S[touched]), opts.tol_px)


def match_frame(cams: RigArrays, cam: np.ndarray, nrm: np.ndarray, blob: np.ndarray,
                opts, seed_pairs: np.ndarray | None = None) -> np.ndarray:
    """Which observations of one frame are the same marker.

    Parameters
    ----------
    cams : RigArrays
    cam : (M,) int
        Camera index of each observation, sorted ascending
        (:class:`TriangulationInputError` for an unsorted one or an index out of range).
    nrm : (M, 2) float
        Undistorted normalised coordinates of each observation.
    blob : (M,) int
        Blob of each observation, ``0 .. n_blobs - 1`` (the two centres of an
        occluded blob share it).
    opts : ReconstructOptions
    seed_pairs : (n_cams, n_cams) bool, optional
        Camera pairs of the first search (default: each camera's partner
        nearest 90 degrees); the second search seeds from all pairs among
        the blobs left.

    Returns
    -------
    (n_points, n_cams) int
        Observation index per camera of each point found, -1 where unused; a
        blob appears in at most one point.
    """
    n_cams = len(cams.names)
    empty = np.zeros((0, n_cams), dtype=np.int64)
    if len(cam) < 2:
        return empty
    cam = np.asarray(cam)
    if (np.diff(cam) < 0).any() or cam[0] < 0 or cam[-1] >= n_cams:
        raise TriangulationInputError(
            f"match_frame: cam must be sorted camera indices in 0..{n_cams - 1}, got {cam[:8]}...")
    if _match is not None:
        return _match_compiled(cams, cam, nrm, blob, opts, seed_pairs)
    fr = _Frame(cams, cam, nrm, blob)
    d = _rays(cams, cam, nrm)
    near, p, q, e = _epipolar(cams, cam, d, fr.starts, opts.tol_px, _NEAR * opts.tol_px)
    s, u, ok = _seed_rays(cams.centers, cam, d, p, q, np.sin(np.radians(opts.min_angle_deg)) ** 2)
    found: list = []
    used_blob = np.zeros(int(blob.max()) + 1, dtype=bool)
    first = ok & (_seed_camera_pairs(cams) if seed_pairs is None else seed_pairs)[cam[p], cam[q]]
    for search in (1, 2):
        pick = first if search == 1 else ok & ~first & ~used_blob[blob[p]] & ~used_blob[blob[q]]
        if pick.any():
            ps, qs = p[pick], q[pick]
            X = _seed_points(cams.centers, cam, d, ps, qs, s[pick], u[pick])
            _search(fr, ps, qs, X, near, used_blob, opts, found)
    if opts.min_views == 2:
        pairs = _lone_pairs(p, q, ok & (e <= opts.pair_tol_px), blob, used_blob)
        if len(pairs):
            S2 = np.full((len(pairs), n_cams), -1)
            S2[np.arange(len(pairs)), cam[pairs[:, 0]]] = pairs[:, 0]
            S2[np.arange(len(pairs)), cam[pairs[:, 1]]] = pairs[:, 1]
            found.append(S2)
    return np.concatenate(found).astype(np.int64) if found else empty


def match_frames(cams: RigArrays, cam: np.ndarray, nrm: np.ndarray, blob: np.ndarray, opts,
                 bounds: np.ndarray, min_views: int | None = None, candidates: bool = False) -> tuple:
    """:func:`match_frame` of every frame of a table, in one call of the kernel where it is built.

    Parameters
    ----------
    cams : RigArrays
    cam : (M,) int
        Camera index of each observation, sorted ascending within each frame.
    nrm : (M, 2) float
        Undistorted normalised coordinates.
    blob : (M,) int
        Blob of each observation within its frame, ``0 ..``.
    opts : ReconstructOptions
    bounds : (F + 1,) int
        Frame ``f`` holds the observations ``bounds[f]:bounds[f + 1]`` (ascending, 0 to M).
    min_views : int, optional
        ``opts.min_views`` unless given (3: no two-view step; the caller picks the pairs among
        the candidates, :func:`lone_candidates`).
    candidates : bool
        Also return the two-view step's candidates: every seed pair within
        ``opts.pair_tol_px`` whose blobs the searches left.

    Returns
    -------
    rows : (n_points, n_cams) int64
        The rows of :func:`match_frame` of each frame in turn, as observation
        indices of the whole table (-1 where unused).
    frame : (n_points,) int64
        The ``f`` of each row.
    pairs : (n, 2) int64, and (n,) float64 px
        With ``candidates``: the candidates' observations (table indices,
        ``cam[p] < cam[q]``, sorted by frame then ``(p, q)``) and epipolar distances.
    """
    n_cams = len(cams.names)
    bounds = np.ascontiguousarray(bounds, dtype=np.int64)
    min_views = int(opts.min_views if min_views is None else min_views)
    if _match is None or not hasattr(_match, "match_frames"):
        rows, frame = [], []
        sub = opts if min_views == opts.min_views else _Views(opts, min_views)
        for f, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            S = match_frame(cams, cam[lo:hi], nrm[lo:hi], blob[lo:hi], sub)
            rows.append(np.where(S >= 0, S + lo, -1))
            frame.append(np.full(len(S), f, dtype=np.int64))
        out = (np.concatenate(rows), np.concatenate(frame)) if rows else \
            (np.zeros((0, n_cams), np.int64), np.zeros(0, np.int64))
        if not candidates:
            return out
        return out + _candidates_numpy(cams, cam, nrm, blob, out[0], opts, bounds)
    f8, i8 = np.float64, np.int64
    try:
        res = _match.match_frames(
            np.ascontiguousarray(cam, i8), np.ascontiguousarray(nrm, f8), np.ascontiguousarray(blob, i8),
            *cams.match_params, n_cams, float(opts.tol_px), float(_NEAR * opts.tol_px),
            float(opts.pair_tol_px), float(np.sin(np.radians(opts.min_angle_deg)) ** 2),
            int(opts.min_support), min_views, int(opts.max_rounds), bounds, bool(candidates))
    except ValueError as e:
        raise TriangulationInputError(f"match_frames: {e}") from None
    out = (np.frombuffer(res[0], dtype=i8).reshape(-1, n_cams), np.frombuffer(res[1], dtype=i8))
    if not candidates:
        return out
    rec = np.frombuffer(res[2], dtype=[("p", i8), ("q", i8), ("e", f8)])
    return out + (np.column_stack([rec["p"], rec["q"]]).astype(i8), rec["e"].copy())


def _candidates_numpy(cams, cam, nrm, blob, rows, opts, bounds):
    """The two-view candidates of :func:`match_frames` by numpy, frame by frame."""
    taken = np.zeros(len(cam), dtype=bool)
    taken[rows[rows >= 0]] = True
    min_sin2 = float(np.sin(np.radians(opts.min_angle_deg)) ** 2)
    n_cams = len(cams.names)
    pq, ee = [np.zeros((0, 2), np.int64)], [np.zeros(0)]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi - lo < 2:
            continue
        c, b = cam[lo:hi], blob[lo:hi]
        d = _rays(cams, c, nrm[lo:hi])
        _, p, q, e = _epipolar(cams, c, d, np.searchsorted(c, np.arange(n_cams + 1)), opts.tol_px, 0.0)
        _, _, ok = _seed_rays(cams.centers, c, d, p, q, min_sin2)
        used_blob = np.zeros(int(b.max()) + 1, dtype=bool)
        used_blob[b[taken[lo:hi]]] = True
        keep = ok & (e <= opts.pair_tol_px) & ~used_blob[b[p]] & ~used_blob[b[q]]
        pq.append(np.column_stack([p[keep], q[keep]]) + lo)
        ee.append(e[keep])
    return np.concatenate(pq).astype(np.int64), np.concatenate(ee)


def lone_candidates(pq: np.ndarray, e: np.ndarray, blob: np.ndarray, tol_px: float) -> np.ndarray:
    """Which two-view candidates make points: the pairs of blobs within ``tol_px`` with no other partner.

    ``pq`` (n, 2) observations and ``e`` (n,) px, as :func:`match_frames` gives
    them; ``blob`` (M,) int, each observation's blob, unique across frames (the
    detection row). Returns the indices of the chosen candidates: for each
    lone blob pair the first of its observation pairs (:func:`_lone_pairs`).
    """
    idx = np.flatnonzero(e <= tol_px)
    if not len(idx):
        return idx
    bp, bq = blob[pq[idx, 0]], blob[pq[idx, 1]]
    lo, hi = np.minimum(bp, bq), np.maximum(bp, bq)
    nb = int(max(bp.max(), bq.max())) + 1
    pairs = np.unique(lo * nb + hi)
    deg = np.bincount(pairs // nb, minlength=nb) + np.bincount(pairs % nb, minlength=nb)
    lone = (deg[bp] == 1) & (deg[bq] == 1)
    idx, lo = idx[lone], lo[lone]
    _, first = np.unique(lo, return_index=True)
    return np.sort(idx[first])


def best_candidates(pq: np.ndarray, e: np.ndarray, blob: np.ndarray, tol_px: float) -> np.ndarray:
    """Which two-view candidates make points: the mutually best pairs of blobs, ranked jointly.

    Rounds of a parallel choice over the candidates within ``tol_px``: a
    candidate is taken when it has the smallest epipolar distance of every
    candidate of both its blobs (ties to the earlier candidate; the best
    candidate overall always is); the blobs taken leave the others, and the
    rounds go on while one is taken. A lone pair (:func:`lone_candidates`) is
    always its blobs' best; a blob whose partners all went to better pairs is
    left alone.

    Parameters
    ----------
    pq : (n, 2) int
        The candidates' observations, as :func:`match_frames` gives them.
    e : (n,) float, px
        Their epipolar distances.
    blob : (M,) int
        Each observation's blob, unique across frames (the detection row).
    tol_px : float
        Candidates farther than this are not offered, px.

    Returns
    -------
    (k,) int
        Indices of the chosen candidates, ascending: for each chosen blob pair
        its observation pair of the smallest distance.
    """
    idx = np.flatnonzero(e <= tol_px)
    if not len(idx):
        return idx
    bp, bq = blob[pq[idx, 0]], blob[pq[idx, 1]]
    rank = np.empty(len(idx), dtype=np.int64)
    rank[np.lexsort((idx, np.asarray(e, dtype=np.float64)[idx]))] = np.arange(len(idx))
    nb = int(max(bp.max(), bq.max())) + 1
    alive = np.ones(len(idx), dtype=bool)
    taken = np.zeros(nb, dtype=bool)
    chosen = []
    while alive.any():
        a = np.flatnonzero(alive)
        best = np.full(nb, len(idx))
        np.minimum.at(best, bp[a], rank[a])
        np.minimum.at(best, bq[a], rank[a])
        win = a[(best[bp[a]] == rank[a]) & (best[bq[a]] == rank[a])]  # never empty: the best of all
        chosen.append(win)
        taken[bp[win]] = taken[bq[win]] = True
        alive &= ~taken[bp] & ~taken[bq]
    return np.sort(idx[np.concatenate(chosen)])


class _Views:
    """Options read as ``opts`` but for ``min_views``."""

    def __init__(self, opts, min_views: int) -> None:
        self._opts, self.min_views = opts, min_views

    def __getattr__(self, name):
        return getattr(self._opts, name)


def _match_compiled(cams: RigArrays, cam, nrm, blob, opts, seed_pairs) -> np.ndarray:
    """:func:`match_frame` by the compiled kernel (same rows, same order)."""
    f8, i8 = np.float64, np.int64
    pairs = cams.seed_pairs if seed_pairs is None else seed_pairs
    n_cams = len(cams.names)
    out = _match.match(
        np.ascontiguousarray(cam, i8), np.ascontiguousarray(nrm, f8), np.ascontiguousarray(blob, i8),
        np.ascontiguousarray(cams.R, f8), np.ascontiguousarray(cams.t, f8),
        np.ascontiguousarray(cams.centers, f8), np.ascontiguousarray(cams.focal, f8),
        np.ascontiguousarray(cams.dlt_basis, f8), np.ascontiguousarray(pairs, np.bool_), n_cams,
        float(opts.tol_px), float(_NEAR * opts.tol_px), float(opts.pair_tol_px),
        float(np.sin(np.radians(opts.min_angle_deg)) ** 2), int(opts.min_support), int(opts.min_views),
        int(opts.max_rounds))
    return np.frombuffer(out, dtype=i8).reshape(-1, n_cams)


def _winners(S: np.ndarray, blob: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Candidates that are the best-scoring candidate of every blob they use, (n,) bool.

    The best of a blob: the highest score, ties to the lowest index (the first in a stable
    sort by descending score).
    """
    hh, cc = _nonzero2(S >= 0)
    bb = blob[S[hh, cc]]
    rank = np.empty(len(S), dtype=np.int64)
    rank[np.argsort(-score, kind="stable")] = np.arange(len(S))
    rh = rank[hh]
    best = np.full(int(blob.max()) + 1, len(S))
    np.minimum.at(best, bb, rh)
    mine = np.bincount(hh[best[bb] == rh], minlength=len(S))
    return mine == (S >= 0).sum(axis=1)


def _lone_pairs(p, q, ok, blob, used_blob) -> np.ndarray:
    """Epipolar pairs of unused blobs that have no other unused partner: (n, 2) observations."""
    free = ok & ~used_blob[blob[p]] & ~used_blob[blob[q]]
    p, q = p[free], q[free]
    if not len(p):
        return np.zeros((0, 2), dtype=np.int64)
    bp, bq = blob[p], blob[q]
    # Distinct partner blobs of each blob (the two centres of one blob count once).
    nb = len(used_blob)
    pairs = np.unique(np.minimum(bp, bq) * nb + np.maximum(bp, bq))
    deg = np.bincount(pairs // nb, minlength=nb) + np.bincount(pairs % nb, minlength=nb)
    lone = (deg[bp] == 1) & (deg[bq] == 1)
    p, q = p[lone], q[lone]
    # A lone blob pair may still come as up to 4 observation pairs (two centres each): keep one.
    _, first = np.unique(np.minimum(blob[p], blob[q]), return_index=True)
    return np.column_stack([p[first], q[first]])
