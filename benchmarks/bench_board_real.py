"""Board intrinsics on Pose2Sim's real chessboard photos: the suite's defaults beside OpenCV tuned by hand.

Per camera (7 photos, 6 with the board found, 4 x 7 inner corners, 60 mm), a
table that separates the corners from the model:

- the suite: :func:`calib.board_intrinsics.calibrate_intrinsics` with default
  settings (windows scaled to the squares, ``k3`` held unless the
  likelihood-ratio test frees it), then the same corners with OpenCV's
  default model (``k3="free"``);
- OpenCV tuned by hand: ``cornerSubPix`` with an 11 px half-window, then
  ``cv2.calibrateCamera`` with its default model (``k3`` free) on all the
  images, and on the images less camera 4's bent one (image 6, whose edge
  corner an 11 px window leaves 14 px off);
- the cross terms: the suite's solver (likelihood-ratio test) on OpenCV's
  corners, and OpenCV's ``calibrateCamera`` (k3 free) on the suite's corners;
- Qualisys' published focal.

Run: ``python benchmarks/bench_board_real.py`` (about a minute).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from calib.board import Chessboard, Corners, coarse_corners, find_corners
from calib.board_intrinsics import calibrate_from_corners

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "pose2sim" / "intrinsics"
BOARD = Chessboard((4, 7), 0.06)
QUALISYS_FX = {1: 1681, 2: 1674, 3: 1682, 4: 1675}  # published (tests/data/pose2sim/README.md)
CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 0.001)
BENT = {4: 6}  # camera -> image left bent by the 11 px window


def _opencv_corners(imgs) -> list[np.ndarray | None]:
    out = []
    for im in imgs:
        c = coarse_corners(im, BOARD)
        out.append(None if c is None else cv2.cornerSubPix(
            im, c[1].astype(np.float32).reshape(-1, 1, 2), (11, 11), (-1, -1), CRIT).reshape(-1, 2))
    return out


def _calibrate_camera(pts, size, flags=0) -> tuple[float, float]:
    """``cv2.calibrateCamera`` (its default model: k3 free): (fx, RMS)."""
    g = BOARD.object_points()
    rms, K, *_ = cv2.calibrateCamera([g] * len(pts), [p.astype(np.float32).reshape(-1, 1, 2)
                                                      for p in pts], size, None, None, flags=flags)
    return float(K[0, 0]), float(rms)


def _as_corners(pts) -> list[Corners | None]:
    return [None if p is None else Corners(np.arange(len(p)), p.astype(np.float64), False, 0.0, 11)
            for p in pts]


def main() -> None:
    """Print the table (Markdown)."""
    logging.basicConfig(level=logging.ERROR)
    print("| camera | suite fx (std) | RMS | k3 (LRT p) | suite corners, k3 free: fx | RMS | "
          "OpenCV corners, suite solver: fx | OpenCV 11 px, k3 free: fx | RMS | "
          "same, bent image dropped: fx | RMS | Qualisys fx |")
    print("|---" * 12 + "|")
    for cam in (1, 2, 3, 4):
        imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                for p in sorted((DATA / f"int_cam{cam:02d}_img").glob("*.jpg"))]
        size = imgs[0].shape[::-1]
        ours = [find_corners(im, BOARD) for im in imgs]
        est, rep = calibrate_from_corners(ours, size, BOARD, f"cam{cam}")
        free, rep_free = calibrate_from_corners(ours, size, BOARD, f"cam{cam}", k3="free",
                                                reject_factor=np.inf)
        cv = _opencv_corners(imgs)
        cross, _ = calibrate_from_corners(_as_corners(cv), size, BOARD, f"cam{cam}",
                                          reject_factor=np.inf)
        fx_cv, rms_cv = _calibrate_camera([p for p in cv if p is not None], size)
        kept = [p for k, p in enumerate(cv) if p is not None and k != BENT.get(cam)]
        fx_d, rms_d = _calibrate_camera(kept, size)
        p = rep.k3_test[1]
        k3 = f"{est.dist[4]:.2f} (p {p:.1g})" if rep.k3_free else f"held (p {p:.2f})"
        print(f"| {cam} | {est.K[0, 0]:.1f} ({rep.std['fx']:.1f}) | {rep.rms_px:.3f} | {k3} | "
              f"{free.K[0, 0]:.1f} | {rep_free.rms_px:.3f} | {cross.K[0, 0]:.1f} | {fx_cv:.1f} | "
              f"{rms_cv:.3f} | {fx_d:.1f} | {rms_d:.3f} | {QUALISYS_FX[cam]} |")


if __name__ == "__main__":
    main()
