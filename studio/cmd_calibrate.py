"""``mocap calibrate TAKE --out calibration.toml``: wand calibration of a take, floor from the L-frame."""

from __future__ import annotations

import sys
import time
from pathlib import Path

__all__ = ["cmd_calibrate", "register"]


def _frame_range(text: str) -> range:
    import argparse

    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP frames, got {text!r}") from None
    if b <= a:
        raise argparse.ArgumentTypeError(f"empty frame range {text!r}")
    return range(a, b)


def _floats(text: str) -> list[float]:
    import argparse

    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _points(text: str) -> list[list[float]]:
    import argparse

    try:
        pts = [[float(v) for v in p.split(",")] for p in text.split(";")]
    except ValueError:
        pts = []
    if len(pts) < 3 or any(len(p) != 2 for p in pts):
        raise argparse.ArgumentTypeError(f"expected at least 3 points x,y;x,y;..., got {text!r}")
    return pts


def register(sub) -> None:
    """Add the ``calibrate`` subcommand to ``mocap``'s subparsers."""
    p = sub.add_parser("calibrate", help="calibrate the cameras from a wand take (then the floor "
                       "from the L-frame)")
    p.add_argument("take", help="take folder (wand waved, then the L-frame on the floor)")
    p.add_argument("--out", required=True, help="calibration file to write (.toml); the report "
                   "calibration_report.md is written beside it")
    p.add_argument("--detections", default=None, help="detections table of the take (.parquet); "
                   "default: detect now")
    p.add_argument("--estimator", default="grey_com_bg", help="centre estimator when detecting")
    p.add_argument("--wand-offsets", type=_floats, default=None,
                   help="marker offsets along the wand, metres (default: the take's manifest)")
    p.add_argument("--focal-px", type=float, default=None,
                   help="focal length guess, px (default: the take's rig file)")
    p.add_argument("--initial", default=None, help="rig file of intrinsic guesses (extrinsics ignored)")
    p.add_argument("--wand-frames", type=_frame_range, default=None, help="START:STOP")
    p.add_argument("--lframe-frames", type=_frame_range, default=None, help="START:STOP")
    p.add_argument("--lframe-xy", type=_points, default=None,
                   help="L-frame marker positions on the floor, m: x,y;x,y;... (default: the manifest)")
    p.add_argument("--lframe-height", type=float, default=None,
                   help="height of the L-frame marker centres above the floor, m")
    p.add_argument("--no-floor", action="store_true",
                   help="accept a calibration without an L-frame (world = first camera's frame)")
    p.add_argument("--workers", type=int, default=None, help="detection processes")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_calibrate)


def _initial_cameras(args, take):
    import numpy as np

    from calib import Camera, Rig

    if args.initial:
        return list(Rig.load(args.initial))
    if take.rig is None and args.focal_px is None:
        raise ValueError("no focal-length guess: give --focal-px or --initial (the take has no rig file)")
    cams = []
    for name in take.cameras:
        if take.rig is not None and name in take.rig:
            size = take.rig[name].size
            fx, fy = take.rig[name].K[0, 0], take.rig[name].K[1, 1]
        else:
            h, w = take.image(name, take.frames[0]).shape
            size = (w, h)
            fx = fy = args.focal_px
        if args.focal_px is not None:
            fx = fy = args.focal_px
        w, h = size
        K = np.array([[fx, 0, (w - 1) / 2], [0, fy, (h - 1) / 2], [0, 0, 1]])
        cams.append(Camera(name, size, K=K))  # principal point at the centre, no distortion
    return cams


def cmd_calibrate(args) -> int:
    """Run the calibration; returns the exit status."""
    import pandas as pd

    from calib.calibrate import calibrate_take
    from calib.floor import LFrame
    from calib.report import write_report
    from datasets.takes import open_take

    def say(text: str) -> None:
        if not args.quiet:
            print(f"calibrate: {text}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    take = open_take(args.take)
    params = take.manifest.get("params") or {}
    segments = params.get("segments") or {}
    offsets = args.wand_offsets or params.get("wand_offsets_m")
    if not offsets:
        raise ValueError("the wand's marker offsets are unknown: give --wand-offsets")
    cameras = _initial_cameras(args, take)
    if args.detections:
        if not Path(args.detections).is_file():
            raise FileNotFoundError(f"detections file not found: {args.detections}")
        det = pd.read_parquet(args.detections)
    else:
        import functools

        from datasets.takes import Progress
        from detect.batch import detect_take

        bar = Progress(f"detect {Path(args.take).name}", len(take), None if not args.quiet else False)
        det = detect_take(take, args.estimator, workers=args.workers,
                          opener=functools.partial(open_take, args.take),
                          progress=lambda k, n: bar.update(k))
        bar.close()
    wand_frames = list(args.wand_frames) if args.wand_frames else (
        list(range(*segments["wand"])) if "wand" in segments else None)
    lframe_frames = list(args.lframe_frames) if args.lframe_frames else (
        list(range(*segments["lframe"])) if "lframe" in segments else None)
    lframe = None
    xy = args.lframe_xy or params.get("lframe_xy_m")
    if xy:
        h = args.lframe_height
        if h is None and args.lframe_xy:
            raise ValueError("--lframe-xy needs --lframe-height (marker centres above the floor, m)")
        if h is None:
            h = params.get("lframe_base_m", 0.0) + params.get("marker_diameter_m", 0.0) / 2
        lframe = LFrame.from_xy(xy, h)
    rig, report = calibrate_take(det, offsets, cameras, wand_frames=wand_frames, lframe=lframe,
                                 lframe_frames=lframe_frames, require_floor=not args.no_floor,
                                 progress=say)
    out = rig.save(args.out)
    md = write_report(report, rig, Path(out).with_name("calibration_report.md"))
    dt = time.perf_counter() - t0
    rms = max(report.rms_px.values())
    print(f"wrote {out} and {md}: {len(rig)} cameras, {report.frames_used} wand frames, "
          f"RMS at most {rms:.3f} px, wand length std {report.wand_length_mm[1]:.3f} mm, {dt:.1f} s")
    for w in report.warnings:
        print(f"warning: {w}")
    return 0
