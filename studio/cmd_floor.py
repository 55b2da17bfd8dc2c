"""``mocap floor CALIBRATION LFRAME_TAKE --out FILE``: move a calibration's world onto the floor.

A separate floor step, as studios do it: the wand calibration is made first
(``mocap calibrate ... --no-floor``, or an earlier calibration), then the
operator lays the L-frame on the floor and records a short take of it. Its
blobs are detected (the run config's estimator, or ``--estimator``), the
L-frame's markers are triangulated with the calibration and identified by
their distances (:func:`calib.floor.align_to_floor`), and every camera is
re-expressed in the floor's frame: origin at the L-frame's corner, x along its
long arm, z up. The new calibration is written atomically; ``--out`` may be
the calibration read.

The L-frame's geometry is the take's manifest's (a simulated take), else
``--lframe-xy`` and ``--lframe-height``; its frames are the manifest's L-frame
segment, else ``--frames``, else every frame of the take.

With ``--board board.toml`` the take shows a calibration board lying still,
face up, on the floor instead (``--frames``, else every frame):
:func:`calib.board_floor.board_floor` fits its pose to every camera's corners;
the world's origin is under the board's origin, x along its columns, z up, the
printed face ``--board-thickness`` above the floor.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from studio.args import add_common, frame_range, xy_points
from studio.cmd_calibrate import _thickness

__all__ = ["cmd_floor", "floor_from_take", "register"]


def floor_from_take(rig, take, detections, lframe, frames, config):
    """The rig moved onto the floor found in an L-frame take's detections.

    Parameters
    ----------
    rig : calib.Rig
        The calibration (any world frame); it may have cameras the take has not.
    take : Take
        The L-frame take (its cameras must all be in ``rig``).
    detections : pandas.DataFrame
        The take's detections (``frame``, ``camera``, ``x``, ``y``, px).
    lframe : calib.floor.LFrame
    frames : sequence of int
        The L-frame's (static) frames.
    config : studio.config.RunConfig
        ``[calibration]`` ``floor_scale_tolerance`` and ``floor_tol_px``.

    Returns
    -------
    rig : calib.Rig
        Every camera of ``rig`` in the floor's frame, ``[metadata]`` with the new ``floor``.
    result : calib.floor.FloorResult

    Raises
    ------
    calib.floor.FloorError
        No L-frame found (with the frames looked in and the blobs seen per
        camera), or one that does not fit.
    """
    from calib import Rig
    from calib.floor import FloorError, align_to_floor, transform_rig
    from studio.inputs import rig_for_take

    sub = rig_for_take(rig, list(take.cameras), "the calibration", take.path)
    det = detections[detections["frame"].isin(list(frames))]
    by_frame = {f: g for f, g in det.groupby("frame")}
    frames_blobs = []
    for f in frames:
        g = by_frame.get(f)
        frames_blobs.append([np.zeros((0, 2)) if g is None else
                             g.loc[g["camera"] == c.name, ["x", "y"]].to_numpy(float) for c in sub])
    opt = config.calibration
    try:
        _, res = align_to_floor(sub, frames_blobs, lframe, scale_tolerance=opt.floor_scale_tolerance,
                                tol_px=opt.floor_tol_px)
    except FloorError as e:
        seen = ", ".join(f"{c.name} {np.median([len(b[k]) for b in frames_blobs]):g}"
                         for k, c in enumerate(sub))
        raise FloorError(f"{e}; looked for in {len(frames)} frames ({frames[0]}-{frames[-1]}) of "
                         f"{take.path}, blobs seen per camera (median a frame): {seen}; the L-frame has "
                         f"{len(lframe.markers)} markers") from None
    moved = transform_rig(rig, res.floor_from_world)
    meta = dict(rig.metadata)
    meta["floor"] = dict(res.summary(), take=str(take.path), frames=len(frames),
                         date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    return Rig(moved.cameras, metadata=meta), res


def _board_floor(args: argparse.Namespace, say) -> int:
    """The floor from a board lying on it: corners of the take's frames, one pose, the moved rig."""
    from calib import Rig, board_corners, read_calibration
    from calib.board_files import read_board
    from calib.board_floor import board_floor
    from studio import inputs

    t0 = time.perf_counter()
    spec = read_board(args.board)
    rig = read_calibration(args.calibration)
    take = inputs.open_input(args.take, "floor take")
    inputs.rig_for_take(rig, list(take.cameras), f"calibration {args.calibration}", take.path)
    frames = [f for f in take.frames if args.frames is None or int(f) in args.frames]
    if not frames:
        raise inputs.RunInputError(f"--frames {args.frames.start}:{args.frames.stop}: no such frames in "
                                   f"{take.path} (frames {take.frames[0]}-{take.frames[-1]})")
    say(f"finding the board in {len(frames)} frames x {len(take.cameras)} cameras of {take.path}")

    def grey(img):
        return img if img.dtype == np.uint8 else (img >> 8).astype(np.uint8)

    images = {c: [grey(take.image(c, f)) for f in frames] for c in take.cameras}
    corners = board_corners(images, spec.board, inverted=spec.inverted)
    moved, fl = board_floor(rig, corners, spec.board, thickness_m=args.board_thickness)
    meta = dict(rig.metadata)
    meta["floor"] = {"method": "board", "board": str(args.board), "take": str(take.path),
                     "frames": len(frames), "thickness_m": args.board_thickness,
                     "rms_px": {k: round(v, 4) for k, v in fl.rms_px.items()},
                     "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    Rig(moved.cameras, metadata=meta).save(args.out)
    print(f"wrote {args.out}: world moved onto the floor under the board in {len(frames)} frames of "
          f"{take.path}: {len(fl.rms_px)} cameras see it, RMS at most {max(fl.rms_px.values()):.3f} px, "
          f"lowest camera {min(fl.camera_heights_m.values()):.2f} m, {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_floor(args: argparse.Namespace) -> int:
    """Detect the L-frame take, find the floor, write the moved calibration, print the fit."""
    from calib import read_calibration
    from calib.floor import FloorError
    from detect.batch import detect_take_estimators
    from studio import inputs
    from studio.config import load_config
    from studio.pipeline import with_overrides

    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    if args.board:
        return _board_floor(args, say)
    t0 = time.perf_counter()
    config = with_overrides(load_config(args.config), detect={"estimator": args.estimator})
    rig = read_calibration(args.calibration)
    take = inputs.open_input(args.take, "L-frame take")
    inputs.rig_for_take(rig, list(take.cameras), f"calibration {args.calibration}", take.path)
    plan = inputs.calibration_plan(take, config, lframe_frames=args.frames, lframe_xy_m=args.lframe_xy,
                                   lframe_height_m=args.lframe_height)
    if plan.lframe is None:
        raise FloorError(f"the L-frame's geometry is unknown: {take.path} has none in its manifest; give "
                         "--lframe-xy x,y;x,y;... and --lframe-height (m)")
    frames = list(plan.lframe_frames or take.frames)
    missing = sorted(set(frames) - set(take.frames))
    if missing:
        raise inputs.RunInputError(f"--frames: frame(s) {missing[:5]} not in {take.path} (frames "
                                   f"{take.frames[0]}-{take.frames[-1]})")
    if args.detections:
        det = inputs.read_detections(args.detections, list(take.cameras), None, "L-frame detections")
    else:
        say(f"detecting {len(frames)} L-frame frames x {len(take.cameras)} cameras of {take.path} "
            f"({config.detect.estimator})")
        kw = config.detect.options().kwargs()
        est = kw.pop("estimator")
        det = detect_take_estimators(take, [est], frames=frames, workers=args.workers or 1, **kw)[est]
    moved, res = floor_from_take(rig, take, det, plan.lframe, frames, config)
    moved.save(args.out)
    T = res.floor_from_world
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1.0, 1.0)))
    print(f"wrote {args.out}: world moved onto the floor of the L-frame in {len(frames)} frames of "
          f"{take.path}: fit {res.fit_rms_mm:.2f} mm RMS, size ratio {res.scale:.5f}, lowest camera "
          f"{res.camera_heights_m.min():.2f} m (rotated {angle:.3f} deg, moved "
          f"{1e3 * np.linalg.norm(T[:3, 3]):.1f} mm), {time.perf_counter() - t0:.1f} s")
    err = 1e3 * (res.points - plan.lframe.markers)
    for k, (p, e) in enumerate(zip(res.points, err)):
        print(f"  L-frame marker {k}: ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m, residual "
              f"({e[0]:+.2f}, {e[1]:+.2f}, {e[2]:+.2f}) mm")
    for w in res.warnings:
        print(f"warning: {w}")
    return 0


