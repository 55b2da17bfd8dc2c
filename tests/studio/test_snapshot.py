"""The matplotlib picture of a recording: what it reads back, and what it draws."""

import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from calib import Rig
from datasets.rigs import default_studio
from studio.recording import write_recording
from studio.rrd import track_colours
from studio.snapshot import SnapshotError, read_scene, write_snapshot

SIZE = (900, 600)


def _rig() -> Rig:
    return default_studio(n_cameras=3, size=(160, 128), hfov_deg=56.0)


def _points() -> pd.DataFrame:
    """3 tracks over 4 frames (track 12 missing in frame 1), known positions."""
    rng = np.random.default_rng(3)
    base = rng.uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 1.5], (3, 3))
    rows = [(f, k, *(base[k] + 0.05 * f * np.array([1.0, 0.5, -0.2]))) for f in range(4) for k in range(3)
            if not (k == 2 and f == 1)]
    points = pd.DataFrame(rows, columns=["frame", "point", "x", "y", "z"])
    points["track"] = points["point"] + 10
    return points


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    metrics = pd.DataFrame({"frame": np.arange(4), "reprojection_rms_px/cam0": [0.1, 0.2, 0.3, np.nan]})
    return write_recording(tmp_path_factory.mktemp("snap") / "take.rrd", _rig(), fps=100.0, points=_points(),
                           metrics=metrics, name="walk")


def _png(path) -> np.ndarray:
    return np.round(255 * matplotlib.image.imread(path)[..., :3]).astype(int)


def test_reads_back_the_cameras_points_and_metrics(rrd):
    rig, points = _rig(), _points()
    scene = read_scene(rrd)
    assert scene.name == "walk"
    assert [c.name for c in scene.cameras] == list(rig.names)
    for pose, cam in zip(scene.cameras, rig):
        np.testing.assert_allclose(pose.centre, cam.center, atol=1e-5)
        np.testing.assert_allclose(pose.axis, cam.R[2], atol=1e-6)  # the optical axis: R's third row
    order = np.lexsort((points["point"], points["frame"]))
    np.testing.assert_allclose(scene.points, points[["x", "y", "z"]].to_numpy()[order], atol=1e-6)
    np.testing.assert_array_equal(scene.frames, points["frame"].to_numpy()[order])
    np.testing.assert_array_equal(scene.colours, track_colours(points["track"].to_numpy()[order]))
    assert scene.n_points == len(points) == 11 and scene.n_frames == 4
    np.testing.assert_allclose(scene.metrics["reprojection_rms_px/cam0"], [[0, 0.1], [1, 0.2], [2, 0.3]])


def test_thins_out_the_points_evenly(rrd):
    scene = read_scene(rrd, max_points=3)
    full = read_scene(rrd)
    assert len(scene.points) == 3 and scene.n_points == 11
    np.testing.assert_allclose(scene.points, full.points[[0, 5, 10]])


def test_the_picture_shows_the_tracks_in_their_colours(rrd, tmp_path):
    out = write_snapshot(rrd, tmp_path / "take.png", size=SIZE)
    assert out == tmp_path / "take.png" and not list(tmp_path.glob(".mocap-tmp-*"))
    img = _png(out)
    assert img.shape == (SIZE[1], SIZE[0], 3)
    white = (img == 255).all(axis=2).mean()
    assert 0.5 < white < 0.98  # a white page with something drawn on it
    for colour in track_colours(np.array([10, 11, 12])):
        near = (np.abs(img - colour.astype(int)) <= 12).all(axis=2).sum()
        assert near >= 5, f"track colour {colour} not in the picture"
    assert ((img < 40).all(axis=2)).sum() > 50  # the cameras' black squares and the text


def test_a_recording_without_points_still_shows_the_cameras(tmp_path):
    rrd = write_recording(tmp_path / "rig.rrd", _rig(), fps=100.0)
    scene = read_scene(rrd)
    assert scene.points.shape == (0, 3) and scene.n_points == 0 and len(scene.cameras) == 3
    img = _png(write_snapshot(rrd, tmp_path / "rig.png", size=SIZE))
    assert ((img < 40).all(axis=2)).sum() > 50


def test_bad_requests_are_refused(rrd, tmp_path):
    with pytest.raises(SnapshotError, match=r"must be a \.png file, got .*take\.jpg"):
        write_snapshot(rrd, tmp_path / "take.jpg")
    with pytest.raises(SnapshotError, match="from 100 to 10000.*got \\(50, 50\\)"):
        write_snapshot(rrd, tmp_path / "take.png", size=(50, 50))
    with pytest.raises(SnapshotError, match="positive integer, got 0"):
        read_scene(rrd, max_points=0)
    with pytest.raises(FileNotFoundError, match="recording not found"):
        write_snapshot(tmp_path / "missing.rrd", tmp_path / "take.png")
    assert not (tmp_path / "take.png").exists()
