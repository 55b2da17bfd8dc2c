"""``mocap run`` streamed (:mod:`studio.run_stream`) against the whole-table run, and its gatherers.

The take (``sim``) is the session fixture of conftest.py: 4 simulated frames,
so blocks of 1 and 3 frames cut it into several pieces.
"""

import re

import numpy as np
import pandas as pd
import pytest

from studio import run_stream
from studio.config import RunConfig
from studio.run_figures import DetectionFigures, PointFigures, TwoPassQuantile
from studio.run_stream import FrameReader, StreamedTakeRun
from studio.runs import run_take
from studio.tables import detection_statistics, track_statistics

FILES = ("detections.parquet", "points.parquet", "observations.parquet", "take.c3d")


def _without_times(text: str) -> str:
    return re.sub(r"## 6\. Time per stage.*?## Files", "", text, flags=re.S)


@pytest.fixture(scope="module")
def both(sim, tmp_path_factory):
    """The whole-table run, and the streamed run in chunks of 1 frame and read-back blocks of 3."""
    root, _, cal = sim
    config = RunConfig.from_dict({"detect": {"estimator": "two_hypothesis"},
                                  "recording": {"images": False}})
    tmp = tmp_path_factory.mktemp("runstream")
    whole = run_take(root / "walk", tmp / "whole", config, calibration=cal, workers=1, progress=False,
                     chunk_frames=None)
    mp = pytest.MonkeyPatch()
    mp.setattr(run_stream, "BLOCK_FRAMES", 3)
    try:
        streamed = run_take(root / "walk", tmp / "streamed", config, calibration=cal, workers=1,
                            progress=False, chunk_frames=1)
    finally:
        mp.undo()
    return whole, streamed


def test_the_streamed_run_writes_the_whole_runs_files(both):
    whole, streamed = both
    assert isinstance(streamed, StreamedTakeRun) and not isinstance(whole, StreamedTakeRun)
    assert sorted(streamed.files) == sorted(whole.files)
    for name in FILES:
        assert (streamed.out / name).read_bytes() == (whole.out / name).read_bytes(), name
    pd.testing.assert_frame_equal(streamed.points, whole.points.reset_index(drop=True), check_exact=True)


def test_the_report_says_the_same(both):
    whole, streamed = both
    a, b = (whole.out / "report.md").read_text(), (streamed.out / "report.md").read_text()
    assert "## 6. Time per stage" in a and _without_times(a) == _without_times(b)
    fw, fs = whole.figures, streamed.figures
    pd.testing.assert_frame_equal(fs.detections, fw.detections)
    pd.testing.assert_frame_equal(fs.reprojection, fw.reprojection, rtol=1e-12)
    assert fs.reprojection["p95_px"].tolist() == fw.reprojection["p95_px"].tolist()  # exact percentiles
    assert fs.median_rms_px == fw.median_rms_px and fs.per_frame == fw.per_frame
    assert fs.tracks == fw.tracks and fs.measured == fw.measured and fs.blobs == fw.blobs
    assert fs.point_rms_px == pytest.approx(fw.point_rms_px, rel=1e-12)
    assert fs.n_cams.tolist() == fw.n_cams.tolist() and list(fs.n_cams.index) == list(fw.n_cams.index)
    assert streamed.summary == whole.summary  # the truth comparison, kept whole
    pd.testing.assert_frame_equal(streamed.detection_truth, whole.detection_truth)


def test_the_recording_holds_the_same_rows(both):
    from studio.recording import read_recording

    whole, streamed = both
    a, b = read_recording(whole.out / "recording.rrd"), read_recording(streamed.out / "recording.rrd")
    assert sorted(a) == sorted(b)
    assert "/world/tracks" in a and "/world/points" in a
    for key in a:
        if key != "/report":
            assert a[key].equals(b[key]), key


def test_a_recording_logged_in_blocks_has_the_rows_of_one_call(tmp_path):
    """Occlusion entities and track strips across block borders: the rows of the whole tables."""
    from datasets.rigs import default_studio
    from studio.recording import RecordingOptions, RecordingWriter, read_recording

    rig = default_studio(2)
    frames = np.arange(10)
    rng = np.random.default_rng(0)
    cams = np.tile(["cam0", "cam0", "cam1", "cam1"], 10)
    det = pd.DataFrame({"frame": np.repeat(frames, 4), "camera": cams,
                        "x": rng.uniform(10, 600, 40), "y": rng.uniform(10, 400, 40), "occluded": False})
    det["x_alt"], det["y_alt"] = det["x"] + 1.0, det["y"]
    det.loc[34, "occluded"] = True  # cam1, frame 8 only: an entity from the first block on
    pts = pd.DataFrame({"frame": np.repeat(frames, 2), "point": np.tile([0, 1], 10),
                        "x": rng.normal(0, 1, 20), "y": 0.0, "z": 1.0, "track": np.tile([0, 1], 10)})
    pts.loc[pts.frame.isin([4, 5]) & (pts.track == 1), "track"] = -1  # a gap in track 1
    opts = RecordingOptions(images=False, track_history_frames=4)
    with RecordingWriter(tmp_path / "whole.rrd", rig, fps=100.0, options=opts, frames=frames) as w:
        w.log_detections(det, "est")
        w.log_points(pts)
    with RecordingWriter(tmp_path / "blocks.rrd", rig, fps=100.0, options=opts, frames=frames) as w:
        w.expect_occlusions("est", ["cam1"])
        before = (np.zeros(0, np.int64), pts.iloc[:0])
        for block in (frames[:3], frames[3:4], frames[4:]):
            w.log_detections(det[det.frame.isin(block)], "est", frames=block)
            w.log_points(pts[pts.frame.isin(block)], frames=block, before=before)
            keep = np.concatenate([before[0], block])[-3:]
            before = (keep, pts[pts.frame.isin(keep)])
    a, b = read_recording(tmp_path / "whole.rrd"), read_recording(tmp_path / "blocks.rrd")
    assert sorted(a) == sorted(b) and any("/occlusion/" in k for k in a)
    for key in a:
        assert a[key].equals(b[key]), key


