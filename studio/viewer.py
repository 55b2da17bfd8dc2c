"""The Rerun viewer executable: finding it, its command lines, and driving it headless.

The viewer is rerun's own ``rerun`` executable (:func:`find_viewer`): the one on
``PATH``, else the one the rerun-sdk wheel bundles (``rerun_cli``, what ``python -m
rerun`` runs), else ``RERUN_CLI_PATH``. ``mocap view`` (:mod:`studio.cmd_view`) builds
its command lines here:

- :func:`viewer_command`: the native viewer, or the web viewer (``--serve-web``). Its
  servers (the web viewer's HTTP server and the gRPC server that serves the
  recording; the native viewer runs one too, for SDKs to log to) listen on ``bind``,
  the loopback (:data:`DEFAULT_BIND`) unless asked otherwise: rerun's own default,
  0.0.0.0, is every interface, and the viewer has no password.
  :func:`resolve_renderer` picks WebGL for the web viewer where this machine has no
  display (the browser is then a headless or a remote one, and the web viewer's
  WebGPU renderer crashes in headless browsers).
- :func:`take_screenshot`: a PNG of the viewer, with no window and no user. rerun
  0.41's viewer runs headless (``rerun --headless``: no display or Xvfb needed, but a
  Vulkan or Metal graphics driver; on Linux without a GPU, Mesa's software Vulkan,
  package ``mesa-vulkan-drivers``, does). It is driven through rerun-sdk's
  ``ViewerClient``: the picture is taken once the recording has loaded, paused at its
  last frame, and again until two in a row are the same (``rerun --screenshot-to``
  takes it 10 frames after start, loaded or not).

The viewer collects anonymous usage data unless told not to. It runs here with
``CI`` set (:data:`NO_ANALYTICS_ENV`, :func:`viewer_env`): rerun 0.41's analytics
pipeline (``re_analytics``) starts nothing when ``CI`` is set, whatever its value,
unless ``FORCE_RERUN_ANALYTICS`` forces it on, which is removed from the viewer's
environment. ``rerun analytics disable`` turns analytics off for every use of rerun
on the machine.
"""

from __future__ import annotations

import contextlib
import importlib.util
import ipaddress
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mocap.errors import MocapError

__all__ = ["DEFAULT_BIND", "DEFAULT_SCREENSHOT_SIZE", "INSTALL_HINT", "NATIVE_RENDERERS", "NO_ANALYTICS_ENV",
           "RENDERERS", "RRD_MAGIC", "SCREENSHOT_TIMEOUT_S", "WEB_RENDERERS", "NotARecordingError",
           "ViewOptionError", "ViewerError", "check_bind", "check_port", "check_rrd", "find_viewer",
           "has_display", "parse_size", "resolve_renderer", "screenshot_command", "take_screenshot",
           "viewer_command", "viewer_env"]

RRD_MAGIC = b"RRF"
"""First bytes of an ``.rrd`` file (``RRF2`` for rerun 0.23 and later)."""

NO_ANALYTICS_ENV = {"CI": "1"}
"""Set in the viewer's environment: rerun 0.41 sends no analytics when ``CI`` is set."""

DEFAULT_BIND = "127.0.0.1"
"""Address the viewer's servers listen on unless ``--bind`` says otherwise: this machine only."""

WEB_RENDERERS = ("webgl", "webgpu")
"""``--renderer`` values of the web viewer."""

NATIVE_RENDERERS = ("vulkan", "gl", "metal")
"""``--renderer`` values of the native viewer (rerun 0.41; vulkan and gl on Linux and Windows)."""

RENDERERS = ("auto", *WEB_RENDERERS, *NATIVE_RENDERERS)

DEFAULT_SCREENSHOT_SIZE = (1600, 1000)
"""Width and height of a screenshot, pixels."""

SCREENSHOT_TIMEOUT_S = 120.0
"""Seconds the headless viewer gets to load and render a recording."""

_POSIX = os.name == "posix"
_SETTLE_SHOTS = 12  # pictures taken at most until two in a row are the same
_FORCE_ANALYTICS = "FORCE_RERUN_ANALYTICS"  # turns rerun's analytics on even with CI set
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")

