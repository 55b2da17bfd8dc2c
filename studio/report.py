"""``report.md`` of a take: what each stage gave, and its errors against any truth.

Sections: calibration quality (from the calibration file's ``[metadata]``
or from the calibration run), the 2D detections (blobs per image, occluded
fraction), the 3D points (points per frame, cameras per point, reprojection
RMS per camera), the tracks (lengths, gaps filled), the errors against the
simulator's truth where the take has it, and the time per stage. No
wall-clock date goes in, so the same run gives the same text but for the
timings. The demo's report (:mod:`studio.demo_report`) uses the same
tables (:mod:`studio.tables`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mocap import __version__
from studio.tables import markdown_table, measure_table

__all__ = ["SECTIONS", "report_markdown", "summary_table"]

SECTIONS = ("## Summary", "## 1. Calibration", "## 2. Marker detections in the images", "## 3. 3D points",
            "## 4. Tracks", "## 5. Against the truth", "## 6. Time per stage")
"""The report's section headings, in order."""


def _calibration_section(run) -> list[str]:
    parts = [SECTIONS[1], ""]
    cal = run.calibration
    if cal is not None:
        rep = cal.report
        parts += [f"Calibrated by this run from the calibration take `{run.calibration_source}`: "
                  "the wand (gtsam bundle adjustment), then the floor from the L-frame; details in "
                  "[calibration_report.md](calibration_report.md).", ""]
        df = pd.DataFrame({"rms_px": pd.Series(rep.rms_px),
                           "centre_sigma_mm": pd.Series(rep.centre_sigma_mm)})
        df.index.name = "camera"
        parts += [markdown_table(df), "",
                  f"Wand length from independently triangulated end markers: "
                  f"{rep.wand_length_mm[0]:+.3f} mm mean, {rep.wand_length_mm[1]:.3f} mm std over "
                  f"{rep.wand_length_mm[2]} frames; {rep.frames_used} wand frames used.", ""]
        if rep.warnings:
            parts += ["Warnings: " + "; ".join(rep.warnings), ""]
    else:
        meta = run.rig.metadata or {}
        parts += [f"From the calibration file `{run.calibration_source}`"
                  + (f" ({meta['method']}, {meta['date']})" if "method" in meta and "date" in meta else "")
                  + ". What its `[metadata]` says of its quality:", ""]
        rms = meta.get("rms_px") if isinstance(meta.get("rms_px"), dict) else {}
        sig = meta.get("centre_sigma_mm") if isinstance(meta.get("centre_sigma_mm"), dict) else {}
        if rms or sig:
            names = run.rig.names
            df = pd.DataFrame({"rms_px": pd.Series({c: rms.get(c, np.nan) for c in names}, dtype=float),
                               "centre_sigma_mm": pd.Series({c: sig.get(c, np.nan) for c in names},
                                                            dtype=float)})
            df.index.name = "camera"
            parts += [markdown_table(df), ""]
        else:
            parts += ["The file records no per-camera reprojection RMS.", ""]
        if "wand_length_error_mm" in meta:
            parts += [f"Wand length: {float(meta['wand_length_error_mm']):+.3f} mm mean, "
                      f"{float(meta.get('wand_length_std_mm', np.nan)):.3f} mm std; "
                      f"{meta.get('frames_used', '?')} wand frames.", ""]
        if meta.get("warnings"):
            parts += ["Warnings: " + "; ".join(map(str, meta["warnings"])), ""]
    if run.calibration_errors is not None:
        parts += ["Against the take's true rig (simulated take; same world frame, no alignment):", "",
                  markdown_table(run.calibration_errors[["centre_mm", "rotation_deg", "focal_pct",
                                                         "pp_px"]]), ""]
    return parts


def _points_section(run) -> list[str]:
    fig = run.figures
    mean, least, most = fig.per_frame
    parts = [SECTIONS[3], "",
             f"The {run.estimator} centres reconstructed with the calibration (unlabelled "
             "correspondence across views; an occluded blob's two hypotheses decided by the other "
             f"cameras). {fig.measured} points measured in {fig.n_frames} frames: "
             f"{mean:.1f} a frame on average (min {least}, max {most}).", ""]
    if fig.measured:
        nc = fig.n_cams
        df = pd.DataFrame({"points": nc, "pct": 100.0 * nc / nc.sum()})
        df.index.name = "n_cams"
        parts += ["Cameras per point:", "", markdown_table(df, "{:.1f}"), "",
                  "Reprojection residual of each camera's used blobs against the 3D points "
                  "(per axis):", "", markdown_table(fig.reprojection),
                  "", f"Median point RMS {fig.median_rms_px:.3f} px.", ""]
    return parts


