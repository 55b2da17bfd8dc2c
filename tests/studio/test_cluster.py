"""The stages on a Dask cluster (a distributed.LocalCluster of 2 worker processes): the serial results."""

import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass

import pandas as pd
import pytest

distributed = pytest.importorskip("distributed")

from datasets.takes import open_take  # noqa: E402
from studio.batch import run_batch  # noqa: E402
from studio.config import RunConfig  # noqa: E402
from studio.distributed import detect_on_executor  # noqa: E402
from studio.executors import SchedulerError, make_executor  # noqa: E402
from studio.pipeline import detect_stage  # noqa: E402

FAST = "[recording]\nenabled = false\n[detect]\ncompare = [\"grey_com_bg\"]\n"


@pytest.fixture(scope="module")
def cluster():
    """One LocalCluster for the module (starting one takes seconds): its scheduler's address."""
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test's opener, by value
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.ERROR) as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def session(sim, tmp_path_factory):
    root, take, cal = sim
    base = tmp_path_factory.mktemp("cluster_session")
    for name in "abc":
        shutil.copytree(take.path, base / "session" / name)
    return base, base / "session", cal, RunConfig.from_toml(FAST)


def test_a_session_on_the_cluster_gives_the_serial_points(session, cluster):
    base, sess, cal, config = session
    serial = run_batch(sess, cal, base / "serial", config, workers=1)
    on_cluster = run_batch(sess, cal, base / "cluster", config, scheduler=cluster)
    assert list(serial.summary["status"]) == ["done"] * 3
    assert list(on_cluster.summary["status"]) == ["done"] * 3, on_cluster.summary.to_dict("records")
    for t in "abc":
        a = (base / "serial" / t / "points.parquet").read_bytes()
        assert a == (base / "cluster" / t / "points.parquet").read_bytes()
        c3d = (base / "serial" / t / "take.c3d").read_bytes()
        assert c3d == (base / "cluster" / t / "take.c3d").read_bytes()
    again = run_batch(sess, cal, base / "cluster", config, scheduler=cluster)
    assert list(again.summary["status"]) == ["skipped"] * 3


@dataclass(frozen=True)
class _DyingOpener:
    """Opens the take, but kills its worker process the first time (a worker lost mid-take)."""

    path: str
    marker: str

    def __call__(self):
        if not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os._exit(1)
        return open_take(self.path)


def test_a_take_s_chunks_on_the_cluster_give_the_one_process_table_even_when_a_worker_dies(
        sim, cluster, tmp_path):
    root, take, cal = sim
    config = RunConfig.from_toml(FAST)
    disk = open_take(take.path)
    ref = detect_stage(disk, config, workers=1, progress=False)["grey_com_bg"]
    dying = _DyingOpener(str(take.path), str(tmp_path / "died"))
    with make_executor(scheduler=cluster) as ex:
        got = detect_on_executor(disk, config, ex, chunk_size=1, opener=dying, progress=False)["grey_com_bg"]
    assert (tmp_path / "died").exists()  # a worker did die
    pd.testing.assert_frame_equal(got, ref)  # its chunk ran again: no frame lost or repeated


def test_detect_and_triangulate_take_the_scheduler(sim, cluster, tmp_path, mocap):
    root, take, cal = sim
    (tmp_path / "fast.toml").write_text(FAST)
    fast = ("--config", tmp_path / "fast.toml", "--quiet")
    for n, extra in ((1, ("--workers", "1")), (2, ("--scheduler", cluster))):
        status, _, err = mocap("triangulate", take.path, "--calibration", cal, "--out",
                               tmp_path / f"p{n}.parquet", "--detections", tmp_path / f"d{n}.parquet",
                               *extra, *fast)
        assert status == 0, err
    assert mocap("detect", take.path, "--out", tmp_path / "d3.parquet", "--scheduler", cluster, *fast)[0] == 0
    read = pd.read_parquet
    pd.testing.assert_frame_equal(read(tmp_path / "p1.parquet"), read(tmp_path / "p2.parquet"))
    pd.testing.assert_frame_equal(read(tmp_path / "d1.parquet"), read(tmp_path / "d2.parquet"))
    pd.testing.assert_frame_equal(read(tmp_path / "d1.parquet"), read(tmp_path / "d3.parquet"))


def test_an_unreachable_scheduler_is_a_clear_error_within_seconds_and_nothing_is_written(
        session, tmp_path, mocap, monkeypatch):
    base, sess, cal, config = session
    t0 = time.perf_counter()
    with pytest.raises(SchedulerError, match="tcp://127.0.0.1:1 cannot be reached"):
        run_batch(sess, cal, tmp_path / "out", config, scheduler="tcp://127.0.0.1:1")
    assert time.perf_counter() - t0 < 10
    assert not (tmp_path / "out").exists()
    monkeypatch.setattr("studio.executors.CONNECT_TIMEOUT_S", 1.0)  # the same refusal, sooner
    status, _, err = mocap("detect", sess / "a", "--out", tmp_path / "d.parquet", "--scheduler", "tcp://127.0.0.1:1")
    assert status == 2 and "cannot be reached" in err
    assert not (tmp_path / "d.parquet").exists()