def register(sub) -> None:
    """Add the ``floor`` subcommand to ``mocap``'s subparsers."""
    from detect import ESTIMATORS

    p = sub.add_parser("floor", help="move a calibration's world onto the floor from an L-frame take "
                       "(or a board lying on the floor)")
    p.add_argument("calibration", help="calibration file (.toml, or any format `mocap convert` reads)")
    p.add_argument("take", help="take of the L-frame lying on the floor (static)")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="calibration file to write (.toml); may be the calibration read")
    p.add_argument("--frames", type=frame_range, default=None, metavar="START:STOP",
                   help="the L-frame's frames (default: the take's L-frame segment, else every frame)")
    p.add_argument("--detections", default=None, metavar="FILE",
                   help="detections table of the take (.parquet); default: detect now")
    p.add_argument("--estimator", default=None, choices=ESTIMATORS,
                   help="centre estimator when detecting (default: the config's)")
    p.add_argument("--board", default=None, metavar="FILE",
                   help="board file: the take shows this board lying still, face up, on the floor "
                   "(instead of an L-frame)")
    p.add_argument("--board-thickness", type=_thickness, default=0.0, metavar="M",
                   help="with --board: height of the board's printed face above the floor, m")
    p.add_argument("--lframe-xy", type=xy_points, default=None,
                   help="L-frame marker positions on the floor, m: x,y;x,y;... (default: the manifest)")
    p.add_argument("--lframe-height", type=float, default=None,
                   help="height of the L-frame marker centres above the floor, m")
    add_common(p)
    p.set_defaults(func=cmd_floor)
