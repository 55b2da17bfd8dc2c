"""A take in chunks of frames: reconstruction and tracking in bounded memory, the one-pass result.

Reconstruction (:func:`reconstruct_chunks`) is per frame once the 2D noise is
known, so the noise is measured once, on a fixed sample (the take's first
:data:`NOISE_FRAMES` frames with blobs), and handed to every chunk
(``ReconstructOptions.noise_scale``): the points do not depend on the chunk
size nor on the number of workers. The chunks go to a
:class:`concurrent.futures.Executor` a few at a time and come back in order.

Tracking (:class:`ChunkTracker`) in two passes over a spool file (Parquet,
one row group a chunk):

1. linking, its state carried from chunk to chunk
   (:class:`triangulate.tracks.TrackLinker`): every point gets its raw track,
   and the points go to the spool; what is kept of the take is per track
   (measured points, first frame);
2. then, chunk by chunk, the raw tracks renumbered as :func:`link_tracks`
   numbers them (the short ones -1), the gaps filled by
   :func:`triangulate.gaps.fill_gaps` on a window reaching
   :func:`fill_margin` frames either side of the chunk (a gap of at most
   ``max_gap`` frames and the ``fill_context`` measured frames each side
   lie inside it: a track is never unseen more than ``max_missed`` frames
   between two of its points), with the take's frame origin and the
   tracks' measured counts, so every filled value is the one-pass value to
   the bit.

Labelling with marker sets needs every track pair's distance percentiles
over the whole take: between the passes the measured positions are read
back from the spool, a row group at a time, as blocks of the (frames,
tracks, 3) trajectories :func:`triangulate.label_tracks` builds, and
:func:`triangulate.marker_sets.label_position_blocks` labels them block by
block (a few passes; the same labels); the label per track is then added
to every row of the second pass. Memory holds a block, not the take.
"""

from __future__ import annotations

import concurrent.futures
import logging
import os
import tempfile
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import pandas as pd

from calib import Rig
from mocap.errors import MocapError
from triangulate.correspond import Reconstruction, ReconstructOptions, reconstruct
from triangulate.tracks import _XYZ, TrackerConfig, TrackLinker

__all__ = ["NOISE_FRAMES", "RECONSTRUCT_FRAMES", "SPOOL_FRAMES", "ChunkTracker", "StreamError",
           "TrajectoryLayout", "check_chunk_frames", "fill_margin", "frame_chunks", "noise_scale",
           "reconstruct_chunks", "shared_map"]

log = logging.getLogger(__name__)

NOISE_FRAMES = 200
"""Frames with blobs, from the take's first, on which the take's 2D noise is measured."""

RECONSTRUCT_FRAMES = 50
"""Frames of one :func:`triangulate.reconstruct` call (one task): fixed, because the batched
solvers' last bits depend on the batch; so the points are the same to the bit in any chunks."""


SPOOL_FRAMES = 1000
"""Frames of one spool row group, the block of the second pass: its gap filling reads
:func:`fill_margin` frames either side, so a longer block re-reads fewer (memory: one block
and its margins, some 50,000 points at 50 markers)."""


class StreamError(MocapError):
    """A chunk size, or a chunk of frames out of order."""


def check_chunk_frames(chunk_frames: int, what: str = "chunk_frames") -> int:
    """``chunk_frames`` as a positive int, or a StreamError naming it."""
    if isinstance(chunk_frames, bool) or not isinstance(chunk_frames, (int, np.integer)) or chunk_frames < 1:
        raise StreamError(f"{what} must be a positive number of frames, got {chunk_frames!r}")
    return int(chunk_frames)


def frame_chunks(detections: pd.DataFrame, chunk_frames: int) -> Iterator[pd.DataFrame]:
    """The rows of ``chunk_frames`` frames at a time, in frame order (whole frames).

    Parameters
    ----------
    detections : DataFrame
        Any table with an int ``frame`` column, any row order.
    chunk_frames : int
        Frames (present in the table) per chunk, >= 1.

    Raises
    ------
    StreamError
        ``chunk_frames`` not positive.
    """
    n = check_chunk_frames(chunk_frames)
    det = detections.sort_values("frame", kind="stable") if len(detections) else detections
    frame = det["frame"].to_numpy(np.int64)
    frames = np.unique(frame)
    for k in range(0, len(frames), n):
        lo = int(np.searchsorted(frame, frames[k], side="left"))
        hi = int(np.searchsorted(frame, frames[min(k + n, len(frames)) - 1], side="right"))
        yield det.iloc[lo:hi]


