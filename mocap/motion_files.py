"""Motion files: marker trajectories to and from C3D and TRC.

- **C3D** (the header and parameters by ezc3d, the point records by
  :class:`mocap.motion_writers.C3DWriter`, which also writes a take chunk by chunk):
  float format, points in millimetres, ``POINT:RATE``, one label per
  trajectory, the header's scale word equal to ``POINT:SCALE`` (strict
  readers such as the ``c3d`` package check it). The fourth word of every
  sample is the C3D one, an integer stored as a float: bits 0-7 the residual
  in steps of ``|POINT:SCALE|`` mm, bits 8-14 the cameras that saw it (bit 8
  the first camera ... bit 14 the seventh; the format has no bit for more),
  the word -1 a missing sample (coordinates 0). A measured sample has a
  residual of at least one step (> 0), a sample filled by interpolation the
  word 0 (residual 0, no camera: the format's "not measured, computed"
  sample). ``POINT:SCALE`` = -0.01: residuals have 0.01 mm steps up to
  2.55 mm. ezc3d (1.5, 1.6) reads the two bytes of a float file swapped
  (its residual is the camera byte), so :func:`read_c3d` reads the words
  from the file itself. Our frame ``f`` (0-based) is C3D frame ``f + 1``.
- **TRC** (Motion Analysis / OpenSim): tab-separated, three header lines
  (``PathFileType``, the ``DataRate ...`` names and their values), the
  ``Frame#  Time  label ...`` and ``X1 Y1 Z1 ...`` lines, a blank line, then
  one row per frame: ``Frame#`` (``f + 1``), ``Time`` (``f / rate``, s),
  coordinates in mm; a missing marker's three fields are ``NaN`` (OpenSim's
  reader drops empty fields at the end of a line and then refuses it; the
  reader here takes empty fields too). The
  axes are the suite's world (``z-up``) or OpenSim's (``y-up``: x forward,
  y up, z to the right; our world's (x, y, z) written as (x, z, -y), a
  rotation of -90 degrees about x).

Both readers return :class:`mocap.trajectories.Trajectories` in metres; both
writers take one (or a tracked points table, arranged by
:meth:`~mocap.trajectories.Trajectories.from_table`). Every writer writes to a
temporary file beside the target and renames it, so a failed write never
leaves a half-written file.
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import numpy as np
import pandas as pd

from mocap.motion_format import _C3D_CAMERA_BITS, C3D_SCALE, ExportError, _check_labels
from mocap.motion_writers import TRC_AXES
from mocap.trajectories import MarkerDataError, Trajectories, check_rate

__all__ = [
    "C3D_SCALE",
    "ExportError",
    "read_c3d",
    "read_c3d_cameras",
    "read_trc",
    "write_c3d",
    "write_trc",
]

log = logging.getLogger(__name__)

_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


# ---------------------------------------------------------------------- helpers
def _as_trajectories(tracks: Trajectories | pd.DataFrame) -> Trajectories:
    if isinstance(tracks, Trajectories):
        return tracks
    if isinstance(tracks, pd.DataFrame):
        try:
            return Trajectories.from_table(tracks)
        except MarkerDataError as e:
            raise ExportError(f"cannot arrange the points table as trajectories: {e}") from None
    raise ExportError(f"expected Trajectories or a tracked points table, got {type(tracks).__name__}")


def _prepare(tracks: Trajectories | pd.DataFrame, rate_hz: float | None, what: str
             ) -> tuple[Trajectories, float]:
    """The trajectories to write and their rate, checked: labels, rate, consecutive frames."""
    tr = _as_trajectories(tracks)
    if rate_hz is None:
        if tr.rate_hz is None:
            raise ExportError(f"{what}: rate_hz must be given (the trajectories carry no rate)")
        rate = tr.rate_hz
    else:
        rate = check_rate(rate_hz, ExportError)
        if tr.rate_hz is not None and not np.isclose(rate, tr.rate_hz, rtol=1e-6, atol=0.0):
            raise ExportError(f"{what}: rate_hz {rate:g} differs from the trajectories' {tr.rate_hz:g} Hz")
    _check_labels(tr.labels, what)
    if len(tr.frames) > 1 and np.any(np.diff(tr.frames) != 1):
        raise ExportError(f"{what}: frames must be consecutive, got {tr.frames[:5]} ...")
    return tr, rate


# ---------------------------------------------------------------------- C3D
def write_c3d(path: str | os.PathLike, tracks: Trajectories | pd.DataFrame, rate_hz: float | None = None,
              *, residual_mm: np.ndarray | None = None, camera_mask: np.ndarray | None = None) -> Path:
    """Write trajectories to a C3D file (points in mm, with frame rate and labels).

    Parameters
    ----------
    path : path-like
        The file to write (``.c3d`` is expected; any name works).
    tracks : Trajectories or pandas.DataFrame
        Trajectories, or a tracked points table (``frame``, ``track``, ``x``,
        ``y``, ``z`` m, optional ``label`` and ``filled``), arranged by
        :meth:`Trajectories.from_table`. Frames must be consecutive.
    rate_hz : float, optional
        Frame rate, Hz (``POINT:RATE``); default the trajectories' own.
    residual_mm : (n_frames, n_markers) float, optional
        Residual of each measured sample, mm (rounded to 0.01 mm steps and
        clipped to 0.01 - 2.55 mm: a measured sample's residual is never 0);
        default the trajectories' own, else 0.01 mm. Missing samples get the
        word -1 and filled ones 0 whatever is given here.
    camera_mask : (n_frames, n_markers, n_cams) bool, optional
        The cameras (in rig order) each measured sample was seen by, written
        as the sample's camera bits; the format has bits for the first 7
        cameras only (a warning names the others when any is set). Default:
        no camera bits.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ExportError
        For a bad or missing rate (or one differing from the trajectories'),
        repeated or empty labels, frames that are not consecutive, no
        trajectory or no frame, or a residual or camera-mask array of the
        wrong shape.
    """
    from mocap.motion_writers import C3DWriter

    tr, rate = _prepare(tracks, rate_hz, "C3D")
    n_frames, n_markers = tr.positions.shape[:2]
    if n_frames == 0 or n_markers == 0:
        raise ExportError(f"nothing to write to C3D: {n_markers} trajectories, {n_frames} frames")
    if residual_mm is None:
        residual_mm = tr.residual_mm
    if residual_mm is not None and np.shape(residual_mm) != (n_frames, n_markers):
        raise ExportError(f"residual_mm must be ({n_frames}, {n_markers}), got {np.shape(residual_mm)}")
    with C3DWriter(path, tr.labels, int(tr.frames[0]), n_frames, rate) as w:
        w.write(tr.positions, tr.filled, residual_mm, camera_mask)
    return Path(path)


def _read_point_words(path: Path, n_frames: int, n_markers: int) -> np.ndarray | None:
    """The fourth word of every sample read from the file, (n_frames, n_markers) int32.

    For Intel files (float or integer); None for DEC and MIPS ones, or a
    file whose header does not match what ezc3d read.
    """
    with open(path, "rb") as fh:
        head = fh.read(512)
        if len(head) < 512:
            return None
        param_block, _, n_points, n_analog = struct.unpack_from("<BBHH", head, 0)
        scale, data_block = struct.unpack_from("<fH", head, 12)
        fh.seek((param_block - 1) * 512 + 3)
        if fh.read(1) != b"\x54" or n_points != n_markers or data_block < 1:
            return None
        size = 4 if scale < 0 else 2
        per_frame = (4 * n_points + n_analog) * size
        fh.seek((data_block - 1) * 512)
        raw = fh.read(n_frames * per_frame)
    if len(raw) < n_frames * per_frame:
        return None
    rec = np.frombuffer(raw, "<f4" if size == 4 else "<i2").reshape(n_frames, -1)
    fourth = rec[:, 3:4 * n_points:4].astype(np.float64)
    if not np.isfinite(fourth).all():
        return None
    return fourth.astype(np.int32)


def read_c3d_cameras(path: str | os.PathLike) -> np.ndarray:
    """The camera bits of every sample of a C3D file (Intel files only).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    (n_frames, n_markers, 7) bool ndarray
        Bit ``k`` (the word's bit ``8 + k``): camera ``k + 1`` saw the
        sample; all False for a missing sample.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ExportError
        If the file cannot be read or is not an Intel C3D.
    """
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"C3D file not found: {path}")
    try:
        shape = np.shape(ezc3d.c3d(str(path))["data"]["points"])
    except Exception as e:  # ezc3d raises RuntimeError/OSError on bad files
        raise ExportError(f"cannot read C3D file {path}: {e}") from e
    words = _read_point_words(path, shape[2], shape[1])
    if words is None:
        raise ExportError(f"{path}: the camera bits are read from Intel C3D files only")
    bits = (np.maximum(words, 0)[..., None] >> (8 + np.arange(_C3D_CAMERA_BITS))) & 1
    return bits.astype(bool)


def read_c3d(path: str | os.PathLike) -> Trajectories:
    """Read a C3D file's points: metres, labels, rate, frames, residuals.

    Parameters
    ----------
    path : path-like
        A C3D file whose ``POINT:UNITS`` are mm, cm or m.

    Returns
    -------
    Trajectories
        ``positions`` (n_frames, n_markers, 3) float64 in metres, axes as in
        the file, NaN where a sample is missing (negative fourth word);
        ``labels`` the file's (``LABELS``, ``LABELS2``, ...; ``"M<NNN>"`` for
        points without one); ``frames`` the file's 1-based frames minus one;
        ``rate_hz`` ``POINT:RATE``; ``residual_mm`` (n_frames, n_markers) the
        residuals, mm (-1 missing, 0 computed/filled, positive measured;
        read from the words themselves in Intel files, from ezc3d in
        others) and ``filled`` where they are 0; ``source`` the path.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ExportError
        If ezc3d cannot read it or its point units are not mm, cm or m.
    """
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"C3D file not found: {path}")
    try:
        c3d = ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises RuntimeError/OSError on bad files
        raise ExportError(f"cannot read C3D file {path}: {e}") from e
    point = c3d["parameters"]["POINT"]
    xyz = np.asarray(c3d["data"]["points"], dtype=np.float64)[:3]  # (3, M, F)
    n_markers = xyz.shape[1]
    labels = list(point["LABELS"]["value"])
    for extra in ("LABELS2", "LABELS3"):
        labels += list(point.get(extra, {}).get("value", []))
    labels = [s.strip() for s in labels[:n_markers]]
    labels += [f"M{i:03d}" for i in range(len(labels), n_markers)]
    units = (point.get("UNITS", {}).get("value") or ["mm"])[0].strip().lower()
    if units not in _UNITS:
        raise ExportError(f"{path}: unknown POINT:UNITS {units!r}, expected one of {sorted(_UNITS)}")
    pos = xyz.transpose(2, 1, 0) * _UNITS[units]
    step = abs(float(np.ravel(point["SCALE"]["value"])[0])) if "SCALE" in point else 1.0
    words = _read_point_words(path, pos.shape[0], n_markers)
    res = filled = None
    if words is not None:
        res = np.where(words < 0, -1.0, (words & 0xFF) * step)
    else:
        residuals = c3d["data"].get("meta_points", {}).get("residuals")
        if residuals is not None:
            res = np.asarray(residuals, dtype=np.float64)[0].T  # (F, M)
    if res is not None:
        pos[res < 0] = np.nan
        filled = res == 0
    first = int(c3d["header"]["points"]["first_frame"])
    return Trajectories(tuple(labels), pos, float(np.ravel(point["RATE"]["value"])[0]),
                        frames=np.arange(first, first + pos.shape[0], dtype=np.int64), filled=filled,
                        residual_mm=res, source=str(path))


# ---------------------------------------------------------------------- TRC
_TRC_AXES = TRC_AXES


def write_trc(path: str | os.PathLike, tracks: Trajectories | pd.DataFrame, rate_hz: float | None = None,
              *, axes: str = "z-up", decimals: int = 4) -> Path:
    """Write trajectories to a TRC file (OpenSim's marker format), in mm.

    Parameters
    ----------
    path : path-like
    tracks : Trajectories or pandas.DataFrame
        As :func:`write_c3d`.
    rate_hz : float, optional
        ``DataRate``, ``CameraRate`` and ``OrigDataRate``, Hz; default the
        trajectories' own.
    axes : {"z-up", "y-up"}
        ``"z-up"`` writes our world axes as they are; ``"y-up"`` turns them
        to OpenSim's (x forward, y up, z right): ``(x, y, z) -> (x, z, -y)``.
    decimals : int
        Digits after the decimal point of the mm coordinates.

    Returns
    -------
    Path

    Raises
    ------
    ExportError
        For a bad or missing rate or a bad ``axes``, repeated, empty or
        tabbed labels, or frames that are not consecutive.
    """
    from mocap.motion_writers import TRCWriter

    if axes not in _TRC_AXES:
        raise ExportError(f"axes must be one of {sorted(_TRC_AXES)}, got {axes!r}")
    tr, rate = _prepare(tracks, rate_hz, "TRC")
    first = int(tr.frames[0]) if len(tr.frames) else 0
    with TRCWriter(path, tr.labels, first, tr.positions.shape[0], rate, axes=axes, decimals=decimals) as w:
        w.write(tr.positions)
    return Path(path)


def read_trc(path: str | os.PathLike) -> Trajectories:
    """Read a TRC file (coordinates to metres, empty fields to NaN).

    Parameters
    ----------
    path : path-like
        A TRC file whose ``Units`` are mm, cm or m.

    Returns
    -------
    Trajectories
        ``positions`` (n_frames, n_markers, 3) float64 in metres, axes as in
        the file; ``frames`` the ``Frame#`` column minus one; ``rate_hz``
        ``DataRate``; no residuals; ``source`` the path.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ExportError
        If the header is not a TRC header or the rows do not match it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"TRC file not found: {path}")
    lines = path.read_text(encoding="utf-8").splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType") or "DataRate" not in lines[1]:
        raise ExportError(f"{path}: not a TRC file (no PathFileType / DataRate header)")
    meta = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
    try:
        rate, n_markers = float(meta["DataRate"]), int(meta["NumMarkers"])
        scale = _UNITS[meta.get("Units", "mm").strip().lower()]
    except (KeyError, ValueError) as e:
        raise ExportError(f"{path}: bad TRC header values {meta} ({e})") from None
    labels = [s for s in lines[3].split("\t")[2:] if s.strip()]
    if len(labels) != n_markers:
        raise ExportError(f"{path}: {len(labels)} labels but NumMarkers {n_markers}")
    data = [ln for ln in lines[5:] if ln.strip()]
    cells = [(ln.split("\t") + [""] * (2 + 3 * n_markers))[:2 + 3 * n_markers] for ln in data]
    try:
        arr = np.array([[float(c) if c.strip() else np.nan for c in row] for row in cells],
                       dtype=np.float64).reshape(len(cells), 2 + 3 * n_markers)
    except ValueError as e:
        raise ExportError(f"{path}: a data row is not numbers ({e})") from None
    try:
        return Trajectories(tuple(labels), arr[:, 2:].reshape(len(cells), n_markers, 3) * scale, rate,
                            frames=arr[:, 0].astype(np.int64) - 1, source=str(path))
    except MarkerDataError as e:
        raise ExportError(f"{path}: {e}") from None
