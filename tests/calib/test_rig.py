"""Rig: ordering, indexing, and the anipose-compatible TOML file."""

from __future__ import annotations

import datetime as dt
import os
import re
import stat
import tomllib
import warnings

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calib import Camera, CameraModelError, Rig, RigFileError

FIELDS = ("name", "size", "matrix", "distortions", "rotation", "translation")


def make_rig(n: int, seed: int = 0, metadata: dict | None = None) -> Rig:
    """``n`` cameras on a ring, each with its own size, intrinsics and lens."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        phi = 2 * np.pi * i / n
        position = (4.5 * np.cos(phi), 4.5 * np.sin(phi), 2.0 + 0.1 * i)
        target = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 1.0)
        w, h = (1280, 1024) if i % 2 == 0 else (2048, 1536)
        cam = Camera.look_at(
            f"cam{i}", (w, h), rng.uniform(900, 1900), position, target,
            dist=(rng.uniform(-0.3, 0.1), rng.uniform(-0.05, 0.1), rng.normal(0, 1e-3),
                  rng.normal(0, 1e-3), rng.uniform(-0.02, 0.02)),
            principal_point=((w - 1) / 2 + rng.normal(0, 5), (h - 1) / 2 + rng.normal(0, 5)),
        )
        fy = cam.K[0, 0] * rng.uniform(0.999, 1.001)  # non-square pixels
        cams.append(cam.replace(K=np.array([[cam.K[0, 0], 0, cam.K[0, 2]],
                                            [0, fy, cam.K[1, 2]], [0, 0, 1]])))
    return Rig(tuple(cams), metadata=metadata or {})


def assert_same_camera(a: Camera, b: Camera, atol: float = 1e-12) -> None:
    assert a.name == b.name
    assert a.size == b.size
    assert all(type(v) is int for v in b.size)
    for f in ("K", "dist", "R", "t"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=0, atol=atol, err_msg=f)


def assert_same_rig(a: Rig, b: Rig, atol: float = 1e-12) -> None:
    assert b.names == a.names
    for ca, cb in zip(a, b, strict=True):
        assert_same_camera(ca, cb, atol)


def unpadded(doc: dict) -> dict:
    """A document with the older, unpadded table keys (``cam_0``, ``cam_1``, ...), as older files have."""
    return {(f"cam_{int(k[4:])}" if re.fullmatch(r"cam_\d+", k) else k): v for k, v in doc.items()}


def write_doc(path, doc: dict):
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path


# --------------------------------------------------------------------------- round trip

METADATA = {
    "date": "2024-05-01",
    "rms_px": 0.213,
    "n_frames": np.int64(2000),
    "created": dt.datetime(2024, 5, 1, 12, 30, 5),
    "wand": {"length_m": 0.5, "markers_m": np.array([0.0, 0.2, 0.5]),
             "vendor": {"model": "T-500", "serial": 17}},
    "notes": ("first", "second"),
    "flags": [True, False],
}


@pytest.mark.parametrize("n", [1, 3, 12])
def test_save_load_round_trip(tmp_path, n):
    rig = make_rig(n, seed=n, metadata=METADATA)
    out = rig.save(tmp_path / "calibration.toml")
    assert out == tmp_path / "calibration.toml"
    back = Rig.load(out)
    assert len(back) == n
    assert_same_rig(rig, back)
    # Translations, intrinsics and lens go through the file bit for bit.
    for a, b in zip(rig, back, strict=True):
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.dist, a.dist)
        np.testing.assert_array_equal(b.t, a.t)
    m = back.metadata
    assert m["units"] == "m" and m["n_cameras"] == n
    assert m["date"] == "2024-05-01" and m["rms_px"] == 0.213
    assert m["n_frames"] == 2000 and type(m["n_frames"]) is int
    assert m["created"] == dt.datetime(2024, 5, 1, 12, 30, 5)
    assert m["wand"] == {"length_m": 0.5, "markers_m": [0.0, 0.2, 0.5],
                         "vendor": {"model": "T-500", "serial": 17}}
    assert m["notes"] == ["first", "second"]
    assert m["flags"] == [True, False]
    # Saving the loaded rig again changes nothing.
    again = Rig.load(back.save(tmp_path / "again.toml"))
    assert_same_rig(back, again, atol=1e-14)
    assert again.metadata == back.metadata


def test_twelve_cameras_keep_numeric_order(tmp_path):
    rig = make_rig(12)
    path = rig.save(tmp_path / "c.toml")
    doc = tomllib.loads(path.read_text())
    assert [k for k in doc if k != "metadata"] == [f"cam_{i:02d}" for i in range(12)]
    back = Rig.load(path)
    assert back.names == [f"cam{i}" for i in range(12)]
    assert back.index("cam10") == 10 and back.index("cam11") == 11
    assert back.index("cam9") == 9
    # Zero-padded keys sort as text (aniposelib's way) in the rig's order.
    tables = [k for k in sorted(doc) if k != "metadata"]
    assert [doc[k]["name"] for k in tables] == [f"cam{i}" for i in range(12)]


def test_tables_out_of_order_in_file_are_ordered_by_number(tmp_path):
    doc = unpadded(make_rig(12).to_dict())
    shuffled = {k: doc[k] for k in ["metadata", "cam_10", "cam_2", "cam_11", "cam_0", "cam_1",
                                    "cam_3", "cam_9", "cam_4", "cam_5", "cam_8", "cam_6",
                                    "cam_7"]}
    back = Rig.load(write_doc(tmp_path / "s.toml", shuffled))
    assert back.names == [f"cam{i}" for i in range(12)]


def test_other_table_names_keep_file_order(tmp_path):
    doc = unpadded(make_rig(3).to_dict())
    named = {"right": doc["cam_2"], "left": doc["cam_0"], "middle": doc["cam_1"]}
    back = Rig.load(write_doc(tmp_path / "n.toml", named))
    assert back.names == ["cam2", "cam0", "cam1"]
    assert back.metadata == {}


def test_metadata_cannot_contradict_the_file(tmp_path):
    rig = Rig.load(make_rig(3, metadata={"rms_px": 0.3}).save(tmp_path / "a.toml"))
    assert rig.metadata["n_cameras"] == 3
    fewer = Rig(rig.cameras[:2], metadata={**rig.metadata, "units": "mm"})
    back = Rig.load(fewer.save(tmp_path / "b.toml"))
    assert back.metadata == {"rms_px": 0.3, "units": "m", "n_cameras": 2}


def test_metadata_none_is_dropped(tmp_path):
    back = Rig.load(make_rig(1, metadata={"a": None, "b": {"c": None, "d": 1}})
                    .save(tmp_path / "x.toml"))
    assert "a" not in back.metadata and back.metadata["b"] == {"d": 1}


def test_half_turn_rotations_round_trip(tmp_path):
    # A camera on the +y axis aimed at the origin has a rotation of exactly pi;
    # one 10 um off it is within 1e-5 rad of pi, where cv2.Rodrigues snaps to pi.
    cams = [Camera.look_at(f"c{i}", (1280, 1024), 1200.0, (dx, 4.5, 2.6), (0.0, 0.0, 1.0))
            for i, dx in enumerate([0.0, 1e-5, -1e-6, 1e-3])]
    rig = Rig(tuple(cams))
    assert_same_rig(rig, Rig.load(rig.save(tmp_path / "h.toml")), atol=1e-14)


# --------------------------------------------------------------------------- access


def test_indexing_by_name_and_position():
    rig = make_rig(3)
    assert rig["cam1"] is rig.cameras[1]
    assert rig[0] is rig.cameras[0] and rig[-1] is rig.cameras[2]
    assert rig[np.int64(2)] is rig.cameras[2]
    assert [c.name for c in rig] == rig.names == ["cam0", "cam1", "cam2"]
    assert "cam2" in rig and "cam3" not in rig and 0 not in rig
    assert rig.index("cam2") == 2
    with pytest.raises(IndexError):
        rig[3]


def test_unknown_name_names_the_cameras():
    rig = make_rig(3)
    for lookup in (lambda: rig["camX"], lambda: rig.index("camX")):
        with pytest.raises(KeyError) as info:
            lookup()
        msg = str(info.value)
        assert "'camX'" in msg and "'cam0'" in msg and "'cam1'" in msg and "'cam2'" in msg


def test_rig_validation():
    cams = make_rig(3).cameras
    with pytest.raises(CameraModelError, match="unique.*cam1"):
        Rig((cams[0], cams[1], cams[2].replace(name="cam1")))
    with pytest.raises(CameraModelError, match="at least one"):
        Rig(())
    with pytest.raises(CameraModelError, match="Camera"):
        Rig((cams[0], "cam1"))
    # A list or generator is accepted and stored as a tuple; metadata is copied.
    meta = {"a": 1}
    rig = Rig(c for c in cams)
    assert isinstance(rig.cameras, tuple) and len(rig) == 3
    rig2 = Rig(list(cams), metadata=meta)
    meta["a"] = 2
    assert rig2.metadata == {"a": 1}


def test_project_and_centers():
    rig = make_rig(3)
    X = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.4]])
    p = rig.project(X)
    assert p.shape == (3, 2, 2)
    for i, c in enumerate(rig):
        np.testing.assert_array_equal(p[i], c.project(X))
    c = rig.centers()
    assert c.shape == (3, 3)
    np.testing.assert_allclose(c[1], (4.5 * np.cos(2 * np.pi / 3), 4.5 * np.sin(2 * np.pi / 3),
                                      2.1), atol=1e-12)


# --------------------------------------------------------------------------- writing


def test_save_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "calib.toml"
    make_rig(3).save(path)
    assert sorted(os.listdir(tmp_path)) == ["calib.toml"]
    make_rig(1, seed=5).save(path)
    assert sorted(os.listdir(tmp_path)) == ["calib.toml"]
    assert len(Rig.load(path)) == 1


def test_failed_save_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "calib.toml"
    make_rig(3).save(path)
    before = path.read_bytes()

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        make_rig(1).save(path)
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["calib.toml"]
    assert path.read_bytes() == before


def test_save_makes_parents_and_honours_umask(tmp_path):
    old = os.umask(0o022)
    try:
        path = make_rig(1).save(tmp_path / "a" / "b" / "calib.toml")
    finally:
        os.umask(old)
    assert path.is_file()
    # Like an ordinary write: readable by others, not mkstemp's private 0o600.
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_file_layout_is_anipose(tmp_path):
    rig = make_rig(2)
    doc = tomllib.loads(rig.save(tmp_path / "c.toml").read_text())
    assert list(doc) == ["cam_00", "cam_01", "metadata"]
    t = doc["cam_01"]
    assert set(t) == set(FIELDS)
    assert t["name"] == "cam1" and t["size"] == [2048, 1536]
    assert np.shape(t["matrix"]) == (3, 3) and len(t["distortions"]) == 5
    assert len(t["rotation"]) == 3 and len(t["translation"]) == 3
    np.testing.assert_allclose(Rotation.from_rotvec(t["rotation"]).as_matrix(), rig[1].R,
                               atol=1e-14)


# --------------------------------------------------------------------------- reading


def test_rotation_as_matrix_is_read(tmp_path):
    rig = make_rig(3)
    doc = unpadded(rig.to_dict())
    doc["cam_1"]["rotation"] = rig[1].R.tolist()
    back = Rig.load(write_doc(tmp_path / "m.toml", doc))
    np.testing.assert_array_equal(back[1].R, rig[1].R)
    assert_same_rig(rig, back)


@pytest.mark.parametrize("bad", [
    "scaled", "reflected", "sheared",
])
def test_rotation_matrix_that_is_not_a_rotation_is_rejected(tmp_path, bad):
    rig = make_rig(3)
    R = rig[1].R
    R_bad = {"scaled": 1.05 * R, "reflected": R @ np.diag([1.0, -1.0, 1.0]),
             "sheared": R + np.triu(np.full((3, 3), 0.01), 1)}[bad]
    doc = unpadded(rig.to_dict())
    doc["cam_1"]["rotation"] = R_bad.tolist()
    with pytest.raises(RigFileError, match=r"\[cam_1\] \(camera 'cam1'\).*'rotation'"):
        Rig.load(write_doc(tmp_path / "m.toml", doc))


def test_short_distortion_is_padded_with_zeros(tmp_path):
    doc = unpadded(make_rig(1).to_dict())
    doc["cam_0"]["distortions"] = [-0.2, 0.05, 0.001, 0.002]
    back = Rig.load(write_doc(tmp_path / "d.toml", doc))
    np.testing.assert_array_equal(back[0].dist, [-0.2, 0.05, 0.001, 0.002, 0.0])


def _load_error(tmp_path, doc) -> str:
    path = write_doc(tmp_path / "bad.toml", doc)
    with pytest.raises(RigFileError) as info:
        Rig.load(path)
    assert isinstance(info.value, ValueError)
    msg = str(info.value)
    assert str(path) in msg
    return msg


@pytest.mark.parametrize("field", FIELDS)
def test_missing_field(tmp_path, field):
    doc = unpadded(make_rig(3).to_dict())
    del doc["cam_1"][field]
    msg = _load_error(tmp_path, doc)
    assert "[cam_1]" in msg and "missing" in msg and field in msg
    if field != "name":
        assert "'cam1'" in msg


BAD_VALUES = {
    "size_shape": ("size", [1280, 1024, 3], "shape"),
    "size_zero": ("size", [0, 1024], "positive"),
    "size_negative": ("size", [1280, -1024], "positive"),
    "size_fraction": ("size", [1280.5, 1024], "integers"),
    "size_text": ("size", "1280x1024", "must be numbers"),
    "matrix_shape": ("matrix", [[1000.0, 0.0, 640.0], [0.0, 1000.0, 512.0]], "shape"),
    "matrix_ragged": ("matrix", [[1000.0, 0.0, 640.0], [0.0, 1000.0], [0.0, 0.0, 1.0]], "matrix"),
    "matrix_negative_f": ("matrix", [[-1000.0, 0.0, 640.0], [0.0, 1000.0, 512.0],
                                     [0.0, 0.0, 1.0]], "focal"),
    "matrix_zero_fy": ("matrix", [[1000.0, 0.0, 640.0], [0.0, 0.0, 512.0], [0.0, 0.0, 1.0]],
                       "focal"),
    "matrix_skew": ("matrix", [[1000.0, 3.0, 640.0], [0.0, 1000.0, 512.0], [0.0, 0.0, 1.0]],
                    "must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"),
    "matrix_nan": ("matrix", [[float("nan"), 0.0, 640.0], [0.0, 1000.0, 512.0],
                              [0.0, 0.0, 1.0]], "non-finite"),
    "distortions_long": ("distortions", [0.0] * 8, "shape"),
    "distortions_inf": ("distortions", [0.0, 0.0, 0.0, 0.0, float("inf")], "non-finite"),
    "rotation_shape": ("rotation", [0.1, 0.2, 0.3, 0.4], "shape"),
    "rotation_nan": ("rotation", [0.1, float("nan"), 0.3], "non-finite"),
    "rotation_table": ("rotation", {"x": 1.0}, "rotation"),
    "translation_shape": ("translation", [1.0, 2.0], "shape"),
    "translation_inf": ("translation", [1.0, float("-inf"), 2.0], "non-finite"),
    "translation_text": ("translation", ["a", "b", "c"], "must be numbers"),
}


@pytest.mark.parametrize("case", sorted(BAD_VALUES))
def test_bad_field_value(tmp_path, case):
    field, value, fragment = BAD_VALUES[case]
    doc = unpadded(make_rig(3).to_dict())
    doc["cam_1"][field] = value
    msg = _load_error(tmp_path, doc)
    assert "[cam_1]" in msg and "'cam1'" in msg and fragment in msg
    assert f"field '{field}'" in msg


def _matrix(**entries) -> list:
    """cam_1's matrix of ``make_rig(3)`` (2048 x 1536 px) with some entries replaced."""
    K = np.array(make_rig(3)[1].K)
    for key, v in entries.items():
        K[int(key[1]), int(key[2])] = v
    return K.tolist()


