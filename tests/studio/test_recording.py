"""Rerun recordings: written, read back with rerun's own reader, compared with the truth."""

import cv2
import numpy as np
import pandas as pd
import pytest

from calib import Rig
from datasets.rigs import default_studio
from studio.recording import (
    PIXEL_OFFSET,
    RecordingError,
    RecordingOptions,
    RecordingWriter,
    chosen_hypotheses,
    read_recording,
    write_recording,
)

FPS = 120.0
N_FRAMES = 3
SIZE = (160, 128)


def _rig() -> Rig:
    cams = default_studio(n_cameras=2, size=SIZE, hfov_deg=56.0)
    return Rig(tuple(c.replace(dist=np.zeros(5)) for c in cams))  # the pinhole has no distortion


def _scene(rig):
    """Known 3D points (3 tracks, track 2 missing in frame 1), their projections, images, metrics."""
    rng = np.random.default_rng(7)
    base = rng.uniform([-0.4, -0.4, 0.6], [0.4, 0.4, 1.4], (3, 3))
    rows = [(f, k, *(base[k] + 0.01 * f * np.array([1.0, -0.5, 0.2]))) for f in range(N_FRAMES)
            for k in range(3) if not (k == 2 and f == 1)]
    points = pd.DataFrame(rows, columns=["frame", "point", "x", "y", "z"])
    points["track"] = points["point"] + 10
    det = []
    for cam in rig:
        xy = cam.project(points[["x", "y", "z"]].to_numpy())
        det.append(pd.DataFrame({"frame": points["frame"], "camera": cam.name, "x": xy[:, 0], "y": xy[:, 1],
                                 "occluded": False, "x_alt": np.nan, "y_alt": np.nan, "chosen_alt": False}))
    det = pd.concat(det, ignore_index=True)
    # one occluded blob in cam1, frame 2: alternative 3 px to the right, chosen by the 3D stage
    i = det.index[(det.camera == "cam1") & (det.frame == 2)][0]
    det.loc[i, ["occluded", "x_alt", "y_alt", "chosen_alt"]] = [True, det.x[i] + 3.0, det.y[i], True]
    images = {f: {c.name: rng.integers(0, 255, (SIZE[1], SIZE[0]), dtype=np.uint8) for c in rig}
              for f in range(N_FRAMES)}
    metrics = pd.DataFrame({"frame": np.arange(N_FRAMES), "cross_ratio": [1.3333, np.nan, 1.3331],
                            "reprojection_rms_px/cam0": [0.1, 0.2, 0.3],
                            "reprojection_rms_px/cam1": [0.4, 0.5, 0.6]})
    return points, det, images, metrics


def _write(path, rig, scene, **kw):
    points, det, images, metrics = scene
    return write_recording(path, rig, fps=FPS, images=iter(images.items()), detections={"grey_com": det},
                           points=points, bar=points[points.track < 12], metrics=metrics,
                           report="# Report\n\n| a | b |\n|---|---|\n| 1 | 2 |\n", **kw)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    rig = _rig()
    scene = _scene(rig)
    path = _write(tmp_path_factory.mktemp("rec") / "take.rrd", rig, scene,
                  options=RecordingOptions(image_format="png", track_history_frames=5))
    return rig, scene, path, read_recording(path)


def _cells(table, column):
    return [np.asarray(v, dtype=np.float64) for v in table.column(column).to_pylist()]


def test_entities_and_their_counts(written):
    rig, (points, det, images, metrics), path, rec = written
    for cam in rig.names:
        for sub in ("image", "detections/grey_com"):
            assert rec[f"/world/cams/{cam}/{sub}"].column("frame").to_pylist() == list(range(N_FRAMES))
        n = [len(v) for v in rec[f"/world/cams/{cam}/detections/grey_com"].column("Points2D:positions")
             .to_pylist()]
        assert n == det[det.camera == cam].groupby("frame").size().tolist()
    assert [len(v) for v in rec["/world/points"].column("Points3D:positions").to_pylist()] == [3, 2, 3]
    assert rec["/world/bar"].num_rows == N_FRAMES
    assert "/world/cams/cam0/occlusion/grey_com/hypotheses" not in rec  # no occluded blob in cam0
    assert rec["/report"].column("TextDocument:text").to_pylist() == [[scene_report()]]
    assert rec["/report"].column("TextDocument:media_type").to_pylist() == [["text/markdown"]]
    assert not any("log_time" in t.column_names for t in rec.values())  # no wall clock


def scene_report():
    return "# Report\n\n| a | b |\n|---|---|\n| 1 | 2 |\n"


