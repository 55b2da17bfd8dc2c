"""An ordered set of cameras and its calibration file (anipose-compatible TOML).

The file has one table per camera, ``[cam_00]``, ``[cam_01]``, ..., each with
``name``, ``size = [width, height]``, ``matrix`` (3x3), ``distortions`` (5),
``rotation`` (Rodrigues vector, radians; a 3x3 matrix is also read) and
``translation`` (metres, camera-from-world), plus a ``[metadata]`` table.
Every value must lie in the plausible ranges of :mod:`calib.limits`, and every
name must be a safe folder name, as for a :class:`calib.Camera` built in code.
aniposelib's ``CameraGroup.load`` reads these files; it orders the tables by
sorting their keys as text (so ``cam_10`` comes before ``cam_2``), so
:meth:`Rig.save` pads the numbers with zeros to one width (``cam_00`` ...
``cam_11``; three digits past 100 cameras), which sorts the same as text and
as numbers. :meth:`Rig.load` orders ``cam_<n>`` tables by ``n`` (so older
files with ``cam_0``, ``cam_1``, ... still read in order) and any other key as
written; a top-level value that is not a table (``CreationDate = ...``) is not
a camera and is kept in :attr:`Rig.metadata`. :meth:`Rig.load` also reads the
other tools' files of :mod:`calib.formats` (caliscope, Qualisys ``.qca``).
"""

from __future__ import annotations

import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from calib.camera import Camera
from calib.errors import CameraModelError, RigFileError
from calib.limits import check_camera_name, check_camera_values, check_size
from mocap.errors import MocapKeyError
from mocap.files import write_atomic

__all__ = ["Rig", "read_toml"]

_CAM_KEY = re.compile(r"^cam_(\d+)$")
_REQUIRED = ("name", "size", "matrix", "distortions", "rotation", "translation")
_LABELS = {"size": "field 'size'", "K": "field 'matrix'", "dist": "field 'distortions'",
           "R": "field 'rotation'", "t": "field 'translation'"}


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed TOML of a calibration file.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    RigFileError
        Not UTF-8 TOML, or nested too deeply to be a calibration file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise RigFileError(f"{path}: not a valid TOML file ({e})") from None
    except RecursionError:
        raise RigFileError(f"{path}: nested too deeply to be a calibration file") from None


