"""``reconstruct``: unlabelled blobs of 8 views -> 3D points, which blob is which marker.

Per frame, every blob (and the second centre of a blob judged occluded) is an
*observation*: a ray from its camera. The search, vectorised over
observations and candidates:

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

Then, for all frames at once: the occlusion hypotheses of every point are
resolved by its other views (:mod:`triangulate.hypotheses`), the point is
triangulated (robustly, :func:`triangulate.triangulate_full`), and
optionally corrected for the sphere's perspective eccentricity
(:mod:`triangulate.eccentricity`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields, replace

import numpy as np
import pandas as pd

from calib import Rig
from triangulate.hypotheses import choose_hypotheses
from triangulate.linear import (
    RigArrays,
    TriangulationInputError,
    _to_cameras,
    linear_points,
    rig_arrays,
    triangulate_full,
    undistort_normalized_fast,
)

__all__ = ["POINT_COLUMNS", "ReconstructOptions", "match_frame", "reconstruct"]

log = logging.getLogger(__name__)

POINT_COLUMNS = ["frame", "point", "x", "y", "z", "n_cams", "rms_px"]
"""The 3D points table of design.md; ``reconstruct`` adds ``blob_<camera>`` and ``alt_<camera>``."""

_REQUIRED = ("frame", "camera", "x", "y")
_NEAR = 1.25  # epipolar neighbours searched in verification, in tol_px (the distance is approximate)


@dataclass(frozen=True)
class ReconstructOptions:
    """Settings of :func:`reconstruct`."""

    tol_px: float = 2.0  # epipolar and reprojection tolerance of the search, px
    min_views: int = 2  # fewest views of a point (2 adds the lone epipolar pairs)
    min_support: int = 3  # fewest views of a point found by the verified search
    pair_tol_px: float = 0.5  # epipolar tolerance of a two-view point, px (chance pairs are common)
    min_angle_deg: float = 2.0  # smallest angle between a seed pair's rays, degrees
    robust_px: float = 0.3  # final triangulation drops views off by more, px (partly hidden blobs)
    refine: bool = True  # Gauss-Newton refinement of the final points
    sigma_px: float = 0.1  # 2D noise per coordinate where detections give none, px
    sigma_floor_px: float = 0.02  # added in quadrature to the detections' sigma_px (model, calibration), px
    weight_by_sigma: bool = True  # weight views by the detections' sigma_px column when present
    marker_radius_m: float | None = None  # correct the sphere eccentricity for this radius, m
    max_rounds: int = 20  # rounds of the greedy choice per frame

    def __post_init__(self) -> None:
        if not self.sigma_floor_px >= 0:
            raise TriangulationInputError(f"sigma_floor_px must be >= 0, got {self.sigma_floor_px!r}")
        for name in ("tol_px", "pair_tol_px", "robust_px", "sigma_px"):
            if not getattr(self, name) > 0:
                raise TriangulationInputError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.min_views not in (2, 3, 4, 5, 6, 7, 8) or self.min_support < max(2, self.min_views):
            raise TriangulationInputError(
                f"min_views must be 2 or more and min_support at least min_views, got "
                f"{self.min_views} and {self.min_support}")
        if not 0 < self.min_angle_deg < 90:
            raise TriangulationInputError(f"min_angle_deg must be in (0, 90), got {self.min_angle_deg}")
        if self.marker_radius_m is not None and not self.marker_radius_m > 0:
            raise TriangulationInputError(
                f"marker_radius_m must be positive or None, got {self.marker_radius_m!r}")


# ---------------------------------------------------------------------- one frame
def _rays(cams: RigArrays, cam: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Unit world directions of observations: (M,) camera index, (M, 2) normalised -> (M, 3)."""
    h = np.concatenate([nrm, np.ones((len(nrm), 1))], axis=1)
    d = np.einsum("mji,mj->mi", cams.R[cam], h)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _epipolar(cams: RigArrays, cam: np.ndarray, d: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Epipolar distances, (M, M) px, for observation pairs of cameras ``cam[p] < cam[q]``.

    The angle of ray q from the plane of ray p and the two camera centres, times
    q's focal length: about the distance in q's image of q from p's epipolar
    line. inf for pairs within a camera and below the diagonal. Observations
    are sorted by camera, camera ``b`` holding ``starts[b]:starts[b+1]``.
    """
    M = len(cam)
    E = np.full((M, M), np.inf)
    C = cams.centers
    f = cams.focal
    # Normals of the epipolar planes of every ray towards every camera: (M, n_cams, 3).
    nv = np.cross(C[None, :, :] - C[cam][:, None, :], d[:, None, :])
    with np.errstate(invalid="ignore", divide="ignore"):
        nv /= np.linalg.norm(nv, axis=2, keepdims=True)
    for b in range(1, len(C)):
        lo, hi = starts[b], starts[b + 1]
        if lo == hi or lo == 0:
            continue
        E[:lo, lo:hi] = np.abs(nv[:lo, b] @ d[lo:hi].T) * f[b]
    E[np.isnan(E)] = np.inf
    return E


def _seed_points(C: np.ndarray, cam: np.ndarray, d: np.ndarray, p: np.ndarray, q: np.ndarray,
                 min_sin2: float):
    """Closest-approach midpoints of ray pairs (p, q): (n, 3) m and a validity mask (n,)."""
    dp, dq = d[p], d[q]
    cp, cq = C[cam[p]], C[cam[q]]
    w = cp - cq
    b = (dp * dq).sum(axis=1)
    e1 = (dp * w).sum(axis=1)
    e2 = (dq * w).sum(axis=1)
    den = 1.0 - b * b
    ok = den > min_sin2
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (b * e2 - e1) / den
        u = (e2 - b * e1) / den
    ok &= (s > 0) & (u > 0)
    X = 0.5 * (cp + s[:, None] * dp + cq + u[:, None] * dq)
    return X, ok


class _Frame:
    """The observations of one frame, grouped by camera, and the search's working arrays."""

    def __init__(self, cams: RigArrays, cam: np.ndarray, nrm: np.ndarray, blob: np.ndarray):
        self.cams = cams
        self.cam, self.nrm, self.blob = cam, nrm, blob
        n_cams = len(cams.names)
        self.starts = np.searchsorted(cam, np.arange(n_cams + 1))
        self.f2 = cams.focal[:, None, None] ** 2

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
        n = len(p)
        h, r = np.nonzero(near[p] & near[q])
        free = ~used_blob[self.blob[r]]
        h, r = h[free], r[free]
        c = self.cam[r]
        Xc = np.einsum("nij,nj->ni", self.cams.R[c], X[h]) + self.cams.t[c]
        with np.errstate(invalid="ignore", divide="ignore"):
            e = Xc[:, :2] / Xc[:, 2:3] - self.nrm[r]
        d2 = (e**2).sum(axis=1) * self.f2[c, 0, 0]
        good = (d2 <= tol_px**2) & (Xc[:, 2] > 0)
        h, r, c, d2 = h[good], r[good], c[good], d2[good]
        order = np.lexsort((d2, c, h))  # nearest first within each (seed, camera)
        h, r, c = h[order], r[order], c[order]
        first = np.r_[True, (h[1:] != h[:-1]) | (c[1:] != c[:-1])][:len(h)]
        S = np.full((n, len(self.cams.names)), -1)
        S[h[first], c[first]] = r[first]
        S[np.arange(n), self.cam[p]] = p
        S[np.arange(n), self.cam[q]] = q
        return S

    def solve(self, S: np.ndarray, tol_px: float):
        """Solve candidates from their views, drop views off by more than ``tol_px``, score them.

        ``S`` : (n, n_cams) observation per camera (-1 none). Returns the
        cleaned ``S``, the points (n, 3), their RMS (n,) px and views (n,).
        """
        for _ in range(2):
            nrm = np.where((S >= 0).T[..., None], self.nrm[np.maximum(S, 0)].transpose(1, 0, 2), np.nan)
            X, ok = linear_points(self.cams, nrm)
            Xc = _to_cameras(self.cams, np.where(np.isnan(X), 0.0, X))
            with np.errstate(invalid="ignore", divide="ignore"):
                xn = Xc[..., :2] / Xc[..., 2:3]
            e2 = ((xn - nrm) ** 2).sum(axis=2) * self.f2[:, :, 0]  # (n_cams, n)
            good = (e2 <= tol_px**2) & (Xc[..., 2] > 0) & ok[None]
            S = np.where(good.T, S, -1)
        nv = (S >= 0).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(np.where(good, e2, 0.0).sum(axis=0) / nv)
        return S, X, rms, nv


def _unique_rows(S: np.ndarray) -> np.ndarray:
    """Index of the first of each distinct row of an int array (n, k), in sorted row order."""
    if len(S) < 2:
        return np.arange(len(S))
    order = np.lexsort(S.T[::-1])
    Ss = S[order]
    new = np.r_[True, (Ss[1:] != Ss[:-1]).any(axis=1)]
    return order[new]


def _seed_camera_pairs(cams: RigArrays) -> np.ndarray:
    """The camera pairs that seed the first search: each camera's partner nearest 90 degrees.

    Returns (n_cams, n_cams) bool, symmetric. The second search seeds from
    every pair, among the blobs the first one left.
    """
    axis = cams.R[:, 2, :]  # optical axes, world frame
    cos = np.abs(axis @ axis.T)
    np.fill_diagonal(cos, np.inf)
    best = np.argmin(cos, axis=1)
    pair = np.zeros(cos.shape, dtype=bool)
    pair[np.arange(len(best)), best] = True
    return pair | pair.T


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
                opts: ReconstructOptions, seed_pairs: np.ndarray | None = None) -> np.ndarray:
    """Which observations of one frame are the same marker.

    Parameters
    ----------
    cams : RigArrays
    cam : (M,) int
        Camera index of each observation, sorted ascending.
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
    fr = _Frame(cams, cam, nrm, blob)
    d = _rays(cams, cam, nrm)
    E = _epipolar(cams, cam, d, fr.starts)  # upper triangle by camera; inf below
    near = E <= _NEAR * opts.tol_px
    p, q = np.nonzero(E <= opts.tol_px)
    X, ok = _seed_points(cams.centers, cam, d, p, q, np.sin(np.radians(opts.min_angle_deg)) ** 2)
    near |= near.T
    found: list = []
    used_blob = np.zeros(int(blob.max()) + 1, dtype=bool)
    first = ok & (_seed_camera_pairs(cams) if seed_pairs is None else seed_pairs)[cam[p], cam[q]]
    if first.any():
        _search(fr, p[first], q[first], X[first], near, used_blob, opts, found)
    rest = ok & ~first & ~used_blob[blob[p]] & ~used_blob[blob[q]]
    if rest.any():
        _search(fr, p[rest], q[rest], X[rest], near, used_blob, opts, found)
    if opts.min_views == 2:
        pairs = _lone_pairs(p, q, ok & (E[p, q] <= opts.pair_tol_px), blob, used_blob)
        if len(pairs):
            S2 = np.full((len(pairs), n_cams), -1)
            S2[np.arange(len(pairs)), cam[pairs[:, 0]]] = pairs[:, 0]
            S2[np.arange(len(pairs)), cam[pairs[:, 1]]] = pairs[:, 1]
            found.append(S2)
    return np.concatenate(found).astype(np.int64) if found else empty


def _winners(S: np.ndarray, blob: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Candidates that are the best-scoring candidate of every blob they use, (n,) bool."""
    hh, cc = np.nonzero(S >= 0)
    bb = blob[S[hh, cc]]
    order = np.lexsort((hh, -score[hh], bb))  # by blob, then best score, then lowest index
    bs, hs = bb[order], hh[order]
    first = np.r_[True, bs[1:] != bs[:-1]]
    best = np.full(int(blob.max()) + 1, -1)
    best[bs[first]] = hs[first]
    mine = np.bincount(hh[best[bb] == hh], minlength=len(S))
    return mine == (S >= 0).sum(axis=1)


