"""``mocap detect TAKE --out det.parquet``: find and locate every marker in every image."""

from __future__ import annotations

import argparse
import time

from studio.args import add_common, add_scheduler

__all__ = ["cmd_detect", "register", "threshold_value"]


def threshold_value(text: str) -> str | float:
    """A threshold method's name, or a number (DN)."""
    try:
        return float(text)
    except ValueError:
        return text


def cmd_detect(args: argparse.Namespace) -> int:
    """Detect a take (:func:`studio.runs.run_detect`, streamed); print the per-camera summary (counted)."""
    from studio.config import load_config
    from studio.pipeline import with_overrides
    from studio.runs import run_detect
    from studio.tables import markdown_table

    config = with_overrides(load_config(args.config),
                            detect={"estimator": args.estimator, "threshold": args.threshold})
    t0 = time.perf_counter()
    progress = False if args.quiet else None
    if args.scheduler is not None:
        from studio.detect_stream import DetectionCounts
        from studio.distributed import run_detect_on_scheduler

        det, take, out = run_detect_on_scheduler(args.take, args.out, config, args.scheduler,
                                                 progress=progress)
        counts = DetectionCounts()
        counts.add(det)
    else:
        counts, take, out = run_detect(args.take, args.out, config, workers=args.workers, progress=progress)
    dt = time.perf_counter() - t0
    n_img = len(take) * len(take.cameras)
    print(f"wrote {out}: {counts.blobs} detections in {n_img} images ({len(take.cameras)} cameras, "
          f"{len(take)} frames), estimator {config.detect.estimator}, {dt:.1f} s")
    per_cam = counts.table(len(take))
    if len(per_cam):
        print(markdown_table(per_cam, "{:.2f}"))
    return 0


def register(sub) -> None:
    """Add ``detect`` to ``mocap``'s subparsers ``sub``."""
    from detect import ESTIMATORS

    t = sub.add_parser("detect", help="find and locate the markers in every image of a take")
    t.add_argument("take", help="take folder, image folder or video")
    t.add_argument("--out", required=True, metavar="FILE", help="detections table to write (.parquet)")
    t.add_argument("--estimator", default=None, choices=ESTIMATORS,
                   help="centre estimator (default: the config's, grey_com_bg)")
    t.add_argument("--threshold", default=None, type=threshold_value,
                   help="noise, iterative, otsu, or a fixed value in DN (default: the config's, noise)")
    add_common(t)
    add_scheduler(t)
    t.set_defaults(func=cmd_detect)
