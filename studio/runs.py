"""The commands' runs: the pipeline's stages composed for one take, outputs all or nothing.

- :func:`run_detect` (``mocap detect``): the detections table of a take;
- :func:`run_calibrate` (``mocap calibrate``): a calibration from a wand take;
- :func:`run_triangulate` (``mocap triangulate``): 3D points, tracks, C3D / TRC;
- :func:`run_take` (``mocap run``): every stage, the report and the recording.

Each one reads and checks every input and the run config first
(:mod:`studio.inputs`), names every file it will write before any work
(:class:`studio.outputs.Outputs`: a folder that cannot be written fails
here), runs the stages (:mod:`studio.pipeline`), and moves its files into
place together at the end: a refusal, an error or Ctrl-C leaves the previous
files as they were.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import pandas as pd

from studio import inputs
from studio.config import RunConfig, check_for_rig
from studio.outputs import Outputs, calibration_files
from studio.pipeline import (
    CalibrationRun,
    TakeRun,
    Timer,
    calibrate_stage,
    detect_stage,
    evaluate_stage,
    reconstruct_stage,
    reprojection_by_camera,
    rig_errors,
    track_stage,
)
from studio.run_stream import StreamedTakeRun, given_detections, stream_take
from studio.streaming import CHUNK_FRAMES, StreamRun

__all__ = ["MARKER_SETS", "calibrate_from_take", "marker_set", "read_marker_set_files", "run_calibrate",
           "RUN_CHUNK_FRAMES", "run_detect", "run_take", "run_triangulate"]

log = logging.getLogger(__name__)

MARKER_SETS = ("bar", "wand")
"""Marker sets known by name: the study's bar (4 markers, 0, 1/3, 2/3, 1 m) and the 3-marker wand."""

Say = Callable[[str], None]


def _quiet(text: str) -> None:
    pass


def marker_set(name: str):
    """The :class:`triangulate.MarkerSet` of a name in :data:`MARKER_SETS`.

    Raises
    ------
    studio.inputs.RunInputError
        For another name.
    """
    from mocap.markers import BAR_LABELS, BAR_OFFSETS_M, THREE_WAND_LABELS, THREE_WAND_OFFSETS_M
    from triangulate import MarkerSet

    if name == "bar":
        return MarkerSet.from_offsets("bar", BAR_LABELS, BAR_OFFSETS_M)
    if name == "wand":
        return MarkerSet.from_offsets("wand", THREE_WAND_LABELS, THREE_WAND_OFFSETS_M)
    raise inputs.RunInputError(f"unknown marker set {name!r}; choose from {MARKER_SETS}")


def read_marker_set_files(paths: Sequence[str | os.PathLike]) -> list:
    """The :class:`triangulate.MarkerSet` of each marker-set file, read before any work.

    Raises
    ------
    FileNotFoundError, triangulate.MarkerSetFileError
        A file that is missing or not a usable marker set.
    studio.inputs.RunInputError
        A set without distances (its segments' distances must be learned first).
    """
    import numpy as np

    from triangulate import read_marker_set

    sets = [read_marker_set(p) for p in paths]
    for path, ms in zip(paths, sets):
        if not np.isfinite(ms.distances_m[~np.eye(len(ms.labels), dtype=bool)]).any():
            raise inputs.RunInputError(f"marker-set file {path} gives no distance: learn them from a "
                                       "labelled take first (triangulate.learn_marker_set)")
    return sets


# ---------------------------------------------------------------------- detect
def run_detect(take_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig, *,
               workers: int | None = None, progress: bool | None = None) -> tuple[Any, Any, Path]:
    """Detect every image of a take and write the detections table, a chunk of frames at a time.

    The table is written by row groups as the chunks finish
    (:func:`studio.detect_stream.stream_detections`: the bytes of the table
    written whole); memory holds a chunk, never the take's blobs.

    Returns
    -------
    counts : studio.detect_stream.DetectionCounts
        The per-camera summary (``counts.table(len(take))``; ``counts.blobs`` rows).
    take : Take
    path : Path
        The table written.
    """
    from studio.detect_stream import stream_detections

    take = inputs.open_input(take_path)
    with Outputs({"detections": out}) as o:
        done = stream_detections(take, config, o.path("detections"), workers=workers, progress=progress)
    return done.counts, take, Path(out)


