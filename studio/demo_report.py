"""The demo's accuracy report: ``report.md``, its figures, and the headline table.

Written for someone who has never seen the suite: each section says what was
measured, against what truth, and how to read it. No wall-clock date goes
into the report, so the same run gives the same text apart from the timings.
The tables are :mod:`studio.tables`'; a take's report is :mod:`studio.report`.
"""

from __future__ import annotations

import io

import numpy as np
import pandas as pd

from mocap import __version__
from studio.demo_stages import SPHERE_FIT, DemoResult
from studio.tables import markdown_table, measure_table

__all__ = ["FIGURES", "detection_truth_table", "headline_table", "report_markdown"]

FIGURES = {"bar": "figures/bar_length.png", "walk": "figures/walk_error.png"}
"""The report's figures, by key: their paths in the output folder."""


def detection_truth_table(take, detections: dict[str, pd.DataFrame], n_crb: int = 12) -> pd.DataFrame:
    """2D error of each estimator against the simulator's truth, beside the Cramér-Rao bound.

    Parameters
    ----------
    take : SimulatedTake
        The take the detections come from (its ``truth2d``).
    detections : dict of str to DataFrame
        Each estimator's detections.
    n_crb : int
        Unoccluded, unsaturated markers whose bound is computed (the bound of
        the take is their median).

    Returns
    -------
    pandas.DataFrame
        Indexed by estimator: ``found``, ``missed``, ``over_1px`` (clear
        markers whose centre is more than 1 px off: touching images merged
        into one blob), ``rms_px`` (per axis, over the other clear markers:
        wholly visible, unsaturated, not merged), ``median_px`` (of the
        radial error), ``bound_px``, ``ratio`` (RMS over bound),
        ``hidden_rms_px`` (markers less than 90% visible: taped or occluded).
    """
    from eval.matching import match_detections, summarise_errors

    truth = take.truth2d
    bound = _take_bound(take, n_crb)
    rows = {}
    for est, det in detections.items():
        m = match_detections(det, truth)
        s = summarise_errors(m, truth)
        on = m[m["kind"] == "marker"]
        vis = on["visible_fraction"].astype(float)
        clear = on[(vis >= 0.99) & ~on["saturated"].astype(bool) & ~on["merged"].astype(bool)]
        hidden = on[vis < 0.9]
        e = clear[["dx", "dy"]].to_numpy(np.float64)
        # Two markers whose images touch make one blob (flagged merged only when it looks it):
        # a centre over 1 px off is such a blob, counted apart, not averaged in.
        outlier = np.hypot(e[:, 0], e[:, 1]) > 1.0
        e = e[~outlier]
        eh = hidden[["dx", "dy"]].to_numpy(np.float64)
        rms = float(np.sqrt(np.mean(e**2))) if len(e) else np.nan
        rows[est] = {"found": s["found"], "missed": s["missed"], "over_1px": int(outlier.sum()),
                     "rms_px": rms,
                     "median_px": float(np.median(np.hypot(e[:, 0], e[:, 1]))) if len(e) else np.nan,
                     "bound_px": bound, "ratio": rms / bound if bound > 0 else np.nan,
                     "hidden_rms_px": float(np.sqrt(np.mean(eh**2))) if len(eh) else np.nan}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "estimator"
    return out


def _take_bound(take, n: int) -> float:
    """Median Cramér-Rao bound (px, per axis) of up to ``n`` clear markers of the take."""
    from eval.crb import CRBInputError, centre_crb

    t = take.truth2d
    clear = t[(t["kind"] == "marker") & ~t["occluded"].astype(bool) & ~t["saturated"].astype(bool)
              & ~t["at_border"].astype(bool) & (t["visible_fraction"] > 0.99)]
    if not len(clear):
        return np.nan
    pick = clear.iloc[np.linspace(0, len(clear) - 1, min(n, len(clear))).astype(int)]
    s = take.scene
    sig = []
    for _, row in pick.iterrows():
        try:
            sig.append(centre_crb(take.rig[row.camera], s.frames[int(row.frame)], int(row.marker),
                                  s.optics, s.sensor, check_step=False).sigma)
        except CRBInputError:
            continue
    return float(np.median(sig)) if sig else np.nan


