"""``mocap run``: the demo's stages on a take on disk: detect, reconstruct, track, report, record.

The rig comes from a calibration file (:func:`load_calibration`) or from a
calibration take calibrated first (:func:`calibrate_from_take`, the demo's
:func:`studio.session.calibration_stage`). :func:`run_take` then detects every
image of the take with the run config's estimator (and, when the take carries
the simulator's truth, the config's compare estimators on the same blobs),
reconstructs and tracks the 3D points (:func:`studio.session.walk_stage`),
measures them against the truth where there is one, and writes into the
output folder ``detections.parquet``, ``points.parquet``, ``take.c3d``,
``recording.rrd``, ``report.md`` (:mod:`studio.run_take_report`) and, when it
calibrated, ``calibration.toml`` with ``calibration_report.md``.

Every input is checked before the first file is written, and each file is
written under a temporary name and renamed, so a bad input leaves no output.
Stages can start from saved outputs: ``detections`` (a table as this run or
``mocap detect`` writes) skips detection of the take,
``calibration_detections`` that of the calibration take.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from calib import Rig
from mocap.errors import MocapError
from mocap.files import write_atomic
from studio.config import RunConfig
from studio.session import CalibrationRun, Timer

__all__ = ["RunInputError", "TakeRun", "calibrate_from_take", "check_detections", "detect_stage",
           "load_calibration", "reprojection_summary", "run_take"]

log = logging.getLogger(__name__)


class RunInputError(MocapError):
    """An input of ``mocap run`` is unusable (the message names it and what is wrong)."""


@dataclass
class TakeRun:
    """Everything :func:`run_take` made, for the report and the command line.

    Attributes
    ----------
    out : Path
        The output folder.
    take : Take
        The take run on (``datasets.takes.Take``).
    rig : Rig
        The calibration used, restricted to the take's cameras (take order).
    calibration_source : str
        The calibration file, or the calibration take calibrated from.
    calibration : CalibrationRun or None
        The calibration run, when the rig was calibrated here.
    estimator : str
        The run's estimator (its detections are the ones reconstructed).
    detections : dict of str to DataFrame
        Detections of each estimator run (the run's first); one table named
        after the file when read from ``detections``.
    points : DataFrame
        Tracked 3D points (:func:`triangulate.tracks.track_points` columns).
    reprojection : DataFrame
        :func:`studio.session.reprojection_by_camera` of the measured points.
    summary : eval.points3d.PointErrors or None
        3D points against the truth (None without truth).
    matched : DataFrame or None
        :func:`eval.points3d.match_points` of the measured points.
    detection_truth : DataFrame or None
        Per estimator: :func:`eval.matching.summarise_errors` against the 2D truth.
    calibration_errors : DataFrame or None
        :func:`studio.session.rig_errors` of the rig against the take's true rig.
    fps : float
        Frame rate used, Hz.
    timer : Timer
    files : dict of str to Path
    """

    out: Path
    take: Any
    rig: Rig
    calibration_source: str
    calibration: CalibrationRun | None
    estimator: str
    detections: dict[str, pd.DataFrame]
    points: pd.DataFrame
    reprojection: pd.DataFrame
    summary: Any = None
    matched: pd.DataFrame | None = None
    detection_truth: pd.DataFrame | None = None
    calibration_errors: pd.DataFrame | None = None
    fps: float = 0.0
    timer: Timer = field(default_factory=Timer)
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def measured(self) -> pd.DataFrame:
        """The points measured (not filled in a gap), row positions reset."""
        pts = self.points
        if "filled" in pts:
            pts = pts[~pts["filled"].to_numpy(bool)]
        return pts.reset_index(drop=True)


# ---------------------------------------------------------------------- inputs
def _open(path: str | os.PathLike, what: str):
    from datasets.takes import open_take

    path = Path(path)
    if not os.path.lexists(path):
        raise FileNotFoundError(f"{what} not found: {path}")
    take = open_take(path)
    if len(take) == 0 or not take.cameras:
        raise RunInputError(f"{what} {path} is empty: no frames or no cameras")
    return take


def load_calibration(path: str | os.PathLike, cameras: list[str], take_path: str | os.PathLike = "the take"
                     ) -> Rig:
    """Read a calibration file and keep the take's cameras, in the take's order.

    Parameters
    ----------
    path : path-like
        Calibration TOML (``calib.Rig.save`` or aniposelib layout).
    cameras : list of str
        The take's camera names.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    calib.RigFileError
        If it does not load (the message names the file and the field).
    RunInputError
        If a camera of the take is not in it.
    """
    rig = Rig.load(path)
    return _for_cameras(rig, cameras, f"calibration {path}", take_path)


def _for_cameras(rig: Rig, cameras: list[str], what: str, take_path) -> Rig:
    missing = [c for c in cameras if c not in rig]
    if missing:
        raise RunInputError(f"{what} has no camera(s) {missing} of {take_path} "
                            f"(it has {rig.names})")
    return Rig(tuple(rig[c] for c in cameras), metadata=rig.metadata)


def _check_sizes(take, rig: Rig, what: str) -> None:
    """The take's images must have the calibrated cameras' sizes (a take folder says; else read one)."""
    sizes = take.manifest.get("image_size") or {}
    for cam in rig:
        size = sizes.get(cam.name)
        if size is None:
            h, w = take.image(cam.name, take.frames[0]).shape[:2]
            size = [w, h]
        if list(size) != [cam.width, cam.height]:
            raise RunInputError(f"camera {cam.name!r}: the images of {take.path} are {size[0]} x "
                                f"{size[1]} px but {what} has {cam.width} x {cam.height}")


def check_detections(det: pd.DataFrame, cameras: list[str], frames: list[int], what: str) -> pd.DataFrame:
    """Check a detections table against a take; return it sorted by frame (row positions reset).

    Parameters
    ----------
    det : DataFrame
        ``frame``, ``camera``, ``x``, ``y`` (px) at least.

    Raises
    ------
    RunInputError
        A missing column, a camera or frame not in the take, or no blob at all.
    """
    missing = [c for c in ("frame", "camera", "x", "y") if c not in det.columns]
    if missing:
        raise RunInputError(f"{what}: missing column(s) {missing}")
    if not len(det):
        raise RunInputError(f"{what}: no blobs detected in any of the {len(frames)} frames x "
                            f"{len(cameras)} cameras (an empty take: check the threshold and exposure)")
    unknown = sorted(set(det["camera"].astype(str)) - set(cameras))
    if unknown:
        raise RunInputError(f"{what}: camera(s) {unknown} are not in the take (cameras {cameras})")
    extra = np.setdiff1d(det["frame"].to_numpy(np.int64), np.asarray(frames, np.int64))
    if len(extra):
        raise RunInputError(f"{what}: frame(s) {extra[:5].tolist()} are not in the take")
    return det.sort_values("frame", kind="stable").reset_index(drop=True)


def _read_detections(path: str | os.PathLike, take, what: str) -> pd.DataFrame:
    from mocap.files import read_table

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        det = read_table(path)
    except (OSError, ValueError) as e:
        raise RunInputError(f"{what} {path} is not a readable Parquet table ({e})") from None
    return check_detections(det, list(take.cameras), list(take.frames), f"{what} {path}")


def _take_config(take, config: RunConfig) -> RunConfig:
    """The config with the frame rate resolved and a simulated take's marker size."""
    fps = config.run.fps or take.fps
    if not fps:
        raise RunInputError(f"the frame rate of {take.path} is unknown: set [run] fps in the run config")
    params = take.manifest.get("params") or {}
    wand = config.wand
    radius = params.get("marker_radius_m")
    if radius:  # a simulated take says how large its markers are
        wand = dataclasses.replace(wand, marker_diameter_m=2.0 * float(radius))
    elif params.get("marker_diameter_m"):
        wand = dataclasses.replace(wand, marker_diameter_m=float(params["marker_diameter_m"]))
    return dataclasses.replace(config, run=dataclasses.replace(config.run, fps=float(fps)), wand=wand)


# ---------------------------------------------------------------------- stages
def detect_stage(take, estimators: list[str], config: RunConfig, workers: int | None = 1,
                 progress: bool | None = None) -> dict[str, pd.DataFrame]:
    """Detect every image of a take with each estimator (same blobs), with a progress line.

    Returns
    -------
    dict of str to DataFrame
        Each estimator's detections (``detect.DETECTION_COLUMNS``), sorted by frame.
    """
    from datasets.takes import Progress, open_take
    from detect.batch import detect_take_estimators

    kw = config.detect.detect_kwargs()
    kw.pop("estimator")
    bar = Progress(f"detect {Path(take.path).name}", len(take), progress)
    try:
        out = detect_take_estimators(take, estimators, workers=workers,
                                     opener=functools.partial(open_take, take.path),
                                     progress=lambda k, n: bar.update(k), **kw)
    finally:
        bar.close()
    return {e: check_detections(d, list(take.cameras), list(take.frames), f"take {take.path}")
            for e, d in out.items()}


def calibrate_from_take(path: str | os.PathLike, config: RunConfig, *,
                        detections: str | os.PathLike | None = None, workers: int | None = 1,
                        progress: bool | None = None, say: Callable[[str], None] = lambda s: None
                        ) -> tuple[CalibrationRun, pd.DataFrame]:
    """Calibrate from a calibration take (wand, then L-frame), as the demo does.

    The focal-length guesses come from the take's ``rig.toml`` (principal
    point at the image centre, no distortion: :func:`studio.session.initial_cameras`);
    the wand and L-frame from its manifest, else the run config's ``[wand]``.

    Returns
    -------
    CalibrationRun
    DataFrame
        The calibration take's detections (to save and reuse).

    Raises
    ------
    FileNotFoundError, RunInputError
        A missing or empty take, a take without a rig file of guesses.
    calib.calibrate.CalibrationError, calib.floor.FloorError
        The calibration failed (ValueError subclasses naming why).
    """
    from studio.session import calibration_stage, initial_cameras

    take = _open(path, "calibration take")
    if take.rig is None:
        raise RunInputError(f"calibration take {take.path} has no rig.toml of focal-length guesses; "
                            "calibrate it with `mocap calibrate --focal-px` and pass --calibration")
    if detections is not None:
        det = _read_detections(detections, take, "calibration detections")
    else:
        est = config.detect.estimator
        det = detect_stage(take, [est], config, workers, progress)[est]
    cal = calibration_stage(take, det, initial_cameras(take.rig), config,
                            say=lambda s: say(f"calibrate: {s}"))
    return cal, det


def reprojection_summary(rig: Rig, points: pd.DataFrame, detections: pd.DataFrame) -> pd.DataFrame:
    """Reprojection RMS of each camera over the whole take (its used blobs against the 3D points).

    Parameters
    ----------
    points : DataFrame
        Measured points with ``blob_<camera>`` (row position in ``detections``,
        -1 unused) and ``alt_<camera>`` (the occlusion alternative chosen).
    detections : DataFrame
        ``x``, ``y`` (px), optional ``x_alt``, ``y_alt``.

    Returns
    -------
    DataFrame
        Indexed by camera: ``views`` (points it contributed to), ``rms_px``
        (per axis), ``p95_px`` (of the radial residual).
    """
    xyz = points[["x", "y", "z"]].to_numpy(np.float64)
    dxy = detections[["x", "y"]].to_numpy(np.float64)
    alt = detections[["x_alt", "y_alt"]].to_numpy(np.float64) if "x_alt" in detections else dxy
    rows = {}
    for cam in rig:
        col = f"blob_{cam.name}"
        rows_used = points[col].to_numpy(np.int64) if col in points else np.zeros(0, np.int64)
        use = rows_used >= 0
        if not use.any():
            rows[cam.name] = {"views": 0, "rms_px": np.nan, "p95_px": np.nan}
            continue
        a = col.replace("blob_", "alt_")
        chosen = points[a].to_numpy(bool)[use] if a in points else np.zeros(use.sum(), bool)
        seen = np.where(chosen[:, None], alt[rows_used[use]], dxy[rows_used[use]])
        r = cam.project(xyz[use]) - seen
        rows[cam.name] = {"views": int(use.sum()), "rms_px": float(np.sqrt(np.mean(r**2))),
                          "p95_px": float(np.percentile(np.hypot(r[:, 0], r[:, 1]), 95))}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "camera"
    return out


def _detection_truth(detections: dict[str, pd.DataFrame], truth2d: pd.DataFrame) -> pd.DataFrame:
    from eval.matching import match_detections, summarise_errors

    rows = {est: summarise_errors(match_detections(det, truth2d), truth2d)
            for est, det in detections.items()}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "estimator"
    return out


# ---------------------------------------------------------------------- the run
def run_take(take_path: str | os.PathLike, out: str | os.PathLike, *,
             calibration: str | os.PathLike | None = None,
             calibration_take: str | os.PathLike | None = None,
             config: RunConfig | None = None, detections: str | os.PathLike | None = None,
             calibration_detections: str | os.PathLike | None = None, workers: int | None = 1,
             progress: bool | None = None, say: Callable[[str], None] = lambda s: None) -> TakeRun:
    """Run every stage on a take on disk and write the outputs into ``out``.

    Parameters
    ----------
    take_path : path-like
        Take folder, image folder or video (``datasets.takes.open_take``).
    out : path-like
        Output folder (created; files in it are replaced one by one, atomically).
    calibration, calibration_take : path-like
        Exactly one: a calibration file, or a calibration take to calibrate from.
    config : RunConfig, optional
        Default :class:`studio.config.RunConfig`.
    detections, calibration_detections : path-like, optional
        Saved detections tables (Parquet) of the take and of the calibration
        take; their detection is then skipped.
    workers : int or None
        Detection processes (None: one per core).
    progress : bool or None
        Progress lines on stderr (None: only on a terminal).
    say : callable
        Called with a line as each stage starts.

    Returns
    -------
    TakeRun

    Raises
    ------
    FileNotFoundError
        A missing take, calibration file, calibration take or detections table.
    ValueError
        :class:`RunInputError` (both or neither calibration given, an empty
        take, cameras of the take absent from the calibration or of another
        image size, unknown frame rate, bad detections), ``calib.RigFileError`` (a calibration file that
        does not load), the calibration's and stages' own errors. Nothing is
        written then.
    """
    from studio.session import reprojection_by_camera, rig_errors, walk_stage

    if (calibration is None) == (calibration_take is None):
        raise RunInputError("give exactly one of a calibration file (--calibration) and a "
                            "calibration take (--calibration-take)")
    config = config or RunConfig()
    timer = Timer()
    take = _open(take_path, "take")
    config = _take_config(take, config)
    cal_run = cal_det = None
    n_steps = 5 if calibration_take is not None else 4
    step = iter(range(1, n_steps + 1))
    if calibration is not None:
        rig = load_calibration(calibration, list(take.cameras), take.path)
        _check_sizes(take, rig, f"calibration {calibration}")
        source = str(calibration)
        if detections is not None:
            det_table = _read_detections(detections, take, "detections")
    else:
        if detections is not None:  # check it before the long calibration
            det_table = _read_detections(detections, take, "detections")
        say(f"{next(step)}/{n_steps} calibrating from {calibration_take}")
        with timer.stage("calibration"):
            cal_run, cal_det = calibrate_from_take(calibration_take, config,
                                                   detections=calibration_detections,
                                                   workers=workers, progress=progress, say=say)
        what = f"the calibration of {calibration_take}"
        rig = _for_cameras(cal_run.rig, list(take.cameras), what, take.path)
        _check_sizes(take, rig, what)
        source = str(calibration_take)

    est = config.detect.estimator
    if detections is not None:
        say(f"{next(step)}/{n_steps} detections read from {detections}")
        dets = {est: det_table}
    else:
        ests = [est, *config.detect.compare] if take.has_truth else [est]
        ests = list(dict.fromkeys(ests))
        say(f"{next(step)}/{n_steps} detecting {len(take)} frames x {len(take.cameras)} cameras "
            f"({', '.join(ests)})")
        with timer.stage("detect"):
            dets = detect_stage(take, ests, config, workers, progress)

    say(f"{next(step)}/{n_steps} reconstructing and tracking ({len(take)} frames, {len(rig)} cameras)")
    with timer.stage("reconstruct + track"):
        walk = walk_stage(take, dets[est], rig, config)
    run = TakeRun(out=Path(out), take=take, rig=rig, calibration_source=source, calibration=cal_run,
                  estimator=est, detections=dets, points=walk.points, reprojection=pd.DataFrame(),
                  summary=walk.summary, matched=walk.matched, fps=config.run.fps, timer=timer)
    run.reprojection = reprojection_by_camera(rig, run.measured, dets[est])
    if take.has_truth:
        say(f"{next(step)}/{n_steps} against the simulator's truth")
        with timer.stage("against the truth"):
            if take.truth2d is not None:
                run.detection_truth = _detection_truth(dets, take.truth2d)
            if take.rig is not None and all(c in take.rig for c in rig.names):
                run.calibration_errors = rig_errors(rig, take.rig)
    else:
        next(step)
    say(f"{next(step)}/{n_steps} writing {out}")
    _write_outputs(run, config, cal_det)
    return run


# ---------------------------------------------------------------------- outputs
def _write_outputs(run: TakeRun, config: RunConfig, cal_det: pd.DataFrame | None) -> None:
    from mocap.files import write_table
    from studio.recording import write_recording
    from studio.run_take_report import report_markdown
    from triangulate.export import write_c3d

    out, files = run.out, run.files
    out.mkdir(parents=True, exist_ok=True)
    with run.timer.stage("write"):
        if run.calibration is not None:
            from calib.report import write_report

            files["calibration"] = run.calibration.rig.save(out / "calibration.toml")
            files["calibration_report"] = write_report(run.calibration.report, run.calibration.rig,
                                                       out / "calibration_report.md")
            files["calibration_detections"] = write_table(out / "calibration_detections.parquet", cal_det)
        files["detections"] = write_table(out / "detections.parquet", run.detections[run.estimator])
        files["points"] = write_table(out / "points.parquet", run.points)
        pts = run.points
        tracked = pts[pts["track"] >= 0] if "track" in pts else pts.iloc[:0]
        if len(tracked):
            files["c3d"] = write_c3d(out / "take.c3d", tracked, run.fps)
        else:  # an older run's file would not be this take's
            (out / "take.c3d").unlink(missing_ok=True)
            log.warning("no tracked points: take.c3d not written")
    text = report_markdown(run)
    files["report"] = write_atomic(out / "report.md", text.encode("utf-8"))
    if config.recording.enabled:
        with run.timer.stage("write: recording"):
            images = run.take.iter_frames() if config.recording.images else None
            files["recording"] = write_recording(
                out / "recording.rrd", run.rig, fps=run.fps, images=images,
                detections=run.detections, points=run.points, metrics=run.reprojection,
                name=f"mocap run {Path(run.take.path).name}", report=text, options=config.recording,
                marker_radius_m=config.wand.marker_diameter_m / 2, frames=list(run.take.frames))