# ---------------------------------------------------------------------- calibrate
def calibrate_from_take(path: str | os.PathLike, config: RunConfig, *,
                        detections: str | os.PathLike | None = None, cameras: Sequence | None = None,
                        plan: inputs.CalibrationPlan | None = None, require_floor: bool = True,
                        workers: int | None = 1, progress: bool | None = None, say: Say = _quiet
                        ) -> CalibrationRun:
    """Calibrate from a calibration take (wand, then L-frame): open, detect (or read), calibrate.

    Parameters
    ----------
    path : path-like
        The calibration take.
    config : RunConfig
    detections : path-like, optional
        Its detections table; default: detect now.
    cameras : sequence of Camera, optional
        Intrinsic guesses; default from the take's ``rig.toml``
        (:func:`studio.inputs.initial_cameras`).
    plan : CalibrationPlan, optional
        Default: from the take's manifest and ``[wand]``.

    Raises
    ------
    FileNotFoundError, studio.inputs.RunInputError
        A missing or empty take, no focal-length guess, unusable detections.
    calib.calibrate.CalibrationError, calib.floor.FloorError
        The calibration failed (saying what failed).
    """
    take = inputs.open_input(path, "calibration take")
    cameras = list(cameras) if cameras is not None else inputs.initial_cameras(take)
    plan = plan if plan is not None else inputs.calibration_plan(take, config)
    if detections is not None:
        det = inputs.read_detections(detections, list(take.cameras), list(take.frames),
                                     "calibration detections")
    else:
        say(f"detecting {len(take)} frames x {len(take.cameras)} cameras of {take.path}")
        det = detect_stage(take, config, workers=workers, progress=progress)[config.detect.estimator]
    say("calibrating: the wand (gtsam bundle adjustment), then the floor")
    return calibrate_stage(take, det, cameras, config, plan, require_floor=require_floor,
                           say=lambda s: say(f"calibrate: {s}"))


def run_calibrate(take_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig, *,
                  detections: str | os.PathLike | None = None, cameras: Sequence | None = None,
                  plan_overrides: dict | None = None, require_floor: bool = True,
                  workers: int | None = None, progress: bool | None = None,
                  say: Say = _quiet) -> tuple[CalibrationRun, dict[str, Path]]:
    """Calibrate from a wand take and write the calibration, its report and its figure.

    Parameters
    ----------
    out : path-like
        The calibration file (``.toml``); the report is named after it
        (:func:`studio.outputs.calibration_files`).
    plan_overrides : dict, optional
        Keyword arguments of :func:`studio.inputs.calibration_plan` (wand
        offsets, frames, L-frame) given on the command line.

    Returns
    -------
    CalibrationRun
    dict of str to Path
        The files written.
    """
    take = inputs.open_input(take_path, "calibration take")
    plan = inputs.calibration_plan(take, config, **(plan_overrides or {}))
    with Outputs(calibration_files(out)) as o:
        cal = calibrate_from_take(take_path, config, detections=detections, cameras=cameras, plan=plan,
                                  require_floor=require_floor, workers=workers, progress=progress, say=say)
        o.calibration(cal.rig, cal.report, wand_offsets_m=plan.offsets_m, tolerances=config.certificate)
    return cal, o.files


