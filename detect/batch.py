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

import pandas as pd

from detect.core import detect_markers, empty_detections
from detect.errors import DetectionInputError

__all__ = ["detect_take"]

log = logging.getLogger(__name__)

_WORKER: dict = {}


def _detect_frame(take: Any, frame: int, cameras: Sequence[str], kwargs: dict) -> pd.DataFrame:
    parts = []
    for cam in cameras:
        try:
            parts.append(detect_markers(take.image(cam, frame), frame=frame, camera=cam, **kwargs))
        except DetectionInputError as e:
            raise DetectionInputError(f"frame {frame}, camera {cam!r}: {e}") from None
    return pd.concat(parts, ignore_index=True)


def _init(opener: Callable[[], Any], cameras: Sequence[str], kwargs: dict) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER.update(take=opener(), cameras=list(cameras), kwargs=kwargs)


def _work(frame: int) -> pd.DataFrame:
    return _detect_frame(_WORKER["take"], frame, _WORKER["cameras"], _WORKER["kwargs"])


def _frames_in_pool(opener, frames, cameras, kwargs, workers) -> Iterator[pd.DataFrame]:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # OpenCV's threads do not survive a fork
    with ctx.Pool(workers, initializer=_init, initargs=(opener, cameras, kwargs)) as pool:
        yield from pool.imap(_work, frames, chunksize=max(1, len(frames) // (8 * workers)))


def detect_take(take: Any, estimator: str = "grey_com", threshold: str | float = "iterative", *,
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
        sorted by frame then camera in the take's order.

    Raises
    ------
    DetectionInputError
        For an unknown camera or frame, or a bad image (naming the frame and camera).
    """
    cams = list(take.cameras if cameras is None else cameras)
    unknown = [c for c in cams if c not in take.cameras]
    if unknown:
        raise DetectionInputError(f"camera(s) {unknown} not in the take (cameras: {take.cameras})")
    frs = list(take.frames if frames is None else frames)
    missing = sorted(set(frs) - set(take.frames))
    if missing:
        raise DetectionInputError(f"frame(s) {missing[:5]} not in the take")
    kwargs = dict(options, estimator=estimator, threshold=threshold)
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
    parts = []
    for k, df in enumerate(results, 1):
        parts.append(df)
        if progress is not None:
            progress(k, len(frs))
    if not parts:
        return empty_detections()
    return pd.concat(parts, ignore_index=True)

