"""Board intrinsics on Pose2Sim's real chessboard photos: the suite's defaults beside OpenCV's.

Per camera (7 photos, 4 x 7 inner corners, 60 mm): the suite's
:func:`calib.board_intrinsics.calibrate_intrinsics` with default settings;
OpenCV tuned by hand (``cornerSubPix`` half-window 11 px, the one bad image
of camera 4 dropped); OpenCV's sample default (half-window 5 px, all images);
all with k3 fixed (the suite: unless its likelihood-ratio test frees it), and
Qualisys' published focal. Run: ``python benchmarks/bench_board_real.py``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calib.board import Chessboard, coarse_corners
from calib.board_intrinsics import calibrate_intrinsics

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "pose2sim" / "intrinsics"
BOARD = Chessboard((4, 7), 0.06)
QUALISYS_FX = {1: 1681, 2: 1674, 3: 1682, 4: 1675}  # published (tests/data/pose2sim/README.md)
CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 0.001)


def _opencv(imgs, window, drop=()):
    g = BOARD.object_points()
    pts = []
    for k, im in enumerate(imgs):
        c = coarse_corners(im, BOARD)
        if c is None or k in drop:
            continue
        pts.append(cv2.cornerSubPix(im, c[1].astype(np.float32).reshape(-1, 1, 2), (window, window),
                                    (-1, -1), CRIT))
    rms, K, *_ = cv2.calibrateCamera([g] * len(pts), pts, imgs[0].shape[::-1], None, None,
                                     flags=cv2.CALIB_FIX_K3)
    return K[0, 0], rms


def main() -> None:
    """Print the table (Markdown)."""
    print("| camera | suite fx (std) | suite RMS | rejected | OpenCV 11 px fx | RMS | OpenCV 5 px fx | "
          "RMS | Qualisys fx |")
    print("|---|---|---|---|---|---|---|---|---|")
    for cam in (1, 2, 3, 4):
        imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                for p in sorted((DATA / f"int_cam{cam:02d}_img").glob("*.jpg"))]
        est, rep = calibrate_intrinsics(imgs, BOARD, name=f"cam{cam}")
        fx11, rms11 = _opencv(imgs, 11, drop=(6,) if cam == 4 else ())
        fx5, rms5 = _opencv(imgs, 5)
        print(f"| {cam} | {est.K[0, 0]:.1f} ({rep.std['fx']:.1f}) | {rep.rms_px:.3f} | "
              f"{list(rep.rejected) or '-'} | {fx11:.1f} | {rms11:.3f} | {fx5:.1f} | {rms5:.3f} | "
              f"{QUALISYS_FX[cam]} |")


if __name__ == "__main__":
    main()
