"""Detect a whole take: every camera, every frame, in parallel over frames.

A take is anything with ``cameras`` (list of names), ``frames`` (list of
ints) and ``image(camera, frame)`` (a 2-D uint8/uint16 array): a take on disk
(``datasets.open_take``), a simulated take in memory
(``datasets.simulate.SimulatedTake``), or your own. A take whose
``iter_frames(cameras, frames=...)`` accepts ``frames`` is read through it,
in order (a video is decoded frame after frame, never sought per frame);
other takes are read with ``image``. Worker processes open the take
themselves from ``opener`` (a picklable callable returning it), so images
never travel between processes; each takes runs of consecutive frames and
reads a run in order (one seek to its start), and the runs' tables are put
back in order, so the table is the same whatever the number of workers.
"""

from __future__ import annotations

import inspect
import logging
import math
import os
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pandas as pd

from detect.centres import Centres, get_estimator
from detect.core import DEFAULT_THRESHOLD, detect_blobs, detections_table, empty_detections
from detect.errors import DetectionInputError
from detect.pixel_noise import PixelNoise, pool_pixel_noise
from detect.psf_estimate import pool_psf
from detect.regions import Blobs
from detect.take_noise import Illumination, fit_illumination

__all__ = ["TAKE_NOISE_FRAMES", "detect_take", "detect_take_estimators", "iter_detect_take_estimators",
           "take_illumination", "take_models", "take_pixel_noise", "take_psf"]

log = logging.getLogger(__name__)

_WORKER: dict = {}
_MAX_RUN = 100  # frames a worker reads in order per task (one seek each)
TAKE_NOISE_FRAMES = 5
"""Frames per camera whose blobs give a take's pixel-noise model (:func:`take_pixel_noise`)."""

_BLOB_OPTIONS = ("threshold", "connectivity", "min_area", "max_area", "labeller", "max_blobs")


_BLOB_FIELDS = ("area", "peak", "border", "merged", "level")
_CENTRE_FIELDS = ("x", "y", "sigma", "occluded", "x_alt", "y_alt")


@dataclass(frozen=True)
class _Rows:
    """One image's detections as arrays (a table per image costs as much as detecting it).

    ``blobs`` and ``centres`` hold the per-blob arrays of ``_BLOB_FIELDS`` and
    ``_CENTRE_FIELDS``: the attributes :func:`detect.core.detections_table` reads.
    """

    frame: int
    camera: str
    n: int
    blobs: tuple[np.ndarray, ...]
    centres: tuple[np.ndarray, ...]


def _rows(blobs: Blobs, centres: Centres, frame: int, camera: str) -> _Rows:
    return _Rows(frame, camera, blobs.n, tuple(np.asarray(getattr(blobs, k)) for k in _BLOB_FIELDS),
                 tuple(np.asarray(getattr(centres, k)) for k in _CENTRE_FIELDS))


def _table(rows: Sequence[_Rows]) -> pd.DataFrame:
    """One detections table of many images' rows, built once (``blob_id`` numbers its rows)."""
    if not rows:
        return empty_detections()
    blobs = SimpleNamespace(n=sum(r.n for r in rows), **{
        k: np.concatenate([r.blobs[i] for r in rows]) for i, k in enumerate(_BLOB_FIELDS)})
    centres = SimpleNamespace(**{
        k: np.concatenate([r.centres[i] for r in rows]) for i, k in enumerate(_CENTRE_FIELDS)})
    table = detections_table(blobs, centres)  # type: ignore[arg-type]  # the same attributes
    counts = [r.n for r in rows]
    table["frame"] = np.repeat(np.array([r.frame for r in rows], np.int64), counts)
    table["camera"] = pd.Series(np.repeat(np.array([r.camera for r in rows], dtype=object), counts),
                                index=table.index, dtype=object)
    return table


