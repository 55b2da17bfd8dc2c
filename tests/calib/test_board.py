"""Board intrinsics: OpenCV's sample chessboard and its published result; ChArUco on a rendered board."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import Camera
from calib.board import BoardError, Charuco, Chessboard, explain_not_found, find_corners
from calib.board_intrinsics import calibrate_intrinsics

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-chessboard"


def test_opencv_sample_chessboard_matches_the_published_reference():
    # reference and tolerances: OpenCV's test_calibration.py (see the folder's README)
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(DATA.glob("left*.jpg"))]
    assert len(images) == 13
    # OpenCV's reference frees k3 (its value, 0.155, is 1.8 sigma from 0)
    cam, rep = calibrate_intrinsics(images, Chessboard((9, 6), square_m=1.0), k3="free")
    K_ref = np.array([[532.80992189, 0, 342.4952186], [0, 532.93346422, 233.8879292], [0, 0, 1]])
    d_ref = np.array([-0.281325576, 0.0291130406, 0.0012123433, -0.000140825372, 0.154865844])
    # windows scaled to the squares fit better than OpenCV's fixed 11 px one (0.183 px)
    assert 0.15 < rep.rms_px < 0.196334638034 + 0.01
    assert np.abs(cam.K - K_ref).sum() < 10
    # other corners, so k2 and k3 (correlated) move within their standard deviations
    d_std = np.array([rep.std[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    assert np.all(np.abs(cam.dist - d_ref) < 2 * d_std) and np.abs(cam.dist - d_ref)[:4].sum() < 0.05
    assert cam.size == (640, 480) and len(rep.used) + len(rep.skipped) == 13
    assert rep.k3_free and not rep.rejected
    # by default the likelihood-ratio test holds k3 (p 0.07 > 0.001): the pinhole barely moves
    auto, rep_auto = calibrate_intrinsics(images, Chessboard((9, 6), square_m=1.0))
    assert not rep_auto.k3_free and auto.dist[4] == 0 and rep_auto.k3_test[1] > 0.001
    assert np.abs(auto.K - K_ref).sum() < 2 and rep_auto.rms_px < rep.rms_px * 1.01
    assert 0 < rep_auto.std["fx"] < 1 and rep_auto.std["k3"] == 0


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
    with pytest.raises(BoardError, match="found in 0 of 3 images.*no chessboard of 9 x 6"):
        calibrate_intrinsics(blank, Chessboard((9, 6)))
    with pytest.raises(BoardError, match="subpix_window"):
        Chessboard((9, 6), subpix_window=2.5)
    with pytest.raises(BoardError, match="k3 must be"):
        calibrate_intrinsics([np.zeros((10, 10), np.uint8)], Chessboard((9, 6)), k3="maybe")


CHARUCO = Charuco((7, 5), square_m=0.04, marker_m=0.03)
PINHOLE = Camera("c", (800, 600), K=np.array([[700.0, 0, 399.5], [0, 700.0, 299.5], [0, 0, 1]]))


def test_an_inverted_charuco_board_is_found_automatically_and_by_option():
    images = [255 - im for im in _charuco_views(CHARUCO, PINHOLE, n=4)]
    assert find_corners(images[0], CHARUCO, inverted=False) is None
    c = find_corners(images[0], CHARUCO)
    assert c is not None and c.inverted and len(c.ids) >= 20
    forced = find_corners(images[0], CHARUCO, inverted=True)
    assert np.allclose(forced.uv, c.uv)
    est, rep = calibrate_intrinsics(images, CHARUCO, flags=cv2.CALIB_FIX_K3)
    assert rep.inverted == [0, 1, 2, 3] and abs(est.K[0, 0] / 700 - 1) < 0.02


def test_a_board_not_found_says_why():
    img = _charuco_views(CHARUCO, PINHOLE, n=1)[0]
    wrong_dict = Charuco((7, 5), 0.04, 0.03, dictionary="DICT_5X5_50")
    assert "DICT_4X4_1000" in explain_not_found(img, wrong_dict)
    assert "transposed" in explain_not_found(img, Charuco((5, 7), 0.04, 0.03))
    assert explain_not_found(np.full((300, 400), 200, np.uint8), CHARUCO).startswith("no ArUco markers")
    with pytest.raises(BoardError, match="wrong dictionary"):
        calibrate_intrinsics([img] * 3, wrong_dict)


def test_charuco_corners_are_opencvs_refined_ones_unless_a_pass_is_asked():
    from datasets.board_render import render_board

    cam = PINHOLE.replace(R=np.eye(3), t=np.zeros(3))
    errs = {}
    for w in (None, 4):
        board = Charuco((7, 5), 0.04, 0.03, subpix_window=w)
        e = []
        for k, a in enumerate((-30.0, -15.0, 20.0, 35.0)):
            r = np.radians(a)
            T = np.eye(4)
            T[:3, :3] = np.array([[np.cos(r), 0, np.sin(r)], [0, 1, 0], [-np.sin(r), 0, np.cos(r)]])
            T[:3, 3] = [-0.12, -0.09, 0.45]
            img, ids, uv = render_board(cam, T, board, blur_px=1.5, noise=4.0,
                                        rng=np.random.default_rng(k))
            c = find_corners(img, board)
            assert c.window_px == (w or 0)
            truth = dict(zip(ids.tolist(), uv))
            e += [np.linalg.norm(p - truth[i]) for i, p in zip(c.ids.tolist(), c.uv)]
        errs[w] = np.array(e)
    # OpenCV's own refinement (windows bounded by the corner spacing) is the better one here
    assert np.median(errs[None]) < 0.07 and np.max(errs[None]) < 0.25
    assert np.median(errs[4]) > np.median(errs[None])
