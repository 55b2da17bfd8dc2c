"""Other tools' files: Qualisys .qca against Pose2Sim's conversion, caliscope, anipose, bad files."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from calib import (
    FORMATS,
    Camera,
    Rig,
    RigFileError,
    detect_format,
    read_calibration,
    write_calibration,
)
from calib.caliscope import caliscope_toml

DATA = Path(__file__).resolve().parents[1] / "data" / "pose2sim"
QCA = DATA / "Calib.qca.txt"
POSE2SIM = DATA / "Calib_qualisys.toml"

# OpenCV on the demo session's chessboard photos (11 x 11 px corner window, k3 fixed;
# tests/data/pose2sim/README.md): fx and (k1, k2) of cameras 1-4.
OPENCV_FX = (1671.5, 1675.7, 1678.8, 1690.9)
OPENCV_K12 = ((-0.053, 0.151), (-0.052, 0.149), (-0.031, 0.009), (-0.047, 0.101))


def ring(n: int) -> Rig:
    cams = []
    for i in range(n):
        phi = 2 * np.pi * i / n
        cam = Camera.look_at(f"cam_{i}", (1280, 1024), 1000.0 + 10 * i,
                             (4.0 * np.cos(phi), 4.0 * np.sin(phi), 2.0), (0.0, 0.0, 1.0),
                             dist=(-0.1 - 0.01 * i, 0.02, 1e-4, -2e-4, 0.003))
        cams.append(cam)
    return Rig(tuple(cams))


def assert_same_rig(a: Rig, b: Rig, atol: float = 1e-12) -> None:
    assert a.names == b.names
    for ca, cb in zip(a, b, strict=True):
        assert ca.size == cb.size
        for f in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(cb, f), getattr(ca, f), rtol=0, atol=atol, err_msg=f)


# ---------------------------------------------------------------------- Qualisys .qca
def test_qca_matches_pose2sim_conversion():
    qca, ref = read_calibration(QCA), Rig.load(POSE2SIM)
    assert qca.names == ref.names == ["cam_01", "cam_02", "cam_03", "cam_04"]
    for q, r in zip(qca, ref):
        assert q.size == r.size == (1088, 1920)  # portrait: the fov window, not a landscape sensor
        np.testing.assert_allclose(q.K, r.K, rtol=0, atol=1e-9)  # sub-pixel units / 64, minus fov left/top
        np.testing.assert_allclose(q.R, r.R, rtol=0, atol=1e-12)  # camera-from-world, OpenCV axes
        np.testing.assert_allclose(q.t, r.t, rtol=0, atol=1e-12)  # mm -> m
        np.testing.assert_allclose(q.center, r.center, rtol=0, atol=1e-12)
        # The one difference, explained in calib.qualisys: Pose2Sim divides the
        # distortion by 64 as well; the file's values are OpenCV's, unscaled.
        np.testing.assert_allclose(q.dist[:4], 64 * r.dist[:4], rtol=1e-12, atol=0)
        assert q.dist[4] == r.dist[4] == 0.0
    assert qca.metadata["source_format"] == "qualisys"
    assert qca.metadata["qualisys_avg_residual_mm"]["cam_04"] == pytest.approx(0.504772)


def test_qca_raw_values():
    cam = read_calibration(QCA)["cam_01"]
    assert cam.K[0, 0] == pytest.approx(107599.671875 / 64, abs=1e-12)
    assert cam.K[1, 2] == pytest.approx(60680.792969 / 64, abs=1e-12)
    np.testing.assert_allclose(cam.center, [1.4602323709212087, -1.9091590482454608,
                                            1.8965058524092062], rtol=0, atol=1e-15)
    np.testing.assert_allclose(cam.dist, [-0.046183, 0.139983, 0.000608, 0.00069, 0.0])


def test_qca_against_the_chessboard_photos():
    qca, p2s = read_calibration(QCA), Rig.load(POSE2SIM)
    for q, p, fx, (k1, k2) in zip(qca, p2s, OPENCV_FX, OPENCV_K12):
        # Focal lengths within 1 % of OpenCV's on the photos (1671-1691 px).
        assert abs(q.K[0, 0] - fx) / fx < 0.01
        assert abs(q.K[1, 1] - fx) / fx < 0.01
        # Radial displacement at normalised radius 0.5 (inside the photos' corners):
        # the unscaled reading is within a factor 3 of OpenCV's (camera 3's six photos
        # give a weaker fit), the /64 one is 50 to 150 times smaller than OpenCV's.
        ours, cv, pose2sim = (_radial_shift_px(d, fx) for d in (q.dist, (k1, k2), p.dist))
        assert np.sign(ours) == np.sign(cv) == -1
        assert 1 / 3 < ours / cv < 3
        assert 0 < pose2sim / cv < 0.02
        assert abs(ours - cv) < abs(pose2sim - cv)


def _radial_shift_px(dist, fx: float, r: float = 0.5) -> float:
    """Radial displacement (px) of a point at normalised radius ``r`` by ``k1``, ``k2``."""
    return r * (dist[0] * r**2 + dist[1] * r**4) * fx


def test_qca_cameras_look_at_the_volume():
    # With the wrong axis convention the world origin would be behind the cameras.
    rig = read_calibration(QCA)
    uv = rig.project(np.zeros((1, 3)))[:, 0]
    assert np.all(np.isfinite(uv))
    for cam, (u, v) in zip(rig, uv):
        assert 0 <= u < cam.width and 0 <= v < cam.height
        assert cam.to_camera(np.zeros((1, 3)))[0, 2] > 2.0  # metres in front


def test_rig_load_reads_qca_too():
    assert_same_rig(read_calibration(QCA), read_calibration(QCA, format="qca"), atol=0)


def test_qca_marker_fov(tmp_path):
    text = QCA.read_text().replace('<fov_marker bottom="1919" left="0" right="1087" top="0"/>',
                                   '<fov_marker bottom="1019" left="8" right="1031" top="100"/>')
    path = tmp_path / "m.qca"
    path.write_text(text)
    from calib.qualisys import read_qca

    video, marker = read_qca(path), read_qca(path, fov="marker")
    for v, m in zip(video, marker):
        assert m.size == (1024, 920)
        np.testing.assert_allclose(m.K[:2, 2], v.K[:2, 2] - [8, 100], atol=1e-12)


def _qca(tmp_path, old: str, new: str, count: int = 1) -> Path:
    text = QCA.read_text()
    assert old in text
    path = tmp_path / "bad.qca"
    path.write_text(text.replace(old, new, count))
    return path


def test_qca_camera_missing_a_field(tmp_path):
    text = QCA.read_text()
    start = text.index('serial="cam_02"')
    cut = text.index('focalLengthU="', start)
    end = text.index('"', cut + len('focalLengthU="')) + 1
    path = tmp_path / "bad.qca"
    path.write_text(text[:cut] + text[end:])
    with pytest.raises(RigFileError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg and "'cam_02'" in msg and "'focalLengthU'" in msg and "<intrinsic>" in msg


@pytest.mark.parametrize("old, new, fragments", [
    ('r11="0.5536380477336265"', 'r11="abc"', ["'cam_01'", "<transform r11='abc'>", "not a number"]),
    ('r11="0.5536380477336265"', 'r11="0.9"', ["'cam_01'", "not a rotation"]),
    ('viewrotation="0"', 'viewrotation="90"', ["'cam_01'", "viewrotation='90'", "not supported"]),
    ('skew="0.000000"', 'skew="12.5"', ["'cam_01'", "skew=12.5", "expected 0"]),
    ('<fov_video bottom="1919" left="0" right="1087" top="0"/>',
     '<fov_video bottom="1087" left="0" right="1919" top="0"/>', ["'cam_01'", "not on the sensor"]),
    ('<transform ', '<transfrm ', ["'cam_01'", "missing element <transform>"]),
    ('serial="cam_01"', 'serial="../x"', ["'../x'", "'serial'"]),
])
def test_qca_bad_fields(tmp_path, old, new, fragments):
    path = _qca(tmp_path, old, new)
    with pytest.raises(RigFileError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg
    for f in fragments:
        assert f in msg, (f, msg)


def test_qca_inactive_camera_skipped(tmp_path):
    rig = read_calibration(_qca(tmp_path, 'active="1" avg-residual="0.444749"',
                                'active="0" avg-residual="0.444749"'))
    assert rig.names == ["cam_01", "cam_03", "cam_04"]


def test_qca_not_xml(tmp_path):
    path = tmp_path / "broken.qca"
    path.write_text("<calibration><cameras><camera ")
    with pytest.raises(RigFileError, match=re.escape(str(path)) + ".*not a valid Qualisys"):
        read_calibration(path)
    other = tmp_path / "other.xml"
    other.write_text("<svg></svg>")
    with pytest.raises(RigFileError, match=r"root element <svg>.*expected <calibration>"):
        read_calibration(other)


# ---------------------------------------------------------------------- anipose / Pose2Sim
def test_pose2sim_toml_loads():
    rig = read_calibration(POSE2SIM)
    assert detect_format(POSE2SIM) == "anipose"
    assert rig.metadata == {"adjusted": False, "error": 0.0}
    assert all(type(v) is int for c in rig for v in c.size)  # sizes written as 1088.0
    np.testing.assert_array_equal(rig[0].dist, [-0.000721609375, 0.002187234375, 9.5e-06,
                                                1.078125e-05, 0.0])  # 4 terms, k3 = 0


def test_write_pads_keys_so_text_order_is_rig_order(tmp_path):
    rig = ring(12)
    doc = tomllib.loads(rig.save(tmp_path / "c.toml").read_text())
    keys = [k for k in doc if k != "metadata"]
    assert keys == [f"cam_{i:02d}" for i in range(12)]
    assert [doc[k]["name"] for k in sorted(keys)] == rig.names  # aniposelib sorts as text
    assert Rig.load(tmp_path / "c.toml").names == rig.names
    doc101 = ring(101).to_dict()
    assert "cam_000" in doc101 and "cam_100" in doc101


def test_top_level_values_are_metadata_not_cameras(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("CreationDate = 2023-05-06T11:12:27\nfps = 24\n" + ring(2).to_toml())
    rig = Rig.load(path)
    assert rig.names == ["cam_0", "cam_1"] and rig.metadata["fps"] == 24
    assert "CreationDate" in rig.metadata


def test_anipose_bad_matrix(tmp_path):
    import tomli_w

    doc = ring(2).to_dict()
    doc["cam_01"]["matrix"] = [[1.0, 0.0], [0.0, 1.0]]
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(RigFileError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg and "[cam_01] (camera 'cam_1')" in msg and "'matrix'" in msg
    assert "(3, 3)" in msg and "(2, 2)" in msg


# ---------------------------------------------------------------------- caliscope
CALISCOPE = """\
[cameras.0]
cam_id = 0
size = [1280, 720]
rotation_count = 0
error = 0.19
exposure = -7.0
grid_count = 24
ignore = false
matrix = [[894.5, 0.0, 624.0], [0.0, 896.9, 361.3], [0.0, 0.0, 1.0]]
distortions = [-0.338, 0.0967, -0.00135, 0.00316, -0.00375]
translation = [-0.6425, 0.2629, 1.4515]
rotation = [0.2, -1.1, 2.3]
verified_resolutions = [[640, 480], [1280, 720]]

