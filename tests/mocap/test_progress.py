"""Progress: a bar with rate and ETA on a terminal, log lines elsewhere, nothing when off."""

import io
import logging

from mocap import progress
from mocap.progress import Progress


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_on_a_terminal(monkeypatch):
    term = _Terminal()
    monkeypatch.setattr(progress.sys, "stderr", term)
    with Progress("detect take", total=4) as bar:
        for k in range(4):
            bar.update(k + 1)
    out = term.getvalue()
    assert "detect take" in out and "4/4" in out and "\r" in out


def test_log_lines_off_a_terminal_with_rate_and_eta(monkeypatch, caplog):
    monkeypatch.setattr(progress, "LOG_EVERY_S", 0.0)
    with caplog.at_level(logging.INFO, logger="mocap.progress"):
        bar = Progress("reconstruct", total=10, enabled=None, unit="frames")
        bar.update(5)
        bar.close()
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and "5/10" in lines[0] and "<" in lines[0]  # elapsed<remaining
    assert "frames/s" in lines[0]


def test_off_means_silent(caplog, capsys):
    with caplog.at_level(logging.INFO, logger="mocap.progress"):
        with Progress("x", total=2, enabled=False) as bar:
            bar.update(2)
    assert not caplog.records and capsys.readouterr().err == ""
