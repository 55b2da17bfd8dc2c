r"""Plausible ranges of a camera's parameters, and the names a camera may have.

A camera whose parameters are finite but absurd (a focal length of 1e-300 px, a
principal point 1e12 px away, k1 = 1e6, an image of 1 x 1 px read from
``size = [true, true]``) projects nothing useful and fails much later, far from
its cause. A camera's name is also a folder name (a take stores its frames in
``frames/<camera>/``), so a name such as ``../../etc`` would read or write
outside the take. :class:`calib.Camera` checks both when it is built, so every
camera, from a rig file or from code, is within these bounds (and why):

- ``size``: two integers in ``[1, 65535]`` px; no sensor is wider. Booleans
  and strings are refused; floats with an integral value (``1280.0``) are
  accepted, as some tools write them.
- ``fx``, ``fy``: ``[1e-3, 1e6]`` px. 1e6 px is a 1000 mm lens on 1 um
  pixels, beyond any motion-capture optics.
- ``cx``, ``cy``: ``[-2 w, 3 w]`` and ``[-2 h, 3 h]`` px. The principal point
  may lie outside the image (an off-centre crop, a shift lens), but not more
  than two image sizes beyond either edge (the image spans ``[-0.5, w - 0.5]``).
- ``k1``, ``k2``, ``k3``: at most 1e3 in magnitude. For real lenses ``|k1|``
  is typically below 1, but wide-angle and fisheye-ish lenses fitted with
  OpenCV's 5-term model give ``k2`` and ``k3`` in the tens to hundreds (the
  terms nearly cancel over the image), so the bound catches garbage (such as
  coefficients in pixels instead of normalised units), not a poor fit.
- ``p1``, ``p2``: at most 1 in magnitude. Decentring terms of real lenses are
  about 1e-3; at 1 a point at the edge of a 56 degree field already
  moves by most of a focal length.
- ``R``: a rotation, ``R R^T = I`` within 1e-6 and ``det R = +1``.
- ``t``: ``|t| <= 1e4`` m. ``|t|`` is the camera centre's distance from the
  world origin; 10 km is beyond any capture volume, even outdoors.

Camera names are 1 to 64 characters of ASCII letters, digits, ``_``, ``-`` and
``.``, not starting with ``.`` and without ``..``: so no ``/`` or ``\``, no
absolute path, no hidden file, no parent folder, no space. The suite's own
names (``cam0`` ... ``cam7``, ``study``), aniposelib's (``A``, ``cam_1``) and
camera serial numbers (``28513``) all pass.
"""

from __future__ import annotations

import numbers
import re
from typing import Any, Mapping

import numpy as np

from calib.errors import CameraModelError

__all__ = [
    "CAMERA_LABELS",
    "FOCAL_RANGE_PX",
    "MAX_IMAGE_SIDE_PX",
    "MAX_NAME_LENGTH",
    "MAX_RADIAL",
    "MAX_ROTATION_ERROR",
    "MAX_TANGENTIAL",
    "MAX_TRANSLATION_M",
    "PRINCIPAL_RANGE_IMAGES",
    "camera_name_problem",
    "check_camera_name",
    "check_camera_values",
    "check_size",
]

FOCAL_RANGE_PX = (1e-3, 1e6)
"""Valid focal lengths fx, fy, px."""

PRINCIPAL_RANGE_IMAGES = (-2.0, 3.0)
"""Valid principal point, in image sizes: ``cx`` in ``[-2 w, 3 w]``, ``cy`` in ``[-2 h, 3 h]``."""

MAX_RADIAL = 1e3
"""Largest ``|k1|``, ``|k2|``, ``|k3|``."""

MAX_TANGENTIAL = 1.0
"""Largest ``|p1|``, ``|p2|``."""

MAX_IMAGE_SIDE_PX = 65535
"""Largest image width or height, px."""

MAX_TRANSLATION_M = 1e4
"""Largest ``|t|`` (the camera centre's distance from the world origin), metres."""

