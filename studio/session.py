"""The end-to-end run: calibrate from a wand take, then detect, reconstruct, track and evaluate.

Each stage is a function of the previous stages' outputs (detections, a rig, a
points table), so it can run on its own from saved outputs; :func:`run_demo`
chains them on the built-in simulated studio and writes everything a user
keeps: ``calibration.toml`` (+ ``calibration_report.md``), ``points.parquet``,
``take.c3d``, ``recording.rrd`` and ``report.md`` with its figures.

Takes are rendered in memory (:class:`datasets.simulate.SimulatedTake`) and
detected in worker processes that render their own frames, so no image is
written to disk or sent between processes.
"""

from __future__ import annotations

import functools
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pandas as pd

from calib import Camera, Rig
from studio.config import RunConfig

__all__ = ["BarRun", "CalibrationRun", "DemoPlan", "DemoResult", "Timer", "WalkRun",
           "bar_stage", "calibration_stage", "initial_cameras", "reprojection_by_camera",
           "rig_errors", "run_demo", "walk_stage"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoPlan:
    """Sizes of the demo's simulated takes.

    Attributes
    ----------
    calibration_frames : int
        Wand frames of the calibration take (then 10 L-frame frames).
    bar_frames : int
        Frames of the bar take, per set (bare, then taped).
    walk_frames : int
        Frames of the walking take (real C3D motion at 120 Hz).
    workers : int or None
        Processes for rendering and detection (None: one per core).
    focal_guess_error : float
        Relative error of the focal-length guess the calibration starts from
        (a lens's nominal focal length is rarely exact).
    """

    calibration_frames: int = 600
    bar_frames: int = 30
    walk_frames: int = 60
    workers: int | None = None
    focal_guess_error: float = 0.02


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


# ---------------------------------------------------------------------- calibration
def initial_cameras(nominal: Rig, focal_error: float = 0.0) -> list[Camera]:
    """Intrinsic guesses as an operator has them: the lens's focal length, nothing else.

    Parameters
    ----------
    nominal : Rig
        Cameras whose image size and focal length stand for the lens data.
    focal_error : float
        Relative error applied to the focal length (the guess is
        ``fx * (1 + focal_error)``).

    Returns
    -------
    list of Camera
        Principal point at the image centre, no distortion, identity pose.
    """
    cams = []
    for cam in nominal:
        w, h = cam.size
        f = float(cam.K[0, 0]) * (1.0 + focal_error)
        K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
        cams.append(Camera(cam.name, cam.size, K=K))
    return cams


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


def reprojection_by_camera(rig: Rig, points: pd.DataFrame, detections: pd.DataFrame) -> pd.DataFrame:
    """Per-frame reprojection RMS of each camera: its used blobs against the 3D points.

    Parameters
    ----------
    rig : Rig
    points : pandas.DataFrame
        :func:`triangulate.reconstruct` output (``blob_<camera>``, ``alt_<camera>``).
    detections : pandas.DataFrame
        The detections the points were reconstructed from (row positions as
        in ``blob_<camera>``).

    Returns
    -------
    pandas.DataFrame
        ``frame`` and one column ``reprojection_rms_px/<camera>`` per camera
        (NaN where the camera contributed nothing to the frame).
    """
    frames = np.unique(points["frame"].to_numpy(np.int64)) if len(points) else np.zeros(0, np.int64)
    out = pd.DataFrame({"frame": frames})
    xyz = points[["x", "y", "z"]].to_numpy(np.float64)
    dxy = detections[["x", "y"]].to_numpy(np.float64)
    alt = detections[["x_alt", "y_alt"]].to_numpy(np.float64) if "x_alt" in detections else dxy
    for cam in rig:
        col = f"blob_{cam.name}"
        if col not in points:
            continue
        rows = points[col].to_numpy(np.int64)
        use = rows >= 0
        if not use.any():
            out[f"reprojection_rms_px/{cam.name}"] = np.nan
            continue
        chosen_alt = points[f"alt_{cam.name}"].to_numpy(bool)[use]
        seen = np.where(chosen_alt[:, None], alt[rows[use]], dxy[rows[use]])
        r2 = np.sum((cam.project(xyz[use]) - seen) ** 2, axis=1) / 2  # per axis
        f = points["frame"].to_numpy(np.int64)[use]
        ms = pd.Series(r2).groupby(f).mean()
        out[f"reprojection_rms_px/{cam.name}"] = np.sqrt(ms.reindex(frames).to_numpy())
    return out


@dataclass
class CalibrationRun:
    """The calibration stage's outputs."""

    rig: Rig
    report: Any
    detections: pd.DataFrame
    errors: pd.DataFrame | None = None


def _pool_opener(scene: str, frames: int, seed: int):
    from datasets.simulate import simulated_take

    return functools.partial(simulated_take, scene, frames=frames, seed=seed)


def calibration_stage(take, detections: pd.DataFrame, cameras: list[Camera], config: RunConfig,
                      say: Callable[[str], None] = lambda s: None) -> CalibrationRun:
    """Calibrate from a calibration take's detections (wand segment, then the L-frame).

    Parameters
    ----------
    take : take-like
        With ``manifest["params"]`` describing the wand and the L-frame (a
        simulated take has them; a real one is described by the run config).
    detections : pandas.DataFrame
        The take's detections.
    cameras : list of Camera
        Intrinsic guesses (extrinsics ignored).
    config : RunConfig
    """
    from calib.calibrate import calibrate_take
    from calib.floor import LFrame

    params = take.manifest.get("params") or {}
    segments = getattr(getattr(take, "scene", None), "segments", {}) or params.get("segments", {})
    offsets = params.get("wand_offsets_m") or list(config.wand.offsets_m)
    wand_frames = list(range(*segments["wand"])) if "wand" in segments else None
    lframe_frames = list(range(*segments["lframe"])) if "lframe" in segments else None
    lframe = None
    if params.get("lframe_xy_m"):
        height = params.get("lframe_base_m", 0.0) + params.get("marker_diameter_m", 0.0) / 2
        lframe = LFrame.from_xy(params["lframe_xy_m"], height)
    rig, report = calibrate_take(detections, offsets, cameras, wand_frames=wand_frames,
                                 lframe=lframe, lframe_frames=lframe_frames,
                                 options=config.calibration_options(), progress=say)
    errors = rig_errors(rig, take.rig) if getattr(take, "has_truth", False) else None
    return CalibrationRun(rig=rig, report=report, detections=detections, errors=errors)


# ---------------------------------------------------------------------- the bar
@dataclass
class BarRun:
    """The bar take reconstructed with each estimator's centres.

    Attributes
    ----------
    points : dict of str to DataFrame
        The 3D points table of each estimator.
    metrics : DataFrame
        One row per estimator, set (``bare``, ``taped``) and frame: the bar's
        3D cross-ratio, length error (mm), straightness (mm), and the RMS 3D
        error of its markers against the truth (mm).
    choices : DataFrame
        For ``two_hypothesis``: per taped-marker view where an alternative
        existed, whether the choice made was the hypothesis nearer the truth.
    """

    points: dict[str, pd.DataFrame]
    metrics: pd.DataFrame
    choices: pd.DataFrame = field(default_factory=pd.DataFrame)
    detections: dict[str, pd.DataFrame] = field(default_factory=dict)
    bars: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    """Per estimator: the bar's four reconstructed markers of each frame where all were found."""


def _bar_points(points: pd.DataFrame, truth3d: pd.DataFrame) -> dict[int, np.ndarray]:
    """The reconstructed bar markers of each frame, in marker order (matched to the truth)."""
    from eval.points3d import match_points

    m = match_points(points, truth3d, max_distance_m=0.02)
    out = {}
    xyz = points[["x", "y", "z"]].to_numpy(np.float64)
    for frame, g in m.groupby("frame"):
        g = g.sort_values("marker")
        if len(g) == 4 and (g.point_row >= 0).all():
            out[int(frame)] = xyz[g.point_row.to_numpy()]
    return out


SPHERE_FIT = "two_hypothesis + sphere fit"
"""Name of the bar's points from :func:`triangulate.fit_taped_spheres` in :class:`BarRun`."""


def _bar_rows(est: str, bars: dict, truth: pd.DataFrame, seg_of: dict, offsets: np.ndarray,
              n_frames: int) -> list[dict]:
    """The metrics rows of one estimator's bars: every frame, NaN where the bar was not found."""
    from eval.bar3d import bar_metrics

    rows = []
    frames = sorted(bars)
    if frames:
        bm = bar_metrics(np.stack([bars[f] for f in frames]), offsets)
        true = truth.set_index(["frame", "marker"]).sort_index()
        for k, f in enumerate(frames):
            t = true.loc[f][["x", "y", "z"]].to_numpy(np.float64)
            rows.append({"estimator": est, "set": seg_of.get(f, ""), "frame": f,
                         "cross_ratio": float(bm.cross_ratio[k]),
                         "length_error_mm": float(bm.length_error_mm[k]),
                         "straightness_mm": float(bm.straightness_rms_mm[k]),
                         "marker_rms_mm": 1e3 * float(np.sqrt(np.mean((bars[f] - t) ** 2) * 3))})
    rows.extend({"estimator": est, "set": seg_of.get(f, ""), "frame": f, "cross_ratio": np.nan,
                 "length_error_mm": np.nan, "straightness_mm": np.nan, "marker_rms_mm": np.nan}
                for f in range(n_frames) if f not in bars)
    return rows


def bar_stage(take, detections: dict[str, pd.DataFrame], rig: Rig, config: RunConfig) -> BarRun:
    """Reconstruct the bar take with each estimator and measure the bar.

    Parameters
    ----------
    take : SimulatedTake
        The bar scene (segments ``bare`` and ``taped``; truth known).
    detections : dict of str to DataFrame
        Detections of each estimator (same blobs, see
        :func:`detect.batch.detect_take_estimators`).
    rig : Rig
        The calibrated rig.
    config : RunConfig
        With ``[triangulate] taped_sphere_fit`` the ``two_hypothesis`` points
        using an occluded blob are also located by :func:`triangulate.fit_taped_spheres`
        (the bar's taped centre markers), reported as :data:`SPHERE_FIT`.
    """
    from triangulate import reconstruct

    truth = take.truth3d
    seg_of = {}
    for name, (a, b) in take.scene.segments.items():
        seg_of.update({f: name for f in range(a, b)})
    from datasets.scenes import BAR_OFFSETS_M

    offsets = np.asarray(BAR_OFFSETS_M)
    opts = config.reconstruct_options()
    points, rows, choices, bar_points = {}, [], [], {}
    for est, det in detections.items():
        pts = reconstruct(rig, det, opts)
        points[est] = pts
        bars = bar_points[est] = _bar_points(pts, truth)
        rows.extend(_bar_rows(est, bars, truth, seg_of, offsets, len(take.frames)))
        if est == "two_hypothesis":
            choices.append(_choices(pts, det, take))
    if config.triangulate.taped_sphere_fit and "two_hypothesis" in detections:
        from triangulate import fit_taped_spheres

        est = SPHERE_FIT
        kw = config.detect.detect_kwargs()
        pts = fit_taped_spheres(rig, take.image, detections["two_hypothesis"], points["two_hypothesis"],
                                config.wand.marker_diameter_m / 2, connectivity=kw["connectivity"],
                                min_area=kw["min_area"], max_area=kw["max_area"])
        points[est] = pts
        bars = bar_points[est] = _bar_points(pts, truth)
        rows.extend(_bar_rows(est, bars, truth, seg_of, offsets, len(take.frames)))
    metrics = pd.DataFrame(rows).sort_values(["estimator", "frame"]).reset_index(drop=True)
    return BarRun(points=points, metrics=metrics, detections=dict(detections), bars=bar_points,
                  choices=pd.concat(choices, ignore_index=True) if choices else pd.DataFrame())


def _choices(points: pd.DataFrame, det: pd.DataFrame, take) -> pd.DataFrame:
    """For each occluded view a point used: whether the chosen hypothesis was the nearer one."""
    from eval.matching import match_detections

    m = match_detections(det, take.truth2d, max_distance_px=6.0)
    occ = m[m["occluded"].astype(bool) & m["x_alt"].notna() & (m["kind"] == "marker")]
    rows = []
    for cam in take.cameras:
        col_b, col_a = f"blob_{cam}", f"alt_{cam}"
        if col_b not in points:
            continue
        used = points[points[col_b] >= 0]
        chosen_alt = dict(zip(used[col_b].to_numpy(), used[col_a].to_numpy()))
        for r, row in occ[occ.camera == cam].iterrows():
            if r not in chosen_alt:
                continue
            tx, ty = float(row.x_ellipse), float(row.y_ellipse)
            d_primary = np.hypot(row.x - tx, row.y - ty)
            d_alt = np.hypot(row.x_alt - tx, row.y_alt - ty)
            alt = bool(chosen_alt[r])
            rows.append({"frame": row.frame, "camera": cam, "chose_alt": alt,
                         "right": (d_alt < d_primary) == alt,
                         "error_chosen_px": d_alt if alt else d_primary,
                         "error_primary_px": d_primary, "radius_px": float(row.semi_minor_px)})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------- the walk
@dataclass
class WalkRun:
    """The walking take: reconstructed, tracked, against the truth."""

    detections: pd.DataFrame
    points: pd.DataFrame
    summary: Any
    matched: pd.DataFrame


def walk_stage(take, detections: pd.DataFrame, rig: Rig, config: RunConfig) -> WalkRun:
    """Reconstruct and track a take; with truth, measure found / ghosts / error."""
    from eval.matching import match_detections
    from eval.points3d import cameras_seeing, match_points, summarise_points
    from triangulate import reconstruct
    from triangulate.tracks import track_points

    pts = reconstruct(rig, detections, config.reconstruct_options())
    fps = config.run.fps or float(take.fps)
    tracked = track_points(pts, fps, config.tracker_config()) if len(pts) else pts
    summary = matched = None
    if getattr(take, "has_truth", False):
        measured = tracked[~tracked["filled"]] if "filled" in tracked else tracked
        matched = match_points(measured, take.truth3d)
        seeing = cameras_seeing(match_detections(detections, take.truth2d))
        summary = summarise_points(matched, seeing, len(measured))
    return WalkRun(detections=detections, points=tracked, summary=summary, matched=matched)


# ---------------------------------------------------------------------- the demo
@dataclass
class DemoResult:
    """Everything :func:`run_demo` made, for the report and the summary table."""

    out: Path
    plan: DemoPlan
    calibration: CalibrationRun
    bar: BarRun
    walk: WalkRun
    detection_truth: pd.DataFrame
    timer: Timer
    files: dict[str, Path] = field(default_factory=dict)


def _detect(take, scene: str, frames: int, seed: int, estimators, config: RunConfig,
            workers: int | None) -> dict[str, pd.DataFrame]:
    from detect.batch import detect_take_estimators

    kw = config.detect.detect_kwargs()
    kw.pop("estimator")
    return detect_take_estimators(take, estimators, workers=workers,
                                  opener=_pool_opener(scene, frames, seed), **kw)


def run_demo(out: str | Path = "out/demo", plan: DemoPlan = DemoPlan(), config: RunConfig | None = None,
             say: Callable[[str], None] = print) -> DemoResult:
    """Simulate the default studio and run every stage on it; write the outputs to ``out``.

    Returns
    -------
    DemoResult
    """
    from datasets.simulate import simulated_take
    from studio.run_report import detection_truth_table

    config = config or RunConfig()
    seed = config.run.seed
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timer = Timer()
    est = config.detect.estimator

    say(f"1/5 calibration take: {plan.calibration_frames} wand frames + L-frame, 8 cameras, "
        "rendered and detected")
    cal_take = simulated_take("calibration", frames=plan.calibration_frames, seed=seed)
    with timer.stage("calibration: render + detect"):
        cal_det = _detect(cal_take, "calibration", plan.calibration_frames, seed, [est], config,
                          plan.workers)[est]
    say("2/5 calibrating (wand bundle adjustment in gtsam, floor from the L-frame)")
    with timer.stage("calibration: solve"):
        cal = calibration_stage(cal_take, cal_det,
                                initial_cameras(cal_take.rig, plan.focal_guess_error), config,
                                say=lambda s: log.info("calibrate: %s", s))
    rig = cal.rig

    estimators = list(dict.fromkeys([est, *config.detect.compare]))
    say(f"3/5 bar take: {plan.bar_frames} frames bare + {plan.bar_frames} taped, "
        f"{len(estimators)} estimators")
    bar_take = simulated_take("bar", frames=plan.bar_frames, seed=seed + 1)
    with timer.stage("bar: render + detect"):
        bar_det = _detect(bar_take, "bar", plan.bar_frames, seed + 1, estimators, config, plan.workers)
    with timer.stage("bar: ground truth (noise-free renders)"):
        bar_take.compute_truth(plan.workers)
    with timer.stage("bar: reconstruct, measure"):
        bar = bar_stage(bar_take, bar_det, rig, config)

    say(f"4/5 walking take: {plan.walk_frames} frames (Qualisys C3D motion), two_hypothesis")
    walk_take = simulated_take("walk", frames=plan.walk_frames, seed=seed + 2)
    with timer.stage("walk: render + detect"):
        walk_det = _detect(walk_take, "walk", plan.walk_frames, seed + 2, ["two_hypothesis"], config,
                           plan.workers)["two_hypothesis"]
    with timer.stage("walk: ground truth (noise-free renders)"):
        walk_take.compute_truth(plan.workers)
    with timer.stage("walk: reconstruct, track, compare"):
        walk = walk_stage(walk_take, walk_det, rig, config)

    with timer.stage("2D against the truth and the bound"):
        det_truth = detection_truth_table(bar_take, bar_det)
    result = DemoResult(out=out, plan=plan, calibration=cal, bar=bar, walk=walk,
                        detection_truth=det_truth, timer=timer)
    say("5/5 writing the outputs")
    _write_outputs(result, walk_take, bar_take, config)
    return result


def _write_outputs(result: DemoResult, walk_take, bar_take, config: RunConfig) -> None:
    from calib.report import write_report as write_calibration_report
    from mocap.files import write_table
    from studio.run_report import write_run_report
    from triangulate.export import write_c3d

    out, timer, files = result.out, result.timer, result.files
    with timer.stage("write: calibration, points, C3D"):
        files["calibration"] = result.calibration.rig.save(out / "calibration.toml")
        files["calibration_report"] = write_calibration_report(
            result.calibration.report, result.calibration.rig, out / "calibration_report.md")
        pts = result.walk.points
        files["points"] = write_table(out / "points.parquet", pts)
        tracked = pts[pts["track"] >= 0] if "track" in pts else pts
        files["c3d"] = write_c3d(out / "take.c3d", tracked, float(walk_take.fps))
    files["report"] = write_run_report(result)
    if config.recording.enabled:
        with timer.stage("write: recording"):
            files["recording"] = _record(out / "recording.rrd", result, walk_take, bar_take, config)


def _record(path: Path, result: DemoResult, walk_take, bar_take, config: RunConfig) -> Path:
    """The walking take, then the bar take (frames after the walk's), in one recording."""
    from itertools import chain

    from studio.recording import chosen_hypotheses, write_recording

    rig = result.calibration.rig
    est = "two_hypothesis"
    # The bar's points as best measured: the taped markers located by the sphere fit, when run
    # (its table keeps the two_hypothesis blob columns, so the same detections go with it).
    best = SPHERE_FIT if SPHERE_FIT in result.bar.points else est
    shift = len(walk_take.frames)
    walk_pts = result.walk.points
    bar_pts = result.bar.points[best].assign(frame=lambda d: d["frame"] + shift)
    measured = walk_pts[~walk_pts["filled"]] if "filled" in walk_pts else walk_pts
    # Which centre the 3D stage used, per take (blob rows index each take's own table).
    walk_det = chosen_hypotheses(result.walk.detections, measured)
    bar_det = chosen_hypotheses(result.bar.detections[est], result.bar.points[best]).assign(
        frame=lambda d: d["frame"] + shift)
    points = pd.concat([walk_pts, bar_pts], ignore_index=True)
    detections = pd.concat([walk_det, bar_det], ignore_index=True)
    metrics = pd.concat([
        reprojection_by_camera(rig, measured, result.walk.detections),
        reprojection_by_camera(rig, result.bar.points[best], result.bar.detections[est]).assign(
            frame=lambda d: d["frame"] + shift)], ignore_index=True)
    m = result.bar.metrics[result.bar.metrics.estimator == best]
    bar_metrics = pd.DataFrame({"frame": m["frame"].to_numpy() + shift,
                                "bar_length_error_mm": m["length_error_mm"].to_numpy(),
                                "cross_ratio": m["cross_ratio"].to_numpy()})
    metrics = metrics.merge(bar_metrics, on="frame", how="outer").sort_values("frame")
    bar_rows = result.bar.bars[best]
    bar = pd.DataFrame([(f + shift, *p) for f, xyz in sorted(bar_rows.items()) for p in xyz],
                       columns=["frame", "x", "y", "z"])
    images = None
    if config.recording.images:
        images = chain(walk_take.iter_frames(),
                       ((f + shift, ims) for f, ims in bar_take.iter_frames()))
    return write_recording(path, rig, fps=float(walk_take.fps), images=images,
                           detections={est: detections}, points=points, bar=bar, metrics=metrics,
                           name="mocap demo", report=result.files["report"].read_text(),
                           options=config.recording)
