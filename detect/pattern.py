"""Finding a bar or wand of collinear markers among the blobs of one image.

A bar carries ``M >= 3`` markers at known offsets along a straight line. In an
image its markers are collinear blobs whose spacing is a perspective image of
the offsets. The search:

1. every pair of blobs is tried as the bar's two ends; the blobs within
   ``line_tol`` of the segment between them, strictly inside it, are its
   interior candidates (vectorised over all pairs at once);
2. each set of ``M - 2`` interior blobs gives a candidate, ordered along the
   line, in both directions;
3. a candidate must match the offsets: for four or more markers the
   cross-ratio of the first four (a projective invariant, equal in the world
   and in any image) within ``cr_tol``, and for every bar the affine spacing
   (the interior blobs' fractions of the length) within ``spacing_tol`` of
   the offsets' (perspective changes it only a little when the bar is far
   from the camera compared with its length, and that is what tells a
   3-marker wand's ends apart, since three points have no invariant);
4. the candidates are scored (cross-ratio, spacing and line errors against
   the spreads of a real bar); the best is the bar unless a second one
   scores nearly as well, which makes the image ambiguous.

The cross-ratio of four points in bar order A, B, C, D is, as in the study,
``CR = d_AC d_BD / (d_AD d_BC)``: 4/3 for equal spacing. It is unchanged by
reversing the order, so the direction of a bar whose offsets are symmetric
(the 4-marker bar at 0, 1/3, 2/3, 1) cannot be read from one image:
:attr:`BarMatch.symmetric` says so, and such a bar is put in a canonical
direction (its first marker has the smaller x, then the smaller y). Whoever
uses several views (the wand calibration) resolves the direction there.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass

import numpy as np
import pandas as pd

from detect.errors import DetectionInputError

__all__ = ["AMBIGUITY_MARGIN", "SCORE_SCALES", "BarMatch", "BarMatches", "WandObservations",
           "bar_candidates", "cross_ratio", "find_bar", "find_bar_batch", "find_bar_in_detections",
           "order_collinear"]


SCORE_SCALES = {"cross_ratio": 0.01, "spacing": 0.1, "line_px": 0.3}
"""Spreads of a real bar's image (noise, perspective, tape) that the candidates' score counts in."""

AMBIGUITY_MARGIN = 9.0
"""A second candidate whose score is within this of the best's makes the image ambiguous."""


def cross_ratio(points: np.ndarray) -> np.ndarray:
    """Cross-ratio of four collinear points in bar order, vectorised.

    Parameters
    ----------
    points : (..., 4, D) float
        Points in the order they lie along the bar, D = 2 (px) or 3 (m).

    Returns
    -------
    (...) float
        ``d13 d24 / (d14 d23)`` (points numbered 1-4): 4/3 for equally spaced
        points, NaN where a distance is zero or a point is NaN.

    Raises
    ------
    ValueError
        When the last two axes are not (4, D).
    """
    p = np.asarray(points, dtype=float)
    if p.ndim < 2 or p.shape[-2] != 4:
        raise ValueError(f"cross_ratio needs points of shape (..., 4, D), got {p.shape}")

    def d(i: int, j: int) -> np.ndarray:
        return np.linalg.norm(p[..., i, :] - p[..., j, :], axis=-1)

    with np.errstate(divide="ignore", invalid="ignore"):
        cr = d(0, 2) * d(1, 3) / (d(0, 3) * d(1, 2))
    return np.where(np.isfinite(cr), cr, np.nan)


