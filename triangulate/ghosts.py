"""Ghost suppression of :func:`triangulate.reconstruct`: what a real marker must satisfy.

Four checks, each vectorised over all frames, applied after the one-frame
search (:mod:`triangulate.matching`, whose semantics they leave alone):

- **Duplicated detections** (:func:`duplicate_rows`): rows of one frame and
  camera with the same centre would each make a point; all but the first
  are dropped, with a warning giving their count.
- **Two-view points only when unambiguous** (:func:`ambiguous_pairs`): a
  point of two views is kept only if neither view has another blob within
  the epipolar tolerance of the other view's ray (a second blob on the same
  epipolar line means the pair may be a chance alignment, and which blob is
  the marker cannot be told). A blob that a point of three or more views
  or another two-view point already uses does not count: each blob is one
  marker's, so it leaves the pair no other reading.
- **Two-view points only when they last** (:func:`unsupported_pairs`): a
  chance pair of stray blobs is a point of one frame, anywhere on two rays;
  a marker is there the frame before or after too. A point of two views is
  kept only if some point of a neighbouring frame lies within a radius.
- **The capture volume** (:func:`outside_volume`): a point must lie in front
  of, and inside the image of, at least two cameras (where a marker can be
  seen at all); with a floor calibration it must not lie more than a margin
  below the floor (z = 0); an optional box (world axes, metres) bounds it
  further.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from triangulate.views import RigArrays, _to_cameras, project_views

try:
    from triangulate import _match  # the compiled kernel (triangulate/_match.c): the same test
except ImportError:  # not built: numpy
    _match = None

__all__ = ["ambiguous_pairs", "duplicate_rows", "has_floor", "in_view", "outside_volume", "unsupported_pairs"]

log = logging.getLogger(__name__)


def has_floor(metadata: dict) -> bool:
    """Whether a rig's metadata says its world was put on a floor (z = 0 the floor, z up).

    A calibration aligned to an L-frame writes a ``floor`` table (see
    :func:`calib.calibrate_take`); a rig whose metadata has ``floor = true``
    (a simulated studio, a rig made by hand) counts too.
    """
    floor = metadata.get("floor")
    return bool(floor) if not isinstance(floor, dict) else True


def duplicate_rows(frame: np.ndarray, cam: np.ndarray, x: np.ndarray, y: np.ndarray,
                   usable: np.ndarray) -> np.ndarray:
    """Rows repeating an earlier usable row of the same frame, camera and centre.

    Parameters
    ----------
    frame, cam : (n,) int
        Each detection's frame and camera index.
    x, y : (n,) float, px
        Its centre.
    usable : (n,) bool
        Rows considered (finite centres).

    Returns
    -------
    (n,) bool
        True for every duplicate but the first (in row order) of each group.
    """
    idx = np.flatnonzero(usable)
    dup = np.zeros(len(frame), dtype=bool)
    if len(idx) < 2:
        return dup
    if pd.Index(x[idx]).is_unique:  # no two centres share an x: nothing repeats (the usual table; a hash
        return dup                  # look-up, a fifth of a sort's cost; 0.0 and -0.0 count as one x)
    order = idx[np.lexsort((idx, y[idx], x[idx], cam[idx], frame[idx]))]
    same = ((frame[order][1:] == frame[order][:-1]) & (cam[order][1:] == cam[order][:-1])
            & (x[order][1:] == x[order][:-1]) & (y[order][1:] == y[order][:-1]))
    dup[order[1:][same]] = True
    return dup


def _unit_rays(cams: RigArrays, cam: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    R = np.take(cams.R, cam, axis=0)
    v = np.einsum("nji,nj->ni", R, np.column_stack([nrm, np.ones(len(nrm))]))  # R^T (x, y, 1)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def ambiguous_pairs(cams: RigArrays, frame: np.ndarray, cam: np.ndarray, row: np.ndarray, nrm: np.ndarray,
                    p: np.ndarray, q: np.ndarray, tol_px: float, explained: np.ndarray | None = None
                    ) -> np.ndarray:
    """Which two-view points (p, q) have another candidate on an epipolar line, (k,) bool.

    Parameters
    ----------
    cams : RigArrays
    frame, cam, row : (M,) int
        Each observation's frame, camera index and detection row, sorted by
        frame then camera.
    nrm : (M, 2) float
        Undistorted normalised coordinates of the observations.
    p, q : (k,) int
        The two observations of each two-view point (different cameras).
    tol_px : float
        Epipolar tolerance, px (of the camera the distance is measured in).
    explained : (M,) bool, optional
        Observations that do not compete: blobs another point already
        explains (a verified point of three or more views, a better pair).
        Such a blob cannot be this marker's view as well (each blob is one
        marker), so it leaves the pair's blobs no other reading.

    Returns
    -------
    (k,) bool
        True where another observation (not of the same detection, not
        ``explained``) of ``q``'s camera lies within ``tol_px`` of ``p``'s
        epipolar line, or one of ``p``'s camera within ``tol_px`` of ``q``'s.
    """
    k = len(p)
    out = np.zeros(k, dtype=bool)
    if not k:
        return out
    if explained is not None and np.any(explained):
        keep = ~np.asarray(explained, dtype=bool)
        keep[p] = keep[q] = True  # the pair's own views are judged, whatever the mask says
        new = np.cumsum(keep) - 1
        frame, cam, row, nrm = frame[keep], cam[keep], row[keep], nrm[keep]
        p, q = new[p], new[q]
    n_cams = len(cams.names)
    key = frame * n_cams + cam  # sorted
    if _match is not None and hasattr(_match, "ambiguous"):  # (a kernel built before it: numpy)
        i8, f8 = np.int64, np.float64
        flags = np.zeros(k, dtype=np.uint8)
        _match.ambiguous(np.ascontiguousarray(key, i8), np.ascontiguousarray(cam, i8),
                         np.ascontiguousarray(row, i8), np.ascontiguousarray(nrm, f8),
                         np.ascontiguousarray(cams.R, f8), np.ascontiguousarray(cams.centers, f8),
                         np.ascontiguousarray(cams.focal, f8), np.ascontiguousarray(p, i8),
                         np.ascontiguousarray(q, i8), n_cams, float(tol_px), flags)
        return flags.view(bool)
    d = _unit_rays(cams, cam, nrm)
    for a, b in ((p, q), (q, p)):  # the ray of a, the other blobs of b's camera
        lo = np.searchsorted(key, key[b], side="left")
        hi = np.searchsorted(key, key[b], side="right")
        cnt = hi - lo
        owner = np.repeat(np.arange(k), cnt)
        r = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)
        base = cams.centers[cam[b]] - cams.centers[cam[a]]  # (k, 3)
        nv = np.cross(base, d[a])
        nv /= np.linalg.norm(nv, axis=1, keepdims=True)
        e = np.abs(np.einsum("ij,ij->i", nv[owner], d[r])) * cams.focal[cam[r]]
        hit = (e <= tol_px) & (row[r] != row[b[owner]])
        out |= np.bincount(owner[hit], minlength=k) > 0
    return out


def in_view(cams: RigArrays, sizes: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Which cameras have each point in their image, (n_cams, N) bool.

    In front of the camera and its distorted projection within the image
    (``sizes`` (n_cams, 2) px: width, height); ``X`` (N, 3) m.
    """
    front = _to_cameras(cams, X)[..., 2] > 0  # (n_cams, N)
    px = project_views(cams, X)
    with np.errstate(invalid="ignore"):
        return (front & (px[..., 0] >= 0) & (px[..., 1] >= 0)
                & (px[..., 0] <= sizes[:, 0:1]) & (px[..., 1] <= sizes[:, 1:2]))


