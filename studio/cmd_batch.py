"""``mocap batch SESSION --calibration cal.toml``: every take of a session folder, restartable."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from studio.args import add_common, add_scheduler

__all__ = ["cmd_batch", "register"]


def cmd_batch(args: argparse.Namespace) -> int:
    """Run :func:`studio.batch.run_batch`; print the summary. Status 1 when a take failed."""
    from studio.batch import run_batch
    from studio.config import load_config

    config = load_config(args.config)

    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    out = Path(args.out_dir) if args.out_dir else Path("out") / Path(args.session).resolve().name
    result = run_batch(args.session, args.calibration, out, config, workers=args.workers,
                       scheduler=args.scheduler, marker_sets=args.label or (),
                       marker_set_files=args.marker_set or (), say=say)
    s = result.summary
    counts = ", ".join(f"{n} {k}" for k, n in s["status"].value_counts().items())
    print(f"{len(s)} folders of {args.session}: {counts} ({time.perf_counter() - t0:.1f} s)")
    for _, row in s[s["status"].isin(["failed", "not a take"])].iterrows():
        print(f"  {row['take']}: {row['status']}: {row['reason']}")
    for path in result.files.values():
        print(f"wrote {path}")
    return 1 if result.failed else 0


def register(sub) -> None:
    """Add ``batch`` to ``mocap``'s subparsers ``sub``."""
    from studio.runs import MARKER_SETS

    p = sub.add_parser("batch", help="run every take of a session folder (restartable: finished takes "
                       "are skipped), with one summary table")
    p.add_argument("session", help="session folder: one take folder, image folder or video folder per take")
    p.add_argument("--calibration", required=True, metavar="FILE",
                   help="calibration file (calibration.toml) of every take")
    p.add_argument("--out-dir", default=None, dest="out_dir", metavar="DIR",
                   help="output folder: DIR/<take>/ and DIR/summary.md, summary.csv "
                   "(default out/<session name>)")
    add_scheduler(p, "the takes")
    p.add_argument("--label", action="append", choices=MARKER_SETS, default=None,
                   help="label this marker set's tracks (repeat for several)")
    p.add_argument("--marker-set", action="append", default=None, metavar="FILE", dest="marker_set",
                   help="label tracks with a marker-set file (TOML; repeat for several)")
    add_common(p)
    p.set_defaults(func=cmd_batch)
