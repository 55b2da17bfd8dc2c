"""The demo's takes as stages: the bar measured with each estimator, the walk tracked.

The types the demo's run (:mod:`studio.demo`) and its report
(:mod:`studio.demo_report`) share: :class:`DemoPlan`, :class:`BarRun`,
:class:`WalkRun`, :class:`DemoResult`, and the stages that make them,
:func:`bar_stage` and :func:`walk_stage` (compositions of
:mod:`studio.pipeline`'s stages with :mod:`eval`'s measures).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calib import Rig
from mocap.markers import BAR_OFFSETS_M
from studio.config import RunConfig
from studio.pipeline import (
    CalibrationRun,
    Evaluation,
    Stage3D,
    Timer,
    evaluate_stage,
    reconstruct_stage,
    taped_sphere_stage,
    track_stage,
)

__all__ = ["SPHERE_FIT", "BarRun", "DemoPlan", "DemoResult", "WalkRun", "bar_stage", "walk_stage"]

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


# ---------------------------------------------------------------------- the bar
@dataclass
class BarRun:
    """The bar take reconstructed with each estimator's centres.

    Attributes
    ----------
    stages : dict of str to Stage3D
        The reconstruction of each estimator (and :data:`SPHERE_FIT`).
    metrics : DataFrame
        One row per estimator, set (``bare``, ``taped``) and frame: the bar's
        3D cross-ratio, length error (mm), straightness (mm), and the RMS 3D
        error of its markers against the truth (mm).
    choices : DataFrame
        For ``two_hypothesis``: per taped-marker view where an alternative
        existed, whether the choice made was the hypothesis nearer the truth.
    detections : dict of str to DataFrame
        Each estimator's detections.
    bars : dict of str to dict of int to (4, 3) ndarray
        Per estimator: the bar's four reconstructed markers of each frame where all were found.
    """

    stages: dict[str, Stage3D]
    metrics: pd.DataFrame
    choices: pd.DataFrame = field(default_factory=pd.DataFrame)
    detections: dict[str, pd.DataFrame] = field(default_factory=dict)
    bars: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)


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
        using an occluded blob are also located by the taped-sphere fit, as
        :data:`SPHERE_FIT`.
    """
    truth = take.truth3d
    seg_of = {}
    for name, (a, b) in take.scene.segments.items():
        seg_of.update({f: name for f in range(a, b)})
    offsets = np.asarray(BAR_OFFSETS_M)
    stages, rows, choices, bar_points = {}, [], [], {}
    for est, det in detections.items():
        s3 = stages[est] = reconstruct_stage(rig, det, config)
        bars = bar_points[est] = _bar_points(s3.points, truth)
        rows.extend(_bar_rows(est, bars, truth, seg_of, offsets, len(take.frames)))
        if est == "two_hypothesis":
            choices.append(_choices(s3.observations, det, take))
    if config.triangulate.taped_sphere_fit and "two_hypothesis" in detections:
        s3 = stages[SPHERE_FIT] = taped_sphere_stage(rig, take.image, detections["two_hypothesis"],
                                                     stages["two_hypothesis"].reconstruction, config)
        bars = bar_points[SPHERE_FIT] = _bar_points(s3.points, truth)
        rows.extend(_bar_rows(SPHERE_FIT, bars, truth, seg_of, offsets, len(take.frames)))
    metrics = pd.DataFrame(rows).sort_values(["estimator", "frame"]).reset_index(drop=True)
    return BarRun(stages=stages, metrics=metrics, detections=dict(detections), bars=bar_points,
                  choices=pd.concat(choices, ignore_index=True) if choices else pd.DataFrame())


def _choices(observations: pd.DataFrame, det: pd.DataFrame, take) -> pd.DataFrame:
    """For each occluded view a point used: whether the chosen hypothesis was the nearer one."""
    from eval.matching import match_detections

    m = match_detections(det, take.truth2d, max_distance_px=6.0)
    occ = m[m["occluded"].astype(bool) & m["x_alt"].notna() & (m["kind"] == "marker")]
    chosen_alt = dict(zip(observations["blob_id"].to_numpy(np.int64),
                          observations["used_alt"].to_numpy(bool)))
    rows = []
    for row in occ.itertuples():
        alt = chosen_alt.get(int(row.blob_id))
        if alt is None:  # no point used the blob
            continue
        tx, ty = float(row.x_ellipse), float(row.y_ellipse)
        d_primary = np.hypot(row.x - tx, row.y - ty)
        d_alt = np.hypot(row.x_alt - tx, row.y_alt - ty)
        rows.append({"frame": row.frame, "camera": row.camera, "chose_alt": bool(alt),
                     "right": (d_alt < d_primary) == bool(alt),
                     "error_chosen_px": d_alt if alt else d_primary,
                     "error_primary_px": d_primary, "radius_px": float(row.semi_minor_px)})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------- the walk
@dataclass
class WalkRun:
    """The walking take: reconstructed, tracked, against the truth."""

    detections: pd.DataFrame
    stage3d: Stage3D
    points: pd.DataFrame
    evaluation: Evaluation | None

    @property
    def summary(self) -> Any:
        """``eval.points3d.PointErrors`` of the measured points, or None."""
        return self.evaluation.summary if self.evaluation is not None else None

    @property
    def matched(self) -> pd.DataFrame | None:
        """The measured points matched to the truth, or None."""
        return self.evaluation.matched if self.evaluation is not None else None


def walk_stage(take, detections: pd.DataFrame, rig: Rig, config: RunConfig) -> WalkRun:
    """Reconstruct and track a take; with truth, measure found / ghosts / error."""
    s3 = reconstruct_stage(rig, detections, config)
    tracked = track_stage(s3.points, config)
    ev = evaluate_stage(take, {"two_hypothesis": detections}, tracked, "two_hypothesis")
    return WalkRun(detections=detections, stage3d=s3, points=tracked, evaluation=ev)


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