INSTALL_HINT = ("install the viewer with `pip install 'rerun-sdk==0.41.*'` (it bundles the `rerun` "
                "executable) or `cargo install rerun-cli --locked --version 0.41.0`, then run "
                "`rerun {path}`")


class NotARecordingError(MocapError):
    """A file given as a recording is not an ``.rrd`` file."""


class ViewOptionError(MocapError):
    """An option of ``mocap view`` is out of range (an address, a port, a size, a renderer)."""


class ViewerError(MocapError):
    """The viewer cannot run here: none installed, no display, or no graphics driver it can use."""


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


def check_bind(bind: str) -> str:
    """``bind`` if it is an IP address (rerun takes no host names), else :class:`ViewOptionError`."""
    try:
        return str(ipaddress.ip_address(str(bind).strip("[]")))
    except ValueError:
        raise ViewOptionError(f"--bind must be an IP address such as 127.0.0.1, ::1 or 0.0.0.0 "
                              f"(rerun takes no host names), got {bind!r}") from None


def check_port(value: int | str | None, option: str = "--port", auto: str | None = None) -> int | str | None:
    """A port number from 1 to 65535 (or None: rerun's default; or the word ``auto``), checked.

    Parameters
    ----------
    value : int, str or None
    option : str
        The option's name, for the message.
    auto : str or None
        A value passed through as is: ``"auto"`` (rerun's free port) for ``--port``,
        ``"0"`` (a random port) for ``--web-port``.

    Raises
    ------
    ViewOptionError
        If it is neither.
    """
    if value is None:
        return None
    if auto is not None and str(value) == auto:
        return auto if auto != "0" else 0
    try:
        port = int(str(value))
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        also = f" or {auto}" if auto is not None else ""
        raise ViewOptionError(f"{option} must be a port number from 1 to 65535{also}, got {value!r}")
    return port


def parse_size(text: str | tuple[int, int]) -> tuple[int, int]:
    """``"1600x1000"`` (or a pair) -> (1600, 1000): a screenshot's width and height, 100 to 10000 each."""
    parts = text if isinstance(text, tuple) else tuple(re.split(r"[x×,]", str(text).strip().lower()))
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        w = h = -1
    if not (100 <= min(w, h) and max(w, h) <= 10_000):
        raise ViewOptionError(f"--screenshot-size must be WIDTHxHEIGHT with each from 100 to 10000, "
                              f"such as 1600x1000, got {text!r}")
    return w, h


def resolve_renderer(renderer: str | None, web: bool, display: bool) -> str | None:
    """The ``--renderer`` to give rerun (None: rerun's choice).

    ``auto`` is WebGL for the web viewer where this machine has no display (the
    browser is a headless or a remote one; WebGPU crashes headless browsers), else
    rerun's choice (the web viewer picks WebGPU where the browser has it, else WebGL).

    Raises
    ------
    ViewOptionError
        If the renderer is unknown or belongs to the other kind of viewer.
    """
    renderer = "auto" if renderer is None else str(renderer).lower()
    if renderer == "auto":
        return "webgl" if web and not display else None
    allowed = WEB_RENDERERS if web else NATIVE_RENDERERS
    if renderer not in allowed:
        kind = "the web viewer (--web)" if web else "the native viewer"
        raise ViewOptionError(f"--renderer for {kind} must be auto or one of {', '.join(allowed)}, "
                              f"got {renderer!r}")
    return renderer


