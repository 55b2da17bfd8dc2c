"""Takes on disk: write, read back bit-exact, atomicity, image folders and videos."""

from __future__ import annotations

import importlib.metadata
import json

import cv2
import numpy as np
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal

from calib import Camera, CameraModelError, Rig, RigFileError
from datasets.takes import Take, TakeError, open_take, write_take

W, H = 64, 48


def make_rig(n: int = 2) -> Rig:
    return Rig(tuple(
        Camera.look_at(f"cam{i}", (W, H), 50.0, (3.0 * (-1) ** i, 0.5 * i, 2.0), (0.0, 0.0, 1.0))
        for i in range(n)
    ))


def random_frames(n_frames: int, n_cams: int = 2, dtype=np.uint8, seed: int = 0, start: int = 0):
    rng = np.random.default_rng(seed)
    hi = np.iinfo(dtype).max
    return [(start + f, [rng.integers(0, hi, (H, W), dtype=dtype, endpoint=True)
                         for _ in range(n_cams)]) for f in range(n_frames)]


def leftovers(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_images_round_trip_bit_exact(tmp_path, dtype):
    rig = make_rig()
    frames = random_frames(4, dtype=dtype, start=10)
    if dtype == np.uint16:
        assert max(int(im.max()) for _, ims in frames for im in ims) > 255
    take = write_take(tmp_path / "take", rig, iter(frames))
    assert isinstance(take, Take)
    assert take.cameras == ["cam0", "cam1"]
    assert take.frames == [10, 11, 12, 13] and len(take) == 4
    assert take.rig.names == rig.names and take.rig["cam1"].size == (W, H)
    np.testing.assert_allclose(take.rig["cam1"].K, rig["cam1"].K)
    for f, images in frames:
        for cam, expected in zip(rig.names, images, strict=True):
            got = take.image(cam, f)
            assert got.dtype == dtype and got.shape == (H, W)
            np.testing.assert_array_equal(got, expected)
    reopened = open_take(tmp_path / "take")
    seen = [f for f, _ in reopened.iter_frames()]
    assert seen == [10, 11, 12, 13]
    for (f, images), (g, by_cam) in zip(frames, reopened.iter_frames(), strict=True):
        assert f == g and list(by_cam) == ["cam0", "cam1"]
        np.testing.assert_array_equal(by_cam["cam1"], images[1])
    cam0 = list(reopened.iter_camera("cam0"))
    assert [f for f, _ in cam0] == seen
    np.testing.assert_array_equal(cam0[2][1], frames[2][1][0])


def test_unknown_camera_or_frame_is_keyerror(tmp_path):
    take = write_take(tmp_path / "t", make_rig(), random_frames(2))
    with pytest.raises(KeyError, match="cam9"):
        take.image("cam9", 0)
    with pytest.raises(KeyError, match="frame 5"):
        take.image("cam0", 5)
    with pytest.raises(KeyError, match="nope"):
        take.iter_frames(["cam0", "nope"])


def test_truth_tables_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    truth3d = pd.DataFrame({"frame": np.repeat([0, 1], 3), "point": np.tile([0, 1, 2], 2),
                            "x": rng.normal(size=6), "y": rng.normal(size=6),
                            "z": rng.normal(size=6)})
    truth2d = pd.DataFrame({"frame": [0, 0, 1, 1], "camera": ["cam0", "cam1"] * 2,
                            "point": [0, 0, 0, 0], "x": rng.uniform(0, W, 4),
                            "y": [1.5, np.nan, 3.25, 4.0]})
    take = write_take(tmp_path / "t", make_rig(), random_frames(2),
                      truth3d=truth3d, truth2d=truth2d)
    assert take.has_truth
    assert_frame_equal(take.truth3d, truth3d)
    assert_frame_equal(open_take(take.path).truth2d, truth2d)
    assert (take.path / "truth.parquet").is_file() and (take.path / "truth2d.parquet").is_file()

    plain = write_take(tmp_path / "p", make_rig(), random_frames(1))
    assert not plain.has_truth and plain.truth3d is None and plain.truth2d is None


def test_manifest_contents_and_determinism(tmp_path):
    kwargs = dict(scene="wand dance", params={"n_markers": np.int64(3), "radius_m": 0.007,
                                              "tags": ("a", "b")}, seed=42, fps=100)
    a = write_take(tmp_path / "a", make_rig(), random_frames(3, dtype=np.uint16), **kwargs)
    b = write_take(tmp_path / "b", make_rig(), random_frames(3, dtype=np.uint16), **kwargs)
    m = a.manifest
    assert m["scene"] == "wand dance"
    assert m["params"] == {"n_markers": 3, "radius_m": 0.007, "tags": ["a", "b"]}
    assert m["seed"] == 42 and m["fps"] == 100.0 and a.fps == 100.0
    assert m["suite_version"] == importlib.metadata.version("mocap-suite")
    assert m["cameras"] == ["cam0", "cam1"] and m["frames"] == [0, 1, 2] and m["n_frames"] == 3
    assert m["bit_depth"] == 16 and m["image_size"] == {"cam0": [W, H], "cam1": [W, H]}
    assert m["truth3d"] is None
    assert json.loads((a.path / "manifest.json").read_text()) == m
    assert (a.path / "manifest.json").read_bytes() == (b.path / "manifest.json").read_bytes()


def test_failing_generator_leaves_nothing(tmp_path):
    parent = tmp_path / "takes"
    parent.mkdir()

    def frames():
        yield from random_frames(2)
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_take(parent / "t", make_rig(), frames())
    assert leftovers(parent) == []


@pytest.mark.parametrize("bad, match", [
    (lambda ims: [ims[0], ims[1].astype(np.float32)], r"camera 'cam1'.*dtype.*float32"),
    (lambda ims: [ims[0], ims[1].T.copy()], r"camera 'cam1'.*\(48, 64\).*\(64, 48\)"),
    (lambda ims: [np.dstack([ims[0]] * 3), ims[1]], r"camera 'cam0'.*single-channel"),
    (lambda ims: [ims[0]], r"frame 1: expected 2 images.*cam0.*cam1.*got 1"),
    (lambda ims: [ims[0], ims[1].astype(np.uint16)], r"camera 'cam1'.*uint16 differs.*uint8"),
])
def test_bad_images_raise_naming_camera(tmp_path, bad, match):
    frames = random_frames(3)
    frames[1] = (1, bad(frames[1][1]))
    with pytest.raises(TakeError, match=match):
        write_take(tmp_path / "t", make_rig(), frames)
    assert leftovers(tmp_path) == []


def test_repeated_frame_and_empty_iterable_raise(tmp_path):
    frames = random_frames(2)
    with pytest.raises(TakeError, match="frame number 0 .*twice"):
        write_take(tmp_path / "t", make_rig(), frames + frames[:1])
    with pytest.raises(TakeError, match="no frames"):
        write_take(tmp_path / "t", make_rig(), [])
    assert leftovers(tmp_path) == []


def test_existing_folder_needs_overwrite(tmp_path):
    target = tmp_path / "t"
    target.mkdir()
    write_take(target, make_rig(), random_frames(1))  # an empty folder is fine
    with pytest.raises(FileExistsError, match="overwrite"):
        write_take(target, make_rig(), random_frames(2, seed=5))
    assert open_take(target).frames == [0]
    new = random_frames(2, seed=5, start=7)
    take = write_take(target, make_rig(), new, overwrite=True)
    assert take.frames == [7, 8]
    np.testing.assert_array_equal(take.image("cam1", 8), new[1][1][1])
    assert not (target / "frames" / "cam0" / "000000.png").exists()
    assert leftovers(tmp_path) == ["t"]


def test_progress_is_logged_off_a_terminal_and_silent_when_off(tmp_path, capsys, caplog):
    import logging

    with caplog.at_level(logging.INFO, logger="mocap.progress"):
        write_take(tmp_path / "a", make_rig(), random_frames(3), progress=True)  # not a TTY here
        lines = [r.getMessage() for r in caplog.records if r.name == "mocap.progress"]
        assert len(lines) == 1 and "3/3" in lines[0] and "frames/s" in lines[0]  # count and rate
        caplog.clear()
        write_take(tmp_path / "c", make_rig(), random_frames(3), progress=False)
        assert not [r for r in caplog.records if r.name == "mocap.progress"]
    assert capsys.readouterr().err == ""  # no bar drawn off a terminal


def test_per_camera_image_subfolders(tmp_path):
    rng = np.random.default_rng(2)
    expected = {}
    for cam in ("left", "right"):
        (tmp_path / cam).mkdir()
        for f in (5, 6, 7):
            img = rng.integers(0, 256, (H, W), dtype=np.uint8)
            cv2.imwrite(str(tmp_path / cam / f"{cam}_{f:04d}.png"), img)
            expected[cam, f] = img
    (tmp_path / "notes.txt").write_text("ignored")
    take = open_take(tmp_path)
    assert take.cameras == ["left", "right"] and take.frames == [5, 6, 7]
    assert take.rig is None and not take.has_truth
    for (cam, f), img in expected.items():
        np.testing.assert_array_equal(take.image(cam, f), img)
    assert [f for f, _ in take.iter_frames()] == [5, 6, 7]


def test_flat_folder_numbers_by_name_order_without_integers(tmp_path):
    folder = tmp_path / "side"
    folder.mkdir()
    imgs = {name: np.full((H, W), v, np.uint16) for name, v in
            [("b.png", 1000), ("a.png", 500), ("c.tif", 3000)]}
    for name, img in imgs.items():
        cv2.imwrite(str(folder / name), img)
    take = open_take(folder)
    assert take.cameras == ["side"] and take.frames == [0, 1, 2]
    values = [int(im[0, 0]) for _, im in take.iter_camera("side")]
    assert values == [500, 1000, 3000]
    assert take.image("side", 0).dtype == np.uint16


def test_colour_images_read_as_grey(tmp_path):
    colour = np.random.default_rng(3).integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "000.png"), colour)
    got = open_take(tmp_path).image(tmp_path.name, 0)
    assert got.shape == (H, W) and got.dtype == np.uint8
    np.testing.assert_array_equal(got, cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY))