# ---------------------------------------------------------------------- triangulate
def run_triangulate(source: str | os.PathLike, out: str | os.PathLike, config: RunConfig, *,
                    calibration: str | os.PathLike | None = None, c3d: str | os.PathLike | None = None,
                    trc: str | os.PathLike | None = None, trc_axes: str = "z-up",
                    detections_out: str | os.PathLike | None = None,
                    observations_out: str | os.PathLike | None = None,
                    marker_sets: Sequence[str] = (), marker_set_files: Sequence[str | os.PathLike] = (),
                    taped: bool = False, workers: int | None = None, chunk_frames: int | None = None,
                    progress: bool | None = None) -> TakeRun | StreamRun:
    """Detect (or read), reconstruct, track and write one take's points.

    Parameters
    ----------
    source : path-like
        A take folder, image folder or video set (detected here), or a
        detections table (``.parquet``, as ``mocap detect`` writes).
    out : path-like
        The tracked 3D points table (Parquet, :data:`triangulate.POINT_COLUMNS`
        with ``track``, ``filled`` and, with marker sets, ``label``, ``marker_set``).
    config : RunConfig
        Every setting (the command line's options already applied to it).
    calibration : path-like, optional
        Rig file; default the take's own ``rig.toml``.
    c3d, trc, detections_out, observations_out : path-like, optional
        Further files to write.
    trc_axes : str
        ``"z-up"`` (the suite's world) or ``"y-up"`` (OpenSim's).
    marker_sets : sequence of str
        Names from :data:`MARKER_SETS` to label.
    marker_set_files : sequence of path-like
        Marker-set files (TOML, :func:`triangulate.read_marker_set`) to label
        too; the C3D and TRC then carry their markers' names.
    taped : bool
        Locate half-taped markers by the taped-sphere fit (needs the images).
    chunk_frames : int, optional
        With a detections table: stream it, this many frames at a time, in
        bounded memory (:func:`studio.streaming.stream_points`; the same
        files as the whole-table run), and return a :class:`StreamRun`
        (counts, not tables).

    Raises
    ------
    FileNotFoundError, studio.inputs.RunInputError, studio.config.ConfigError
        Missing or unusable inputs, found before any work.
    """
    sets = [marker_set(n) for n in marker_sets] + read_marker_set_files(marker_set_files)
    source = Path(source)
    table_input = source.suffix.lower() == ".parquet"
    if taped and table_input:
        raise inputs.RunInputError("--taped needs the take's images, not a detections table")
    timer = Timer()
    take = None
    if table_input:
        if not source.is_file():
            raise FileNotFoundError(f"detections table not found: {source}")
        if calibration is None:
            raise inputs.RunInputError(f"{source} is a detections table: pass --calibration")
        rig = inputs.load_calibration(calibration)
        if chunk_frames is not None:
            names = {"points": out, "c3d": c3d, "trc": trc, "detections": detections_out,
                     "observations": observations_out}
            try:
                return _stream_triangulate(source, rig, config, calibration, chunk_frames, sets, workers,
                                           progress, names, trc_axes)
            except inputs.UnsortedTableError as e:  # nothing was written: read it whole instead
                log.warning("%s; reading it whole", e)
        det = inputs.read_detections(source, rig.names, None)
        present = set(map(str, pd.unique(det["camera"])))
        cams = [c for c in rig.names if c in present]
        rig = inputs.rig_for_take(rig, cams, f"calibration {calibration}", source)
        if not config.run.fps:
            raise inputs.RunInputError(f"the frame rate of {source} is unknown: pass --fps")
    else:
        take, config, rig = inputs.open_take_with_rig(source, config, calibration)
    check_for_rig(config, len(rig))
    names = {"points": out, "c3d": c3d, "trc": trc, "detections": detections_out,
             "observations": observations_out}
    with Outputs({k: v for k, v in names.items() if v is not None}) as o:
        if not table_input:
            with timer.stage("detect"):
                det = detect_stage(take, config, workers=workers, progress=progress)[config.detect.estimator]
        with timer.stage("reconstruct"):
            s3 = reconstruct_stage(rig, det, config, images=take.image if taped else None, taped=taped,
                                   progress=progress)
        with timer.stage("track"):
            tracked = track_stage(s3.points, config, sets)
        with timer.stage("write"):
            o.table("points", tracked)
            if detections_out is not None:
                o.table("detections", det)
            if observations_out is not None:
                o.table("observations", s3.observations)
            if c3d is not None or trc is not None:
                keep = tracked[tracked["track"] >= 0]
                if not len(keep):
                    raise inputs.RunInputError("no tracked points: nothing to write to C3D or TRC "
                                               "(nothing was written)")
                from triangulate.tracks import trajectories

                traj = trajectories(keep, order=[lab for s in sets for lab in s.labels])
                if c3d is not None:
                    o.c3d("c3d", traj, config.run.fps)
                if trc is not None:
                    o.trc("trc", traj, config.run.fps, axes=trc_axes)
    return TakeRun(out=Path(out).parent, take=take if take is not None else source, rig=rig,
                   calibration_source=str(calibration or "the take's rig.toml"), calibration=None,
                   estimator=config.detect.estimator, detections={config.detect.estimator: det},
                   stage3d=s3, points=tracked, fps=config.run.fps, timer=timer, files=o.files)


def _stream_triangulate(source: Path, rig, config: RunConfig, calibration, chunk_frames: int, sets,
                        workers: int | None, progress: bool | None, names: dict, trc_axes: str) -> StreamRun:
    """:func:`run_triangulate` of a detections table in chunks of frames (bounded memory)."""
    from studio.streaming import stream_points

    chunks = inputs.iter_detections(source, rig.names, chunk_frames)
    first = next(chunks)  # the checks of the first chunk (and the chunk size) before any file
    present = inputs.table_cameras(source)  # the whole table's: a camera may see nothing at first
    cams = [c for c in rig.names if c in present]
    rig = inputs.rig_for_take(rig, cams, f"calibration {calibration}", source)
    if not config.run.fps:
        raise inputs.RunInputError(f"the frame rate of {source} is unknown: pass --fps")
    check_for_rig(config, len(rig))

    def all_chunks():
        yield first
        yield from chunks

    with Outputs({k: v for k, v in names.items() if v is not None}) as o:
        run = stream_points(rig, all_chunks(), config, o, marker_sets=sets, workers=workers,
                            n_frames=inputs.table_frames(source),
                            write_detections=names["detections"] is not None,
                            write_observations=names["observations"] is not None,
                            c3d=names["c3d"] is not None, trc=names["trc"] is not None, trc_axes=trc_axes,
                            progress=progress)
    run.files = o.files
    return run


