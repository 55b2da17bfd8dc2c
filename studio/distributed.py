"""A take's detection as chunk tasks on an executor (local processes or a Dask cluster).

:func:`detect_on_executor` cuts a take's frames, in order, into chunks of
consecutive frames and submits one task per chunk to an executor from
:func:`studio.executors.make_executor`. Each task opens the take itself (from
its path: the images never travel, the workers must see the take's folder at
the same path) and detects its frames; the chunks' tables are put back in
frame order and the blobs numbered again, so the table is the same as
:func:`studio.pipeline.detect_stage` makes in one process, whatever the
chunks or the workers.

The commands' ``--scheduler ADDRESS|local:N``:

- ``mocap detect``: :func:`run_detect_on_scheduler`, the detection as chunk tasks;
- ``mocap run`` and ``mocap triangulate``: :func:`take_files_on_scheduler`
  detects the take on the cluster first, then the command runs its other
  stages here on that detections table (``mocap run --detections``;
  ``mocap triangulate DETECTIONS.parquet`` with the calibration in the take's
  camera order), so the points are those of the run without a scheduler.
  ``mocap run``'s report then compares no other estimator (it is given one
  table), and ``--taped`` (which needs the images here) is refused.

A worker that dies mid-chunk loses only that chunk's task: Dask runs it again
on another worker (up to ``distributed.scheduler.allowed-failures`` times,
then ``KilledWorker``), and as a chunk's table is placed by its position,
never appended as it arrives, no frame is repeated or lost.
"""

from __future__ import annotations

import functools
import math
import os
from concurrent.futures import Executor, as_completed
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd

from mocap.errors import MocapError
from mocap.files import write_table
from mocap.progress import Progress
from studio import inputs
from studio.config import RunConfig
from studio.executors import executor_workers, make_executor
from studio.inputs import check_detections
from studio.outputs import Outputs

__all__ = ["MAX_CHUNK_FRAMES", "ChunkError", "chunk_frames", "detect_on_executor", "detect_on_scheduler",
           "run_detect_on_scheduler", "take_files_on_scheduler"]

MAX_CHUNK_FRAMES = 200
"""Frames of a chunk task at most by default (a task then lasts seconds, not minutes)."""


class ChunkError(MocapError):
    """A chunk size that cannot cut a take (0 or negative)."""


def chunk_frames(frames: Sequence[int], workers: int, size: int | None = None) -> list[list[int]]:
    """``frames`` cut, in order, into chunks of consecutive frames.

    Parameters
    ----------
    frames : sequence of int
    workers : int
        Tasks run at once; the default size gives about 4 chunks each.
    size : int, optional
        Frames per chunk (default ``ceil(len / (4 workers))``, at most
        :data:`MAX_CHUNK_FRAMES`).

    Raises
    ------
    ChunkError
        A ``size`` below 1.
    """
    if size is None:
        size = min(MAX_CHUNK_FRAMES, max(1, math.ceil(len(frames) / (4 * max(1, workers)))))
    elif int(size) < 1:
        raise ChunkError(f"chunk size must be at least 1 frame, got {size}")
    size = int(size)
    return [list(frames[i:i + size]) for i in range(0, len(frames), size)]


def _detect_chunk(opener: Callable[[], Any], frames: list[int], estimators: list[str],
                  options: dict) -> dict[str, pd.DataFrame]:
    """One chunk of frames of the take ``opener()`` opens, detected in this (worker) process."""
    import cv2

    from detect.batch import detect_take_estimators

    cv2.setNumThreads(1)
    take = opener()
    return detect_take_estimators(take, estimators, frames=frames, workers=1, **options)