def noise_scale(rig: Rig, sample: pd.DataFrame, options: ReconstructOptions) -> tuple[float, ...] | None:
    """The 2D noise scale of each camera measured on a sample of a take, or None when nothing is measured.

    Parameters
    ----------
    rig : Rig
    sample : DataFrame
        The detections of the take's first :data:`NOISE_FRAMES` frames.
    options : ReconstructOptions

    Returns
    -------
    tuple of float or None
        ``options.noise_scale`` if set; None when the options measure nothing
        (``measure_noise`` off, or a fixed ``sigma_px``); else the measured
        (or fallback) scale per rig camera.
    """
    if options.noise_scale is not None:
        return tuple(options.noise_scale)
    if not options.measure_noise or (options.sigma_px > 0 and "sigma_px" not in sample.columns):
        return None
    rec = reconstruct(rig, sample, options)
    if rec.noise is None or rec.noise.source == "fixed":
        return None
    log.info("2D noise of the take (%s, from its first %d frames): %s", rec.noise.source,
             len(np.unique(sample["frame"].to_numpy(np.int64))),
             ", ".join(f"{s:.3g}" for s in rec.noise.scale))
    return tuple(float(s) for s in rec.noise.scale)


def _reconstruct_chunk(rig: Rig, detections: pd.DataFrame, options: ReconstructOptions
                       ) -> tuple[Reconstruction, float, int]:
    """The block's reconstruction, the CPU seconds it took and the process that ran it."""
    t0 = time.process_time()
    rec = reconstruct(rig, detections, options)
    return rec, time.process_time() - t0, os.getpid()


def reconstruct_chunks(rig: Rig, chunks: Iterable[pd.DataFrame], options: ReconstructOptions, *,
                       executor: concurrent.futures.Executor | None = None, in_flight: int = 4,
                       cpu: dict[str, float] | None = None, here: bool = False,
                       stats: dict[str, float] | None = None) -> Iterator[Reconstruction]:
    """:func:`triangulate.reconstruct` of each chunk of whole frames, in order, in one noise.

    Parameters
    ----------
    rig : Rig
    chunks : iterable of DataFrame
        Detections (:func:`reconstruct`'s table), chunks of whole frames in
        frame order (a frame in one chunk only).
    options : ReconstructOptions
        Without ``noise_scale``, the noise is measured first on the first
        :data:`NOISE_FRAMES` frames (:func:`noise_scale`; the chunks holding
        them are held until then).
    executor : concurrent.futures.Executor, optional
        Where the chunks run (default here, one after the other).
    in_flight : int
        Blocks submitted (or done here) ahead of the one collected (memory:
        that many blocks and their results).
    cpu : dict of str to float, optional
        CPU seconds added to it: ``"reconstruct"`` (the blocks' and the noise
        sample's :func:`triangulate.reconstruct` calls, wherever they ran)
        and ``"reconstruct here"`` (those run in this process).
    here : bool
        This process is a worker too: a block goes to the executor only when
        one of its processes is up (its ``ready``, when it has one) and the
        executor holds fewer than two blocks a process (one running, one
        queued, so no process waits for the next) and it is not the last
        (:func:`shared_map`); otherwise this process reconstructs it, between
        its own work on the results. The same
        points either way (a block's result does not depend on where it ran).
    stats : dict of str to float, optional
        Counts added to it: ``"blocks"``, ``"blocks here"``, ``"waits"``
        (collections that waited for a worker's block) and ``"wait s"``
        (the seconds they waited).

    Yields
    ------
    Reconstruction
        One per block of :data:`RECONSTRUCT_FRAMES` frames (the chunks cut
        and joined into these blocks), in frame order.
    """
    it = iter(chunks)
    held: list[pd.DataFrame] = []
    n_frames = 0
    for chunk in it:
        held.append(chunk)
        n_frames += len(np.unique(chunk["frame"].to_numpy(np.int64)))
        if n_frames >= NOISE_FRAMES:
            break
    if not held:
        return
    sample = pd.concat(held, ignore_index=True) if len(held) > 1 else held[0]
    frames = np.unique(sample["frame"].to_numpy(np.int64))
    if len(frames) > NOISE_FRAMES:
        sample = sample[sample["frame"].to_numpy(np.int64) <= frames[NOISE_FRAMES - 1]]
    cpu = cpu if cpu is not None else {}
    for k in ("reconstruct", "reconstruct here"):
        cpu.setdefault(k, 0.0)
    t_noise = time.process_time()
    opts = replace(options, noise_scale=noise_scale(rig, sample, options))
    t_noise = time.process_time() - t_noise
    cpu["reconstruct"] += t_noise
    cpu["reconstruct here"] += t_noise
    del sample
    me = os.getpid()

    def collect(result: tuple[Reconstruction, float, int]) -> Reconstruction:
        rec, seconds, pid = result
        cpu["reconstruct"] += seconds
        if pid == me:
            cpu["reconstruct here"] += seconds
        return rec

    def chained() -> Iterator[pd.DataFrame]:
        while held:
            yield held.pop(0)
        yield from it

    def blocks() -> Iterator[pd.DataFrame]:  # RECONSTRUCT_FRAMES frames each, whatever the chunks
        buf: list[pd.DataFrame] = []
        for chunk in chained():
            buf.append(chunk)
            df = pd.concat(buf, ignore_index=True) if len(buf) > 1 else chunk
            f = df["frame"].to_numpy(np.int64)
            starts = np.flatnonzero(np.r_[True, f[1:] != f[:-1]]) if len(f) else np.zeros(0, np.int64)
            k = 0
            while len(starts) - k >= RECONSTRUCT_FRAMES:
                hi = int(starts[k + RECONSTRUCT_FRAMES]) if len(starts) - k > RECONSTRUCT_FRAMES else len(df)
                yield df.iloc[int(starts[k]):hi]
                k += RECONSTRUCT_FRAMES
            buf = [df.iloc[int(starts[k]):]] if k < len(starts) else []
        if buf and len(buf[0]):
            yield buf[0]

    tasks = ((rig, chunk, opts) for chunk in blocks())
    for result in shared_map(_reconstruct_chunk, tasks, executor, here=here, in_flight=in_flight,
                             stats=stats, what="blocks"):
        yield collect(result)