def _tracks_section(run) -> list[str]:
    s = run.figures.tracks
    parts = [SECTIONS[4], ""]
    if not s["tracks"]:
        return parts + [f"No tracks ({s['untracked']} points in none): `take.c3d` not written.", ""]
    return parts + [
        f"{s['tracks']} tracks at {run.fps:g} Hz, spanning {s['length_min']} to {s['length_max']} "
        f"frames (median {s['length_median']:.0f}; median {s['measured_median']:.0f} measured points "
        f"a track). {s['untracked']} points left in no track (too short). {s['gaps']} gaps filled "
        f"by interpolation ({s['filled']} points).", ""]


def _truth_section(run) -> list[str]:
    parts = [SECTIONS[5], ""]
    if not run.take.has_truth:
        return parts + ["The take has no ground truth (not simulated).", ""]
    if run.detection_truth is not None:
        cols = ["found", "missed", "spurious", "rms_px_unoccluded", "median_px_unoccluded",
                "p90_px_unoccluded", "rms_px_occluded"]
        parts += ["2D: each estimator's centres against the simulator's true marker centres "
                  "(Hungarian matching per image within 3 px; RMS per axis).", "",
                  markdown_table(run.detection_truth[cols], "{:.4f}"), ""]
    s = run.summary
    if s is not None:
        parts += [f"3D: {s.markers} marker positions were detected in 2 or more cameras; "
                  f"{100 * s.reconstructed:.2f}% were reconstructed. {100 * s.ghosts:.2f}% of the "
                  f"{s.n_points} measured points match no marker (ghosts). Error: RMS {s.rms_mm:.3f} mm "
                  f"(markers seen by 3+ cameras: {s.rms_mm_3plus:.3f} mm), median {s.median_mm:.3f} mm, "
                  f"95th percentile {s.p95_mm:.3f} mm.", ""]
    return parts


def summary_table(run) -> str:
    """The report's opening table (measure, value), also fit to print."""
    fig = run.figures
    n_frames = fig.n_frames
    rows = [("blobs per image (mean)", f"{fig.blobs / max(n_frames * len(fig.cameras), 1):.1f}"),
            ("3D points per frame (mean)", f"{fig.measured / max(n_frames, 1):.1f}")]
    if fig.measured:
        rep = fig.reprojection["rms_px"]
        if rep.notna().any():
            rows.append(("reprojection RMS, worst camera", f"{rep.max():.3f} px ({rep.idxmax()})"))
        rows.append(("cameras per point (mean)", f"{fig.n_cams_mean:.2f}"))
    t = fig.tracks
    rows.append(("tracks / points filled", f"{t['tracks']} / {t['filled']}"))
    s = run.summary
    if s is not None:
        rows += [("truth: markers reconstructed (seen by 2+ cameras)", f"{100 * s.reconstructed:.1f}%"),
                 ("truth: ghost points", f"{100 * s.ghosts:.2f}%"),
                 ("truth: 3D error median / RMS", f"{s.median_mm:.3f} mm / {s.rms_mm:.3f} mm")]
    return measure_table(rows)


def report_markdown(run) -> str:
    """The text of the run's ``report.md``."""
    take = run.take
    name = Path(take.path).name
    scene = take.manifest.get("scene") or "not simulated"
    parts = [f"# Report of take {name}", "",
             f"Made by `mocap run` (mocap-suite {__version__}): take `{take.path}` ({scene}), "
             f"{len(take.cameras)} cameras, "
             f"{len(take.frames)} frames at {run.fps:g} Hz; estimator `{run.estimator}`.", "",
             "## Summary", "", summary_table(run), ""]
    parts += _calibration_section(run)
    fig = run.figures
    judge = fig.judge
    parts += [SECTIONS[2], "",
              f"{fig.blobs} blobs in {len(take.frames) * len(take.cameras)} images (`{run.estimator}`; "
              f"`occluded_pct`: blobs `{judge}` judged partly hidden).", "",
              markdown_table(fig.detections, "{:.2f}"), ""]
    parts += _points_section(run) + _tracks_section(run) + _truth_section(run)
    parts += [SECTIONS[6], "", "| stage | s |", "|---|---|"]
    parts += [f"| {k} | {v:.1f} |" for k, v in run.timer.seconds.items()]
    parts += ["", "## Files", "", "`detections.parquet` (the blobs), `points.parquet` (3D points with "
              "tracks), `observations.parquet` (the blobs each point used), `take.c3d` (the tracks, mm), "
              "`recording.rrd` (open with `mocap view`)"
              + (", `calibration.toml` and `calibration_report.md`" if run.calibration is not None else "")
              + ".", ""]
    return "\n".join(parts)
