"""mocap: the base layer of the suite, which every other package may use.

It holds what no single stage owns:

- :mod:`mocap.errors`: :class:`MocapError`, the base of every error the suite
  raises for bad input (a file, a value, a table that cannot be used);
- :mod:`mocap.files`: atomic writes, all-or-nothing output sets, Parquet tables;
- :mod:`mocap.progress`: progress with rate and ETA, on a terminal or in the log;
- :mod:`mocap.options`: option dataclass fields with help text and valid ranges,
  validated once when built (the run config is generated from them);
- :mod:`mocap.markers`: the geometry of the calibration bar, the 3-marker wand
  and the L-frame;
- :mod:`mocap.trajectories`: :class:`~mocap.trajectories.Trajectories`, the one
  array form of labelled marker trajectories (tracked, read from a file, or
  driving the simulator);
- :mod:`mocap.motion_files`: C3D and TRC files, written and read;
- :mod:`mocap.spots`: the pixel-integrated Gaussian (spot models, blur);
- :mod:`mocap.markdown`: the Markdown tables of the command line and the reports.

It depends on no other package of the suite; the conventions every package
relies on are written down in ``docs/conventions.md``.
"""

from importlib import metadata as _metadata

from mocap.errors import MocapError

try:
    __version__ = _metadata.version("mocap-suite")
except _metadata.PackageNotFoundError:  # pragma: no cover - running from a plain source tree
    __version__ = "0+unknown"

__all__ = ["MocapError", "__version__"]