def test_colour_png_inside_a_take_is_rejected(tmp_path):
    take = write_take(tmp_path / "t", make_rig(), random_frames(1))
    cv2.imwrite(str(take.path / "frames" / "cam0" / "000000.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(TakeError, match="000000.png.*single-channel"):
        take.image("cam0", 0)


def test_image_folder_with_rig_toml(tmp_path):
    rig = make_rig(1)
    rig.save(tmp_path / "rig.toml")
    cv2.imwrite(str(tmp_path / "img1.png"), np.zeros((H, W), np.uint8))
    take = open_take(tmp_path)
    assert take.rig is not None and take.cameras == ["cam0"] and take.frames == [1]


def write_video(path, values):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H),
                             isColor=False)
    if not writer.isOpened():
        pytest.skip("cv2.VideoWriter cannot write MJPG .avi in this OpenCV build")
    for v in values:
        writer.write(np.full((H, W), v, np.uint8))
    writer.release()


def test_video_file_and_folder_of_videos(tmp_path):
    values = [20, 60, 100, 140, 180, 220]
    write_video(tmp_path / "clip.avi", values)
    take = open_take(tmp_path / "clip.avi")
    assert take.cameras == ["clip"] and len(take) == 6 and take.frames == list(range(6))
    assert take.fps == pytest.approx(25.0)
    decoded = list(take.iter_camera("clip"))
    assert [f for f, _ in decoded] == list(range(6))
    for (_, img), v in zip(decoded, values, strict=True):
        assert img.shape == (H, W) and img.dtype == np.uint8
        assert abs(float(img.mean()) - v) < 3  # MJPG is lossy
    np.testing.assert_array_equal(take.image("clip", 3), decoded[3][1])

    write_video(tmp_path / "other.avi", values[::-1])
    both = open_take(tmp_path)
    assert both.cameras == ["clip", "other"] and len(both) == 6
    frame, images = next(both.iter_frames())
    assert frame == 0 and abs(float(images["other"].mean()) - 220) < 3