def _detect_images(images: dict[str, np.ndarray], frame: int, cameras: Sequence[str],
                   kwargs: dict) -> dict[str, list[_Rows]]:
    """One frame's images, every camera, every estimator of ``kwargs["estimators"]`` on the same blobs."""
    kw = dict(kwargs)
    estimators = kw.pop("estimators")
    blob_kw = {k: kw.pop(k) for k in _BLOB_OPTIONS if k in kw}
    take_noise = kw.pop("take_noise", None) or {}
    psf = kw.pop("take_psf", None) or {}
    light = kw.pop("take_illumination", None) or {}
    fns = {e: get_estimator(e) for e in estimators}
    parts: dict[str, list[_Rows]] = {e: [] for e in estimators}
    for cam in cameras:
        try:
            blobs = detect_blobs(images[cam], **blob_kw, where=f"frame {frame}, camera {cam!r}")
            ckw = dict(kw, pixel_noise=take_noise[cam]) if cam in take_noise else kw
            if cam in light:
                ckw = dict(ckw, illumination=light[cam])
            for e, fn in fns.items():
                ekw = dict(ckw, psf_sigma_px=psf[cam]) if e == "two_hypothesis" and cam in psf else ckw
                centres = fn(blobs, **ekw) if blobs.n else Centres.empty()
                parts[e].append(_rows(blobs, centres, frame, cam))
        except DetectionInputError as err:
            raise DetectionInputError(f"frame {frame}, camera {cam!r}: {err}") from None
    return parts


def _reads_in_order(take: Any) -> bool:
    """Whether ``take.iter_frames`` takes ``frames=`` (then a run of frames is read in order)."""
    try:
        return "frames" in inspect.signature(take.iter_frames).parameters
    except (AttributeError, TypeError, ValueError):
        return False


