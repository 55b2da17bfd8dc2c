"""Board intrinsics: OpenCV's sample chessboard and its published result; ChArUco on a rendered board."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import Camera
from calib.board import BoardError, Charuco, Chessboard, calibrate_intrinsics

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-chessboard"


def test_opencv_sample_chessboard_matches_the_published_reference():
    # reference and tolerances: OpenCV's test_calibration.py (see the folder's README)
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(DATA.glob("left*.jpg"))]
    assert len(images) == 13
    cam, rep = calibrate_intrinsics(images, Chessboard((9, 6), square_m=1.0))
    K_ref = np.array([[532.80992189, 0, 342.4952186], [0, 532.93346422, 233.8879292], [0, 0, 1]])
    d_ref = np.array([-0.281325576, 0.0291130406, 0.0012123433, -0.000140825372, 0.154865844])
    assert abs(rep.rms_px - 0.196334638034) < 0.01
    assert np.abs(cam.K - K_ref).sum() < 10
    assert np.abs(cam.dist - d_ref).sum() < 0.05
    assert cam.size == (640, 480) and len(rep.used) + len(rep.skipped) == 13


def _charuco_views(board, cam, n=8, seed=0):
    """Render a ChArUco board image warped by the homography of known poses."""
    rng = np.random.default_rng(seed)
    b = board.board()
    sq = board.squares
    px = 40
    flat = b.generateImage((sq[0] * px, sq[1] * px), marginSize=0)
    W = sq[0] * board.square_m
    H = sq[1] * board.square_m
    S = np.array([[W / flat.shape[1], 0, 0], [0, H / flat.shape[0], 0], [0, 0, 1]])  # px -> m
    out = []
    for _ in range(n):
        rvec = rng.normal(0, 0.3, 3)
        R = cv2.Rodrigues(rvec)[0]
        t = np.array([-W / 2, -H / 2, 0.0]) @ R.T + np.array([0, 0, 0.6]) + rng.normal(0, 0.03, 3)
        Hm = cam.K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
        img = cv2.warpPerspective(flat, Hm, cam.size, borderValue=255)
        out.append(img)
    return out


def test_charuco_recovers_a_known_pinhole():
    cam = Camera("c", (800, 600), K=np.array([[700.0, 0, 399.5], [0, 700.0, 299.5], [0, 0, 1]]))
    board = Charuco((7, 5), square_m=0.04, marker_m=0.03)
    images = _charuco_views(board, cam)
    est, rep = calibrate_intrinsics(images, board, flags=cv2.CALIB_FIX_K3)
    assert rep.rms_px < 0.5
    assert abs(est.K[0, 0] / 700 - 1) < 0.01 and abs(est.K[0, 2] - 399.5) < 5


def test_bad_images_are_named():
    with pytest.raises(BoardError, match="uint8"):
        calibrate_intrinsics([np.zeros((10, 10), np.float32)], Chessboard((9, 6)))
    blank = [np.full((120, 160), 128, np.uint8)] * 3
    with pytest.raises(BoardError, match="found in 0 of 3"):
        calibrate_intrinsics(blank, Chessboard((9, 6)))
