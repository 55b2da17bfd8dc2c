"""``mocap convert IN OUT``: one tool's calibration file as another's (anipose, caliscope; from Qualisys).

The input format is found from the file (``--from`` to force it), the output
format is ``--to``, or caliscope when OUT is called ``camera_array.toml``,
else anipose (the suite's own ``calibration.toml``). Formats and their
conventions: :mod:`calib.formats`. The output is written all or nothing
(:class:`studio.outputs.Outputs`); a bad input writes nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["cmd_convert", "output_format", "register"]


def output_format(out: Path, to: str | None) -> str:
    """The format to write ``out`` in: ``to``, or guessed from the name (see the module).

    Raises
    ------
    calib.RigFileError
        ``to`` unknown or read-only, or OUT named like a Qualisys file without ``--to``.
    """
    from calib.errors import RigFileError
    from calib.formats import format_name

    if to is not None:
        return format_name(to, writable=True)
    name = out.name.lower()
    if name.endswith((".qca", ".qca.txt", ".xml")):
        raise RigFileError(f"{out}: Qualisys .qca files are read, not written; write anipose "
                           "(calibration.toml) or caliscope (camera_array.toml)")
    return "caliscope" if name == "camera_array.toml" else "anipose"


def cmd_convert(args: argparse.Namespace) -> int:
    """Read ``args.input`` (format ``args.source`` or found), write ``args.output`` (``args.to``)."""
    from calib.formats import calibration_text, detect_format, format_name, read_calibration
    from studio.outputs import Outputs

    src, out = Path(args.input), Path(args.output)
    to = output_format(out, args.to)
    fmt = format_name(args.source) if args.source else detect_format(src)
    rig = read_calibration(src, fmt)
    with Outputs({"calibration": out}) as o:
        o.text("calibration", calibration_text(rig, to))
    print(f"{src} ({fmt}, {len(rig)} cameras: {', '.join(rig.names)}) -> {out} ({to})")
    return 0


def register(sub) -> None:
    """Add ``mocap convert`` to the subparsers of ``mocap``."""
    from calib.formats import FORMATS, WRITABLE_FORMATS

    c = sub.add_parser("convert", help="convert a calibration file between tools' formats "
                       f"(read: {', '.join(FORMATS)}; write: {', '.join(WRITABLE_FORMATS)})")
    c.add_argument("input", help="calibration file to read (.toml, camera_array.toml, .qca)")
    c.add_argument("output", help="calibration file to write")
    c.add_argument("--from", dest="source", default=None, metavar="FORMAT",
                   help=f"format of the input ({', '.join(FORMATS)}; default: from the file)")
    c.add_argument("--to", default=None, metavar="FORMAT",
                   help=f"format of the output ({', '.join(WRITABLE_FORMATS)}; default: caliscope "
                   "for a file named camera_array.toml, else anipose)")
    c.set_defaults(func=cmd_convert)
