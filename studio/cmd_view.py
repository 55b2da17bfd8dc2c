"""``mocap view FILE.rrd``: open a recording in the Rerun viewer, serve it to a browser, or draw it.

Three ways to look at a recording (the viewer's command lines are in :mod:`studio.viewer`):

- ``mocap view FILE.rrd``: the native viewer, in a window. Without a display (no
  ``DISPLAY`` or ``WAYLAND_DISPLAY`` on Linux) it cannot open: the command says so in
  one line and exits with status 2 (as it does where no viewer is installed).
- ``mocap view FILE.rrd --web``: the web viewer, served over HTTP (``--web-port``,
  rerun's default 9090) with the recording behind rerun's gRPC server (``--port``,
  rerun's default 9876). Both listen on ``--bind``, 127.0.0.1 by default: this machine
  only; another address is allowed, with a note that anyone who reaches it can open
  the recording. Where this machine has no display, the viewer is told to use WebGL
  (``--renderer webgl``: the address rerun prints ends in ``renderer=webgl``), as its
  WebGPU renderer crashes in headless browsers.
- ``mocap view FILE.rrd --screenshot-to OUT.png``: a picture, with no window and no
  user: the viewer's own, rendered headless (:func:`studio.viewer.take_screenshot`),
  and where the viewer cannot render (no graphics driver it can use), a summary drawn
  with matplotlib (:mod:`studio.snapshot`: the 3D points and cameras), which needs
  nothing more. ``--screenshot-with viewer`` or ``summary`` asks for one only.

With ``--web`` the viewer itself runs in the browser (WebAssembly served by the local
``rerun``), out of reach of the environment that turns rerun's analytics off (see
:mod:`studio.viewer`): rerun 0.41's web viewer is built with analytics and has no
opt-out, so ``mocap view --web`` says so.

``--quiet`` silences this command's progress lines and the native viewer's log below
warnings (``RUST_LOG=warn``); with ``--web`` rerun's log stays, as it prints the
address to open.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import subprocess
import sys
from pathlib import Path

from studio.viewer import (  # re-exported: callers import them from here
    DEFAULT_BIND,
    DEFAULT_SCREENSHOT_SIZE,
    INSTALL_HINT,
    NO_ANALYTICS_ENV,
    RENDERERS,
    RRD_MAGIC,
    NotARecordingError,
    ViewerError,
    ViewOptionError,
    check_bind,
    check_port,
    check_rrd,
    find_viewer,
    has_display,
    parse_size,
    resolve_renderer,
    take_screenshot,
    viewer_command,
    viewer_env,
)

__all__ = ["NO_ANALYTICS_ENV", "RRD_MAGIC", "SCREENSHOT_METHODS", "WEB_ANALYTICS_NOTE", "NotARecordingError",
           "ViewOptionError", "ViewerError", "check_rrd", "cmd_view", "find_viewer", "has_display",
           "register", "take_screenshot", "viewer_command", "viewer_env"]

SCREENSHOT_METHODS = ("auto", "viewer", "summary")
"""``--screenshot-with``: the viewer's picture else the summary, only the viewer's, only the summary."""

WEB_ANALYTICS_NOTE = ("mocap: note: the web viewer runs in your browser, and rerun's web viewer sends "
                      "anonymous usage data to Rerun (tel.rerun.io) with no switch to turn it off; "
                      "use the native viewer (without --web) on a machine with a display to avoid it")


def _launch(command: list[str], env: dict[str, str] | None = None) -> int:
    """Run the viewer until it is closed, in ``env`` (default: this environment, analytics off)."""
    return subprocess.call(command, env=viewer_env(os.environ) if env is None else env)


def _screenshot(args: argparse.Namespace, path: Path) -> int:
    """``--screenshot-to``: the viewer's picture, or the matplotlib summary (``--screenshot-with``)."""
    out = Path(args.screenshot_to)
    if out.suffix.lower() != ".png":
        raise ViewOptionError(f"--screenshot-to must name a .png file, got {out}")
    size = parse_size(args.screenshot_size)
    method = args.screenshot_with or "auto"
    say = (lambda s: None) if args.quiet else print
    if method != "summary":
        viewer = find_viewer()
        if viewer is None and method == "viewer":
            raise ViewerError(f"no Rerun viewer installed; {INSTALL_HINT.format(path=path)}")
        if viewer is not None:
            say(f"rendering {path} with the Rerun viewer, headless")
            try:
                take_screenshot(path, out, size, viewer)
            except ViewerError as e:
                if method == "viewer":
                    raise
                print(f"mocap: note: {e}; drawing a summary with matplotlib instead", file=sys.stderr)
            else:
                print(f"wrote {out}: the Rerun viewer's picture of {path}")
                return 0
    from studio.snapshot import write_snapshot

    say(f"drawing {path} (3D points and cameras) with matplotlib")
    write_snapshot(path, out, size)
    print(f"wrote {out}: a summary of {path} (every frame's 3D points and the cameras)")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    """Open ``args.file`` in the viewer, serve it (``--web``) or draw it (``--screenshot-to``).

    Raises
    ------
    ViewerError
        If no viewer is installed, or there is no display for the native viewer
        (``mocap`` prints it as one line and exits with status 2).
    ViewOptionError
        If an option is out of range.
    """
    path = check_rrd(args.file)
    if args.screenshot_with is not None and args.screenshot_to is None:
        raise ViewOptionError("--screenshot-with chooses how --screenshot-to draws: it needs --screenshot-to")
    if args.screenshot_to is not None:
        return _screenshot(args, path)
    display = has_display()
    bind = check_bind(args.bind)
    web_port = check_port(args.web_port, "--web-port", auto="0")
    options = {"bind": bind, "port": args.port, "web_port": web_port,
               "renderer": resolve_renderer(args.renderer, args.web, display)}
    viewer_command("rerun", path, args.web, **options)  # the options checked before looking for a viewer
    viewer = find_viewer()
    if viewer is None:
        raise ViewerError(f"no Rerun viewer installed; {INSTALL_HINT.format(path=path)}")
    if not args.web and not display:
        raise ViewerError(f"no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are unset); "
                          f"run `mocap view {path} --web` to serve the web viewer, or `mocap view {path} "
                          f"--screenshot-to {path.with_suffix('.png').name}` for a picture")
    command = viewer_command(viewer, path, args.web, **options)
    if args.web:
        print(WEB_ANALYTICS_NOTE, file=sys.stderr)
    if not ipaddress.ip_address(bind).is_loopback:
        print(f"mocap: note: listening on {bind}: anyone who can reach this machine there can open the "
              f"recording (the viewer has no password)", file=sys.stderr)
    if not args.quiet:
        print("opening " + " ".join(command))
        if args.web:
            host = f"[{bind}]" if ":" in bind else bind
            where = (f"http://{host}:{9090 if web_port is None else web_port}" if web_port != 0
                     else f"a free port of {host}")
            renderer = options["renderer"] or "the browser decides"
            print(f"serving the web viewer on {where} (renderer: {renderer}); open the `connect at` "
                  f"address rerun prints; Ctrl-C stops it")
    if args.quiet and not args.web:
        return _launch(command, viewer_env(quiet=True))
    return _launch(command)


