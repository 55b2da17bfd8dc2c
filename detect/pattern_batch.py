"""The bar or wand found in many images at once: arrays of images, and a whole detections table.

:func:`find_bar_batch` runs the search of :mod:`detect.pattern` (every pair
of blobs as the bar's ends, the interior blobs near the segment, the
cross-ratio and spacing tests, the score and the ambiguity margin) over a
stack of images with the same number of blobs, vectorised over images and
candidates: a take's thousands of wand images in a fraction of a second.
:func:`find_bar_in_detections` groups a detections table by image and
returns the wand's markers of every camera and frame
(:class:`WandObservations`), which the wand calibration reads.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass

import numpy as np
import pandas as pd

from detect.errors import DetectionInputError
from detect.pattern import (
    AMBIGUITY_MARGIN,
    SCORE_SCALES,
    BarMatch,
    _normalised_offsets,
    cross_ratio,
    find_bar,
)

__all__ = ["BarMatches", "WandObservations", "find_bar_batch", "find_bar_in_detections"]


_DEFAULTS = {"line_tol_px": 3.0, "line_tol_rel": 0.01, "cr_tol": 0.06, "spacing_tol": 0.15,
             "min_length_px": 10.0, "max_interior": 6}


@dataclass(frozen=True, eq=False)
class BarMatches:
    """The bar found in each of many images (:func:`find_bar_batch`), as arrays.

    Attributes
    ----------
    indices : (B, M) int
        Rows of each image's blobs in the order of the offsets, as
        :attr:`BarMatch.indices`; -1 where no bar was found.
    found : (B,) bool
        A bar was found (possibly ambiguous).
    ambiguous : (B,) bool
    n_candidates : (B,) int
        0 where none was found.
    cross_ratio, line_rms_px, spacing_error, score : (B,) float
        As in :class:`BarMatch`; NaN where none was found.
    symmetric : bool
        The offsets are symmetric (one canonical direction given).
    """

    indices: np.ndarray
    found: np.ndarray
    ambiguous: np.ndarray
    n_candidates: np.ndarray
    cross_ratio: np.ndarray
    line_rms_px: np.ndarray
    spacing_error: np.ndarray
    score: np.ndarray
    symmetric: bool

    def __len__(self) -> int:
        return len(self.found)

    def match(self, k: int) -> BarMatch | None:
        """Image ``k``'s result as :func:`find_bar` gives it."""
        if not self.found[k]:
            return None
        return BarMatch(indices=self.indices[k].copy(), cross_ratio=float(self.cross_ratio[k]),
                        line_rms_px=float(self.line_rms_px[k]),
                        spacing_error=float(self.spacing_error[k]), ambiguous=bool(self.ambiguous[k]),
                        symmetric=self.symmetric, n_candidates=int(self.n_candidates[k]),
                        score=float(self.score[k]))


MAX_BATCH_CANDIDATES = 1000
"""Images whose blob count gives more (end pair, interior set) combinations than this go one by one."""