# ---------------------------------------------------------------------- tables
def _calibration_table(result: DemoResult) -> pd.DataFrame:
    rep = result.calibration.report
    df = pd.DataFrame({"rms_px": pd.Series(rep.rms_px),
                       "centre_sigma_mm": pd.Series(rep.centre_sigma_mm)})
    if result.calibration.errors is not None:
        df = df.join(result.calibration.errors[["centre_mm", "rotation_deg", "focal_pct", "k1",
                                                "k1_true"]])
    df.index.name = "camera"
    return df


def _bar_table(result: DemoResult) -> pd.DataFrame:
    m = result.bar.metrics
    rows = []
    for (est, sset), g in m.groupby(["estimator", "set"], sort=False):
        ok = g.dropna(subset=["cross_ratio"])
        rows.append({"estimator": est, "set": sset, "frames": f"{len(ok)}/{len(g)}",
                     "CR mean": ok.cross_ratio.mean(), "CR std": ok.cross_ratio.std(ddof=1),
                     "length err mean (mm)": ok.length_error_mm.mean(),
                     "length err RMS (mm)": float(np.sqrt(np.mean(ok.length_error_mm**2)))
                     if len(ok) else np.nan,
                     "marker RMS (mm)": float(np.sqrt(np.mean(ok.marker_rms_mm**2)))
                     if len(ok) else np.nan})
    return pd.DataFrame(rows).set_index("estimator")


def _choice_summary(result: DemoResult) -> dict:
    c = result.bar.choices
    if c is None or not len(c):
        return {}
    return {"views": len(c), "right": float(c.right.mean()),
            "chosen_error_px": float(np.median(c.error_chosen_px)),
            "primary_error_px": float(np.median(c.error_primary_px))}


def headline_table(result: DemoResult) -> str:
    """The short table the demo prints (and the README quotes)."""
    rows = []
    rep = result.calibration.report
    rms = max(rep.rms_px.values()) if rep.rms_px else np.nan
    err = result.calibration.errors
    rows.append(("calibration: reprojection RMS, worst camera", f"{rms:.3f} px"))
    if err is not None:
        rows.append(("calibration: camera centre error, worst camera", f"{err.centre_mm.max():.2f} mm"))
        rows.append(("calibration: rotation error, worst camera", f"{err.rotation_deg.max():.4f} deg"))
    rows.append(("calibration: wand length (independent triangulation)",
                 f"{rep.wand_length_mm[0]:+.3f} mm mean, {rep.wand_length_mm[1]:.3f} mm std"))
    dt = result.detection_truth
    est = dt.index[0]
    rows.append((f"2D: {est} error against truth (bound)",
                 f"{dt.loc[est, 'rms_px']:.4f} px ({dt.loc[est, 'bound_px']:.4f} px, "
                 f"{dt.loc[est, 'ratio']:.2f}x)"))
    best = dt["ratio"].idxmin()
    rows.append((f"2D: best estimator ({best})", f"{dt.loc[best, 'rms_px']:.4f} px "
                 f"({dt.loc[best, 'ratio']:.2f}x the bound)"))
    bt = _bar_table(result)
    for sset in ("bare", "taped"):
        for e in (est, "two_hypothesis") + ((SPHERE_FIT,) if sset == "taped" else ()):
            sel = bt[(bt.index == e) & (bt["set"] == sset)]
            if len(sel):
                r = sel.iloc[0]
                rows.append((f"3D bar, {sset}, {e}: length error RMS / cross-ratio",
                             f"{r['length err RMS (mm)']:.3f} mm / {r['CR mean']:.5f} "
                             f"(std {r['CR std']:.5f})"))
    tap = bt[bt["set"] == "taped"]
    if SPHERE_FIT in tap.index and "two_hypothesis" in tap.index:
        rows.append(("3D bar, taped: marker RMS, two_hypothesis -> + sphere fit",
                     f"{tap.loc['two_hypothesis', 'marker RMS (mm)']:.3f} mm -> "
                     f"{tap.loc[SPHERE_FIT, 'marker RMS (mm)']:.3f} mm"))
    ch = _choice_summary(result)
    if ch:
        rows.append(("occlusion: hypothesis chosen by the other views right",
                     f"{100 * ch['right']:.0f}% of {ch['views']} views"))
    s = result.walk.summary
    if s is not None:
        rows.append(("walk: markers seen by 2+ cameras reconstructed", f"{100 * s.reconstructed:.1f}%"))
        rows.append(("walk: ghost points", f"{100 * s.ghosts:.2f}%"))
        rows.append(("walk: 3D error RMS (3+ cameras)", f"{s.rms_mm_3plus:.3f} mm"))
    for name, sec in result.timer.seconds.items():
        rows.append((f"time: {name}", f"{sec:.1f} s"))
    return measure_table(rows)