# field, value for cam_1 (2048 x 1536 px), fragments the message must hold: the value, the range.
ABSURD = {
    "fx_tiny": ("matrix", _matrix(k00=1e-300), ["fx = 1e-300 px", "[0.001, 1e+06] px"]),
    "fy_huge": ("matrix", _matrix(k11=2e6), ["fy = 2000000.0 px", "[0.001, 1e+06] px"]),
    "fx_negative": ("matrix", _matrix(k00=-900.0), ["fx = -900.0 px", "[0.001, 1e+06] px"]),
    "cx_far": ("matrix", _matrix(k02=1e12), ["cx = 1000000000000.0 px", "[-4096, 6144] px"]),
    "cx_just_left": ("matrix", _matrix(k02=-4096.5), ["cx = -4096.5 px", "[-4096, 6144] px"]),
    "cy_far_up": ("matrix", _matrix(k12=-3073.0), ["cy = -3073.0 px", "[-3072, 4608] px"]),
    "cy_just_below": ("matrix", _matrix(k12=4608.25), ["cy = 4608.25 px", "[-3072, 4608] px"]),
    "k1_huge": ("distortions", [1e6, 0.0, 0.0, 0.0, 0.0], ["k1 = 1000000.0", "[-1000, 1000]"]),
    "k2_huge": ("distortions", [0.0, -1000.5, 0.0, 0.0, 0.0], ["k2 = -1000.5", "[-1000, 1000]"]),
    "k3_huge": ("distortions", [0.0, 0.0, 0.0, 0.0, 3e4], ["k3 = 30000.0", "[-1000, 1000]"]),
    "p1_huge": ("distortions", [0.0, 0.0, 1.5, 0.0, 0.0], ["p1 = 1.5", "[-1, 1]"]),
    "p2_huge": ("distortions", [0.0, 0.0, 0.0, -2.0, 0.0], ["p2 = -2.0", "[-1, 1]"]),
    "size_bools": ("size", [True, True], ["[True, True]", "true/false is not a size"]),
    "size_one_bool": ("size", [2048, False], ["[2048, False]", "true/false is not a size"]),
    "size_wide": ("size", [70000, 1536], ["width = 70000 px", "[1, 65535] px"]),
    "size_tall": ("size", [2048, 65536], ["height = 65536 px", "[1, 65535] px"]),
    "translation_far": ("translation", [1e5, 0.0, 0.0], ["length 100000 m", "[0, 10000] m"]),
}


