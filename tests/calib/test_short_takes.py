"""Short wand takes, real (webcam-like) noise, and intrinsics that run away on a weak target."""

import dataclasses

import numpy as np
import pytest

import calib.calibrate as calibrate_module
from calib.calibrate import CalibrationError, CalibrationOptions, calibrate_wand
from tests.calib.test_calibrate import errors, guesses, off_guesses, wand_take

FAST = CalibrationOptions(marginals=False, k3="fixed")


@pytest.mark.parametrize("seed", [0, 1])
def test_150_frame_take_puts_the_centres_within_2_mm(seed):
    # 150 frames (4,800 observations) of a 10 s wave
    obs, off, truth, _ = wand_take(150, seed=seed, every=8)
    rig, rep = calibrate_wand(obs, off, guesses(truth), FAST)
    _, c_mm, r_deg, f_pct, _ = errors(rig, truth)
    assert len(rig) == 8 and not rep.warnings
    assert c_mm.max() < 2.0 and r_deg.max() < 0.1 and np.abs(f_pct).max() < 0.1, (c_mm, r_deg)
    assert max(rep.rms_px.values()) < 1.05 * 0.05 * np.sqrt(2)


def test_150_consecutive_frames_initialise_and_converge():
    # 1.25 s of motion: the best-shared seed pair (cam0, cam1) gave a pose 10-18 degrees off and a
    # camera 160 degrees off; the adjustment then diverged (p1 = -3.6, refused by the camera model)
    obs, off, truth, _ = wand_take(150, seed=0, every=1)
    rig, rep = calibrate_wand(obs, off, guesses(truth), FAST)
    _, c_mm, r_deg, _, _ = errors(rig, truth)
    assert any("most rigid wand" in n for n in rep.notes)
    assert c_mm.max() < 15 and r_deg.max() < 0.5, (c_mm, r_deg)  # the data's limit: cm, not mm
    assert max(rep.rms_px.values()) < 1.05 * 0.05 * np.sqrt(2)
    assert rig.names[0] == "cam0" and np.allclose(rig["cam0"].center, 0.0)  # world: cam0's frame


@pytest.mark.parametrize("noise", [1.0, 1.5])
def test_webcam_noise_is_accepted_with_its_rms(noise):
    obs, off, truth, _ = wand_take(150, seed=1, every=8, noise_px=noise)
    rig, rep = calibrate_wand(obs, off, guesses(truth), FAST)
    expected = noise * np.sqrt(2)  # 2D RMS of the noise
    for n in rig.names:
        assert 0.85 * expected < rep.rms_px[n] < 1.02 * expected
        assert 0.85 * noise < rep.noise_px[n] < 1.1 * noise
    assert rig.metadata["noise_px"]["cam0"] == pytest.approx(rep.noise_px["cam0"])
    assert not rep.warnings
    _, c_mm, _, _, _ = errors(rig, truth)
    assert c_mm.max() < 80  # 30 times the noise of the 2 mm test (1.9 mm, same seed): 30 times the error


def test_refusal_names_the_failed_test_with_its_numbers():
    obs, off, truth, _ = wand_take(80, seed=5)
    rng = np.random.default_rng(3)
    bad = rng.uniform(size=obs.shape[1]) < 0.3
    obs[3, bad, 1] += rng.normal(0, 15, (bad.sum(), 2))
    with pytest.raises(CalibrationError) as e:
        calibrate_wand(obs, off, guesses(truth), FAST)
    text = str(e.value)
    assert "the adjustment converged" in text and "did not converge" not in text
    assert "cam3: " in text and "max_outlier_fraction 5%" in text
    assert "cam0:" not in text  # only the failing camera is named


def test_camera_model_error_inside_the_adjustment_becomes_a_calibration_error(monkeypatch):
    real = calibrate_module.bundle_adjust

    def diverging(obs, offsets, cams, T, options, **kw):
        res = real(obs, offsets, cams, T, options, **kw)
        res.cameras[2].replace(dist=np.array([0.0, 0.0, -3.6, 0.0, 0.0]))  # what a runaway raises
        return res

    monkeypatch.setattr(calibrate_module, "bundle_adjust", diverging)
    obs, off, truth, _ = wand_take(60, seed=6)
    with pytest.raises(CalibrationError, match=r"first pass diverged: camera 'cam2'.*p1 = -3\.6"):
        calibrate_wand(obs, off, guesses(truth), FAST)


