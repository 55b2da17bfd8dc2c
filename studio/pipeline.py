"""The stages of a run: detect, calibrate, reconstruct, track, evaluate.

Each stage is a function of typed inputs (a take, a :class:`calib.Rig`,
tables, the one :class:`studio.config.RunConfig`) returning typed results, so
it runs on its own from saved outputs. The demo (:mod:`studio.demo`) and the
commands (:mod:`studio.runs`: ``mocap run``, ``calibrate``, ``triangulate``)
are compositions of these; none re-implements a stage.

A take is anything with ``path``, ``cameras``, ``frames``, ``fps``,
``manifest``, ``image(camera, frame)`` and ``iter_frames()``
(``datasets.takes.Take``, ``datasets.simulate.SimulatedTake``); with the
simulator's truth it also has ``has_truth``, ``rig``, ``truth2d``, ``truth3d``.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pandas as pd

from calib import Camera, Rig
from mocap.progress import Progress
from studio.config import RunConfig
from studio.inputs import CalibrationPlan
from studio.reprojection import reprojection_by_camera, reprojection_summary  # re-exported
from studio.tables import measured  # re-exported
from triangulate import Reconstruction

__all__ = ["CalibrationRun", "Evaluation", "EvaluationViews", "Stage3D", "TakeRun", "Timer",
           "calibrate_stage", "detect_stage", "evaluate_stage", "measured", "reconstruct_stage",
           "reprojection_by_camera", "reprojection_summary", "rig_errors", "taped_sphere_stage",
           "track_stage", "with_overrides"]

log = logging.getLogger(__name__)

_CHUNK_FRAMES = 25  # frames reconstructed per call (the progress bar moves between calls)


# ---------------------------------------------------------------------- detect
def detect_stage(take, config: RunConfig, estimators: Sequence[str] | None = None, *,
                 workers: int | None = 1, opener: Callable[[], Any] | None = None,
                 progress: bool | None = None) -> dict[str, pd.DataFrame]:
    """Detect every image of a take with each estimator (the same blobs for all).

    Parameters
    ----------
    take : Take
    config : RunConfig
        ``[detect]`` (the threshold, the regions; the estimator when
        ``estimators`` is not given).
    estimators : sequence of str, optional
        Default ``[config.detect.estimator]``.
    workers : int or None
        Processes (None: one per core); more than one needs ``opener`` or a
        take on disk.
    opener : callable, optional
        Picklable, returns the take in a worker (default: reopen ``take.path``).
    progress : bool or None
        A progress bar (None: on a terminal; log lines otherwise).

    Returns
    -------
    dict of str to DataFrame
        Each estimator's detections (``detect.DETECTION_COLUMNS``), sorted by
        frame, ``blob_id`` unique in the take and the same for a blob in every table
        (:func:`studio.detect_stream.iter_detect_stage`'s chunks put together).

    Raises
    ------
    studio.inputs.RunInputError
        No blob in the take.
    """
    from studio.detect_stream import iter_detect_stage

    parts: dict[str, list[pd.DataFrame]] = {}
    for chunk in iter_detect_stage(take, config, estimators, workers=workers, opener=opener,
                                   progress=progress):
        for e, t in chunk.items():
            parts.setdefault(e, []).append(t)
    return {e: pd.concat(t, ignore_index=True) if len(t) > 1 else t[0] for e, t in parts.items()}


# ---------------------------------------------------------------------- calibrate
@dataclass
class CalibrationRun:
    """The calibration stage's outputs.

    Attributes
    ----------
    rig : Rig
        The calibrated cameras (in the floor's frame when the take has an L-frame).
    report : calib.calibrate.CalibrationReport
    detections : DataFrame
        The calibration take's detections.
    errors : DataFrame or None
        :func:`rig_errors` against the take's true rig (simulated takes).
    """

    rig: Rig
    report: Any
    detections: pd.DataFrame
    errors: pd.DataFrame | None = None


def calibrate_stage(take, detections: pd.DataFrame, cameras: Sequence[Camera], config: RunConfig,
                    plan: CalibrationPlan, *, require_floor: bool = True,
                    say: Callable[[str], None] = lambda s: None) -> CalibrationRun:
    """Calibrate from a calibration take's detections: the wand, then the floor from the L-frame.

    Parameters
    ----------
    take : Take
        The calibration take (its true rig, when simulated, is compared with).
    detections : DataFrame
        Its detections.
    cameras : sequence of Camera
        Intrinsic guesses (extrinsics ignored): :func:`studio.inputs.initial_cameras`.
    config : RunConfig
        ``[calibration]`` and ``[bundle]``.
    plan : CalibrationPlan
        The wand and the L-frame (:func:`studio.inputs.calibration_plan`).
    require_floor : bool
        Without an L-frame, stop (True) or keep the first camera's frame.
    say : callable
        Called with a line as each step starts (the bundle adjustment's included).

    Raises
    ------
    calib.calibrate.CalibrationError, calib.floor.FloorError
        The calibration cannot be made (the message says what failed).
    """
    from calib.calibrate import calibrate_take

    rig, report = calibrate_take(detections, plan.offsets_m, list(cameras), wand_frames=plan.wand_frames,
                                 lframe=plan.lframe, lframe_frames=plan.lframe_frames,
                                 options=config.calibration_options(), require_floor=require_floor,
                                 progress=say)
    truth = getattr(take, "rig", None) if getattr(take, "has_truth", False) else None
    errors = rig_errors(rig, truth) if truth is not None and all(c in truth for c in rig.names) else None
    return CalibrationRun(rig=rig, report=report, detections=detections, errors=errors)


def rig_errors(estimated: Rig, truth: Rig) -> pd.DataFrame:
    """Per-camera differences between a calibrated rig and the true one (same world frame).

    Returns
    -------
    pandas.DataFrame
        Indexed by camera: ``centre_mm`` (distance of the camera centres),
        ``rotation_deg`` (angle of ``R_est R_true^T``), ``focal_pct`` (of fx),
        ``pp_px`` (principal point distance), ``k1`` and ``k1_true``.
    """
    rows = []
    for cam in estimated:
        t = truth[cam.name]
        dR = cam.R @ t.R.T
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
        rows.append({"camera": cam.name,
                     "centre_mm": 1e3 * float(np.linalg.norm(cam.center - t.center)),
                     "rotation_deg": float(ang),
                     "focal_pct": 100.0 * float(cam.K[0, 0] / t.K[0, 0] - 1.0),
                     "pp_px": float(np.hypot(*(cam.K[:2, 2] - t.K[:2, 2]))),
                     "k1": float(cam.dist[0]), "k1_true": float(t.dist[0])})
    return pd.DataFrame(rows).set_index("camera")


# ---------------------------------------------------------------------- reconstruct
@dataclass(frozen=True, eq=False)
class Stage3D:
    """The reconstruction stage's outputs.

    Attributes
    ----------
    reconstruction : Reconstruction
        Points and observations of :func:`triangulate.reconstruct`.
    points : DataFrame
        The points as finally located: ``reconstruction.points``, or with
        ``taped`` the taped-sphere fit's (columns ``sphere_fit``, ``fit_rms_dn`` added).
    sphere_fits : int
        Points located by the taped-sphere fit.
    """

    reconstruction: Reconstruction
    points: pd.DataFrame
    sphere_fits: int = 0

    @property
    def observations(self) -> pd.DataFrame:
        """The views each point used (:data:`triangulate.OBSERVATION_COLUMNS`)."""
        return self.reconstruction.observations


def reconstruct_stage(rig: Rig, detections: pd.DataFrame, config: RunConfig, *,
                      images: Callable[[str, int], np.ndarray] | None = None, taped: bool = False,
                      progress: bool | None = False) -> Stage3D:
    """Unlabelled reconstruction of every frame, then (``taped``) the taped-sphere fit.

    Parameters
    ----------
    rig : Rig
    detections : DataFrame
        The take's detections (any row order; ``blob_id`` unique).
    config : RunConfig
        ``[triangulate]`` (the marker radius from ``[wand]``).
    images : callable, optional
        ``images(camera, frame)``: the images, needed by ``taped``.
    taped : bool
        Locate the points with an occluded blob among their views by fitting
        the sphere with its hidden cap (:func:`triangulate.fit_taped_spheres`).
    progress : bool or None
        A progress bar over the frames.

    Raises
    ------
    triangulate.TriangulationInputError
        Detections that do not fit the rig; ``taped`` without images.
    """
    from triangulate import TriangulationInputError
    from triangulate.stream import frame_chunks, reconstruct_chunks

    opts = config.reconstruct_options()
    n_frames = int(detections["frame"].nunique()) if len(detections) else 0
    bar = Progress("reconstruct", n_frames, progress)
    parts, done = [], 0
    # The noise measured once on the take's first frames, every chunk judged in it: the points do
    # not depend on the chunk size (the streaming run's are the same).
    for part in reconstruct_chunks(rig, frame_chunks(detections, _CHUNK_FRAMES), opts):
        parts.append(part)
        done += len(part.frames)
        bar.update(done)
    bar.close()
    if not parts:
        from triangulate import reconstruct

        parts = [reconstruct(rig, detections, opts)]
    rec = parts[0] if len(parts) == 1 else Reconstruction(
        pd.concat([p.points for p in parts], ignore_index=True),
        pd.concat([p.observations for p in parts], ignore_index=True),
        np.concatenate([p.frames for p in parts]), sum(p.unused_blobs for p in parts), parts[0].noise)
    if not taped:
        return Stage3D(rec, rec.points)
    if images is None:
        raise TriangulationInputError("the taped-sphere fit needs the take's images, not a detections table")
    return taped_sphere_stage(rig, images, detections, rec, config)


def taped_sphere_stage(rig: Rig, images: Callable[[str, int], np.ndarray], detections: pd.DataFrame,
                       reconstruction: Reconstruction, config: RunConfig) -> Stage3D:
    """Locate the points with an occluded blob by fitting the taped sphere to all their views.

    :func:`triangulate.fit_taped_spheres` with the marker radius of ``[wand]``
    and the blobs found again as ``[detect]`` found them.
    """
    from triangulate import fit_taped_spheres

    kw = config.detect.options().kwargs()
    pts = fit_taped_spheres(rig, images, detections, reconstruction, config.wand.marker_diameter_m / 2,
                            threshold=kw["threshold"], connectivity=kw["connectivity"],
                            min_area=kw["min_area"], max_area=kw["max_area"], max_blobs=kw["max_blobs"])
    return Stage3D(reconstruction, pts, int(pts["sphere_fit"].sum()))


# ---------------------------------------------------------------------- track
def track_stage(points: pd.DataFrame, config: RunConfig, marker_sets: Sequence[Any] = ()) -> pd.DataFrame:
    """Link the points into tracks, fill short gaps, label marker sets (``[tracking]``).

    Returns
    -------
    DataFrame
        The points with ``track``, ``filled`` (and, with marker sets,
        ``label``, ``marker_set``): :func:`triangulate.track_points`.
    """
    from triangulate import track_points

    if not len(points):
        return points.assign(track=np.zeros(0, np.int64), filled=np.zeros(0, bool))
    return track_points(points, config.run.fps, config.tracking, marker_sets)


# ---------------------------------------------------------------------- evaluate
@dataclass(frozen=True, eq=False)
class Evaluation:
    """A take's results against the simulator's truth.

    Attributes
    ----------
    summary : eval.points3d.PointErrors
        Found, ghosts, 3D error of the measured points.
    matched : DataFrame
        :func:`eval.points3d.match_points` of the measured points.
    detection_truth : DataFrame or None
        Per estimator: :func:`eval.matching.summarise_errors` against the 2D truth.
    """

    summary: Any
    matched: pd.DataFrame
    detection_truth: pd.DataFrame | None = None


def evaluate_stage(take, detections: dict[str, pd.DataFrame], points: pd.DataFrame,
                   estimator: str) -> Evaluation | None:
    """Measure a take's points and detections against its truth; None without truth.

    Parameters
    ----------
    detections : dict of str to DataFrame
        Each estimator's detections (2D errors of each).
    points : DataFrame
        The tracked points (filled ones are left out).
    estimator : str
        The estimator whose detections the points come from.
    """
    if not getattr(take, "has_truth", False):
        return None
    from eval.matching import match_detections, summarise_errors
    from eval.points3d import cameras_seeing, match_points, summarise_points

    pts = measured(points)
    matched_2d = match_detections(detections[estimator], take.truth2d)
    matched = match_points(pts, take.truth3d)
    summary = summarise_points(matched, cameras_seeing(matched_2d), len(pts))
    rows = {est: summarise_errors(matched_2d if est == estimator else match_detections(det, take.truth2d),
                                  take.truth2d) for est, det in detections.items()}
    truth2d = pd.DataFrame.from_dict(rows, orient="index")
    truth2d.index.name = "estimator"
    return Evaluation(summary=summary, matched=matched, detection_truth=truth2d)


def with_overrides(config: RunConfig, **sections: dict[str, Any]) -> RunConfig:
    """The config with some keys replaced (``triangulate={"tol_px": 1.5}``), validated.

    Raises
    ------
    studio.config.ConfigError
        A key not in its section or a value out of range (named).
    """
    doc = config.to_dict()
    for name, values in sections.items():
        doc[name].update({k: v for k, v in values.items() if v is not None})
    return RunConfig.from_dict(doc, "the command line and the run config")


# ---------------------------------------------------------------------- a run's record
class Timer:
    """Wall-clock seconds per named stage (``with timer.stage("detect"): ...``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block under ``name`` (added to earlier blocks of that name)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


class EvaluationViews:
    """The truth comparison's parts of a run with an ``evaluation`` (:class:`Evaluation` or None)."""

    evaluation: Any

    @property
    def summary(self) -> Any:
        """The 3D points against the truth (``eval.points3d.PointErrors``), or None."""
        return self.evaluation.summary if self.evaluation is not None else None

    @property
    def matched(self) -> pd.DataFrame | None:
        """:func:`eval.points3d.match_points` of the measured points, or None."""
        return self.evaluation.matched if self.evaluation is not None else None

    @property
    def detection_truth(self) -> pd.DataFrame | None:
        """Each estimator's 2D errors against the truth, or None."""
        return self.evaluation.detection_truth if self.evaluation is not None else None


@dataclass
class TakeRun(EvaluationViews):
    """Everything a run on one take made, for its report, its recording and the command line.

    Attributes
    ----------
    out : Path
        The output folder (or the main output file's folder).
    take : Take
        The take run on.
    rig : Rig
        The calibration used, restricted to the take's cameras (take order).
    calibration_source : str
        The calibration file, or the calibration take calibrated from.
    calibration : CalibrationRun or None
        The calibration run, when the rig was calibrated here.
    estimator : str
        The run's estimator (its detections are the ones reconstructed).
    detections : dict of str to DataFrame
        Detections of each estimator run (the run's first).
    stage3d : Stage3D
        The reconstruction (points, observations, sphere fits).
    points : DataFrame
        Tracked 3D points (:func:`triangulate.track_points` columns).
    evaluation : Evaluation or None
        Against the truth (simulated takes).
    calibration_errors : DataFrame or None
        :func:`rig_errors` of the rig against the take's true rig.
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
    stage3d: Stage3D
    points: pd.DataFrame
    evaluation: Evaluation | None = None
    calibration_errors: pd.DataFrame | None = None
    fps: float = 0.0
    timer: Timer = field(default_factory=Timer)
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def measured(self) -> pd.DataFrame:
        """The points measured (not filled in a gap), row positions reset."""
        return measured(self.points)

    @property
    def observations(self) -> pd.DataFrame:
        """The views the points used (:data:`triangulate.OBSERVATION_COLUMNS`)."""
        return self.stage3d.observations

    @property
    def figures(self) -> Any:
        """The report's numbers (:class:`studio.run_figures.TakeFigures`) of the tables (made once)."""
        got = self.__dict__.get("_figures")
        if got is None:
            from studio.run_figures import figures_of_tables

            got = figures_of_tables(self.rig, list(self.take.cameras), list(self.take.frames),
                                    self.detections, self.estimator, self.points, self.observations)
            self.__dict__["_figures"] = got
        return got
