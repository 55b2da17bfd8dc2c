"""Argument types and shared options of the ``mocap`` subcommands.

Each ``cmd_*`` module adds its own parser; the types and the options every
command shares (``--config``, ``--workers``, ``--quiet``) are made here so that
they read the same everywhere.
"""

from __future__ import annotations

import argparse
import math

__all__ = ["add_common", "add_scheduler", "floats", "frame_range", "positive_float", "positive_int",
           "scheduler_address", "xy_points"]


def positive_int(text: str) -> int:
    """An integer of at least 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def positive_float(text: str) -> float:
    """A finite number greater than 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def scheduler_address(text: str) -> str:
    """A Dask scheduler: ``tcp://HOST:PORT`` or ``local:N`` (:func:`studio.executors.check_scheduler`)."""
    from studio.executors import SchedulerError, check_scheduler

    try:
        return check_scheduler(text)
    except SchedulerError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def frame_range(text: str) -> range:
    """``START:STOP`` (STOP excluded) as a range of frames."""
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP frames, got {text!r}") from None
    if b <= a:
        raise argparse.ArgumentTypeError(f"empty frame range {text!r}")
    return range(a, b)


def floats(text: str) -> list[float]:
    """Comma-separated numbers."""
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def xy_points(text: str) -> list[list[float]]:
    """At least three points ``x,y;x,y;...``."""
    try:
        pts = [[float(v) for v in p.split(",")] for p in text.split(";")]
    except ValueError:
        pts = []
    if len(pts) < 3 or any(len(p) != 2 for p in pts):
        raise argparse.ArgumentTypeError(f"expected at least 3 points x,y;x,y;..., got {text!r}")
    return pts


def add_common(p: argparse.ArgumentParser, *, config: bool = True, workers: bool = True) -> None:
    """The options every command that runs stages shares: ``--config``, ``--workers``, ``--quiet``."""
    if config:
        p.add_argument("--config", default=None, metavar="FILE",
                       help="run config (TOML; `mocap config --default` prints every key)")
    if workers:
        p.add_argument("--workers", type=positive_int, default=None, metavar="N",
                       help="processes for rendering and detection (default: one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def add_scheduler(p: argparse.ArgumentParser, what: str = "the detection's chunks of frames") -> None:
    """``--scheduler ADDRESS|local:N``: run ``what`` as tasks of a Dask cluster."""
    p.add_argument("--scheduler", type=scheduler_address, default=None, metavar="ADDRESS",
                   help=f"run {what} as tasks of a Dask cluster: tcp://HOST:PORT (its workers see the same "
                   "files at the same paths), or local:N for N worker processes here (needs the cluster "
                   "extra)")
