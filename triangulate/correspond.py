"""``reconstruct``: unlabelled blobs of 8 views -> 3D points, which blob is which marker.

The detections table is read once (its columns as arrays), every centre is
undistorted in one call, and the blobs of every frame are matched across the
views by :func:`triangulate.matching.match_frames` (one call of the compiled
kernel for all frames: epipolar seeds verified in the other views, each blob
used once, ghosts suppressed). The points of three or more views and every
two-view candidate are then solved together, for all frames at once: the
occlusion hypotheses of every point are resolved by its other views
(:mod:`triangulate.hypotheses`), the point is triangulated robustly and the
2D noise measured from the residuals (:mod:`triangulate.noise`). The
two-view points are chosen among the candidates within ``pair_tol_sigma`` of
that noise (at most ``pair_tol_px``): the mutually best pairs, ranked
jointly by their epipolar distance (only the lone pairs where that band is
narrower than the noise, ``rank_pairs``). Then optionally the sphere's
perspective eccentricity is corrected (:mod:`triangulate.eccentricity`),
ghosts are dropped (:mod:`triangulate.ghosts`: duplicated rows, ambiguous
two-view points (another blob on an epipolar line that no point of 3+ views
or other pair explains), two-view points hidden in more than
``pair_max_hidden`` cameras or without a point near them in a neighbouring
frame, points outside the capture volume, the floor rule and the box), and
the points and observations tables are built one block per dtype
(:mod:`triangulate.reconstruction`; the observations table on first access).

The pieces: the options (:mod:`triangulate.reconstruct_options`), reading
the detections table (:mod:`triangulate.detection_table`), the two-view
choice (:mod:`triangulate.two_view`), the result
(:mod:`triangulate.reconstruction`); their public names are importable
from here too.
"""

from __future__ import annotations

import logging
from dataclasses import fields, replace

import numpy as np
import pandas as pd

from calib import Rig
from triangulate.detection_table import blob_ids, blob_rows, observed_pixels, read_blobs
from triangulate.ghosts import has_floor, in_view, outside_volume, unsupported_pairs
from triangulate.hypotheses import choose_hypotheses
from triangulate.linear import triangulate_full
from triangulate.matching import match_frame, match_frames
from triangulate.noise import FALLBACK_SIGMA_PX, drop_inconsistent_views, first_pass, inconsistent_pairs
from triangulate.reconstruct_options import DEFAULT_OPTIONS as _DEFAULT_OPTIONS
from triangulate.reconstruct_options import ReconstructOptions
from triangulate.reconstruction import (
    OBSERVATION_COLUMNS,
    POINT_COLUMNS,
    ObservationArrays,
    Reconstruction,
    empty_observations,
    empty_points,
    points_table,
)
from triangulate.two_view import choose_pairs, unambiguous
from triangulate.views import TriangulationInputError, rig_arrays

__all__ = ["OBSERVATION_COLUMNS", "POINT_COLUMNS", "Reconstruction", "ReconstructOptions", "blob_ids",
           "blob_rows", "match_frame", "observed_pixels", "reconstruct"]

log = logging.getLogger(__name__)

