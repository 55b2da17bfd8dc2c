"""``mocap intrinsics IMAGES --board board.toml --out camera.toml``: a camera from board images.

IMAGES is a folder of images (``.jpg .jpeg .png .bmp .tif .tiff``, taken in
name order) or a video (up to ``--max-frames`` frames, evenly spaced).
:func:`calib.board_intrinsics.calibrate_intrinsics` fits the camera; the
one-camera calibration file is written, and beside it a Markdown report
``<out stem>_report.md`` (intrinsics with their standard deviations, RMS,
per-image RMS, rejected and skipped images, coverage).
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["cmd_intrinsics", "read_images", "register"]

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def read_images(path: Path, max_frames: int = 60) -> tuple[list, list[str]]:
    """Grey uint8 images of a folder or a video, and their names.

    Raises
    ------
    mocap.errors.MocapError
        No images, an unreadable image or video.
    """
    import cv2

    from mocap.errors import MocapError

    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
        if not files:
            raise MocapError(f"{path}: no images ({', '.join(_IMAGE_SUFFIXES)}) in this folder")
        images = []
        for p in files:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise MocapError(f"{p}: not a readable image")
            images.append(img)
        return images, [p.name for p in files]
    if not path.exists():
        raise MocapError(f"{path}: no such folder or video")
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    if n <= 0:
        cap.release()
        raise MocapError(f"{path}: not a readable video (nor a folder of images)")
    picks = sorted({int(round(i)) for i in (list(range(n)) if n <= max_frames else
                                             [k * (n - 1) / (max_frames - 1) for k in range(max_frames)])})
    images, names = [], []
    for k in picks:
        cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, frame = cap.read()
        if ok:
            images.append(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame)
            names.append(f"frame {k}")
    cap.release()
    if not images:
        raise MocapError(f"{path}: no frame of the video could be read")
    return images, names


def _report(args, names, cam, rep) -> str:
    keys = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    order = {"k1": 0, "k2": 1, "p1": 2, "p2": 3, "k3": 4}
    vals = [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]] + [cam.dist[order[k]] for k in keys[4:]]
    lines = ["# Intrinsics report", "", f"- images: {args.images} ({len(names)}); board file: {args.board}",
             f"- camera {cam.name}: {cam.size[0]} x {cam.size[1]} px",
             f"- reprojection RMS: {rep.rms_px:.4f} px over {len(rep.used)} images",
             f"- k3: {'adjusted' if rep.k3_free else 'held at 0'} (likelihood-ratio statistic "
             f"{rep.k3_test[0]:.2f}, p {rep.k3_test[1]:.3g})",
             f"- coverage: convex hull {100 * rep.hull_fraction:.0f} % of the image, "
             f"{rep.empty_cells} of 9 cells (3 x 3) empty", "",
             "| parameter | value | std |", "|---|---|---|"]
    lines += [f"| {k} | {v:.6g} | {rep.std.get(k, 0.0):.3g} |" for k, v in zip(keys, vals)]
    lines += ["", "| image | RMS (px) | window (px) |", "|---|---|---|"]
    lines += [f"| {names[k]} | {r:.4f} | {w} |" for k, r, w in
              zip(rep.used, rep.per_image_rms_px, rep.window_px)]
    if rep.rejected:
        lines += ["", "## Rejected (do not fit)", ""]
        lines += [f"- {names[k]}: RMS {r:.3f} px" for k, r in rep.rejected.items()]
    if rep.skipped:
        lines += ["", "## Board not found", ""]
        lines += [f"- {names[k]}" + (f": {rep.reasons[k]}" if k in rep.reasons else "")
                  for k in rep.skipped]
    if rep.warnings:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in rep.warnings]
    return "\n".join(lines) + "\n"


def cmd_intrinsics(args: argparse.Namespace) -> int:
    """Calibrate the camera of ``args.images``; write ``args.out`` and its report."""
    from calib.board_files import read_board
    from calib.board_intrinsics import calibrate_intrinsics
    from calib.formats import calibration_text
    from calib.rig import Rig
    from studio.outputs import Outputs

    spec = read_board(args.board)
    images, names = read_images(Path(args.images), args.max_frames)
    cam, rep = calibrate_intrinsics(images, spec.board, name=args.camera, k3=args.k3,
                                    inverted=True if spec.inverted else None)
    out = Path(args.out)
    report = out.with_name(f"{out.stem}_report.md")
    with Outputs({"calibration": out, "report": report}) as o:
        o.text("calibration", calibration_text(Rig([cam]), "anipose"))
        o.text("report", _report(args, names, cam, rep))
    print(f"wrote {out} and {report}: fx {cam.K[0, 0]:.2f} +- {rep.std['fx']:.2f} px, RMS "
          f"{rep.rms_px:.3f} px, {len(rep.used)} of {len(images)} images used, "
          f"{len(rep.rejected)} rejected")
    for w in rep.warnings:
        print(f"warning: {w}")
    return 0


def register(sub) -> None:
    """Add ``mocap intrinsics`` to the subparsers of ``mocap``."""
    p = sub.add_parser("intrinsics", help="one camera's intrinsics from images of a board")
    p.add_argument("images", help="folder of images of the board, or a video")
    p.add_argument("--board", required=True, metavar="FILE", help="board file (board.toml, or "
                   "caliscope's charuco.toml)")
    p.add_argument("--out", required=True, metavar="FILE", help="one-camera calibration file to write "
                   "(.toml); its report <name>_report.md is written beside it")
    p.add_argument("--camera", default="cam0", metavar="NAME", help="camera name (default cam0)")
    p.add_argument("--k3", choices=("auto", "fixed", "free"), default="auto",
                   help="sixth-order radial term: 'auto' (default: freed when a likelihood-ratio test "
                   "supports it), 'fixed' (at 0) or 'free' (OpenCV calibrateCamera's default model)")
    p.add_argument("--max-frames", type=int, default=60, help="frames taken from a video (evenly spaced)")
    p.set_defaults(func=cmd_intrinsics)
