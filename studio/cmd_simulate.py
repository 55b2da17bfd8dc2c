"""``mocap simulate SCENE --out-dir DIR`` and ``mocap info TAKE``: render a take to disk, describe one."""

from __future__ import annotations

import argparse
import time

from studio.args import add_common, positive_int
from studio.tables import plural as _plural

__all__ = ["cmd_info", "cmd_simulate", "register"]


def cmd_simulate(args: argparse.Namespace) -> int:
    """Render a scene to a take folder; print what was written and its truth's summary."""
    from datasets.simulate import simulate, summarise_truth
    from studio.tables import markdown_table

    t0 = time.perf_counter()
    take = simulate(args.scene, args.out_dir, frames=args.frames, seed=args.seed,
                    overwrite=args.overwrite, progress=None if not args.quiet else False,
                    workers=args.workers)
    dt = time.perf_counter() - t0
    n_img = len(take) * len(take.cameras)
    print(f"wrote {take.path}: scene {args.scene}, {_plural(len(take.cameras), 'camera')}, "
          f"{_plural(len(take), 'frame')} ({_plural(n_img, 'image')}) in {dt:.1f} s")
    print(markdown_table(summarise_truth(take.truth2d, len(take)), "{:.2f}"))
    return 0


def _image_format(take, name: str) -> str:
    """``W x H px, N-bit grey`` (or ``colour (read as grey)``) of one camera's images."""
    if hasattr(take, "image_format"):
        return str(take.image_format(name))
    img = take.image(name, take.frames[0])  # a take-like without formats: what it reads
    return f"{img.shape[1]} x {img.shape[0]} px, {img.dtype.itemsize * 8}-bit grey"


def cmd_info(args: argparse.Namespace) -> int:
    """Describe a take: cameras, frames and rate, image size, depth and colour, and its truth."""
    from datasets.simulate import summarise_truth
    from studio.inputs import open_input
    from studio.tables import markdown_table

    take = open_input(args.take)
    fps = "unknown" if take.fps is None else f"{take.fps:g}"
    print(f"{take.path}: {_plural(len(take.cameras), 'camera')}, {_plural(len(take), 'frame')}, "
          f"scene {take.manifest.get('scene') or '(not simulated)'}, fps {fps}")
    for name in take.cameras:
        line = f"  {name}: {_image_format(take, name)}"
        if take.rig is not None and name in take.rig:
            cam = take.rig[name]
            hfov, _ = cam.fov_deg
            c = cam.center
            line += (f", f {cam.K[0, 0]:.1f} px, hfov {hfov:.1f} deg, centre ({c[0]:.2f}, {c[1]:.2f}, "
                     f"{c[2]:.2f}) m")
        print(line)
    if take.truth2d is not None:
        print(markdown_table(summarise_truth(take.truth2d, len(take)), "{:.2f}"))
    return 0


def register(sub) -> None:
    """Add ``simulate`` and ``info`` to ``mocap``'s subparsers ``sub``."""
    s = sub.add_parser("simulate", help="render a simulated take to a folder")
    s.add_argument("scene", choices=["study", "bar", "calibration", "walk"],
                   help="study: the study's 4 cross-ratio sets, one camera; bar: the bar in the "
                   "studio, bare and taped; calibration: wand then L-frame; walk: a walking "
                   "figure (real C3D motion) and rigid clusters")
    s.add_argument("--out-dir", required=True, dest="out_dir", metavar="DIR", help="take folder to write")
    s.add_argument("--frames", type=positive_int, default=None,
                   help="frames (study: images per set; bar: frames per set)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing take")
    add_common(s, config=False)
    s.set_defaults(func=cmd_simulate)

    i = sub.add_parser("info", help="describe a take (cameras, frames and rate, image size, depth and "
                       "colour, truth)")
    i.add_argument("take", help="take folder, image folder or video")
    i.set_defaults(func=cmd_info)
