"""The board calibration's certificate: corner spacing against the truth, PASS / FAIL, coverage, files."""

from __future__ import annotations

import numpy as np
import pytest

from calib import Charuco, Rig, calibrate_board
from calib.board_bundle import BoardCalibrationOptions
from calib.board_report import (
    board_coverage,
    board_report_markdown,
    certify_board,
    corner_spacing_mm,
    triangulate_corners,
    write_board_report,
)
from calib.certificate import CertificateTolerances, verdict
from datasets.board_render import wave_board
from datasets.rigs import default_studio

BOARD = Charuco((7, 5), 0.15, 0.09)


@pytest.fixture(scope="module")
def scene():
    cams = [default_studio()[i] for i in (0, 1, 2, 3)]
    sc = wave_board(cams, BOARD, 16, seed=2, tilt_deg=35.0, render=False)
    return cams, sc


def test_corner_spacing_of_the_true_rig_is_exact_and_scales_with_it(scene):
    cams, sc = scene
    pts = triangulate_corners(Rig(tuple(cams)), sc.corners)
    assert (pts.n_cameras >= 2).all() and len(pts) > 200
    truth = np.einsum("nij,nj->ni", sc.world_from_board[pts.frame, :3, :3],
                      np.asarray(BOARD.board().getChessboardCorners(), float)[pts.corner_id])
    truth += sc.world_from_board[pts.frame, :3, 3]
    assert np.abs(pts[["X", "Y", "Z"]].to_numpy() - truth).max() < 1e-6
    sp = corner_spacing_mm(pts, BOARD)
    assert len(sp) > 200 and np.abs(sp.error_mm).max() < 1e-3
    # a rig 1 % too large triangulates every square 1.5 mm too long
    big = Rig(tuple(c.replace(t=1.01 * c.t) for c in cams))
    sp_big = corner_spacing_mm(triangulate_corners(big, sc.corners), BOARD)
    assert np.allclose(sp_big.error_mm, 1.5, atol=1e-3)


def test_certificate_passes_and_fails_against_its_tolerances(scene, tmp_path):
    cams, sc = scene
    rng = np.random.default_rng(0)
    corners = sc.corners.assign(x=sc.corners.x + rng.normal(0, 0.02, len(sc.corners)),
                                y=sc.corners.y + rng.normal(0, 0.02, len(sc.corners)))
    guesses = [c.replace(dist=np.zeros(5), R=np.eye(3), t=np.zeros(3)) for c in cams]
    rig, rep = calibrate_board(corners, BOARD, guesses)
    assert set(rep.residuals_px) == set(rep.cameras)
    assert abs(np.sqrt(np.mean(rep.residuals_px["cam0"] ** 2)) - rep.rms_px["cam0"]) < 1e-9
    path = write_board_report(rep, rig, BOARD, corners, tmp_path / "cal_report.md")
    text = path.read_text()
    assert "**PASS**" in text and "PASS board corner spacing std board:" in text
    spacing = float(text.split("PASS board corner spacing std board: ")[1].split(" mm")[0])
    assert 0.01 < spacing < 0.3  # 0.02 px corner noise, cameras 3-5 m away
    for fig in ("coverage", "residuals", "spacing", "volume"):
        assert (tmp_path / f"cal_report_{fig}.png").stat().st_size > 1000
    strict = CertificateTolerances(max_rms_px=0.01, min_area_fraction=0.95)
    text2 = board_report_markdown(rep, rig, BOARD, corners, tolerances=strict)
    assert "**FAIL**" in text2 and "FAIL reprojection RMS cam0:" in text2
    cov = board_coverage(rig, corners)
    poor = [n for n, (_, f) in cov.items() if f < 0.95]
    assert poor and all(f"WARNING camera {n}'s image is poorly covered" in text2 for n in poor)


def test_a_measure_not_made_is_not_a_pass(scene):
    cams, sc = scene
    opt = BoardCalibrationOptions(marginals=False)
    _, rep = calibrate_board(sc.corners, BOARD, [c.replace(R=np.eye(3), t=np.zeros(3)) for c in cams],
                             options=opt)
    checks = certify_board(rep, float("nan"))
    assert verdict(checks) == "INCOMPLETE"
    assert {c.status for c in checks if c.quantity != "reprojection RMS"} == {"NOT MEASURED"}