# ---------------------------------------------------------------------- run
RUN_CHUNK_FRAMES = CHUNK_FRAMES
"""Frames a chunk of ``mocap run``'s streamed triangulation (that of ``mocap triangulate``)."""

_RUN_FILES = ("detections.parquet", "points.parquet", "observations.parquet", "take.c3d", "report.md",
              "recording.rrd")


def run_take(take_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig | None = None, *,
             calibration: str | os.PathLike | None = None,
             calibration_take: str | os.PathLike | None = None,
             detections: str | os.PathLike | None = None,
             calibration_detections: str | os.PathLike | None = None, workers: int | None = 1,
             marker_sets: Sequence[str] = (), marker_set_files: Sequence[str | os.PathLike] = (),
             progress: bool | None = None, say: Say = _quiet,
             chunk_frames: int | None = RUN_CHUNK_FRAMES) -> TakeRun | StreamedTakeRun:
    """Run every stage on a take on disk and write the outputs into the folder ``out``.

    By default the take is streamed (:func:`studio.run_stream.stream_take`):
    detected, reconstructed, tracked, reported and recorded a chunk of frames
    at a time, in memory that does not grow with the take, giving the files
    and the report's numbers of the whole-table run (``chunk_frames=None``).

    Parameters
    ----------
    take_path : path-like
        Take folder, image folder or video (``datasets.takes.open_take``).
    out : path-like
        Output folder: ``detections.parquet``, ``points.parquet``,
        ``observations.parquet``, ``take.c3d``, ``report.md``, ``recording.rrd``
        and, when it calibrated, ``calibration.toml``, ``calibration_report.md``
        (+ figure) and ``calibration_detections.parquet``; moved in together at the end.
    calibration, calibration_take : path-like
        Exactly one: a calibration file, or a calibration take to calibrate from.
    config : RunConfig, optional
    detections, calibration_detections : path-like, optional
        Saved detections tables of the take and of the calibration take (their
        detection is skipped).
    workers : int or None
        Detection processes (None: one per core).
    marker_sets : sequence of str
        Names from :data:`MARKER_SETS` to label the tracks with.
    marker_set_files : sequence of path-like
        Marker-set files (TOML, :func:`triangulate.read_marker_set`) to label
        the tracks with; read and checked before any work.
    progress : bool or None
        Progress bars (None: on a terminal; log lines otherwise).
    say : callable
        Called with a line as each stage starts.
    chunk_frames : int or None
        Frames a chunk of the streamed triangulation (default
        :data:`RUN_CHUNK_FRAMES`); None: the whole-table run (every table in
        memory, :class:`TakeRun`).

    Returns
    -------
    StreamedTakeRun or TakeRun
        Streamed: the report's numbers and the files (the tables read back on
        demand); whole-table: the tables.

    Raises
    ------
    FileNotFoundError, studio.inputs.RunInputError, calib.RigFileError, studio.config.ConfigError
        Bad inputs, found before any work; nothing is written then.
    calib.calibrate.CalibrationError, calib.floor.FloorError
        The calibration failed; nothing is written.
    """
    if (calibration is None) == (calibration_take is None):
        raise inputs.RunInputError("give exactly one of a calibration file (--calibration) and a "
                                   "calibration take (--calibration-take)")
    config = config or RunConfig()
    timer = Timer()
    sets = [marker_set(n) for n in marker_sets] + read_marker_set_files(marker_set_files)
    take = inputs.open_input(take_path)
    config = inputs.take_config(take, config)
    out = Path(out)
    det_table = None
    if calibration is not None:
        rig = inputs.load_calibration(calibration, list(take.cameras), take.path)
        inputs.check_image_sizes(take, rig, f"calibration {calibration}")
        check_for_rig(config, len(rig))
    det_chunks = None
    if detections is not None:  # checked before the long calibration
        if chunk_frames is None:
            det_table = inputs.read_detections(detections, list(take.cameras), list(take.frames))
        else:
            det_chunks = given_detections(detections, take, chunk_frames)
    names = {n.split(".")[0]: out / n for n in _RUN_FILES}
    if calibration_take is not None:
        names.update(calibration_files(out / "calibration.toml"))
        names["calibration_detections"] = out / "calibration_detections.parquet"
    n_steps = 5 if calibration_take is not None else 4
    step = iter(range(1, n_steps + 1))
    with Outputs(names, remove=("take", "recording")) as o:
        cal_run = None
        if calibration_take is not None:
            say(f"{next(step)}/{n_steps} calibrating from {calibration_take}")
            with timer.stage("calibration"):
                cal_run = calibrate_from_take(calibration_take, config, detections=calibration_detections,
                                              workers=workers, progress=progress, say=say)
            what = f"the calibration of {calibration_take}"
            rig = inputs.rig_for_take(cal_run.rig, list(take.cameras), what, take.path)
            inputs.check_image_sizes(take, rig, what)
            check_for_rig(config, len(rig))
        source = str(calibration if calibration is not None else calibration_take)

        def stage(text: str | None) -> None:
            n = next(step)
            if text is not None:
                say(f"{n}/{n_steps} {text}")

        if chunk_frames is not None:
            if cal_run is not None:
                with timer.stage("write"):
                    o.calibration(cal_run.rig, cal_run.report, tolerances=config.certificate)
                    o.table("calibration_detections", cal_run.detections)
            run = stream_take(o, take, rig, config, sets, timer=timer, chunk_frames=chunk_frames,
                              detections=det_chunks, workers=workers, progress=progress, step=stage,
                              calibration_source=source, calibration=cal_run,
                              detections_source=None if detections is None else str(detections))
        else:
            run = _whole_take(o, take, rig, config, sets, det_table, detections, workers, progress, stage,
                              timer, source, cal_run)
    run.files = o.files
    return run


