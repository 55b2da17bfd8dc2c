"""C3D and TRC files written a chunk of frames at a time (bounded memory for any take length).

The labels, the first frame and the number of frames are given first (a
streamed take knows them after its first pass); then the frames come in
consecutive chunks, and :meth:`C3DWriter.close` / :meth:`TRCWriter.close`
check that every frame was written and rename the file into place (a failed
or abandoned write leaves no file). Memory holds one chunk.

The bytes are those of :func:`mocap.motion_files.write_c3d` and
:func:`~mocap.motion_files.write_trc` (which write through these classes in
one chunk), whatever the chunks:

- C3D: the header and parameter section are ezc3d's for the same labels,
  rate and first frame (written by ezc3d for one frame; then the header's
  last frame, ``POINT:FRAMES`` and ``ROTATION:DATA_START`` set to the values
  ezc3d writes for the take's frames: the last two are 16-bit words, 65,535
  frames at most and the block number modulo 65,536, as ezc3d 1.7 writes
  them); every sample is four little-endian float32 words (x, y, z mm, 0 when
  missing; the fourth word of :mod:`mocap.motion_files`); the data padded
  with zeros to whole 512-byte blocks.
- TRC: the header, then one tab-separated row a frame.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from mocap.files import atomic_path
from mocap.motion_format import (
    _MIN_RESIDUAL_MM,
    C3D_SCALE,
    ExportError,
    _check_camera_mask,
    _check_labels,
    _point_words,
)
from mocap.trajectories import check_rate

__all__ = ["C3DWriter", "TRCWriter", "TRC_AXES"]

log = logging.getLogger(__name__)

TRC_AXES = {"z-up": np.eye(3), "y-up": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])}
"""Rotation applied to the world coordinates for each TRC axes convention."""

_NA = "NaN"


class _ChunkedFile:
    """A file written into a temporary beside its destination, renamed at :meth:`close`."""

    what = "file"
    suffix = ""

    def __init__(self, path: str | os.PathLike, labels, first_frame: int, n_frames: int,
                 rate_hz: float) -> None:

        self.path = Path(path)
        self.labels = tuple(str(s) for s in labels)
        _check_labels(self.labels, self.what)
        self.rate_hz = check_rate(rate_hz, ExportError)
        self.first_frame = int(first_frame)
        self.n_frames = int(n_frames)
        if self.n_frames < 0:
            raise ExportError(f"{self.what}: n_frames must be >= 0, got {self.n_frames}")
        self.written = 0
        self._atomic = atomic_path(self.path, self.suffix)
        self._tmp = self._atomic.__enter__()
        self._fh = None

    def _check_chunk(self, positions: np.ndarray) -> np.ndarray:

        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[1:] != (len(self.labels), 3):
            raise ExportError(f"{self.what}: a chunk of positions must be (n, {len(self.labels)}, 3), "
                              f"got {pos.shape}")
        if self.written + len(pos) > self.n_frames:
            raise ExportError(f"{self.what}: {self.written + len(pos)} frames written, more than the "
                              f"{self.n_frames} announced")
        return pos

    def close(self) -> Path:
        """Finish the file and move it into place.

        Raises
        ------
        mocap.motion_files.ExportError
            Fewer frames written than announced (the file is discarded).
        """
        if self._fh is None and self.written == self.n_frames and self._tmp is None:
            return self.path
        if self.written != self.n_frames:
            self.discard()
            raise ExportError(f"{self.what} {self.path}: {self.written} frames written of the "
                              f"{self.n_frames} announced (nothing was written)")
        self._finish()
        self._fh.close()
        self._fh = None
        self._atomic.__exit__(None, None, None)
        self._tmp = None
        log.info("wrote %s: %d markers, %d frames at %g Hz", self.path, len(self.labels), self.n_frames,
                 self.rate_hz)
        return self.path

    def _finish(self) -> None:
        pass

    def discard(self) -> None:
        """Abandon the file: the temporary is removed, the destination left as it was."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        if self._tmp is not None:
            with contextlib.suppress(Exception):
                self._atomic.__exit__(RuntimeError, RuntimeError("discarded"), None)
            self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.discard()
        else:
            self.close()