def detect_on_executor(take, config: RunConfig, executor: Executor, estimators: Sequence[str] | None = None,
                       *, chunk_size: int | None = None, opener: Callable[[], Any] | None = None,
                       progress: bool | None = None) -> dict[str, pd.DataFrame]:
    """Detect every image of a take as chunk tasks on ``executor``; the tables of one-process detection.

    Parameters
    ----------
    take : Take
        A take on disk (``take.path``), or any take with ``opener``.
    config : RunConfig
        ``[detect]`` (threshold, regions; the estimator if ``estimators`` is not given).
    executor : concurrent.futures.Executor
        From :func:`studio.executors.make_executor`.
    chunk_size : int, optional
        Frames per task (:func:`chunk_frames`).
    estimators, opener, progress
        As :func:`studio.pipeline.detect_stage`.

    Returns
    -------
    dict of str to DataFrame
        :func:`studio.pipeline.detect_stage`'s tables (``blob_id`` numbering
        the rows from 0), whatever the chunks and the workers.

    Raises
    ------
    ChunkError
        A chunk size below 1.
    detect.DetectionInputError, datasets.sources.TakeError
        A bad image (raised by the task that read it).
    """
    from datasets.takes import open_take
    from detect.core import empty_detections

    estimators = list(dict.fromkeys(estimators or [config.detect.estimator]))
    options = config.detect.options().kwargs()
    options.pop("estimator")
    if opener is None:
        opener = functools.partial(open_take, os.path.abspath(take.path))
    # The take's pixel noise, lens blur and illumination are measured once, over frames spread
    # through the take, as the one-process detection does; every chunk uses them (the same
    # sigma_px and occlusion flags whatever the chunks).
    from detect.batch import TAKE_NOISE_FRAMES, take_models

    options.update(take_models(take, list(take.cameras), list(take.frames),
                               {**options, "estimators": estimators}, TAKE_NOISE_FRAMES))
    chunks = chunk_frames(list(take.frames), executor_workers(executor), chunk_size)
    futures = {executor.submit(_detect_chunk, opener, c, estimators, options): i
               for i, c in enumerate(chunks)}
    parts: list[dict[str, pd.DataFrame] | None] = [None] * len(chunks)
    name = Path(str(getattr(take, "path", "take"))).name
    bar = Progress(f"detect {name}", len(take), progress)
    done = 0
    try:
        for fut in as_completed(futures):
            i = futures[fut]
            parts[i] = fut.result()
            done += len(chunks[i])
            bar.update(done)
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    finally:
        bar.close()
    out = {}
    for e in estimators:
        tables = [p[e] for p in parts if p is not None and len(p[e])]
        table = pd.concat(tables, ignore_index=True) if tables else empty_detections()
        table["blob_id"] = np.arange(len(table), dtype=np.int64)
        out[e] = check_detections(table, list(take.cameras), list(take.frames), f"take {take.path}")
    return out


def detect_on_scheduler(take, config: RunConfig, scheduler: str, estimators: Sequence[str] | None = None,
                        *, chunk_size: int | None = None, progress: bool | None = None
                        ) -> dict[str, pd.DataFrame]:
    """:func:`detect_on_executor` on the scheduler ``scheduler`` (``local:N`` or ``tcp://HOST:PORT``).

    Raises
    ------
    studio.executors.SchedulerError
        An address that does not answer within a few seconds.
    """
    with make_executor(scheduler=scheduler) as ex:
        return detect_on_executor(take, config, ex, estimators, chunk_size=chunk_size, progress=progress)


def run_detect_on_scheduler(take_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                            scheduler: str, *, progress: bool | None = None
                            ) -> tuple[pd.DataFrame, Any, Path]:
    """``mocap detect --scheduler``: :func:`studio.runs.run_detect` with the frames as cluster tasks.

    Returns
    -------
    detections : DataFrame
    take : Take
    path : Path
        The table written (nothing is, if the scheduler does not answer or a chunk fails).
    """
    take = inputs.open_input(take_path)
    with make_executor(scheduler=scheduler) as ex, Outputs({"detections": out}) as o:
        det = detect_on_executor(take, config, ex, progress=progress)[config.detect.estimator]
        o.table("detections", det)
    return det, take, Path(out)


def take_files_on_scheduler(take_path: str | os.PathLike, folder: str | os.PathLike, config: RunConfig,
                            scheduler: str, calibration: str | os.PathLike | None = None, *,
                            progress: bool | None = None) -> tuple[Path, Path, RunConfig]:
    """A take's detections made on a cluster, and its calibration, as files for the other stages.

    Parameters
    ----------
    take_path : path-like
        Take folder, image folder or video set.
    folder : path-like
        A scratch folder (a temporary one) for the two files.
    config : RunConfig
    scheduler : str
    calibration : path-like, optional
        Default the take's own ``rig.toml``.

    Returns
    -------
    detections : Path
        ``folder/detections.parquet`` (:func:`detect_on_executor`).
    calibration : Path
        ``folder/calibration.toml``: the calibration's cameras of the take, in
        the take's order (the order the stages use for a take).
    config : RunConfig
        Completed from the take (:func:`studio.inputs.take_config`: its frame rate, its markers).

    Raises
    ------
    FileNotFoundError, studio.inputs.RunInputError, calib.RigFileError
        The take or its calibration, checked before the cluster is asked.
    studio.executors.SchedulerError
    """
    take, config, rig = inputs.open_take_with_rig(take_path, config, calibration)
    folder = Path(folder)
    det = detect_on_scheduler(take, config, scheduler, progress=progress)[config.detect.estimator]
    return write_table(folder / "detections.parquet", det), rig.save(folder / "calibration.toml"), config
