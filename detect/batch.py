"""Detect a whole take: every camera, every frame, in parallel over frames.

A take is anything with ``cameras`` (list of names), ``frames`` (list of
ints) and ``image(camera, frame)`` (a 2-D uint8/uint16 array): a take on disk
(``datasets.open_take``), a simulated take in memory
(``datasets.simulate.SimulatedTake``), or your own. Worker processes open the
take themselves from ``opener`` (a picklable callable returning it), so
images never travel between processes.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pandas as pd

from detect.centres import Centres, get_estimator
from detect.core import DEFAULT_THRESHOLD, detect_blobs, detections_table, empty_detections
from detect.errors import DetectionInputError

__all__ = ["detect_take", "detect_take_estimators"]

log = logging.getLogger(__name__)

_WORKER: dict = {}


_BLOB_OPTIONS = ("threshold", "connectivity", "min_area", "max_area", "labeller", "max_blobs")


def _detect_frame(take: Any, frame: int, cameras: Sequence[str], kwargs: dict) -> dict[str, pd.DataFrame]:
    """One frame, every camera, every estimator of ``kwargs["estimators"]`` on the same blobs."""
    kw = dict(kwargs)
    estimators = kw.pop("estimators")
    blob_kw = {k: kw.pop(k) for k in _BLOB_OPTIONS if k in kw}
    fns = {e: get_estimator(e) for e in estimators}
    parts: dict[str, list] = {e: [] for e in estimators}
    for cam in cameras:
        try:
            blobs = detect_blobs(take.image(cam, frame), **blob_kw,
                                 where=f"frame {frame}, camera {cam!r}")
            for e, fn in fns.items():
                centres = fn(blobs, **kw) if blobs.n else Centres.empty()
                parts[e].append(detections_table(blobs, centres, frame, cam))
        except DetectionInputError as err:
            raise DetectionInputError(f"frame {frame}, camera {cam!r}: {err}") from None
    return {e: pd.concat(p, ignore_index=True) for e, p in parts.items()}


def _init(opener: Callable[[], Any], cameras: Sequence[str], kwargs: dict) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER.update(take=opener(), cameras=list(cameras), kwargs=kwargs)


def _work(frame: int) -> dict[str, pd.DataFrame]:
    return _detect_frame(_WORKER["take"], frame, _WORKER["cameras"], _WORKER["kwargs"])


def _frames_in_pool(opener, frames, cameras, kwargs, workers) -> Iterator[dict[str, pd.DataFrame]]:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # OpenCV's threads do not survive a fork
    with ctx.Pool(workers, initializer=_init, initargs=(opener, cameras, kwargs)) as pool:
        yield from pool.imap(_work, frames, chunksize=max(1, len(frames) // (8 * workers)))


def detect_take(take: Any, estimator: str = "grey_com", threshold: str | float = DEFAULT_THRESHOLD, *,
                cameras: Sequence[str] | None = None, frames: Sequence[int] | None = None,
                workers: int | None = 1, opener: Callable[[], Any] | None = None,
                progress: Callable[[int, int], None] | None = None, **options) -> pd.DataFrame:
    """Run :func:`detect.detect_markers` on every image of a take.

    Parameters
    ----------
    take : take-like
        Has ``cameras``, ``frames`` and ``image(camera, frame)``.
    estimator, threshold, **options
        As :func:`detect.detect_markers`.
    cameras, frames : sequence, optional
        Subsets (default all).
    workers : int or None
        Processes; 1 (default) works in this process; None uses every core.
        More than one needs ``opener``.
    opener : callable, optional
        Picklable, returns the take in a worker (for example
        ``functools.partial(datasets.open_take, path)``).
    progress : callable, optional
        Called as ``progress(frames_done, frames_total)`` after each frame.

    Returns
    -------
    pandas.DataFrame
        The detections of every image (columns :data:`detect.DETECTION_COLUMNS`),
        sorted by frame then camera in the take's order; ``blob_id`` numbers the
        rows from 0 in that order (unique in the take).

    Raises
    ------
    DetectionInputError
        For an unknown camera or frame, or a bad image (naming the frame and camera).
    """
    return detect_take_estimators(take, [estimator], threshold, cameras=cameras, frames=frames,
                                  workers=workers, opener=opener, progress=progress,
                                  **options)[estimator]


def detect_take_estimators(take: Any, estimators: Sequence[str],
                           threshold: str | float = DEFAULT_THRESHOLD,
                           *, cameras: Sequence[str] | None = None, frames: Sequence[int] | None = None,
                           workers: int | None = 1, opener: Callable[[], Any] | None = None,
                           progress: Callable[[int, int], None] | None = None,
                           **options) -> dict[str, pd.DataFrame]:
    """Several estimators on every image of a take, each image read (or rendered) once.

    The threshold and the regions are computed once per image and every
    estimator locates the same blobs, so the tables have the same rows in the
    same order (only the centre columns differ).

    Parameters
    ----------
    estimators : sequence of str
        Names in ``detect.ESTIMATORS``.
    take, threshold, cameras, frames, workers, opener, progress, **options
        As :func:`detect_take`.

    Returns
    -------
    dict of str to pandas.DataFrame
        The detections table of each estimator.
    """
    estimators = list(dict.fromkeys(estimators))
    if not estimators:
        raise DetectionInputError("no estimator given")
    for e in estimators:
        get_estimator(e)  # an unknown name fails here, before any work
    cams = list(take.cameras if cameras is None else cameras)
    unknown = [c for c in cams if c not in take.cameras]
    if unknown:
        raise DetectionInputError(f"camera(s) {unknown} not in the take (cameras: {take.cameras})")
    frs = list(take.frames if frames is None else frames)
    missing = sorted(set(frs) - set(take.frames))
    if missing:
        raise DetectionInputError(f"frame(s) {missing[:5]} not in the take")
    kwargs = dict(options, estimators=estimators, threshold=threshold)
    if workers is None:
        try:
            workers = len(os.sched_getaffinity(0))
        except AttributeError:
            workers = os.cpu_count() or 1
    if workers < 1:
        raise DetectionInputError(f"workers must be at least 1, got {workers}")
    if workers > 1 and opener is None:
        log.info("detect_take: no opener given, working in this process")
        workers = 1
    if workers > 1 and len(frs) > 1:
        results = _frames_in_pool(opener, frs, cams, kwargs, min(workers, len(frs)))
    else:
        results = (_detect_frame(take, f, cams, kwargs) for f in frs)
    parts: dict[str, list] = {e: [] for e in estimators}
    for k, tables in enumerate(results, 1):
        for e in estimators:
            parts[e].append(tables[e])
        if progress is not None:
            progress(k, len(frs))
    out = {e: pd.concat(p, ignore_index=True) if p else empty_detections() for e, p in parts.items()}
    for table in out.values():  # ids unique in the take, the same blob the same id in every table
        table["blob_id"] = np.arange(len(table), dtype=np.int64)
    return out
