"""The ``mocap`` command line: thin subcommands that call the library and print.

Each subcommand lives in a ``cmd_*`` module that adds its parser
(``register(sub)``) and calls one function of :mod:`studio.runs` (or the
library). Errors in the input (a missing file, a bad value, a corrupt
calibration, a folder that cannot be written: :class:`mocap.MocapError` and
:class:`OSError`) are printed as one line, ``mocap: error: ...``, with exit
status 2; ``-v`` adds the traceback. Any other exception is a bug in the suite
and shows its traceback. Ctrl-C and SIGTERM stop the run with nothing
half-written (status 130 and 143).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import traceback

from mocap import MocapError, __version__
from studio import (
    cmd_batch,
    cmd_calibrate,
    cmd_config,
    cmd_convert,
    cmd_demo,
    cmd_detect,
    cmd_floor,
    cmd_intrinsics,
    cmd_report,
    cmd_run,
    cmd_simulate,
    cmd_triangulate,
    cmd_view,
)

__all__ = ["EXIT_BAD_INPUT", "build_parser", "main"]

EXIT_BAD_INPUT = 2

_COMMANDS = (cmd_demo, cmd_simulate, cmd_detect, cmd_calibrate, cmd_triangulate, cmd_run, cmd_batch,
             cmd_report, cmd_config, cmd_view, cmd_convert, cmd_intrinsics, cmd_floor)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        kwargs["allow_abbrev"] = False  # --out is never read as --out-dir
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # one line, status 2 (argparse's own convention)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mocap`` (exposed for tests and docs)."""
    p = _Parser(prog="mocap", description="Optical motion capture: simulate, detect, calibrate, "
                "reconstruct and evaluate an 8-camera infrared studio.")
    p.add_argument("--version", action="version", version=f"mocap-suite {__version__}")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="log each step, and show the traceback of an error")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for module in _COMMANDS:
        module.register(sub)
    return p


class _Terminated(SystemExit):
    """SIGTERM, raised in the main thread so that every output set is discarded."""


def _on_sigterm(signum, frame) -> None:
    raise _Terminated(143)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mocap`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "quiet", False):  # progress lines when not on a terminal
        logging.getLogger("mocap.progress").setLevel(logging.INFO)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    previous = signal.getsignal(signal.SIGTERM)
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (a test runner's worker): leave it
        previous = None
    try:
        return args.func(args)
    except BrokenPipeError:  # the reader of our output went away (`mocap ... | head`): stop quietly
        import os

        try:
            out = sys.stdout.fileno()
        except (AttributeError, ValueError, OSError):  # not a real file (captured)
            return 141
        fd = os.open(os.devnull, os.O_WRONLY)  # so that the exit's flush of stdout fails no more
        os.dup2(fd, out)
        os.close(fd)
        return 141
    except (MocapError, OSError) as e:
        if args.verbose:
            traceback.print_exc()
        print(f"mocap: error: {_message(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("mocap: interrupted; nothing was written", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _message(e: BaseException) -> str:
    """One line for an input error: the suite's message, or the OS's with the file named."""
    if isinstance(e, OSError) and not isinstance(e, MocapError) and e.strerror and e.filename:
        return f"{e.filename}: {e.strerror}"
    return str(e) or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