def _lone_pairs(p, q, ok, blob, used_blob) -> np.ndarray:
    """Epipolar pairs of unused blobs that have no other unused partner: (n, 2) observations."""
    free = ok & ~used_blob[blob[p]] & ~used_blob[blob[q]]
    p, q = p[free], q[free]
    if not len(p):
        return np.zeros((0, 2), dtype=np.int64)
    bp, bq = blob[p], blob[q]
    # Distinct partner blobs of each blob (the two centres of one blob count once).
    pairs = np.unique(np.column_stack([np.minimum(bp, bq), np.maximum(bp, bq)]), axis=0)
    deg = np.bincount(pairs.ravel(), minlength=len(used_blob))
    lone = (deg[bp] == 1) & (deg[bq] == 1)
    p, q = p[lone], q[lone]
    # A lone blob pair may still come as up to 4 observation pairs (two centres each): keep one.
    _, first = np.unique(np.minimum(blob[p], blob[q]), return_index=True)
    return np.column_stack([p[first], q[first]])


# ---------------------------------------------------------------------- whole table
def _check_detections(rig: Rig, detections: pd.DataFrame) -> pd.DataFrame:
    if not isinstance(detections, pd.DataFrame):
        raise TriangulationInputError(
            f"detections must be a pandas DataFrame, got {type(detections).__name__}")
    missing = [c for c in _REQUIRED if c not in detections.columns]
    if missing:
        raise TriangulationInputError(f"detections lack column(s) {missing} (need {list(_REQUIRED)})")
    cam = pd.Index(rig.names).get_indexer(detections["camera"])
    if (cam < 0).any():
        unknown = sorted(set(map(str, detections["camera"][cam < 0])))
        raise TriangulationInputError(
            f"detections name camera(s) {unknown} that the rig does not have (rig: {rig.names})")
    try:
        frame = detections["frame"].to_numpy(np.int64)
    except (TypeError, ValueError):
        raise TriangulationInputError("detections' frame column must be integers") from None
    if len(frame) and not np.array_equal(frame, detections["frame"].to_numpy()):
        raise TriangulationInputError("detections' frame column must be integers")
    for c in ("x", "y", "x_alt", "y_alt"):
        if c in detections.columns and np.isinf(detections[c].to_numpy(np.float64)).any():
            raise TriangulationInputError(f"detections' column {c!r} has infinite values")
    return cam