def test_camera_intrinsics_and_pose_project_points_where_the_camera_does(written):
    rig, (points, det, *_), path, rec = written
    xyz = points[["x", "y", "z"]].to_numpy()
    for cam in rig:
        t = rec[f"/world/cams/{cam.name}"]
        row = {c: v for r in t.to_pylist() for c, v in r.items() if v is not None}
        K = np.asarray(row["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # stored column-major
        R = np.asarray(row["Transform3D:mat3x3"][0]).reshape(3, 3).T
        tr = np.asarray(row["Transform3D:translation"][0])
        assert row["Transform3D:relation"] == [2]  # ChildFromParent: X_cam = R X_world + t
        assert row["Pinhole:camera_xyz"] == [[3, 2, 5]]  # RDF
        assert row["Pinhole:resolution"] == [list(map(float, cam.size))]
        np.testing.assert_allclose(K[[0, 1], [0, 1]], cam.K[[0, 1], [0, 1]], rtol=1e-6)
        np.testing.assert_allclose(K[:2, 2], cam.K[:2, 2] + PIXEL_OFFSET, rtol=1e-6)
        np.testing.assert_allclose(R, cam.R, atol=1e-6)
        np.testing.assert_allclose(-R.T @ tr, cam.center, atol=1e-5)
        pc = xyz @ R.T + tr  # the viewer's projection of the points, Rerun pixel convention
        uv = pc[:, :2] / pc[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        np.testing.assert_allclose(uv, cam.project(xyz) + PIXEL_OFFSET, atol=2e-3)
        logged = np.concatenate(_cells(rec[f"/world/cams/{cam.name}/detections/grey_com"],
                                       "Points2D:positions"))
        np.testing.assert_allclose(logged, uv, atol=2e-3)  # detections sit on the projections


def test_points_and_tracks(written):
    rig, (points, *_), path, rec = written
    pos = _cells(rec["/world/points"], "Points3D:positions")
    labels = rec["/world/points"].column("Points3D:labels").to_pylist()
    for f in range(N_FRAMES):
        want = points[points.frame == f]
        np.testing.assert_allclose(pos[f], want[["x", "y", "z"]].to_numpy(), atol=1e-6)
        assert labels[f] == [f"track {k}" for k in want["track"]]
    strips = rec["/world/tracks"].column("LineStrips3D:strips").to_pylist()
    assert [len(s) for s in strips] == [0, 2, 3]  # a track needs two positions to draw
    np.testing.assert_allclose(np.asarray(strips[2][0]), points[points.track == 10][["x", "y", "z"]],
                               atol=1e-6)
    assert len(strips[2][2]) == 2  # track 12 was not seen in frame 1: two positions
    bar = rec["/world/bar"].column("LineStrips3D:strips").to_pylist()
    np.testing.assert_allclose(np.asarray(bar[1][0]), points[(points.frame == 1) & (points.track < 12)]
                               [["x", "y", "z"]], atol=1e-6)


def test_occluded_blob_shows_both_hypotheses_and_the_choice(written):
    rig, (points, det, *_), path, rec = written
    occ = det[det.occluded].iloc[0]
    base = "/world/cams/cam1/occlusion/grey_com"
    hyp = _cells(rec[f"{base}/hypotheses"], "Points2D:positions")
    assert [len(h) for h in hyp] == [0, 0, 2]
    primary = np.array([occ.x, occ.y]) + PIXEL_OFFSET
    alt = np.array([occ.x_alt, occ.y_alt]) + PIXEL_OFFSET
    np.testing.assert_allclose(hyp[2], [primary, alt], atol=1e-4)
    links = rec[f"{base}/links"].column("LineStrips2D:strips").to_pylist()
    np.testing.assert_allclose(np.asarray(links[2][0]), [primary, alt], atol=1e-4)
    np.testing.assert_allclose(_cells(rec[f"{base}/chosen"], "Points2D:positions")[2], [alt], atol=1e-4)


def test_metrics_are_time_series_on_both_time_lines(written):
    rig, (_, _, _, metrics), path, rec = written
    t = rec["/metrics/reprojection_rms_px/cam1"]
    assert t.column("frame").to_pylist() == [0, 1, 2]
    ns = t.column("time").cast("int64").to_pylist()
    np.testing.assert_allclose(ns, np.arange(3) / FPS * 1e9, atol=1)
    assert [v[0] for v in t.column("Scalars:scalars").to_pylist()] == [0.4, 0.5, 0.6]
    assert rec["/metrics/cross_ratio"].column("frame").to_pylist() == [0, 2]  # NaN: no value


def test_images_round_trip(written):
    rig, (_, _, images, _), path, rec = written
    t = rec["/world/cams/cam1/image"]
    blob = bytes(t.column("EncodedImage:blob").to_pylist()[1][0])
    assert t.column("EncodedImage:media_type").to_pylist()[1] == ["image/png"]
    back = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(back, images[1]["cam1"])


def test_jpeg_images_and_sixteen_bit_png(tmp_path):
    rig = _rig()
    img8 = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    img8[40:60, 50:80] = 200
    img16 = (img8.astype(np.uint16) * 257)
    with RecordingWriter(tmp_path / "j.rrd", rig, fps=FPS, options=RecordingOptions(jpeg_quality=95)) as w:
        w.log_image(0, "cam0", img8)
        w.log_image(0, "cam1", img16)
    rec = read_recording(tmp_path / "j.rrd")
    blob0 = bytes(rec["/world/cams/cam0/image"].column("EncodedImage:blob").to_pylist()[0][0])
    assert rec["/world/cams/cam0/image"].column("EncodedImage:media_type").to_pylist() == [["image/jpeg"]]
    back = cv2.imdecode(np.frombuffer(blob0, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.abs(back.astype(int) - img8).mean() < 2.0
    blob1 = bytes(rec["/world/cams/cam1/image"].column("EncodedImage:blob").to_pylist()[0][0])
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(blob1, np.uint8), cv2.IMREAD_UNCHANGED), img16)


def test_same_input_gives_the_same_content(tmp_path, written):
    rig, scene, path, rec = written
    again = _write(tmp_path / "again.rrd", rig, scene,
                   options=RecordingOptions(image_format="png", track_history_frames=5))
    rec2 = read_recording(again)
    assert rec2.keys() == rec.keys()
    assert all(rec2[k].equals(rec[k]) for k in rec)
    bp1, bp2 = read_recording(path, "blueprint"), read_recording(again, "blueprint")
    assert bp1.keys() == bp2.keys() and all(bp1[k].equals(bp2[k]) for k in bp1)
    assert not any("log_time" in t.column_names for t in bp1.values())


def test_blueprint_opens_on_the_cameras_the_3d_view_and_the_plots(written):
    rig, _, path, _ = written
    views = []
    for t in read_recording(path, "blueprint").values():
        if "ViewBlueprint:space_origin" in t.column_names:
            views += [(c[0], o[0]) for c, o in zip(t.column("ViewBlueprint:class_identifier").to_pylist(),
                                                   t.column("ViewBlueprint:space_origin").to_pylist())]
    assert sorted(views) == sorted([("2D", "world/cams/cam0"), ("2D", "world/cams/cam1"), ("3D", "world"),
                                    ("TextDocument", "report"),
                                    ("TimeSeries", "metrics/bar_length_error_mm"),
                                    ("TimeSeries", "metrics/cross_ratio"),
                                    ("TimeSeries", "metrics/reprojection_rms_px")])


def test_bad_input_is_named_and_leaves_no_file(tmp_path):
    rig = _rig()
    out = tmp_path / "bad.rrd"
    det = pd.DataFrame({"frame": [0], "camera": ["cam9"], "x": [1.0], "y": [2.0]})
    with pytest.raises(RecordingError, match="cam9"):
        write_recording(out, rig, fps=FPS, detections=det)
    with pytest.raises(RecordingError, match=r"frame 3, camera 'cam0'.*\(128, 160\)"):
        write_recording(out, rig, fps=FPS, images=[(3, {"cam0": np.zeros((10, 10), np.uint8)})])
    with pytest.raises(RecordingError, match="lacks column"):
        write_recording(out, rig, fps=FPS, points=pd.DataFrame({"frame": [0], "x": [0.0]}))
    with pytest.raises(RecordingError, match="fps"):
        RecordingWriter(out, rig, fps=0.0)
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_a_simulated_take_with_its_detections(tmp_path):
    from datasets.simulate import simulated_take
    from detect.batch import detect_take

    take = simulated_take("bar", frames=1, seed=3)
    cams = take.cameras[:2]
    rig = Rig(tuple(take.rig[c] for c in cams))
    det = detect_take(take, "two_hypothesis", cameras=cams)
    truth = take.truth3d.rename(columns={"marker": "point"})
    path = write_recording(tmp_path / "bar.rrd", rig, fps=take.fps, detections=det, points=truth,
                           images=take.iter_frames(cams))
    rec = read_recording(path)
    for cam in cams:
        got = [len(v) for v in rec[f"/world/cams/{cam}/detections/detections"]
               .column("Points2D:positions").to_pylist()]
        centred = det[(det.camera == cam) & det.x.notna()]  # blobs without a centre are not drawn
        want = centred.groupby("frame").size().reindex(take.frames, fill_value=0)
        assert got == want.tolist()
        assert rec[f"/world/cams/{cam}/image"].num_rows == len(take)
    first = truth[truth.frame == 0][["x", "y", "z"]].to_numpy()
    np.testing.assert_allclose(_cells(rec["/world/points"], "Points3D:positions")[0], first, atol=1e-6)


def test_chosen_hypotheses_follow_the_observations():
    # blob ids in any order (not row positions); blob 11 used by no point
    det = pd.DataFrame({"frame": [0, 0, 0, 1], "camera": ["cam0", "cam1", "cam1", "cam0"],
                        "x": [1.0, 2.0, 3.0, 4.0], "y": 0.0, "blob_id": [12, 11, 10, 13]})
    obs = pd.DataFrame({"frame": [0, 0, 1], "point": [0, 0, 0], "camera": ["cam0", "cam1", "cam0"],
                        "blob_id": [12, 10, 13], "used_alt": [False, True, True],
                        "x_px": [1.0, 3.0, 4.0], "y_px": 0.0, "residual_px": 0.0})
    out = chosen_hypotheses(det, obs)
    assert out["chosen_alt"].tolist() == [False, False, True, True]  # row 1 (blob 11): no point used it
    assert out["blob_id"].tolist() == [12, 11, 10, 13] and "chosen_alt" not in det.columns
    # without ids, the row positions are the ids
    rows = chosen_hypotheses(det.drop(columns="blob_id"), obs.assign(blob_id=[0, 2, 3]))
    assert rows["chosen_alt"].tolist() == [False, False, True, True]
    with pytest.raises(RecordingError, match=r"lack column\(s\) \['blob_id', 'used_alt'\]"):
        chosen_hypotheses(det, obs.drop(columns=["blob_id", "used_alt"]))
    with pytest.raises(RecordingError, match="do not belong to these detections"):
        chosen_hypotheses(det, obs.assign(blob_id=[12, 99, 13]))


def test_points_without_tracks_draw_no_strips(tmp_path):
    pts = pd.DataFrame({"frame": [0, 1, 1], "point": [0, 0, 1], "x": [0.0, 0.1, np.nan], "y": 0.0,
                        "z": 1.0})
    rec = read_recording(write_recording(tmp_path / "p.rrd", _rig(), fps=FPS, points=pts))
    assert "/world/tracks" not in rec
    assert [len(v) for v in rec["/world/points"].column("Points3D:positions").to_pylist()] == [1, 1]


def _counts_per_frame(table, column="Points2D:positions"):
    return dict(zip(table.column("frame").to_pylist(), [len(v) for v in table.column(column).to_pylist()]))


def test_a_frame_without_detections_clears_the_camera(tmp_path):
    # cam1 sees nothing in frame 1, no camera sees anything in frame 3 (a frame of the images only);
    # cam1's occluded blob of frame 0 must not stay on screen in frames 1-3
    rig = _rig()
    det = pd.DataFrame({"frame": [0, 0, 1, 2, 2], "camera": ["cam0", "cam1", "cam0", "cam0", "cam1"],
                        "x": [10.0, 30.0, 11.0, 12.0, 32.0], "y": [20.0, 40.0, 21.0, 22.0, 42.0],
                        "occluded": [False, True, False, False, False],
                        "x_alt": [np.nan, 33.0, np.nan, np.nan, np.nan],
                        "y_alt": [np.nan, 40.0, np.nan, np.nan, np.nan]})
    pts = pd.DataFrame({"frame": [0, 2], "point": [0, 0], "x": [0.0, 0.2], "y": 0.0, "z": 1.0, "track": 4})
    blank = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    images = [(f, {c: blank for c in rig.names}) for f in range(4)]
    rec = read_recording(write_recording(tmp_path / "gaps.rrd", rig, fps=FPS, images=images,
                                         detections={"grey_com": det}, points=pts, bar=pts))
    cam = "/world/cams/{}/detections/grey_com"
    assert _counts_per_frame(rec[cam.format("cam0")]) == {0: 1, 1: 1, 2: 1, 3: 0}
    assert _counts_per_frame(rec[cam.format("cam1")]) == {0: 1, 1: 0, 2: 1, 3: 0}
    np.testing.assert_allclose(_cells(rec[cam.format("cam1")], "Points2D:positions")[2],
                               [[32.0 + PIXEL_OFFSET, 42.0 + PIXEL_OFFSET]], atol=1e-4)
    occ = "/world/cams/cam1/occlusion/grey_com/"
    assert _counts_per_frame(rec[occ + "hypotheses"]) == {0: 2, 1: 0, 2: 0, 3: 0}
    assert _counts_per_frame(rec[occ + "links"], "LineStrips2D:strips") == {0: 1, 1: 0, 2: 0, 3: 0}
    assert _counts_per_frame(rec[occ + "chosen"]) == {0: 1, 1: 0, 2: 0, 3: 0}
    assert "/world/cams/cam0/occlusion/grey_com/hypotheses" not in rec  # never occluded: no entity
    assert _counts_per_frame(rec["/world/points"], "Points3D:positions") == {0: 1, 1: 0, 2: 1, 3: 0}
    assert _counts_per_frame(rec["/world/bar"], "LineStrips3D:strips") == {0: 1, 1: 0, 2: 1, 3: 0}
    assert all(len(set(t.column("frame").to_pylist())) == t.num_rows  # one row a frame: no ambiguity
               for k, t in rec.items() if "frame" in t.column_names)


def test_a_take_logged_in_pieces_clears_only_each_pieces_frames(tmp_path):
    rig = _rig()
    piece0 = pd.DataFrame({"frame": [0, 0], "camera": ["cam0", "cam1"], "x": [5.0, 6.0], "y": 7.0})
    piece1 = pd.DataFrame({"frame": [1], "camera": ["cam0"], "x": [8.0], "y": 9.0})
    with RecordingWriter(tmp_path / "pieces.rrd", rig, fps=FPS, frames=range(2)) as w:
        w.log_detections(piece0, "grey_com", frames=[0])
        w.log_detections(piece1, "grey_com", frames=[1])
        with pytest.raises(RecordingError, match="frames must be a 1-D sequence of integer"):
            w.log_detections(piece1, "grey_com", frames=[0.5])
    rec = read_recording(tmp_path / "pieces.rrd")
    assert _counts_per_frame(rec["/world/cams/cam1/detections/grey_com"]) == {0: 1, 1: 0}
    assert rec["/world/cams/cam1/detections/grey_com"].num_rows == 2
    np.testing.assert_allclose(_cells(rec["/world/cams/cam0/detections/grey_com"], "Points2D:positions")[1],
                               [[8.0 + PIXEL_OFFSET, 9.0 + PIXEL_OFFSET]], atol=1e-4)
    with pytest.raises(RecordingError, match="frames"):
        RecordingWriter(tmp_path / "bad.rrd", rig, fps=FPS, frames=[[0, 1]])
    assert not (tmp_path / "bad.rrd").exists()


def test_the_viewer_runs_without_analytics(monkeypatch, tmp_path):
    # rerun 0.41's analytics pipeline starts nothing when CI is set (unless FORCE_RERUN_ANALYTICS)
    from studio import cmd_view

    monkeypatch.setenv("FORCE_RERUN_ANALYTICS", "1")
    monkeypatch.delenv("CI", raising=False)
    seen = {}
    monkeypatch.setattr(cmd_view.subprocess, "call", lambda command, env: seen.update(env=env) or 0)
    assert cmd_view._launch(["rerun", str(tmp_path / "take.rrd")]) == 0
    assert seen["env"]["CI"] == "1" and "FORCE_RERUN_ANALYTICS" not in seen["env"]
    assert seen["env"]["PATH"] == cmd_view.os.environ["PATH"]  # the rest of the environment kept
    assert cmd_view.viewer_env({"HOME": "/h"}) == {"HOME": "/h", "CI": "1"}


def test_the_web_viewer_warns_that_the_browser_side_sends_usage_data(tmp_path, monkeypatch, capsys):
    import argparse

    from studio import cmd_view

    rrd = write_recording(tmp_path / "w.rrd", _rig(), fps=FPS)
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: "rerun")
    monkeypatch.setattr(cmd_view, "_launch", lambda command: 0)
    p = argparse.ArgumentParser()
    cmd_view.register(p.add_subparsers())
    for argv, warned in ((["view", str(rrd), "--web"], True), (["view", str(rrd)], False)):
        monkeypatch.setattr(cmd_view, "has_display", lambda: True)
        args = p.parse_args(argv)
        assert args.func(args) == 0
        assert ("tel.rerun.io" in capsys.readouterr().err) is warned