[cameras.2]
cam_id = 2
size = [1280, 720]
rotation_count = 1
error = 0.656
matrix = [[637.2, 0.0, 657.4], [0.0, 633.6, 378.2], [0.0, 0.0, 1.0]]
distortions = [0.1695, -0.2495, -0.00075, 0.0125, 0.1563]
translation = [0.0381, 0.6726, 1.5184]
rotation = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]

[cameras.1]
cam_id = 1
size = [1280, 720]
ignore = true
matrix = [[703.9, 0.0, 626.0], [0.0, 706.2, 348.9], [0.0, 0.0, 1.0]]
distortions = [0.19, -0.26, 0.003, -0.005, 0.115]
"""


def test_caliscope_read(tmp_path):
    path = tmp_path / "camera_array.toml"
    path.write_text(CALISCOPE)
    assert detect_format(path) == "caliscope"
    rig = read_calibration(path)
    assert rig.names == ["cam_0", "cam_2"]  # by id; cam_1 has ignore = true (and no pose)
    c0, c2 = rig
    assert c0.size == (1280, 720)
    np.testing.assert_array_equal(c0.K, [[894.5, 0, 624.0], [0, 896.9, 361.3], [0, 0, 1]])
    np.testing.assert_allclose(c0.rvec, [0.2, -1.1, 2.3], atol=1e-12)
    np.testing.assert_array_equal(c0.t, [-0.6425, 0.2629, 1.4515])
    np.testing.assert_array_equal(c2.R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # 3 x 3 (older files)
    np.testing.assert_array_equal(c2.dist, [0.1695, -0.2495, -0.00075, 0.0125, 0.1563])
    assert rig.metadata["caliscope_error_px"] == {"cam_0": 0.19, "cam_2": 0.656}
    assert rig.metadata["caliscope_rotation_count"] == {"cam_2": 1}


def test_caliscope_round_trip(tmp_path):
    path = tmp_path / "camera_array.toml"
    path.write_text(CALISCOPE)
    rig = read_calibration(path)
    back = read_calibration(write_calibration(rig, tmp_path / "again.toml", "caliscope"))
    assert_same_rig(rig, back, atol=1e-15)
    assert back.metadata == rig.metadata
    doc = tomllib.loads((tmp_path / "again.toml").read_text())
    assert sorted(doc["cameras"]) == ["0", "2"] and doc["cameras"]["2"]["cam_id"] == 2
    assert doc["cameras"]["2"]["rotation_count"] == 1 and doc["cameras"]["0"]["error"] == 0.19
    # A rig from elsewhere (names that are not cam_<n>): ids are the positions.
    named = Rig(tuple(c.replace(name=f"wall{i}") for i, c in enumerate(ring(3))))
    doc = tomllib.loads(caliscope_toml(named))
    assert sorted(doc["cameras"]) == ["0", "1", "2"]
    again = read_calibration(write_calibration(named, tmp_path / "n.toml", "caliscope"))
    assert again.names == ["cam_0", "cam_1", "cam_2"]
    for a, b in zip(named, again):
        np.testing.assert_allclose(b.K, a.K, atol=0)
        np.testing.assert_allclose(b.R, a.R, atol=1e-15)
        np.testing.assert_allclose(b.t, a.t, atol=0)


def test_caliscope_older_project_config(tmp_path):
    body = CALISCOPE.split("[cameras.2]")[0].replace("[cameras.0]\ncam_id = 0", "[cam_0]\nport = 0")
    path = tmp_path / "config.toml"
    path.write_text("CreationDate = 2023-05-06T11:12:27.631355\nfps_recording = 24\n\n" + body
                    + '\n[charuco]\ncolumns = 4\nrows = 5\ndictionary = "DICT_4X4_1000"\n')
    assert detect_format(path) == "caliscope"
    rig = read_calibration(path)
    assert rig.names == ["cam_0"] and rig[0].K[0, 0] == 894.5


def test_caliscope_unposed_camera(tmp_path):
    path = tmp_path / "camera_array.toml"
    path.write_text(CALISCOPE.replace("ignore = true", "ignore = false"))
    with pytest.raises(RigFileError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg and "[cameras.1] (camera 'cam_1')" in msg
    assert "rotation or translation" in msg


def test_caliscope_bad_matrix(tmp_path):
    path = tmp_path / "camera_array.toml"
    path.write_text(CALISCOPE.replace("[0.0, 633.6, 378.2], ", ""))
    with pytest.raises(RigFileError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg and "[cameras.2] (camera 'cam_2')" in msg and "'matrix'" in msg


# ---------------------------------------------------------------------- detection, unknown files
def test_detect_formats(tmp_path):
    assert detect_format(QCA) == "qualisys"
    assert FORMATS == ("anipose", "caliscope", "qualisys")
    p = ring(2).save(tmp_path / "a.toml")
    assert detect_format(p) == "anipose"
    c = write_calibration(ring(2), tmp_path / "c.toml", "caliscope")
    assert detect_format(c) == "caliscope"
    assert_same_rig(read_calibration(p), read_calibration(c))


@pytest.mark.parametrize("name, data", [
    ("notes.txt", b"hello, these are not cameras\n"),
    ("cal.json", b'{"cameras": []}'),
    ("image.dat", b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe"),
    ("settings.cfg", b"CreationDate = 2023-05-06\nfps = 24\n"),
])
def test_unknown_format(tmp_path, name, data):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(RigFileError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg and "known format" in msg
    for fmt in ("anipose", "caliscope", "Qualisys .qca"):
        assert fmt in msg


def test_unknown_format_name(tmp_path):
    with pytest.raises(RigFileError,
                       match=r"unknown calibration format 'vicon'.*anipose, caliscope, qualisys"):
        read_calibration(QCA, format="vicon")
    with pytest.raises(RigFileError, match=r"formats written are anipose, caliscope"):
        write_calibration(ring(1), tmp_path / "x.qca", "qualisys")
    assert not (tmp_path / "x.qca").exists()
