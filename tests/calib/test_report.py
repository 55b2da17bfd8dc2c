"""The calibration report as a certificate: PASS/FAIL lines against tolerances, its figures, its names."""

import functools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.calibrate import CalibrationOptions, calibrate_wand
from calib.certificate import CertificateTolerances, Check, certify, coverage_warnings, verdict
from calib.floor import transform_rig
from calib.report import (
    FIGURES,
    _to_rig_frame,
    report_markdown,
    wand_lengths_mm,
    write_report,
)
from mocap import __version__
from mocap.options import OptionError
from tests.calib.test_calibrate import guesses, wand_take

PNG = b"\x89PNG\r\n\x1a\n"
OPTS = CalibrationOptions(k3="fixed", first_pass_frames=80)  # marginals on: the centres' std


@functools.lru_cache(maxsize=2)
def calibrated(noise_px=0.05):
    """A 120-frame simulated bar calibration with the given image noise: rig, report, offsets."""
    obs, off, truth, _ = wand_take(120, noise_px=noise_px)
    rig, rep = calibrate_wand(obs, off, guesses(truth), OPTS)
    return rig, rep, off


def test_a_good_calibration_passes_every_tolerance():
    rig, rep, _ = calibrated()
    checks = certify(rep)
    assert len(checks) == 2 * len(rig) + 1  # RMS and centre per camera, the wand once
    assert [c.status for c in checks] == ["PASS"] * len(checks), [c.line() for c in checks]
    assert verdict(checks) == "PASS"
    text = report_markdown(rep, rig, date="2026-05-04 10:00 UTC")
    assert "**PASS** against the stated tolerances" in text and "FAIL" not in text
    assert f"- suite: mocap-suite {__version__}" in text and "- date: 2026-05-04 10:00 UTC" in text
    rms = rep.rms_px["cam3"]
    assert f"- PASS reprojection RMS cam3: {rms:.3f} px <= 0.500 px" in text
    assert f"- PASS wand length std wand: {rep.wand_length_mm[1]:.3f} mm <= 0.500 mm" in text
    assert "WARNING" not in text  # 25-42 % of every image covered, over the 20 % default


def test_a_noisy_calibration_fails_the_rms_tolerance_with_its_number():
    rig, rep, _ = calibrated(noise_px=0.45)  # sqrt(2) * 0.45 = 0.64 px RMS expected
    rms = rep.rms_px["cam5"]
    assert 0.55 < rms < 0.7
    text = report_markdown(rep, rig)
    assert "**FAIL** against the stated tolerances" in text
    assert f"- FAIL reprojection RMS cam5: {rms:.3f} px > 0.500 px" in text
    # loosened tolerances: the same calibration passes its RMS and wand checks
    loose = CertificateTolerances(max_rms_px=1.0, max_wand_length_std_mm=5.0, max_centre_sigma_mm=50.0)
    assert verdict(certify(rep, loose)) == "PASS"
    tight = CertificateTolerances(max_wand_length_std_mm=0.01)
    wand = [c for c in certify(rep, tight) if c.subject == "wand"][0]
    assert wand.status == "FAIL" and wand.value == pytest.approx(rep.wand_length_mm[1])


def test_check_lines_and_unmeasured_values():
    assert Check("wand length std", "wand", 0.73, 0.5, "mm").line() == \
        "FAIL wand length std wand: 0.730 mm > 0.500 mm"
    assert Check("reprojection RMS", "cam0", 0.5, 0.5, "px").status == "PASS"  # at the tolerance
    nan = Check("camera centre std", "cam1", float("nan"), 2.0, "mm")
    assert nan.status == "NOT MEASURED"
    assert nan.line() == "NOT MEASURED camera centre std cam1 (tolerance 2.000 mm)"
    assert verdict([Check("a", "b", 0.1, 1, "px"), nan]) == "INCOMPLETE"
    with pytest.raises(OptionError, match="max_rms_px"):
        CertificateTolerances(max_rms_px=0.0)
    with pytest.raises(OptionError, match="min_area_fraction"):
        CertificateTolerances(min_area_fraction=1.5)


def test_poorly_covered_cameras_are_warned_by_name():
    rig, rep, _ = calibrated()
    frac = dict(zip(rep.coverage.cameras, rep.coverage.area_fraction))
    tol = CertificateTolerances(min_area_fraction=0.3)
    low = sorted(n for n, f in frac.items() if f < 0.3)
    assert low and len(low) < len(frac)  # some cameras under 30 %, not all
    warned = coverage_warnings(rep, tol)
    assert [w.split("'")[0].removeprefix("camera ") for w in warned] == low
    assert f"seen over {100 * frac[low[0]]:.0f}% of it (warning below 30%)" in warned[0]
    assert report_markdown(rep, rig, tolerances=tol).count("- WARNING camera ") == len(low)


def test_wand_length_over_time_is_the_reports_own_measure():
    _, rep, off = calibrated()
    frames, err = wand_lengths_mm(rep, off)
    mean, std, n = rep.wand_length_mm
    assert len(err) == n and frames.max() < rep.frames_used
    assert err.mean() == pytest.approx(mean, abs=1e-6) and err.std(ddof=1) == pytest.approx(std, rel=1e-6)


def test_volume_figure_follows_the_floor_alignment():
    rig, rep, _ = calibrated()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [30, -10, 75], degrees=True).as_matrix()
    T[:3, 3] = [1.0, -2.0, 0.5]
    A, b = _to_rig_frame(rep, transform_rig(rig, T))
    np.testing.assert_allclose(A, T[:3, :3], atol=1e-9)
    np.testing.assert_allclose(b, T[:3, 3], atol=1e-9)


def test_report_and_figures_are_written_and_two_calibrations_keep_both(tmp_path):
    rig, rep, off = calibrated()
    write_report(rep, rig, tmp_path / "a_report.md", wand_offsets_m=off)
    write_report(rep, rig, tmp_path / "b_report.md")  # no offsets: the wand-length figure says why
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted([f"{s}_report.md" for s in "ab"] + [f"{s}_report_{k}.png" for s in "ab"
                                                                for k in FIGURES])
    for p in tmp_path.glob("*.png"):
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 5000, p.name
    text = (tmp_path / "a_report.md").read_text()
    for k in FIGURES:
        assert f"(a_report_{k}.png)" in text
    assert "| cam7 |" in text and "## Certificate" in text
    assert (tmp_path / "a_report_wand_length.png").stat().st_size > (
        tmp_path / "b_report_wand_length.png").stat().st_size  # the plot, and the note of its absence
