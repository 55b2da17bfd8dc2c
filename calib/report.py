"""The calibration report: ``calibration_report.md`` with a coverage figure, written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from calib.calibrate import CalibrationReport
from calib.rig import Rig
from mocap.files import write_atomic

__all__ = ["coverage_figure", "report_markdown", "write_report"]


def coverage_figure(report: CalibrationReport) -> bytes:
    """PNG of each camera's image area: observed wand markers per grid cell."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cov = report.coverage
    n = len(cov.cameras)
    cols = min(4, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    vmax = max(1, int(cov.occupancy.max()))
    for k, ax in enumerate(axes.ravel()):
        if k >= n:
            ax.axis("off")
            continue
        w, h = cov.sizes[k] if cov.sizes else cov.grid
        im = ax.imshow(cov.occupancy[k], cmap="viridis", vmin=0, vmax=vmax, extent=(0, w, h, 0))
        ax.set_title(f"{cov.cameras[k]}: {100 * cov.area_fraction[k]:.0f}% covered", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="wand markers per cell")
    fig.suptitle("Wand coverage of each camera's image")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def report_markdown(report: CalibrationReport, rig: Rig, figure_name: str | None = None) -> str:
    """The report's Markdown text."""
    lines = ["# Calibration report", ""]
    mean, std, n = report.wand_length_mm
    lines += [f"- cameras calibrated: {len(report.cameras)} ({', '.join(report.cameras)})",
              f"- wand frames used: {report.frames_used}",
              f"- wand length of independently triangulated markers: error {mean:+.3f} mm, "
              f"std {std:.3f} mm ({n} frames)",
              f"- rigid-wand fit ratio: {report.wand_fit_ratio:.3f} (about 1 when the wand is the "
              "one given)",
              f"- conditioning of the wand motion (thinnest / widest spread): {report.conditioning:.3f}",
              "- time: " + ", ".join(f"{k} {v:.1f} s" for k, v in report.time_s.items()), ""]
    if report.floor:
        f = report.floor
        lines += [f"- floor from the L-frame: fit {f['fit_rms_mm']:.2f} mm RMS, size ratio "
                  f"{f['scale']:.5f}, lowest camera {f['lowest_camera_m']:.2f} m", ""]
    else:
        lines += ["- floor: **not set** (world frame = first camera's)", ""]
    if report.warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in report.warnings] + [""]
    if report.excluded:
        lines += ["## Cameras not calibrated", ""] + [f"- {k}: {v}" for k, v in
                                                      report.excluded.items()] + [""]
    lines += ["## Cameras", "",
              "| camera | RMS (px) | centre sigma (mm) | outliers | fx (px) | fy (px) | cx (px) | "
              "cy (px) | k1 | k2 | p1 | p2 | k3 | centre (m) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in rig:
        K, d, ctr = c.K, c.dist, c.center
        lines.append(
            f"| {c.name} | {report.rms_px.get(c.name, np.nan):.4f} | "
            f"{report.centre_sigma_mm.get(c.name, np.nan):.3f} | {report.outliers.get(c.name, 0)} | "
            f"{K[0, 0]:.2f} | {K[1, 1]:.2f} | {K[0, 2]:.2f} | {K[1, 2]:.2f} | {d[0]:.5f} | "
            f"{d[1]:.5f} | {d[2]:.6f} | {d[3]:.6f} | {d[4]:.5f} | "
            f"({ctr[0]:.3f}, {ctr[1]:.3f}, {ctr[2]:.3f}) |")
    lines += ["", "## Coverage", "", "| camera | whole-wand frames | partial frames | best pair | "
              "image area covered (%) |", "|---|---|---|---|---|"]
    for cam, row in report.coverage.table().iterrows():
        lines.append(f"| {cam} | {row.whole_frames} | {row.partial_frames} | {row.best_pair} | "
                     f"{row.area_covered_pct:.0f} |")
    cams = report.coverage.cameras
    lines += ["", "Frames where both cameras see the whole wand:", "",
              "| | " + " | ".join(cams) + " |", "|---" * (len(cams) + 1) + "|"]
    for i, a in enumerate(cams):
        lines.append(f"| {a} | " + " | ".join(str(int(v)) for v in report.coverage.pairs[i]) + " |")
    if figure_name:
        lines += ["", f"![coverage]({figure_name})"]
    if report.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in report.notes]
    return "\n".join(lines) + "\n"


def write_report(report: CalibrationReport, rig: Rig, path: str | os.PathLike) -> Path:
    """Write the Markdown report and its coverage figure (``<stem>_coverage.png``) atomically.

    Returns
    -------
    Path
        The Markdown file written.
    """
    path = Path(path)
    fig = path.with_name(f"{path.stem}_coverage.png")
    write_atomic(fig, coverage_figure(report))
    write_atomic(path, report_markdown(report, rig, fig.name).encode("utf-8"))
    return path