@dataclass(frozen=True, eq=False)
class Rig:
    """An ordered, named set of cameras.

    Parameters
    ----------
    cameras : sequence of Camera
        In rig order; names must be unique.
    metadata : dict
        Free-form values written to the file's ``[metadata]`` table
        (units, date, reprojection RMS, ...).

    Examples
    --------
    >>> from calib import Camera
    >>> cams = [Camera.look_at(f"cam{i}", (640, 480), 500.0, (3.0 * (-1) ** i, 0.5, 2.0),
    ...                        (0.0, 0.0, 1.0)) for i in range(2)]
    >>> rig = Rig(cams)
    >>> len(rig), rig["cam1"].name, rig[0].name
    (2, 'cam1', 'cam0')
    """

    cameras: tuple[Camera, ...]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        cams = tuple(self.cameras)
        if not cams:
            raise CameraModelError("a rig needs at least one camera")
        for c in cams:
            if not isinstance(c, Camera):
                raise CameraModelError(f"rig members must be Camera, got {type(c).__name__}")
        names = [c.name for c in cams]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise CameraModelError(f"camera names must be unique in a rig, repeated: {dup}")
        folded: dict[str, str] = {}
        for n in names:  # names are folder names: unique on case-insensitive file systems too
            other = folded.setdefault(n.casefold(), n)
            if other != n:
                raise CameraModelError(
                    f"camera names must differ in more than case in a rig (they name folders, "
                    f"and some file systems ignore case): {other!r} and {n!r}")
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "metadata", dict(self.metadata))

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    def __getitem__(self, key: int | str) -> Camera:
        if isinstance(key, str):
            for c in self.cameras:
                if c.name == key:
                    return c
            raise MocapKeyError(f"no camera named {key!r} in the rig (cameras: {self.names})")
        return self.cameras[key]

    def __contains__(self, name: object) -> bool:
        return any(c.name == name for c in self.cameras)

    @property
    def names(self) -> list[str]:
        """Camera names in rig order."""
        return [c.name for c in self.cameras]

    def index(self, name: str) -> int:
        """Position of the camera called ``name``."""
        for i, c in enumerate(self.cameras):
            if c.name == name:
                return i
        raise MocapKeyError(f"no camera named {name!r} in the rig (cameras: {self.names})")

    def project(self, points3d: np.ndarray) -> np.ndarray:
        """Project world points into every camera.

        Parameters
        ----------
        points3d : (N, 3) float, metres.

        Returns
        -------
        (n_cams, N, 2) float, px; NaN where a point is behind a camera.
        """
        return np.stack([c.project(points3d) for c in self.cameras])

    def centers(self) -> np.ndarray:
        """Camera centres, (n_cams, 3) float, metres, world frame."""
        return np.stack([c.center for c in self.cameras])

    # ------------------------------------------------------------------ file I/O
    def to_dict(self) -> dict[str, Any]:
        """The TOML document as nested dicts (plain Python types)."""
        doc: dict[str, Any] = {}
        width = max(2, len(str(len(self.cameras) - 1)))
        for i, c in enumerate(self.cameras):
            doc[f"cam_{i:0{width}d}"] = {
                "name": c.name,
                "size": [int(c.size[0]), int(c.size[1])],
                "matrix": c.K.tolist(),
                "distortions": c.dist.tolist(),
                "rotation": c.rvec.tolist(),
                "translation": c.t.tolist(),
            }
        meta = _plain(self.metadata)  # the file's own facts win over stale copies
        meta.update({"units": "m", "n_cameras": len(self.cameras)})
        doc["metadata"] = meta
        return doc

    def to_toml(self) -> str:
        """The calibration file's text: one compact table per camera, then ``[metadata]``."""
        import tomli_w

        doc = self.to_dict()
        meta = doc.pop("metadata")
        blocks = []
        for key, table in doc.items():
            lines = [f"[{key}]"]
            for field_name, value in table.items():
                lines.append(f"{field_name} = {_toml_value(value)}")
            blocks.append("\n".join(lines) + "\n")
        blocks.append(tomli_w.dumps({"metadata": meta}))
        return "\n".join(blocks)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the rig as anipose-compatible TOML, atomically.

        The file is written under a temporary name in the same folder and
        renamed, so a failed write never leaves a half-written file.

        Returns
        -------
        Path
            The path written.
        """
        path = Path(path)
        write_atomic(path, self.to_toml())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Rig":
        """Read a calibration file written by :meth:`save`, by aniposelib or by Pose2Sim (TOML).

        Other tools' files (Qualisys ``.qca``, caliscope): :func:`calib.read_calibration`,
        which reads every format the suite knows.

        Raises
        ------
        FileNotFoundError
            If the file does not exist.
        RigFileError
            If it is not TOML, has no camera tables, or a camera has a
            missing or invalid field: a wrong shape, a non-finite value, a
            value outside the plausible ranges of :mod:`calib.limits` (focal
            length, principal point, distortion, image size, translation) or
            a name that is not a safe folder name. The message names the file,
            the table, the camera, the field, the value and the valid range.
        """
        return cls.from_dict(read_toml(path), source=str(path))

    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "<dict>") -> "Rig":
        """Build a rig from the parsed TOML document (see :meth:`load`)."""
        tables = [(k, v) for k, v in doc.items()
                  if k != "metadata" and (isinstance(v, dict) or _CAM_KEY.match(k))]
        extra = {k: v for k, v in doc.items()
                 if k != "metadata" and not isinstance(v, dict) and not _CAM_KEY.match(k)}
        if not tables:
            raise RigFileError(f"{source}: no camera tables (expected [cam_00], [cam_01], ...)")
        numbered = [(k, v) for k, v in tables if _CAM_KEY.match(k)]
        if len(numbered) == len(tables):
            tables = sorted(tables, key=lambda kv: int(_CAM_KEY.match(kv[0]).group(1)))
        cameras = [_camera_from_table(key, table, source) for key, table in tables]
        meta = doc.get("metadata", {})
        if not isinstance(meta, dict):
            raise RigFileError(f"{source}: [metadata] must be a table")
        meta = {**extra, **meta}
        try:
            return cls(tuple(cameras), metadata=meta)
        except CameraModelError as e:
            raise RigFileError(f"{source}: {e}") from None


def _camera_from_table(key: str, table: Any, source: str) -> Camera:
    where = f"{source}: [{key}]"
    if not isinstance(table, dict):
        raise RigFileError(f"{where} must be a table")
    name = table.get("name")
    if isinstance(name, str) and name:
        where = f"{where} (camera {name!r})"
    missing = [f for f in _REQUIRED if f not in table]
    if missing:
        raise RigFileError(f"{where}: missing field(s) {', '.join(missing)}")
    if not isinstance(name, str) or not name:
        raise RigFileError(f"{where}: field 'name' must be a non-empty string, got {name!r}")
    if table.get("fisheye", False):
        raise RigFileError(f"{where}: fisheye cameras are not supported (field 'fisheye')")
    try:
        check_camera_name(name, f"{where}: field 'name'")
        size = check_size(table["size"], where, _LABELS["size"])
        K = _array(table, "matrix", (3, 3), where)
        dist = _array(table, "distortions", (5,), where, allow_shorter=True)
        if np.asarray(table["rotation"], dtype=object).shape == (3, 3):
            R = _array(table, "rotation", (3, 3), where)
        else:
            import cv2

            R = cv2.Rodrigues(_array(table, "rotation", (3,), where))[0]
        t = _array(table, "translation", (3,), where)
        check_camera_values(size, K, dist, R, t, where, _LABELS)
        return Camera(name=name, size=size, K=K, dist=dist, R=R, t=t)
    except RigFileError:
        raise
    except CameraModelError as e:  # the checks above name the file; Camera's own would not
        msg = str(e)
        raise RigFileError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def _array(table: dict, fname: str, shape: tuple[int, ...], where: str,
           allow_shorter: bool = False) -> np.ndarray:
    raw = table[fname]
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise RigFileError(
            f"{where}: field {fname!r} must be numbers of shape {shape}, got {raw!r}") from None
    if allow_shorter and arr.ndim == 1 and 1 <= arr.shape[0] < shape[0]:
        arr = np.concatenate([arr, np.zeros(shape[0] - arr.shape[0])])
    if arr.shape != shape:
        raise RigFileError(f"{where}: field {fname!r} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RigFileError(f"{where}: field {fname!r} has non-finite values: {raw!r}")
    return arr


def _toml_value(value: Any) -> str:
    """A string, number or (nested) list of numbers as inline TOML.

    Floats use Python's shortest round-trip form, so a value reads back bit-exact.
    """
    if isinstance(value, str):
        import tomli_w

        return tomli_w.dumps({"v": value})[4:].strip()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    return repr(float(value))


def _plain(value: Any) -> Any:
    """Convert numpy scalars and arrays in metadata to TOML-writable types."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