MAX_NAME_LENGTH = 64
"""Longest camera name, characters."""

MAX_ROTATION_ERROR = 1e-6
"""Largest ``|R R^T - I|`` entry of a rotation matrix."""

CAMERA_LABELS: Mapping[str, str] = {"K": "K", "dist": "dist", "R": "R", "t": "t"}
"""How messages of :func:`check_camera_values` name the fields (a rig file uses its own)."""

_NAME = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]*")
_ALLOWED = ("1 to 64 characters: ASCII letters, digits, '_', '-', '.', "
            "not starting with '.', no '..'")
_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")


# ---------------------------------------------------------------------- names
def camera_name_problem(name: object) -> str | None:
    """Why ``name`` cannot be a camera name, or None if it can.

    Parameters
    ----------
    name : object
        The candidate name.

    Returns
    -------
    str or None
        A short reason (``"contains '/'"``, ``"is empty"``, ...), None for a safe name.
    """
    if not isinstance(name, str):
        return f"must be a string, got {type(name).__name__}"
    if not name:
        return "is empty"
    if len(name) > MAX_NAME_LENGTH:
        return f"has {len(name)} characters, more than {MAX_NAME_LENGTH}"
    for sep in ("/", "\\"):
        if sep in name:
            return f"contains {sep!r} (a path separator)"
    if ".." in name:
        return "contains '..' (a parent folder)"
    if name.startswith("."):
        return "starts with '.' (a hidden file)"
    if not _NAME.fullmatch(name):
        bad = next(c for c in name if not (c.isascii() and (c.isalnum() or c in "_-.")))
        return f"contains {bad!r}"
    return None


def check_camera_name(name: object, where: str = "") -> str:
    """Return ``name`` if it is a safe camera name (see the module), else raise.

    Parameters
    ----------
    name : object
        The candidate name.
    where : str
        Prefix of the message (a file and table); empty for none.

    Returns
    -------
    str
        ``name``.

    Raises
    ------
    CameraModelError
        Naming the value, what is wrong with it and what is allowed.
    """
    problem = camera_name_problem(name)
    if problem is not None:
        prefix = f"{where}: " if where else ""
        raise CameraModelError(
            f"{prefix}camera name {name!r} {problem}; a camera name is a folder name, "
            f"allowed: {_ALLOWED}")
    return name  # type: ignore[return-value]


# ---------------------------------------------------------------------- values
def _is_number(v: Any) -> bool:
    return isinstance(v, (numbers.Real, np.integer, np.floating)) and not isinstance(
        v, (bool, np.bool_))


def check_size(size: Any, where: str, label: str = "size") -> tuple[int, int]:
    """Image size as two Python ints, or raise.

    Parameters
    ----------
    size : (2,) int or integral float
        ``(width, height)``, px. Booleans and strings are refused.
    where : str
        Prefix of the message (the camera, and the file when loading).
    label : str
        How the message names the field.

    Returns
    -------
    (int, int)
        ``(width, height)``, px, each in ``[1, MAX_IMAGE_SIDE_PX]``.

    Raises
    ------
    CameraModelError
        For anything else, naming the field, the value and the valid range.
    """
    shape_msg = (f"{where}: {label} must be numbers of shape (2,), (width, height) in px, "
                 f"got {size!r}")
    if isinstance(size, (str, bytes, dict)) or not hasattr(size, "__len__"):
        raise CameraModelError(shape_msg)
    if isinstance(size, np.ndarray) and size.ndim != 1:
        raise CameraModelError(shape_msg)
    values = list(size)
    if len(values) != 2:
        raise CameraModelError(shape_msg)
    if any(isinstance(v, (bool, np.bool_)) for v in values):
        raise CameraModelError(
            f"{where}: {label} must be integers (width, height) in px, got {size!r} "
            "(true/false is not a size)")
    if not all(_is_number(v) for v in values):
        raise CameraModelError(shape_msg)
    out = []
    for v in values:
        if not isinstance(v, (numbers.Integral, np.integer)):
            f = float(v)
            if not (np.isfinite(f) and f == round(f)):
                raise CameraModelError(
                    f"{where}: {label} must be integers (width, height) in px, got {size!r}")
            v = f
        out.append(int(v))
    for side, v in zip(("width", "height"), out):
        if not 1 <= v <= MAX_IMAGE_SIDE_PX:
            raise CameraModelError(
                f"{where}: {label}: {side} = {v} px is outside [1, {MAX_IMAGE_SIDE_PX}] px "
                "(a positive integer)")
    return out[0], out[1]


