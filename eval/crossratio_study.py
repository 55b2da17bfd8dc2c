"""The study's cross-ratio experiment, end to end on the simulated study camera.

:func:`run_study` renders the four sets of :func:`datasets.scenes.study_scene`
(3 m and 6 m, bare and with the two centre markers half taped) in memory,
runs every centre estimator of ``detect.ESTIMATORS`` on each image (the
threshold and regions once per image, shared by the estimators), finds the
bar (:func:`detect.pattern.find_bar`), and measures:

- the image cross-ratio of every image where the bar was found (an image
  where it is not found is recorded with its reason, never guessed);
- the error of every estimated centre against the simulator's truth: the
  projection of the sphere's centre (``x_proj, y_proj`` of ``truth2d``),
  which is what the cross-ratio's 4/3 holds for;
- for ``two_hypothesis``, also the cross-ratio with each occluded blob's
  better hypothesis (an oracle: what a perfect choice by the 3D stage gives);
- the Cramér-Rao bound (:func:`eval.crb.centre_crb`) of the markers of the
  first ``crb_images`` images of each set, and the lower bound it sets on
  the cross-ratio's standard deviation (first-order propagation);
- the Monte-Carlo sensitivity of the cross-ratio to position noise at each
  distance, which translates each estimator's CR spread into px and mm, as
  the study did, and the spacing study;
- the statistics of :mod:`eval.stats` and the spread tests against the
  study's baseline (``binary_com``), paired on the images both found.

Everything is deterministic for a given ``seed``. :mod:`eval.report_crossratio`
writes the report.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from datasets.scenes import study_scene
from datasets.simulate import SimulatedTake
from detect import ESTIMATORS, detect_blobs, get_estimator
from detect.pattern import cross_ratio, find_bar
from eval.crb import CRBInputError, centre_crb
from eval.sensitivity import (
    SpacingStudy,
    bar_image_points,
    cr_std_curve,
    mm_per_px,
    position_std_px,
    spacing_study,
)
from eval.stats import bootstrap_spread_test, f_test, holm, pitman_morgan_test, summarise
from mocap.errors import MocapError
from mocap.markers import BAR_OFFSETS_M

__all__ = ["BASELINE", "SETS", "TRUE_CR", "StudyInputError", "StudyResult", "run_study"]

log = logging.getLogger(__name__)

TRUE_CR = 4.0 / 3.0
"""Cross-ratio of the study's bar (markers at 0, 1/3, 2/3, 1)."""
SETS = ("3m", "3m_taped", "6m", "6m_taped")
"""The study's four sets, as named by :func:`datasets.scenes.study_scene`."""
BASELINE = "binary_com"
"""The original system's estimator, against which the others' spreads are tested."""
SET_DISTANCE_M = {"3m": 3.0, "3m_taped": 3.0, "6m": 6.0, "6m_taped": 6.0}
SENSITIVITY_SIGMAS_PX = np.r_[0.0, np.geomspace(0.002, 1.5, 18)]


class StudyInputError(MocapError):
    """An argument of the study is invalid (the message names it)."""


@dataclass(frozen=True, eq=False)
class StudyResult:
    """Everything measured by :func:`run_study`.

    Attributes
    ----------
    params : dict
        ``n_images``, ``seed``, ``estimators``, ``crb_images``, ``marker_radius_px``
        (median image radius per set), ``seconds`` (run time, s), and the settings.
    images : DataFrame
        One row per set, image and estimator: ``set``, ``frame``,
        ``estimator``, ``n_blobs``, ``found`` (bar found, unambiguous),
        ``reason`` (why not, else ""), ``correct`` (the four blobs are the
        bar's four markers by the truth), ``cross_ratio``, ``cr_error``
        (CR - 4/3), ``line_rms_px``, and for ``two_hypothesis`` ``cr_oracle``
        (with the better hypothesis of each blob; NaN for the others).
    reference : DataFrame
        Noise-free cross-ratios of the truth per set and image: ``cr_proj``
        (projected centres: 4/3 up to rounding), ``cr_ellipse`` (silhouette
        centres), ``cr_light`` (the marker's own light centroid, the limit of
        a perfect grey-level centroid; moves with tape).
    centres : DataFrame
        One row per detected blob matched to a bar marker: ``set``,
        ``frame``, ``estimator``, ``marker``, ``taped`` (the marker is taped
        in this set), ``saturated``, ``ex``, ``ey`` (estimate minus projected
        centre, px), ``outward`` (error along the bar, away from its centre, px).
    crb : DataFrame
        One row per bounded marker: ``set``, ``frame``, ``marker``, ``taped``,
        ``sigma_px``, ``n_saturated``.
    summary : DataFrame
        One row per set and estimator; see :func:`_summary` for the columns.
    tests : DataFrame
        Spread of each estimator against :data:`BASELINE` per set; see :func:`_tests`.
    curves : dict of float to SensitivityCurve
        Monte-Carlo sensitivity at each distance (m).
    spacing : SpacingStudy
    crb_summary : DataFrame
        Per set: ``sigma_bare_px``, ``sigma_taped_px`` (RMS of the bounds),
        ``cr_std_bound`` (the cross-ratio's spread an unbiased estimator at
        the bound would give), ``saturated_share`` (bounded markers with a
        saturated pixel).
    """

    params: dict
    images: pd.DataFrame
    reference: pd.DataFrame
    centres: pd.DataFrame
    crb: pd.DataFrame
    summary: pd.DataFrame
    tests: pd.DataFrame
    curves: dict = field(repr=False)
    spacing: SpacingStudy = field(repr=False)
    crb_summary: pd.DataFrame = field(repr=False, default_factory=pd.DataFrame)


