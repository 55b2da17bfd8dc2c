"""The board calibration's report: a certificate (PASS/FAIL per tolerance), the cameras, four figures.

:func:`write_board_report` (and ``mocap calibrate --board``) writes, beside the
calibration and named after it (``cal.toml`` -> ``cal_report.md``):

- ``<report>_coverage.png``: each camera's image area, board corners per cell;
- ``<report>_residuals.png``: each camera's histogram of reprojection residuals;
- ``<report>_spacing.png``: the error of the board's corner spacing in every
  frame, from corners triangulated independently (two cameras or more) with
  the calibration -- the board's square length plays the wand length's part;
- ``<report>_volume.png``: the triangulated corners seen from above and from
  the side, with the cameras (3D coverage of the volume).

The certificate checks every camera's reprojection RMS, the standard deviation
of the triangulated corner spacing (``max_board_spacing_std_mm``) and every
camera centre's standard deviation against :class:`calib.certificate.CertificateTolerances`,
and warns for a camera whose image the corners covered poorly.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

from calib.board import Charuco, Chessboard
from calib.board_bundle import BoardCalibrationReport
from calib.board_corners import board_object_points
from calib.certificate import CertificateTolerances, Check, suite_version, today_utc, verdict
from calib.report import _grid, _placeholder, _plt, _png, residual_histograms
from calib.rig import Rig
from mocap.files import write_atomic
from mocap.markdown import markdown_table

__all__ = ["BOARD_FIGURES", "board_coverage", "board_figure_names", "board_report_markdown",
           "certify_board", "corner_spacing_mm", "triangulate_corners", "write_board_report"]

BOARD_FIGURES = ("coverage", "residuals", "spacing", "volume")
"""The board report's figures, in order: ``<report stem>_<name>.png``."""

_GRID = (8, 8)  # coverage cells across, down


def board_figure_names(report_path: str | os.PathLike) -> dict[str, Path]:
    """``cal_report.md`` -> ``cal_report_<name>.png`` for :data:`BOARD_FIGURES`."""
    p = Path(report_path)
    return {k: p.with_name(f"{p.stem}_{k}.png") for k in BOARD_FIGURES}


def triangulate_corners(rig: Rig, corners: pd.DataFrame) -> pd.DataFrame:
    """Each corner of each frame triangulated from every camera that sees it (linear, undistorted).

    Parameters
    ----------
    rig : Rig
        The calibration.
    corners : pandas.DataFrame
        The corners table (``frame, camera, corner_id, x, y``; px).

    Returns
    -------
    pandas.DataFrame
        Columns ``frame``, ``corner_id``, ``n_cameras`` (int) and ``X``,
        ``Y``, ``Z`` (float, metres, the rig's world) of the corners seen by
        two cameras or more.
    """
    from calib.initialise import triangulate_normalised

    names = [c.name for c in rig]
    df = corners[corners["camera"].astype(str).isin(names)]
    keys = df[["frame", "corner_id"]].drop_duplicates().sort_values(["frame", "corner_id"])
    index = pd.MultiIndex.from_frame(keys)
    xn = np.full((len(names), len(index), 2), np.nan)
    for k, cam in enumerate(rig):
        g = df[df["camera"].astype(str) == cam.name]
        if len(g):
            pos = index.get_indexer(pd.MultiIndex.from_frame(g[["frame", "corner_id"]]))
            xn[k, pos] = cam.undistort_points(g[["x", "y"]].to_numpy(np.float64), normalized=True)
    R = np.stack([c.R for c in rig])
    t = np.stack([c.t for c in rig])
    X = triangulate_normalised(R, t, xn) if len(index) else np.zeros((0, 3))
    n_cam = np.isfinite(xn[..., 0]).sum(axis=0)
    out = keys.reset_index(drop=True).assign(n_cameras=n_cam, X=X[:, 0], Y=X[:, 1], Z=X[:, 2])
    return out[out["n_cameras"] >= 2].reset_index(drop=True)


def _neighbour_pairs(board: Chessboard | Charuco) -> np.ndarray:
    """(n_pairs, 2) int: corner ids one square apart."""
    P = board_object_points(board)
    d = np.linalg.norm(P[:, None] - P[None], axis=2)
    i, j = np.nonzero(np.triu(np.abs(d - board.square_m) < 1e-6 * board.square_m, 1))
    return np.stack([i, j], axis=1)


