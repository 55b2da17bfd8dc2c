"""The Rerun viewer's command lines, its servers bound to the loopback, and its headless screenshots.

The web viewer is started for real once, on free ports of the loopback, and stopped;
the headless viewer renders for real where the machine has a graphics driver it can
use (else that test is skipped, saying why).
"""

import os
import socket
import sys
import time
import urllib.request
from pathlib import Path

import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from datasets.rigs import default_studio
from studio import viewer
from studio.recording import write_recording

VIEWER = "/opt/rerun/bin/rerun"


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    pts = pd.DataFrame({"frame": [0, 0, 1, 1], "point": [0, 1, 0, 1], "x": [0.0, 0.3, 0.1, 0.3],
                        "y": [0.0, 0.1, 0.0, 0.1], "z": [1.0, 1.2, 1.0, 1.2], "track": [3, 4, 3, 4]})
    return write_recording(tmp_path_factory.mktemp("viewer") / "take.rrd", default_studio(2), fps=120.0,
                           points=pts)


def _not_blank(path, size):
    img = matplotlib.image.imread(path)
    assert img.shape[:2] == (size[1], size[0])
    rgb = np.round(255 * img[..., :3]).reshape(-1, 3).astype(int)
    assert rgb.std(axis=0).max() > 10  # not one flat colour
    assert len(np.unique(rgb, axis=0)) > 20


def test_viewer_commands_bind_the_loopback_unless_told(rrd):
    assert viewer.viewer_command(VIEWER, rrd) == [VIEWER, "--bind", "127.0.0.1", str(rrd)]
    command = viewer.viewer_command(VIEWER, rrd, web=True, bind="::", port="auto", web_port=0,
                                    renderer="webgpu")
    assert command == [VIEWER, "--serve-web", "--bind", "::", "--port", "auto", "--web-viewer-port", "0",
                       "--renderer", "webgpu", str(rrd)]
    with pytest.raises(viewer.ViewOptionError, match="--renderer for the native viewer .* got 'auto'"):
        viewer.viewer_command(VIEWER, rrd, renderer="auto")  # resolve_renderer first
    assert viewer.resolve_renderer("auto", web=True, display=False) == "webgl"
    assert viewer.resolve_renderer("auto", web=True, display=True) is None
    assert viewer.resolve_renderer("auto", web=False, display=False) is None
    assert viewer.check_bind("[::1]") == "::1" and viewer.parse_size("640x400") == (640, 400)


def test_the_viewer_environment(monkeypatch):
    monkeypatch.delenv("RUST_LOG", raising=False)
    assert viewer.viewer_env({"HOME": "/h", "FORCE_RERUN_ANALYTICS": "1"}) == {"HOME": "/h", "CI": "1"}
    assert viewer.viewer_env({"HOME": "/h"}, quiet=True) == {"HOME": "/h", "CI": "1", "RUST_LOG": "warn"}
    assert viewer.viewer_env({"RUST_LOG": "debug"}, quiet=True)["RUST_LOG"] == "debug"  # the user's wins


def test_the_headless_viewer_command_listens_on_the_loopback(rrd):
    command = viewer.screenshot_command(VIEWER, rrd, 45678, (640, 400))
    assert command == [VIEWER, "--headless", "--bind", "127.0.0.1", "--port", "45678",
                       "--hide-welcome-screen", "--window-size", "640x400", str(rrd)]


def _fake_viewer(tmp_path, body: str) -> str:
    exe = tmp_path / "rerun"
    exe.write_text("#!/bin/sh\n" + body + "\n")
    exe.chmod(0o755)
    return str(exe)


def _gone(pid: int, wait_s: float = 5.0) -> bool:
    """Whether process ``pid`` has ended (a zombie waiting for init counts as ended)."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        stat = Path(f"/proc/{pid}/stat")
        if stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z":
            return True
        time.sleep(0.1)
    return False


@pytest.mark.skipif(os.name != "posix", reason="a shell script stands in for the viewer")
def test_a_viewer_that_hangs_is_stopped_with_what_it_started(rrd, tmp_path):
    # like rerun-sdk's Python launcher (the `rerun` on PATH in a venv): the viewer is its child
    pids = tmp_path / "pids"
    exe = _fake_viewer(tmp_path, f"sleep 60 &\necho $$ $! > {pids}\nwait")
    t0 = time.monotonic()
    with pytest.raises(viewer.ViewerError, match="took more than 1.5 s"):
        viewer.take_screenshot(rrd, tmp_path / "shot.png", (400, 300), viewer=exe, timeout=1.5)
    assert time.monotonic() - t0 < 15
    launcher, child = map(int, pids.read_text().split())
    assert _gone(launcher) and _gone(child)
    assert not (tmp_path / "shot.png").exists()


def test_a_real_headless_viewer_screenshot(rrd, tmp_path):
    exe = viewer.find_viewer()
    if exe is None:
        pytest.skip("no rerun viewer installed")
    out = tmp_path / "shot.png"
    try:
        viewer.take_screenshot(rrd, out, (640, 400), viewer=exe)
    except viewer.ViewerError as e:
        if "render context" in str(e) or "graphics adapter" in str(e):
            pytest.skip(f"no graphics driver the viewer can use headless here: {e}")
        raise
    _not_blank(out, (640, 400))


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp* has them) listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:
                found.append(local.rsplit(":", 1)[0])
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp")
def test_a_real_web_viewer_listens_on_the_loopback_only(rrd, tmp_path):
    import subprocess

    exe = viewer.find_viewer()
    if exe is None:
        pytest.skip("no rerun viewer installed")
    grpc, web = _free_port(), _free_port()
    command = viewer.viewer_command(exe, rrd, web=True, port=grpc, web_port=web, renderer="webgl")
    log = tmp_path / "rerun.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(command, env=viewer.viewer_env(), stdout=fh, stderr=subprocess.STDOUT)
    try:
        deadline, page = time.monotonic() + 30, None
        while page is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).read()
            except OSError:
                time.sleep(0.2)
        assert page is not None and b"<html" in page.lower(), log.read_text(errors="replace")
        while not _listening(grpc) and time.monotonic() < deadline:
            time.sleep(0.2)
        for port in (web, grpc):
            assert _listening(port) == ["0100007F"], (port, _listening(port))  # 127.0.0.1, nothing else
        text = log.read_text(errors="replace")
        assert "renderer=webgl" in text and f"http://127.0.0.1:{web}" in text
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_finds_the_viewer_the_sdk_bundles(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # no rerun on PATH
    found = viewer.find_viewer()
    import importlib.util

    bundled = Path(importlib.util.find_spec("rerun_cli").origin).parent / "rerun"
    assert found == (str(bundled) if bundled.is_file() else None)
    exe = tmp_path / "rerun"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert viewer.find_viewer() == str(exe)  # PATH first


def test_display_detection(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert viewer.has_display() is (not sys.platform.startswith("linux"))
    monkeypatch.setenv("DISPLAY", ":0")
    assert viewer.has_display()