# ---------------------------------------------------------------------- detection
def _set_of_frame(segments: dict) -> np.ndarray:
    n = max(b for _, b in segments.values())
    out = np.empty(n, dtype=object)
    for name, (a, b) in segments.items():
        out[a:b] = name
    return out


def _not_found_reason(n_blobs: int, n_finite: int) -> str:
    if n_blobs < 4:
        return f"only {n_blobs} blobs (a taped marker unseen)"
    if n_finite < 4:
        return f"the estimator located {n_finite} of {n_blobs} blobs"
    return "no 4 collinear blobs with a cross-ratio near 4/3"


def _detect_all(take: SimulatedTake, estimators: list[str]):
    """Detect every image with every estimator: (images rows, detections table)."""
    cam = take.cameras[0]
    rows, det = [], []
    for f in take.frames:
        blobs = detect_blobs(take.image(cam, f), "iterative")  # the study's threshold
        for est in estimators:
            c = get_estimator(est)(blobs)
            xy = np.column_stack([c.x, c.y])
            n_ok = int(np.isfinite(xy).all(axis=1).sum())
            match = find_bar(xy, BAR_OFFSETS_M) if n_ok >= 4 else None
            found = match is not None and not match.ambiguous
            reason = "" if found else ("ambiguous: several blob sets fit" if match is not None
                                       else _not_found_reason(len(xy), n_ok))
            idx = match.indices if found else np.zeros(0, int)
            rows.append({"frame": f, "estimator": est, "n_blobs": len(xy), "found": found,
                         "reason": reason, "cross_ratio": match.cross_ratio if found else np.nan,
                         "line_rms_px": match.line_rms_px if found else np.nan,
                         "bar_blobs": idx})
            n = len(xy)
            det.append(pd.DataFrame({
                "frame": np.full(n, f), "camera": cam, "estimator": est, "blob": np.arange(n),
                "x": c.x, "y": c.y, "x_alt": c.x_alt, "y_alt": c.y_alt, "occluded": c.occluded}))
    return pd.DataFrame(rows), pd.concat(det, ignore_index=True)


def _truth_geometry(truth2d: pd.DataFrame, n_frames: int) -> dict:
    """Per frame (n_frames, 4, 2) arrays of the truth's centres, and outward directions."""
    mk = truth2d[truth2d["kind"] == "marker"].sort_values(["frame", "marker"])
    out = {}
    for name in ("proj", "ellipse", "light"):
        a = np.full((n_frames, 4, 2), np.nan)
        a[mk["frame"].to_numpy(), mk["marker"].to_numpy().astype(int)] = \
            mk[[f"x_{name}", f"y_{name}"]].to_numpy(np.float64)
        out[name] = a
    p = out["proj"]
    v = p - p.mean(axis=1, keepdims=True)
    out["outward"] = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return out


