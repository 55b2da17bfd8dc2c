"""Read a Qualisys Track Manager calibration (``.qca``, XML) as a :class:`calib.Rig`.

A ``.qca`` file has one ``<camera serial=...>`` element per camera, each with
``<transform>`` (pose), ``<intrinsic>`` (lens) and the field of view of its
marker and video images (``<fov_marker>``, ``<fov_video>``). The conventions,
checked against Pose2Sim's own conversion of its demo file and against an
OpenCV calibration of the same cameras' chessboard photos
(``tests/calib/test_formats.py``):

- **Pose.** ``x, y, z`` are the camera centre in the world frame, in mm (read
  as metres: divided by 1000). ``r11 ... r33``, read as a matrix ``M`` row by
  row, is the rotation camera-from-world with Qualisys' camera axes (x right,
  y up, looking along -z); OpenCV's camera looks along +z with y down, so
  ``R = diag(1, -1, -1) @ M`` and ``t = -R @ centre``. (Pose2Sim reads the
  attributes column by column, inverts the pose, then turns the camera by 180
  degrees about its x axis: the same ``R`` and ``t``, equal to 1e-15.)
- **Intrinsics** are in sensor sub-pixel units, 64 per pixel:
  ``fx = focalLengthU / 64``, ``fy = focalLengthV / 64``. The principal point
  ``centerPointU / 64``, ``centerPointV / 64`` is on the whole sensor; the
  image is the window ``fov_video`` (or ``fov_marker``) of it, so its
  ``left`` and ``top`` are subtracted and its size is
  ``(right - left + 1, bottom - top + 1)`` px.
- **Lens distortion** ``radialDistortion1..3`` and ``tangentalDistortion1..2``
  are OpenCV's ``k1, k2, k3`` and ``p1, p2`` in normalised coordinates,
  unscaled. Pose2Sim divides them by 64 as well; that is a factor 64 too
  small: the demo's k1 = -0.046, k2 = 0.140 agree with OpenCV's fit of the
  chessboard photos (k1 = -0.053, k2 = 0.151), while Pose2Sim's -0.00072,
  0.0022 would be a lens without distortion (about 6 px at the image corner
  instead of 0.1 px).
- **Portrait ("rotated") cameras.** A camera mounted on its side has a
  portrait sensor window (``sensorMaxV > sensorMaxU``, the demo's
  1088 x 1920 px images): the intrinsics and the window are both in that
  portrait frame, so they are read as they are; the window must lie on the
  sensor. A camera whose *view* is rotated in QTM (``viewrotation`` other
  than 0: the images are turned relative to the sensor) is refused, as the
  direction of that turn cannot be checked here.

A skew other than 0 and a missing or non-numeric field are a
:class:`calib.RigFileError` naming the file, the camera and the field.
Cameras with ``active="0"`` are skipped (with a log line).
"""

from __future__ import annotations

import logging
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from calib.camera import Camera
from calib.errors import CameraModelError, RigFileError
from calib.limits import check_camera_name

__all__ = ["QCA_SUBPIXELS", "read_qca"]

log = logging.getLogger(__name__)

QCA_SUBPIXELS = 64
"""Sub-pixel units per pixel of the ``<intrinsic>`` lengths (focal, principal point, sensor)."""

_FLIP = np.diag([1.0, -1.0, -1.0])  # Qualisys camera axes (y up, looking along -z) -> OpenCV's


def read_qca(path: str | os.PathLike, fov: str = "video") -> "Rig":  # noqa: F821
    """Read a Qualisys ``.qca`` calibration file.

    Parameters
    ----------
    path : path-like
        The ``.qca`` (or ``.qca.txt``) file.
    fov : {"video", "marker"}
        Which image window the cameras are used with: ``fov_video`` (video
        cameras, Pose2Sim's choice) or ``fov_marker`` (marker mode).

    Returns
    -------
    Rig
        One camera per active ``<camera>``, in file order, named by its
        ``serial``; metadata ``source_format = "qualisys"`` and the average
        residual of each camera (``qualisys_avg_residual_mm``).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    RigFileError
        Not XML, no cameras, or a camera with a missing, non-numeric or
        unsupported field (message: file, camera, element and attribute).
    """
    from calib.rig import Rig

    path = Path(path)
    if fov not in ("video", "marker"):
        raise RigFileError(f"fov must be 'video' or 'marker', got {fov!r}")
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    try:
        root = ET.fromstring(path.read_bytes())
    except ET.ParseError as e:
        raise RigFileError(f"{path}: not a valid Qualisys .qca file (XML: {e})") from None
    if root.tag != "calibration":
        raise RigFileError(f"{path}: not a Qualisys .qca file (root element <{root.tag}>, "
                           "expected <calibration>)")
    elements = root.findall("cameras/camera")
    if not elements:
        raise RigFileError(f"{path}: no <cameras><camera> elements")
    cameras, residuals = [], {}
    for i, el in enumerate(elements):
        name = el.get("serial") or f"camera_{i + 1}"
        where = f"{path}: camera {name!r} (number {i + 1} in the file)"
        if el.get("active", "1").strip() == "0":
            log.info("%s: inactive (active=\"0\"), skipped", where)
            continue
        cameras.append(_camera(el, name, where, fov))
        res = el.get("avg-residual")
        try:
            residuals[name] = float(res)
        except (TypeError, ValueError):
            pass
    if not cameras:
        raise RigFileError(f"{path}: every camera is inactive (active=\"0\")")
    meta = {"source_format": "qualisys", "units": "m"}
    if residuals:
        meta["qualisys_avg_residual_mm"] = residuals
    try:
        return Rig(tuple(cameras), metadata=meta)
    except CameraModelError as e:
        raise RigFileError(f"{path}: {e}") from None