# ---------------------------------------------------------------------- figures
def _figure_bytes(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _bar_figure(result: DemoResult) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = result.bar.metrics.dropna(subset=["length_error_mm"])
    ests = list(dict.fromkeys(m.estimator))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for ax, sset in zip(axes, ("bare", "taped")):
        data = [m[(m.estimator == e) & (m.set == sset)].length_error_mm.to_numpy() for e in ests]
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(ests) + 1), ests, rotation=30, ha="right", fontsize=8)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(f"bar length error, {sset}")
    axes[0].set_ylabel("mm")
    fig.tight_layout()
    return _figure_bytes(fig)


def _walk_figure(result: DemoResult) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = result.walk.matched.error_mm.dropna().to_numpy()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(e, bins=np.linspace(0, max(np.percentile(e, 99.5), 0.5), 60) if len(e) else 10)
    ax.set_xlabel("3D error of a reconstructed marker, mm")
    ax.set_ylabel("points")
    ax.set_title("walking take: reconstructed markers against the truth")
    fig.tight_layout()
    return _figure_bytes(fig)


# ---------------------------------------------------------------------- the report
def report_markdown(result: DemoResult) -> tuple[str, dict[str, bytes]]:
    """The text of ``report.md`` and its figures (PNG bytes by :data:`FIGURES` key)."""
    figures = dict(FIGURES)
    images = {"bar": _bar_figure(result)}
    if result.walk.matched is not None:
        images["walk"] = _walk_figure(result)
    plan = result.plan
    cal = result.calibration
    rep = cal.report
    parts = ["# Accuracy report of a simulated studio session", "",
             f"Made by `mocap demo` (mocap-suite {__version__}): the default studio (8 cameras, "
             "1280 x 1024, 56 degree lenses, "
             "on a circle of 4.5 m radius at 2.6 m height) simulated by the suite's ray-cast "
             "renderer, which knows the true position of every marker. Every number below is "
             "measured against that truth. Takes: a calibration take "
             f"({plan.calibration_frames} frames of the 4-marker 1 m bar waved through the volume, "
             f"then the L-frame on the floor), the bar at {plan.bar_frames} random poses bare and "
             f"{plan.bar_frames} with its two centre markers half taped, and {plan.walk_frames} "
             "frames of a walking figure (real Qualisys marker trajectories, body segments "
             "occluding markers).", "", "## Summary", "", headline_table(result), ""]
    parts += ["## 1. Calibration", "",
              "The cameras start from nothing but a focal-length guess "
              f"({100 * plan.focal_guess_error:+.0f}% off), the principal point at the image centre "
              "and no distortion. The wand's markers are found in every image, the relative poses "
              "come from essential matrices and PnP, and a gtsam bundle adjustment refines poses, "
              "intrinsics (f, c, k1, k2, p1, p2) and the wand's pose in every frame as a rigid "
              "object of exact length; the L-frame then fixes origin and floor. `centre_mm` and "
              "`rotation_deg` compare each camera with the true rig in the world frame the L-frame "
              "defines (no alignment fitted).", "",
              markdown_table(_calibration_table(result)), "",
              f"Wand length from independently triangulated end markers: "
              f"{rep.wand_length_mm[0]:+.3f} mm mean, {rep.wand_length_mm[1]:.3f} mm std over "
              f"{rep.wand_length_mm[2]} frames. Frames used: {rep.frames_used}. Coverage and "
              "details: [calibration_report.md](calibration_report.md).", ""]
    if rep.warnings:
        parts += ["Warnings: " + "; ".join(rep.warnings), ""]
    parts += ["## 2. Marker centres in the images", "",
              "Every estimator on the same blobs of the bar take (both sets, all 8 cameras), "
              "matched to the simulator's true centres (the centre of each marker's silhouette "
              "ellipse). `rms_px` is per axis over clear markers (wholly visible, unsaturated, "
              "not merged with a neighbour; `over_1px` counts those more than 1 px off, which are "
              "two markers' touching images read as one blob); "
              "`bound_px` the median Cramér-Rao bound of such markers' images (shot and read "
              "noise, the renderer's own image model); `ratio` the one over the other; "
              "`hidden_rms_px` the error on markers less than 90% visible (the taped ones), "
              "where `two_hypothesis` gives its first choice.", "",
              markdown_table(result.detection_truth, "{:.4f}"), ""]
    parts += ["## 3. The bar in 3D", "",
              "The bar take reconstructed with each estimator's centres and the calibrated rig "
              "(correspondence across views unlabelled; each occluded blob's two hypotheses "
              "decided by the other cameras). Length error: distance of the end markers minus "
              "1 m; the cross-ratio's true value is 4/3; marker RMS is the 3D error of the four "
              "markers against the truth. `two_hypothesis + sphere fit`: the `two_hypothesis` "
              "points that use an occluded blob (the taped centre markers) located again by "
              "fitting the sphere with its hidden cap to the pixels of all their views at once "
              "(`triangulate.fit_taped_spheres`).", "", markdown_table(_bar_table(result), "{:.4f}"), "",
              f"![bar length error]({figures['bar']})", ""]
    ch = _choice_summary(result)
    parts += ["## 4. Occluded markers: the two hypotheses chosen by the other views", ""]
    if ch:
        parts += [f"Of {ch['views']} views of taped markers in which `two_hypothesis` offered two "
                  f"centres, the reconstruction chose the one nearer the truth in "
                  f"{100 * ch['right']:.1f}%. Median 2D error of the chosen centre "
                  f"{ch['chosen_error_px']:.3f} px, of the estimator's own first choice "
                  f"{ch['primary_error_px']:.3f} px.", ""]
    else:
        parts += ["No view offered two hypotheses.", ""]
    s = result.walk.summary
    parts += ["## 5. The walking take", ""]
    if s is not None:
        parts += [f"{s.markers} marker positions were detected in 2 or more cameras; "
                  f"{100 * s.reconstructed:.2f}% were reconstructed. {100 * s.ghosts:.2f}% of the "
                  f"{s.n_points} points match no marker (ghosts). 3D error: RMS {s.rms_mm:.3f} mm "
                  f"(markers seen by 3+ cameras: {s.rms_mm_3plus:.3f} mm), median {s.median_mm:.3f} "
                  f"mm, 95th percentile {s.p95_mm:.3f} mm. Tracks: "
                  f"{int(result.walk.points['track'].max()) + 1 if 'track' in result.walk.points else 0}.",
                  "", f"![walk error]({figures['walk']})", ""]
    parts += ["## 6. Time per stage", "", "On this machine, wall clock:", "",
              "| stage | s |", "|---|---|"]
    parts += [f"| {k} | {v:.1f} |" for k, v in result.timer.seconds.items()]
    parts += ["", "## Files", "", "`calibration.toml` (anipose / aniposelib layout), "
              "`calibration_report.md`, `points.parquet` (3D points of the walking take with "
              "tracks), `observations.parquet` (the blobs each point used), `take.c3d` (the tracks, "
              "mm), `recording.rrd` (open with `mocap view`).", ""]
    return "\n".join(parts), images