def _match_centres(det: pd.DataFrame, truth2d: pd.DataFrame, geo: dict, set_of: np.ndarray,
                   taped_sets: set, max_distance_px: float = 3.0) -> pd.DataFrame:
    """Each detection matched to its marker; errors against the projected centre.

    The matching is :func:`eval.matching.match_detections`'s (one-to-one,
    Hungarian on the distance to the silhouette-ellipse centre, at most
    ``max_distance_px``), done on arrays: one image has four markers.
    """
    from scipy.optimize import linear_sum_assignment

    ell = geo["ellipse"]
    f_all = det["frame"].to_numpy()
    xy_all = det[["x", "y"]].to_numpy(np.float64)
    marker = np.full(len(det), -1)
    keys = det["frame"].astype(np.int64).to_numpy() * 1000 + pd.factorize(det["estimator"])[0]
    order = np.argsort(keys, kind="stable")
    bounds = np.flatnonzero(np.diff(keys[order])) + 1
    for rows in np.split(order, bounds):
        t = ell[f_all[rows[0]]]                                     # (4, 2)
        d = np.linalg.norm(xy_all[rows, None, :] - t[None], axis=-1)
        d = np.where(np.isfinite(d), d, 1e9)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] <= max_distance_px
        marker[rows[r[ok]]] = c[ok]
    keep = marker >= 0
    m = det[keep]
    f, k = f_all[keep], marker[keep]
    sat = truth2d[truth2d["kind"] == "marker"].set_index(["frame", "marker"])["saturated"]
    saturated = sat.reindex(pd.MultiIndex.from_arrays([f, k])).fillna(False).to_numpy(bool)
    proj = geo["proj"][f, k]
    out = geo["outward"][f, k]
    ex = m["x"].to_numpy() - proj[:, 0]
    ey = m["y"].to_numpy() - proj[:, 1]
    sets = set_of[f]
    return pd.DataFrame({
        "set": sets, "frame": f, "estimator": m["estimator"].to_numpy(), "blob": m["blob"].to_numpy(),
        "marker": k, "taped": np.isin(k, (1, 2)) & np.isin(sets, list(taped_sets)),
        "saturated": saturated, "ex": ex, "ey": ey, "outward": ex * out[:, 0] + ey * out[:, 1],
        "flagged": m["occluded"].to_numpy(bool),
        "x_alt": m["x_alt"].to_numpy(), "y_alt": m["y_alt"].to_numpy()})


def _correct_and_oracle(images: pd.DataFrame, centres: pd.DataFrame, det: pd.DataFrame,
                        geo: dict) -> pd.DataFrame:
    """Whether each found bar is the true one; the two-hypothesis oracle's cross-ratio."""
    marker_of = dict(zip(zip(centres["frame"], centres["estimator"], centres["blob"]),
                         centres["marker"]))
    rows_of = {k: v for k, v in det.groupby(["frame", "estimator"], sort=False).indices.items()}
    xy_all = det[["x", "y"]].to_numpy(np.float64)
    alt_all = det[["x_alt", "y_alt"]].to_numpy(np.float64)
    correct = np.zeros(len(images), bool)
    oracle = np.full(len(images), np.nan)
    for i, r in enumerate(images.itertuples(index=False)):
        if not r.found:
            continue
        ids = [marker_of.get((r.frame, r.estimator, int(b)), -1) for b in r.bar_blobs]
        correct[i] = sorted(ids) == [0, 1, 2, 3]
        if r.estimator == "two_hypothesis" and correct[i]:
            rows = rows_of[(r.frame, r.estimator)][r.bar_blobs]  # blob b is row b of its image
            xy, alt = xy_all[rows], alt_all[rows]
            truth = geo["proj"][r.frame, ids]
            use_alt = np.isfinite(alt).all(axis=1) & (
                np.linalg.norm(alt - truth, axis=1) < np.linalg.norm(xy - truth, axis=1))
            oracle[i] = float(cross_ratio(np.where(use_alt[:, None], alt, xy)))
    out = images.copy()
    out["correct"] = correct
    out["cr_oracle"] = oracle
    return out


# ---------------------------------------------------------------------- bound
def _crb_rows(scene, set_of: np.ndarray, crb_images: int, taped_sets: set) -> pd.DataFrame:
    cam = scene.rig[0]
    rows = []
    for name, (a, b) in scene.segments.items():
        for f in range(a, min(b, a + crb_images)):
            for k in range(4):
                try:
                    bnd = centre_crb(cam, scene.frames[f], k, optics=scene.optics,
                                     sensor=scene.sensor, check_step=False)
                    sx, sy, s, nsat = bnd.sigma_x, bnd.sigma_y, bnd.sigma, bnd.n_saturated
                except CRBInputError as e:  # a taped marker showing no light
                    log.info("no bound for set %s frame %d marker %d: %s", name, f, k, e)
                    sx = sy = s = np.nan
                    nsat = 0
                rows.append({"set": name, "frame": f, "marker": k,
                             "taped": k in (1, 2) and name in taped_sets, "sigma_x_px": sx,
                             "sigma_y_px": sy, "sigma_px": s, "n_saturated": nsat})
    return pd.DataFrame(rows)


