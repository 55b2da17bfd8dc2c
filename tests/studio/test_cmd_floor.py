"""``mocap floor``: a calibration's world moved onto the floor of a separate, simulated L-frame take."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import Rig
from calib.floor import transform_rig
from detect import ESTIMATORS


@pytest.fixture(scope="module")
def lframe_take(tmp_path_factory):
    """A rendered calibration take: 1 wand frame (0), then the L-frame on the floor (frames 1-3)."""
    from datasets.simulate import simulate

    return simulate("calibration", tmp_path_factory.mktemp("floor") / "lframe", frames=1, n_lframe_frames=3,
                    seed=3, workers=1, progress=False)


def shifted(rig, tmp_path, name="cal.toml"):
    """The rig in a world rotated by 120 deg and moved by 2.75 m (as a wand calibration leaves it)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [20, -35, 110], degrees=True).as_matrix()
    T[:3, 3] = [1.5, -0.7, 2.2]
    path = tmp_path / name
    Rig(transform_rig(rig, T).cameras, metadata={"method": "test", "rms_px": {"cam0": 0.07}}).save(path)
    return path


def test_floor_puts_a_shifted_calibration_back_on_the_truths_floor(lframe_take, tmp_path, mocap):
    cal = shifted(lframe_take.rig, tmp_path)
    status, out, err = mocap("floor", cal, lframe_take.path, "--out", cal, "--workers", "1")
    assert status == 0, err
    assert "detecting 3 L-frame frames x 8 cameras" in err  # the manifest's L-frame segment only
    assert f"wrote {cal}: world moved onto the floor of the L-frame in 3 frames" in out
    assert out.count("L-frame marker ") == 4 and "residual (" in out
    rig, truth = Rig.load(cal), lframe_take.rig  # --out was the input: replaced
    centre_mm = 1e3 * np.linalg.norm(rig.centers() - truth.centers(), axis=1)
    rot_deg = [np.degrees(Rotation.from_matrix(a.R @ b.R.T).magnitude()) for a, b in zip(rig, truth)]
    assert centre_mm.max() < 3 and max(rot_deg) < 0.1, (centre_mm, rot_deg)  # 0.33 mm, 0.004 deg
    for a, b in zip(rig, truth):  # intrinsics untouched
        np.testing.assert_allclose(a.K, b.K)
    assert rig.metadata["floor"]["frames"] == 3 and rig.metadata["floor"]["fit_rms_mm"] < 1
    assert rig.metadata["rms_px"] == {"cam0": 0.07}  # the rest of the metadata kept
    fit = float(out.split("fit ")[1].split(" mm")[0])
    assert fit == pytest.approx(rig.metadata["floor"]["fit_rms_mm"], abs=0.005)


def test_cameras_the_calibration_lacks_are_named(lframe_take, tmp_path, mocap):
    cal = tmp_path / "seven.toml"
    Rig(tuple(c for c in lframe_take.rig if c.name != "cam7")).save(cal)
    status, _, err = mocap("floor", cal, lframe_take.path, "--out", tmp_path / "x.toml", "--quiet")
    assert status == 2 and "has no camera(s) ['cam7']" in err
    assert not (tmp_path / "x.toml").exists()


def test_no_l_frame_says_where_it_was_looked_for(lframe_take, tmp_path, mocap):
    cal = shifted(lframe_take.rig, tmp_path)
    before = cal.read_bytes()
    status, _, err = mocap("floor", cal, lframe_take.path, "--out", cal, "--frames", "0:1", "--quiet",
                           "--workers", "1")  # the wand's frame: no L-frame in it
    assert status == 2
    assert "looked for in 1 frames (0-0)" in err and "blobs seen per camera (median a frame): cam0 " in err
    assert cal.read_bytes() == before  # nothing written


def test_bad_arguments_are_refused(lframe_take, tmp_path, mocap):
    cal = shifted(lframe_take.rig, tmp_path)
    status, _, err = mocap("floor", cal, lframe_take.path, "--out", cal, "--lframe-xy", "0,0;0.2,0;0,0.3")
    assert status == 2 and "--lframe-xy needs --lframe-height" in err
    status, _, err = mocap("floor", cal, lframe_take.path, "--out", cal, "--frames", "2:9")
    assert status == 2 and "frame(s) [4, 5, 6, 7, 8] not in" in err


@pytest.mark.parametrize("command", ["floor", "calibrate"])
def test_unknown_estimator_is_refused_naming_the_valid_ones(command, tmp_path, mocap):
    argv = ["floor", "c.toml", "take"] if command == "floor" else ["calibrate", "take"]
    status, _, err = mocap(*argv, "--out", tmp_path / "c.toml", "--estimator", "bogus")
    assert status == 2 and "argument --estimator: invalid choice: 'bogus'" in err
    assert all(f"'{e}'" in err for e in ESTIMATORS)
