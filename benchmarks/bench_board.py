"""Board calibration of the simulated default studio with a rendered ChArUco board, against the truth.

Usage::

    .venv/bin/python benchmarks/bench_board.py                    # 8 cameras, 300 rendered poses
    .venv/bin/python benchmarks/bench_board.py --frames 40 --cameras 4
    .venv/bin/python benchmarks/bench_board.py --projected 0.03   # true corners + noise (no render)

A ChArUco board (7 x 5 squares of 150 mm, 90 mm markers, DICT_4X4_50) is
waved through the volume (:func:`datasets.board_render.wave_board`), rendered
into every camera with its distortion, blur and noise, its corners detected
(:func:`calib.board_corners`) and the studio calibrated by
:func:`calib.calibrate_board` from focal guesses 3 % off (alternately
high and low), principal points at the image centre and no distortion.
Accuracy is measured after a similarity fit of the camera centres onto the
truth, and also after a fit of the cameras' rotations, as relative rotations,
and in the frame of the board that is the world (see :func:`accuracy`). If
aniposelib imports, its ``CameraGroup.calibrate_rows`` runs on the
same corners in the same process and is measured the same way; without it
that part is skipped.

Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
from scipy.spatial.transform import Rotation

from calib import Camera, Charuco, board_corners, calibrate_board
from datasets.board_render import wave_board
from datasets.rigs import default_studio

BOARD = Charuco((7, 5), 0.15, 0.09)


def guesses(cams: list[Camera], off: float = 0.03) -> list[Camera]:
    """Focal guesses ``off`` away (alternating sign), principal point centred, no distortion."""
    out = []
    for i, c in enumerate(cams):
        f = c.K[0, 0] * (1 + off * (-1) ** i)
        w, h = c.size
        K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
        out.append(Camera(c.name, c.size, K=K))
    return out


def similarity(src: np.ndarray, dst: np.ndarray):
    """Umeyama: ``(s, R, t)`` with ``dst ~ s R src + t``."""
    ms, md = src.mean(0), dst.mean(0)
    U, S, Vt = np.linalg.svd((dst - md).T @ (src - ms))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum((src - ms) ** 2)
    return s, R, md - s * R @ ms


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(R).magnitude()))


def _chordal_mean(Rs) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def accuracy(truth: list[Camera], est: list[Camera], world_from_board: np.ndarray | None = None) -> dict:
    """Per-camera errors against the truth, with the rotations measured three ways.

    ``rot_deg``: after the similarity fit of the centres (the world's rotation
    then carries the centres' errors); ``rot_fit_deg``: after the world
    rotation that best aligns all the cameras' rotations (chordal mean of
    ``R_true^T R_est``), independent of the world's definition;
    ``rel_deg``: the worst relative rotation ``R_i R_j^T`` of each camera to
    any other (no world at all); ``rot_board_deg`` (``world_from_board`` given,
    the true pose of the board whose frame is the estimate's world): the
    rotation of each camera in that board's frame, what a user of "the world
    is the board in frame k" gets.
    """
    ct = np.array([c.center for c in truth])
    ce = np.array([c.center for c in est])
    s, R, t = similarity(ce, ct)
    Q = _chordal_mean([c.R.T @ e.R for c, e in zip(truth, est)])
    rel = [max(_angle_deg((e.R @ f.R.T) @ (c.R @ d.R.T).T)
               for d, f in zip(truth, est) if d.name != c.name) for c, e in zip(truth, est)]
    out = {"centre_mm": 1e3 * np.linalg.norm(s * ce @ R.T + t - ct, axis=1),
           "rot_deg": np.array([_angle_deg(e.R @ R.T @ c.R.T) for c, e in zip(truth, est)]),
           "rot_fit_deg": np.array([_angle_deg(e.R @ Q.T @ c.R.T) for c, e in zip(truth, est)]),
           "rel_deg": np.array(rel),
           "focal_pct": np.array([100 * abs(e.K[0, 0] / c.K[0, 0] - 1) for c, e in zip(truth, est)]),
           "pp_px": np.array([np.hypot(*(e.K[:2, 2] - c.K[:2, 2])) for c, e in zip(truth, est)]),
           "scale": s}
    if world_from_board is not None:
        Rb = world_from_board[:3, :3]
        out["rot_board_deg"] = np.array([_angle_deg(e.R @ (c.R @ Rb).T) for c, e in zip(truth, est)])
    return out


def aniposelib_cameras(cams: list[Camera], corners) -> list[Camera] | str:
    """aniposelib's ``calibrate_rows`` on the same corners, or why it could not run."""
    try:
        from bench_triangulate import _jax_or_stand_in

        _jax_or_stand_in()  # aniposelib 0.8 imports jax for one vmapped SVD
        from aniposelib.boards import CharucoBoard
        from aniposelib.cameras import CameraGroup
    except ImportError:
        return "aniposelib not installed: skipped"
    try:
        board = CharucoBoard(BOARD.squares[0], BOARD.squares[1], square_length=BOARD.square_m,
                             marker_length=BOARD.marker_m, marker_bits=4, dict_size=50)
        group = CameraGroup.from_names([c.name for c in cams])
        for gc, c in zip(group.cameras, cams):
            gc.set_size(c.size)
        rows = []
        for c in cams:
            t = corners[corners.camera == c.name]
            rows.append([{"framenum": (0, int(f)),
                          "corners": g[["x", "y"]].to_numpy(np.float32).reshape(-1, 1, 2),
                          "ids": g["corner_id"].to_numpy(np.int32).reshape(-1, 1)}
                         for f, g in t.groupby("frame")])
        group.calibrate_rows(rows, board, init_intrinsics=True, init_extrinsics=True, verbose=False)
        out = []
        for gc, c in zip(group.cameras, cams):
            R = Rotation.from_rotvec(np.ravel(gc.get_rotation())).as_matrix()
            d = np.zeros(5)
            dd = np.ravel(gc.get_distortions())
            d[:len(dd[:5])] = dd[:5]
            out.append(Camera(c.name, c.size, K=np.asarray(gc.get_camera_matrix(), float), dist=d,
                              R=R, t=np.ravel(gc.get_translation())))
        return out
    except Exception as e:  # a benchmark extra: report, do not stop the run
        return f"aniposelib failed: {type(e).__name__}: {e}"


def table(name: str, acc: dict, names: list[str], extra: dict | None = None) -> str:
    board = "rot_board_deg" in acc
    cols = ["centre (mm)", "rotation, centre fit (deg)", "rotation, rotation fit (deg)",
            "relative rotation (deg)"] + (["rotation in the world board (deg)"] if board else []) + [
            "focal (%)", "principal point (px)"] + (["RMS (px)", "centre std (mm)", "rotation std (deg)"]
                                                   if extra else [])
    keys = ["centre_mm", "rot_deg", "rot_fit_deg", "rel_deg"] + (["rot_board_deg"] if board else []) + [
            "focal_pct", "pp_px"]
    fmt = {"centre_mm": ".3f", "focal_pct": ".4f", "pp_px": ".2f"}
    lines = [f"### {name}", "", "| camera | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for i, n in enumerate(names):
        row = "| " + n + " | " + " | ".join(format(acc[k][i], fmt.get(k, ".4f")) for k in keys) + " |"
        if extra:
            row += (f" {extra['rms'][n]:.3f} | {extra['std'][n]:.3f} | "
                    f"{extra['rot_std'].get(n, np.nan):.4f} |")
        lines.append(row)
    lines.append("| **max** | " + " | ".join(format(acc[k].max(), fmt.get(k, ".4f")) for k in keys)
                 + " |" + (" | | |" if extra else ""))
    lines.append(f"\nscale of the similarity fit: {acc['scale']:.6f}")
    return "\n".join(lines)


def corner_errors(corners, truth) -> str:
    """Detected against true corners: noise, overall bias, and the bias of single corner ids."""
    m = corners.merge(truth, on=["frame", "camera", "corner_id"], suffixes=("", "_t"))
    ex, ey = (m.x - m.x_t).to_numpy(), (m.y - m.y_t).to_numpy()
    e = np.hypot(ex, ey)
    per_id = m.assign(ex=ex, ey=ey).groupby("corner_id")[["ex", "ey"]].median().abs().to_numpy().max()
    return (f"corners detected: {len(corners)} of {len(truth)} visible; error against the truth "
            f"median {np.median(e):.3f} px, RMS {np.sqrt(np.mean(e ** 2)):.3f} px, 95 % "
            f"{np.percentile(e, 95):.3f} px, max {e.max():.3f} px; bias (median x, y) "
            f"{np.median(ex):+.4f}, {np.median(ey):+.4f} px, largest median of one corner id "
            f"{per_id:.4f} px; {100 * np.mean(e > 0.2):.2f} % over 0.2 px")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=8, help="first N cameras of the studio")
    ap.add_argument("--frames", type=int, default=300, help="board poses (300: a one-minute wave "
                    "at 30 Hz, every 6th frame)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tilt", type=float, default=35.0, help="largest random board tilt, degrees")
    ap.add_argument("--supersample", type=int, default=3)
    ap.add_argument("--projected", type=float, default=None,
                    help="skip rendering: true corners plus this Gaussian noise, px")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cams = list(default_studio())[:a.cameras]
    names = [c.name for c in cams]
    t0 = time.perf_counter()
    sc = wave_board(cams, BOARD, a.frames, seed=a.seed, tilt_deg=a.tilt,
                    supersample=a.supersample, render=a.projected is None)
    t_render = time.perf_counter() - t0
    if a.projected is None:
        t0 = time.perf_counter()
        corners = board_corners(sc.images, BOARD)
        t_detect = time.perf_counter() - t0
        det = corner_errors(corners, sc.corners)
    else:
        rng = np.random.default_rng(a.seed)
        corners = sc.corners.copy()
        corners["x"] += rng.normal(0, a.projected, len(corners))
        corners["y"] += rng.normal(0, a.projected, len(corners))
        t_detect, det = 0.0, f"true corners + {a.projected} px Gaussian noise"
    t0 = time.perf_counter()
    rig, rep = calibrate_board(corners, BOARD, guesses(cams))
    t_cal = time.perf_counter() - t0
    print(f"## Board calibration: {a.cameras} cameras, {a.frames} ChArUco poses (seed {a.seed})\n")
    print(f"- {det}")
    print(f"- time: render {t_render:.1f} s, detect {t_detect:.1f} s, calibrate {t_cal:.1f} s")
    print(f"- noise estimate {rep.noise_px:.4f} px, {rep.iterations} iterations, world = board in "
          f"frame {rep.world_frame}, tree {rep.tree}")
    print(f"- warnings: {rep.warnings or 'none'}\n")
    print(table("calibrate_board", accuracy(cams, list(rig), sc.world_from_board[rep.world_frame]), names,
                {"rms": rep.rms_px, "std": rep.centre_std_mm, "rot_std": rep.rotation_std_deg}))
    t0 = time.perf_counter()
    other = aniposelib_cameras(cams, corners)
    if isinstance(other, str):
        print(f"\n### aniposelib\n\n{other}")
    else:
        print("\n" + table(f"aniposelib calibrate_rows ({time.perf_counter() - t0:.1f} s)",
                           accuracy(cams, other), names))


if __name__ == "__main__":
    main()