def _images_in_order(take: Any, frames: Sequence[int], cameras: Sequence[str],
                     ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """``(frame, {camera: image})`` of ``frames`` in the given order.

    Through ``take.iter_frames(cameras, frames=...)`` where the take has it (a
    video is then decoded in order, with one seek to the first frame), else
    one ``take.image`` per camera per frame (a simulated take renders each).
    """
    if _reads_in_order(take):
        return take.iter_frames(list(cameras), frames=list(frames))
    return ((f, {c: take.image(c, f) for c in cameras}) for f in frames)


def _detect_frames(take: Any, frames: Sequence[int], cameras: Sequence[str],
                   kwargs: dict) -> Iterator[dict[str, list[_Rows]]]:
    for f, images in _images_in_order(take, frames, cameras):
        yield _detect_images(images, f, cameras, kwargs)


def _init(opener: Callable[[], Any], cameras: Sequence[str], kwargs: dict) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER.update(take=opener(), cameras=list(cameras), kwargs=kwargs)


def _work(frames: list[int]) -> dict[str, pd.DataFrame]:
    """One run of consecutive frames, read in order by this worker's own take: a table each."""
    parts: dict[str, list[_Rows]] = {e: [] for e in _WORKER["kwargs"]["estimators"]}
    for rows in _detect_frames(_WORKER["take"], frames, _WORKER["cameras"], _WORKER["kwargs"]):
        for e, r in rows.items():
            parts[e].extend(r)
    return {e: _table(r) for e, r in parts.items()}


def _runs(frames: Sequence[int], workers: int) -> list[list[int]]:
    """``frames`` cut, in order, into about 4 runs per worker of at most ``_MAX_RUN`` frames."""
    size = min(_MAX_RUN, max(1, math.ceil(len(frames) / (4 * workers))))
    return [list(frames[i:i + size]) for i in range(0, len(frames), size)]


def _runs_shared(take, opener, runs, cameras, kwargs, workers) -> Iterator[dict[str, pd.DataFrame]]:
    """The runs' tables in order, detected by ``workers - 1`` spawned processes and this one.

    The processes start in the background (a spawned process imports the
    suite and opens the take: some 2.5 s); this process detects a run itself
    whenever the pool holds two runs a process (one running, one queued) or
    has not started, so it never waits idle for the pool and a second worker
    costs one process start, not two. A run's table does not depend on where
    it was detected (each run read in order from its first frame).
    """
    import multiprocessing as mp
    from collections import deque

    def here(run: list[int]) -> dict[str, pd.DataFrame]:
        parts: dict[str, list[_Rows]] = {e: [] for e in kwargs["estimators"]}
        for rows in _detect_frames(take, run, cameras, kwargs):
            for e, r in rows.items():
                parts[e].extend(r)
        return {e: _table(r) for e, r in parts.items()}

    processes = workers - 1
    ctx = mp.get_context("spawn")  # OpenCV's threads do not survive a fork
    limit = 2 * workers + 2  # runs held ahead of the one given out (memory)
    with ctx.Pool(processes, initializer=_init, initargs=(opener, cameras, kwargs)) as pool:
        pending: deque = deque()  # (AsyncResult or None, table or None)
        for run in runs:
            busy = sum(1 for r, _ in pending if r is not None and not r.ready())
            if busy < 2 * processes:
                pending.append((pool.apply_async(_work, (run,)), None))
            else:
                pending.append((None, here(run)))
            while pending and (len(pending) >= limit or pending[0][0] is None or pending[0][0].ready()):
                r, table = pending.popleft()
                yield table if r is None else r.get()
        while pending:
            r, table = pending.popleft()
            yield table if r is None else r.get()


MIN_POOL_IMAGES = 300
"""Fewest images a take needs for :func:`detect_take` to start a pool of workers.

Starting a spawned worker (Python, the suite, OpenCV) costs about 2.5 s of wall
time on this project's machine, and an image about 15 ms to detect: two workers
pay for their start only past about ``2 * 2.5 s / 15 ms`` = 330 images. Below,
the images are detected in this process (the same table)."""


def _sample_blobs(take: Any, cameras: Sequence[str], frames: Sequence[int], kwargs: dict,
                  n_frames: int) -> dict[str, list[Blobs]]:
    """Each camera's blobs of ``n_frames`` frames spread evenly over ``frames``."""
    frames = list(frames)
    if not frames or n_frames < 1:
        return {}
    pick = sorted({frames[int(i)] for i in np.linspace(0, len(frames) - 1, min(n_frames, len(frames)))})
    blob_kw = {k: kwargs[k] for k in _BLOB_OPTIONS if k in kwargs}
    many: dict[str, list[Blobs]] = {c: [] for c in cameras}
    for f in pick:
        for f_read, images in _images_in_order(take, [f], cameras):
            for c in cameras:
                try:
                    many[c].append(detect_blobs(images[c], **blob_kw, where=f"frame {f_read}, camera {c!r}"))
                except DetectionInputError as err:
                    raise DetectionInputError(f"frame {f_read}, camera {c!r}: {err}") from None
    return many


def take_pixel_noise(take: Any, cameras: Sequence[str], frames: Sequence[int], kwargs: dict,
                     n_frames: int = TAKE_NOISE_FRAMES,
                     blobs: dict[str, list[Blobs]] | None = None) -> dict[str, PixelNoise]:
    """Each camera's pixel-noise model, pooled over ``n_frames`` frames spread over ``frames``.

    The noise beyond shot and read noise (compression, pixel-gain spread) is a
    property of the camera and its settings, so it is measured once per take
    (:func:`detect.pixel_noise.pool_pixel_noise` over the sampled frames'
    blobs) rather than on the few markers of each frame. ``blobs``: the
    sampled frames' blobs per camera when the caller has them.
    """
    many = _sample_blobs(take, cameras, frames, kwargs, n_frames) if blobs is None else blobs
    out = {c: pool_pixel_noise(b) for c, b in many.items() if b}
    for c, n in out.items():
        log.debug("camera %s: pixel noise v0 %.3g DN^2, slope %.3g DN^2/DN over %d blobs", c, n.v0,
                  n.slope, n.n_blobs)
    return out


def take_psf(blobs: dict[str, list[Blobs]], noise: dict[str, PixelNoise] | None = None,
             limb_exponent: float = 1.0) -> dict[str, float]:
    """Each camera's lens blur (px), pooled over its sampled frames' blobs (``pool_psf``).

    A camera whose blobs measure nothing is left out (its frames then measure their own).
    """
    out = {}
    for c, many in blobs.items():
        est = pool_psf(many, (noise or {}).get(c), limb_exponent)
        if est.n_blobs:
            out[c] = est.sigma_px
            log.debug("camera %s: lens blur %.2f px over %d blobs", c, est.sigma_px, est.n_blobs)
    return out


def take_illumination(blobs: dict[str, list[Blobs]]) -> dict[str, Illumination]:
    """Each camera's relative illumination (vignetting), fitted once to its sampled frames' blobs.

    The lens's falloff is the camera's, so it is fitted over the take's sampled frames
    (:func:`detect.take_noise.fit_illumination`: more markers, at more places and depths, than one
    frame has) and every frame's ``sigma_px`` takes its share from that fit instead of fitting its
    own. A camera whose frames give too few usable blobs is left out (its frames fit their own).
    """
    out = {}
    for c, many in blobs.items():
        fit = fit_illumination(many)
        if fit is not None:
            out[c] = fit
            log.debug("camera %s: illumination %s over %d blobs", c,
                      "fitted" if fit.significant else "flat", fit.n_blobs)
    return out


def take_models(take: Any, cameras: Sequence[str], frames: Sequence[int], options: dict,
                n_frames: int = TAKE_NOISE_FRAMES) -> dict[str, dict]:
    """The per-camera models a take's frames share, from ``n_frames`` frames spread over ``frames``.

    Returns the detection options to add (none that ``options`` already sets): ``take_noise``
    (:func:`take_pixel_noise`), ``take_psf`` (:func:`take_psf`, when ``two_hypothesis`` is among
    ``options["estimators"]`` and its blur is left to be measured) and ``take_illumination``
    (:func:`take_illumination`, with the pooled noise). Empty when ``n_frames`` is 0 (every
    frame then measures its own).
    """
    estimators = options.get("estimators", ())
    given = {"pixel_noise", "gain_e_per_dn", "read_noise_dn", "take_noise"} & set(options)
    want_psf = ("two_hypothesis" in estimators and options.get("psf_sigma_px", "auto") in ("auto", None)
                and "take_psf" not in options)
    sample = (_sample_blobs(take, cameras, frames, options, n_frames)
              if n_frames and (want_psf or not given) else {})
    out: dict[str, dict] = {}
    if n_frames and not given:
        out["take_noise"] = take_pixel_noise(take, cameras, frames, options, n_frames, blobs=sample)
    if want_psf and sample:
        out["take_psf"] = take_psf(sample, out.get("take_noise", options.get("take_noise")),
                                   float(options.get("limb_exponent", 1.0)))
    if sample and "take_noise" in out and "illumination" not in options:
        out["take_illumination"] = take_illumination(sample)
    return out


def detect_take(take: Any, estimator: str = "grey_com", threshold: str | float = DEFAULT_THRESHOLD, *,
                cameras: Sequence[str] | None = None, frames: Sequence[int] | None = None,
                workers: int | None = 1, opener: Callable[[], Any] | None = None,
                progress: Callable[[int, int], None] | None = None,
                min_pool_images: int = MIN_POOL_IMAGES, **options) -> pd.DataFrame:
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
    min_pool_images : int
        Takes of fewer images are detected in this process whatever
        ``workers`` (:data:`MIN_POOL_IMAGES`; 0: always the pool).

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
                                  min_pool_images=min_pool_images, **options)[estimator]


