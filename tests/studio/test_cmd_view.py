"""``mocap view``: checks the file and options, runs the viewer's command, says why it cannot, draws PNGs.

The viewer is never launched for real here (``_launch`` is replaced, or a fake
``rerun`` script stands in): tests/studio/test_viewer.py runs the real one.
"""

import argparse

import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from datasets.rigs import default_studio
from studio import cli, cmd_view
from studio.recording import write_recording

VIEWER = "/opt/rerun/bin/rerun"


def _parser():
    p = argparse.ArgumentParser(prog="mocap")
    cmd_view.register(p.add_subparsers(dest="command"))
    return p


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    pts = pd.DataFrame({"frame": [0, 0, 1, 1], "point": [0, 1, 0, 1], "x": [0.0, 0.3, 0.1, 0.3],
                        "y": [0.0, 0.1, 0.0, 0.1], "z": [1.0, 1.2, 1.0, 1.2], "track": [3, 4, 3, 4]})
    return write_recording(tmp_path_factory.mktemp("view") / "take.rrd", default_studio(2), fps=120.0,
                           points=pts)


@pytest.fixture
def launched(monkeypatch):
    calls = []
    monkeypatch.setattr(cmd_view, "_launch", lambda command, env=None: calls.append((command, env)) or 0)
    return calls


@pytest.fixture
def headless(monkeypatch):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: VIEWER)
    monkeypatch.setattr(cmd_view, "has_display", lambda: False)


@pytest.fixture
def desktop(monkeypatch):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: VIEWER)
    monkeypatch.setattr(cmd_view, "has_display", lambda: True)


def _run(*argv):
    args = _parser().parse_args(["view", *map(str, argv)])
    return args.func(args)