def _cr_gradient(points: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """(n, 4, 2) d CR / d (x, y) of each marker, by central differences (px)."""
    n = len(points)
    g = np.zeros((n, 4, 2))
    for k in range(4):
        for c in range(2):
            e = np.zeros((4, 2))
            e[k, c] = h
            g[:, k, c] = (cross_ratio(points + e) - cross_ratio(points - e)) / (2 * h)
    return g


def _crb_summary(crb: pd.DataFrame, geo: dict) -> pd.DataFrame:
    rows = {}
    for name, d in crb.groupby("set", sort=False):
        frames = np.unique(d["frame"].to_numpy())
        sig = np.full((len(frames), 4, 2), np.nan)
        fi = np.searchsorted(frames, d["frame"].to_numpy())
        sig[fi, d["marker"].to_numpy(), 0] = d["sigma_x_px"].to_numpy()
        sig[fi, d["marker"].to_numpy(), 1] = d["sigma_y_px"].to_numpy()
        g = _cr_gradient(geo["proj"][frames])
        var = np.sum((g * sig) ** 2, axis=(1, 2))  # NaN where a marker has no bound
        bare = d[~d["taped"]]["sigma_px"].to_numpy()
        taped = d[d["taped"]]["sigma_px"].to_numpy()

        def rms(v):
            v = v[np.isfinite(v)]
            return float(np.sqrt(np.mean(v**2))) if len(v) else np.nan

        rows[name] = {"n_markers": len(d), "sigma_bare_px": rms(bare), "sigma_taped_px": rms(taped),
                      "cr_std_bound": float(np.sqrt(np.nanmean(var))) if np.isfinite(var).any()
                      else np.nan,
                      "saturated_share": float((d["n_saturated"] > 0).mean())}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "set"
    return out


# ---------------------------------------------------------------------- statistics
def _gt(c: pd.DataFrame) -> dict:
    if len(c) == 0:
        return {"rms_px": np.nan, "bias_px": np.nan, "outward_px": np.nan, "n": 0}
    e = c[["ex", "ey"]].to_numpy()
    return {"rms_px": float(np.sqrt(np.mean(e**2))), "bias_px": float(np.hypot(*e.mean(axis=0))),
            "outward_px": float(c["outward"].mean()), "n": len(c)}


def _summary(images: pd.DataFrame, centres: pd.DataFrame, curves: dict, camera) -> pd.DataFrame:
    """Per set and estimator: statistics of CR, its translation to px and mm, truth errors.

    Columns: ``n_images``, ``n_found``, ``n_wrong`` (found bars that are not
    the true markers), ``n``, ``mean``, ``std``, ``mean_lo``, ``mean_hi``,
    ``std_lo``, ``std_hi`` (CR, 95%), ``err_mean``, ``err_lo``, ``err_hi``
    (CR - 4/3), ``mean_abs_err``, ``p_bias`` (two-sided t-test of mean 4/3),
    ``pos_std_px`` and ``pos_std_mm`` (the CR std translated by the
    Monte-Carlo curve), ``gt_rms_px`` (per-coordinate RMS error of all matched
    centres against the projected centre), ``gt_bias_px`` (length of the
    mean error), ``gt_rms_bare_px``, ``gt_outward_bare_px``,
    ``gt_rms_taped_px``, ``gt_outward_taped_px`` (mean error along the bar
    away from its centre, taped markers), ``flagged_taped``, ``flagged_bare``
    (share of the taped and of the bare markers' blobs the estimator judged
    occluded); for ``two_hypothesis`` also
    ``oracle_mean``, ``oracle_std``, ``oracle_n``.
    """
    from scipy import stats as sps

    rows = []
    cgroups = centres.groupby(["set", "estimator"], sort=False)
    for (name, est), d in images.groupby(["set", "estimator"], sort=False):
        ok = d[d["found"] & d["correct"]]
        v = ok["cross_ratio"].to_numpy()
        r = {"set": name, "estimator": est, "n_images": len(d), "n_found": int(d["found"].sum()),
             "n_wrong": int((d["found"] & ~d["correct"]).sum())}
        if len(v):
            s = summarise(v)
            r.update(n=s.n, mean=s.mean, std=s.std, mean_lo=s.mean_ci[0], mean_hi=s.mean_ci[1],
                     std_lo=s.std_ci[0], std_hi=s.std_ci[1], err_mean=s.mean - TRUE_CR,
                     err_lo=s.mean_ci[0] - TRUE_CR, err_hi=s.mean_ci[1] - TRUE_CR,
                     mean_abs_err=float(np.mean(np.abs(v - TRUE_CR))),
                     p_bias=float(sps.ttest_1samp(v, TRUE_CR).pvalue) if s.n > 1 else np.nan)
            curve = curves[SET_DISTANCE_M[name]]
            r["pos_std_px"] = position_std_px(s.std, curve) if s.n > 1 else np.nan
            r["pos_std_mm"] = r["pos_std_px"] * mm_per_px(camera, SET_DISTANCE_M[name])
        else:
            r["n"] = 0
        c = cgroups.get_group((name, est)) if (name, est) in cgroups.groups else centres.iloc[:0]
        g_all, g_bare, g_tape = _gt(c), _gt(c[~c["taped"]]), _gt(c[c["taped"]])
        r.update(gt_rms_px=g_all["rms_px"], gt_bias_px=g_all["bias_px"],
                 gt_rms_bare_px=g_bare["rms_px"], gt_outward_bare_px=g_bare["outward_px"],
                 gt_rms_taped_px=g_tape["rms_px"], gt_outward_taped_px=g_tape["outward_px"])
        r["flagged_taped"] = float(c.loc[c["taped"], "flagged"].mean()) if c["taped"].any() else np.nan
        r["flagged_bare"] = float(c.loc[~c["taped"], "flagged"].mean()) if (~c["taped"]).any() else np.nan
        if est == "two_hypothesis":
            o = ok["cr_oracle"].to_numpy()
            o = o[np.isfinite(o)]
            r.update(oracle_n=len(o), oracle_mean=float(o.mean()) if len(o) else np.nan,
                     oracle_std=float(o.std(ddof=1)) if len(o) > 1 else np.nan)
        rows.append(r)
    return pd.DataFrame(rows)


def _tests(images: pd.DataFrame, n_resamples: int, seed: int) -> pd.DataFrame:
    """Spread of each estimator against the baseline, per set, paired on common images.

    Columns: ``set``, ``estimator``, ``baseline``, ``n_pairs``, ``ratio``
    (std / baseline std on the common images), ``p_f`` (F-test, ignores the
    pairing, as the study's reasoning did), ``p_pm`` (Pitman-Morgan, paired),
    ``p_boot`` (paired bootstrap), ``p_boot_holm`` (Holm-adjusted within the
    set), ``ci_overlap`` (the study's criterion: the 95% chi-square intervals
    of the two stds overlap), all one-sided for "lower spread than the baseline".
    """
    rows = []
    ok = images[images["found"] & images["correct"]]
    for name, d in ok.groupby("set", sort=False):
        cr = d.pivot(index="frame", columns="estimator", values="cross_ratio")
        if BASELINE not in cr:
            continue
        set_rows = []
        for est in cr.columns:
            if est == BASELINE:
                continue
            both = cr[[est, BASELINE]].dropna()
            if len(both) < 5:
                continue
            a, b = both[est].to_numpy(), both[BASELINE].to_numpy()
            fa, fb = summarise(a), summarise(b)
            overlap = fa.std_ci[1] >= fb.std_ci[0] and fb.std_ci[1] >= fa.std_ci[0]
            set_rows.append({"set": name, "estimator": est, "baseline": BASELINE,
                             "n_pairs": len(both), "ratio": fa.std / fb.std,
                             "p_f": f_test(a, b).p_value, "p_pm": pitman_morgan_test(a, b).p_value,
                             "p_boot": bootstrap_spread_test(a, b, paired=True,
                                                             n_resamples=n_resamples,
                                                             seed=seed).p_value,
                             "ci_overlap": bool(overlap)})
        if set_rows:
            adj = holm([r["p_boot"] for r in set_rows])
            for r, p in zip(set_rows, adj):
                r["p_boot_holm"] = float(p)
            rows.extend(set_rows)
    return pd.DataFrame(rows)


def _radius_per_set(truth2d: pd.DataFrame, set_of: np.ndarray) -> dict:
    """Median image radius (silhouette semi-minor axis, px) of the markers in each set."""
    mk = truth2d[truth2d["kind"] == "marker"]
    r = mk.groupby(set_of[mk["frame"].to_numpy()])["semi_minor_px"].median()
    return {str(k): float(v) for k, v in r.items()}


# ---------------------------------------------------------------------- the study
def run_study(n_images: int = 60, seed: int = 0, estimators: list[str] | None = None,
              crb_images: int = 6, n_resamples: int = 1999, mc_poses: int = 200,
              mc_trials: int = 40) -> StudyResult:
    """Run the cross-ratio experiment on the simulated study camera.

    Parameters
    ----------
    n_images : int
        Images per set (the study: 60).
    seed : int
        Seed of the scene, the noise and every resampling.
    estimators : list of str, optional
        Names in ``detect.ESTIMATORS`` (default: all of them).
    crb_images : int
        Images per set whose markers get a Cramér-Rao bound (each costs
        about 0.1 s a marker); 0 skips the bound.
    n_resamples : int
        Bootstrap resamples of each spread test.
    mc_poses, mc_trials : int
        Bar poses and noise draws of the Monte-Carlo sensitivity.

    Returns
    -------
    StudyResult

    Raises
    ------
    StudyInputError
        For a bad count or an unknown estimator.
    """
    t0 = time.perf_counter()
    if int(n_images) != n_images or n_images < 2:
        raise StudyInputError(f"n_images must be an integer of at least 2, got {n_images}")
    if int(crb_images) != crb_images or crb_images < 0:
        raise StudyInputError(f"crb_images must be a non-negative integer, got {crb_images}")
    ests = list(ESTIMATORS) if estimators is None else list(estimators)
    unknown = [e for e in ests if e not in ESTIMATORS]
    if unknown or not ests:
        raise StudyInputError(f"unknown estimator(s) {unknown}; choose from {ESTIMATORS}")
    if BASELINE not in ests:
        ests.insert(0, BASELINE)
    scene = study_scene(n_images=int(n_images), seed=seed)
    take = SimulatedTake(scene, seed)
    set_of = _set_of_frame(scene.segments)
    taped_sets = {s for s in scene.segments if s.endswith("_taped")}
    truth2d = take.truth2d
    geo = _truth_geometry(truth2d, len(take))
    images, det = _detect_all(take, ests)
    images.insert(0, "set", set_of[images["frame"].to_numpy()])
    centres = _match_centres(det, truth2d, geo, set_of, taped_sets)
    images = _correct_and_oracle(images, centres, det, geo).drop(columns="bar_blobs")
    images["cr_error"] = images["cross_ratio"] - TRUE_CR
    reference = pd.DataFrame({"set": set_of, "frame": np.arange(len(take)),
                              "cr_proj": cross_ratio(geo["proj"]),
                              "cr_ellipse": cross_ratio(geo["ellipse"]),
                              "cr_light": cross_ratio(geo["light"])})
    cam = scene.rig[0]
    curves = {d: cr_std_curve(bar_image_points(cam, d, mc_poses, seed), SENSITIVITY_SIGMAS_PX,
                              mc_trials, seed) for d in sorted(set(SET_DISTANCE_M.values()))}
    crb = _crb_rows(scene, set_of, int(min(crb_images, n_images)), taped_sets) if crb_images else \
        pd.DataFrame(columns=["set", "frame", "marker", "taped", "sigma_x_px", "sigma_y_px",
                              "sigma_px", "n_saturated"])
    crb_sum = _crb_summary(crb, geo) if len(crb) else pd.DataFrame()
    summary = _summary(images, centres, curves, cam)
    tests = _tests(images, n_resamples, seed)
    params = {"n_images": int(n_images), "seed": int(seed), "estimators": ests,
              "crb_images": int(crb_images), "n_resamples": int(n_resamples),
              "mc_poses": int(mc_poses), "mc_trials": int(mc_trials),
              "camera": {"size": [cam.width, cam.height], "f_px": float(cam.K[0, 0])},
              "sensor": scene.sensor.to_dict(), "psf_sigma_px": scene.optics.psf_sigma_px,
              "marker_radius_px": _radius_per_set(truth2d, set_of),
              "seconds": time.perf_counter() - t0}
    return StudyResult(params=params, images=images, reference=reference,
                       centres=centres.drop(columns=["blob", "x_alt", "y_alt"]), crb=crb,
                       summary=summary, tests=tests, curves=curves, spacing=spacing_study(),
                       crb_summary=crb_sum)
