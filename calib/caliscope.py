"""caliscope's camera file (``camera_array.toml``): read it as a :class:`calib.Rig`, write one.

caliscope (an open multi-camera calibration tool) keeps its cameras in
``camera_array.toml``, one table per camera keyed by its integer id::

    [cameras.0]
    cam_id = 0
    size = [1280, 720]
    rotation_count = 0
    error = 0.19
    matrix = [[894.5, 0.0, 624.0], [0.0, 896.9, 361.3], [0.0, 0.0, 1.0]]
    distortions = [-0.338, 0.0967, -0.00135, 0.00316, -0.00375]
    translation = [-0.643, 0.263, 1.452]
    rotation = [0.41, -1.52, 0.88]      # Rodrigues vector; older files: a 3 x 3 matrix

with OpenCV's conventions, as in the anipose file (which caliscope also
exports): ``rotation`` and ``translation`` camera-from-world, metres;
``distortions`` ``(k1, k2, p1, p2, k3)``; plus caliscope's own keys (``error``,
RMS in px; ``rotation_count``, quarter turns of the *displayed* image;
``exposure``, ``grid_count``, ``ignore``, ``verified_resolutions``). Older
caliscope projects kept the same per-camera tables in ``config.toml`` as
``[cam_0]``, ``[cam_1]``, ... with ``port`` instead of ``cam_id`` (next to
``CreationDate``, ``[charuco]`` and other settings); both are read.

The cameras are named ``cam_<id>`` and ordered by id; cameras with
``ignore = true`` are skipped; a camera without ``rotation`` or
``translation`` (intrinsics only, not yet posed) is an error, as a rig needs
every pose. ``error`` and ``rotation_count`` are kept in the rig's metadata
(``caliscope_error_px``, ``caliscope_rotation_count``) and written back.
"""

from __future__ import annotations

import logging
import os
import re
from typing import Any

from calib.errors import CameraModelError, RigFileError

__all__ = ["caliscope_toml", "is_caliscope", "read_caliscope", "read_caliscope_doc"]

log = logging.getLogger(__name__)

_LEGACY_KEY = re.compile(r"^cam_(\d+)$")
_NAME = re.compile(r"^cam_(\d+)$")


def is_caliscope(doc: dict[str, Any]) -> bool:
    """Whether a parsed TOML document is in one of caliscope's layouts (see the module)."""
    cams = doc.get("cameras")
    if isinstance(cams, dict) and cams and all(isinstance(v, dict) for v in cams.values()):
        return True
    legacy = [v for k, v in doc.items() if _LEGACY_KEY.match(k) and isinstance(v, dict)]
    return bool(legacy) and all("port" in v and "name" not in v for v in legacy)


def read_caliscope(path: str | os.PathLike) -> "Rig":  # noqa: F821
    """Read caliscope's ``camera_array.toml`` (or an older project's ``config.toml``).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    RigFileError
        Not TOML, not caliscope's layout, or a camera with a missing or
        invalid field (message: file, table, camera and field).
    """
    from calib.rig import read_toml

    return read_caliscope_doc(read_toml(path), source=str(path))


def read_caliscope_doc(doc: dict[str, Any], source: str = "<dict>") -> "Rig":  # noqa: F821
    """Build a rig from a parsed caliscope document (see :func:`read_caliscope`)."""
    from calib.rig import Rig, _camera_from_table

    if isinstance(doc.get("cameras"), dict):
        entries = [(f"cameras.{k}", k, v) for k, v in doc["cameras"].items()]
    else:
        entries = [(k, _LEGACY_KEY.match(k).group(1), v) for k, v in doc.items()
                   if _LEGACY_KEY.match(k)]
    if not entries:
        raise RigFileError(f"{source}: no caliscope cameras (expected [cameras.0], [cameras.1], ...)")
    parsed = []
    for key, ident, table in entries:
        where = f"{source}: [{key}]"
        if not isinstance(table, dict):
            raise RigFileError(f"{where} must be a table")
        try:
            number = int(ident)
        except ValueError:
            raise RigFileError(f"{where}: the camera id {ident!r} must be an integer") from None
        parsed.append((number, key, table))
    parsed.sort(key=lambda e: e[0])
    cameras, errors, turns = [], {}, {}
    for number, key, table in parsed:
        name = f"cam_{number}"
        if table.get("ignore", False) is True:
            log.info("%s: [%s] (camera %r) has ignore = true, skipped", source, key, name)
            continue
        missing = [f for f in ("rotation", "translation") if table.get(f) in (None, "null")]
        if missing:
            raise RigFileError(
                f"{source}: [{key}] (camera {name!r}): no {' or '.join(missing)}: the camera "
                "has intrinsics only (caliscope has not posed it); a rig needs every pose")
        fields = {k: table[k] for k in ("size", "matrix", "distortions", "rotation",
                                         "translation", "fisheye") if k in table}
        cameras.append(_camera_from_table(key, {"name": name, **fields}, source))
        if isinstance(table.get("error"), (int, float)) and not isinstance(table["error"], bool):
            errors[name] = float(table["error"])
        if isinstance(table.get("rotation_count"), int) and table["rotation_count"]:
            turns[name] = int(table["rotation_count"])
    if not cameras:
        raise RigFileError(f"{source}: every camera has ignore = true")
    meta: dict[str, Any] = {"source_format": "caliscope", "units": "m"}
    if errors:
        meta["caliscope_error_px"] = errors
    if turns:
        meta["caliscope_rotation_count"] = turns
    try:
        return Rig(tuple(cameras), metadata=meta)
    except CameraModelError as e:
        raise RigFileError(f"{source}: {e}") from None


def caliscope_toml(rig: "Rig") -> str:  # noqa: F821
    """The text of caliscope's ``camera_array.toml`` for a rig.

    Cameras named ``cam_<n>`` (with distinct ``n``) keep ``n`` as their id;
    otherwise the ids are the rig positions 0, 1, ... (caliscope has no
    camera names). Floats are written in Python's shortest round-trip form,
    so reading the file back gives the same values bit for bit.
    """
    import tomli_w

    numbers = [_NAME.match(c.name) for c in rig]
    ids = [int(m.group(1)) for m in numbers] if all(numbers) else []
    if len(set(ids)) != len(rig):
        ids = list(range(len(rig)))
    errors = rig.metadata.get("caliscope_error_px", {})
    turns = rig.metadata.get("caliscope_rotation_count", {})
    errors = errors if isinstance(errors, dict) else {}
    turns = turns if isinstance(turns, dict) else {}
    cams: dict[str, Any] = {}
    for ident, c in zip(ids, rig):
        table: dict[str, Any] = {
            "cam_id": ident,
            "size": [int(c.size[0]), int(c.size[1])],
            "rotation_count": int(turns.get(c.name, 0)),
            "matrix": c.K.tolist(),
            "distortions": c.dist.tolist(),
            "translation": c.t.tolist(),
            "rotation": c.rvec.tolist(),
            "fisheye": False,
        }
        if isinstance(errors.get(c.name), (int, float)):
            table["error"] = float(errors[c.name])
        cams[str(ident)] = table
    return tomli_w.dumps({"cameras": cams})