_END = object()


def shared_map(fn, tasks: Iterable[tuple], executor: concurrent.futures.Executor | None, *,
               here: bool = False, in_flight: int = 4, stats: dict[str, float] | None = None,
               what: str = "tasks") -> Iterator:
    """``fn(*task)`` of each task, in order: on the executor, or in this process when it is busy.

    Parameters
    ----------
    fn : callable
        A picklable function (module level).
    tasks : iterable of tuple
        Its arguments, one tuple a call.
    executor : concurrent.futures.Executor or None
        None: every call here, one after the other.
    here : bool
        This process is a worker too: a task goes to the executor only when
        one of its processes is up (its ``ready``, when it has one) and the
        executor holds fewer than two tasks a process (one running, one
        queued, so no process waits for the next), and it is not the last
        task (this process would only wait for it); otherwise it runs here.
        Without it, every task goes to the executor.
    in_flight : int
        Tasks submitted (or done here) ahead of the one given out (memory).
    stats : dict of str to float, optional
        Counts added to it: ``what``, ``what + " here"``, ``"waits"`` (results
        that were waited for) and ``"wait s"`` (the seconds waited).
    what : str
        The tasks' name in ``stats``.

    Yields
    ------
    object
        Each call's result, in the order of ``tasks``.
    """
    stats = stats if stats is not None else {}
    for k in (what, f"{what} here", "waits", "wait s"):
        stats.setdefault(k, 0)
    if executor is None:
        for task in tasks:
            stats[what] += 1
            stats[f"{what} here"] += 1
            yield fn(*task)
        return
    processes = max(1, int(getattr(executor, "processes", getattr(executor, "_max_workers", 1))))
    limit = max(int(in_flight), 1)
    pending: deque[concurrent.futures.Future] = deque()
    sent: deque[concurrent.futures.Future] = deque()  # the executor's tasks not yet known done

    def head():
        f = pending.popleft()
        if not f.done():
            t = time.perf_counter()
            concurrent.futures.wait([f])
            stats["waits"] += 1
            stats["wait s"] += time.perf_counter() - t
        return f.result()

    it = iter(tasks)
    nxt = next(it, _END)
    while nxt is not _END:
        task, nxt = nxt, next(it, _END)  # one ahead: the last task is done here (else this waits for it)
        stats[what] += 1
        while sent and sent[0].done():
            sent.popleft()
        busy = sum(1 for f in sent if not f.done())
        up = int(getattr(executor, "ready", processes))
        if not here or (nxt is not _END and up > 0 and busy < 2 * up):
            f = executor.submit(fn, *task)
            sent.append(f)
        else:
            f = concurrent.futures.Future()
            f.set_result(fn(*task))
            stats[f"{what} here"] += 1
        pending.append(f)
        while pending and (pending[0].done() or len(pending) >= limit):
            yield head()
    while pending:
        yield head()