def _camera(el: ET.Element, name: str, where: str, fov: str) -> Camera:
    try:
        check_camera_name(name, f"{where}: attribute 'serial'")
    except CameraModelError as e:
        raise RigFileError(str(e)) from None
    rot = el.get("viewrotation", "0").strip()
    if rot not in ("0", "0.0", ""):
        raise RigFileError(
            f"{where}: <camera viewrotation={rot!r}>: rotated views are not supported "
            "(only 0, where the images are in the sensor's own orientation; a portrait "
            "sensor window is read as it is)")
    tr = _element(el, "transform", where)
    M = np.array([[_number(tr, f"r{i}{j}", where) for j in (1, 2, 3)] for i in (1, 2, 3)])
    centre_m = np.array([_number(tr, k, where) for k in "xyz"]) / 1000.0
    R = _FLIP @ M
    t = -R @ centre_m
    intr = _element(el, "intrinsic", where)
    window = _element(el, f"fov_{fov}", where)
    left, top, right, bottom = (_number(window, k, where) for k in ("left", "top", "right", "bottom"))
    size = (right - left + 1, bottom - top + 1)
    if size[0] < 1 or size[1] < 1:
        raise RigFileError(f"{where}: <fov_{fov}> left={left:g} right={right:g} top={top:g} "
                           f"bottom={bottom:g} is an empty image window")
    sub = float(QCA_SUBPIXELS)
    sensor = [_number(intr, k, where, default=d) / sub for k, d in
              (("sensorMinU", 0.0), ("sensorMaxU", np.inf), ("sensorMinV", 0.0), ("sensorMaxV", np.inf))]
    tol = 1.0  # px; a file without the sensor's extent is not checked (infinite bounds)
    if (left < sensor[0] - tol or right > sensor[1] + tol
            or top < sensor[2] - tol or bottom > sensor[3] + tol):
        raise RigFileError(
            f"{where}: <fov_{fov}> window u {left:g}..{right:g}, v {top:g}..{bottom:g} px is not on "
            f"the sensor (u {sensor[0]:g}..{sensor[1]:g}, v {sensor[2]:g}..{sensor[3]:g} px from "
            f"<intrinsic> sensorMin/Max / {QCA_SUBPIXELS}); a portrait window on a landscape "
            "sensor means the file and images disagree")
    skew = _number(intr, "skew", where, default=0.0)
    if skew != 0.0:
        raise RigFileError(f"{where}: <intrinsic skew={skew!r}>: only cameras without skew "
                           "are supported (expected 0)")
    K = np.array([
        [_number(intr, "focalLengthU", where) / sub, 0.0, _number(intr, "centerPointU", where) / sub - left],
        [0.0, _number(intr, "focalLengthV", where) / sub, _number(intr, "centerPointV", where) / sub - top],
        [0.0, 0.0, 1.0]])
    dist = np.array([_number(intr, "radialDistortion1", where),
                     _number(intr, "radialDistortion2", where),
                     _number(intr, "tangentalDistortion1", where),
                     _number(intr, "tangentalDistortion2", where),
                     _number(intr, "radialDistortion3", where, default=0.0)])
    try:
        return Camera(name=name, size=size, K=K, dist=dist, R=R, t=t)
    except CameraModelError as e:
        raise RigFileError(f"{where}: {e}") from None


def _element(el: ET.Element, tag: str, where: str) -> ET.Element:
    child = el.find(tag)
    if child is None:
        raise RigFileError(f"{where}: missing element <{tag}>")
    return child


def _number(el: ET.Element, attr: str, where: str, default: float | None = None) -> float:
    raw = el.get(attr)
    if raw is None:
        if default is not None:
            return default
        raise RigFileError(f"{where}: <{el.tag}> has no attribute {attr!r}")
    try:
        value = float(raw)
    except ValueError:
        raise RigFileError(f"{where}: <{el.tag} {attr}={raw!r}> is not a number") from None
    if not np.isfinite(value):
        raise RigFileError(f"{where}: <{el.tag} {attr}={raw!r}> is not finite")
    return value
