"""``mocap triangulate`` on a detections table in bounded memory: chunks of frames in, files out.

:func:`stream_points` reads the detections a row batch at a time
(:func:`studio.inputs.iter_detections`), reconstructs each chunk of frames
(on the run's executor, :func:`studio.executors.make_executor`; the take's
noise measured once on its first frames: :mod:`triangulate.stream`), links
the points with the tracker's state carried (:class:`triangulate.stream.ChunkTracker`),
and writes the points, observations and detections tables a chunk at a time
(:class:`mocap.files.TableWriter`) into the run's temporary files; they move
into place together at the end (:class:`studio.outputs.Outputs`), as the
other runs' files do. The C3D and TRC are written in the second pass too,
block by block (:class:`mocap.motion_writers.C3DWriter`,
:class:`~mocap.motion_writers.TRCWriter`): their columns and frames
(:meth:`triangulate.stream.ChunkTracker.layout`) are known once the first
pass is done, so no stage holds the take's trajectories at once.

The result is the one-pass result (the points table of
:func:`studio.pipeline.reconstruct_stage` then :func:`studio.pipeline.track_stage`)
whatever the chunk size and the number of workers.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from calib import Rig
from mocap.files import TableWriter
from mocap.progress import Progress
from studio.config import RunConfig
from studio.outputs import Outputs

__all__ = ["CHUNK_FRAMES", "POOL_METHOD", "POOL_PRELOAD", "POOL_WAIT", "SERIAL_BELOW_FRAMES", "StreamRun",
           "stream_points", "workers_for"]

log = logging.getLogger(__name__)

CHUNK_FRAMES = 250
"""Frames a chunk by default (its detections, points and look-ahead are what memory holds)."""

SERIAL_BELOW_FRAMES = 300
"""Takes of fewer frames run in this process whatever the workers: below it, a pool costs more
than it saves. A forked pool is up and shut down in some 0.12 s of wall time; a block of 50
frames takes 80-100 ms to reconstruct, and the pool can only share the blocks after the noise
sample (the first 200 frames, measured in this process first), half of them each: 6 blocks
save ~0.27 s at 300 frames, 2 blocks ~0.09 s at 200 (measured on a 2-core machine:
docs/scale.md, "Two workers")."""


POOL_PRELOAD = ("triangulate.stream", "studio.config")
"""Modules a forkserver pool's processes import once, in the forkserver they are forked from
(with :data:`POOL_METHOD` ``"forkserver"``)."""


POOL_METHOD = "fork"
"""How the pool's processes start (:class:`studio.executors.LocalPool`): forked from this process
(reconstruction uses no OpenCV; no start-up: they have the suite imported), or ``"forkserver"``."""

POOL_WAIT = False
"""Wait for the pool's processes before the first block (tests: so that the pool gets blocks;
otherwise this process reconstructs while they start)."""


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def workers_for(workers: int | None, n_frames: int | None) -> int | None:
    """The workers to use for a take of ``n_frames`` frames (1 below :data:`SERIAL_BELOW_FRAMES`)."""
    if n_frames is not None and n_frames < SERIAL_BELOW_FRAMES:
        return 1
    return workers


@dataclass
class StreamRun:
    """What :func:`stream_points` did (counts, not tables).

    Attributes
    ----------
    frames : int
        Frames with detections.
    blobs : int
        Detection rows.
    points : int
        Rows of the points table (measured and filled).
    measured : int
        Points measured (not filled).
    filled : int
        Points filled in gaps.
    tracks : int
        Tracks kept.
    untracked : int
        Points in no track (``track = -1``).
    labels : list of str
        Labels given.
    seconds : dict of str to float
        Wall-clock seconds: ``reconstruct + track`` (the first pass),
        ``fill, label, write`` (the second); and CPU seconds: ``CPU
        reconstruct`` (:func:`triangulate.reconstruct`, in whichever process),
        ``CPU link``, ``CPU fill gaps``, ``CPU label`` (the tracker's kernels)
        and ``CPU rest`` (everything else this function did in this process:
        reading, batching, spooling, writing).
    files : dict of str to Path
    pool : dict of str to float
        How the reconstruction was shared: ``workers`` (this process and the
        pool's), ``blocks``, ``blocks here`` (reconstructed in this process),
        ``waits`` and ``wait s`` (collections that waited for a worker, and
        the seconds), ``windows`` and ``windows here`` (the second pass's
        gap-filling windows, and those filled here), ``start s`` (the pool's start-up, wall seconds; None
        when no pool, or not up before the end).
    """

    frames: int = 0
    blobs: int = 0
    points: int = 0
    measured: int = 0
    filled: int = 0
    tracks: int = 0
    untracked: int = 0
    labels: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)
    pool: dict[str, float | None] = field(default_factory=dict)


def _motion_writers(tracker, o: Outputs, fps: float, marker_sets: Sequence, c3d: bool, trc: bool,
                    trc_axes: str) -> list:
    """[layout, C3D writer, TRC writer] as asked (the trajectories' layout once the first pass is done)."""
    from mocap.motion_writers import C3DWriter, TRCWriter
    from studio.inputs import RunInputError

    if not (c3d or trc):
        return []
    layout = tracker.layout([lab for s in marker_sets for lab in s.labels])
    if layout is None:
        raise RunInputError("no tracked points: nothing to write to C3D or TRC (nothing was written)")
    out: list = [layout]
    if c3d:
        out.append(C3DWriter(o.path("c3d"), layout.labels, layout.first_frame, layout.n_frames, fps))
    if trc:
        out.append(TRCWriter(o.path("trc"), layout.labels, layout.first_frame, layout.n_frames, fps,
                             axes=trc_axes))
    return out


def stream_points(rig: Rig, chunks: Iterable[pd.DataFrame], config: RunConfig, o: Outputs, *,
                  marker_sets: Sequence = (), workers: int | None = 1, n_frames: int | None = None,
                  write_detections: bool = False, write_observations: bool = False,
                  c3d: bool = False, trc: bool = False, trc_axes: str = "z-up",
                  progress: bool | None = None) -> StreamRun:
    """Reconstruct, track and write a take's chunks of detections into the outputs ``o``.

    Parameters
    ----------
    rig : Rig
        The calibration, restricted to the take's cameras.
    chunks : iterable of DataFrame
        Detections, chunks of whole frames in frame order.
    config : RunConfig
        ``[triangulate]``, ``[tracking]``, ``[run] fps``.
    o : Outputs
        Names ``points`` and, as asked, ``detections``, ``observations``,
        ``c3d``, ``trc``.
    marker_sets : sequence of MarkerSet
    workers : int or None
        Reconstruction processes (:func:`studio.executors.make_executor`).
    n_frames : int, optional
        Frames of the take, when known (a small take runs in this process).
    progress : bool or None

    Returns
    -------
    StreamRun

    Raises
    ------
    studio.inputs.RunInputError
        No tracked point to write to C3D / TRC.
    """
    from studio.executors import LocalPool
    from triangulate.stream import ChunkTracker, reconstruct_chunks

    run = StreamRun()
    opts = config.reconstruct_options()
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    cpu: dict[str, float] = {}
    points_path = o.path("points")
    det_w = TableWriter(o.path("detections")) if write_detections else None
    obs_w = TableWriter(o.path("observations")) if write_observations else None
    bar = Progress("reconstruct + track", n_frames or 0, progress)

    def counted() -> Iterable[pd.DataFrame]:
        for chunk in chunks:
            run.blobs += len(chunk)
            if det_w is not None:
                det_w.write(chunk)
            yield chunk

    n_workers = workers_for(workers, n_frames)
    n_workers = _cores() if n_workers is None else n_workers
    spool = points_path.parent
    stats: dict[str, float] = {}
    fill_stats: dict[str, float] = {}
    pool_cpu = None
    # this process is one of the workers: it reconstructs blocks between its own work (reading,
    # tracking, writing) while the pool's n - 1 processes start and whenever they are all busy
    ex = LocalPool(n_workers - 1, POOL_PRELOAD, POOL_METHOD) if n_workers > 1 else None
    if ex is not None and POOL_WAIT:
        ex.wait_ready()
    with (ex if ex is not None else contextlib.nullcontext()), \
            ChunkTracker(config.run.fps, config.tracking, marker_sets, spool_dir=spool) as tracker:
        empty_points = empty_obs = None
        for rec in reconstruct_chunks(rig, counted(), opts, executor=ex, in_flight=2 * n_workers + 2,
                                      cpu=cpu, here=True, stats=stats):
            run.frames += len(rec.frames)
            tracker.add(rec.points)
            empty_points = rec.points.iloc[:0] if empty_points is None else empty_points
            if obs_w is not None:
                obs_w.write(rec.observations)
                empty_obs = rec.observations.iloc[:0]
            bar.update(run.frames)
        bar.close()
        t_pass2 = time.perf_counter()
        writers = _motion_writers(tracker, o, config.run.fps, marker_sets, c3d, trc, trc_axes)
        try:
            with TableWriter(points_path) as pw:
                labels: set[str] = set()
                row = 0  # trajectories' rows written
                for block in tracker.results(ex, here=True, in_flight=2 * n_workers + 2, stats=fill_stats):
                    pw.write(block)
                    filled = block["filled"].to_numpy(bool)
                    run.points += len(block)
                    run.filled += int(filled.sum())
                    trk = block["track"].to_numpy()
                    run.untracked += int((trk < 0).sum())
                    if "label" in block:
                        labels |= set(block["label"]) - {""}
                    if writers and (trk >= 0).any():
                        layout = writers[0]
                        stop = int(block["frame"].to_numpy(np.int64)[trk >= 0].max()) - layout.first_frame + 1
                        pos, fill = layout.arrange(block, row, stop)
                        for w in writers[1:]:
                            w.write(pos, fill) if w.what == "C3D" else w.write(pos)
                        row = stop
                if pw.rows == 0:
                    pw.close(empty=(empty_points if empty_points is not None else pd.DataFrame())
                             .assign(track=np.zeros(0, np.int64), filled=np.zeros(0, bool)))
            for w in writers[1:]:
                w.close()
        except BaseException:
            for w in writers[1:]:
                w.discard()
            raise
        run.measured = run.points - run.filled
        run.tracks = int((tracker.linker.renumbering() >= 0).sum())
        run.labels = sorted(labels)
        kernels = dict(tracker.cpu)
        kernels_elsewhere = tracker.cpu_elsewhere
        if ex is not None:  # its work is done: its processes' CPU, then free them
            pool_cpu = ex.cpu_seconds()
            ex.shutdown()
    if det_w is not None:
        det_w.close()
    if obs_w is not None:
        obs_w.close(empty=empty_obs)
    run.seconds["reconstruct + track"] = t_pass2 - t0
    run.seconds["fill, label, write"] = time.perf_counter() - t_pass2
    here = time.process_time() - cpu0
    run.seconds["CPU reconstruct"] = cpu.get("reconstruct", 0.0)
    for k, v in kernels.items():
        run.seconds[f"CPU {k}"] = v
    run.seconds["CPU rest"] = (here - cpu.get("reconstruct here", 0.0)
                               - (sum(kernels.values()) - kernels_elsewhere))
    run.pool = {"workers": n_workers, **stats, "windows": fill_stats.get("windows", 0),
                "windows here": fill_stats.get("windows here", 0),
                "start s": getattr(ex, "start_seconds", None) if ex is not None else None}
    if ex is not None:
        if run.pool["start s"] is not None:
            run.seconds["pool start"] = run.pool["start s"]
        run.seconds["waits for the pool"] = stats.get("wait s", 0.0) + fill_stats.get("wait s", 0.0)
        if pool_cpu is not None and ex.method == "forkserver":  # not this process's children
            run.seconds["CPU pool processes"] = pool_cpu
    log.info("reconstruction: %d workers, %d of %d blocks here, %d waits (%.2f s) for the pool, "
             "its start-up %s s; gap filling: %d of %d windows here", n_workers, stats.get("blocks here", 0),
             stats.get("blocks", 0), stats.get("waits", 0), stats.get("wait s", 0.0), run.pool["start s"],
             fill_stats.get("windows here", 0), fill_stats.get("windows", 0))
    run.files = dict(o.files)
    log.info("streamed %d frames: %d points (%d filled), %d tracks", run.frames, run.points, run.filled,
             run.tracks)
    return run
