"""``mocap triangulate``: a take's blobs -> 3D points -> tracks -> Parquet, C3D, TRC.

Steps (:func:`studio.runs.run_triangulate`): detect every image of the take
(or read a detections table made by ``mocap detect``), reconstruct the 3D
points of every frame, link them into tracks, fill short gaps and label marker
sets, write the tables and files together at the end. Every setting is the
run config's (``--config``); the options below override its keys.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from studio.args import add_common, add_scheduler, positive_float, positive_int

__all__ = ["cmd_triangulate", "register"]


def cmd_triangulate(args: argparse.Namespace) -> int:
    """Run :func:`studio.runs.run_triangulate`; print what was written."""
    import numpy as np

    from studio.config import load_config
    from studio.pipeline import with_overrides
    from studio.runs import run_triangulate
    from studio.streaming import StreamRun
    from studio.tables import plural, track_statistics

    diameter = None if args.marker_radius_mm is None else 2 * args.marker_radius_mm / 1000.0
    # The sphere fit starts from the blobs judged occluded: only two_hypothesis judges them.
    estimator = args.estimator or ("two_hypothesis" if args.taped else None)
    config = with_overrides(
        load_config(args.config), run={"fps": args.fps},
        detect={"estimator": estimator, "threshold": args.threshold},
        wand={"marker_diameter_m": diameter},
        triangulate={"tol_px": args.tol_px, "min_views": args.min_views,
                     "min_support": max(3, args.min_views) if args.min_views else None,
                     "correct_eccentricity": True if diameter is not None else None},
        tracking={"max_gap": args.max_gap})
    with tempfile.TemporaryDirectory(prefix="mocap-triangulate-") as scratch:
        source, calibration = args.take, args.calibration
        if args.scheduler is not None and Path(source).suffix.lower() != ".parquet":
            from mocap.errors import MocapError
            from studio.distributed import take_files_on_scheduler

            if args.taped:
                raise MocapError("--taped needs the take's images here: not with --scheduler")
            source, calibration, config = take_files_on_scheduler(
                source, scratch, config, args.scheduler, calibration, progress=False if args.quiet else None)
        run = run_triangulate(source, args.out, config, calibration=calibration, c3d=args.c3d,
                              trc=args.trc, trc_axes=args.trc_axes, detections_out=args.detections,
                              observations_out=args.observations, marker_sets=args.label or (),
                              marker_set_files=args.marker_set or (), taped=args.taped,
                              workers=args.workers, progress=False if args.quiet else None,
                              chunk_frames=_chunk_frames(args))
    for path in run.files.values():
        print(f"wrote {path}")
    if isinstance(run, StreamRun):
        t = run.seconds
        print(f"{plural(run.frames, 'frame')} at {config.run.fps:g} Hz: {plural(run.blobs, 'blob')} -> "
              f"{plural(run.measured, 'point')} ({run.measured / max(run.frames, 1):.1f} a frame) -> "
              f"{plural(run.tracks, 'track')} ({plural(run.untracked, 'point')} left out, {run.filled} "
              f"filled); streamed, {', '.join(f'{k} {v:.1f} s' for k, v in t.items())}")
        if run.labels:
            print(f"labelled: {', '.join(run.labels)}")
        return 0
    pts, t = run.measured, run.timer.seconds
    n_frames = int(run.detections[run.estimator]["frame"].nunique())
    tracks = track_statistics(run.points)
    rec = run.stage3d.reconstruction
    n_blobs = len(run.detections[run.estimator])
    cams = f"{pts['n_cams'].mean():.1f}" if len(pts) else "-"
    rms = f"{np.median(pts['rms_px']):.3f}" if len(pts) else "-"
    print(f"{plural(n_frames, 'frame')} at {run.fps:g} Hz: {plural(n_blobs, 'blob')} "
          f"({rec.unused_blobs} unused) -> {plural(len(pts), 'point')} "
          f"({len(pts) / max(n_frames, 1):.1f} a frame, {cams} cameras each, median RMS {rms} px) -> "
          f"{plural(tracks['tracks'], 'track')} ({plural(tracks['untracked'], 'point')} left out, "
          f"{tracks['filled']} filled)")
    if "label" in run.points:
        labels = sorted(set(run.points["label"]) - {""})
        if labels:
            print(f"labelled: {', '.join(labels)}")
    if args.taped:
        print(f"taped-sphere fit: {run.stage3d.sphere_fits} points located")
    print("times: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()))
    return 0


def _chunk_frames(args: argparse.Namespace) -> int | None:
    """Frames a chunk when the input is a detections table (streamed), else None (``--taped``: not)."""
    from studio.streaming import CHUNK_FRAMES

    if not str(args.take).lower().endswith(".parquet") or args.taped:
        return None
    return CHUNK_FRAMES if args.chunk_frames is None else args.chunk_frames


def register(sub) -> None:
    """Add ``triangulate`` to ``mocap``'s subparsers ``sub``."""
    from detect import ESTIMATORS
    from studio.cmd_detect import threshold_value
    from studio.runs import MARKER_SETS

    t = sub.add_parser("triangulate", help="3D points and tracks of a take: detect, reconstruct, track, "
                       "write Parquet (and C3D, TRC)")
    t.add_argument("take", help="take folder, image folder or video; or a detections table (.parquet)")
    t.add_argument("--calibration", default=None, metavar="FILE",
                   help="rig file (calibration.toml); default the take's rig.toml")
    t.add_argument("--out", required=True, metavar="FILE", help="tracked 3D points table to write (.parquet)")
    t.add_argument("--c3d", default=None, metavar="FILE", help="also write the trajectories as C3D (mm)")
    t.add_argument("--trc", default=None, metavar="FILE", help="also write the trajectories as TRC (mm)")
    t.add_argument("--trc-axes", default="z-up", choices=("z-up", "y-up"), dest="trc_axes",
                   help="TRC axes: z-up (the suite's world, default) or y-up (OpenSim's)")
    t.add_argument("--detections", default=None, metavar="FILE",
                   help="also write the detections table (.parquet)")
    t.add_argument("--observations", default=None, metavar="FILE",
                   help="also write the observations table: the blobs each point used (.parquet)")
    t.add_argument("--estimator", default=None, choices=ESTIMATORS,
                   help="centre estimator (default: the config's)")
    t.add_argument("--threshold", default=None, type=threshold_value,
                   help="noise, iterative, otsu, or a fixed value in DN (default: the config's, noise)")
    t.add_argument("--fps", type=positive_float, default=None, help="frame rate, Hz (default the take's)")
    t.add_argument("--marker-radius-mm", type=positive_float, default=None, dest="marker_radius_mm",
                   help="marker radius, mm, for the eccentricity correction and the taped-sphere fit "
                   "(default: the take's, else the config's [wand])")
    t.add_argument("--tol-px", type=positive_float, default=None, dest="tol_px",
                   help="epipolar and reprojection tolerance of the correspondence, px "
                   "(default: the config's)")
    t.add_argument("--min-views", type=positive_int, default=None, dest="min_views",
                   help="fewest cameras of a point (default: the config's, 2)")
    t.add_argument("--max-gap", type=int, default=None, dest="max_gap",
                   help="longest gap filled, frames (default: the config's, 10)")
    t.add_argument("--label", action="append", choices=MARKER_SETS, default=None,
                   help="label this marker set's tracks (repeat for several)")
    t.add_argument("--marker-set", action="append", default=None, metavar="FILE", dest="marker_set",
                   help="label tracks with a marker-set file (TOML: markers, rigid segments and their "
                   "distances; repeat for several; with --label too): the C3D and TRC carry its names")
    t.add_argument("--chunk-frames", type=int, default=None, dest="chunk_frames", metavar="N",
                   help="a detections table is streamed N frames at a time in bounded memory (default 250)")
    t.add_argument("--taped", action="store_true",
                   help="half-taped markers: locate the points with an occluded blob by fitting the sphere "
                   "with its hidden cap to all their views (needs the images; the marker radius from "
                   "--marker-radius-mm, the take or [wand]; the estimator two_hypothesis unless "
                   "--estimator says otherwise)")
    add_common(t)
    add_scheduler(t, "the take's detection (chunks of frames; reconstruction and tracking run here)")
    t.set_defaults(func=cmd_triangulate)
