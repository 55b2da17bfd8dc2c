"""``mocap demo``: the whole pipeline on the built-in simulated studio (:func:`studio.demo.run_demo`)."""

from __future__ import annotations

import argparse
import dataclasses
import time

from studio.args import add_common, positive_int

__all__ = ["cmd_demo", "register"]


def cmd_demo(args: argparse.Namespace) -> int:
    """Run the demo; print its headline table and the files written."""
    from studio.config import load_config
    from studio.demo import run_demo
    from studio.demo_report import headline_table
    from studio.demo_stages import DemoPlan

    config = load_config(args.config)
    if args.seed is not None:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, seed=args.seed))
    plan = DemoPlan(calibration_frames=args.calibration_frames, bar_frames=args.bar_frames,
                    walk_frames=args.frames, workers=args.workers)
    print("mocap demo: the default simulated studio (8 cameras, 1280 x 1024, 56 deg lenses, "
          "r = 4.5 m, h = 2.6 m), every stage against the simulator's truth")
    t0 = time.perf_counter()
    result = run_demo(args.out_dir, plan, config, say=(lambda s: None) if args.quiet else print,
                      progress=False if args.quiet else None)
    print(f"\n{headline_table(result)}\n")
    print(f"total {time.perf_counter() - t0:.0f} s; wrote:")
    for name, path in result.files.items():
        print(f"  {name}: {path}")
    return 0


def register(sub) -> None:
    """Add ``demo`` to ``mocap``'s subparsers ``sub``."""
    d = sub.add_parser("demo", help="run the main job on the built-in simulated studio")
    d.add_argument("--out-dir", default="out/demo", dest="out_dir", metavar="DIR",
                   help="output folder (default out/demo)")
    d.add_argument("--frames", type=positive_int, default=60,
                   help="frames of the walking take (default 60)")
    d.add_argument("--calibration-frames", type=positive_int, default=600,
                   help="wand frames of the calibration take (default 600)")
    d.add_argument("--bar-frames", type=positive_int, default=30,
                   help="frames of the bar take, per set (bare, taped; default 30)")
    d.add_argument("--seed", type=int, default=None, help="random seed (default: the config's, 0)")
    add_common(d)
    d.set_defaults(func=cmd_demo)