def viewer_command(viewer: str, path: Path, web: bool = False, *, bind: str = DEFAULT_BIND,
                   port: int | str | None = None, web_port: int | None = None,
                   renderer: str | None = None) -> list[str]:
    """The command line that opens ``path`` in ``viewer`` (the web viewer with ``web``).

    Parameters
    ----------
    viewer : str
        The ``rerun`` executable.
    path : Path
        The recording.
    web : bool
        Serve the web viewer over HTTP instead of opening a window.
    bind : str
        IP address both servers listen on (default the loopback, 127.0.0.1).
    port : int, "auto" or None
        gRPC port (None: rerun's default, 9876).
    web_port : int or None
        HTTP port of the web viewer, 0 for a random one (None: rerun's default, 9090).
    renderer : str or None
        ``--renderer`` (see :func:`resolve_renderer`; None: rerun's choice).

    Raises
    ------
    ViewOptionError
        If an address, port or renderer is invalid, or ``web_port`` is given without ``web``.
    """
    bind = check_bind(bind)
    port = check_port(port, "--port", auto="auto")
    web_port = check_port(web_port, "--web-port", auto="0")
    if web_port is not None and not web:
        raise ViewOptionError("--web-port is the web viewer's: it needs --web")
    if web_port and port is not None and port == web_port:
        raise ViewOptionError(f"--port and --web-port must differ, both are {port}")
    if renderer is not None and renderer not in (WEB_RENDERERS if web else NATIVE_RENDERERS):
        kind = "the web viewer (--web)" if web else "the native viewer"
        raise ViewOptionError(f"--renderer for {kind} must be one of "
                              f"{', '.join(WEB_RENDERERS if web else NATIVE_RENDERERS)}, got {renderer!r}")
    command = [viewer, *(["--serve-web"] if web else []), "--bind", bind]
    if port is not None:
        command += ["--port", str(port)]
    if web_port is not None:
        command += ["--web-viewer-port", str(web_port)]
    if renderer is not None:
        command += ["--renderer", renderer]
    return [*command, str(path)]


def screenshot_command(viewer: str, path: Path, port: int,
                       size: tuple[int, int] = DEFAULT_SCREENSHOT_SIZE) -> list[str]:
    """The command line of the headless viewer that :func:`take_screenshot` drives.

    It opens ``path`` in a window of ``size`` pixels that is never shown, and serves
    its gRPC control port ``port`` on the loopback only.
    """
    w, h = parse_size(size)
    return [viewer, "--headless", "--bind", DEFAULT_BIND, "--port", str(int(port)), "--hide-welcome-screen",
            "--window-size", f"{w}x{h}", str(path)]


def viewer_env(base: dict[str, str] | None = None, quiet: bool = False) -> dict[str, str]:
    """The viewer's environment: ``base`` (default ``os.environ``) with rerun's analytics off.

    With ``quiet``, rerun logs only warnings and errors (``RUST_LOG=warn``) unless
    ``RUST_LOG`` is set already.
    """
    env = dict(os.environ if base is None else base)
    env.pop(_FORCE_ANALYTICS, None)
    env.update(NO_ANALYTICS_ENV)
    if quiet:
        env.setdefault("RUST_LOG", "warn")
    return env


def _failure(stderr: str, returncode: int | None) -> str:
    """The reason a viewer run failed, in a few words, from its stderr."""
    lines = [_ANSI.sub("", line).strip() for line in (stderr or "").splitlines()]
    for line in lines:
        m = re.search(r"panicked at '(.*)'", line) or re.search(r"panicked at .*?:\s*(.+)$", line)
        if m:
            return m.group(1)[:300]
    errors = [line for line in lines if line.startswith("Error:") or " ERROR " in f" {line} "]
    if errors:
        return errors[-1].split("Error:", 1)[-1].strip()[:300]
    return f"exit status {returncode}" if returncode is not None else "no answer"