def _main(capsys, *argv):
    """``mocap view ...`` through the real entry point: (exit status, stdout, stderr lines)."""
    rc = cli.main(["view", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err.splitlines()


def _not_blank(path, size):
    img = matplotlib.image.imread(path)
    assert img.shape[:2] == (size[1], size[0])
    rgb = np.round(255 * img[..., :3]).reshape(-1, 3).astype(int)
    assert rgb.std(axis=0).max() > 10  # not one flat colour
    assert len(np.unique(rgb, axis=0)) > 20
    return rgb


# ---------------------------------------------------------------------- native viewer
def test_opens_the_file_in_the_viewer_bound_to_the_loopback(rrd, launched, desktop, capsys, monkeypatch):
    monkeypatch.setenv("FORCE_RERUN_ANALYTICS", "1")
    monkeypatch.delenv("RUST_LOG", raising=False)
    assert _run(rrd) == 0
    (command, env), = launched
    assert command == [VIEWER, "--bind", "127.0.0.1", str(rrd)]  # its gRPC server: this machine only
    assert env is None  # the default: viewer_env()
    env = cmd_view.viewer_env()
    assert env["CI"] == "1" and "FORCE_RERUN_ANALYTICS" not in env and "RUST_LOG" not in env
    out = capsys.readouterr().out
    assert f"opening {VIEWER} --bind 127.0.0.1 {rrd}" in out


def test_native_options_reach_the_viewer(rrd, launched, desktop):
    assert _run(rrd, "--port", "9100", "--renderer", "gl") == 0
    assert launched[0][0] == [VIEWER, "--bind", "127.0.0.1", "--port", "9100", "--renderer", "gl", str(rrd)]


def test_without_a_display_it_says_so_in_one_line_and_exits_2(rrd, launched, headless, capsys):
    rc, out, err = _main(capsys, rrd)
    assert rc == 2 and launched == [] and out == ""
    assert len(err) == 1 and err[0].startswith("mocap: error: no display")
    assert f"mocap view {rrd} --web" in err[0] and "--screenshot-to" in err[0]


def test_without_a_viewer_it_says_how_to_install_one(rrd, launched, monkeypatch, capsys):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: None)
    rc, _, err = _main(capsys, rrd)
    assert rc == 2 and launched == [] and len(err) == 1
    assert "pip install 'rerun-sdk==0.41.*'" in err[0] and f"rerun {rrd}" in err[0]


def test_quiet_means_no_progress_output(rrd, launched, desktop, capsys, monkeypatch):
    monkeypatch.delenv("RUST_LOG", raising=False)
    assert _run(rrd, "--quiet") == 0
    assert capsys.readouterr().out == ""
    assert launched[0][1]["RUST_LOG"] == "warn"  # rerun's own log: warnings and errors only
    help_text = _parser()._subparsers._group_actions[0].choices["view"].format_help()
    assert "--quiet" in help_text and "no progress output" in help_text


# ---------------------------------------------------------------------- web viewer
def test_web_serves_on_the_loopback_with_webgl_where_headless(rrd, launched, headless, capsys):
    assert _run(rrd, "--web") == 0
    (command, env), = launched
    assert command == [VIEWER, "--serve-web", "--bind", "127.0.0.1", "--renderer", "webgl", str(rrd)]
    assert env is None
    out, err = capsys.readouterr()
    assert "http://127.0.0.1:9090" in out and "renderer: webgl" in out
    assert "tel.rerun.io" in err and "anyone who can reach" not in err


def test_web_renderer_is_the_browsers_choice_on_a_desktop_unless_asked(rrd, launched, desktop):
    assert _run(rrd, "--web") == 0
    assert "--renderer" not in launched[0][0]
    assert _run(rrd, "--web", "--renderer", "webgpu") == 0
    assert launched[1][0][-3:-1] == ["--renderer", "webgpu"]


def test_web_bind_and_ports_are_passed_and_exposure_is_noted(rrd, launched, headless, capsys):
    assert _run(rrd, "--web", "--bind", "0.0.0.0", "--port", "9100", "--web-port", "9101") == 0
    assert launched[0][0] == [VIEWER, "--serve-web", "--bind", "0.0.0.0", "--port", "9100",
                              "--web-viewer-port", "9101", "--renderer", "webgl", str(rrd)]
    err = capsys.readouterr().err
    assert "listening on 0.0.0.0: anyone who can reach this machine" in err
    assert _run(rrd, "--web", "--bind", "::1", "--port", "auto", "--web-port", "0") == 0
    assert launched[1][0][1:8] == ["--serve-web", "--bind", "::1", "--port", "auto", "--web-viewer-port", "0"]


@pytest.mark.parametrize("argv, message", [
    (["--web", "--bind", "localhost"], "--bind must be an IP address .* got 'localhost'"),
    (["--web", "--port", "70000"], "--port must be a port number from 1 to 65535 or auto, got '70000'"),
    (["--web", "--web-port", "http"], "--web-port must be a port number .* or 0, got 'http'"),
    (["--web", "--port", "9100", "--web-port", "9100"], "--port and --web-port must differ"),
    (["--web-port", "9100"], "--web-port is the web viewer's: it needs --web"),
    (["--web", "--renderer", "vulkan"], "--renderer for the web viewer .* got 'vulkan'"),
    (["--renderer", "webgl"], "--renderer for the native viewer .* got 'webgl'"),
    (["--screenshot-with", "summary"], "it needs --screenshot-to"),
    (["--screenshot-to", "take.jpg"], "--screenshot-to must name a .png file, got take.jpg"),
    (["--screenshot-to", "take.png", "--screenshot-size", "20x20"], "WIDTHxHEIGHT .* got '20x20'"),
])
def test_bad_options_exit_2_in_one_line(rrd, launched, headless, capsys, argv, message):
    rc, _, err = _main(capsys, rrd, *argv)
    assert rc == 2 and launched == [] and len(err) == 1
    assert err[0].startswith("mocap: error: ")
    import re

    assert re.search(message, err[0]), err[0]


def test_web_and_screenshot_are_one_or_the_other(rrd, capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["view", str(rrd), "--web", "--screenshot-to", "x.png"])
    assert e.value.code == 2 and "not allowed with" in capsys.readouterr().err


# ---------------------------------------------------------------------- screenshots
def test_screenshot_summary_draws_the_recording(rrd, tmp_path, launched, capsys):
    out = tmp_path / "shot.png"
    assert _run(rrd, "--screenshot-to", out, "--screenshot-with", "summary",
                "--screenshot-size", "800x500") == 0
    rgb = _not_blank(out, (800, 500))
    from studio.rrd import track_colours

    for colour in track_colours(np.array([3, 4])):  # the two tracks, in their colours
        assert (np.abs(rgb - colour.astype(int)) <= 12).all(axis=1).sum() >= 5
    assert launched == [] and f"wrote {out}: a summary" in capsys.readouterr().out


def test_screenshot_falls_back_on_the_summary_where_the_viewer_cannot_render(rrd, tmp_path, headless,
                                                                             monkeypatch, capsys):
    def cannot(*a, **k):
        raise cmd_view.ViewerError("the Rerun viewer could not render it (No graphics adapter was found)")

    monkeypatch.setattr(cmd_view, "take_screenshot", cannot)
    out = tmp_path / "shot.png"
    rc, stdout, err = _main(capsys, rrd, "--screenshot-to", out, "--screenshot-size", "600x400", "--quiet")
    assert rc == 0
    assert stdout == f"wrote {out}: a summary of {rrd} (every frame's 3D points and the cameras)\n"
    assert len(err) == 1 and "No graphics adapter" in err[0] and "drawing a summary" in err[0]
    _not_blank(out, (600, 400))


def test_screenshot_without_a_viewer_draws_the_summary_or_says_why(rrd, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: None)
    rc, _, err = _main(capsys, rrd, "--screenshot-to", tmp_path / "a.png", "--screenshot-size", "600x400")
    assert rc == 0 and err == [] and (tmp_path / "a.png").is_file()
    rc, _, err = _main(capsys, rrd, "--screenshot-to", tmp_path / "b.png", "--screenshot-with", "viewer")
    assert rc == 2 and len(err) == 1 and "no Rerun viewer installed" in err[0]
    assert not (tmp_path / "b.png").exists()


def _fake_viewer(tmp_path, body: str) -> str:
    exe = tmp_path / "rerun"
    exe.write_text("#!/bin/sh\n" + body + "\n")
    exe.chmod(0o755)
    return str(exe)


def test_a_viewer_that_cannot_render_is_reported_in_one_line(rrd, tmp_path, monkeypatch, capsys):
    exe = _fake_viewer(tmp_path, "echo \"thread 'main' panicked at 'Failed to get render context'\" >&2\n"
                                 "exit 101")
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: exe)
    out = tmp_path / "shot.png"
    rc, _, err = _main(capsys, rrd, "--screenshot-to", out, "--screenshot-with", "viewer", "--quiet")
    assert rc == 2 and len(err) == 1
    assert "could not render" in err[0] and "(Failed to get render context)" in err[0]
    assert "mesa-vulkan-drivers" in err[0] and not out.exists()


# ---------------------------------------------------------------------- files and lookup
def test_bad_files_are_refused_before_looking_for_a_viewer(tmp_path, launched):
    with pytest.raises(FileNotFoundError, match="recording not found"):
        _run(tmp_path / "missing.rrd")
    with pytest.raises(FileNotFoundError, match="not a file"):
        _run(tmp_path)
    fake = tmp_path / "fake.rrd"
    fake.write_bytes(b"PK\x03\x04 a zip, not a recording")
    with pytest.raises(cmd_view.NotARecordingError, match="not a Rerun recording"):
        _run(fake)
    assert launched == []
