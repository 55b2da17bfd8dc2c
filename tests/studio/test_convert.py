"""``mocap convert``: Pose2Sim's .qca -> anipose TOML -> caliscope -> back; bad input writes nothing."""

from pathlib import Path

import numpy as np
import pytest

from calib import Rig, detect_format, read_calibration
from studio.cli import EXIT_BAD_INPUT

QCA = Path(__file__).resolve().parents[1] / "data" / "pose2sim" / "Calib.qca.txt"


def assert_same_rig(a: Rig, b: Rig, atol: float) -> None:
    assert a.names == b.names
    for ca, cb in zip(a, b, strict=True):
        assert ca.size == cb.size
        for f in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(cb, f), getattr(ca, f), rtol=0, atol=atol, err_msg=f)


def test_qca_to_anipose_to_caliscope_and_back(mocap, tmp_path):
    qca = read_calibration(QCA)
    status, out, err = mocap("convert", QCA, tmp_path / "calibration.toml")
    assert status == 0, err
    assert "(qualisys, 4 cameras" in out and "(anipose)" in out
    toml = tmp_path / "calibration.toml"
    assert detect_format(toml) == "anipose"
    assert "[cam_00]" in toml.read_text()
    anipose = Rig.load(toml)
    assert_same_rig(qca, anipose, atol=1e-15)  # R through a Rodrigues vector
    for a, b in zip(qca, anipose):  # the rest bit for bit (shortest round-trip floats)
        for f in ("K", "dist", "t"):
            np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
    assert anipose.metadata["source_format"] == "qualisys"

    status, out, err = mocap("convert", toml, tmp_path / "camera_array.toml")  # caliscope by name
    assert status == 0, err
    assert detect_format(tmp_path / "camera_array.toml") == "caliscope"
    status, _, err = mocap("convert", tmp_path / "camera_array.toml", tmp_path / "back.toml",
                           "--from", "caliscope", "--to", "pose2sim")
    assert status == 0, err
    back = Rig.load(tmp_path / "back.toml")
    # caliscope has no names: the cameras come back as cam_<n> (cam_01 -> cam_1)
    assert back.names == ["cam_1", "cam_2", "cam_3", "cam_4"]
    for a, b in zip(qca, back):
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.dist, a.dist)
        np.testing.assert_array_equal(b.t, a.t)
        np.testing.assert_allclose(b.R, a.R, rtol=0, atol=1e-14)  # through Rodrigues vectors, twice


def test_convert_in_place_of_an_existing_file(mocap, tmp_path):
    out = tmp_path / "cal.toml"
    out.write_text("old")
    assert mocap("convert", QCA, out, "--to", "anipose")[0] == 0
    assert Rig.load(out).names == ["cam_01", "cam_02", "cam_03", "cam_04"]


@pytest.mark.parametrize("make, args, fragment", [
    (lambda d: d.joinpath("notes.txt").write_text("hello"), ("notes.txt", "out.toml"), "known format"),
    (lambda d: None, ("missing.qca", "out.toml"), "missing.qca"),
    (lambda d: None, (QCA, "out.qca"), "read, not written"),
    (lambda d: None, (QCA, "out.toml", "--to", "qualisys"), "formats written are anipose, caliscope"),
    (lambda d: None, (QCA, "out.toml", "--from", "vicon"), "unknown calibration format 'vicon'"),
    (lambda d: d.joinpath("bad.qca").write_text(QCA.read_text().replace('focalLengthV="107123.023438" ', "")),
     ("bad.qca", "out.toml"), "'cam_02' (number 2 in the file): <intrinsic> has no attribute 'focalLengthV'"),
])
def test_bad_input_writes_nothing(mocap, tmp_path, make, args, fragment):
    make(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    status, out, err = mocap("convert", *args)
    assert status == EXIT_BAD_INPUT
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mocap: error: ") and fragment in lines[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output, no temporary
