"""The detections table as :func:`triangulate.reconstruct` reads it: checked columns, blob ids, observations.

The table is read once (its columns as the table's own arrays, never
written to), its camera names mapped to rig indices by a hash look-up,
its blob ids checked unique; then :func:`read_blobs` lists every usable
centre (a blob's centre, then the alternative centres of occluded blobs),
undistorts them in one call and sorts them by frame and camera for the
search (:func:`triangulate.matching.match_frames`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pandas as pd

from calib import Rig
from triangulate.ghosts import duplicate_rows
from triangulate.matching import _changes
from triangulate.views import RigArrays, TriangulationInputError, undistort_rows

__all__ = ["Blobs", "blob_ids", "blob_rows", "observed_pixels", "read_blobs"]

log = logging.getLogger(__name__)

_REQUIRED = ("frame", "camera", "x", "y")

def blob_ids(detections: pd.DataFrame) -> np.ndarray:
    """The ``blob_id`` of each row of a detections table, (n,) int64.

    A table without the column (one made by hand) takes its row positions
    as ids.

    Raises
    ------
    TriangulationInputError
        If the ids are not integers or not unique.
    """
    if "blob_id" not in detections.columns:
        return np.arange(len(detections), dtype=np.int64)
    ids = detections["blob_id"].to_numpy()
    if ids.dtype.kind not in "iu":
        raise TriangulationInputError(f"detections' blob_id column must be integers, got {ids.dtype}")
    ids = ids.astype(np.int64, copy=False)
    if len(ids) > 1 and not pd.Index(ids).is_unique:  # (a hash look-up: a sort costs 5 times more)
        srt = np.sort(ids)
        dup = srt[1:][srt[1:] == srt[:-1]]
        if len(dup):
            raise TriangulationInputError(
                f"detections' blob_id must be unique, but {len(dup)} are repeated (e.g. {int(dup[0])}): "
                "a table concatenated from several takes? give each take its own ids")
    return ids


def blob_rows(ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row positions of blob ids ``wanted`` (any shape, int) among ``ids`` ((n,) int, unique).

    Raises
    ------
    TriangulationInputError
        If an id of ``wanted`` is not in ``ids``.
    """
    wanted = np.asarray(wanted, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    pos = np.minimum(np.searchsorted(ids[order], wanted), max(len(ids) - 1, 0))
    if wanted.size and (not len(ids) or not np.array_equal(ids[order][pos], wanted)):
        raise TriangulationInputError("observations name blob_id(s) that the detections table does not have")
    return order[pos]


def observed_pixels(detections: pd.DataFrame, blob_id: np.ndarray, used_alt: np.ndarray) -> np.ndarray:
    """The pixel a view observed: its blob's centre, or its alternative centre where chosen.

    Parameters
    ----------
    detections : DataFrame
        ``x``, ``y`` (px), optionally ``x_alt``, ``y_alt``, and ``blob_id``
        (else row positions are the ids, as :func:`blob_ids`).
    blob_id : (n,) int
        The blobs of the views (ids in ``detections``).
    used_alt : (n,) bool
        Whether each view used the alternative centre.

    Returns
    -------
    (n, 2) float64 ndarray
        The observed pixels, distorted px.

    Raises
    ------
    TriangulationInputError
        If a ``blob_id`` is not in ``detections``.
    """
    rows = blob_rows(blob_ids(detections), blob_id)
    xy = detections[["x", "y"]].to_numpy(np.float64)[rows]
    if "x_alt" in detections.columns and np.any(used_alt):
        alt = detections[["x_alt", "y_alt"]].to_numpy(np.float64)[rows]
        xy = np.where(np.asarray(used_alt, bool)[:, None], alt, xy)
    return xy


# ---------------------------------------------------------------------- whole table
def _column(df: pd.DataFrame, name: str, dtype) -> tuple[np.ndarray, bool]:
    """A column as a numpy array of ``dtype``, and whether it was stored so.

    Without building a Series where the column already is such an array
    (a Series costs tens of microseconds, a frame's whole search a few hundred).
    """
    try:
        arr = df._get_column_array(df.columns.get_loc(name))
    except (AttributeError, TypeError, KeyError, ValueError):  # a pandas without it, duplicate names
        arr = None
    if isinstance(arr, np.ndarray) and arr.dtype == dtype and arr.ndim == 1:
        return arr, True
    return df[name].to_numpy(dtype), False


def _camera_index(rig: Rig, detections: pd.DataFrame) -> tuple[np.ndarray, np.ndarray | None]:
    """Rig index of each row's camera, (n,) int, -1 for a name the rig does not have; the names.

    By the table's distinct names (a dictionary look-up each), not a pandas index per row.
    The columns read are the table's own arrays: never written to. The names (an object
    array) are returned only where some camera is unknown (for the message), else None.
    """
    try:
        raw = detections._get_column_array(detections.columns.get_loc("camera"))
    except (AttributeError, TypeError, KeyError, ValueError):
        raw = detections["camera"].to_numpy()
    lut = {n: i for i, n in enumerate(rig.names)}
    arrow = getattr(raw, "_pa_array", None) if len(raw) > 4096 else None
    if arrow is not None:  # an Arrow string column: pyarrow's hash look-up of the rig's names (nulls: -1)
        import pyarrow as pa  # (an Arrow-backed column: pyarrow is there)
        import pyarrow.compute as pc

        try:
            found = pc.index_in(arrow, value_set=pa.array(list(rig.names), arrow.type))
            cam = found.fill_null(-1).to_numpy().astype(np.int64)
            return cam, (np.asarray(raw, dtype=object) if (cam < 0).any() else None)
        except (TypeError, ValueError, pa.ArrowException):
            pass
    if len(raw) <= 4096:  # a frame's table: a look-up per row costs less than a factorisation
        values = raw.tolist() if hasattr(raw, "tolist") else list(raw)
        cam = np.fromiter((lut.get(v, -1) if isinstance(v, str) else -1 for v in values), np.int64,
                          len(values))
    else:
        if isinstance(raw, pd.api.extensions.ExtensionArray):
            codes, uniq = raw.factorize()  # a string column: its own (compiled) factorisation
        else:
            codes, uniq = pd.factorize(np.asarray(raw, dtype=object))  # NaN / None: code -1
        index = np.array([lut.get(u, -1) if isinstance(u, str) else -1 for u in uniq] + [-1], dtype=np.int64)
        cam = index[codes]
    return cam, (np.asarray(raw, dtype=object) if (cam < 0).any() else None)


def _check_detections(rig: Rig, detections: pd.DataFrame):
    """Validate the detections table; returns the camera index (n,) int and the columns used."""
    if not isinstance(detections, pd.DataFrame):
        raise TriangulationInputError(
            f"detections must be a pandas DataFrame, got {type(detections).__name__}")
    names = detections.columns
    missing = [c for c in _REQUIRED if c not in names]
    if missing:
        raise TriangulationInputError(f"detections lack column(s) {missing} (need {list(_REQUIRED)})")
    cam, values = _camera_index(rig, detections)
    if values is not None:
        unknown = sorted(set(map(str, values[cam < 0])))
        raise TriangulationInputError(
            f"detections name camera(s) {unknown} that the rig does not have (rig: {rig.names})")
    try:
        frame, exact = _column(detections, "frame", np.dtype(np.int64))
    except (TypeError, ValueError):
        raise TriangulationInputError("detections' frame column must be integers") from None
    if len(frame) and not exact and not np.array_equal(frame, detections["frame"].to_numpy()):
        raise TriangulationInputError("detections' frame column must be integers")
    cols = {"frame": frame}
    f8 = np.dtype(np.float64)
    for c in ("x", "y", "x_alt", "y_alt", "sigma_px"):
        if c in names:
            cols[c] = _column(detections, c, f8)[0]
            if c != "sigma_px" and np.isinf(cols[c]).any():
                raise TriangulationInputError(f"detections' column {c!r} has infinite values")
    if "occluded" in names:
        occ, exact = _column(detections, "occluded", np.dtype(bool))
        cols["occluded"] = occ if exact else detections["occluded"].to_numpy().astype(bool)
    return cam, cols

@dataclass(frozen=True, eq=False)
class Blobs:
    """A detections table's usable centres, as the search and the solver read them.

    Attributes
    ----------
    ids : (n_det,) int64
        ``blob_id`` of each row (:func:`blob_ids`).
    frames : (F,) int64
        Every frame of the table.
    n_usable : int
        Rows with a finite centre (a repeated row counted once).
    columns : dict of str to ndarray
        The table's columns read (``frame``, ``x``, ``y``, and as present
        ``x_alt``, ``y_alt``, ``sigma_px``, ``occluded``), (n_det,) each.
    px1, px2 : (n_det + 1, 2) float64
        Each row's centre and alternative centre, distorted px (NaN none;
        the last row a NaN pad for index -1).
    n1, n2 : (n_det + 1, 2) float64
        The same, undistorted normalised coordinates.
    row, cam, frame : (M,) int64
        The observations (every usable centre, then the alternative
        centres) sorted by frame then camera: detection row, rig camera, frame.
    nrm : (M, 2) float64
        Their normalised coordinates.
    bounds : (n_frames_seen + 1,) int64
        First observation of each frame with observations, then M.
    local_blob : (M,) int64
        Each observation's blob within its frame (:func:`blob_in_frame`).
    """

    ids: np.ndarray
    frames: np.ndarray
    n_usable: int
    columns: dict
    px1: np.ndarray
    px2: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    row: np.ndarray
    cam: np.ndarray
    frame: np.ndarray
    nrm: np.ndarray
    bounds: np.ndarray
    local_blob: np.ndarray

    @property
    def n_det(self) -> int:
        """Rows of the table."""
        return len(self.ids)


def read_blobs(rig: Rig, cams: RigArrays, detections: pd.DataFrame) -> Blobs:
    """Check a detections table and list its usable centres, undistorted, by frame and camera.

    Parameters
    ----------
    rig : Rig
    cams : RigArrays
        ``rig_arrays(rig)``.
    detections : DataFrame
        :func:`triangulate.reconstruct`'s table.

    Returns
    -------
    Blobs

    Raises
    ------
    TriangulationInputError
        A missing column, an unknown camera, non-integer frames, infinite
        coordinates, repeated blob ids.
    """
    cam, col = _check_detections(rig, detections)
    ids = blob_ids(detections)
    frame = col["frame"]
    sorted_frames = len(frame) < 2 or bool((frame[1:] >= frame[:-1]).all())
    frames_all = frame[_changes(frame)] if sorted_frames else np.unique(frame)
    n_det = len(detections)
    x, y = col["x"], col["y"]
    has_alt = "x_alt" in col and "y_alt" in col
    xa = col["x_alt"] if has_alt else np.full(n_det, np.nan)
    ya = col["y_alt"] if has_alt else np.full(n_det, np.nan)
    if "occluded" in col:
        occ = col["occluded"]
        xa = np.where(occ, xa, np.nan)
        ya = np.where(occ, ya, np.nan)
    px1 = np.empty((n_det + 1, 2))  # each row's two centres, px; index -1: NaN
    px1[:n_det, 0], px1[:n_det, 1], px1[n_det] = x, y, np.nan
    px2 = np.empty((n_det + 1, 2))
    px2[:n_det, 0], px2[:n_det, 1], px2[n_det] = xa, ya, np.nan
    ok = np.isfinite(x) & np.isfinite(y)
    dup = duplicate_rows(frame, cam, x, y, ok)
    if dup.any():
        log.warning("reconstruct: %d detection rows repeat another row's frame, camera and centre; "
                    "each is used once", int(dup.sum()))
        ok &= ~dup
    alt = ok & np.isfinite(xa) & np.isfinite(ya)
    r_ok, r_alt = np.flatnonzero(ok), np.flatnonzero(alt)
    # Observations: every usable blob's centre, then the alternative centres.
    o_row = np.concatenate([r_ok, r_alt]) if len(r_alt) else r_ok
    o_cam, o_frame = cam[o_row], frame[o_row]
    o_xy = np.take(px1, r_ok, axis=0) if not len(r_alt) else \
        np.concatenate([np.take(px1, r_ok, axis=0), np.take(px2, r_alt, axis=0)])
    o_nrm = undistort_rows(cams, o_cam, o_xy)
    n1 = np.full((n_det + 1, 2), np.nan)  # normalised coordinates of each row's two centres
    n2 = np.full((n_det + 1, 2), np.nan)
    n1[r_ok] = o_nrm[:len(r_ok)]
    n2[r_alt] = o_nrm[len(r_ok):]
    fine = np.isfinite(o_nrm[:, 0]) & np.isfinite(o_nrm[:, 1])
    order = np.flatnonzero(fine)
    order = order[_by_frame_and_camera(o_frame[order], o_cam[order], len(cams.names))]
    o_row, o_cam, o_frame, o_nrm = o_row[order], o_cam[order], o_frame[order], np.take(o_nrm, order, axis=0)
    bounds = np.append(np.flatnonzero(_changes(o_frame)), len(o_frame)) if len(o_row) else np.zeros(1, int)
    return Blobs(ids, frames_all, int(ok.sum()), col, px1, px2, n1, n2, o_row, o_cam, o_frame, o_nrm, bounds,
                 blob_in_frame(o_row, o_frame))


def _by_frame_and_camera(frame: np.ndarray, cam: np.ndarray, n_cams: int) -> np.ndarray:
    """The stable order by frame then camera, (n,) int: ``np.lexsort((cam, frame))``.

    One stable sort of the key ``(frame - first) * n_cams + cam`` (a third less than the
    two keys' sort) where it cannot overflow; as int16 where it fits (a block of frames),
    which numpy sorts by radix.
    """
    if not len(frame):
        return np.zeros(0, dtype=np.int64)
    lo, hi = int(frame.min()), int(frame.max())
    if hi - lo >= (1 << 62) // max(n_cams, 1):
        return np.lexsort((cam, frame))
    key = (frame - lo) * n_cams + cam
    if (hi - lo + 1) * n_cams <= np.iinfo(np.int16).max:  # a block of frames: numpy's radix sort, 5x faster
        key = key.astype(np.int16)
    return np.argsort(key, kind="stable")


def blob_in_frame(row: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Blob index within its frame of each observation: the rank of its row among the frame's rows.

    ``row``, ``frame`` : (M,) int, observations sorted by frame (the two centres
    of a blob share its row). Returns (M,) int, ``0 ..`` in each frame.

    Where the rows' frames ascend with the rows (a table sorted by frame; a
    row in one frame), the rank is a running count of the rows present,
    without a sort.
    """
    if not len(row):
        return np.zeros(0, dtype=np.int64)
    n = int(row.max()) + 1
    present = np.zeros(n, dtype=bool)
    present[row] = True
    rows = np.flatnonzero(present)
    frame_of = np.empty(n, dtype=np.int64)
    frame_of[row] = frame
    f = frame_of[rows]
    if np.array_equal(frame_of[row], frame) and bool((f[1:] >= f[:-1]).all()):  # each row of one frame
        dense = np.cumsum(present) - 1  # rank of each present row among all present rows
        starts = np.flatnonzero(_changes(f))  # the first present row of each frame
        first = np.repeat(dense[rows[starts]], np.diff(np.append(starts, len(rows))))
        local = np.empty(n, dtype=np.int64)
        local[rows] = dense[rows] - first
        return local[row]
    return _blob_in_frame_sorted(row, frame)


def _blob_in_frame_sorted(row: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """:func:`blob_in_frame` by a sort of the observations by frame and row (any row order).

    ``row``, ``frame`` : (M,) int, observations sorted by frame (the two centres
    of a blob share its row). Returns (M,) int, ``0 ..`` in each frame.
    """
    if not len(row):
        return np.zeros(0, dtype=np.int64)
    srt = np.lexsort((row, frame))
    r, f = row[srt], frame[srt]
    dense = np.cumsum(_changes(r)) - 1
    start = np.flatnonzero(_changes(f))
    first = np.repeat(dense[start], np.diff(np.append(start, len(r))))
    out = np.empty(len(row), dtype=np.int64)
    out[srt] = dense - first
    return out