def outside_volume(cams: RigArrays, sizes: np.ndarray, X: np.ndarray, *, floor_margin_m: float | None,
                   box: tuple[np.ndarray, np.ndarray] | None,
                   n_views: np.ndarray | None = None) -> np.ndarray:
    """Which points lie outside the capture volume, (N,) bool.

    Parameters
    ----------
    cams : RigArrays
    sizes : (n_cams, 2) float, px
        Each camera's image width and height.
    X : (N, 3) float, m
        The points, world frame.
    floor_margin_m : float or None
        Points lower than ``-floor_margin_m`` (z, m) are outside; None: no floor rule.
    box : ((3,), (3,)) float, m, or None
        The box's lowest and highest corner, world axes: points outside it are outside.
    n_views : (N,) int, optional
        Views each point was solved from: a point of three or more consistent
        views is in those cameras' images, so only the others are projected.

    Returns
    -------
    (N,) bool
        True where fewer than two cameras see the point in their image
        (in front of them, the distorted projection within the image), or
        below the floor margin, or outside the box.
    """
    if not len(X):
        return np.zeros(0, dtype=bool)
    out = np.zeros(len(X), dtype=bool)
    check = np.arange(len(X)) if n_views is None else np.flatnonzero(np.asarray(n_views) < 3)
    if len(check):
        out[check] = in_view(cams, sizes, X[check]).sum(axis=0) < 2
    if floor_margin_m is not None:
        out |= X[:, 2] < -floor_margin_m
    if box is not None:
        out |= ((X < box[0]) | (X > box[1])).any(axis=1)
    return out