def corner_spacing_mm(points: pd.DataFrame, board: Chessboard | Charuco) -> pd.DataFrame:
    """The error of every triangulated neighbour spacing against the board's square.

    Parameters
    ----------
    points : pandas.DataFrame
        :func:`triangulate_corners`'s table.
    board : Chessboard or Charuco

    Returns
    -------
    pandas.DataFrame
        Columns ``frame`` (int) and ``error_mm`` (float: distance of two
        corners one square apart minus the square, mm), one row per pair of
        neighbours both triangulated in a frame.
    """
    pairs = _neighbour_pairs(board)
    rows = []
    for f, g in points.groupby("frame", sort=True):
        pos = dict(zip(g["corner_id"].to_numpy(), g[["X", "Y", "Z"]].to_numpy()))
        for i, j in pairs:
            if i in pos and j in pos:
                rows.append((int(f), 1e3 * (np.linalg.norm(pos[i] - pos[j]) - board.square_m)))
    return pd.DataFrame(rows, columns=["frame", "error_mm"]).astype({"frame": np.int64})


def board_coverage(rig: Rig, corners: pd.DataFrame, grid: tuple[int, int] = _GRID
                   ) -> dict[str, tuple[np.ndarray, float]]:
    """Each camera's corners per cell of a grid over its image.

    Returns
    -------
    dict of str to (occupancy (grid[1], grid[0]) int, fraction float)
        Corners per cell, and the fraction of the cells holding one or more.
    """
    gx, gy = grid
    out = {}
    for cam in rig:
        uv = corners.loc[corners["camera"].astype(str) == cam.name, ["x", "y"]].to_numpy(np.float64)
        w, h = cam.size
        occ = np.zeros((gy, gx), np.int64)
        if len(uv):
            cx = np.clip((uv[:, 0] * gx // w).astype(int), 0, gx - 1)
            cy = np.clip((uv[:, 1] * gy // h).astype(int), 0, gy - 1)
            np.add.at(occ, (cy, cx), 1)
        out[cam.name] = (occ, float(np.mean(occ > 0)))
    return out


def certify_board(report: BoardCalibrationReport, spacing_std_mm: float,
                  tolerances: CertificateTolerances | None = None) -> list[Check]:
    """The checks of a board calibration: each camera's RMS, the corner spacing std, each centre std.

    Parameters
    ----------
    report : BoardCalibrationReport
    spacing_std_mm : float
        Standard deviation of the triangulated corner spacing, mm (NaN: not measured).
    tolerances : CertificateTolerances, optional
    """
    tol = tolerances if tolerances is not None else CertificateTolerances()
    checks = [Check("reprojection RMS", c, float(report.rms_px.get(c, np.nan)), tol.max_rms_px, "px")
              for c in report.cameras]
    checks.append(Check("board corner spacing std", "board", float(spacing_std_mm),
                        tol.max_board_spacing_std_mm, "mm"))
    checks += [Check("camera centre std", c, float(report.centre_std_mm.get(c, np.nan)),
                     tol.max_centre_sigma_mm, "mm") for c in report.cameras]
    return checks


# ---------------------------------------------------------------------- figures
def _coverage_figure(cov: dict[str, tuple[np.ndarray, float]], rig: Rig) -> bytes:
    fig, axes = _grid(len(cov))
    vmax = max([1] + [int(o.max()) for o, _ in cov.values()])
    im = None
    for ax, cam in zip(axes, rig):
        occ, frac = cov[cam.name]
        w, h = cam.size
        im = ax.imshow(occ, cmap="viridis", vmin=0, vmax=vmax, extent=(0, w, h, 0))
        ax.set_title(f"{cam.name}: {100 * frac:.0f}% covered", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    if im is not None:
        fig.colorbar(im, ax=list(axes), shrink=0.8, label="board corners per cell")
    fig.suptitle("Board coverage of each camera's image")
    return _png(fig)


def _residual_figure(report: BoardCalibrationReport, max_rms_px: float) -> bytes:
    res = {c: report.residuals_px.get(c, ()) for c in report.cameras}
    return residual_histograms(res, max_rms_px, "corners")


def _spacing_figure(spacing: pd.DataFrame, tol_mm: float) -> bytes:
    title = "Board corner spacing over the take"
    if spacing.empty:
        return _placeholder(title, "no corner seen by two cameras: nothing triangulated")
    fig, ax = _plt().subplots(figsize=(8, 3))
    ax.plot(spacing["frame"], spacing["error_mm"], ".", ms=2, alpha=0.4, color="tab:blue")
    per = spacing.groupby("frame")["error_mm"].median()
    ax.plot(per.index, per.to_numpy(), "-", color="k", lw=1, label="median of the frame")
    for s in (-tol_mm, tol_mm):
        ax.axhline(s, color="tab:red", ls="--", lw=1)
    ax.set_xlabel("frame")
    ax.set_ylabel("spacing - square (mm)")
    ax.legend(fontsize=7)
    ax.set_title(f"{title}: std {spacing['error_mm'].std(ddof=1):.3f} mm over {len(spacing)} pairs",
                 fontsize=9)
    fig.tight_layout()
    return _png(fig)


def _volume_figure(points: pd.DataFrame, rig: Rig) -> bytes:
    title = "3D coverage of the volume by the board"
    if points.empty:
        return _placeholder(title, "no corner seen by two cameras: nothing triangulated")
    X = points[["X", "Y", "Z"]].to_numpy()
    C = np.array([c.center for c in rig])
    fig, (a, b) = _plt().subplots(1, 2, figsize=(10, 4.2))
    for ax, (i, j, li, lj) in zip((a, b), ((0, 1, "x (m)", "y (m)"), (0, 2, "x (m)", "z (m)"))):
        ax.plot(X[:, i], X[:, j], ".", ms=1, alpha=0.3, color="tab:blue")
        ax.plot(C[:, i], C[:, j], "^", color="tab:red")
        for c, p in zip(rig, C):
            ax.annotate(c.name, (p[i], p[j]), fontsize=7)
        ax.set_xlabel(li)
        ax.set_ylabel(lj)
        ax.set_aspect("equal", adjustable="datalim")
    a.set_title("from above", fontsize=9)
    b.set_title("from the side", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    return _png(fig)


# ---------------------------------------------------------------------- the text
def board_report_markdown(report: BoardCalibrationReport, rig: Rig, board: Chessboard | Charuco,
                          corners: pd.DataFrame, *, figures: Mapping[str, str] | None = None,
                          tolerances: CertificateTolerances | None = None, date: str | None = None,
                          board_file: str | None = None) -> str:
    """The board report's Markdown: the certificate, a summary, the cameras, the figures' links.

    Parameters
    ----------
    report : BoardCalibrationReport
    rig : Rig
    board : Chessboard or Charuco
    corners : pandas.DataFrame
        The corners table the calibration used.
    figures : mapping of str to str, optional
        File names of the figures by :data:`BOARD_FIGURES` name.
    tolerances : CertificateTolerances, optional
    date : str, optional
        Default now (UTC).
    board_file : str, optional
        The board file's name, for the summary.
    """
    tol = tolerances if tolerances is not None else CertificateTolerances()
    points = triangulate_corners(rig, corners)
    spacing = corner_spacing_mm(points, board)
    e = spacing["error_mm"].to_numpy()
    std = float(np.std(e, ddof=1)) if len(e) > 1 else float("nan")
    checks = certify_board(report, std, tol)
    cov = board_coverage(rig, corners)
    lines = ["# Board calibration report", "", "## Certificate", "",
             f"**{verdict(checks)}** against the stated tolerances", "",
             f"- suite: {suite_version()}", f"- date: {date or today_utc()}",
             f"- tolerances: reprojection RMS <= {tol.max_rms_px:g} px per camera, board corner "
             f"spacing std <= {tol.max_board_spacing_std_mm:g} mm, camera centre std <= "
             f"{tol.max_centre_sigma_mm:g} mm; coverage warning below "
             f"{100 * tol.min_area_fraction:.0f}% of an image", ""]
    lines += [f"- {c.line()}" for c in checks]
    poor = [f"camera {n}'s image is poorly covered: the board's corners were seen in "
            f"{100 * f:.0f}% of its {_GRID[0]} x {_GRID[1]} cells (warning below "
            f"{100 * tol.min_area_fraction:.0f}%); its lens model is extrapolated near the edges: "
            "show the board where that camera sees the image's borders"
            for n, (_, f) in cov.items() if f < tol.min_area_fraction]
    if poor:
        lines += [""] + [f"- WARNING {w}" for w in poor]
    kind = (f"ChArUco {board.squares[0]} x {board.squares[1]} squares, {board.dictionary}"
            if isinstance(board, Charuco) else
            f"chessboard {board.inner_corners[0]} x {board.inner_corners[1]} inner corners")
    lines += ["", "## Summary", "",
              f"- board: {kind}, square {1e3 * board.square_m:g} mm"
              + (f" ({board_file})" if board_file else ""),
              f"- world: {report.world or 'board frame ' + str(report.world_frame)}",
              f"- frames used: {report.frames_used}; residual noise (robust) {report.noise_px:.4f} px",
              f"- corner spacing of independently triangulated corners: error "
              f"{np.mean(e) if len(e) else np.nan:+.3f} mm, std {std:.3f} mm ({len(e)} neighbour pairs "
              f"in {spacing['frame'].nunique()} frames)",
              f"- time: {report.time_s:.1f} s, {report.iterations} iterations", ""]
    if report.warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in report.warnings] + [""]
    rows = []
    for c in rig:
        n = c.name
        K, d, ctr = c.K, c.dist, c.center
        rows.append({"camera": n, "views": report.n_views[n], "corners": report.n_corners[n],
                     "outliers": report.outliers[n], "RMS (px)": f"{report.rms_px[n]:.4f}",
                     "centre std (mm)": f"{report.centre_std_mm[n]:.3f}",
                     "rotation std (deg)": f"{report.rotation_std_deg.get(n, np.nan):.4f}",
                     "image covered (%)": f"{100 * cov[n][1]:.0f}",
                     "fx (px)": f"{K[0, 0]:.2f}", "fy (px)": f"{K[1, 1]:.2f}", "cx (px)": f"{K[0, 2]:.2f}",
                     "cy (px)": f"{K[1, 2]:.2f}", "k1": f"{d[0]:.5f}", "k2": f"{d[1]:.5f}",
                     "p1": f"{d[2]:.6f}", "p2": f"{d[3]:.6f}", "k3": f"{d[4]:.5f}",
                     "centre (m)": f"({ctr[0]:.3f}, {ctr[1]:.3f}, {ctr[2]:.3f})"})
    lines += ["## Cameras", "", markdown_table(pd.DataFrame(rows).set_index("camera"))]
    titles = {"coverage": "coverage of each camera's image", "residuals": "residual histograms",
              "spacing": "board corner spacing over the take", "volume": "3D coverage of the volume"}
    figs = dict(figures or {})
    if figs:
        lines += ["", "## Figures", ""] + [f"![{titles[k]}]({figs[k]})" for k in BOARD_FIGURES
                                           if k in figs]
    return "\n".join(lines) + "\n"


def write_board_report(report: BoardCalibrationReport, rig: Rig, board: Chessboard | Charuco,
                       corners: pd.DataFrame, path: str | os.PathLike, *,
                       tolerances: CertificateTolerances | None = None,
                       board_file: str | None = None) -> Path:
    """Write the Markdown report and its figures (:func:`board_figure_names`) atomically.

    Returns
    -------
    Path
        The Markdown file written.
    """
    tol = tolerances if tolerances is not None else CertificateTolerances()
    path = Path(path)
    names = board_figure_names(path)
    points = triangulate_corners(rig, corners)
    figs = {"coverage": _coverage_figure(board_coverage(rig, corners), rig),
            "residuals": _residual_figure(report, tol.max_rms_px),
            "spacing": _spacing_figure(corner_spacing_mm(points, board), tol.max_board_spacing_std_mm),
            "volume": _volume_figure(points, rig)}
    for k, data in figs.items():
        write_atomic(names[k], data)
    text = board_report_markdown(report, rig, board, corners, tolerances=tol, board_file=board_file,
                                 figures={k: p.name for k, p in names.items()})
    write_atomic(path, text.encode("utf-8"))
    return path
