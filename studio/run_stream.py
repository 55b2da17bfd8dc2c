"""``mocap run`` on a take in bounded memory: detect, triangulate, report and record in blocks of frames.

:func:`stream_take` is the body of :func:`studio.runs.run_take` streamed:

1. the take is detected a chunk of frames at a time
   (:func:`studio.detect_stream.iter_detect_stage`), each chunk written into
   the run's ``detections.parquet`` (:class:`mocap.files.TableWriter`) and
   counted (:class:`studio.run_figures.DetectionFigures`);
2. that file is triangulated as ``mocap triangulate DETECTIONS.parquet``
   streams it (:func:`studio.streaming.stream_points`: ``points.parquet``,
   ``observations.parquet`` and ``take.c3d`` written block by block);
3. the written points and observations are read back in blocks of whole
   frames (:class:`FrameReader`) twice: the first pass gathers the report's
   numbers (:class:`studio.run_figures.PointFigures`,
   :class:`~studio.run_figures.ReprojectionFigures`) and logs the recording
   block by block (detections with their chosen hypotheses, points and track
   strips, the per-frame reprojection RMS); the second finds the exact
   percentiles (the median point RMS, each camera's 95th percentile).

A simulated take's comparison with the truth is made as before, from whole
tables (the points read back; every compared estimator's detections kept):
simulated takes are short. The files and the report's numbers are those of
the whole-table run (tested).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pandas as pd

from calib import Rig
from mocap.files import TableWriter, read_table
from studio import inputs
from studio.config import RunConfig
from studio.outputs import Outputs
from studio.pipeline import EvaluationViews
from studio.run_figures import DetectionFigures, PointFigures, ReprojectionFigures, TakeFigures

__all__ = ["BLOCK_FRAMES", "FrameReader", "StreamedTakeRun", "stream_take"]

log = logging.getLogger(__name__)

BLOCK_FRAMES = 250
"""Frames of a block of the read-back passes (report, recording)."""


class FrameReader:
    """A Parquet table in frame order, read a row group at a time: :meth:`until` a frame.

    Parameters
    ----------
    path : path-like
    columns : sequence of str, optional
        The columns to read (default all).
    """

    def __init__(self, path: str | Path, columns: Sequence[str] | None = None) -> None:
        import pyarrow.parquet as pq

        self._pf = pq.ParquetFile(path)
        self._columns = list(columns) if columns is not None else None
        self._group = 0
        self._buf: pd.DataFrame | None = None
        self.empty = self._pf.schema_arrow.empty_table().to_pandas()
        if self._columns is not None:
            self.empty = self.empty[self._columns]

    def _read(self) -> bool:
        if self._group >= self._pf.num_row_groups:
            return False
        t = self._pf.read_row_group(self._group, columns=self._columns).to_pandas()
        self._group += 1
        self._buf = t if self._buf is None or not len(self._buf) else pd.concat([self._buf, t],
                                                                                  ignore_index=True)
        return True

    def until(self, frame: int | None) -> pd.DataFrame:
        """The rows not given yet of frames up to ``frame`` (None: all the rest), row positions from 0."""
        while True:
            buf = self._buf
            if buf is not None and len(buf) and frame is not None and int(buf["frame"].iat[-1]) > frame:
                break
            if not self._read():
                break
        buf = self._buf if self._buf is not None else self.empty
        if frame is None:
            self._buf = None
            return buf.reset_index(drop=True)
        cut = int(np.searchsorted(buf["frame"].to_numpy(np.int64), frame, side="right"))
        out, self._buf = buf.iloc[:cut].reset_index(drop=True), buf.iloc[cut:].reset_index(drop=True)
        return out


@dataclass
class StreamedTakeRun(EvaluationViews):
    """What a streamed :func:`studio.runs.run_take` made: the report's numbers, the files.

    The tables are not held: :attr:`points`, :attr:`observations` and
    :attr:`detections` read the files written (for tests and small takes).
    Attributes as :class:`studio.pipeline.TakeRun`, and ``figures``
    (:class:`studio.run_figures.TakeFigures`), ``stream``
    (:class:`studio.streaming.StreamRun`: the triangulation's counts).
    """

    out: Path
    take: Any
    rig: Rig
    calibration_source: str
    calibration: Any
    estimator: str
    figures: TakeFigures | None = None
    stream: Any = None
    evaluation: Any = None
    calibration_errors: pd.DataFrame | None = None
    fps: float = 0.0
    timer: Any = None
    files: dict[str, Path] = field(default_factory=dict)
    compared: dict[str, pd.DataFrame] = field(default_factory=dict)

    @property
    def points(self) -> pd.DataFrame:
        """``points.parquet`` read back."""
        return read_table(self.files["points"])

    @property
    def measured(self) -> pd.DataFrame:
        """The points measured (not filled), row positions reset."""
        from studio.tables import measured

        return measured(self.points)

    @property
    def observations(self) -> pd.DataFrame:
        """``observations.parquet`` read back."""
        return read_table(self.files["observations"])

    @property
    def detections(self) -> dict[str, pd.DataFrame]:
        """``detections.parquet`` read back (the run's estimator) and the compared estimators' tables."""
        return {self.estimator: read_table(self.files["detections"]),
                **{k: v for k, v in self.compared.items() if k != self.estimator}}


class _Renamed:
    """The :class:`Outputs` as :func:`studio.streaming.stream_points` names them (its ``c3d``: ``take``)."""

    def __init__(self, o: Outputs) -> None:
        self._o = o

    def path(self, name: str) -> Path:
        return self._o.path("take" if name == "c3d" else name)

    @property
    def files(self) -> dict[str, Path]:
        return self._o.files


def _detect(o: Outputs, take, config: RunConfig, detections, chunk_frames: int, workers, progress,
            figures: DetectionFigures) -> dict[str, list[pd.DataFrame]]:
    """Detections written into ``detections.parquet`` and counted; the compared ones kept (truth only)."""
    from studio.detect_stream import iter_detect_stage

    est = config.detect.estimator
    if detections is not None:
        ests = [est]
        source: Iterator[dict[str, pd.DataFrame]] = ({est: c} for c in detections)
    else:
        ests = list(dict.fromkeys([est, *config.detect.compare] if take.has_truth else [est]))
        source = iter_detect_stage(take, config, ests, workers=workers, progress=progress)
    judge = "two_hypothesis" if "two_hypothesis" in ests else est
    kept: dict[str, list[pd.DataFrame]] = {e: [] for e in ests} if take.has_truth else {}
    with TableWriter(o.path("detections")) as w:
        for chunk in source:
            w.write(chunk[est])
            figures.add(chunk[est], chunk[judge])
            for e in kept:
                kept[e].append(chunk[e])
    figures.judge = judge
    return kept


def given_detections(path, take, chunk_frames: int) -> Iterator[pd.DataFrame]:
    """A saved detections table of the take in chunks of frames; its first chunk checked now.

    A table not in frame order is read whole (a warning says so) and cut into chunks.
    """
    from triangulate.stream import frame_chunks

    cams = list(take.cameras)
    chunks = inputs.iter_detections(path, cams, chunk_frames)
    try:
        first = next(chunks)
    except inputs.UnsortedTableError as e:
        log.warning("%s; reading it whole", e)
        det = inputs.read_detections(path, cams, list(take.frames))
        return iter(list(frame_chunks(det, chunk_frames)))
    except StopIteration:
        return iter([])

    def all_chunks():
        yield first
        yield from chunks

    return all_chunks()


def stream_take(o: Outputs, take, rig: Rig, config: RunConfig, sets: Sequence, *, timer, chunk_frames: int,
                detections: Iterator[pd.DataFrame] | None = None, workers: int | None = 1,
                progress: bool | None = None, step: Callable[[str | None], None] = lambda s: None,
                calibration_source: str = "", calibration: Any = None,
                detections_source: str | None = None) -> StreamedTakeRun:
    """The stages of ``mocap run`` on a take, streamed into the outputs ``o`` (see the module's text).

    Parameters
    ----------
    o : Outputs
        The run's files (``detections``, ``points``, ``observations``, ``take``,
        ``report``, ``recording``).
    take : Take
    rig : Rig
        The calibration, restricted to the take's cameras.
    config : RunConfig
    sets : sequence of MarkerSet
    timer : studio.pipeline.Timer
    chunk_frames : int
        Frames a chunk of the triangulation.
    detections : iterator of DataFrame, optional
        A saved table's chunks (:func:`given_detections`): not detected again.
    step : callable
        Called with each stage's line (None: a stage skipped, no truth).
    calibration_source : str
        The calibration file or take (for the report).
    calibration : studio.pipeline.CalibrationRun, optional
        The calibration made by this run.
    detections_source : str, optional
        The saved table's name (for the stage's line).

    Returns
    -------
    StreamedTakeRun
    """
    from studio.pipeline import evaluate_stage, rig_errors
    from studio.streaming import stream_points

    est = config.detect.estimator
    run = StreamedTakeRun(out=Path(o.destinations["report"]).parent, take=take, rig=rig,
                          calibration_source=calibration_source, calibration=calibration, estimator=est,
                          fps=config.run.fps, timer=timer)
    dfig = DetectionFigures(list(take.cameras))
    if detections is not None:
        step(f"detections read from {detections_source or 'a saved table'}")
        kept = _detect(o, take, config, detections, chunk_frames, workers, progress, dfig)
    else:
        ests = list(dict.fromkeys([est, *config.detect.compare] if take.has_truth else [est]))
        step(f"detecting {len(take)} frames x {len(take.cameras)} cameras ({', '.join(ests)})")
        with timer.stage("detect"):
            kept = _detect(o, take, config, None, chunk_frames, workers, progress, dfig)
    step(f"reconstructing and tracking ({len(take)} frames, {len(rig)} cameras)")
    det_path = o.path("detections")
    with timer.stage("reconstruct + track"):
        def stream(c3d: bool):
            return stream_points(rig, inputs.iter_detections(det_path, rig.names, chunk_frames), config,
                                 _Renamed(o), marker_sets=sets, workers=workers, n_frames=len(take),
                                 write_observations=True, c3d=c3d, progress=progress)
        try:
            run.stream = stream(True)
        except inputs.RunInputError as e:
            if not str(e).startswith("no tracked points"):
                raise
            log.warning("no tracked points: take.c3d not written")
            run.stream = stream(False)
    if take.has_truth:
        step("against the simulator's truth")
        with timer.stage("against the truth"):
            run.compared = {e: pd.concat(t, ignore_index=True) if len(t) > 1 else t[0]
                            for e, t in kept.items() if t}
            run.evaluation = evaluate_stage(take, run.compared, read_table(o.path("points")), est)
            if take.rig is not None and all(c in take.rig for c in rig.names):
                run.calibration_errors = rig_errors(rig, take.rig)
    else:
        step(None)
    step(f"writing {run.out}")
    _report_and_recording(o, run, config, dfig)
    return run


def _report_and_recording(o: Outputs, run: StreamedTakeRun, config: RunConfig,
                          dfig: DetectionFigures) -> None:
    """The read-back passes: the report's numbers, the recording block by block; the report."""
    from studio.report import report_markdown

    take, rig = run.take, run.rig
    frames = np.asarray(list(take.frames), np.int64)
    pfig, rfig = PointFigures(), ReprojectionFigures(rig)
    rec = _StreamRecording(o, run, config, dfig, frames) if config.recording.enabled else None
    try:
        with run.timer.stage("write"):
            _pass(o, frames, rec, pfig, rfig, first=True)
            _pass(o, frames, None, pfig, rfig, first=False)
            tracks = pfig.track_statistics()
            run.figures = TakeFigures(
                n_frames=len(frames), cameras=list(take.cameras), blobs=dfig.rows, judge=dfig.judge,
                detections=dfig.table(len(frames)), measured=pfig.measured,
                per_frame=pfig.per_frame(len(frames)), n_cams=pfig.n_cams_series(),
                n_cams_mean=float(np.float64(pfig.n_cams_sum) / pfig.measured) if pfig.measured
                else float("nan"),
                median_rms_px=pfig.rms.median(), reprojection=rfig.table(), tracks=tracks,
                point_rms_px=float(np.sqrt(pfig.rms_sq / pfig.measured)) if pfig.measured else float("nan"))
        text = report_markdown(run)
        o.text("report", text)
        if rec is not None:
            with run.timer.stage("write: recording"):
                rec.close(text)
                rec = None
    finally:
        if rec is not None:
            rec.discard()
    run.files = dict(o.files)


def _pass(o: Outputs, frames: np.ndarray, rec, pfig: PointFigures, rfig: ReprojectionFigures, *,
          first: bool) -> None:
    """One pass over the written points and observations (and, recording, the detections)."""
    points = FrameReader(o.path("points"))
    obs = FrameReader(o.path("observations"))
    det = FrameReader(o.path("detections")) if rec is not None else None
    lo = int(frames[0]) if len(frames) else 0
    hi = int(frames[-1]) if len(frames) else -1
    cut = lo - 1
    while True:
        last = cut >= hi
        nxt = None if last else cut + BLOCK_FRAMES
        p, v = points.until(nxt), obs.until(nxt)
        if first:
            m = pfig.add(p)
        else:
            m = ~p["filled"].to_numpy(bool) if "filled" in p else np.ones(len(p), bool)
            pfig.rms.keep(p["rms_px"].to_numpy(np.float64)[m])
        meas = p[m].reset_index(drop=True)
        r, cam, f = rfig.residuals(meas, v)
        if first:
            rfig.add(r, cam)
        else:
            rfig.keep(r, cam)
        if rec is not None:
            block = frames[(frames > cut) & (frames <= nxt)] if nxt is not None else frames[frames > cut]
            rec.block(block, det.until(nxt), p, meas, v, r, cam, f)
        if last:
            break
        cut = nxt


class _StreamRecording:
    """``recording.rrd`` logged block by block (the same entities and rows as :func:`write_recording`)."""

    def __init__(self, o: Outputs, run: StreamedTakeRun, config: RunConfig, dfig: DetectionFigures,
                 frames: np.ndarray) -> None:
        from studio import rrd
        from studio.recording import DEFAULT_METRIC_GROUPS, RecordingWriter

        groups = list(DEFAULT_METRIC_GROUPS)
        g = rrd.entity_name("reprojection_rms_px/x").split("/")[0]
        if g not in groups:
            groups.append(g)
        self.rig, self.est = run.rig, run.estimator
        self.w = RecordingWriter(o.path("recording"), run.rig, fps=run.fps,
                                 name=f"mocap run {Path(run.take.path).name}", options=config.recording,
                                 metric_groups=groups, marker_radius_m=config.wand.marker_diameter_m / 2,
                                 frames=list(frames))
        try:
            if config.recording.images and self.w.options.images:
                self.w.log_images(run.take.iter_frames())
            self.w.expect_occlusions(self.est, sorted(dfig.occlusion_cameras))
        except BaseException:
            self.w.close(keep=False)
            raise
        self._before: tuple[np.ndarray, pd.DataFrame] | None = None
        self._tracks = bool(run.stream is not None and run.stream.tracks > 0)
        self._history = self.w.options.track_history_frames

    def block(self, block_frames: np.ndarray, det: pd.DataFrame, points: pd.DataFrame, meas: pd.DataFrame,
              obs: pd.DataFrame, r: np.ndarray, cam: np.ndarray, f: np.ndarray) -> None:
        """Log a block of frames: detections, points and tracks, the reprojection RMS a frame."""
        from studio.recording import chosen_hypotheses

        w = self.w
        if len(det) or len(block_frames):
            w.log_detections(chosen_hypotheses(det, obs), self.est, frames=block_frames)
        if self._before is None and self._tracks:
            self._before = (np.zeros(0, np.int64), points.iloc[:0])
        w.log_points(points, frames=block_frames, before=self._before)
        h = self._history - 1
        if h > 0 and self._before is not None:
            prev_f, prev_p = self._before
            keep_f = np.concatenate([prev_f, block_frames])[-h:]
            both = pd.concat([prev_p, points], ignore_index=True) if len(prev_p) else points
            self._before = (keep_f, both[both["frame"].isin(keep_f)].reset_index(drop=True))
        # the per-frame reprojection RMS (studio.reprojection.reprojection_by_camera) of the block
        pf = np.unique(meas["frame"].to_numpy(np.int64)) if len(meas) else np.zeros(0, np.int64)
        metrics = pd.DataFrame({"frame": pf})
        r2 = np.sum(r**2, axis=1) / 2
        for ci, name in enumerate(self.rig.names):
            sel = cam == ci
            ms = pd.Series(r2[sel]).groupby(f[sel]).mean()
            metrics[f"reprojection_rms_px/{name}"] = np.sqrt(ms.reindex(pf).to_numpy())
        w.log_metrics(metrics)
        w.flush()  # the block's rows to the file: the stream holds no more than a block

    def close(self, report: str) -> None:
        """Log the report, move the file into place (in the output set's temporary folder)."""
        self.w.log_report(report)
        self.w.close()

    def discard(self) -> None:
        """Drop the unfinished file."""
        self.w.close(keep=False)