def order_collinear(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order near-collinear points along their line, vectorised.

    Parameters
    ----------
    points : (..., n, D) float
        Points (px or m), NaN-free.

    Returns
    -------
    ordered : (..., n, D) float
        The points sorted along the principal direction of each set, which is
        oriented so that its first non-zero component is positive (in an
        image: left to right, or top to bottom for a vertical bar).
    order : (..., n) int
        Indices into ``points`` giving ``ordered``.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim < 2:
        raise ValueError(f"order_collinear needs points of shape (..., n, D), got {p.shape}")
    centred = p - p.mean(axis=-2, keepdims=True)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    direction = vt[..., 0, :]                                   # (..., D)
    lead = np.take_along_axis(direction, np.argmax(np.abs(direction) > 1e-9, axis=-1)[..., None], -1)
    direction = direction * np.where(lead < 0, -1.0, 1.0)
    s = np.einsum("...nd,...d->...n", centred, direction)
    order = np.argsort(s, axis=-1, kind="stable")
    return np.take_along_axis(p, order[..., None], axis=-2), order


def _normalised_offsets(offsets) -> np.ndarray:
    o = np.asarray(offsets, dtype=float)
    if o.ndim != 1 or o.size < 3 or not np.all(np.isfinite(o)):
        raise DetectionInputError(f"bar offsets must be 3 or more finite numbers, got {offsets!r}")
    if np.any(np.diff(o) <= 0):
        raise DetectionInputError(f"bar offsets must increase strictly along the bar, got {offsets!r}")
    return (o - o[0]) / (o[-1] - o[0])


@dataclass(frozen=True)
class BarMatch:
    """The bar found in one image.

    Attributes
    ----------
    indices : (M,) int
        Rows of the blobs given to :func:`find_bar`, in the order of the offsets.
    cross_ratio : float
        Image cross-ratio of the first four markers (NaN for a 3-marker wand).
    line_rms_px : float
        RMS distance of the markers from their fitted line (px).
    spacing_error : float
        Largest difference between a marker's fraction of the bar's image
        length and its fraction of the offsets.
    ambiguous : bool
        Other candidates fitted as well as this one (the bar cannot be told
        from them); callers should drop the image.
    symmetric : bool
        The offsets are symmetric, so the direction along the bar is not
        determined by the image (canonical direction given).
    n_candidates : int
        Candidates that passed the tests.
    score : float
        How far the candidate is from a perfect bar: the sum of squares of
        its cross-ratio error, spacing error and line RMS, each divided by
        the spread expected of a real bar (:data:`SCORE_SCALES`).
    """

    indices: np.ndarray
    cross_ratio: float
    line_rms_px: float
    spacing_error: float
    ambiguous: bool
    symmetric: bool
    n_candidates: int
    score: float = 0.0


def _segment_members(xy: np.ndarray, line_tol_px: float, line_tol_rel: float,
                     min_length_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every ordered-by-index pair (i < j): which blobs lie on the open segment i-j.

    Returns the pairs ``(P, 2)`` int, their inside masks ``(P, N)`` bool and the
    fractions along the segment ``(P, N)`` float.
    """
    n = len(xy)
    i, j = np.triu_indices(n, k=1)
    a, b = xy[i], xy[j]
    ab = b - a
    length = np.hypot(ab[:, 0], ab[:, 1])
    keep = length >= min_length_px
    i, j, a, ab, length = i[keep], j[keep], a[keep], ab[keep], length[keep]
    u = ab / length[:, None]
    rel = xy[None, :, :] - a[:, None, :]                              # (P, N, 2)
    t = (rel @ u[:, :, None])[..., 0] / length[:, None]             # fraction along
    dist = np.abs(rel[..., 0] * u[:, None, 1] - rel[..., 1] * u[:, None, 0])
    tol = np.maximum(line_tol_px, line_tol_rel * length)[:, None]
    inside = (t > 0.0) & (t < 1.0) & (dist <= tol)
    rows = np.arange(len(i))
    inside[rows, i] = False                # the ends themselves (t = 0 or 1 up to rounding)
    inside[rows, j] = False
    return np.stack([i, j], axis=1), inside, t


def bar_candidates(xy: np.ndarray, offsets, *, line_tol_px: float = 3.0, line_tol_rel: float = 0.01,
                   cr_tol: float = 0.06, spacing_tol: float = 0.15,
                   min_length_px: float = 10.0, max_interior: int = 6) -> list[BarMatch]:
    """Every set of blobs that fits a bar with the given offsets.

    Parameters
    ----------
    xy : (N, 2) float
        Blob centres of one image (px, x = column); rows with NaN are ignored.
    offsets : (M,) float
        Marker positions along the bar (any unit; m by convention), increasing.
    line_tol_px, line_tol_rel : float
        A blob is on the line between two others when its distance from it is
        at most ``max(line_tol_px, line_tol_rel * length)``.
    cr_tol : float
        Largest ``|CR_image - CR_offsets|`` accepted (four markers or more);
        tape over half of the bar's two centre markers biases it by about
        -0.03 (the study's figure).
    spacing_tol : float
        Largest difference between a marker's fraction of the image length
        and its fraction of the offsets. Perspective makes it non-zero: about
        0.05 for a 0.5 m wand at 2 m pointing 40 degrees away from the camera,
        0.09 when one end is 1.5 times as far as the other.
    min_length_px : float
        Shorter bars are ignored.
    max_interior : int
        Segments with more blobs than this inside are skipped (a crowded
        line is not a bar).

    Returns
    -------
    list of BarMatch
        Best (lowest score) first; each has
        ``ambiguous`` False and ``n_candidates`` 1 (:func:`find_bar` sets them).
    """
    frac = _normalised_offsets(offsets)
    m = frac.size
    symmetric = bool(np.allclose(frac, 1.0 - frac[::-1], atol=1e-9))
    pts = np.asarray(xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise DetectionInputError(f"blob centres must have shape (N, 2), got {pts.shape}")
    rows = np.flatnonzero(np.all(np.isfinite(pts), axis=1))
    pts = pts[rows]
    if len(pts) < m:
        return []
    pairs, inside, t = _segment_members(pts, line_tol_px, line_tol_rel, min_length_px)
    counts = inside.sum(axis=1)
    usable = np.flatnonzero((counts >= m - 2) & (counts <= max_interior))
    cr_truth = cross_ratio(frac[:4, None]) if m >= 4 else np.nan
    sets, fracs = [], []
    for p in usable:                       # few segments pass; each gives C(count, m-2) sets
        members = np.flatnonzero(inside[p])
        for sub in itertools.combinations(members, m - 2):
            sub = np.asarray(sub)
            order = np.argsort(t[p, sub])
            sets.append(np.concatenate([[pairs[p, 0]], sub[order], [pairs[p, 1]]]))
            fracs.append(np.concatenate([[0.0], t[p, sub][order], [1.0]]))
    if not sets:
        return []
    sets, fracs = np.asarray(sets), np.asarray(fracs)                  # (C, M)
    forward = np.abs(fracs - frac).max(axis=1)
    backward = np.abs((1.0 - fracs[:, ::-1]) - frac).max(axis=1)
    flip = backward < forward
    sets = np.where(flip[:, None], sets[:, ::-1], sets)
    spacing_err = np.minimum(forward, backward)
    cand = pts[sets]                                                     # (C, M, 2)
    cr = cross_ratio(cand[:, :4]) if m >= 4 else np.full(len(sets), np.nan)
    ok = spacing_err <= spacing_tol
    if m >= 4:
        ok &= np.abs(cr - cr_truth) <= cr_tol
    if not symmetric:
        # the direction must be clear: the wrong one fits much worse
        ok &= np.maximum(forward, backward) > 2.0 * spacing_err + 1e-12
    centred = cand - cand.mean(axis=1, keepdims=True)
    sv = np.linalg.svd(centred, compute_uv=False)                         # (C, 2)
    line_rms = sv[:, 1] / np.sqrt(m)
    if symmetric:                          # canonical direction: first marker left (then top)
        d = cand[:, -1] - cand[:, 0]
        rev = (d[:, 0] < 0) | ((d[:, 0] == 0) & (d[:, 1] < 0))
        sets = np.where(rev[:, None], sets[:, ::-1], sets)
    score = (spacing_err / SCORE_SCALES["spacing"]) ** 2 + (line_rms / SCORE_SCALES["line_px"]) ** 2
    if m >= 4:
        score += ((cr - cr_truth) / SCORE_SCALES["cross_ratio"]) ** 2
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(score[idx], kind="stable")]
    return [BarMatch(indices=rows[sets[k]], cross_ratio=float(cr[k]), line_rms_px=float(line_rms[k]),
                     spacing_error=float(spacing_err[k]), ambiguous=False, symmetric=symmetric,
                     n_candidates=1, score=float(score[k])) for k in idx]


def find_bar(xy: np.ndarray, offsets, **options) -> BarMatch | None:
    """Find the bar (or wand) in one image's blobs.

    Parameters
    ----------
    xy : (N, 2) float
        Blob centres (px); NaN rows are ignored.
    offsets : (M,) float
        Marker offsets along the bar, increasing (e.g. ``(0, 1/3, 2/3, 1)``
        for the study's bar, ``(0, 0.15, 0.5)`` m for the 3-marker wand).
    **options
        Tolerances of :func:`bar_candidates`.

    Returns
    -------
    BarMatch or None
        None when no set of blobs fits. The best candidate otherwise; when a
        second one scores within :data:`AMBIGUITY_MARGIN` of it (two bars in
        view, a spurious blob on the line) it comes with ``ambiguous=True``:
        callers drop such images.
    """
    cands = bar_candidates(xy, offsets, **options)
    if not cands:
        return None
    best = cands[0]
    ambiguous = len(cands) > 1 and cands[1].score - best.score < AMBIGUITY_MARGIN
    return BarMatch(indices=best.indices, cross_ratio=best.cross_ratio, line_rms_px=best.line_rms_px,
                    spacing_error=best.spacing_error, ambiguous=ambiguous,
                    symmetric=best.symmetric, n_candidates=len(cands), score=best.score)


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