def test_a_saved_detections_table_is_streamed_too(both, sim, tmp_path):
    root, _, cal = sim
    whole, _ = both
    config = RunConfig.from_dict({"detect": {"estimator": "two_hypothesis"}, "recording": {"enabled": False}})
    kw = dict(calibration=cal, detections=whole.out / "detections.parquet", workers=1, progress=False)
    again = run_take(root / "walk", tmp_path / "again", config, chunk_frames=2, **kw)
    old = run_take(root / "walk", tmp_path / "old", config, chunk_frames=None, **kw)
    for name in FILES:  # the table read back is written as the whole-table run writes it
        assert (again.out / name).read_bytes() == (old.out / name).read_bytes(), name
    for name in FILES[1:]:
        assert (again.out / name).read_bytes() == (whole.out / name).read_bytes(), name
    assert "recording" not in again.files
    assert _without_times((again.out / "report.md").read_text()) == _without_times(
        (old.out / "report.md").read_text())


def test_two_pass_quantiles_are_numpys():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 20, 1001, 5000):
        v = np.abs(rng.standard_normal(n)) * 10.0 ** rng.integers(-3, 2, n)
        v[: n // 7] = v[0]  # repeated values
        q = TwoPassQuantile()
        for part in np.array_split(v, 4):
            q.count(part)
        for part in np.array_split(v[::-1], 3):
            q.keep(part)
        assert q.percentile(95.0) == np.percentile(v, 95)
        assert q.median() == np.median(v)
    assert np.isnan(TwoPassQuantile().median())


def test_point_figures_carry_tracks_across_blocks():
    """Tracks with gaps across block borders: the counts of track_statistics on the whole table."""
    rows = []
    for track, frames, filled in ((0, range(0, 10), {3, 4, 7}), (1, range(2, 6), {5}), (2, range(4, 12), {4}),
                                  (-1, [1, 5, 6], set())):
        for f in frames:
            rows.append({"frame": f, "point": len(rows), "track": track, "filled": f in filled,
                         "n_cams": 2 + f % 3, "rms_px": 0.01 * (1 + (f * 7 + track) % 5)})
    pts = pd.DataFrame(rows).sort_values(["frame", "point"], kind="stable").reset_index(drop=True)
    for cut in (1, 3, 5):
        fig = PointFigures()
        for lo in range(0, 12, cut):
            fig.add(pts[(pts.frame >= lo) & (pts.frame < lo + cut)])
        assert fig.track_statistics() == track_statistics(pts)
        m = pts[~pts.filled]
        per = m.groupby("frame").size().reindex(range(14), fill_value=0)
        assert fig.per_frame(14) == (float(per.mean()), int(per.min()), int(per.max()))
        assert fig.n_cams_series().tolist() == m["n_cams"].value_counts().sort_index().tolist()


def test_detection_figures_are_detection_statistics():
    rng = np.random.default_rng(1)
    n = 300
    det = pd.DataFrame({"frame": np.sort(rng.integers(0, 20, n)), "camera": rng.choice(["a", "b"], n),
                        "x": 1.0, "y": 2.0, "occluded": rng.random(n) < 0.2})
    judged = det.assign(occluded=rng.random(n) < 0.5)
    for split in (1, 4):
        fig = DetectionFigures(["a", "b", "c"])
        for part in np.array_split(np.arange(20), split):
            sel = det.frame.isin(part).to_numpy()
            fig.add(det[sel], judged[sel])
        pd.testing.assert_frame_equal(fig.table(25), detection_statistics(det, ["a", "b", "c"], 25, judged))


def test_frame_reader_gives_whole_frames(tmp_path):
    from mocap.files import TableWriter

    t = pd.DataFrame({"frame": np.repeat(np.arange(50), 3), "v": np.arange(150.0)})
    with TableWriter(tmp_path / "t.parquet", row_group_rows=7) as w:
        w.write(t)
    r = FrameReader(tmp_path / "t.parquet")
    parts = [r.until(9), r.until(9), r.until(30), r.until(None)]
    assert [len(p) for p in parts] == [30, 0, 63, 57]
    pd.testing.assert_frame_equal(pd.concat(parts, ignore_index=True), t)