def _free_port() -> int:
    """A TCP port of the loopback that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((DEFAULT_BIND, 0))
        return s.getsockname()[1]


def _signal(proc: subprocess.Popen, sig: int) -> None:
    """Send ``sig`` to ``proc`` and, on POSIX, to the processes it started (its own process group)."""
    if _POSIX:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
    elif proc.poll() is None:
        proc.send_signal(sig)


def _stop(proc: subprocess.Popen) -> None:
    """Stop a viewer this process started (SIGTERM, then SIGKILL after 10 s), and its children.

    The ``rerun`` on ``PATH`` may be rerun-sdk's Python launcher, which runs the viewer
    as a child of its own: the viewer runs in a process group of its own, which is
    signalled whole.
    """
    _signal(proc, signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        _signal(proc, signal.SIGKILL if _POSIX else signal.SIGTERM)
        proc.wait()


def _shoot(proc: subprocess.Popen, port: int, deadline: float) -> bytes | None:
    """Drive the headless viewer ``proc``: wait for the recording, pause at its last frame, take a PNG.

    None if the viewer exits first. The picture is taken again until two in a row are
    the same (at most :data:`_SETTLE_SHOTS`), so that it shows the data, not the loading.
    """
    from rerun.experimental import ViewerClient

    def waited() -> bool:
        if proc.poll() is not None:
            return False
        if time.monotonic() > deadline:
            raise TimeoutError
        time.sleep(0.1)
        return True

    client = None
    while client is None:
        try:
            client = ViewerClient(f"rerun+http://{DEFAULT_BIND}:{port}/proxy")
            state = client.get_state()
        except ConnectionError:
            client = None
            if not waited():
                return None
    while not state.recordings or state.loading:
        if not waited():
            return None
        state = client.get_state()
    rec = next((r for r in state.recordings if r.store_id == state.active_recording), state.recordings[0])
    frames = next((t for t in rec.timelines if t.name == "frame" and t.end is not None), None)
    if frames is not None:
        client.set_time("frame", sequence=frames.end, play_state="paused")
    else:
        client.set_time(play_state="paused")
    png, previous = b"", None
    for _ in range(_SETTLE_SHOTS):
        png = client.take_screenshot()
        if png == previous or time.monotonic() > deadline:
            break
        previous = png
    return png


def take_screenshot(path: str | os.PathLike, out: str | os.PathLike,
                    size: tuple[int, int] = DEFAULT_SCREENSHOT_SIZE, viewer: str | None = None,
                    timeout: float = SCREENSHOT_TIMEOUT_S) -> Path:
    """Render a recording with the Rerun viewer, headless, into a PNG (written atomically).

    The viewer runs without a window (``rerun --headless``; no display needed),
    listening on the loopback only; rerun-sdk's ``ViewerClient`` waits until the
    recording has loaded, pauses it at its last frame and takes the picture.

    Parameters
    ----------
    path : path
        The recording (checked with :func:`check_rrd`).
    out : path
        The PNG to write (must end in ``.png``).
    size : (int, int)
        The viewer's window and the picture, pixels.
    viewer : str or None
        The ``rerun`` executable (None: :func:`find_viewer`).
    timeout : float
        Seconds before the viewer is stopped.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ViewerError
        If no viewer is installed, or it could not render (no graphics driver it can
        use headless, a crash, the timeout); the message gives rerun's reason.
    ViewOptionError
        If ``out`` does not end in ``.png`` or ``size`` is out of range.
    """
    from mocap.files import write_atomic

    path, out = check_rrd(path), Path(out)
    if out.suffix.lower() != ".png":
        raise ViewOptionError(f"--screenshot-to must name a .png file, got {out}")
    size = parse_size(size)
    viewer = viewer or find_viewer()
    if viewer is None:
        raise ViewerError(f"no Rerun viewer installed; {INSTALL_HINT.format(path=path)}")
    env = viewer_env()
    env["RUST_LOG"] = "error"  # rerun draws its log's warnings as notices over the picture
    port = _free_port()
    command = screenshot_command(viewer, path.resolve(), port, size)
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(command, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, start_new_session=_POSIX)
        try:
            png = _shoot(proc, port, time.monotonic() + timeout)
        except TimeoutError:
            raise ViewerError(f"the Rerun viewer took more than {timeout:g} s to render {path} headless "
                              f"and was stopped") from None
        except (ConnectionError, RuntimeError) as e:  # the viewer went away, or refused a request
            proc.poll()
            png, reason = None, str(e)
        else:
            reason = None
        finally:
            _stop(proc)
        if not png:
            err.seek(0)
            log = err.read().decode("utf-8", "replace")
            reason = _failure(log, proc.returncode) if reason is None or "panicked" in log else reason
            raise ViewerError(f"the Rerun viewer could not render {path} without a window ({reason}); it "
                              f"needs a Vulkan or Metal graphics driver (on Linux without a GPU, Mesa's "
                              f"software Vulkan: package mesa-vulkan-drivers)")
    write_atomic(out, png)
    return out
