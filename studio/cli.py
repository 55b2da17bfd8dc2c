"""The ``mocap`` command line: thin subcommands that call library functions and print.

Errors in the input (a missing file, a bad value, a corrupt calibration) are
printed as one line, ``mocap: error: ...``, with exit status 2 and no traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

__all__ = ["main"]

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2 (argparse's own convention)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _print_table(df, floatfmt: str = "{:.2f}") -> None:
    """Print a DataFrame as a Markdown table (no extra dependency)."""
    cols = [df.index.name or ""] + [str(c) for c in df.columns]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("---" for _ in cols) + "|")
    for idx, row in df.iterrows():
        cells = [str(idx)] + [floatfmt.format(v) if isinstance(v, float) else str(v) for v in row]
        print("| " + " | ".join(cells) + " |")


# ---------------------------------------------------------------------- subcommands
def cmd_simulate(args) -> int:
    from datasets.simulate import simulate, summarise_truth

    t0 = time.perf_counter()
    take = simulate(args.scene, args.out, frames=args.frames, seed=args.seed,
                    overwrite=args.overwrite, progress=None if not args.quiet else False,
                    workers=args.workers)
    dt = time.perf_counter() - t0
    n_img = len(take) * len(take.cameras)
    print(f"wrote {take.path}: scene {args.scene}, {len(take.cameras)} cameras, "
          f"{len(take)} frames ({n_img} images) in {dt:.1f} s")
    _print_table(summarise_truth(take.truth2d, len(take)))
    return 0


def cmd_detect(args) -> int:
    import functools

    from datasets.takes import Progress, open_take
    from detect.batch import detect_take

    take = open_take(args.take)
    bar = Progress(f"detect {Path(args.take).name}", len(take), None if not args.quiet else False)
    t0 = time.perf_counter()
    threshold = args.threshold
    try:
        threshold = float(threshold)
    except ValueError:
        pass
    det = detect_take(take, args.estimator, threshold, workers=args.workers,
                      opener=functools.partial(open_take, args.take),
                      progress=lambda k, n: bar.update(k))
    bar.close()
    dt = time.perf_counter() - t0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    det.to_parquet(tmp)
    tmp.replace(out)
    n_img = len(take) * len(take.cameras)
    print(f"wrote {out}: {len(det)} detections in {n_img} images ({len(take.cameras)} cameras, "
          f"{len(take)} frames), estimator {args.estimator}, {dt:.1f} s")
    per_cam = det.groupby("camera", sort=False).agg(
        blobs_per_image=("x", lambda v: len(v) / len(take)),
        occluded_pct=("occluded", lambda v: 100 * v.mean()),
        border_pct=("border", lambda v: 100 * v.mean()),
        threshold_dn=("threshold", "median"))
    if len(per_cam):
        _print_table(per_cam)
    return 0


def cmd_info(args) -> int:
    from datasets.simulate import summarise_truth
    from datasets.takes import open_take

    take = open_take(args.take)
    print(f"{take.path}: {len(take.cameras)} cameras, {len(take)} frames, "
          f"scene {take.manifest.get('scene') or '(not simulated)'}, fps {take.fps}")
    if take.rig is not None:
        for cam in take.rig:
            hfov, _ = cam.fov_deg
            c = cam.center
            print(f"  {cam.name}: {cam.width}x{cam.height} px, f {cam.K[0, 0]:.1f} px, "
                  f"hfov {hfov:.1f} deg, centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) m")
    if take.truth2d is not None:
        _print_table(summarise_truth(take.truth2d, len(take)))
    return 0


def cmd_demo(args) -> int:
    from studio.config import load_config
    from studio.run_report import headline_table
    from studio.session import DemoPlan, run_demo

    config = load_config(args.config)
    if args.seed is not None:
        import dataclasses

        config = dataclasses.replace(config, run=dataclasses.replace(config.run, seed=args.seed))
    plan = DemoPlan(calibration_frames=args.calibration_frames, bar_frames=args.bar_frames,
                    walk_frames=args.frames, workers=args.workers)
    print("mocap demo: the default simulated studio (8 cameras, 1280 x 1024, 56 deg lenses, "
          "r = 4.5 m, h = 2.6 m), every stage against the simulator's truth")
    t0 = time.perf_counter()
    result = run_demo(args.out, plan, config, say=(lambda s: None) if args.quiet else print)
    print(f"\n{headline_table(result)}\n")
    print(f"total {time.perf_counter() - t0:.0f} s; wrote:")
    for name, path in result.files.items():
        print(f"  {name}: {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mocap`` (exposed for tests and docs)."""
    p = _Parser(prog="mocap", description="Optical motion capture: simulate, detect, calibrate, "
                "reconstruct and evaluate an 8-camera infrared studio.")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    d = sub.add_parser("demo", help="run the main job on the built-in simulated studio")
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.add_argument("--frames", type=_positive_int, default=60,
                   help="frames of the walking take (default 60)")
    d.add_argument("--calibration-frames", type=_positive_int, default=600,
                   help="wand frames of the calibration take (default 600)")
    d.add_argument("--bar-frames", type=_positive_int, default=30,
                   help="frames of the bar take, per set (bare, taped; default 30)")
    d.add_argument("--config", default=None, help="run config (TOML; see mocap config --default)")
    d.add_argument("--seed", type=int, default=None, help="random seed (default: the config's, 0)")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    d.add_argument("--workers", type=_positive_int, default=None,
                   help="rendering and detection processes (default: one per core)")
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("simulate", help="render a simulated take to a folder")
    s.add_argument("scene", choices=["study", "bar", "calibration", "walk"],
                   help="study: the study's 4 cross-ratio sets, one camera; bar: the bar in the "
                   "studio, bare and taped; calibration: wand then L-frame; walk: a walking "
                   "figure (real C3D motion) and rigid clusters")
    s.add_argument("--out", required=True, help="take folder to write")
    s.add_argument("--frames", type=_positive_int, default=None,
                   help="frames (study: images per set; bar: frames per set)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing take")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--workers", type=_positive_int, default=None,
                   help="rendering processes (default: one per core)")
    s.set_defaults(func=cmd_simulate)

    from detect import ESTIMATORS

    t = sub.add_parser("detect", help="find and locate the markers in every image of a take")
    t.add_argument("take", help="take folder, image folder or video")
    t.add_argument("--estimator", default="grey_com_bg", choices=ESTIMATORS,
                   help="centre estimator (default grey_com_bg)")
    t.add_argument("--threshold", default="iterative",
                   help="iterative (default), otsu, or a fixed value in DN")
    t.add_argument("--out", required=True, help="detections table to write (.parquet)")
    t.add_argument("--workers", type=_positive_int, default=None,
                   help="processes (default: one per core)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_detect)

    i = sub.add_parser("info", help="describe a take folder (cameras, frames, truth)")
    i.add_argument("take", help="take folder, image folder or video")
    i.set_defaults(func=cmd_info)

    # Commands kept in modules of their own, each adding its parser.
    from studio import cmd_calibrate, cmd_config, cmd_report, cmd_run, cmd_triangulate, cmd_view

    for module in (cmd_run, cmd_calibrate, cmd_triangulate, cmd_report, cmd_config, cmd_view):
        module.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mocap`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"mocap: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("mocap: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