def register(sub) -> None:
    """Add ``mocap view`` to the subparsers of ``mocap``."""
    v = sub.add_parser("view", help="open a recording (.rrd) in the Rerun viewer, serve it to a browser "
                       "(--web) or draw it to a PNG (--screenshot-to)")
    v.add_argument("file", help="recording to open (.rrd)")
    mode = v.add_mutually_exclusive_group()
    mode.add_argument("--web", action="store_true",
                      help="serve the web viewer over HTTP instead of opening a window (needs no display)")
    mode.add_argument("--screenshot-to", metavar="FILE.png", default=None,
                      help="draw the recording into a PNG and exit, with no window and no user")
    v.add_argument("--screenshot-with", choices=SCREENSHOT_METHODS, default=None,
                   help="how --screenshot-to draws: auto (default) the Rerun viewer rendering headless "
                   "(it needs a Vulkan or Metal graphics driver), else a summary drawn with matplotlib; "
                   "viewer: only the viewer; summary: only the summary (3D points and cameras, no GPU)")
    v.add_argument("--screenshot-size", default="{}x{}".format(*DEFAULT_SCREENSHOT_SIZE),
                   metavar="WIDTHxHEIGHT", help="size of the screenshot, pixels (default %(default)s)")
    v.add_argument("--bind", default=DEFAULT_BIND, metavar="ADDRESS",
                   help="IP address the viewer's servers listen on (default %(default)s: this machine "
                   "only; 0.0.0.0 or a network address lets others open the recording, with no password)")
    v.add_argument("--port", default=None,
                   help="gRPC port the recording is served on (default rerun's, 9876; auto: a free one)")
    v.add_argument("--web-port", default=None,
                   help="HTTP port of the web viewer, with --web (default rerun's, 9090; 0: a free one)")
    v.add_argument("--renderer", choices=RENDERERS, default="auto",
                   help="graphics backend: with --web, webgl or webgpu; else vulkan, gl or metal "
                   "(default auto: WebGL for the web viewer where this machine has no display, as "
                   "WebGPU crashes headless browsers; else rerun's choice)")
    v.add_argument("--quiet", action="store_true", help="no progress output")
    v.set_defaults(func=cmd_view)
