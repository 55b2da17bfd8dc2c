"""Calibration files of other tools: find a file's format, read it as a :class:`calib.Rig`, write one.

Formats (the names :func:`read_calibration` and :func:`write_calibration` take):

- ``"anipose"``: the anipose/aniposelib TOML, also Pose2Sim's
  ``Calib*.toml`` and the suite's own ``calibration.toml``
  (:meth:`calib.Rig.save`, :meth:`calib.Rig.load`). Read and written.
- ``"caliscope"``: caliscope's ``camera_array.toml`` (and an older caliscope
  project's ``config.toml``), :mod:`calib.caliscope`. Read and written.
- ``"qualisys"``: Qualisys Track Manager's ``.qca`` XML (``.qca.txt``),
  :mod:`calib.qualisys`. Read only.

Aliases: ``"pose2sim"`` and ``"aniposelib"`` for ``"anipose"``, ``"qca"``
for ``"qualisys"``. Detection (``format="auto"``) looks at the content
first: XML (a file starting with ``<``) is Qualisys; TOML with a
``[cameras]`` table of tables (or ``[cam_N]`` tables with caliscope's
``port``) is caliscope; other TOML with tables is anipose. A ``.toml`` file
that is not valid TOML is read as anipose, whose reader names the error. A file that is neither (or
binary) is a :class:`calib.RigFileError` that names the formats read.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from calib.errors import RigFileError

__all__ = ["FORMATS", "WRITABLE_FORMATS", "calibration_text", "detect_format", "format_name",
           "read_calibration", "write_calibration"]

FORMATS = ("anipose", "caliscope", "qualisys")
"""Formats :func:`read_calibration` reads."""

WRITABLE_FORMATS = ("anipose", "caliscope")
"""Formats :func:`write_calibration` writes."""

_ALIASES = {"pose2sim": "anipose", "aniposelib": "anipose", "toml": "anipose", "qca": "qualisys"}
_KNOWN = ("anipose/Pose2Sim TOML (cam_00 tables), caliscope camera_array.toml "
          "([cameras.N] tables), Qualisys .qca (XML)")


def format_name(fmt: str, writable: bool = False) -> str:
    """The canonical name of ``fmt`` (an alias such as ``"pose2sim"`` or ``"qca"`` is accepted).

    Raises
    ------
    RigFileError
        An unknown name, listing the known ones.
    """
    name = _ALIASES.get(str(fmt).lower(), str(fmt).lower())
    known = WRITABLE_FORMATS if writable else FORMATS
    if name not in known:
        what = "written" if writable else "read"
        raise RigFileError(f"unknown calibration format {fmt!r}: formats {what} are "
                           f"{', '.join(known)} (aliases: {', '.join(sorted(_ALIASES))})")
    return name


def detect_format(path: str | os.PathLike) -> str:
    """The format of a calibration file, from its content (then its name).

    Returns
    -------
    str
        One of :data:`FORMATS`.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    RigFileError
        A file of no known format, naming the formats read and why this one is none.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    data = path.read_bytes()
    head = data[:512].lstrip(b"\xef\xbb\xbf \t\r\n")
    if head.startswith(b"<"):
        return "qualisys"
    toml_name = path.suffix.lower() == ".toml"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        if toml_name:  # the TOML reader says what is wrong with it
            return "anipose"
        raise RigFileError(f"{path}: not a calibration file of a known format (binary data, "
                           f"not text); formats read: {_KNOWN}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        if path.name.lower().endswith((".qca", ".qca.txt", ".xml")):
            return "qualisys"
        if toml_name:
            return "anipose"
        raise RigFileError(f"{path}: not a calibration file of a known format (neither XML nor "
                           f"valid TOML: {e}); formats read: {_KNOWN}") from None
    except RecursionError:
        raise RigFileError(f"{path}: nested too deeply to be a calibration file") from None
    return _toml_format(doc, path)


def _toml_format(doc: dict[str, Any], path: Path) -> str:
    from calib.caliscope import is_caliscope

    if is_caliscope(doc):
        return "caliscope"
    if any(isinstance(v, dict) for k, v in doc.items() if k != "metadata"):
        return "anipose"
    raise RigFileError(f"{path}: not a calibration file of a known format (TOML with no camera "
                       f"tables; keys: {sorted(doc)[:8]}); formats read: {_KNOWN}")


def read_calibration(path: str | os.PathLike, format: str = "auto") -> "Rig":  # noqa: F821
    """Read a calibration file of any format of :data:`FORMATS` as a rig.

    Parameters
    ----------
    path : path-like
        The file.
    format : str
        ``"auto"`` (:func:`detect_format`) or a format name or alias.

    Returns
    -------
    Rig
        The cameras in the file's order (anipose: by ``cam_<n>`` number;
        caliscope: by id), with OpenCV's conventions (metres,
        camera-from-world, :mod:`calib.camera`).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    RigFileError
        A file of no known format, or a camera with a missing or invalid
        field: the message names the file, the camera and the field.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from calib import Camera, Rig
    >>> cam = Camera.look_at("cam0", (640, 480), 500.0, (3.0, 0.5, 2.0), (0.0, 0.0, 1.0))
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "camera_array.toml"
    >>> _ = write_calibration(Rig((cam,)), f, "caliscope")
    >>> detect_format(f), read_calibration(f).names
    ('caliscope', ['cam_0'])
    """
    from calib.caliscope import read_caliscope
    from calib.qualisys import read_qca
    from calib.rig import Rig

    fmt = detect_format(path) if format == "auto" else format_name(format)
    if fmt == "qualisys":
        return read_qca(path)
    if fmt == "caliscope":
        return read_caliscope(path)
    return Rig.load(path)


def calibration_text(rig: "Rig", format: str = "anipose") -> str:  # noqa: F821
    """The text of ``rig``'s calibration file in a format of :data:`WRITABLE_FORMATS`."""
    from calib.caliscope import caliscope_toml

    fmt = format_name(format, writable=True)
    return caliscope_toml(rig) if fmt == "caliscope" else rig.to_toml()


def write_calibration(rig: "Rig", path: str | os.PathLike,  # noqa: F821
                      format: str = "anipose") -> Path:
    """Write ``rig`` as a calibration file of ``format``, atomically; return the path."""
    from mocap.files import write_atomic

    text = calibration_text(rig, format)
    path = Path(path)
    write_atomic(path, text)
    return path
