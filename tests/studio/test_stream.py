"""``mocap triangulate`` on a detections table, streamed: the whole-table run's files, in any chunks."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from datasets.projected import ProjectionNoise, project_detections
from datasets.rigs import default_studio
from mocap.files import TableError, write_table
from studio import inputs
from studio.config import RunConfig
from studio.pipeline import with_overrides
from studio.runs import run_triangulate
from studio.streaming import StreamRun


def _markers(n_frames: int, n_markers: int) -> np.ndarray:
    rng = np.random.default_rng(5)
    side = int(np.ceil(np.sqrt(n_markers)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n_markers] * 0.12
    base = np.column_stack([g - g.mean(axis=0), np.full(n_markers, 1.0)])
    t = np.arange(n_frames)[:, None, None] / 100.0
    pos = base[None] + np.concatenate([0.4 * np.sin(0.7 * t), 0.3 * np.cos(0.5 * t), 0.0 * t], axis=2)
    pos[rng.random(pos.shape[:2]) < 0.03] = np.nan
    return pos


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    folder = tmp_path_factory.mktemp("take")
    rig = default_studio()
    rig.save(folder / "cal.toml")
    noise = ProjectionNoise(spurious_per_camera=0.5, seed=2)
    det = project_detections(rig, _markers(120, 9), noise).detections
    write_table(folder / "det.parquet", det.sort_values("frame", kind="stable"), row_group_rows=1000)
    return folder


def _config():
    return with_overrides(RunConfig(), run={"fps": 100.0})


@pytest.mark.parametrize("chunk", [1, 33])
def test_streamed_files_equal_the_whole_table_run(table, chunk, tmp_path):
    run_triangulate(table / "det.parquet", tmp_path / "a.parquet", _config(),
                    calibration=table / "cal.toml", c3d=tmp_path / "a.c3d", trc=tmp_path / "a" / "t.trc",
                    workers=1)
    got = run_triangulate(table / "det.parquet", tmp_path / "b.parquet", _config(),
                          calibration=table / "cal.toml", c3d=tmp_path / "b.c3d",
                          trc=tmp_path / "b" / "t.trc", observations_out=tmp_path / "obs.parquet", workers=1,
                          chunk_frames=chunk)
    assert isinstance(got, StreamRun) and got.frames == 120
    a, b = pd.read_parquet(tmp_path / "a.parquet"), pd.read_parquet(tmp_path / "b.parquet")
    pd.testing.assert_frame_equal(b, a, check_exact=True)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()  # row groups too
    assert a["filled"].any() and got.filled == int(a["filled"].sum())
    assert (tmp_path / "a.c3d").read_bytes() == (tmp_path / "b.c3d").read_bytes()
    assert (tmp_path / "a" / "t.trc").read_bytes() == (tmp_path / "b" / "t.trc").read_bytes()
    obs = pd.read_parquet(tmp_path / "obs.parquet")
    assert len(obs) == int(a.loc[~a["filled"], "n_cams"].sum())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "a.c3d", "a.parquet", "b", "b.c3d",
                                                          "b.parquet", "obs.parquet"]  # no spool left


def test_a_camera_unseen_in_the_first_chunk_is_kept(table, tmp_path):
    det = pd.read_parquet(table / "det.parquet")
    late = det[(det["camera"] != "cam3") | (det["frame"] >= 60)]  # cam3 sees nothing before frame 60
    write_table(tmp_path / "late.parquet", late, row_group_rows=1000)
    for name, chunk in (("a", None), ("b", 20)):
        run_triangulate(tmp_path / "late.parquet", tmp_path / f"{name}.parquet", _config(),
                        calibration=table / "cal.toml", workers=1, chunk_frames=chunk)
    a, b = pd.read_parquet(tmp_path / "a.parquet"), pd.read_parquet(tmp_path / "b.parquet")
    pd.testing.assert_frame_equal(b, a, check_exact=True)
    assert (a["n_cams"] == 8).any()  # cam3's views were used


def test_two_workers_write_the_same_bytes(table, tmp_path, monkeypatch):
    import studio.streaming as streaming

    monkeypatch.setattr(streaming, "SERIAL_BELOW_FRAMES", 0)  # a pool even on this small take
    monkeypatch.setattr(streaming, "POOL_WAIT", True)  # and its process up before the first block
    runs = {}
    for w in (1, 2):
        runs[w] = run_triangulate(table / "det.parquet", tmp_path / f"{w}.parquet", _config(),
                                  calibration=table / "cal.toml", c3d=tmp_path / f"{w}.c3d", workers=w,
                                  chunk_frames=20)
    assert runs[1].pool["blocks here"] == runs[1].pool["blocks"] == 3  # 120 frames: 3 blocks of 50
    assert runs[2].pool["blocks"] - runs[2].pool["blocks here"] >= 1  # the pool's process had some
    assert (tmp_path / "1.c3d").read_bytes() == (tmp_path / "2.c3d").read_bytes()
    assert (tmp_path / "1.parquet").read_bytes() == (tmp_path / "2.parquet").read_bytes()


def test_frames_straddling_row_batches_are_carried(table):
    chunks = list(inputs.iter_detections(table / "det.parquet", default_studio().names, 7, batch_rows=333))
    frames = [np.unique(c["frame"]) for c in chunks]
    assert [len(f) for f in frames[:-1]] == [7] * (len(frames) - 1)
    allf = np.concatenate(frames)
    assert len(allf) == len(np.unique(allf)) == 120  # each frame whole, in one chunk
    assert sum(map(len, chunks)) == len(pd.read_parquet(table / "det.parquet"))


def test_a_chunk_size_of_zero_is_refused_before_any_file(table, tmp_path):
    with pytest.raises(inputs.RunInputError, match="--chunk-frames.*0"):
        run_triangulate(table / "det.parquet", tmp_path / "p.parquet", _config(),
                        calibration=table / "cal.toml", chunk_frames=0)
    assert not list(tmp_path.iterdir())


def test_a_corrupt_table_is_refused_by_name(table, tmp_path):
    bad = tmp_path / "bad.parquet"
    data = (table / "det.parquet").read_bytes()
    bad.write_bytes(data[: len(data) // 2])  # cut: no footer
    with pytest.raises(TableError, match="bad.parquet is not a readable Parquet"):
        run_triangulate(bad, tmp_path / "p.parquet", _config(), calibration=table / "cal.toml",
                        chunk_frames=10)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.parquet"]


def test_an_unsorted_table_is_read_whole(table, tmp_path):
    det = pd.read_parquet(table / "det.parquet").sort_values("frame", ascending=False)
    write_table(tmp_path / "rev.parquet", det, row_group_rows=500)
    with pytest.raises(inputs.UnsortedTableError, match="frame 118 after 119"):
        list(inputs.iter_detections(tmp_path / "rev.parquet", default_studio().names, 10))
    got = run_triangulate(tmp_path / "rev.parquet", tmp_path / "p.parquet", _config(),
                          calibration=table / "cal.toml", chunk_frames=10)
    assert not isinstance(got, StreamRun) and len(got.points)
