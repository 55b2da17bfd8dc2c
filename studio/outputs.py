"""The one writer of a command's outputs: every file of a run, all or nothing.

A command names every file it may write before any work
(:class:`Outputs`, which checks that each can be written), writes them into
temporary folders beside their destinations as the stages finish, and moves
them into place together when it succeeds (:class:`mocap.files.OutputSet`).
A failure, a refusal or Ctrl-C leaves the previous set of files as it was and
no temporary behind.

>>> import tempfile, pandas as pd
>>> out = Path(tempfile.mkdtemp())
>>> with Outputs({"points": out / "points.parquet", "report": out / "report.md"}) as o:
...     _ = o.table("points", pd.DataFrame({"frame": [0]}))
...     _ = o.text("report", "# report")
>>> sorted(p.name for p in out.iterdir())
['points.parquet', 'report.md']
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Mapping

import pandas as pd

from mocap.files import OutputSet, write_atomic, write_table

__all__ = ["Outputs", "calibration_files"]


def calibration_files(path: str | os.PathLike) -> dict[str, Path]:
    """The files of a calibration written to ``path``: the TOML, its report and the report's figure.

    The report is named after the calibration (``cal.toml`` ->
    ``cal_report.md``, ``cal_report_coverage.png``, and the other figures of
    :data:`calib.report.FIGURES`: ``cal_report_residuals.png``...), so two
    calibrations in one folder keep both reports.
    """
    from calib.report import figure_names

    path = Path(path)
    report = path.with_name(f"{path.stem}_report.md")
    figs = figure_names(report)
    return {"calibration": path, "calibration_report": report, "calibration_figure": figs.pop("coverage"),
            **{f"calibration_figure_{k}": v for k, v in figs.items()}}


class Outputs:
    """The outputs of one command, by name, written aside and committed together.

    Parameters
    ----------
    destinations : mapping of str to path-like
        Every file the command may write, by name (``"points"``, ``"c3d"``...).
    remove : iterable of str
        Names of files of an earlier set to remove at the commit if this run
        does not write them (a C3D when there is no track this time).

    Raises
    ------
    mocap.files.OutputError, OSError
        A destination that is a folder, a folder that cannot be written: before any work.
    """

    def __init__(self, destinations: Mapping[str, str | os.PathLike], remove: tuple[str, ...] = ()) -> None:
        self.destinations = {k: Path(v) for k, v in destinations.items()}
        self._set = OutputSet(self.destinations.values(), [self.destinations[k] for k in remove])
        self.files: dict[str, Path] = {}

    def path(self, name: str) -> Path:
        """The temporary file to write for output ``name`` (recorded as written)."""
        self.files[name] = self.destinations[name]
        return self._set.path(self.destinations[name])

    # ------------------------------------------------------------------ kinds of file
    def table(self, name: str, table: pd.DataFrame) -> Path:
        """A Parquet table."""
        return write_table(self.path(name), table)

    def text(self, name: str, text: str) -> Path:
        """A text file (UTF-8)."""
        return write_atomic(self.path(name), text)

    def bytes(self, name: str, data: bytes) -> Path:
        """A binary file (a figure)."""
        return write_atomic(self.path(name), data)

    def calibration(self, rig, report, *, wand_offsets_m=None, tolerances=None) -> None:
        """The calibration TOML, its report (a certificate) and its figures (:func:`calibration_files`).

        ``wand_offsets_m`` (the wand's markers, m) draws the wand length over
        time; ``tolerances`` (``calib.certificate.CertificateTolerances``) are
        those certified (default: their defaults).
        """
        from calib.report import report_figures, report_markdown

        rig.save(self.path("calibration"))
        names = {}
        figures = report_figures(report, rig, wand_offsets_m=wand_offsets_m, tolerances=tolerances)
        for k, data in figures.items():
            key = "calibration_figure" if k == "coverage" else f"calibration_figure_{k}"
            self.bytes(key, data)
            names[k] = self.destinations[key].name
        self.text("calibration_report", report_markdown(report, rig, figures=names, tolerances=tolerances))

    def c3d(self, name: str, tracked: pd.DataFrame, rate_hz: float, **kw: Any) -> Path:
        """A C3D file of the tracked points (``triangulate.write_c3d``)."""
        from triangulate import write_c3d

        return write_c3d(self.path(name), tracked, rate_hz, **kw)

    def trc(self, name: str, tracked: pd.DataFrame, rate_hz: float, **kw: Any) -> Path:
        """A TRC file of the tracked points (``triangulate.write_trc``)."""
        from triangulate import write_trc

        return write_trc(self.path(name), tracked, rate_hz, **kw)

    def by(self, name: str, write: Callable[[Path], Any]) -> Path:
        """Any other file: ``write(path)`` writes it (a recording)."""
        path = self.path(name)
        write(path)
        return path

    # ------------------------------------------------------------------ commit
    def commit(self) -> dict[str, Path]:
        """Move every written file into place; return them by name."""
        self._set.commit()
        return dict(self.files)

    def discard(self) -> None:
        """Drop everything written (the destinations stay as they were)."""
        self._set.discard()

    def __enter__(self) -> "Outputs":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()
