"""The calibration report: a certificate (PASS/FAIL per tolerance), the cameras, and four figures.

:func:`write_report` (and ``mocap calibrate``, through
:func:`studio.outputs.calibration_files`) writes, beside the calibration and
named after it (``cal.toml`` -> ``cal_report.md``):

- ``<report>_coverage.png``: each camera's image area, wand markers per cell;
- ``<report>_residuals.png``: each camera's histogram of reprojection residuals;
- ``<report>_wand_length.png``: the wand length of every frame, from
  independently triangulated markers (needs the wand's offsets);
- ``<report>_volume.png``: the wand's positions seen from above and from the
  side, with the cameras (3D coverage of the volume).

The certificate's lines are :mod:`calib.certificate`'s.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from calib.calibrate import CalibrationReport, triangulate_wand
from calib.certificate import (
    CertificateTolerances,
    certify,
    coverage_warnings,
    suite_version,
    today_utc,
    verdict,
)
from calib.rig import Rig
from mocap.files import write_atomic
from mocap.markdown import markdown_table

__all__ = ["FIGURES", "coverage_figure", "figure_names", "report_figures", "report_markdown",
           "residual_figure", "residual_histograms", "volume_figure", "wand_length_figure", "wand_lengths_mm",
           "write_report"]

FIGURES = ("coverage", "residuals", "wand_length", "volume")
"""The report's figures, in order: ``<report stem>_<name>.png``."""


def figure_names(report_path: str | os.PathLike) -> dict[str, Path]:
    """The figure files of a report: ``cal_report.md`` -> ``cal_report_<name>.png`` for :data:`FIGURES`."""
    p = Path(report_path)
    return {k: p.with_name(f"{p.stem}_{k}.png") for k in FIGURES}


# ---------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    _plt().close(fig)
    return buf.getvalue()


def _placeholder(title: str, why: str) -> bytes:
    """A figure saying why it has nothing to show."""
    fig, ax = _plt().subplots(figsize=(6, 2))
    ax.axis("off")
    ax.text(0.5, 0.5, why, ha="center", va="center", wrap=True)
    fig.suptitle(title)
    return _png(fig)


