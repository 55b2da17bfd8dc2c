"""A take's detection streamed: chunks of frames detected, checked and written as they finish.

:func:`iter_detect_stage` is :func:`studio.pipeline.detect_stage` a chunk of
consecutive frames at a time (:func:`detect.batch.iter_detect_take_estimators`:
images read one frame at a time, a pool's chunks collected in order);
:func:`stream_detections` writes the chunks of one estimator into a Parquet
table (:class:`mocap.files.TableWriter`: the row groups, and the bytes, of
the table written whole) and keeps only :class:`DetectionCounts`, the
per-camera summary ``mocap detect`` prints, as counts. Memory holds a chunk
and one row group, whatever the take's length.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pandas as pd

from mocap.files import TableWriter
from mocap.progress import Progress
from studio.config import RunConfig
from studio.inputs import RunInputError, check_detections

__all__ = ["DetectionCounts", "DetectStream", "iter_detect_stage", "stream_detections"]

log = logging.getLogger(__name__)


def iter_detect_stage(take, config: RunConfig, estimators: Sequence[str] | None = None, *,
                      workers: int | None = 1, opener: Callable[[], Any] | None = None,
                      progress: bool | None = None, chunk_frames: int | None = None
                      ) -> Iterator[dict[str, pd.DataFrame]]:
    """:func:`studio.pipeline.detect_stage` a chunk of consecutive frames at a time, in frame order.

    Parameters
    ----------
    take, config, estimators, workers, opener, progress
        As :func:`studio.pipeline.detect_stage`.
    chunk_frames : int, optional
        Frames of a chunk detected in this process (default
        :func:`detect.batch.iter_detect_take_estimators`' 100; a pool's chunks
        are its tasks).

    Yields
    ------
    dict of str to DataFrame
        Each estimator's detections of the chunk (``detect.DETECTION_COLUMNS``,
        sorted by frame, ``blob_id`` numbering the take's rows from 0); chunks
        without a blob are left out. Put together, ``detect_stage``'s tables.

    Raises
    ------
    RunInputError
        No blob in the whole take (raised after the last chunk), a camera or
        frame not in the take.
    detect.errors.DetectionInputError
        A bad image (naming the frame and camera).
    """
    from datasets.takes import open_take
    from detect.batch import iter_detect_take_estimators

    estimators = list(dict.fromkeys(estimators or [config.detect.estimator]))
    kw = config.detect.options().kwargs()
    kw.pop("estimator")
    if opener is None and getattr(take, "path", None) is not None and not hasattr(take, "scene"):
        opener = functools.partial(open_take, take.path)
    name = getattr(take, "path", None)
    what = f"take {take.path}"
    cameras = list(take.cameras)
    bar = Progress(f"detect {getattr(name, 'name', name) or 'take'}", len(take), progress)
    any_rows = False
    if chunk_frames is not None:
        kw["chunk_frames"] = chunk_frames
    try:
        for chunk in iter_detect_take_estimators(take, estimators, workers=workers, opener=opener,
                                                 progress=lambda k, n: bar.update(k), **kw):
            if not len(chunk[estimators[0]]):
                continue
            any_rows = True
            yield {e: check_detections(d, cameras, None, what) for e, d in chunk.items()}
    finally:
        bar.close()
    if not any_rows:
        raise RunInputError(f"{what}: no blobs detected in the {len(take.frames)} frames x {len(cameras)} "
                            "cameras (an empty take: check the threshold and exposure)")


@dataclass
class DetectionCounts:
    """``mocap detect``'s per-camera summary, gathered chunk by chunk (counts, not rows).

    Per camera: blobs, occluded and border blobs, and the threshold of each
    image with its blobs (the median threshold of the blobs is the weighted
    median of these: 16 bytes an image, not a blob).

    Attributes
    ----------
    cameras : list of str
        In order of first appearance (as ``groupby(sort=False)``).
    """

    cameras: list[str] = field(default_factory=list)
    _blobs: dict = field(default_factory=dict)
    _occluded: dict = field(default_factory=dict)
    _border: dict = field(default_factory=dict)
    _thresholds: dict = field(default_factory=dict)  # camera -> list of (values, blob counts)

    def add(self, det: pd.DataFrame) -> None:
        """Count a chunk of detections (``camera``, ``occluded``, ``border``, ``threshold`` DN)."""
        if not len(det):
            return
        cam = det["camera"].astype(str).to_numpy()
        occ = det["occluded"].to_numpy(bool)
        bor = det["border"].to_numpy(bool)
        thr = det["threshold"].to_numpy(np.float64)
        for c in pd.unique(cam):
            sel = cam == c
            if c not in self._blobs:
                self.cameras.append(c)
                self._blobs[c] = self._occluded[c] = self._border[c] = 0
                self._thresholds[c] = []
            self._blobs[c] += int(sel.sum())
            self._occluded[c] += int(occ[sel].sum())
            self._border[c] += int(bor[sel].sum())
            t = thr[sel]
            self._thresholds[c].append(np.unique(t[~np.isnan(t)], return_counts=True))

    @property
    def blobs(self) -> int:
        """Detections counted."""
        return int(sum(self._blobs.values()))

    def _median_threshold(self, camera: str) -> float:
        vals = np.concatenate([v for v, _ in self._thresholds[camera]])
        counts = np.concatenate([n for _, n in self._thresholds[camera]])
        if not len(vals):
            return float("nan")
        order = np.argsort(vals, kind="stable")
        vals, cum = vals[order], np.cumsum(counts[order])
        n = int(cum[-1])
        lo = vals[np.searchsorted(cum, (n - 1) // 2, side="right")]
        hi = vals[np.searchsorted(cum, n // 2, side="right")]
        return float((lo + hi) / 2)

    def table(self, n_frames: int) -> pd.DataFrame:
        """The per-camera summary: blobs an image, occluded and border %, median threshold (DN).

        Parameters
        ----------
        n_frames : int
            The take's frames.

        Returns
        -------
        DataFrame
            Indexed by camera: ``blobs_per_image``, ``occluded_pct``,
            ``border_pct``, ``threshold_dn`` (as the table's ``groupby``
            of before).
        """
        cams = self.cameras
        rows = {"blobs_per_image": [self._blobs[c] / max(n_frames, 1) for c in cams],
                "occluded_pct": [100 * self._occluded[c] / self._blobs[c] for c in cams],
                "border_pct": [100 * self._border[c] / self._blobs[c] for c in cams],
                "threshold_dn": [self._median_threshold(c) for c in cams]}
        return pd.DataFrame(rows, index=pd.Index(cams, name="camera"))


@dataclass
class DetectStream:
    """What :func:`stream_detections` wrote.

    Attributes
    ----------
    path : Path
        The table (in the output set's temporary folder until the commit).
    rows : int
        Detection rows.
    counts : DetectionCounts
    """

    path: Path
    rows: int
    counts: DetectionCounts


def stream_detections(take, config: RunConfig, path: str | Path, *, workers: int | None = 1,
                      opener: Callable[[], Any] | None = None, progress: bool | None = None,
                      chunk_frames: int | None = None,
                      on_chunk: Callable[[pd.DataFrame], None] | None = None) -> DetectStream:
    """Detect a take with ``config.detect.estimator`` and write its table chunk by chunk.

    Parameters
    ----------
    take, config, workers, opener, progress, chunk_frames
        As :func:`iter_detect_stage`.
    path : path-like
        The Parquet table to write (a temporary of an output set).
    on_chunk : callable, optional
        Called with each chunk written (to gather more summaries).

    Returns
    -------
    DetectStream

    Raises
    ------
    RunInputError, detect.errors.DetectionInputError
        As :func:`iter_detect_stage` (the file is then left unfinished: the
        output set removes it).
    """
    est = config.detect.estimator
    counts = DetectionCounts()
    with TableWriter(path) as w:
        for chunk in iter_detect_stage(take, config, [est], workers=workers, opener=opener, progress=progress,
                                       chunk_frames=chunk_frames):
            det = chunk[est]
            w.write(det)
            counts.add(det)
            if on_chunk is not None:
                on_chunk(det)
    log.info("detected %d blobs in %d frames x %d cameras", w.rows, len(take), len(take.cameras))
    return DetectStream(Path(path), w.rows, counts)
