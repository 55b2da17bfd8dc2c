"""The local pool: started at once in the background, and this process a worker while it starts."""

from __future__ import annotations

import concurrent.futures
import os

import numpy as np
import pandas as pd
import pytest

from datasets.projected import ProjectionNoise, project_detections
from datasets.rigs import default_studio
from mocap.errors import MocapError
from studio.executors import LocalPool, SerialExecutor, executor_workers, make_executor
from studio.streaming import SERIAL_BELOW_FRAMES, workers_for
from triangulate import ReconstructOptions
from triangulate.stream import RECONSTRUCT_FRAMES, frame_chunks, reconstruct_chunks


def moving_markers(n_frames: int, n_markers: int) -> np.ndarray:
    """(n_frames, n_markers, 3) m: a grid of markers 0.12 m apart swaying through the volume, 3 % hidden."""
    side = int(np.ceil(np.sqrt(n_markers)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n_markers] * 0.12
    base = np.column_stack([g - g.mean(axis=0), np.full(n_markers, 1.0)])
    t = np.arange(n_frames)[:, None, None] / 100.0
    sway = np.concatenate([0.4 * np.sin(0.7 * t), 0.3 * np.cos(0.5 * t), 0.1 * np.sin(t)], axis=2)
    pos = base[None] + sway
    pos[np.random.default_rng(1).random(pos.shape[:2]) < 0.03] = np.nan  # brief occlusions: gaps to fill
    return pos


@pytest.fixture(scope="module")
def take():
    rig = default_studio()
    det = project_detections(rig, moving_markers(260, 10), ProjectionNoise(spurious_per_camera=0.5, seed=4))
    return rig, det.detections


def test_a_pool_starts_every_process_before_any_task():
    with LocalPool(2, ("triangulate.stream",)) as pool:
        assert pool.wait_ready(120)
        assert pool.ready == pool.processes == executor_workers(pool) == 2
        assert pool.start_seconds is not None and pool.start_seconds > 0
        pids = {f.result() for f in [pool.submit(os.getpid) for _ in range(8)]}
        assert pids <= set(pool._processes) and os.getpid() not in pids
        cpu = pool.cpu_seconds()
        assert cpu is None or cpu > 0  # the forkserver's imports at least


def test_make_executor_gives_a_pool_above_one_worker():
    assert isinstance(make_executor(1), SerialExecutor)
    with make_executor(2) as ex:
        assert isinstance(ex, LocalPool) and ex.processes == 2
    with pytest.raises(MocapError, match="processes must be a positive integer, got 0"):
        LocalPool(0)


class _Starting(concurrent.futures.Executor):
    """A pool whose processes are not up yet: nothing may be submitted to it."""

    processes = 1
    ready = 0

    def submit(self, fn, /, *args, **kwargs):
        raise AssertionError("a block was sent to a pool that is not up")


def test_this_process_reconstructs_while_the_pool_starts(take):
    rig, det = take
    stats: dict = {}
    serial = pd.concat([r.points for r in reconstruct_chunks(rig, frame_chunks(det, 30),
                                                             ReconstructOptions())])
    got = pd.concat([r.points for r in reconstruct_chunks(rig, frame_chunks(det, 30), ReconstructOptions(),
                                                          executor=_Starting(), here=True, stats=stats)])
    pd.testing.assert_frame_equal(got, serial)
    assert stats["blocks"] == stats["blocks here"] == -(-260 // RECONSTRUCT_FRAMES)


def test_blocks_shared_between_this_process_and_a_pool_are_the_serial_points(take):
    rig, det = take
    serial = list(reconstruct_chunks(rig, frame_chunks(det, 30), ReconstructOptions()))
    stats: dict = {}
    with LocalPool(1, ("triangulate.stream",)) as pool:
        assert pool.wait_ready(120)
        shared = list(reconstruct_chunks(rig, frame_chunks(det, 30), ReconstructOptions(), executor=pool,
                                         here=True, stats=stats))
    assert stats["blocks"] == len(serial) == 6
    assert stats["blocks"] - stats["blocks here"] >= 1  # the pool's process had some
    for a, b in zip(serial, shared):
        pd.testing.assert_frame_equal(a.points, b.points)
        pd.testing.assert_frame_equal(a.observations, b.observations)


def test_a_small_take_runs_in_this_process():
    assert workers_for(4, SERIAL_BELOW_FRAMES - 1) == 1
    assert workers_for(4, SERIAL_BELOW_FRAMES) == 4
    assert workers_for(None, None) is None


def test_a_forked_pool_starts_in_the_calling_thread():
    with LocalPool(2, method="fork") as pool:
        assert pool.method == "fork"
        assert not pool._warm_thread.is_alive()  # no start-up thread: the processes exist already
        assert len(pool._processes) == 2
        assert pool.wait_ready(60) and pool.ready == 2
        assert {f.result() for f in [pool.submit(os.getpid) for _ in range(4)]} <= set(pool._processes)
    with pytest.raises(MocapError, match="start method must be 'forkserver' or 'fork', got 'spawn'"):
        LocalPool(1, method="spawn")


def test_gap_filling_shared_with_a_pool_gives_the_serial_rows(take, tmp_path):
    from triangulate.stream import ChunkTracker

    rig, det = take
    recs = list(reconstruct_chunks(rig, frame_chunks(det, 30), ReconstructOptions()))
    out = {}
    for name in ("serial", "pool"):
        stats: dict = {}
        with ChunkTracker(100.0, spool_dir=tmp_path, spool_frames=20) as tracker:
            for r in recs:
                tracker.add(r.points)
            if name == "serial":
                out[name] = pd.concat(list(tracker.results(stats=stats)), ignore_index=True)
                assert stats["windows"] == stats["windows here"] > 1
            else:
                with LocalPool(1, method="fork") as pool:
                    assert pool.wait_ready(60)
                    out[name] = pd.concat(list(tracker.results(pool, stats=stats)), ignore_index=True)
                assert stats["windows"] - stats["windows here"] >= 1  # the pool filled some
                assert tracker.cpu_elsewhere > 0
    assert out["serial"]["filled"].any()  # there were gaps to fill
    pd.testing.assert_frame_equal(out["pool"], out["serial"])