def _grid(n: int, w: float = 3.2, h: float = 2.8):
    cols = min(4, max(n, 1))
    rows = int(np.ceil(max(n, 1) / cols))
    fig, axes = _plt().subplots(rows, cols, figsize=(w * cols, h * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    return fig, axes.ravel()[:n]


def coverage_figure(report: CalibrationReport) -> bytes:
    """PNG of each camera's image area: observed wand markers per grid cell."""
    cov = report.coverage
    fig, axes = _grid(len(cov.cameras))
    vmax = max(1, int(cov.occupancy.max()))
    im = None
    for k, ax in enumerate(axes):
        w, h = cov.sizes[k] if cov.sizes else cov.grid
        im = ax.imshow(cov.occupancy[k], cmap="viridis", vmin=0, vmax=vmax, extent=(0, w, h, 0))
        ax.set_title(f"{cov.cameras[k]}: {100 * cov.area_fraction[k]:.0f}% covered", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    if im is not None:
        fig.colorbar(im, ax=list(axes), shrink=0.8, label="wand markers per cell")
    fig.suptitle("Wand coverage of each camera's image")
    return _png(fig)


def _inlier_residuals(report: CalibrationReport) -> dict[str, np.ndarray]:
    """Each calibrated camera's inlier residual norms, px (empty without the adjustment's result)."""
    b = report.bundle
    if b is None:
        return {}
    r = np.linalg.norm(b.residuals_px, axis=-1)
    ok = np.isfinite(r) & ~b.outliers
    return {c.name: r[k][ok[k]] for k, c in enumerate(b.cameras)}


def residual_figure(report: CalibrationReport, max_rms_px: float | None = None) -> bytes:
    """PNG: a histogram of each camera's reprojection residuals (inliers, px), its RMS marked."""
    res = _inlier_residuals(report)
    if not res:
        return _placeholder("Reprojection residuals of each camera",
                            "no bundle-adjustment residuals in this report")
    return residual_histograms(res, max_rms_px, "obs.")


def residual_histograms(residuals_px: dict[str, np.ndarray], max_rms_px: float | None = None,
                        unit: str = "obs.") -> bytes:
    """PNG: a histogram a camera of residual norms, its RMS and the tolerance marked.

    Parameters
    ----------
    residuals_px : dict of str to (n,) float
        Each camera's residual norms, px (some may be empty).
    max_rms_px : float, optional
        The tolerance drawn where it falls inside the range.
    unit : str
        What a residual is, for the panels' titles (``"obs."``, ``"corners"``).
    """
    title = "Reprojection residuals of each camera"
    res = {c: np.asarray(r, np.float64) for c, r in residuals_px.items()}
    if not any(len(r) for r in res.values()):
        return _placeholder(title, "no residuals in this report")
    fig, axes = _grid(len(res))
    hi = max(float(np.percentile(np.concatenate([r for r in res.values() if len(r)]), 99.5)), 1e-6)
    for ax, (name, r) in zip(axes, res.items()):
        ax.hist(r, bins=40, range=(0, hi), color="tab:blue")
        rms = float(np.sqrt(np.mean(r ** 2))) if len(r) else np.nan
        ax.axvline(rms, color="k", lw=1, label="RMS")
        if max_rms_px is not None and max_rms_px <= hi:
            ax.axvline(max_rms_px, color="tab:red", ls="--", lw=1, label="tolerance")
        ax.set_title(f"{name}: RMS {rms:.3f} px, {len(r)} {unit}", fontsize=9)
        ax.set_xlabel("residual (px)", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return _png(fig)


def wand_lengths_mm(report: CalibrationReport, offsets_m: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The wand's length error in each frame, from its end markers triangulated independently.

    The observations are the adjusted model's projections plus the residuals
    (outliers left out), triangulated without the rigid wand, as
    :attr:`CalibrationReport.wand_length_mm` measures them.

    Parameters
    ----------
    report : CalibrationReport
        With its adjustment's result (``bundle``).
    offsets_m : (n_markers,) float
        The wand's marker offsets, metres.

    Returns
    -------
    frames : (n,) int
        Wand frame positions (in the calibration's wand frames).
    error_mm : (n,) float
        Measured minus given length, mm.
    """
    from calib.bundle import wand_markers

    b = report.bundle
    off = np.asarray(offsets_m, dtype=np.float64)
    X = wand_markers(off, b.world_from_wand)  # (n_frames, n_markers, 3)
    n_f, n_m = X.shape[:2]
    pred = np.stack([c.project(X.reshape(-1, 3)).reshape(n_f, n_m, 2) for c in b.cameras])
    obs = np.where(b.outliers[..., None], np.nan, pred + b.residuals_px)
    T = triangulate_wand(obs, list(b.cameras))
    L = np.linalg.norm(T[:, -1] - T[:, 0], axis=1)
    ok = np.isfinite(L)
    return np.flatnonzero(ok), 1e3 * (L[ok] - (off[-1] - off[0]))


def wand_length_figure(report: CalibrationReport, offsets_m: Sequence[float] | None = None,
                       max_std_mm: float | None = None) -> bytes:
    """PNG: the wand's length error over the take (mm per frame), its mean and std bands."""
    title = "Wand length over time (independently triangulated end markers)"
    if report.bundle is None or offsets_m is None:
        return _placeholder(title, "not drawn: " + ("no bundle-adjustment result in this report"
                                                    if report.bundle is None else
                                                    "the wand's marker offsets were not given"))
    frames, err = wand_lengths_mm(report, offsets_m)
    if not len(err):
        return _placeholder(title, "no frame with both end markers seen by two cameras")
    fig, ax = _plt().subplots(figsize=(9, 3.2))
    ax.plot(frames, err, ".", ms=2, color="tab:blue")
    m, s = float(err.mean()), float(err.std(ddof=1)) if len(err) > 1 else 0.0
    ax.axhline(m, color="k", lw=1, label=f"mean {m:+.3f} mm")
    ax.axhspan(m - s, m + s, color="tab:blue", alpha=0.15, label=f"std {s:.3f} mm")
    if max_std_mm is not None:
        for sgn in (-1, 1):
            ax.axhline(m + sgn * max_std_mm, color="tab:red", ls="--", lw=1,
                       label="tolerance (std)" if sgn > 0 else None)
    ax.set_xlabel("wand frame")
    ax.set_ylabel("length error (mm)")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def _to_rig_frame(report: CalibrationReport, rig: Rig):
    """A (3, 3), b (3,) with X_rig = A X_adjusted + b (the floor alignment after the adjustment)."""
    for c in report.bundle.cameras:
        if c.name in rig:
            n = rig[c.name]
            return n.R.T @ c.R, n.R.T @ (c.t - n.t)
    return np.eye(3), np.zeros(3)


def volume_figure(report: CalibrationReport, rig: Rig) -> bytes:
    """PNG: the wand's centre in every frame from above (x, y) and from the side (x, z), with the cameras."""
    title = "3D coverage of the volume: the wand's positions and the cameras"
    if report.bundle is None:
        return _placeholder(title, "no bundle-adjustment result in this report")
    A, b = _to_rig_frame(report, rig)
    T = report.bundle.world_from_wand
    P = T[:, :3, 3]
    P = P[np.all(np.isfinite(P), axis=1)] @ A.T + b
    C = rig.centers()
    axis = np.stack([c.R[2] for c in rig])  # optical axes in the world
    fig, axes = _plt().subplots(1, 2, figsize=(11, 4.8))
    for ax, (i, j, name) in zip(axes, [(0, 1, "from above (x, y)"), (0, 2, "from the side (x, z)")]):
        ax.plot(P[:, i], P[:, j], ".", ms=1.5, alpha=0.5, color="tab:blue", label="wand centre")
        ax.plot(C[:, i], C[:, j], "^", color="tab:red", label="camera")
        span = max(np.ptp(np.concatenate([P[:, i], C[:, i]])), 1e-3) * 0.08
        for c, a, cam in zip(C, axis, rig):
            ax.annotate("", (c[i] + span * a[i], c[j] + span * a[j]), (c[i], c[j]),
                        arrowprops={"arrowstyle": "->", "color": "tab:red"})
            ax.annotate(cam.name, (c[i], c[j]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{'xyz'[i]} (m)")
        ax.set_ylabel(f"{'xyz'[j]} (m)")
        ax.set_title(name, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return _png(fig)


def report_figures(report: CalibrationReport, rig: Rig, *, wand_offsets_m: Sequence[float] | None = None,
                   tolerances: CertificateTolerances | None = None) -> dict[str, bytes]:
    """Every figure of the report (:data:`FIGURES`) as PNG bytes."""
    tol = tolerances if tolerances is not None else CertificateTolerances()
    return {"coverage": coverage_figure(report),
            "residuals": residual_figure(report, tol.max_rms_px),
            "wand_length": wand_length_figure(report, wand_offsets_m, tol.max_wand_length_std_mm),
            "volume": volume_figure(report, rig)}


# ---------------------------------------------------------------------- the text
def _certificate(report: CalibrationReport, rig: Rig, tol: CertificateTolerances,
                 date: str | None) -> list[str]:
    checks = certify(report, tol)
    when = date or str(rig.metadata.get("date") or today_utc())
    lines = ["## Certificate", "", f"**{verdict(checks)}** against the stated tolerances", "",
             f"- suite: {suite_version()}", f"- date: {when}",
             f"- tolerances: reprojection RMS <= {tol.max_rms_px:g} px per camera, wand length std <= "
             f"{tol.max_wand_length_std_mm:g} mm, camera centre std <= {tol.max_centre_sigma_mm:g} mm; "
             f"coverage warning below {100 * tol.min_area_fraction:.0f}% of an image", ""]
    lines += [f"- {c.line()}" for c in checks]
    cov = coverage_warnings(report, tol)
    if cov:
        lines += [""] + [f"- WARNING {w}" for w in cov]
    return lines + [""]


def _camera_table(report: CalibrationReport, rig: Rig) -> str:
    rows = []
    for c in rig:
        K, d, ctr = c.K, c.dist, c.center
        rows.append({"camera": c.name, "RMS (px)": f"{report.rms_px.get(c.name, np.nan):.4f}",
                     "centre sigma (mm)": f"{report.centre_sigma_mm.get(c.name, np.nan):.3f}",
                     "outliers": int(report.outliers.get(c.name, 0)),
                     "fx (px)": f"{K[0, 0]:.2f}", "fy (px)": f"{K[1, 1]:.2f}", "cx (px)": f"{K[0, 2]:.2f}",
                     "cy (px)": f"{K[1, 2]:.2f}", "k1": f"{d[0]:.5f}", "k2": f"{d[1]:.5f}",
                     "p1": f"{d[2]:.6f}", "p2": f"{d[3]:.6f}", "k3": f"{d[4]:.5f}",
                     "centre (m)": f"({ctr[0]:.3f}, {ctr[1]:.3f}, {ctr[2]:.3f})"})
    return markdown_table(pd.DataFrame(rows).set_index("camera"))


def _coverage_tables(report: CalibrationReport) -> list[str]:
    t = report.coverage.table()
    t = pd.DataFrame({"whole-wand frames": t.whole_frames.astype(int), "partial frames":
                      t.partial_frames.astype(int), "best pair": t.best_pair,
                      "image area covered (%)": t.area_covered_pct.astype(float)}, index=t.index)
    t.index.name = "camera"
    cams = list(report.coverage.cameras)
    pairs = pd.DataFrame(np.asarray(report.coverage.pairs, dtype=np.int64), index=pd.Index(cams, name=""),
                         columns=cams)
    return [markdown_table(t, floatfmt="{:.0f}"), "", "Frames where both cameras see the whole wand:", "",
            markdown_table(pairs)]


def report_markdown(report: CalibrationReport, rig: Rig, figure_name: str | None = None, *,
                    figures: Mapping[str, str] | None = None,
                    tolerances: CertificateTolerances | None = None, date: str | None = None) -> str:
    """The report's Markdown text: the certificate, the calibration's figures and tables.

    Parameters
    ----------
    figure_name : str, optional
        File name of the coverage figure (when ``figures`` does not give it).
    figures : mapping of str to str, optional
        File names of the figures by :data:`FIGURES` name, linked from the text.
    tolerances : CertificateTolerances, optional
    date : str, optional
        The certificate's date (default: the calibration's ``[metadata]`` date, else now).
    """
    tol = tolerances if tolerances is not None else CertificateTolerances()
    figs = dict(figures or {})
    if figure_name and "coverage" not in figs:
        figs["coverage"] = figure_name
    lines = ["# Calibration report", ""] + _certificate(report, rig, tol, date)
    mean, std, n = report.wand_length_mm
    lines += ["## Summary", "",
              f"- cameras calibrated: {len(report.cameras)} ({', '.join(report.cameras)})",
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
    lines += ["## Cameras", "", _camera_table(report, rig), "", "## Coverage", ""]
    lines += _coverage_tables(report)
    titles = {"coverage": "coverage of each camera's image", "residuals": "residual histograms",
              "wand_length": "wand length over time", "volume": "3D coverage of the volume"}
    if figs:
        lines += ["", "## Figures", ""]
        lines += [f"![{titles[k]}]({figs[k]})" for k in FIGURES if k in figs]
    if report.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in report.notes]
    return "\n".join(lines) + "\n"


def write_report(report: CalibrationReport, rig: Rig, path: str | os.PathLike, *,
                 wand_offsets_m: Sequence[float] | None = None,
                 tolerances: CertificateTolerances | None = None) -> Path:
    """Write the Markdown report and its figures (:func:`figure_names`) atomically.

    Returns
    -------
    Path
        The Markdown file written.
    """
    path = Path(path)
    names = figure_names(path)
    for k, data in report_figures(report, rig, wand_offsets_m=wand_offsets_m, tolerances=tolerances).items():
        write_atomic(names[k], data)
    text = report_markdown(report, rig, figures={k: p.name for k, p in names.items()}, tolerances=tolerances)
    write_atomic(path, text.encode("utf-8"))
    return path