def detect_take_estimators(take: Any, estimators: Sequence[str],
                           threshold: str | float = DEFAULT_THRESHOLD,
                           *, cameras: Sequence[str] | None = None, frames: Sequence[int] | None = None,
                           workers: int | None = 1, opener: Callable[[], Any] | None = None,
                           progress: Callable[[int, int], None] | None = None,
                           min_pool_images: int = MIN_POOL_IMAGES,
                           pixel_noise_frames: int = TAKE_NOISE_FRAMES,
                           **options) -> dict[str, pd.DataFrame]:
    """Several estimators on every image of a take, each image read (or rendered) once.

    The threshold and the regions are computed once per image and every
    estimator locates the same blobs, so the tables have the same rows in the
    same order (only the centre columns differ).

    Parameters
    ----------
    estimators : sequence of str
        Names in ``detect.ESTIMATORS``.
    take, threshold, cameras, frames, workers, opener, progress, min_pool_images, **options
        As :func:`detect_take`.
    pixel_noise_frames : int
        Frames per camera, spread over the take, whose blobs give the camera's
        pixel-noise model (:func:`take_pixel_noise`) that every frame's
        ``sigma_px`` then uses; 0 measures it per image. Not used when the
        options give ``pixel_noise``, ``gain_e_per_dn`` or ``read_noise_dn``.
        With ``two_hypothesis`` among the estimators and no number given as
        ``psf_sigma_px``, the same frames' blobs also give each camera's lens
        blur (:func:`take_psf`), which its occlusion test then judges with.

    Returns
    -------
    dict of str to pandas.DataFrame
        The detections table of each estimator.
    """
    parts: dict[str, list[pd.DataFrame]] = {e: [] for e in dict.fromkeys(estimators)}
    for chunk in iter_detect_take_estimators(take, estimators, threshold, cameras=cameras, frames=frames,
                                             workers=workers, opener=opener, progress=progress,
                                             min_pool_images=min_pool_images,
                                             pixel_noise_frames=pixel_noise_frames, **options):
        for e, t in chunk.items():
            if len(t):
                parts[e].append(t)
    return {e: pd.concat(t, ignore_index=True) if len(t) > 1 else (t[0] if t else empty_detections())
            for e, t in parts.items()}