@pytest.mark.parametrize("case", sorted(ABSURD))
def test_absurd_value_is_refused_naming_file_camera_field_value_and_range(tmp_path, case):
    field, value, fragments = ABSURD[case]
    doc = unpadded(make_rig(3).to_dict())
    doc["cam_1"][field] = value
    msg = _load_error(tmp_path, doc)
    assert "[cam_1] (camera 'cam1')" in msg and f"field '{field}'" in msg
    for fragment in fragments:
        assert fragment in msg


def test_absurd_values_fail_at_load_without_warnings(tmp_path):
    # fx = 1e-300 used to load, then drop the camera later after a burst of RuntimeWarnings.
    doc = unpadded(make_rig(3).to_dict())
    doc["cam_1"]["matrix"] = _matrix(k00=1e-300, k11=1e-300)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert "fx = 1e-300" in _load_error(tmp_path, doc)


def test_values_at_the_edges_of_the_ranges_load(tmp_path):
    doc = unpadded(make_rig(3).to_dict())
    edges = {  # cam_0: 1280 x 1024 px, cam_1: 2048 x 1536 px, cam_2: 1280 x 1024 px
        "cam_0": {"matrix": [[1e-3, 0.0, -2560.0], [0.0, 1e6, 3072.0], [0.0, 0.0, 1.0]],
                  "distortions": [1e3, -1e3, 1.0, -1.0, 1e3], "translation": [1e4, 0.0, 0.0]},
        "cam_1": {"matrix": [[1e6, 0.0, 6144.0], [0.0, 1e-3, -3072.0], [0.0, 0.0, 1.0]],
                  "size": [2048.0, 1536.0]},  # integral floats are sizes
        "cam_2": {"size": [65535, 1024], "translation": [6e3, -8e3, 0.0]},  # |t| = 1e4 m
    }
    for key, fields in edges.items():
        doc[key].update(fields)
    rig = Rig.load(write_doc(tmp_path / "edges.toml", doc))
    np.testing.assert_array_equal(rig[0].K, edges["cam_0"]["matrix"])
    np.testing.assert_array_equal(rig[0].dist, edges["cam_0"]["distortions"])
    np.testing.assert_array_equal(rig[1].K, edges["cam_1"]["matrix"])
    assert rig[1].size == (2048, 1536) and all(type(v) is int for v in rig[1].size)
    assert rig[2].size == (65535, 1024)
    np.testing.assert_array_equal(rig[2].t, [6e3, -8e3, 0.0])


