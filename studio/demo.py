"""The demo: the default simulated studio through every stage, against the simulator's truth.

:func:`run_demo` renders three takes of the default studio in memory (a
calibration take, the cross-ratio bar bare and taped, a walking figure),
detects them in worker processes that render their own frames (no image is
written to disk or sent between processes), and runs the pipeline's stages
(:mod:`studio.pipeline`, :mod:`studio.demo_stages`) on them: calibration from
a focal-length guess, the bar reconstructed with each estimator and measured,
the walk reconstructed, tracked and compared with the truth. It writes what a
user keeps, all at the end and all or nothing: ``calibration.toml`` (+ its
report), ``points.parquet``, ``observations.parquet``, ``take.c3d``,
``recording.rrd`` and ``report.md`` with its figures (:mod:`studio.demo_report`).
"""

from __future__ import annotations

import functools
import logging
from itertools import chain
from pathlib import Path
from typing import Callable

import pandas as pd

from studio import inputs
from studio.config import RunConfig
from studio.demo_report import FIGURES, detection_truth_table, report_markdown
from studio.demo_stages import SPHERE_FIT, DemoPlan, DemoResult, bar_stage, walk_stage
from studio.outputs import Outputs, calibration_files
from studio.pipeline import Timer, calibrate_stage, detect_stage, reprojection_by_camera

__all__ = ["run_demo"]

log = logging.getLogger(__name__)


def _opener(scene: str, frames: int, seed: int):
    from datasets.simulate import simulated_take

    return functools.partial(simulated_take, scene, frames=frames, seed=seed)


def run_demo(out: str | Path = "out/demo", plan: DemoPlan | None = None, config: RunConfig | None = None,
             say: Callable[[str], None] = print, progress: bool | None = False) -> DemoResult:
    """Simulate the default studio and run every stage on it; write the outputs to ``out``.

    Returns
    -------
    DemoResult
    """
    from datasets.simulate import simulated_take

    config = config or RunConfig()
    plan = plan or DemoPlan()
    seed = config.run.seed
    out = Path(out)
    names = {"points": out / "points.parquet", "observations": out / "observations.parquet",
             "c3d": out / "take.c3d", "report": out / "report.md", "recording": out / "recording.rrd",
             **calibration_files(out / "calibration.toml"),
             **{f"figure_{k}": out / v for k, v in FIGURES.items()}}
    timer = Timer()
    est = config.detect.estimator
    with Outputs(names, remove=("recording",)) as o:
        say(f"1/5 calibration take: {plan.calibration_frames} wand frames + L-frame, 8 cameras, "
            "rendered and detected")
        cal_take = simulated_take("calibration", frames=plan.calibration_frames, seed=seed)
        with timer.stage("calibration: render + detect"):
            cal_det = detect_stage(cal_take, config, [est], workers=plan.workers, progress=progress,
                                   opener=_opener("calibration", plan.calibration_frames, seed))[est]
        say("2/5 calibrating (wand bundle adjustment in gtsam, floor from the L-frame)")
        with timer.stage("calibration: solve"):
            cameras = inputs.initial_cameras(cal_take, focal_error=plan.focal_guess_error)
            cal = calibrate_stage(cal_take, cal_det, cameras, config,
                                  inputs.calibration_plan(cal_take, config),
                                  say=lambda s: log.info("calibrate: %s", s))
        rig = cal.rig

        estimators = list(dict.fromkeys([est, *config.detect.compare]))
        say(f"3/5 bar take: {plan.bar_frames} frames bare + {plan.bar_frames} taped, "
            f"{len(estimators)} estimators")
        bar_take = simulated_take("bar", frames=plan.bar_frames, seed=seed + 1)
        with timer.stage("bar: render + detect"):
            bar_det = detect_stage(bar_take, config, estimators, workers=plan.workers, progress=progress,
                                   opener=_opener("bar", plan.bar_frames, seed + 1))
        with timer.stage("bar: ground truth (noise-free renders)"):
            bar_take.compute_truth(plan.workers)
        with timer.stage("bar: reconstruct, measure"):
            bar = bar_stage(bar_take, bar_det, rig, config)

        say(f"4/5 walking take: {plan.walk_frames} frames (Qualisys C3D motion), two_hypothesis")
        walk_take = simulated_take("walk", frames=plan.walk_frames, seed=seed + 2)
        walk_config = inputs.take_config(walk_take, config)
        with timer.stage("walk: render + detect"):
            walk_det = detect_stage(walk_take, config, ["two_hypothesis"], workers=plan.workers,
                                    progress=progress,
                                    opener=_opener("walk", plan.walk_frames, seed + 2))["two_hypothesis"]
        with timer.stage("walk: ground truth (noise-free renders)"):
            walk_take.compute_truth(plan.workers)
        with timer.stage("walk: reconstruct, track, compare"):
            walk = walk_stage(walk_take, walk_det, rig, walk_config)

        with timer.stage("2D against the truth and the bound"):
            det_truth = detection_truth_table(bar_take, bar_det)
        result = DemoResult(out=out, plan=plan, calibration=cal, bar=bar, walk=walk,
                            detection_truth=det_truth, timer=timer)
        say("5/5 writing the outputs")
        _write_outputs(o, result, walk_take, bar_take, config)
    result.files = o.files
    return result


def _write_outputs(o: Outputs, result: DemoResult, walk_take, bar_take, config: RunConfig) -> None:
    timer = result.timer
    with timer.stage("write: calibration, points, C3D"):
        o.calibration(result.calibration.rig, result.calibration.report,
                      wand_offsets_m=config.wand.offsets_m, tolerances=config.certificate)
        pts = result.walk.points
        o.table("points", pts)
        o.table("observations", result.walk.stage3d.observations)
        o.c3d("c3d", pts[pts["track"] >= 0], float(walk_take.fps))
    text, figures = report_markdown(result)
    for key, data in figures.items():
        o.bytes(f"figure_{key}", data)
    o.text("report", text)
    if config.recording.enabled:
        with timer.stage("write: recording"):
            o.by("recording", lambda path: _record(path, result, walk_take, bar_take, config, text))


def _record(path: Path, result: DemoResult, walk_take, bar_take, config: RunConfig, report: str) -> Path:
    """The walking take, then the bar take (frames after the walk's), in one recording."""
    from studio.recording import chosen_hypotheses, write_recording

    rig = result.calibration.rig
    est = "two_hypothesis"
    # The bar's points as best measured: the taped markers located by the sphere fit, when run.
    best = SPHERE_FIT if SPHERE_FIT in result.bar.stages else est
    shift = len(walk_take.frames)
    walk_pts = result.walk.points
    bar_s3 = result.bar.stages[best]
    bar_pts = bar_s3.points.assign(frame=lambda d: d["frame"] + shift)
    measured = walk_pts[~walk_pts["filled"]] if "filled" in walk_pts else walk_pts
    walk_obs = result.walk.stage3d.observations
    # Which centre the 3D stage used, per take (each take's blob ids are its own).
    walk_det = chosen_hypotheses(result.walk.detections, walk_obs)
    bar_det = chosen_hypotheses(result.bar.detections[est], bar_s3.observations).assign(
        frame=lambda d: d["frame"] + shift)
    points = pd.concat([walk_pts, bar_pts], ignore_index=True)
    detections = pd.concat([walk_det, bar_det], ignore_index=True)
    metrics = pd.concat([
        reprojection_by_camera(rig, measured, walk_obs),
        reprojection_by_camera(rig, bar_s3.points, bar_s3.observations).assign(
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
                           name="mocap demo", report=report, options=config.recording)
