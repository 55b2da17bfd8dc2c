"""Two-view points of a reconstruction: which candidate pairs are kept, in the measured noise.

The search (:func:`triangulate.matching.match_frames`) hands back every
two-view candidate whose blobs its points of three or more views left; they
are solved with those points, then chosen here: within ``pair_tol_sigma``
of the measured noise (at most ``pair_tol_px``, :func:`pair_tolerance`),
the mutually best pairs ranked jointly by their epipolar distance, or only
the pairs without a rival (:func:`rank_pairs`), and none that another blob
on an epipolar line makes ambiguous (:func:`triangulate.ghosts.ambiguous_pairs`).
"""

from __future__ import annotations

import logging

import numpy as np

from triangulate.ghosts import ambiguous_pairs
from triangulate.matching import best_candidates, lone_candidates

__all__ = ["choose_pairs", "explained", "pair_tolerance", "rank_pairs", "unambiguous"]

log = logging.getLogger(__name__)


def choose_pairs(cams, S: np.ndarray, part: dict, pf: np.ndarray, is_cand: np.ndarray, cand: np.ndarray,
                 cand_e: np.ndarray, cand_of: np.ndarray, o_row: np.ndarray, amb_key: tuple, n_det: int,
                 opts) -> np.ndarray:
    """The solved columns kept: every search point, and the two-view candidates chosen.

    Parameters
    ----------
    cams : RigArrays
    S : (N, n_cams) int64
        The solved rows: each one's observation in each camera, -1 none.
    part : dict
        The solved rows (``correspond._solve_rows``): the search's points and the candidates.
    pf : (N,) int64
        Each solved row's frame.
    is_cand : (N,) bool
        Which rows are candidates.
    cand : (K, 2) int64
        The candidates' two observations (the search's candidate order).
    cand_e : (K,) float64
        Their epipolar distance, px.
    cand_of : (N,) int64
        Each row's candidate number (meaningful where ``is_cand``).
    o_row : (M,) int64
        Detection row of each observation.
    amb_key : tuple
        ``(frame, cam, row, nrm)`` of the observations (:func:`ambiguous_pairs`).
    n_det : int
        Rows of the detections table.
    opts : ReconstructOptions

    Returns
    -------
    (n_kept,) int64
        Columns of ``part``: each frame's search points, then its pairs by their lower blob.
    """
    pair_tol, pair_sigma = pair_tolerance(part, opts, ~is_cand)
    ci = np.flatnonzero(is_cand)  # the candidates' columns, in candidate order
    cand_sorted = cand[cand_of[ci]]
    cand_es = cand_e[cand_of[ci]]
    if rank_pairs(opts, pair_tol, pair_sigma):
        pick = best_candidates(cand_sorted, cand_es, o_row, pair_tol)
    else:
        pick = lone_candidates(cand_sorted, cand_es, o_row, pair_tol)
    low = np.minimum(o_row[cand_sorted[pick, 0]], o_row[cand_sorted[pick, 1]])
    pick = pick[np.lexsort((low, pf[ci[pick]]))]  # as the search orders them: by the lower blob
    cols = np.sort(ci[pick])
    if opts.unambiguous_pairs and len(cols):
        srt = np.sort(S[cols], axis=1)[:, -2:]
        tri0 = part["tri"]
        verified = ~is_cand & tri0.ok & (tri0.n_views >= 3)
        rows_x = np.concatenate([part["blob_rows"][tri0.used & verified[None, :]],
                                 part["blob_rows"][:, cols].ravel()])
        cols = cols[~ambiguous_pairs(cams, *amb_key, srt[:, 0], srt[:, 1], pair_tol,
                                     explained(o_row, n_det, rows_x))]
    keep_cols = np.flatnonzero(~is_cand)
    if len(cols):
        # each frame's search points, then its pairs by their lower blob
        keep_cols = np.concatenate([keep_cols, ci[pick][np.isin(ci[pick], cols)]])
        keep_cols = keep_cols[np.argsort(pf[keep_cols], kind="stable")]
    log.debug("reconstruct: two-view pairs within %.3g px: %d of %d candidates", pair_tol, len(cols), len(ci))
    return keep_cols


def explained(o_row, n_det, rows) -> np.ndarray:
    """Which observations are of the detection rows ``rows`` (any shape, -1 ignored): (M,) bool."""
    taken = np.zeros(n_det + 1, dtype=bool)
    rows = np.asarray(rows).ravel()
    taken[rows[rows >= 0]] = True
    return taken[o_row]


def rank_pairs(opts, tol_px: float, sigma_px: float | None) -> bool:
    """Whether the two-view candidates are ranked jointly (:func:`best_candidates`) or lone ones kept.

    ``auto``: ranked where the tolerance is at least one sigma of a pair's
    epipolar distance (``sigma_px``; None: not measured). In a narrower band
    a true pair's distance is about as likely anywhere in it as a chance
    pair's: the ranking would pick at random (measured on hand clusters at
    0.5 px of noise, the band capped at 0.5 px: ghosts 0.38-0.58 % lone,
    0.53-0.67 % ranked).
    """
    if opts.rank_pairs != "auto":
        return opts.rank_pairs == "on"
    return sigma_px is None or tol_px >= sigma_px


def unambiguous(cams, S, pf, key, tol_px, n_det):
    """The rows of S (and their frames) but the two-view ones another candidate makes ambiguous.

    A blob of a point of three or more views, or of another two-view point,
    does not compete (:func:`ambiguous_pairs`' ``explained``).
    """
    nv = (S >= 0).sum(axis=1)
    two = np.flatnonzero(nv == 2)
    if not len(two):
        return S, pf
    srt = np.sort(S[two], axis=1)[:, -2:]  # the two views, -1s first
    o_row = key[2]
    amb = ambiguous_pairs(cams, *key, srt[:, 0], srt[:, 1], tol_px,
                          explained(o_row, n_det, np.append(o_row, -1)[S]))
    if not amb.any():
        return S, pf
    keep = np.ones(len(S), dtype=bool)
    keep[two[amb]] = False
    return S[keep], pf[keep]




def pair_tolerance(part: dict, opts, search: np.ndarray) -> float:
    """The two-view pairs' epipolar tolerance: ``pair_tol_sigma`` sigmas of a pair's epipolar distance.

    The sigma is the median of the views' measured sigma over the search's
    points (``search`` (n,) bool) of 3+ views (sqrt 2 of it for the distance
    of one view from the other's line); ``pair_tol_px`` when nothing was
    measured, and at most that: a wider band than 0.5 px makes the pairs of
    markers 5-10 px apart in the images ambiguous (measured on hand
    clusters: the recall falls at 0.2 and 0.5 px of noise), a narrower one at
    low noise keeps fewer chance candidates (98.3 % -> 99.0 % of the
    clusters' markers at 0.05 px). Also returns that sigma of a pair's
    distance, px (None where nothing was measured).
    """
    tri, est = part["tri"], part["noise"]
    use = tri.used & (search & tri.ok & (tri.n_views >= 3))[None, :]
    if (est.source in ("fixed", "fallback") and opts.sigma_px <= 0) or not use.any():
        return float(opts.pair_tol_px), None
    sigma = np.sqrt(2.0) * float(np.median(part["sigma"][use]))
    return float(min(max(opts.pair_tol_sigma * sigma, 0.02), opts.pair_tol_px, opts.tol_px)), sigma