BAD_NAMES = ["../escape", "../../etc/passwd", "/etc/passwd", "frames/cam0", "a\\b",
             "C:\\Windows", "..", ".", ".hidden", "cam..0", "cam 1", "cam\n", "caméra", "a:b",
             "x" * 65, ""]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_unsafe_camera_name_in_file_is_refused(tmp_path, name):
    doc = unpadded(make_rig(3).to_dict())
    doc["cam_1"]["name"] = name
    msg = _load_error(tmp_path, doc)
    assert "[cam_1]" in msg and "field 'name'" in msg and repr(name) in msg
    if name:
        assert "allowed:" in msg and "letters, digits" in msg


@pytest.mark.parametrize("name", ["A", "cam_1", "cam7", "28513", "Miqus_3.left", "x" * 64,
                                  "v1.2-rear", "_tmp"])
def test_real_world_camera_names_load(tmp_path, name):
    doc = unpadded(make_rig(2).to_dict())
    doc["cam_1"]["name"] = name
    assert Rig.load(write_doc(tmp_path / "n.toml", doc)).names == ["cam0", name]


def test_names_differing_only_in_case_are_refused(tmp_path):
    cams = make_rig(2).cameras
    with pytest.raises(CameraModelError, match="more than case.*'cam0'.*'CAM0'"):
        Rig((cams[0], cams[1].replace(name="CAM0")))
    doc = unpadded(make_rig(2).to_dict())
    doc["cam_1"]["name"] = "Cam0"
    assert "more than case" in _load_error(tmp_path, doc)


