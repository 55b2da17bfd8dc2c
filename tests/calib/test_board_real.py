"""Board intrinsics on real photos: Pose2Sim's demo chessboards against OpenCV tuned by hand.

4 cameras x 7 portrait photos (1088 x 1920), 4 x 7 inner corners, 60 mm squares
(tests/data/pose2sim/README.md). "OpenCV tuned by hand" is computed here, from
the same coarse corners: ``cornerSubPix`` with an 11 px half-window and
``calibrateCamera``'s default model (k3 free), on the images our fit keeps.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.board import Chessboard, coarse_corners, explain_not_found, find_corners, refine_corners
from calib.board_intrinsics import calibrate_from_corners, calibrate_intrinsics

DATA = Path(__file__).resolve().parents[1] / "data" / "pose2sim" / "intrinsics"
BOARD = Chessboard((4, 7), 0.06)
CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 0.001)
SIZE = (1088, 1920)


def _images(cam: int) -> list[np.ndarray]:
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            for p in sorted((DATA / f"int_cam{cam:02d}_img").glob("*.jpg"))]


@pytest.fixture(scope="module")
def cameras():
    """Per camera: images and coarse corners (None where not found): detection costs ~0.4 s an image."""
    out = {}
    for cam in (1, 2, 3, 4):
        imgs = _images(cam)
        out[cam] = (imgs, [coarse_corners(im, BOARD) for im in imgs])
    return out


def _opencv_tuned(imgs, coarse, keep, flags=cv2.CALIB_FIX_K3):
    g = BOARD.object_points()
    pts = [cv2.cornerSubPix(imgs[k], coarse[k][1].astype(np.float32).reshape(-1, 1, 2), (11, 11),
                            (-1, -1), CRIT) for k in keep]
    rms, K, *_ = cv2.calibrateCamera([g] * len(pts), pts, SIZE, None, None, flags=flags)
    return K[0, 0], rms


@pytest.mark.parametrize("cam", [1, 2, 3, 4])
def test_default_corners_match_opencv_tuned_by_hand(cameras, cam):
    imgs, coarse = cameras[cam]
    assert len(imgs) == 7 and sum(c is not None for c in coarse) == 6
    corners = [None if c is None else refine_corners(im, BOARD, *c) for im, c in zip(imgs, coarse)]
    est, rep = calibrate_from_corners(corners, SIZE, BOARD, f"cam{cam}")
    # OpenCV by hand: 11 px half-window, its default model (k3 free); camera 4's image 6
    # dropped (the 11 px window leaves an edge corner 14 px off: fx 1691 with it)
    fx_ref, rms_ref = _opencv_tuned(imgs, coarse, [k for k in rep.used if (cam, k) != (4, 6)], 0)
    # measured: fx +0.1 / +0.6 / -0.9 / +2.1 px (sigma 1.7-2.1 px); RMS 0.81-0.98 x OpenCV's
    assert abs(est.K[0, 0] - fx_ref) < (1.0 if cam < 4 else min(2.5, 1.5 * rep.std["fx"]))
    assert rep.rms_px < rms_ref
    assert not rep.rejected and len(rep.used) == 6
    # k3 freed by the likelihood-ratio test on camera 3 only (p 3e-5; the others p > 0.05)
    assert rep.k3_free == (cam == 3)
    assert all(5 <= w <= 20 for w in rep.window_px) and max(rep.window_px) > 11


def test_the_image_left_bent_by_a_fixed_window_is_rejected(cameras):
    imgs, coarse = cameras[4]
    board11 = Chessboard((4, 7), 0.06, subpix_window=11)
    corners = [None if c is None else refine_corners(im, board11, *c) for im, c in zip(imgs, coarse)]
    est, rep = calibrate_from_corners(corners, SIZE, board11, "cam4")
    # image 6 (cam04_07): one corner by the image edge stays 13 px off with an 11 px window
    assert list(rep.rejected) == [6] and 1.5 < rep.rejected[6] < 3.0
    assert rep.rms_px < 0.25 and 6 not in rep.used and "rejected" in rep.warnings[0]
    fx_ref, _ = _opencv_tuned(imgs, coarse, rep.used)
    assert abs(est.K[0, 0] - fx_ref) < 0.05
    # the default windows fix the corner: the image fits (RMS within 2x the median)
    fixed = refine_corners(imgs[6], BOARD, *coarse[6])
    assert np.linalg.norm(fixed.uv - corners[6].uv, axis=1).max() > 10


def test_whole_camera_from_images_with_reasons_and_coverage():
    imgs = _images(1)
    est, rep = calibrate_intrinsics(imgs, BOARD, name="cam01")
    assert rep.skipped == [1] and "no chessboard of 4 x 7" in rep.reasons[1]
    assert 0.3 < rep.hull_fraction < 0.4 and rep.empty_cells == 1
    assert any("cover" in w for w in rep.warnings)
    assert set(rep.std) >= {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert 1.5 < rep.std["fx"] < 3.0 and abs(est.K[0, 0] - 1671.5) < 3 * rep.std["fx"]


def test_inverted_and_wrong_size_on_a_real_photo(cameras):
    img = cameras[1][0][0]
    assert coarse_corners(255 - img, BOARD) is None
    inv = find_corners(255 - img, BOARD)
    assert inv is not None and inv.inverted
    straight = find_corners(img, BOARD)
    d = np.linalg.norm(inv.uv[:, None] - straight.uv[None], axis=2).min(axis=1)
    assert np.max(d) < 0.3
    assert "off by one" in explain_not_found(img, Chessboard((5, 8)))
    # a chessboard's size given transposed is found as it is (OpenCV turns it)
    assert find_corners(img, Chessboard((7, 4))) is not None
