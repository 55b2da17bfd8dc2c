"""``mocap run TAKE --calibration FILE | --calibration-take CALTAKE``: every stage on a take on disk."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from studio.args import add_common, add_scheduler

__all__ = ["cmd_run", "register"]


def cmd_run(args: argparse.Namespace) -> int:
    """Run :func:`studio.runs.run_take`; print what was written. Returns the exit status."""
    from mocap.files import write_table
    from studio.config import load_config
    from studio.runs import run_take

    config = load_config(args.config)

    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    out = Path(args.out_dir) if args.out_dir else Path("out") / Path(args.take).name
    with tempfile.TemporaryDirectory(prefix="mocap-run-") as scratch:
        detections = args.detections
        if args.scheduler is not None:  # the take's detection on the cluster, the other stages here
            from mocap.errors import MocapError
            from studio.distributed import detect_on_scheduler
            from studio.inputs import open_input

            if detections is not None:
                raise MocapError("--scheduler detects the take: not with --detections (nothing to detect)")
            take = open_input(args.take)
            say(f"detecting {len(take)} frames x {len(take.cameras)} cameras on {args.scheduler}")
            det = detect_on_scheduler(take, config, args.scheduler,
                                      progress=False if args.quiet else None)[config.detect.estimator]
            detections = write_table(Path(scratch) / "detections.parquet", det)
        run = run_take(args.take, out, config, calibration=args.calibration,
                       calibration_take=args.calibration_take, detections=detections,
                       calibration_detections=args.calibration_detections, workers=args.workers,
                       marker_sets=args.label or (), marker_set_files=args.marker_set or (),
                       progress=False if args.quiet else None, say=say)
    fig = run.figures  # the report's numbers (a streamed run holds no table)
    t = fig.tracks
    print(f"{fig.n_frames} frames, {len(run.rig)} cameras: "
          f"{fig.blobs} blobs -> {fig.measured} points "
          f"({fig.measured / max(fig.n_frames, 1):.1f} a frame) -> {t['tracks']} tracks "
          f"({t['filled']} points filled)")
    if run.summary is not None:
        s = run.summary
        print(f"against the truth: {100 * s.reconstructed:.1f}% reconstructed, "
              f"{100 * s.ghosts:.2f}% ghosts, 3D error RMS {s.rms_mm:.3f} mm")
    print(f"total {time.perf_counter() - t0:.1f} s; wrote:")
    for name, path in run.files.items():
        print(f"  {name}: {path}")
    return 0


def register(sub) -> None:
    """Add ``run`` to ``mocap``'s subparsers ``sub``."""
    from studio.runs import MARKER_SETS

    p = sub.add_parser("run", help="detect, reconstruct, track, report and record a take on disk "
                       "(calibrating first from a calibration take if asked)")
    p.add_argument("take", help="take folder, image folder or video")
    cal = p.add_mutually_exclusive_group(required=True)
    cal.add_argument("--calibration", default=None, metavar="FILE",
                     help="calibration file (calibration.toml)")
    cal.add_argument("--calibration-take", default=None, dest="calibration_take", metavar="TAKE",
                     help="calibration take (wand, then L-frame) to calibrate from first")
    p.add_argument("--out-dir", default=None, dest="out_dir", metavar="DIR",
                   help="output folder (default out/<take name>)")
    p.add_argument("--detections", default=None, metavar="FILE",
                   help="detections table of the take (.parquet, as this command writes): skip detection")
    p.add_argument("--calibration-detections", default=None, dest="calibration_detections", metavar="FILE",
                   help="detections table of the calibration take (.parquet): skip its detection")
    p.add_argument("--label", action="append", choices=MARKER_SETS, default=None,
                   help="label this marker set's tracks (repeat for several)")
    p.add_argument("--marker-set", action="append", default=None, metavar="FILE", dest="marker_set",
                   help="label tracks with a marker-set file (TOML; repeat for several): the C3D carries "
                   "its names")
    add_common(p)
    add_scheduler(p, "the take's detection (chunks of frames; the other stages run here)")
    p.set_defaults(func=cmd_run)