def _whole_take(o: Outputs, take, rig, config: RunConfig, sets, det_table, detections, workers, progress,
                stage: Callable[[str | None], None], timer: Timer, source: str, cal_run) -> TakeRun:
    """:func:`run_take`'s stages on whole tables (``chunk_frames=None``)."""
    est = config.detect.estimator
    if det_table is not None:
        stage(f"detections read from {detections}")
        dets = {est: det_table}
    else:
        ests = list(dict.fromkeys([est, *config.detect.compare] if take.has_truth else [est]))
        stage(f"detecting {len(take)} frames x {len(take.cameras)} cameras ({', '.join(ests)})")
        with timer.stage("detect"):
            dets = detect_stage(take, config, ests, workers=workers, progress=progress)
    stage(f"reconstructing and tracking ({len(take)} frames, {len(rig)} cameras)")
    with timer.stage("reconstruct + track"):
        s3 = reconstruct_stage(rig, dets[est], config, progress=progress)
        tracked = track_stage(s3.points, config, sets)
    run = TakeRun(out=Path(o.destinations["report"]).parent, take=take, rig=rig, calibration_source=source,
                  calibration=cal_run, estimator=est, detections=dets, stage3d=s3, points=tracked,
                  fps=config.run.fps, timer=timer)
    if take.has_truth:
        stage("against the simulator's truth")
        with timer.stage("against the truth"):
            run.evaluation = evaluate_stage(take, dets, tracked, est)
            if take.rig is not None and all(c in take.rig for c in rig.names):
                run.calibration_errors = rig_errors(rig, take.rig)
    else:
        stage(None)
    stage(f"writing {run.out}")
    _write_take(o, run, config)
    return run


def _write_take(o: Outputs, run: TakeRun, config: RunConfig) -> None:
    """The files of :func:`run_take` into ``o``."""
    from studio.recording import chosen_hypotheses, write_recording
    from studio.report import report_markdown

    with run.timer.stage("write"):
        if run.calibration is not None:
            o.calibration(run.calibration.rig, run.calibration.report, tolerances=config.certificate)
            o.table("calibration_detections", run.calibration.detections)
        det = run.detections[run.estimator]
        o.table("detections", det)
        o.table("points", run.points)
        o.table("observations", run.observations)
        tracked = run.points[run.points["track"] >= 0]
        if len(tracked):
            o.c3d("take", tracked, run.fps)
        else:
            log.warning("no tracked points: take.c3d not written")
    text = report_markdown(run)
    o.text("report", text)
    if config.recording.enabled:
        with run.timer.stage("write: recording"):
            images = run.take.iter_frames() if config.recording.images else None
            metrics = reprojection_by_camera(run.rig, run.measured, run.observations)
            o.by("recording", lambda path: write_recording(
                path, run.rig, fps=run.fps, images=images,
                detections={run.estimator: chosen_hypotheses(det, run.observations)}, points=run.points,
                metrics=metrics, name=f"mocap run {Path(run.take.path).name}", report=text,
                options=config.recording, marker_radius_m=config.wand.marker_diameter_m / 2,
                frames=list(run.take.frames)))