def _empty_table(rig: Rig) -> pd.DataFrame:
    cols = {"frame": np.zeros(0, np.int64), "point": np.zeros(0, np.int64),
            "x": np.zeros(0), "y": np.zeros(0), "z": np.zeros(0),
            "n_cams": np.zeros(0, np.int64), "rms_px": np.zeros(0)}
    for name in rig.names:
        cols[f"blob_{name}"] = np.zeros(0, np.int64)
    for name in rig.names:
        cols[f"alt_{name}"] = np.zeros(0, bool)
    return pd.DataFrame(cols)


def reconstruct(rig: Rig, detections: pd.DataFrame, options: ReconstructOptions | None = None,
                **overrides) -> pd.DataFrame:
    """Reconstruct 3D points from unlabelled detections of one or many frames.

    Parameters
    ----------
    rig : Rig
    detections : DataFrame
        One row per blob: ``frame`` (int), ``camera`` (a rig camera's name),
        ``x``, ``y`` (distorted px), and optionally ``occluded`` (bool) with
        ``x_alt``, ``y_alt`` (the second centre of a blob judged occluded, NaN
        otherwise) and ``sigma_px`` (the centre's standard deviation, px, which
        weights the views): the table of :func:`detect.detect_markers`. Rows
        with NaN ``x`` or ``y`` are not used.
    options : ReconstructOptions, optional
    **overrides
        Fields of :class:`ReconstructOptions` (``tol_px=1.5``, ``marker_radius_m=0.007``...).

    Returns
    -------
    DataFrame
        One row per point: ``frame``, ``point`` (0.. within a frame), ``x``,
        ``y``, ``z`` (m), ``n_cams``, ``rms_px``; then ``blob_<camera>`` (int:
        the row position in ``detections`` of the blob the point used in that
        camera, -1 none) and ``alt_<camera>`` (bool: its alternative centre was
        chosen), in rig order. Sorted by frame. A frame without points has no
        rows; ``attrs["frames"]`` lists every frame of the input, and
        ``attrs["unused_blobs"]`` counts the blobs no point used.

    Raises
    ------
    TriangulationInputError
        For a table without the needed columns, a camera name the rig does not
        have, non-integer frames, infinite coordinates, or bad options.

    Examples
    --------
    >>> from datasets.rigs import default_studio
    >>> rig = default_studio()
    >>> X = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.4], [-0.4, 0.1, 0.6]])
    >>> px = rig.project(X)
    >>> det = pd.DataFrame({"frame": 0, "camera": np.repeat(rig.names, 3),
    ...                     "x": px[..., 0].ravel(), "y": px[..., 1].ravel()})
    >>> pts = reconstruct(rig, det.sample(frac=1.0, random_state=1))
    >>> len(pts), pts["n_cams"].tolist()
    (3, [8, 8, 8])
    """
    opts = options if options is not None else ReconstructOptions()
    if overrides:
        names = {f.name for f in fields(ReconstructOptions)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise TriangulationInputError(f"unknown option(s) {bad}; options are {sorted(names)}")
        opts = replace(opts, **overrides)
    cam = _check_detections(rig, detections)
    cams = rig_arrays(rig)
    frames_all = np.unique(detections["frame"].to_numpy(np.int64))
    det = detections
    x = det["x"].to_numpy(np.float64)
    y = det["y"].to_numpy(np.float64)
    has_alt = "x_alt" in det.columns and "y_alt" in det.columns
    xa = det["x_alt"].to_numpy(np.float64) if has_alt else np.full(len(det), np.nan)
    ya = det["y_alt"].to_numpy(np.float64) if has_alt else np.full(len(det), np.nan)
    if "occluded" in det.columns:
        occ = det["occluded"].to_numpy().astype(bool)
        xa = np.where(occ, xa, np.nan)
        ya = np.where(occ, ya, np.nan)
    frame = det["frame"].to_numpy(np.int64)
    row = np.arange(len(det))
    ok = np.isfinite(x) & np.isfinite(y)
    alt = ok & np.isfinite(xa) & np.isfinite(ya)
    # Observations: every usable blob's centre, then the alternative centres.
    o_row = np.concatenate([row[ok], row[alt]])
    o_xy = np.concatenate([np.column_stack([x, y])[ok], np.column_stack([xa, ya])[alt]])
    o_cam, o_frame = cam[o_row], frame[o_row]
    o_nrm = _undistort_rows(cams, o_cam, o_xy)
    n_ok = int(ok.sum())
    n1 = np.full((len(det), 2), np.nan)  # normalised coordinates of each row's two centres
    n2 = np.full((len(det), 2), np.nan)
    n1[row[ok]] = o_nrm[:n_ok]
    n2[row[alt]] = o_nrm[n_ok:]
    fine = np.isfinite(o_nrm).all(axis=1)
    o_row, o_cam, o_frame, o_nrm = o_row[fine], o_cam[fine], o_frame[fine], o_nrm[fine]
    order = np.lexsort((o_cam, o_frame))
    o_row, o_cam, o_frame, o_nrm = o_row[order], o_cam[order], o_frame[order], o_nrm[order]
    bounds = np.flatnonzero(np.r_[True, o_frame[1:] != o_frame[:-1], True]) if len(o_row) else [0]
    sets, set_frame = [], []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        local_blob = np.unique(o_row[lo:hi], return_inverse=True)[1]
        S = match_frame(cams, o_cam[lo:hi], o_nrm[lo:hi], local_blob, opts)
        if len(S):
            sets.append(np.where(S >= 0, S + lo, -1))
            set_frame.append(np.full(len(S), o_frame[lo]))
    if not sets:
        out = _empty_table(rig)
        out.attrs.update(frames=frames_all.tolist(), unused_blobs=int(ok.sum()))
        return out
    S = np.concatenate(sets)
    pf = np.concatenate(set_frame)
    blob_rows = np.where(S >= 0, o_row[np.maximum(S, 0)], -1).T  # (n_cams, n_points)
    seen = blob_rows >= 0
    br = np.maximum(blob_rows, 0)
    p1 = np.where(seen[..., None], np.stack([x[br], y[br]], axis=-1), np.nan)
    p2 = np.where(seen[..., None], np.stack([xa[br], ya[br]], axis=-1), np.nan)
    q1 = np.where(seen[..., None], n1[br], np.nan)
    q2 = np.where(seen[..., None], n2[br], np.nan)
    use_alt = choose_hypotheses(cams, p1, p2, normalized=(q1, q2))
    chosen = np.where(use_alt[..., None], p2, p1)
    sigma = np.full(len(det), opts.sigma_px)
    if opts.weight_by_sigma and "sigma_px" in det.columns:
        s_det = det["sigma_px"].to_numpy(np.float64)
        good = np.isfinite(s_det) & (s_det >= 0)
        sigma[good] = np.hypot(s_det[good], opts.sigma_floor_px)
        sigma[sigma <= 0] = opts.sigma_px
    tri = triangulate_full(rig, chosen, refine=opts.refine, robust=True,
                           threshold_px=opts.robust_px, sigma_px=sigma[br], _cams=cams,
                           _normalized=np.where(use_alt[..., None], q2, q1))
    if opts.marker_radius_m is not None:
        from triangulate.eccentricity import correct_eccentricity

        corrected = correct_eccentricity(rig, chosen, tri.points, opts.marker_radius_m, _cams=cams)
        tri = triangulate_full(rig, np.where(tri.used[..., None], corrected, np.nan),
                               refine=opts.refine, sigma_px=sigma[br], _cams=cams)
    keep = tri.ok & (tri.n_views >= opts.min_views)
    used = tri.used & keep[None]
    blob_rows = np.where(used, blob_rows, -1)
    use_alt &= used
    pf, X = pf[keep], tri.points[keep]
    point = np.arange(len(pf)) - np.searchsorted(pf, pf)
    cols = {"frame": pf, "point": point.astype(np.int64), "x": X[:, 0], "y": X[:, 1], "z": X[:, 2],
            "n_cams": tri.n_views[keep].astype(np.int64), "rms_px": tri.rms_px[keep]}
    for i, name in enumerate(rig.names):
        cols[f"blob_{name}"] = blob_rows[i, keep].astype(np.int64)
    for i, name in enumerate(rig.names):
        cols[f"alt_{name}"] = use_alt[i, keep]
    out = _table(cols)
    out.attrs.update(frames=frames_all.tolist(),
                     unused_blobs=int(ok.sum() - (blob_rows[:, keep] >= 0).sum()))
    log.info("reconstruct: %d points in %d frames, %d of %d blobs unused", len(out), len(frames_all),
             out.attrs["unused_blobs"], int(ok.sum()))
    return out


def _table(cols: dict) -> pd.DataFrame:
    """A DataFrame from typed 1-D arrays without pandas' per-column checks (as detect's table)."""
    try:
        return pd.DataFrame._from_arrays(list(cols.values()), columns=pd.Index(list(cols)),
                                         index=pd.RangeIndex(len(cols["frame"])),
                                         verify_integrity=False)
    except (AttributeError, TypeError):  # a pandas without it
        return pd.DataFrame(cols, copy=False)


def _undistort_rows(cams: RigArrays, cam: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Distorted pixels of mixed cameras to normalised coordinates: (M,), (M, 2) -> (M, 2)."""
    K = cams.K[cam]
    xd = (xy[:, 0] - K[:, 0, 2]) / K[:, 0, 0]
    yd = (xy[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    return undistort_normalized_fast(np.stack([xd, yd], axis=-1), cams.dist[:, cam, 0])