def _outside(where: str, label: str, what: str, value: float, lo: float, hi: float,
             unit: str = "", why: str = "") -> CameraModelError:
    u = f" {unit}" if unit else ""
    tail = f" ({why})" if why else ""
    return CameraModelError(
        f"{where}: {label}: {what} = {float(value)!r}{u} is outside the plausible range "
        f"[{lo:g}, {hi:g}]{u}{tail}")


def check_camera_values(size: tuple[int, int], K: np.ndarray, dist: np.ndarray,
                        R: np.ndarray, t: np.ndarray, where: str,
                        labels: Mapping[str, str] = CAMERA_LABELS) -> None:
    """Check a camera's intrinsics, lens and pose against the bounds of the module.

    Parameters
    ----------
    size : (int, int)
        ``(width, height)``, px, as returned by :func:`check_size`.
    K : (3, 3) float
        Finite intrinsic matrix, px.
    dist : (5,) float
        Finite ``(k1, k2, p1, p2, k3)``, no unit.
    R : (3, 3) float
        Finite rotation camera-from-world.
    t : (3,) float
        Finite translation camera-from-world, metres.
    where : str
        Prefix of the message (the camera, and the file when loading).
    labels : mapping
        How the message names each field (keys ``K``, ``dist``, ``R``, ``t``).

    Raises
    ------
    CameraModelError
        At the first value out of its range, naming the field, the value and the range.
    """
    lab = {**CAMERA_LABELS, **labels}
    if K[0, 1] != 0 or np.any(K[1:, 0] != 0) or K[2, 1] != 0 or K[2, 2] != 1:
        raise CameraModelError(
            f"{where}: {lab['K']} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), "
            f"got {K.tolist()}")
    lo, hi = FOCAL_RANGE_PX
    for what, v in (("focal length fx", K[0, 0]), ("focal length fy", K[1, 1])):
        if not lo <= v <= hi:
            raise _outside(where, lab["K"], what, v, lo, hi, "px")
    a, b = PRINCIPAL_RANGE_IMAGES
    for what, v, n, side in (("principal point cx", K[0, 2], size[0], "width"),
                             ("principal point cy", K[1, 2], size[1], "height")):
        if not a * n <= v <= b * n:
            raise _outside(where, lab["K"], what, v, a * n, b * n, "px",
                           f"{a:g} to {b:g} image {side}s of {n} px")
    for what, v in zip(_DIST_NAMES, dist):
        bound = MAX_TANGENTIAL if what.startswith("p") else MAX_RADIAL
        if not abs(v) <= bound:
            raise _outside(where, lab["dist"], what, v, -bound, bound)
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > MAX_ROTATION_ERROR or det < 0:
        raise CameraModelError(
            f"{where}: {lab['R']} is not a rotation (|R R^T - I| = {err:.3g}, at most "
            f"{MAX_ROTATION_ERROR:g}; det = {det:.6f}, must be +1)")
    norm = float(np.linalg.norm(t))
    if not norm <= MAX_TRANSLATION_M:
        raise CameraModelError(
            f"{where}: {lab['t']} = {t.tolist()} m has length {norm:g} m, outside the "
            f"plausible range [0, {MAX_TRANSLATION_M:g}] m (the camera centre's distance "
            "from the world origin)")