def test_drifting_intrinsics_on_a_weak_target_are_held_and_refitted():
    # 60 frames at 1.5 px: a weak target; free, fx of cam7 ran 18% off and principal points
    # 150-320 px (the guesses are the nominal lens, within 0.3% of the truth)
    obs, off, truth, _ = wand_take(60, seed=2, every=2, noise_px=1.5)
    cams = guesses(truth)
    opt = dataclasses.replace(FAST, min_frames_per_camera=20)
    rig, rep = calibrate_wand(obs, off, cams, opt)
    assert "cam7" in rep.held and "fx 1203.7 -> " in rep.held["cam7"]
    text = [w for w in rep.warnings if "held at the guesses, which fits as well" in w]
    assert len(text) == 1 and "limit max_held_noise_ratio 1.1" in text[0]
    for n, why in rep.held.items():  # held parameters stay at the guess
        c = next(c for c in cams if c.name == n)
        if "fx" in why:
            assert rig[n].K[0, 0] == pytest.approx(c.K[0, 0], rel=1e-9)
        if "principal point" in why:
            np.testing.assert_allclose(rig[n].K[:2, 2], c.K[:2, 2], atol=1e-6)
    off_rep = calibrate_wand(obs, off, cams, dataclasses.replace(opt, refit_drifting=False))[1]
    assert not off_rep.held and any("refit_drifting is off" in w for w in off_rep.warnings)


def test_intrinsics_the_data_determine_stay_free_when_the_guess_is_wrong():
    obs, off, truth, _ = wand_take(60, seed=2, every=2)  # 0.05 px: a strong target
    cams = off_guesses(truth, np.full(8, 0.2))  # focal guesses 20% too long
    cams[4] = cams[4].replace(dist=np.array([0.05, 0.0, 0.0, 0.0, 0.0]))  # k1 of the wrong sign
    rig, rep = calibrate_wand(obs, off, cams, dataclasses.replace(FAST, min_frames_per_camera=20))
    assert not rep.held
    text = [w for w in rep.warnings if "the data determine them, they are kept free" in w]
    assert len(text) == 1 and "k1 +0.05 -> -0.0" in text[0] and "cam0: fx 1444.4 -> " in text[0]
    _, c_mm, _, f_pct, dist = errors(rig, truth)
    assert np.abs(f_pct).max() < 1.5 and c_mm.max() < 30
    assert abs(dist[4, 0]) < 0.01  # cam4's k1 (truth about -0.06) found from its wrong-signed guess


def test_k3_that_runs_away_when_freed_is_held(monkeypatch):
    # on 100 consecutive frames freeing k3 for the likelihood-ratio test diverged (k3 = 7482,
    # refused by the camera model) and once refused the whole calibration
    real = calibrate_module._adjust

    def diverging(obs, wand, cams, T, bundle_opt, stage, **kw):
        if stage == "first pass with k3 free":
            raise CalibrationError("the bundle adjustment's first pass with k3 free diverged: k3 = 7482")
        return real(obs, wand, cams, T, bundle_opt, stage, **kw)

    monkeypatch.setattr(calibrate_module, "_adjust", diverging)
    obs, off, truth, _ = wand_take(60, seed=6)
    rig, rep = calibrate_wand(obs, off, guesses(truth), dataclasses.replace(FAST, k3="auto"))
    assert any(n.startswith("k3 held at its initial value: freeing it diverged") for n in rep.notes)
    assert all(abs(c.dist[4]) < 1e-9 for c in rig) and len(rig) == 8


class _Report:
    """The fields of a CalibrationReport that the determination check reads."""

    def __init__(self, sigma):
        self.centre_sigma_mm, self.conditioning, self.warnings = sigma, 0.05, []

    def warn(self, text):
        self.warnings.append(text)


def test_poorly_determined_centres_are_refused_or_warned_with_their_numbers():
    from calib.calibrate import CalibrationError, CalibrationOptions, _check_determined

    opt = CalibrationOptions()
    ok = _Report({"cam0": 0.9, "cam1": 1.4})
    _check_determined(ok, opt)
    assert ok.warnings == []
    loose = _Report({"cam0": 0.9, "cam1": 6.2})
    _check_determined(loose, opt)
    assert len(loose.warnings) == 1 and "cam1 6.2 mm" in loose.warnings[0]
    with pytest.raises(CalibrationError, match=r"cam3 73\.4 mm.*max_centre_sigma_mm 10"):
        _check_determined(_Report({"cam0": 27.0, "cam3": 73.4}), opt)