# ---------------------------------------------------------------------- C3D
def _parameters(buf: bytes, start: int) -> dict[tuple[str, str], int]:
    """Byte offset of the data of each (GROUP, PARAMETER) of a C3D parameter section at ``start``."""
    groups: dict[int, str] = {}
    params: dict[tuple[int, str], int] = {}
    i = start + 4
    while i + 2 <= len(buf):
        n, gid = struct.unpack_from("<bb", buf, i)
        if n == 0:
            break
        name = buf[i + 2:i + 2 + abs(n)].decode("ascii", "replace").upper()
        j = i + 2 + abs(n)
        nxt = struct.unpack_from("<h", buf, j)[0]
        if gid < 0:
            groups[-gid] = name
        else:
            ndims = buf[j + 3]
            params[(gid, name)] = j + 4 + ndims
        if nxt == 0:
            break
        i = j + nxt
    return {(groups.get(g, ""), name): at for (g, name), at in params.items()}


class C3DWriter(_ChunkedFile):
    """A float C3D file (points in mm) written a chunk of frames at a time.

    Parameters
    ----------
    path : path-like
    labels : sequence of str
        One per trajectory (non-empty, no tabs or newlines, unique).
    first_frame : int
        Our (0-based) number of the first frame; C3D frame ``first_frame + 1``.
    n_frames : int
        Frames the file will hold (>= 1).
    rate_hz : float
        ``POINT:RATE``, Hz.

    Raises
    ------
    mocap.motion_files.ExportError
        Bad labels or rate, no frame or no trajectory.
    """

    what = "C3D"
    suffix = ".c3d"

    def __init__(self, path: str | os.PathLike, labels, first_frame: int, n_frames: int,
                 rate_hz: float) -> None:

        if int(n_frames) < 1 or not len(labels):
            raise ExportError(f"nothing to write to C3D: {len(labels)} trajectories, {int(n_frames)} frames")
        super().__init__(path, labels, first_frame, n_frames, rate_hz)
        try:
            head, self._data_offset = self._skeleton()
        except BaseException:
            self.discard()
            raise
        self._fh = open(self._tmp, "wb")
        self._fh.write(head)

    def _skeleton(self) -> tuple[bytes, int]:
        """The header and parameter section for this file's frames, and where the data begins."""
        import ezc3d


        m = len(self.labels)
        c3d = ezc3d.c3d()
        point = c3d["parameters"]["POINT"]
        point["RATE"]["value"] = [self.rate_hz]
        point["LABELS"]["value"] = list(self.labels)
        point["UNITS"]["value"] = ["mm"]
        point["SCALE"]["value"] = [C3D_SCALE]
        point["DESCRIPTIONS"]["value"] = [""] * m
        c3d.add_parameter("MANUFACTURER", "SOFTWARE", "mocap-suite")
        c3d["header"]["points"]["first_frame"] = self.first_frame
        c3d["data"]["points"] = np.ones((4, m, 1))
        c3d["data"]["meta_points"] = {"residuals": np.zeros((1, m, 1)),
                                      "camera_masks": np.zeros((7, m, 1), dtype=bool)}
        with tempfile.TemporaryDirectory(prefix="mocap-c3d-") as tmp:
            name = os.path.join(tmp, "skeleton.c3d")
            c3d.write(name)
            raw = Path(name).read_bytes()
        param_block, key, n_points, n_analog = struct.unpack_from("<BBHH", raw, 0)
        data_block = struct.unpack_from("<H", raw, 16)[0]
        start = (param_block - 1) * 512
        if key != 0x50 or n_points != m or n_analog != 0 or raw[start + 3:start + 4] != b"\x54":
            raise ExportError(f"{self.path}: unexpected C3D written by ezc3d (key {key:#x}, {n_points} "
                              f"points, {n_analog} analog words); cannot write it")
        offset = (data_block - 1) * 512
        head = bytearray(raw[:offset])
        params = _parameters(bytes(head), start)
        nbytes = self.n_frames * m * 16
        first_c3d = struct.unpack_from("<H", head, 6)[0]
        struct.pack_into("<H", head, 8, min(first_c3d + self.n_frames - 1, 0xFFFF))
        struct.pack_into("<f", head, 12, C3D_SCALE)
        struct.pack_into("<H", head, params[("POINT", "FRAMES")], min(self.n_frames, 0xFFFF))
        if ("ROTATION", "DATA_START") in params:
            struct.pack_into("<H", head, params[("ROTATION", "DATA_START")],
                             (data_block + nbytes // 512 + 1) & 0xFFFF)
        return bytes(head), offset

    def write(self, positions: np.ndarray, filled: np.ndarray | None = None,
              residual_mm: np.ndarray | None = None, camera_mask: np.ndarray | None = None) -> None:
        """Append consecutive frames.

        Parameters
        ----------
        positions : (n, n_markers, 3) float
            Metres; NaN where a marker is missing.
        filled : (n, n_markers) bool, optional
            Samples filled by interpolation (fourth word 0).
        residual_mm : (n, n_markers) float, optional
            Residual of each measured sample, mm (default 0.01 mm).
        camera_mask : (n, n_markers, n_cams) bool, optional
            The cameras that saw each measured sample.

        Raises
        ------
        mocap.motion_files.ExportError
            Arrays of the wrong shape, or more frames than announced.
        """
        pos_mm = self._check_chunk(positions) * 1e3
        n, m = pos_mm.shape[:2]
        missing = ~np.all(np.isfinite(pos_mm), axis=2)
        if residual_mm is None:
            res = np.full((n, m), _MIN_RESIDUAL_MM)
        else:
            res = np.asarray(residual_mm, dtype=np.float64)
            if res.shape != (n, m):
                raise ExportError(f"residual_mm must be ({n}, {m}), got {res.shape}")
            res = np.nan_to_num(res, nan=_MIN_RESIDUAL_MM)
        fill = np.zeros((n, m), bool) if filled is None else np.asarray(filled, bool)
        if fill.shape != (n, m):
            raise ExportError(f"filled must be ({n}, {m}), got {fill.shape}")
        words = _point_words(res, fill & ~missing, missing, _check_camera_mask(camera_mask, n, m))
        rec = np.empty((n, m, 4), "<f4")
        rec[..., :3] = np.where(missing[..., None], 0.0, pos_mm)
        rec[..., 3] = words
        self._fh.write(rec.tobytes())
        self.written += n

    def _finish(self) -> None:
        nbytes = self.n_frames * len(self.labels) * 16
        self._fh.write(b"\x00" * (-nbytes % 512))


# ---------------------------------------------------------------------- TRC
class TRCWriter(_ChunkedFile):
    """A TRC file (OpenSim's marker format, mm) written a chunk of frames at a time.

    Parameters
    ----------
    path : path-like
    labels : sequence of str
    first_frame : int
        Our (0-based) first frame; TRC ``Frame#`` ``first_frame + 1``.
    n_frames : int
    rate_hz : float
    axes : {"z-up", "y-up"}
        As :func:`mocap.motion_files.write_trc`.
    decimals : int
        Digits after the decimal point of the mm coordinates.

    Raises
    ------
    mocap.motion_files.ExportError
        Bad labels, rate or axes.
    """

    what = "TRC"

    def __init__(self, path: str | os.PathLike, labels, first_frame: int, n_frames: int, rate_hz: float,
                 *, axes: str = "z-up", decimals: int = 4) -> None:

        if axes not in TRC_AXES:
            raise ExportError(f"axes must be one of {sorted(TRC_AXES)}, got {axes!r}")
        super().__init__(path, labels, first_frame, n_frames, rate_hz)
        self.axes = axes
        self.decimals = int(decimals)
        rate, n, m = self.rate_hz, self.n_frames, len(self.labels)
        header = [
            f"PathFileType\t4\t(X/Y/Z)\t{self.path.name}",
            "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
            "\tOrigNumFrames",
            f"{rate:g}\t{rate:g}\t{n}\t{m}\tmm\t{rate:g}\t{self.first_frame + 1}\t{n}",
            "Frame#\tTime\t" + "\t".join(f"{s}\t\t" for s in self.labels).rstrip("\t"),
            "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, m + 1)),
            "",
        ]
        self._fh = open(self._tmp, "w", encoding="utf-8", newline="\n")
        self._fh.write("\n".join(header) + "\n")

    def write(self, positions: np.ndarray) -> None:
        """Append consecutive frames: ``positions`` (n, n_markers, 3) float, metres (NaN missing)."""
        pos = self._check_chunk(positions)
        n = len(pos)
        if not n:
            return
        mm = (pos @ TRC_AXES[self.axes].T) * 1e3
        frames = np.arange(self.first_frame + self.written, self.first_frame + self.written + n)
        body = pd.DataFrame(mm.reshape(n, 3 * len(self.labels)))
        body.insert(0, "time", [f"{t:.6f}" for t in frames / self.rate_hz])  # text: not rounded as mm
        body.insert(0, "frame", frames + 1)
        text = body.to_csv(sep="\t", header=False, index=False, na_rep=_NA, lineterminator="\n",
                           float_format=f"%.{self.decimals}f")
        self._fh.write(text)
        self.written += n
