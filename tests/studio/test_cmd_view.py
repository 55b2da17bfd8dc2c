"""``mocap view``: checks the file, finds the viewer, launches it (never for real in tests)."""

import argparse
import os
from pathlib import Path

import pytest

from datasets.rigs import default_studio
from studio import cmd_view
from studio.recording import write_recording


def _parser():
    p = argparse.ArgumentParser(prog="mocap")
    cmd_view.register(p.add_subparsers(dest="command"))
    return p


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    return write_recording(tmp_path_factory.mktemp("view") / "take.rrd", default_studio(2), fps=120.0)


@pytest.fixture
def launched(monkeypatch):
    calls = []
    monkeypatch.setattr(cmd_view, "_launch", lambda command: calls.append(command) or 0)
    return calls


def _run(*argv):
    args = _parser().parse_args(["view", *map(str, argv)])
    return args.func(args)


def test_opens_the_file_in_the_viewer(rrd, launched, monkeypatch, capsys):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: "/opt/rerun/bin/rerun")
    monkeypatch.setattr(cmd_view, "has_display", lambda: True)
    assert _run(rrd) == 0
    assert launched == [["/opt/rerun/bin/rerun", str(rrd)]]
    assert "opening /opt/rerun/bin/rerun" in capsys.readouterr().out


def test_web_viewer_needs_no_display(rrd, launched, monkeypatch):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: "rerun")
    monkeypatch.setattr(cmd_view, "has_display", lambda: False)
    assert _run(rrd, "--web") == 0
    assert launched == [["rerun", "--serve-web", str(rrd)]]


def test_without_a_display_it_says_how_to(rrd, launched, monkeypatch, capsys):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: "rerun")
    monkeypatch.setattr(cmd_view, "has_display", lambda: False)
    assert _run(rrd) == 1
    assert launched == []
    assert "--web" in capsys.readouterr().err


def test_without_a_viewer_it_says_how_to_install_one(rrd, launched, monkeypatch, capsys):
    monkeypatch.setattr(cmd_view, "find_viewer", lambda: None)
    assert _run(rrd) == 1
    err = capsys.readouterr().err
    assert launched == [] and "pip install 'rerun-sdk==0.41.*'" in err and f"rerun {rrd}" in err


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


def test_finds_the_viewer_the_sdk_bundles(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # no rerun on PATH
    found = cmd_view.find_viewer()
    import importlib.util

    bundled = Path(importlib.util.find_spec("rerun_cli").origin).parent / "rerun"
    assert found == (str(bundled) if bundled.is_file() else None)
    exe = tmp_path / "rerun"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert cmd_view.find_viewer() == str(exe)  # PATH first


def test_display_detection(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cmd_view.has_display() is (not os.sys.platform.startswith("linux"))
    monkeypatch.setenv("DISPLAY", ":0")
    assert cmd_view.has_display()