def test_corrupt_manifest_is_take_error_naming_file(tmp_path):
    take = write_take(tmp_path / "t", make_rig(), random_frames(1))
    (take.path / "manifest.json").write_text('{"cameras": ["cam0", ')
    with pytest.raises(TakeError, match="manifest.json.*not valid JSON"):
        open_take(take.path)
    (take.path / "manifest.json").write_text(json.dumps({"cameras": ["cam0"], "frames": "all",
                                                         "image_size": {}}))
    with pytest.raises(TakeError, match="manifest.json.*'frames'"):
        open_take(take.path)


def test_missing_path_and_empty_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        open_take(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TakeError, match="empty.*expected a take folder"):
        open_take(tmp_path / "empty")
    (tmp_path / "bogus.avi").write_bytes(b"not a video")
    with pytest.raises(TakeError, match="bogus.avi.*cannot open"):
        open_take(tmp_path / "bogus.avi")


@pytest.mark.parametrize("name", ["../outside", "../../etc", "/abs/cam", "frames/../x", "..",
                                  ".git", "a\\b", "", 7])
def test_manifest_camera_name_that_would_escape_the_take_is_refused(tmp_path, name):
    take = write_take(tmp_path / "t", make_rig(), random_frames(1))
    # A frame outside the take, where such a name would lead (frames/<name>/000000.png).
    (tmp_path / "outside").mkdir()
    cv2.imwrite(str(tmp_path / "outside" / "000000.png"), np.zeros((H, W), np.uint8))
    m = json.loads((take.path / "manifest.json").read_text())
    m["cameras"] = ["cam0", name]
    (take.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(TakeError) as info:
        open_take(take.path)
    msg = str(info.value)
    assert "manifest.json" in msg and f"'cameras' holds {name!r}" in msg
    assert "folder names inside the take" in msg


def test_rig_camera_name_that_would_escape_the_take_is_refused(tmp_path):
    take = write_take(tmp_path / "t", make_rig(), random_frames(1))
    rig_file = take.path / "rig.toml"
    rig_file.write_text(rig_file.read_text().replace('name = "cam1"', 'name = "../../outside"'))
    with pytest.raises(RigFileError, match=r"rig\.toml: \[cam_01\].*field 'name'.*'\.\./\.\./outside'"):
        open_take(take.path)
    m = json.loads((take.path / "manifest.json").read_text())
    m["cameras"] = ["cam0", "../../outside"]
    (take.path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(TakeError, match="'cameras' holds '../../outside'"):
        open_take(take.path)  # the manifest is checked first, as a take error


def test_manifest_cameras_must_be_a_list(tmp_path):
    take = write_take(tmp_path / "t", make_rig(), random_frames(1))
    m = json.loads((take.path / "manifest.json").read_text())
    for bad in ("cam0", [], {"cam0": 1}):
        m["cameras"] = bad
        (take.path / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(TakeError, match="manifest.json: 'cameras' must be a non-empty list"):
            open_take(take.path)


def test_unsafe_camera_names_never_reach_write_take():
    # A rig cannot hold such a camera, so write_take never makes a folder outside the take.
    for name in ("../x", "/tmp/x", ".hidden"):
        with pytest.raises(CameraModelError, match=f"camera name {name!r}"):
            make_rig()[0].replace(name=name)