def _near_in_frame(frame: np.ndarray, X: np.ndarray, idx: np.ndarray, df: int, r2: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """For the points ``idx``: whether frame ``frame + df`` has points, and one within ``sqrt(r2)``.

    ``frame`` (N,) int ascending, ``X`` (N, 3) float m, ``idx`` (k,) int;
    returns two (k,) bool. The compiled kernel (``_match.near_in_frame``)
    runs the same comparisons, formula for formula.
    """
    if _match is not None and hasattr(_match, "near_in_frame"):  # (a kernel built before it: numpy)
        has = np.zeros(len(idx), dtype=np.uint8)
        near = np.zeros(len(idx), dtype=np.uint8)
        _match.near_in_frame(np.ascontiguousarray(frame, np.int64), np.ascontiguousarray(X, np.float64),
                             np.ascontiguousarray(idx, np.int64), int(df), float(r2), has, near)
        return has.view(bool), near.view(bool)
    lo = np.searchsorted(frame, frame[idx] + df, side="left")
    hi = np.searchsorted(frame, frame[idx] + df, side="right")
    cnt = hi - lo
    near = np.zeros(len(idx), dtype=bool)
    if cnt.any():
        owner = np.repeat(np.arange(len(idx)), cnt)
        other = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)
        e = X[other] - X[idx[owner]]
        near = np.bincount(owner[(e * e).sum(axis=1) <= r2], minlength=len(idx)) > 0
    return cnt > 0, near


def unsupported_pairs(frame: np.ndarray, X: np.ndarray, n_views: np.ndarray, radius_m: float) -> np.ndarray:
    """Which two-view points have no point of a neighbouring frame within ``radius_m``, (N,) bool.

    Parameters
    ----------
    frame : (N,) int
        Each point's frame, ascending.
    X : (N, 3) float, m
        The points.
    n_views : (N,) int
        Views each point was solved from: only points of two are judged.
    radius_m : float
        How far the point of the frame before or after may lie, m (a marker's
        travel in one frame, with margin).

    Returns
    -------
    (N,) bool
        True for the two-view points that a neighbouring frame (``frame - 1``
        or ``frame + 1``) has points in, none of them within ``radius_m``. A
        neighbouring frame judges only when it continues the frame: it has
        points, and at least half of the frame's points of 3+ views (if it has
        any) have one within ``radius_m`` there. So a frame whose neighbours
        have no point (a single frame) is not judged, nor are frames that are
        independent poses (a bar placed anew each frame): nothing there says
        the marker would be seen again.
    """
    out = np.zeros(len(frame), dtype=bool)
    n_views = np.asarray(n_views)
    two = np.flatnonzero(n_views == 2)
    if not len(two):
        return out
    r2 = float(radius_m) ** 2
    frames, slot = np.unique(frame, return_inverse=True)
    verified = np.flatnonzero(n_views >= 3)
    n_verified = np.bincount(slot[verified], minlength=len(frames))
    judged = np.zeros(len(two), dtype=bool)
    near = np.zeros(len(two), dtype=bool)
    for df in (-1, 1):
        _, v_near = _near_in_frame(frame, X, verified, df, r2)
        continued = np.bincount(slot[verified[v_near]], minlength=len(frames))
        continues = (n_verified == 0) | (2 * continued >= n_verified)  # (n_frames,) bool
        has, hit = _near_in_frame(frame, X, two, df, r2)
        ok = has & continues[slot[two]]
        judged |= ok
        near |= hit
    out[two] = judged & ~near
    return out