def _combinations(n: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (end pair, interior set) of ``m`` markers among ``n`` blobs, in :func:`bar_candidates`' order.

    Returns the pair number ``(K,)`` (in ``np.triu_indices(n, 1)`` order) and
    the interior blobs ``(K, m - 2)`` (each set in increasing index order, the
    sets of one pair in :func:`itertools.combinations` order), and the pairs
    ``(P, 2)``.
    """
    i, j = np.triu_indices(n, k=1)
    pk, qk = [], []
    for p, (a, b) in enumerate(zip(i, j)):
        others = [k for k in range(n) if k != a and k != b]
        for q in itertools.combinations(others, m - 2):
            pk.append(p)
            qk.append(q)
    return (np.asarray(pk, dtype=np.intp), np.asarray(qk, dtype=np.intp).reshape(len(pk), m - 2),
            np.stack([i, j], axis=1))


def find_bar_batch(xy: np.ndarray, offsets, **options) -> BarMatches:
    """:func:`find_bar` for many images with the same number of blobs, computed together.

    :func:`find_bar`'s search, vectorised across images: every end pair and
    every set of interior blobs is a fixed combination for a given blob
    count, so the line, spacing and cross-ratio tests and the scores of all
    the images' candidates are array operations. Images with a NaN blob, or
    with so many blobs that the combinations exceed
    :data:`MAX_BATCH_CANDIDATES`, go to :func:`find_bar` one by one. The
    result equals :func:`find_bar`'s, image by image.

    Parameters
    ----------
    xy : (B, N, 2) float
        Blob centres of B images, N each, px (x = column).
    offsets : (M,) float
        Marker offsets along the bar, increasing.
    **options
        Tolerances of :func:`bar_candidates`.

    Returns
    -------
    BarMatches

    Raises
    ------
    DetectionInputError
        For bad offsets, an unknown option, or ``xy`` not of shape (B, N, 2).
    """
    frac = _normalised_offsets(offsets)
    m = frac.size
    bad = set(options) - set(_DEFAULTS)
    if bad:
        raise DetectionInputError(f"unknown bar options {sorted(bad)}; choose from {sorted(_DEFAULTS)}")
    o = {**_DEFAULTS, **options}
    pts = np.asarray(xy, dtype=float)
    if pts.ndim != 3 or pts.shape[2] != 2:
        raise DetectionInputError(f"find_bar_batch needs blob centres of shape (B, N, 2), got {pts.shape}")
    n_img, n = pts.shape[:2]
    symmetric = bool(np.allclose(frac, 1.0 - frac[::-1], atol=1e-9))
    out = BarMatches(indices=np.full((n_img, m), -1, dtype=np.intp), found=np.zeros(n_img, bool),
                     ambiguous=np.zeros(n_img, bool), n_candidates=np.zeros(n_img, np.intp),
                     cross_ratio=np.full(n_img, np.nan), line_rms_px=np.full(n_img, np.nan),
                     spacing_error=np.full(n_img, np.nan), score=np.full(n_img, np.nan),
                     symmetric=symmetric)
    if n < m or n_img == 0:
        return out
    finite = np.all(np.isfinite(pts), axis=(1, 2))
    n_comb = math.comb(n, 2) * math.comb(n - 2, m - 2)
    fast = np.flatnonzero(finite) if n_comb <= MAX_BATCH_CANDIDATES else np.zeros(0, np.intp)
    if fast.size:
        _batch_candidates(pts[fast], frac, o, symmetric, out, fast)
    for k in np.setdiff1d(np.arange(n_img), fast):
        r = find_bar(pts[k], offsets, **options)
        if r is None:
            continue
        out.indices[k], out.found[k], out.ambiguous[k] = r.indices, True, r.ambiguous
        out.n_candidates[k], out.cross_ratio[k], out.line_rms_px[k] = (r.n_candidates, r.cross_ratio,
                                                                       r.line_rms_px)
        out.spacing_error[k], out.score[k] = r.spacing_error, r.score
    return out


def _batch_candidates(pts: np.ndarray, frac: np.ndarray, o: dict, symmetric: bool,
                      out: BarMatches, where: np.ndarray) -> None:
    """:func:`bar_candidates` and :func:`find_bar` for (B, N, 2) NaN-free images; results into ``out``."""
    n_img, n = pts.shape[:2]
    m = frac.size
    pk, qk, pairs = _combinations(n, m)
    i, j = pairs[:, 0], pairs[:, 1]
    # _segment_members for every pair of every image
    a = pts[:, i]                                                       # (B, P, 2)
    ab = pts[:, j] - a
    length = np.hypot(ab[..., 0], ab[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = ab / length[..., None]
        rel = pts[:, None, :, :] - a[:, :, None, :]                     # (B, P, N, 2)
        t = (rel @ u[..., None])[..., 0] / length[..., None]
        dist = np.abs(rel[..., 0] * u[..., None, 1] - rel[..., 1] * u[..., None, 0])
    tol = np.maximum(o["line_tol_px"], o["line_tol_rel"] * length)[..., None]
    inside = (t > 0.0) & (t < 1.0) & (dist <= tol)
    rows = np.arange(len(i))
    inside[:, rows, i] = False
    inside[:, rows, j] = False
    counts = inside.sum(axis=2)
    usable = (length >= o["min_length_px"]) & (counts >= m - 2) & (counts <= o["max_interior"])
    valid = usable[:, pk] & np.all(inside[:, pk[:, None], qk], axis=2)  # (B, K)
    b, k = np.nonzero(valid)                                            # image-major, candidate order
    if b.size == 0:
        return
    p = pk[k]
    t_sub = t[b[:, None], p[:, None], qk[k]]                            # (V, m - 2)
    order = np.argsort(t_sub, axis=1)
    sets = np.concatenate([i[p][:, None], np.take_along_axis(qk[k], order, axis=1), j[p][:, None]],
                          axis=1)
    fracs = np.concatenate([np.zeros((len(b), 1)), np.take_along_axis(t_sub, order, axis=1),
                            np.ones((len(b), 1))], axis=1)
    # the tests and scores of bar_candidates, on every candidate of every image
    forward = np.abs(fracs - frac).max(axis=1)
    backward = np.abs((1.0 - fracs[:, ::-1]) - frac).max(axis=1)
    flip = backward < forward
    sets = np.where(flip[:, None], sets[:, ::-1], sets)
    spacing_err = np.minimum(forward, backward)
    cand = pts[b[:, None], sets]                                        # (V, M, 2)
    cr = cross_ratio(cand[:, :4]) if m >= 4 else np.full(len(b), np.nan)
    ok = spacing_err <= o["spacing_tol"]
    if m >= 4:
        cr_truth = cross_ratio(frac[:4, None])
        ok &= np.abs(cr - cr_truth) <= o["cr_tol"]
    if not symmetric:
        ok &= np.maximum(forward, backward) > 2.0 * spacing_err + 1e-12
    centred = cand - cand.mean(axis=1, keepdims=True)
    sv = np.linalg.svd(centred, compute_uv=False)
    line_rms = sv[:, 1] / np.sqrt(m)
    if symmetric:
        d = cand[:, -1] - cand[:, 0]
        rev = (d[:, 0] < 0) | ((d[:, 0] == 0) & (d[:, 1] < 0))
        sets = np.where(rev[:, None], sets[:, ::-1], sets)
    score = (spacing_err / SCORE_SCALES["spacing"]) ** 2 + (line_rms / SCORE_SCALES["line_px"]) ** 2
    if m >= 4:
        score = score + ((cr - cr_truth) / SCORE_SCALES["cross_ratio"]) ** 2
    b, sets, cr, line_rms, spacing_err, score = (v[ok] for v in (b, sets, cr, line_rms, spacing_err,
                                                                   score))
    if b.size == 0:
        return
    # find_bar: per image, the best by score (stable: the first in candidate order) and the runner-up
    srt = np.lexsort((score, b))                                        # by image, then score, stably
    b, sets, cr, line_rms, spacing_err, score = (v[srt] for v in (b, sets, cr, line_rms, spacing_err,
                                                                    score))
    first = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    n_cand = np.diff(np.r_[first, len(b)])
    second = np.minimum(first + 1, len(b) - 1)
    ambiguous = (n_cand > 1) & (score[second] - score[first] < AMBIGUITY_MARGIN)
    img = where[b[first]]
    out.indices[img] = sets[first]
    out.found[img] = True
    out.ambiguous[img] = ambiguous
    out.n_candidates[img] = n_cand
    out.cross_ratio[img] = cr[first]
    out.line_rms_px[img] = line_rms[first]
    out.spacing_error[img] = spacing_err[first]
    out.score[img] = score[first]


@dataclass(frozen=True)
class WandObservations:
    """The wand's markers found in every image of a take.

    Attributes
    ----------
    xy : (n_cams, n_frames, M, 2) float
        Marker centres (px) in offset order; NaN where the wand was not found
        (or the image was ambiguous).
    cameras : tuple of str
        Camera names, in the order of the first axis.
    frames : (n_frames,) int
        Frame numbers, in the order of the second axis.
    counts : pandas.DataFrame
        One row per camera: ``found``, ``ambiguous``, ``none`` (images), and
        ``symmetric`` (bool: the direction along the bar is canonical, not
        known).
    """

    xy: np.ndarray
    cameras: tuple[str, ...]
    frames: np.ndarray
    counts: pd.DataFrame


def find_bar_in_detections(detections: pd.DataFrame, offsets, *, cameras=None, frames=None,
                           **options) -> WandObservations:
    """Find the bar or wand in every image of a detections table.

    Parameters
    ----------
    detections : pandas.DataFrame
        Detections with at least ``frame``, ``camera``, ``x``, ``y`` (px).
    offsets : (M,) float
        Marker offsets along the bar, increasing.
    cameras : sequence of str, optional
        Camera order of the result (default: the table's cameras, sorted with
        numbers compared as numbers). A camera absent from the table gets an
        all-NaN row, counted as ``none``.
    frames : sequence of int, optional
        Frames of the result (default: every frame number from the table's
        smallest to its largest).
    **options
        Tolerances of :func:`bar_candidates`.

    Returns
    -------
    WandObservations

    Notes
    -----
    The images are grouped by their number of blobs and each group is
    searched at once by :func:`find_bar_batch` (the result is
    :func:`find_bar`'s, image by image): 16,000 images of a 2,000-frame
    calibration take in about 0.2 s, against 20 s one by one.

    Raises
    ------
    DetectionInputError
        When a column is missing.
    """
    missing = {"frame", "camera", "x", "y"} - set(detections.columns)
    if missing:
        raise DetectionInputError(f"detections table lacks columns {sorted(missing)}")
    frac = _normalised_offsets(offsets)
    if cameras is None:
        cameras = sorted(pd.unique(detections["camera"]).tolist(), key=_natural_key)
    cameras = tuple(str(c) for c in cameras)
    if frames is None:
        if len(detections):
            frames = np.arange(int(detections["frame"].min()), int(detections["frame"].max()) + 1)
        else:
            frames = np.zeros(0, dtype=int)
    frames = np.asarray(frames, dtype=int)
    m = frac.size
    xy = np.full((len(cameras), len(frames), m, 2), np.nan)
    counts = np.zeros((len(cameras), 3), dtype=int)
    sym = bool(np.allclose(frac, 1.0 - frac[::-1], atol=1e-9))
    seen = np.zeros((len(cameras), len(frames)), dtype=bool)
    # each row's image (camera, frame position), -1 where not asked for
    cam_codes, cam_names = pd.factorize(detections["camera"].astype(str))
    cam_map = np.array([cameras.index(n) if n in cameras else -1 for n in cam_names], dtype=np.intp)
    c_row = cam_map[cam_codes] if len(cam_map) else np.zeros(len(detections), np.intp)
    fr = detections["frame"].to_numpy().astype(np.int64)
    f_row = np.full(len(fr), -1, dtype=np.intp)
    if len(frames):                                                     # a repeated frame: its first place
        uniq, first = np.unique(frames, return_index=True)
        pos = np.clip(np.searchsorted(uniq, fr), 0, len(uniq) - 1)
        f_row = np.where(uniq[pos] == fr, first[pos], -1)
    valid = (c_row >= 0) & (f_row >= 0)
    key = np.where(valid, c_row * max(len(frames), 1) + f_row, -1)
    rows_sorted = np.argsort(key, kind="stable")                        # table order within an image
    rows_sorted = rows_sorted[key[rows_sorted] >= 0]
    k_sorted = key[rows_sorted]
    starts = np.flatnonzero(np.r_[True, k_sorted[1:] != k_sorted[:-1]]) if len(k_sorted) else \
        np.zeros(0, np.intp)
    sizes = np.diff(np.r_[starts, len(k_sorted)])
    img_c = k_sorted[starts] // max(len(frames), 1)
    img_f = k_sorted[starts] % max(len(frames), 1)
    seen[img_c, img_f] = True
    pts_all = detections[["x", "y"]].to_numpy(dtype=float)
    status = np.full(len(starts), 2)                                    # 0 found, 1 ambiguous, 2 none
    for n in np.unique(sizes[sizes >= m]):                              # images of n blobs together
        g = np.flatnonzero(sizes == n)
        rows_b = rows_sorted[starts[g, None] + np.arange(n)]            # (B, n), table order
        res = find_bar_batch(pts_all[rows_b], offsets, **options)
        status[g] = np.where(res.found, np.where(res.ambiguous, 1, 0), 2)
        hit = res.found & ~res.ambiguous
        xy[img_c[g[hit]], img_f[g[hit]]] = pts_all[np.take_along_axis(rows_b[hit], res.indices[hit],
                                                                      axis=1)]
    np.add.at(counts, (img_c, status), 1)
    counts[:, 2] += (~seen).sum(axis=1)
    table = pd.DataFrame(counts, index=pd.Index(cameras, name="camera"),
                         columns=["found", "ambiguous", "none"])
    table["symmetric"] = sym
    return WandObservations(xy=xy, cameras=cameras, frames=frames, counts=table)


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(name))]