def test_the_suites_own_rigs_load(tmp_path):
    from datasets.rigs import default_studio, study_rig

    for rig in (default_studio(), default_studio(n_cameras=12, size=(2048, 1536)), study_rig()):
        assert_same_rig(rig, Rig.load(rig.save(tmp_path / "r.toml")), atol=1e-14)


# Written by aniposelib 0.8.0 (CameraGroup.dump, through the toml package) for four
# cameras: two wide 1920 x 1080 lenses, a machine-vision lens, and a wide lens whose
# 5-term fit ran off (k2 = 3.21, k3 = -41.7 nearly cancel over the image).
ANIPOSE_FILE = """\
[cam_0]
name = "A"
size = [ 1920, 1080,]
matrix = [ [ 915.3, 0.0, 958.1,], [ 0.0, 913.8, 541.7,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.2712, 0.1093, 0.00041, -0.00027, -0.0228,]
rotation = [ 1.6227564144208921, 1.6227564144208921, -0.8760510554371227,]
translation = [ 0.0, 7.642589746575958e-18, 3.8275318418009276,]

[cam_1]
name = "B"
size = [ 1920, 1080,]
matrix = [ [ 921.7, 0.0, 962.4,], [ 0.0, 920.2, 536.2,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.265, 0.0981, -0.00018, 0.00052, -0.0174,]
rotation = [ 8.463758771545985e-17, 2.764473406516486, -1.4924111986153465,]
translation = [ 0.0, 7.642589746575958e-18, 3.8275318418009276,]

[cam_2]
name = "cam_1"
size = [ 2048, 1536,]
matrix = [ [ 1765.2, 0.0, 1031.8,], [ 0.0, 1764.9, 770.3,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.0812, 0.1347, 0.0, 0.0, -0.0413,]
rotation = [ 1.6227564144208917, -1.6227564144208917, 0.8760510554371225,]
translation = [ -2.0325745446249618e-33, 7.642589746575958e-18, 3.8275318418009276,]

[cam_3]
name = "28513"
size = [ 1280, 1024,]
matrix = [ [ 612.4, 0.0, 647.0,], [ 0.0, 611.9, 503.3,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.38, 3.21, 0.0011, -0.0009, -41.7,]
rotation = [ 2.1515526803625673, -1.9761690774021945e-16, 1.0668421893733289e-16,]
translation = [ 0.0, 7.642589746575958e-18, 3.8275318418009276,]

[metadata]
adjusted = true
error = 0.4187
"""


