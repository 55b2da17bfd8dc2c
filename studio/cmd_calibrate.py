"""``mocap calibrate TAKE --out calibration.toml``: wand calibration of a take, floor from the L-frame.

With ``--board board.toml`` the take shows a calibration board (ChArUco or
chessboard) seen by several cameras at once instead: :func:`calib.calibrate_board`,
world = the board's frame where the most cameras see it (``--world-frame``), or
the floor under the board lying in ``--floor-frames`` (``--board-thickness``).
Its report, a certificate with figures (:mod:`calib.board_report`), is named
after ``--out``.
"""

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

    if args.board:
        return _calibrate_board(args, say)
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


class _Frames:
    """One camera's images of a take as a lazy sequence (position = index in ``take.frames``)."""

    def __init__(self, take, camera: str) -> None:
        self.take, self.camera = take, camera

    def __len__(self) -> int:
        return len(self.take.frames)

    def __getitem__(self, k: int):
        import numpy as np

        img = self.take.image(self.camera, self.take.frames[k])
        return img if img.dtype == np.uint8 else (img >> 8).astype(np.uint8)


def _thickness(text: str) -> float:
    """A board thickness >= 0, metres."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a thickness in metres, got {text!r}") from None
    if not 0.0 <= v < 0.5:
        raise argparse.ArgumentTypeError(f"board thickness must be in [0, 0.5) m, got {v}")
    return v


def _frame_indices(take, frames: range | None, what: str) -> tuple[int, ...]:
    """Positions in ``take.frames`` of the take frames in ``frames``."""
    if frames is None:
        return ()
    idx = tuple(k for k, f in enumerate(take.frames) if int(f) in frames)
    if not idx:
        from mocap.errors import MocapError

        raise MocapError(f"{what} {frames.start}:{frames.stop}: no such frames in the take (its frames "
                         f"run {take.frames[0]}-{take.frames[-1]})")
    return idx


def _calibrate_board(args: argparse.Namespace, say) -> int:
    """Board calibration of a take: corners of every image, :func:`calib.calibrate_board`, rig file."""
    from pathlib import Path

    from calib import board_corners, calibrate_board, read_calibration
    from calib.board_bundle import BoardCalibrationOptions
    from calib.board_files import read_board
    from calib.board_report import write_board_report
    from studio.config import load_config
    from studio.inputs import initial_cameras, open_input

    t0 = time.perf_counter()
    config = load_config(args.config)
    spec = read_board(args.board)
    take = open_input(args.take, "calibration take")
    cameras = (list(read_calibration(args.initial)) if args.initial
               else initial_cameras(take, focal_px=args.focal_px))
    floor = _frame_indices(take, args.floor_frames, "--floor-frames")
    world_frame = -1
    if args.world_frame is not None:
        world_frame = _frame_indices(take, range(args.world_frame, args.world_frame + 1),
                                     "--world-frame")[0]
    opt = BoardCalibrationOptions(world="floor" if floor else "board", floor_frames=floor,
                                  board_thickness_m=args.board_thickness, world_frame=world_frame)
    say(f"finding the board in {len(take.frames)} frames of {len(take.cameras)} cameras")
    corners = board_corners({c: _Frames(take, c) for c in take.cameras}, spec.board,
                            inverted=spec.inverted)
    rig, rep = calibrate_board(corners, spec.board, cameras, options=opt)
    out = Path(args.out)
    rig.save(out)
    report = write_board_report(rep, rig, spec.board, corners, out.with_name(f"{out.stem}_report.md"),
                                tolerances=config.certificate, board_file=str(args.board))
    print(f"wrote {out} and {report}: {len(rig)} cameras, {rep.frames_used} board frames, RMS at most "
          f"{max(rep.rms_px.values()):.3f} px, world: {rep.world}, {time.perf_counter() - t0:.1f} s")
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
    p.add_argument("--board", default=None, metavar="FILE",
                   help="board file (board.toml, or caliscope's charuco.toml): calibrate from a board "
                   "seen by several cameras instead of a wand")
    p.add_argument("--floor-frames", type=frame_range, default=None, metavar="START:STOP",
                   help="with --board: frames in which the board lies still, face up, on the floor; "
                   "world = the floor under it (z up, x along the board's columns)")
    p.add_argument("--board-thickness", type=_thickness, default=0.0, metavar="M",
                   help="with --floor-frames: height of the board's printed face above the floor, m")
    p.add_argument("--world-frame", type=int, default=None, metavar="FRAME",
                   help="with --board: the frame whose board is the world (default: the first frame "
                   "seen by the most cameras)")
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