def reconstruct(rig: Rig, detections: pd.DataFrame, options: ReconstructOptions | None = None,
                **overrides) -> Reconstruction:
    """Reconstruct 3D points from unlabelled detections of one or many frames.

    Parameters
    ----------
    rig : Rig
    detections : DataFrame
        One row per blob: ``frame`` (int), ``camera`` (a rig camera's name),
        ``x``, ``y`` (distorted px), and optionally ``occluded`` (bool) with
        ``x_alt``, ``y_alt`` (the second centre of a blob judged occluded, NaN
        otherwise) and ``sigma_px`` (the centre's standard deviation, px, which
        weights the views), and ``blob_id`` (unique ids, else the row positions
        are the ids): the table of :func:`detect.detect_markers`. Rows with NaN
        ``x`` or ``y`` are not used; the row order does not matter.
    options : ReconstructOptions, optional
    **overrides
        Fields of :class:`ReconstructOptions` (``tol_px=1.5``, ``marker_radius_m=0.007``...).

    Returns
    -------
    Reconstruction
        ``points``: one row per point, ``frame``, ``point`` (0.. within a
        frame), ``x``, ``y``, ``z`` (m), ``n_cams``, ``rms_px``, sorted by
        frame (a frame without points has no rows); ``observations``: one row
        per view a point used (:data:`OBSERVATION_COLUMNS`: its camera,
        ``blob_id``, the centre used and its residual); ``frames``: every frame
        of the input; ``unused_blobs``: the blobs no point used.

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
    >>> rec = reconstruct(rig, det.sample(frac=1.0, random_state=1))
    >>> len(rec.points), rec.points["n_cams"].tolist(), len(rec.observations)
    (3, [8, 8, 8], 24)
    """
    opts = options if options is not None else _DEFAULT_OPTIONS
    if overrides:
        names = {f.name for f in fields(ReconstructOptions)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise TriangulationInputError(f"unknown option(s) {bad}; options are {sorted(names)}")
        opts = replace(opts, **overrides)
    if opts.min_views > len(rig):
        raise TriangulationInputError(f"min_views is {opts.min_views} but the rig has {len(rig)} cameras")
    if opts.noise_scale is not None and len(opts.noise_scale) != len(rig):
        raise TriangulationInputError(f"noise_scale has {len(opts.noise_scale)} values but the rig has "
                                      f"{len(rig)} cameras")
    cams = rig_arrays(rig)
    b = read_blobs(rig, cams, detections)
    frames_all, n_det, ids = b.frames, b.n_det, b.ids
    o_row, o_cam, o_frame, o_nrm, bounds = b.row, b.cam, b.frame, b.nrm, b.bounds

    def nothing() -> Reconstruction:
        return Reconstruction(empty_points(), empty_observations(), frames_all, b.n_usable)

    # Two-view points in the measured noise: the search's points (of 3+ views, which the noise is
    # measured on) and every two-view candidate are solved together; then the lone pairs within
    # the tolerance the noise gives are chosen among the candidates.
    deferred = opts.min_views == 2 and opts.pair_tol_sigma > 0
    if deferred:
        S, pf, cand, cand_e = match_frames(cams, o_cam, o_nrm, b.local_blob, opts, bounds, min_views=3,
                                           candidates=True)
        n_search = len(S)
        C2 = np.full((len(cand), len(cams.names)), -1, dtype=np.int64)
        rows_c = np.arange(len(cand))
        C2[rows_c, o_cam[cand[:, 0]]] = cand[:, 0]
        C2[rows_c, o_cam[cand[:, 1]]] = cand[:, 1]
        f_cand = np.searchsorted(bounds, cand[:, 0], side="right") - 1
        S, pf = np.concatenate([S, C2]), np.concatenate([pf, f_cand])
        order = np.argsort(pf, kind="stable")
        S, pf = S[order], pf[order]
        is_cand = order >= n_search
    else:
        S, pf = match_frames(cams, o_cam, o_nrm, b.local_blob, opts, bounds)
    pf = o_frame[bounds[pf]]
    amb_key = (o_frame, o_cam, o_row, o_nrm)
    if opts.unambiguous_pairs and not deferred:
        S, pf = unambiguous(cams, S, pf, amb_key, opts.pair_tol_px, n_det)
    if not len(S):
        return nothing()
    views = (o_row, b.px1, b.px2, b.n1, b.n2, _detection_sigma(b.columns, n_det, opts))
    part = _solve_rows(rig, cams, S, views, opts, opts.noise_scale)
    if deferred:
        keep_cols = choose_pairs(cams, S, part, pf, is_cand, cand, cand_e, order - n_search, o_row, amb_key,
                                 n_det, opts)
        if len(keep_cols) != len(pf) or not np.array_equal(keep_cols, np.arange(len(pf))):
            part, pf = _take(part, keep_cols), pf[keep_cols]
        if not len(pf):
            return nothing()
    blob_rows, use_alt, chosen, tri, sig, noise = (part[k] for k in ("blob_rows", "use_alt", "chosen", "tri",
                                                                      "sigma", "noise"))
    observed = chosen
    if opts.marker_radius_m is not None:
        from triangulate.eccentricity import correct_eccentricity

        corrected = correct_eccentricity(rig, chosen, tri.points, opts.marker_radius_m, _cams=cams)
        chosen = np.where(tri.used[..., None], corrected, np.nan)
        tri = triangulate_full(rig, chosen, refine=opts.refine, sigma_px=sig, _cams=cams, _covariance=False)
    if opts.robust_sigma > 0:
        tri = drop_inconsistent_views(rig, cams, tri, chosen, sig, opts.robust_sigma, opts.refine)
    keep = np.flatnonzero(tri.ok & (tri.n_views >= opts.min_views))
    if opts.robust_sigma > 0 and len(keep):
        keep = keep[~inconsistent_pairs(tri, sig, opts.robust_sigma, keep)]
    if opts.volume and len(keep):
        floor = opts.floor == "on" or (opts.floor == "auto" and has_floor(rig.metadata))
        box = None if opts.box_min_m is None else (np.asarray(opts.box_min_m, np.float64),
                                                   np.asarray(opts.box_max_m, np.float64))
        sizes = np.array([c.size for c in rig.cameras], dtype=np.float64)
        out = outside_volume(cams, sizes, np.take(tri.points, keep, axis=0),
                             floor_margin_m=opts.floor_margin_m if floor else None, box=box,
                             n_views=tri.n_views[keep])
        keep = keep[~out]
    if opts.pair_max_hidden < len(rig) - 2 and len(keep):
        two = keep[tri.n_views[keep] == 2]
        if len(two):
            sizes = np.array([c.size for c in rig.cameras], dtype=np.float64)
            hidden = in_view(cams, sizes, np.take(tri.points, two, axis=0)).sum(axis=0) - 2
            keep = np.setdiff1d(keep, two[hidden > opts.pair_max_hidden])
    if opts.pair_support_m > 0 and len(keep):
        keep = keep[~unsupported_pairs(pf[keep], np.take(tri.points, keep, axis=0), tri.n_views[keep],
                                       opts.pair_support_m)]
    used = tri.used[:, keep]
    pf, X = pf[keep], np.take(tri.points, keep, axis=0)
    point = np.arange(len(pf)) - np.searchsorted(pf, pf)
    # The views used, point by point, cameras in rig order: the table is built when first read.
    obs = ObservationArrays(cams.name_strings, pf, point, used, keep, blob_rows, use_alt, observed,
                            tri.residuals_px, ids)
    unused = b.n_usable - int(np.count_nonzero(used))
    out = points_table(pf, point, X, tri.n_views[keep], tri.rms_px[keep])
    log.info("reconstruct: %d points in %d frames, %d of %d blobs unused", len(out), len(frames_all),
             unused, b.n_usable)
    return Reconstruction(out, obs, frames_all, unused, noise)


def _detection_sigma(col, n_det, opts):
    """Each detection row's sigma (floor included), (n_det + 1,) px (last: a pad), or None."""
    if not (opts.weight_by_sigma and "sigma_px" in col):
        return None
    s_det = col["sigma_px"]
    sigma = np.full(n_det + 1, np.nan)
    good = np.flatnonzero(np.isfinite(s_det) & (s_det >= 0))
    sigma[good] = np.hypot(s_det[good], opts.sigma_floor_px)
    sigma[~(sigma > 0)] = np.nan
    return sigma


def _solve_rows(rig, cams, S, views, opts, scale) -> dict:
    """Hypotheses and the first (robust) triangulation of the rows S, with the noise measured or ``scale``."""
    o_row, px1, px2, n1, n2, sig_det = views
    blob_rows = np.append(o_row, -1)[S.T]  # (n_cams, n_points), -1 where unseen
    p1, p2, q1, q2 = (np.take(a, blob_rows, axis=0) for a in (px1, px2, n1, n2))  # (n_cams, n, 2)
    use_alt = choose_hypotheses(cams, p1, p2, normalized=(q1, q2))
    chosen = np.where(use_alt[..., None], p2, p1)
    reported = None
    if sig_det is not None:
        reported = sig_det[blob_rows]
        if np.isnan(reported[blob_rows >= 0]).any():  # some rows without a sigma: the median of the others
            med = np.nanmedian(reported) if np.isfinite(reported).any() else FALLBACK_SIGMA_PX
            reported = np.where(np.isfinite(reported), reported, med)
        reported = np.where(blob_rows >= 0, reported, 1.0)
    first = first_pass(rig, cams, chosen, np.where(use_alt[..., None], q2, q1), reported,
                       threshold_px=opts.robust_px or opts.tol_px, sigma_px=opts.sigma_px,
                       measure=opts.measure_noise, refine=opts.refine, scale=scale)
    return {"blob_rows": blob_rows, "use_alt": use_alt, "chosen": chosen, "tri": first.tri,
            "sigma": first.sigma, "noise": first.estimate}


def _take(part: dict, idx: np.ndarray) -> dict:
    """The solved rows ``idx`` of ``part`` (its point axis indexed)."""
    out = dict(part)
    for k in ("blob_rows", "use_alt", "chosen", "sigma"):
        out[k] = part[k][:, idx]
    t = part["tri"]
    out["tri"] = replace(t, points=t.points[idx], rms_px=t.rms_px[idx], n_views=t.n_views[idx],
                         used=t.used[:, idx], residuals_px=t.residuals_px[:, idx],
                         cov_m2=None if t.cov_m2 is None else t.cov_m2[idx], status=t.status[idx])
    return out