def test_aniposelib_written_file_with_wide_lenses_loads(tmp_path):
    path = tmp_path / "calibration.toml"
    path.write_text(ANIPOSE_FILE)
    rig = Rig.load(path)
    assert rig.names == ["A", "B", "cam_1", "28513"]
    assert [c.size for c in rig] == [(1920, 1080), (1920, 1080), (2048, 1536), (1280, 1024)]
    np.testing.assert_array_equal(rig["28513"].dist, [-0.38, 3.21, 0.0011, -0.0009, -41.7])
    np.testing.assert_array_equal(rig["A"].K, [[915.3, 0, 958.1], [0, 913.8, 541.7], [0, 0, 1]])
    # Every camera sits 3.8 m from the origin, aimed at it: the origin is on its principal point.
    for cam in rig:
        assert np.linalg.norm(cam.center) == pytest.approx(3.8275318418009276, abs=1e-12)
        np.testing.assert_allclose(cam.project([[0.0, 0.0, 0.0]]), [cam.K[:2, 2]], atol=1e-9)
    assert rig.metadata == {"adjusted": True, "error": 0.4187}


HAND_WRITTEN = """\
# written by hand, inline arrays
[cam_0]
name = "A"
size = [640, 480]
matrix = [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]
distortions = [-0.1, 0.01, 0.0, 0.0, 0.0]
rotation = [0.0, 0.0, 0.0]
translation = TRANSLATION

[metadata]
units = "m"
"""


