"""``mocap calibrate TAKE --out calibration.toml``: wand calibration of a take, floor from the L-frame."""

from __future__ import annotations

import argparse
import sys
import time

from studio.args import add_common, floats, frame_range, positive_float, xy_points

__all__ = ["cmd_calibrate", "register"]


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Run the calibration (:func:`studio.runs.run_calibrate`); print its summary."""
    from calib import read_calibration
    from studio.config import load_config
    from studio.inputs import initial_cameras, open_input
    from studio.pipeline import with_overrides
    from studio.runs import run_calibrate

    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    config = with_overrides(load_config(args.config), detect={"estimator": args.estimator})
    t0 = time.perf_counter()
    take = open_input(args.take, "calibration take")
    cameras = (list(read_calibration(args.initial)) if args.initial
               else initial_cameras(take, focal_px=args.focal_px))
    plan = {"offsets_m": args.wand_offsets, "wand_frames": args.wand_frames,
            "lframe_frames": args.lframe_frames, "lframe_xy_m": args.lframe_xy,
            "lframe_height_m": args.lframe_height}
    cal, files = run_calibrate(args.take, args.out, config, detections=args.detections, cameras=cameras,
                               plan_overrides=plan, require_floor=not args.no_floor, workers=args.workers,
                               progress=False if args.quiet else None, say=say)
    rep = cal.report
    rms = max(rep.rms_px.values())
    print(f"wrote {files['calibration']} and {files['calibration_report']}: {len(cal.rig)} cameras, "
          f"{rep.frames_used} wand frames, RMS at most {rms:.3f} px, wand length std "
          f"{rep.wand_length_mm[1]:.3f} mm, {time.perf_counter() - t0:.1f} s")
    for w in rep.warnings:
        print(f"warning: {w}")
    return 0


def register(sub) -> None:
    """Add the ``calibrate`` subcommand to ``mocap``'s subparsers."""
    from detect import ESTIMATORS

    p = sub.add_parser("calibrate", help="calibrate the cameras from a wand take (then the floor "
                       "from the L-frame)")
    p.add_argument("take", help="take folder (wand waved, then the L-frame on the floor)")
    p.add_argument("--out", required=True, metavar="FILE", help="calibration file to write (.toml); its "
                   "report is written beside it, named after it (<name>_report.md)")
    p.add_argument("--detections", default=None, metavar="FILE",
                   help="detections table of the take (.parquet); default: detect now")
    p.add_argument("--estimator", default=None, choices=ESTIMATORS,
                   help="centre estimator when detecting (default: the config's)")
    p.add_argument("--wand-offsets", type=floats, default=None,
                   help="marker offsets along the wand, metres (default: the take's manifest, else [wand])")
    p.add_argument("--focal-px", type=positive_float, default=None,
                   help="focal length guess, px (default: the take's rig file)")
    p.add_argument("--initial", default=None, metavar="FILE",
                   help="rig file of intrinsic guesses (extrinsics ignored)")
    p.add_argument("--wand-frames", type=frame_range, default=None, help="START:STOP")
    p.add_argument("--lframe-frames", type=frame_range, default=None, help="START:STOP")
    p.add_argument("--lframe-xy", type=xy_points, default=None,
                   help="L-frame marker positions on the floor, m: x,y;x,y;... (default: the manifest)")
    p.add_argument("--lframe-height", type=float, default=None,
                   help="height of the L-frame marker centres above the floor, m")
    p.add_argument("--no-floor", action="store_true",
                   help="accept a calibration without an L-frame (world = first camera's frame)")
    add_common(p)
    p.set_defaults(func=cmd_calibrate)