def fill_margin(config: TrackerConfig) -> int:
    """Frames either side of a chunk its gap filling reads: a gap and its fits' context lie within."""
    return config.max_gap + 1 + config.fill_context * (config.max_missed + 1) + 1


class ChunkTracker:
    """Link, fill and label a take's points fed in chunks of whole frames: :func:`track_points`' table.

    Parameters
    ----------
    rate_hz : float
        Frame rate, Hz.
    config : TrackerConfig
    marker_sets : sequence of MarkerSet
        Label with these (the measured positions are held between the passes).
    spool_dir : path-like, optional
        Folder of the spool file (default the system's temporary folder);
        the file is removed by :meth:`close`.
    spool_frames : int
        Frames (at least) of a spool row group: the second pass's block
        (default :data:`SPOOL_FRAMES`; the result does not depend on it).

    Examples
    --------
    >>> tracker = ChunkTracker(100.0)
    >>> for chunk in chunks:  # doctest: +SKIP
    ...     tracker.add(chunk)
    >>> for block in tracker.results():  # doctest: +SKIP
    ...     write(block)
    """

    def __init__(self, rate_hz: float, config: TrackerConfig | None = None,
                 marker_sets: Sequence = (), spool_dir: str | os.PathLike | None = None,
                 spool_frames: int = SPOOL_FRAMES) -> None:
        self.config = config if config is not None else TrackerConfig()
        self.spool_frames = check_chunk_frames(spool_frames, "spool_frames")
        self._buffer: list = []  # arrow tables of the row group being gathered
        self._buffered_frames = 0
        self.rate_hz = rate_hz
        self.marker_sets = list(marker_sets)
        self.linker = TrackLinker(rate_hz, self.config)
        fd, name = tempfile.mkstemp(prefix=".mocap-spool-", suffix=".parquet", dir=spool_dir)
        os.close(fd)
        self.spool = Path(name)
        self._writer = None
        self._first = np.zeros(0, np.int64)  # first frame of each raw track
        self._schema = None
        self._n_known = 0  # raw tracks started before the current chunk
        self._track_labels = None  # (label, marker set) of each final track, once labelled
        self.cpu = {"link": 0.0, "fill gaps": 0.0, "label": 0.0}
        """CPU seconds of the tracker's kernels: linking, :func:`fill_gaps`, :func:`label_tracks`."""
        self.cpu_elsewhere = 0.0
        """Of those, the seconds spent in other processes (gap filling on an executor)."""
        self.n_points = 0

    # ------------------------------------------------------------------ pass 1
    def add(self, points: pd.DataFrame) -> None:
        """Link a chunk of points (whole frames, after the previous chunk's) and spool it.

        Parameters
        ----------
        points : DataFrame
            3D points table (``frame``, ``x``, ``y``, ``z`` m, other columns).

        Raises
        ------
        triangulate.TrackingError
            Frames before the previous chunk's, a missing column.
        """
        from triangulate.tracks import _check_points

        if not len(points):
            return
        _check_points(points)
        out = points.sort_values("frame", kind="stable").reset_index(drop=True)
        frames = out["frame"].to_numpy(np.int64)
        views = out["n_cams"].to_numpy(np.int64) if "n_cams" in out.columns else None
        t0 = time.process_time()
        raw = self.linker.link(frames, np.column_stack([out[c].to_numpy(np.float64) for c in _XYZ]), views)
        self.cpu["link"] += time.process_time() - t0
        n = self.linker.state.n
        if n > len(self._first):
            grown = np.zeros(max(n, 2 * len(self._first)), np.int64)
            grown[:len(self._first)] = self._first
            self._first = grown
        new = raw >= self._n_known
        ids, at = np.unique(raw[new], return_index=True)
        self._first[ids] = frames[new][at]
        self._n_known = n
        out["track"] = raw
        table = _to_arrow(out)
        if self._schema is None:
            self._schema = table.schema
        self._buffer.append(table.cast(self._schema) if table.schema != self._schema else table)
        self._buffered_frames += int(frames[-1]) - int(frames[0]) + 1
        self.n_points += len(out)
        if self._buffered_frames >= self.spool_frames:
            self._flush()

    def _close_spool(self) -> None:
        """The first pass is over: write what is gathered and close the spool file."""
        self._flush()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _flush(self) -> None:
        """Write the gathered tables as one spool row group."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._buffer:
            return
        if self._writer is None:
            self._writer = pq.ParquetWriter(self.spool, self._schema)
        t = pa.concat_tables(self._buffer) if len(self._buffer) > 1 else self._buffer[0]
        self._writer.write_table(t, row_group_size=max(len(t), 1))
        self._buffer, self._buffered_frames = [], 0

    # ------------------------------------------------------------------ pass 2
    def _labels(self, renum: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Label and marker set of each final track (by number), from the spooled positions.

        The trajectories :func:`triangulate.label_tracks` builds from the
        points table, one column a kept track, the frames from the first to
        the last kept point, are filled here straight from the spool a row
        group at a time, one block a row group (never the whole take's), and
        :func:`triangulate.marker_sets.label_position_blocks` labels them
        block by block: ``label_tracks``' labels, in memory flat with the take.
        """
        import pyarrow.parquet as pq

        from triangulate.marker_sets import label_position_blocks

        if not self.marker_sets:
            return None
        self._close_spool()
        kept = renum >= 0
        n_tracks = int(kept.sum())
        label = np.full(n_tracks + 1, "", dtype=object)
        mset = np.full(n_tracks + 1, "", dtype=object)
        if n_tracks == 0:
            return label, mset
        lo = int(self._first[:len(renum)][kept].min())
        hi = int(self.linker.last_seen[kept].max())
        pf = pq.ParquetFile(self.spool)

        def blocks() -> Iterator[np.ndarray]:
            """The trajectories a spool row group at a time: (frames, tracks, 3), frames lo..hi in order."""
            start = lo
            for g in range(pf.num_row_groups):
                b = pf.read_row_group(g, columns=["frame", "track", *_XYZ])
                f = b.column("frame").to_numpy()
                end = min(int(f.max()), hi) if len(f) else start - 1
                if end < start:
                    continue
                trk = renum[b.column("track").to_numpy()]
                sel = (trk >= 0) & (f >= start) & (f <= end)
                pos = np.full((end - start + 1, n_tracks, 3), np.nan)
                for k, c in enumerate(_XYZ):
                    pos[f[sel] - start, trk[sel], k] = b.column(c).to_numpy()[sel]
                del b
                yield pos
                start = end + 1

        t0 = time.process_time()
        lab, sets = label_position_blocks(blocks, n_tracks, self.marker_sets)
        self.cpu["label"] += time.process_time() - t0
        label[:n_tracks] = lab
        mset[:n_tracks] = sets
        return label, mset

    def results(self, executor: concurrent.futures.Executor | None = None, *, here: bool = True,
                in_flight: int = 4, stats: dict[str, float] | None = None) -> Iterator[pd.DataFrame]:
        """The tracked points, chunk by chunk in frame order: :func:`triangulate.track_points`' rows.

        Parameters
        ----------
        executor : concurrent.futures.Executor, optional
            Where the blocks' gap filling runs (:func:`shared_map`: with
            ``here``, this process fills a block too when the executor is
            busy); default here. The same rows either way.
        here, in_flight, stats
            As :func:`shared_map` (``stats`` counts ``"windows"``).

        Yields
        ------
        DataFrame
            The chunk's points with ``track`` (int64, -1: too short),
            ``filled`` (bool) and filled rows of the gaps (as
            :func:`triangulate.gaps.fill_gaps`), then ``label`` and
            ``marker_set`` with marker sets; sorted by frame then track. Put
            together, the one-pass table row for row.
        """
        import pyarrow.parquet as pq

        self._close_spool()
        if not self.n_points:
            return
        renum = self.linker.renumbering()
        counts = self.linker.counts[renum >= 0]
        kept_first = self._first[:len(renum)][renum >= 0]
        origin = int(kept_first.min()) if len(kept_first) else None
        if self._track_labels is None:
            self._track_labels = self._labels(renum)
        labels = self._track_labels
        margin = fill_margin(self.config)
        pf = pq.ParquetFile(self.spool)
        blocks: deque[pd.DataFrame] = deque()  # the core block, what is after it and before it

        def window(core: pd.DataFrame, before: list[pd.DataFrame], after: list[pd.DataFrame],
                   hi: int | None) -> tuple:
            lo = int(core["frame"].iloc[0])
            parts = [b[b["frame"].to_numpy(np.int64) >= lo - margin] for b in before] + [core] + \
                [b[b["frame"].to_numpy(np.int64) < (hi if hi is not None else lo) + margin] for b in after]
            win = pd.concat(parts, ignore_index=True) if len(parts) > 1 else core
            return win, lo, hi, self.config, origin, counts

        def windows() -> Iterator[tuple]:
            done: list[pd.DataFrame] = []  # blocks already given out, kept as context (last margin frames)
            for g in range(pf.num_row_groups):
                b = pf.read_row_group(g).to_pandas()
                b["track"] = renum[b["track"].to_numpy(np.int64)]
                blocks.append(b)
                # give out every block whose look-ahead is loaded
                while len(blocks) >= 2:
                    core = blocks[0]
                    hi = int(blocks[1]["frame"].iloc[0])
                    if int(blocks[-1]["frame"].iloc[-1]) < hi + margin and g < pf.num_row_groups - 1:
                        break
                    yield window(core, done, list(blocks)[1:], hi)
                    done.append(blocks.popleft())
                    done = _trim(done, int(core["frame"].iloc[-1]) - margin)
            while blocks:
                core = blocks.popleft()
                hi = int(blocks[0]["frame"].iloc[0]) if blocks else None
                yield window(core, done, list(blocks), hi)
                done = _trim(done + [core], int(core["frame"].iloc[-1]) - margin)

        me = os.getpid()
        for out, seconds, pid in shared_map(_fill_window, windows(), executor, here=here, in_flight=in_flight,
                                            stats=stats, what="windows"):
            self.cpu["fill gaps"] += seconds
            if pid != me:
                self.cpu_elsewhere += seconds
            if labels is not None:
                trk = out["track"].to_numpy(np.int64)
                row = np.where(trk >= 0, trk, len(labels[0]) - 1)
                out["label"] = labels[0][row].astype(str)
                out["marker_set"] = labels[1][row].astype(str)
            yield out

    def layout(self, order: Sequence[str] = ()) -> "TrajectoryLayout | None":
        """The columns and frames of the take's trajectories (:func:`triangulate.trajectories`' layout).

        Known after the first pass (every chunk added): for the C3D and TRC
        written chunk by chunk from :meth:`results`' blocks.

        Parameters
        ----------
        order : sequence of str
            Labels to put first (a marker set's), as :func:`triangulate.trajectories`.

        Returns
        -------
        TrajectoryLayout or None
            None when no track is kept.
        """
        renum = self.linker.renumbering()
        kept = renum >= 0
        n_tracks = int(kept.sum())
        if n_tracks == 0:
            return None
        first = np.empty(n_tracks, np.int64)
        last = np.empty(n_tracks, np.int64)
        first[renum[kept]] = self._first[:len(renum)][kept]
        last[renum[kept]] = self.linker.last_seen[kept]
        if self._track_labels is None:
            self._track_labels = self._labels(renum)
        labels = (np.full(n_tracks, "", dtype=object) if self._track_labels is None
                  else self._track_labels[0][:n_tracks])
        is_lab = labels != ""
        lab_names, lab_col = np.unique(labels[is_lab].astype(str), return_inverse=True)
        lab_first = np.full(len(lab_names), np.iinfo(np.int64).max, np.int64)
        np.minimum.at(lab_first, lab_col, first[is_lab])
        wanted = {str(x): i for i, x in enumerate(order)}
        key = np.array([wanted.get(x, len(wanted)) for x in lab_names], dtype=np.int64)
        rank = np.empty(len(lab_names), dtype=np.int64)
        rank[np.lexsort((lab_first, key))] = np.arange(len(lab_names))  # ties: by name
        column = np.empty(n_tracks, np.int64)
        column[is_lab] = rank[lab_col]
        unlabelled = np.flatnonzero(~is_lab)
        column[unlabelled] = len(lab_names) + np.arange(len(unlabelled))
        names = tuple(str(x) for x in lab_names[np.argsort(rank)]) + tuple(f"track{t}" for t in unlabelled)
        lo, hi = int(first.min()), int(last.max())
        return TrajectoryLayout(names, column, lo, hi - lo + 1)

    def close(self) -> None:
        """Remove the spool file."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self.spool.unlink(missing_ok=True)

    def __enter__(self) -> "ChunkTracker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class TrajectoryLayout:
    """Where a take's tracked points go in its trajectories (the C3D / TRC columns and rows).

    Attributes
    ----------
    labels : tuple of str
        The columns' names: labels by first frame (a marker set's order
        first), then ``track<N>`` for the unlabelled tracks.
    column : (n_tracks,) int64
        Column of each final track.
    first_frame : int
        The first tracked frame (row 0).
    n_frames : int
        Rows: the first to the last tracked frame.
    """

    labels: tuple[str, ...]
    column: np.ndarray
    first_frame: int
    n_frames: int

    def arrange(self, block: pd.DataFrame, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """The rows ``start`` .. ``stop - 1`` (frames ``first_frame + start`` ..) from a block of points.

        Parameters
        ----------
        block : DataFrame
            Tracked points (``frame``, ``track``, ``x``, ``y``, ``z`` m,
            ``filled``) of those frames (and maybe others, left out).
        start, stop : int
            Rows.

        Returns
        -------
        positions : (stop - start, n_labels, 3) float64
            Metres, NaN where missing.
        filled : (stop - start, n_labels) bool

        Raises
        ------
        triangulate.TrackingError
            Two points of one column on one frame (two tracks of one label at once).
        """
        from triangulate.tracks import TrackingError

        f = block["frame"].to_numpy(np.int64) - self.first_frame
        trk = block["track"].to_numpy(np.int64)
        sel = (trk >= 0) & (f >= start) & (f < stop)
        row, col = f[sel] - start, self.column[trk[sel]]
        n, m = stop - start, len(self.labels)
        flat = row * m + col
        if len(np.unique(flat)) != len(flat):
            raise TrackingError("two points of one trajectory fall on the same frame")
        pos = np.full((n, m, 3), np.nan)
        pos[row, col] = block[list(_XYZ)].to_numpy(np.float64)[sel]
        filled = np.zeros((n, m), bool)
        if "filled" in block.columns:
            filled[row, col] = block["filled"].to_numpy(bool)[sel]
        return pos, filled


def _fill_window(win: pd.DataFrame, lo: int, hi: int | None, config: TrackerConfig, origin: int | None,
                 counts: np.ndarray) -> tuple[pd.DataFrame, float, int]:
    """A block's rows (frames ``lo`` .. ``hi - 1``) of its window's gap filling, its CPU s and process."""
    from triangulate.gaps import fill_gaps

    t0 = time.process_time()
    if (win["track"].to_numpy() >= 0).any() and origin is not None:
        filled = fill_gaps(win, config, origin=origin, measured_counts=counts)
    else:
        filled = win.assign(filled=False).sort_values(["frame", "track"], kind="stable")
    f = filled["frame"].to_numpy(np.int64)
    out = filled[(f >= lo) & ((f < hi) if hi is not None else True)].reset_index(drop=True)
    return out, time.process_time() - t0, os.getpid()


def _to_arrow(table: pd.DataFrame):
    """``table`` as a pyarrow Table, read back by ``to_pandas`` as the same frame.

    Numeric and bool columns go straight from their arrays (no pandas
    metadata to build, a tenth of the time); others through pandas.
    """
    import pyarrow as pa

    if all(t.kind in "biuf" for t in table.dtypes):
        return pa.table({str(c): table[c].to_numpy() for c in table.columns})
    return pa.Table.from_pandas(table, preserve_index=False)


def _trim(blocks: list[pd.DataFrame], lo: int) -> list[pd.DataFrame]:
    """The blocks (in frame order) holding frames from ``lo`` on."""
    return [b for b in blocks if int(b["frame"].iloc[-1]) >= lo]