def test_hand_written_file(tmp_path):
    path = tmp_path / "hand.toml"
    path.write_text(HAND_WRITTEN.replace("TRANSLATION", "[0.1, -0.2, 3.0]"))
    cam = Rig.load(path)["A"]
    assert cam.size == (640, 480)
    np.testing.assert_array_equal(cam.R, np.eye(3))
    np.testing.assert_array_equal(cam.t, [0.1, -0.2, 3.0])
    np.testing.assert_allclose(cam.project([[-0.1, 0.2, 0.0]]), [[319.5, 239.5]], atol=1e-12)


@pytest.mark.parametrize("literal", ["[nan, 0.0, 1.0]", "[0.0, +inf, 1.0]", "[0.0, 1.0, -inf]"])
def test_nan_and_inf_literals_in_text(tmp_path, literal):
    path = tmp_path / "bad.toml"
    path.write_text(HAND_WRITTEN.replace("TRANSLATION", literal))
    with pytest.raises(RigFileError, match=r"\[cam_0\] \(camera 'A'\).*'translation'.*finite"):
        Rig.load(path)


def test_bad_name_and_non_table(tmp_path):
    doc = unpadded(make_rig(2).to_dict())
    doc["cam_1"]["name"] = 7
    msg = _load_error(tmp_path, doc)
    assert "[cam_1]" in msg and "'name'" in msg
    doc = unpadded(make_rig(2).to_dict())
    doc["cam_1"] = [1, 2, 3]
    assert "[cam_1] must be a table" in _load_error(tmp_path, doc)
    doc = unpadded(make_rig(2).to_dict())
    doc["metadata"] = "none"
    assert "[metadata]" in _load_error(tmp_path, doc)


def test_duplicate_names_in_file(tmp_path):
    doc = unpadded(make_rig(3).to_dict())
    doc["cam_2"]["name"] = "cam0"
    msg = _load_error(tmp_path, doc)
    assert "unique" in msg and "cam0" in msg


def test_fisheye_table_is_rejected(tmp_path):
    # aniposelib marks fisheye cameras; reading one as a pinhole would be silently wrong.
    doc = unpadded(make_rig(2).to_dict())
    doc["cam_1"]["fisheye"] = True
    doc["cam_1"]["distortions"] = [0.01, -0.002, 0.0003, 0.0]
    msg = _load_error(tmp_path, doc)
    assert "[cam_1]" in msg and "'cam1'" in msg and "fisheye" in msg


@pytest.mark.parametrize("text", [
    "this is not toml = = [",
    "[cam_0]\nname = 'a'\nname = 'b'\n",
    "[cam_0\nname = 'x'",
])
def test_not_toml(tmp_path, text):
    path = tmp_path / "x.toml"
    path.write_text(text)
    with pytest.raises(RigFileError, match="not a valid TOML"):
        Rig.load(path)


def test_not_text(tmp_path):
    path = tmp_path / "x.toml"
    path.write_bytes(b"\xff\xfe\x00\x81 binary")
    with pytest.raises(RigFileError, match=f"{re.escape(str(path))}.*not a valid TOML"):
        Rig.load(path)


@pytest.mark.parametrize("text", ["", "\n# only a comment\n", "[metadata]\nunits = 'm'\n"])
def test_no_camera_tables(tmp_path, text):
    path = tmp_path / "empty.toml"
    path.write_text(text)
    with pytest.raises(RigFileError, match=f"{re.escape(str(path))}.*no camera tables"):
        Rig.load(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        Rig.load(tmp_path / "nope.toml")
    with pytest.raises(FileNotFoundError):
        Rig.load(str(tmp_path / "nope.toml"))


# --------------------------------------------------------------------------- property


_NAME_TAIL = st.from_regex(r"[A-Za-z0-9_.\-]{0,58}", fullmatch=True).filter(
    lambda s: ".." not in s)


def _random_camera(i: int, data) -> Camera:
    """A camera anywhere in the plausible ranges, edges included, with a random safe name."""
    axis = data.draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(
        lambda a: np.linalg.norm(a) > 1e-3))
    angle = data.draw(st.floats(0.0, np.pi))
    R = Rotation.from_rotvec(angle * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    w = data.draw(st.integers(1, 65535))
    h = data.draw(st.integers(1, 65535))
    fx = data.draw(st.floats(1e-3, 1e6))
    fy = data.draw(st.floats(1e-3, 1e6))
    cx = data.draw(st.floats(-2.0 * w, 3.0 * w))
    cy = data.draw(st.floats(-2.0 * h, 3.0 * h))
    k = st.floats(-1e3, 1e3)
    p = st.floats(-1.0, 1.0)
    dist = data.draw(st.tuples(k, k, p, p, k))
    t = data.draw(st.tuples(*[st.floats(-5e3, 5e3)] * 3))  # |t| <= 8.7 km
    name = data.draw(_NAME_TAIL)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    # "<i>-" keeps names unique, also ignoring case, and never starting with '.'.
    return Camera(f"{i}-{name}", (w, h), K, dist=dist, R=R, t=t)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data(), n=st.integers(1, 12))
