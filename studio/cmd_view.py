"""``mocap view FILE.rrd``: open a recording in the Rerun viewer, or say how to.

The viewer is rerun's own ``rerun`` executable: the one on ``PATH``, else the one
the rerun-sdk wheel bundles (``rerun_cli``, what ``python -m rerun`` runs), else
``RERUN_CLI_PATH``. Without a display (no ``DISPLAY`` or ``WAYLAND_DISPLAY`` on
Linux) the native viewer cannot open: ``--web`` serves the web viewer instead.

The viewer collects anonymous usage data unless told not to. It runs here with
``CI`` set (:data:`NO_ANALYTICS_ENV`): rerun 0.41's analytics pipeline
(``re_analytics``) starts nothing when ``CI`` is set, whatever its value, unless
``FORCE_RERUN_ANALYTICS`` forces it on, which is removed from the viewer's
environment. ``rerun analytics disable`` turns analytics off for every use of rerun
on the machine. With ``--web`` the viewer itself runs in the browser (WebAssembly
served by the local ``rerun``), out of reach of the environment: rerun 0.41's web
viewer is built with analytics and has no opt-out, so ``mocap view --web`` says so.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

from mocap.errors import MocapError

__all__ = ["NO_ANALYTICS_ENV", "RRD_MAGIC", "NotARecordingError", "check_rrd", "cmd_view", "find_viewer",
           "register", "viewer_command", "viewer_env"]

RRD_MAGIC = b"RRF"
"""First bytes of an ``.rrd`` file (``RRF2`` for rerun 0.23 and later)."""

NO_ANALYTICS_ENV = {"CI": "1"}
"""Set in the viewer's environment: rerun 0.41 sends no analytics when ``CI`` is set."""

_FORCE_ANALYTICS = "FORCE_RERUN_ANALYTICS"  # turns rerun's analytics on even with CI set

WEB_ANALYTICS_NOTE = ("mocap: note: the web viewer runs in your browser, and rerun's web viewer sends "
                      "anonymous usage data to Rerun (tel.rerun.io) with no switch to turn it off; "
                      "use the native viewer (without --web) on a machine with a display to avoid it")

INSTALL_HINT = ("install the viewer with `pip install 'rerun-sdk==0.41.*'` (it bundles the `rerun` "
                "executable) or `cargo install rerun-cli --locked --version 0.41.0`, then run "
                "`rerun {path}`")


class NotARecordingError(MocapError):
    """A file given as a recording is not an ``.rrd`` file."""


def check_rrd(path: str | os.PathLike) -> Path:
    """Check that ``path`` is an existing Rerun recording; return it as a Path.

    Raises
    ------
    FileNotFoundError
        If it does not exist or is a folder.
    NotARecordingError
        If it does not start with the ``.rrd`` magic bytes.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"recording not found: {path}")
    if not path.is_file():
        raise FileNotFoundError(f"recording is not a file: {path}")
    with path.open("rb") as fh:
        head = fh.read(len(RRD_MAGIC))
    if head != RRD_MAGIC:
        raise NotARecordingError(f"{path} is not a Rerun recording (.rrd): it starts with {head!r}, "
                                 f"not {RRD_MAGIC!r}")
    return path


def find_viewer() -> str | None:
    """The path of the ``rerun`` viewer executable, or None where none is installed."""
    exe = shutil.which("rerun")
    if exe:
        return exe
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        bundled = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if bundled.is_file() and os.access(bundled, os.X_OK):
            return str(bundled)
    env = os.environ.get("RERUN_CLI_PATH")
    if env and Path(env).is_file():
        return env
    return None


def has_display() -> bool:
    """Whether a native window can open (always True off Linux)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_command(viewer: str, path: Path, web: bool = False) -> list[str]:
    """The command line that opens ``path`` in ``viewer`` (the web viewer with ``web``)."""
    return [viewer, *(["--serve-web"] if web else []), str(path)]


def viewer_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """The viewer's environment: ``base`` (default ``os.environ``) with rerun's analytics off."""
    env = dict(os.environ if base is None else base)
    env.pop(_FORCE_ANALYTICS, None)
    env.update(NO_ANALYTICS_ENV)
    return env


def _launch(command: list[str]) -> int:
    """Run the viewer, without analytics, until it is closed; its exit status."""
    return subprocess.call(command, env=viewer_env())


def cmd_view(args: argparse.Namespace) -> int:
    """Open ``args.file`` in the viewer; 1 (with instructions) where it cannot be opened."""
    path = check_rrd(args.file)
    viewer = find_viewer()
    if viewer is None:
        print(f"mocap: no Rerun viewer installed; {INSTALL_HINT.format(path=path)}", file=sys.stderr)
        return 1
    if not args.web and not has_display():
        print(f"mocap: no display to open the viewer on; run `mocap view {path} --web` to serve the "
              f"web viewer (then open the address it prints), or copy the file to a machine with a "
              f"display and run `rerun {path}` there", file=sys.stderr)
        return 1
    command = viewer_command(viewer, path, args.web)
    if args.web:
        print(WEB_ANALYTICS_NOTE, file=sys.stderr)
    print("opening " + " ".join(command))
    return _launch(command)


def register(sub) -> None:
    """Add ``mocap view`` to the subparsers of ``mocap``."""
    v = sub.add_parser("view", help="open a recording (.rrd) in the Rerun viewer")
    v.add_argument("file", help="recording to open (.rrd)")
    v.add_argument("--web", action="store_true",
                   help="serve the web viewer over HTTP instead of opening a window")
    v.set_defaults(func=cmd_view)