def iter_detect_take_estimators(take: Any, estimators: Sequence[str],
                                threshold: str | float = DEFAULT_THRESHOLD,
                                *, cameras: Sequence[str] | None = None, frames: Sequence[int] | None = None,
                                workers: int | None = 1, opener: Callable[[], Any] | None = None,
                                progress: Callable[[int, int], None] | None = None,
                                min_pool_images: int = MIN_POOL_IMAGES,
                                pixel_noise_frames: int = TAKE_NOISE_FRAMES,
                                chunk_frames: int = _MAX_RUN, **options) -> Iterator[dict[str, pd.DataFrame]]:
    """:func:`detect_take_estimators` a chunk of consecutive frames at a time, in frame order.

    Memory holds a chunk's blobs (and, with a pool, the chunks the workers
    finished ahead), never the take's: images are read one frame at a time.
    Put together, the chunks are :func:`detect_take_estimators`' tables row
    for row (``blob_id`` numbering the take's rows from 0).

    Parameters
    ----------
    take, estimators, threshold, cameras, frames, workers, opener, progress, min_pool_images, \
pixel_noise_frames, **options
        As :func:`detect_take_estimators`.
    chunk_frames : int
        Frames of a chunk in this process (a pool's chunks are its tasks,
        at most ``_MAX_RUN`` frames).

    Yields
    ------
    dict of str to pandas.DataFrame
        Each estimator's detections of the chunk's frames.

    Raises
    ------
    DetectionInputError
        No or an unknown estimator, a camera or frame not in the take, a
        chunk size below 1 (before any image is read).
    """
    if isinstance(chunk_frames, bool) or not isinstance(chunk_frames, (int, np.integer)) or chunk_frames < 1:
        raise DetectionInputError(f"chunk_frames must be a positive number of frames, got {chunk_frames!r}")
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
    kwargs.update(take_models(take, cams, frs, kwargs, pixel_noise_frames))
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
    if workers > 1 and len(frs) * len(cams) < min_pool_images:
        log.info("detect_take: %d images, fewer than %d: working in this process (a pool would not pay "
                 "for its start)", len(frs) * len(cams), min_pool_images)
        workers = 1
    if workers > 1 and len(frs) > 1:
        workers = min(workers, len(frs))
        runs = _runs(frs, workers)
        # this process is one of the workers (it detects while the pool starts, and when it is busy)
        chunks: Iterator[dict[str, pd.DataFrame]] = _runs_shared(take, opener, runs, cams, kwargs, workers)
    else:
        runs = [frs[i:i + int(chunk_frames)] for i in range(0, len(frs), int(chunk_frames))]

        def in_order() -> Iterator[dict[str, pd.DataFrame]]:
            frame_rows = _detect_frames(take, frs, cams, kwargs)
            for run in runs:
                rows: dict[str, list[_Rows]] = {e: [] for e in estimators}
                for _ in run:
                    for e, r in next(frame_rows).items():
                        rows[e].extend(r)
                yield {e: _table(r) for e, r in rows.items()}

        chunks = in_order()
    done = n_rows = 0
    for run, tables in zip(runs, chunks, strict=True):
        n = 0
        for e in estimators:  # ids unique in the take, the same blob the same id in every table
            n = len(tables[e])
            tables[e]["blob_id"] = np.arange(n_rows, n_rows + n, dtype=np.int64)
        n_rows += n
        done += len(run)
        if progress is not None:
            progress(done, len(frs))
        yield tables