def test_round_trip_property(tmp_path, data, n):
    rig = Rig(tuple(_random_camera(i, data) for i in range(n)))
    back = Rig.load(rig.save(tmp_path / "p.toml"))
    assert back.names == rig.names
    for a, b in zip(rig, back, strict=True):
        assert b.size == a.size
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.dist, a.dist)
        np.testing.assert_array_equal(b.t, a.t)
        np.testing.assert_allclose(b.R, a.R, rtol=0, atol=1e-14)


# --------------------------------------------------------------------------- aniposelib


def _aniposelib_cameras():
    # aniposelib 0.8.0 imports without warnings, so the strict filter stays on.
    return pytest.importorskip("aniposelib.cameras")


@pytest.mark.parametrize("n", [3, 12])
def test_aniposelib_reads_our_file(tmp_path, n):
    ap = _aniposelib_cameras()
    rig = make_rig(n, metadata={"rms_px": 0.2})
    path = rig.save(tmp_path / "ours.toml")
    group = ap.CameraGroup.load(str(path))
    theirs = {c.get_name(): c for c in group.cameras}
    assert sorted(theirs) == sorted(rig.names)
    if n <= 10:  # aniposelib orders tables as text; the same as ours below cam_10
        assert group.get_names() == rig.names
    X = np.array([[0.0, 0.0, 1.0], [0.4, -0.3, 1.6], [-0.5, 0.2, 0.4]])
    for cam in rig:
        a = theirs[cam.name]
        np.testing.assert_array_equal(a.get_camera_matrix(), cam.K)
        np.testing.assert_array_equal(a.get_distortions(), cam.dist)
        np.testing.assert_array_equal(a.get_translation(), cam.t)
        np.testing.assert_array_equal(a.get_rotation(), cam.rvec)
        assert list(a.get_size()) == list(cam.size)
        np.testing.assert_allclose(a.get_extrinsics_mat()[:3, :3], cam.R, rtol=0, atol=1e-14)
        # aniposelib projects with cv2.projectPoints: the same pixels as ours.
        np.testing.assert_allclose(a.project(X).reshape(-1, 2), cam.project(X),
                                   rtol=0, atol=1e-9)
    assert group.metadata["rms_px"] == 0.2 and group.metadata["n_cameras"] == n


@pytest.mark.parametrize("n", [3, 12])
def test_we_read_aniposelib_file(tmp_path, n):
    ap = _aniposelib_cameras()
    rng = np.random.default_rng(n)
    cams = []
    for i in range(n):
        K = np.array([[rng.uniform(800, 2000), 0, rng.uniform(600, 700)],
                      [0, rng.uniform(800, 2000), rng.uniform(480, 540)], [0, 0, 1]])
        cams.append(ap.Camera(
            matrix=K, dist=rng.normal(0, 0.05, 5), size=[1280 + 2 * i, 1024],
            rvec=Rotation.random(random_state=int(rng.integers(1 << 31))).as_rotvec(),
            tvec=rng.uniform(-5, 5, 3), name=f"view{i}",
        ))
    group = ap.CameraGroup(cams, metadata={"adjusted": True, "error": 0.7})
    path = tmp_path / "theirs.toml"
    group.dump(str(path))
    rig = Rig.load(path)
    assert rig.names == [f"view{i}" for i in range(n)]  # dump order, not text order
    for cam, a in zip(rig, cams, strict=True):
        np.testing.assert_array_equal(cam.K, a.get_camera_matrix())
        np.testing.assert_array_equal(cam.dist, a.get_distortions())
        np.testing.assert_array_equal(cam.t, a.get_translation())
        np.testing.assert_allclose(cam.rvec, a.get_rotation(), rtol=0, atol=1e-13)
        np.testing.assert_allclose(cam.R, a.get_extrinsics_mat()[:3, :3], rtol=0, atol=1e-14)
        assert cam.size == tuple(a.get_size())
    assert rig.metadata == {"adjusted": True, "error": 0.7}


def test_a_file_nested_too_deeply_is_a_clear_error(tmp_path):
    from calib import RigFileError

    p = tmp_path / "deep.toml"
    p.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(RigFileError, match="nested too deeply"):
        Rig.load(p)
