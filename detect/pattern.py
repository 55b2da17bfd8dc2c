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

The same search over thousands of images at once, and over a whole
detections table, is :mod:`detect.pattern_batch`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from detect.errors import DetectionInputError

__all__ = ["AMBIGUITY_MARGIN", "SCORE_SCALES", "BarMatch", "bar_candidates", "cross_ratio", "find_bar",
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
        raise DetectionInputError(f"cross_ratio needs points of shape (..., 4, D), got {p.shape}")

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
        raise DetectionInputError(f"order_collinear needs points of shape (..., n, D), got {p.shape}")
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
