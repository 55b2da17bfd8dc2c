"""Floor and origin from the L-frame: the world's origin at its corner, x along its long arm, z up.

After the wand calibration the world is the first camera's frame. The
operator lays an L-frame (markers at known positions on the floor) in the
volume; its markers are triangulated from the static frames, identified by
their distances, and a rigid fit (a proper rotation: a mirrored world cannot
come out of it) maps the calibration's frame onto the floor's. Then every
camera must be above the floor and look down at the volume; a calibration
that puts a camera under the floor (an upside-down world) is refused.

The L-frame's known size also checks the wand's: the wand fixes the scale of
the whole calibration, and a wrong wand length scales every camera distance
without changing any reprojection residual, so only an independent length --
the L-frame's -- can reveal it.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from calib.initialise import triangulate_normalised
from calib.rig import Rig
from mocap.errors import MocapError

__all__ = ["FloorError", "FloorResult", "LFrame", "align_to_floor", "find_points",
           "fit_lframe", "transform_rig"]

log = logging.getLogger(__name__)


class FloorError(MocapError):
    """The L-frame cannot be found, does not fit, or the aligned world is implausible."""


@dataclass(frozen=True)
class LFrame:
    """Marker positions of an L-frame in the floor's frame.

    Parameters
    ----------
    markers_m : (n, 3) float
        Marker centres, metres: the corner at ``(0, 0, h)``, the long arm
        along +x, the short along +y, ``h`` the height of the marker centres
        above the floor.

    Examples
    --------
    >>> lf = LFrame.from_xy([(0, 0), (0.2, 0), (0.5, 0), (0, 0.3)], height_m=0.0175)
    >>> lf.markers.shape
    (4, 3)
    """

    markers_m: tuple[tuple[float, float, float], ...]

    def __post_init__(self) -> None:
        m = np.asarray(self.markers_m, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or len(m) < 3 or not np.all(np.isfinite(m)):
            raise FloorError(f"an L-frame needs at least 3 finite (x, y, z) markers, got {m.shape}")
        d = np.linalg.norm(m[:, None] - m[None], axis=-1)[np.triu_indices(len(m), 1)]
        if d.min() <= 0:
            raise FloorError("L-frame markers must be distinct")
        object.__setattr__(self, "markers_m", tuple(tuple(map(float, r)) for r in m))

    @classmethod
    def from_xy(cls, xy: Sequence[Sequence[float]], height_m: float) -> "LFrame":
        """From floor positions ``(x, y)`` (m) and the marker centres' height (m)."""
        xy = np.asarray(xy, dtype=np.float64)
        return cls(tuple(map(tuple, np.column_stack([xy, np.full(len(xy), height_m)]))))

    @property
    def markers(self) -> np.ndarray:
        """(n, 3) float, metres."""
        return np.asarray(self.markers_m)


@dataclass(frozen=True, eq=False)
class FloorResult:
    """The alignment found.

    Attributes
    ----------
    floor_from_world : (4, 4) float
        Maps the calibration's frame to the floor's (proper rotation).
    points : (n, 3) float
        The L-frame markers measured, in the floor's frame, in template order.
    fit_rms_mm : float
        Rigid-fit residual, mm.
    scale : float
        Measured over given L-frame size (1 when the wand length was right).
    camera_heights_m : (n_cams,) float
    axis_z : (n_cams,) float
        z component of each optical axis (negative: looking down).
    warnings : list of str
    """

    floor_from_world: np.ndarray
    points: np.ndarray
    fit_rms_mm: float
    scale: float
    camera_heights_m: np.ndarray
    axis_z: np.ndarray
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """Plain values for reports and the calibration file's metadata."""
        return {"fit_rms_mm": float(self.fit_rms_mm), "scale": float(self.scale),
                "lowest_camera_m": float(self.camera_heights_m.min()),
                "max_axis_z": float(self.axis_z.max())}


# ---------------------------------------------------------------------- correspondence
def find_points(blobs: Sequence[np.ndarray], rig: Rig, tol_px: float = 2.0,
                min_views: int = 3) -> np.ndarray:
    """Triangulate the markers of one static frame from unlabelled blobs.

    Every pair of blobs of two cameras that agrees with their epipolar
    geometry is triangulated; a candidate is kept when at least
    ``min_views`` cameras have a blob within ``tol_px`` of its projection.

    Parameters
    ----------
    blobs : sequence of (n_i, 2) float
        Blob centres of each rig camera, px.
    rig : Rig
        Calibrated cameras.
    tol_px : float
        Epipolar and reprojection tolerance, px.
    min_views : int

    Returns
    -------
    (n_points, 3) float, metres, in the rig's frame (duplicates merged).
    """
    cams = list(rig)
    xn = [c.pixels_to_normalized(np.asarray(b, float).reshape(-1, 2)) if len(b) else np.zeros((0, 2))
          for c, b in zip(cams, blobs)]
    f = np.mean([c.K[0, 0] for c in cams])
    R = np.stack([c.R for c in cams])
    t = np.stack([c.t for c in cams])
    cands = []
    for i, j in itertools.combinations(range(len(cams)), 2):
        a, b = xn[i], xn[j]
        if not len(a) or not len(b):
            continue
        Rij = R[j] @ R[i].T
        tij = t[j] - Rij @ t[i]
        E = np.cross(np.eye(3), tij) @ Rij  # [t]x R
        ha = np.column_stack([a, np.ones(len(a))])
        hb = np.column_stack([b, np.ones(len(b))])
        lines = ha @ E.T  # (na, 3)
        d = np.abs(lines @ hb.T) / np.hypot(lines[:, 0], lines[:, 1])[:, None] * f
        ia, ib = np.nonzero(d < tol_px)
        if not len(ia):
            continue
        x2 = np.stack([a[ia], b[ib]])
        cands.append(triangulate_normalised(R[[i, j]], t[[i, j]], x2))
    if not cands:
        return np.zeros((0, 3))
    X = np.concatenate(cands)
    X = X[np.all(np.isfinite(X), axis=1)]
    # support in every camera
    sup = np.full((len(cams), len(X), 2), np.nan)
    for k, (c, b) in enumerate(zip(cams, blobs)):
        b = np.asarray(b, float).reshape(-1, 2)
        if not len(b) or not len(X):
            continue
        p = c.project(X)
        d = np.linalg.norm(p[:, None] - b[None], axis=-1)
        nearest = np.nanargmin(np.where(np.isfinite(d), d, np.inf), axis=1)
        ok = d[np.arange(len(X)), nearest] < tol_px
        sup[k, ok] = xn[k][nearest[ok]]
    n_views = np.isfinite(sup[..., 0]).sum(axis=0)
    keep = n_views >= min_views
    if not keep.any():
        return np.zeros((0, 3))
    X = triangulate_normalised(R, t, sup[:, keep])
    # merge duplicates (the same marker from several pairs)
    out: list[np.ndarray] = []
    for p in X[np.argsort(-n_views[keep])]:
        if all(np.linalg.norm(p - q) > 0.01 for q in out):
            out.append(p)
    return np.array(out).reshape(-1, 3)


# ---------------------------------------------------------------------- the fit
def _kabsch(A: np.ndarray, B: np.ndarray, proper: bool = True):
    """R, t minimising |R A + t - B| (rows are points)."""
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) if proper else -np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    return R, mb - R @ ma


def fit_lframe(points: np.ndarray, lframe: LFrame, tol_mm: float = 5.0):
    """Identify the L-frame among triangulated points and fit it rigidly.

    Parameters
    ----------
    points : (n, 3) float, metres (n >= number of L-frame markers).
    lframe : LFrame
    tol_mm : float
        Largest acceptable RMS of the fit (after scale), mm.

    Returns
    -------
    R : (3, 3), t : (3,)
        floor_from_world (a proper rotation).
    matched : (n_markers, 3) float
        The points matched to the template's markers, world frame.
    rms_mm : float
    scale : float
        Measured over given size.

    Raises
    ------
    FloorError
        When no set of points has the L-frame's shape, or only its mirror image fits.
    """
    T = lframe.markers
    m = len(T)
    P = np.asarray(points, dtype=np.float64)
    if len(P) < m:
        raise FloorError(f"the L-frame was not found: {len(P)} markers were triangulated in its "
                         f"frames, it has {m}")
    dT = np.linalg.norm(T[:, None] - T[None], axis=-1)
    iu = np.triu_indices(m, 1)
    best = (np.inf, None)
    for perm in itertools.permutations(range(len(P)), m):
        Q = P[list(perm)]
        dQ = np.linalg.norm(Q[:, None] - Q[None], axis=-1)
        s = dQ[iu].sum() / dT[iu].sum()
        e = np.sqrt(np.mean((dQ[iu] / s - dT[iu]) ** 2))
        if e < best[0]:
            best = (e, perm, s)
    e, perm, s = best
    if 1e3 * e > tol_mm:
        raise FloorError(f"no {m} triangulated markers have the L-frame's shape (best distance RMS "
                         f"{1e3 * e:.1f} mm, tolerance {tol_mm} mm)")
    Q = P[list(perm)]
    R, t = _kabsch(Q / s, T)
    rms = 1e3 * np.sqrt(np.mean(np.sum((Q / s @ R.T + t - T) ** 2, axis=1)))
    Rm, tm = _kabsch(Q / s, T, proper=False)
    rms_m = 1e3 * np.sqrt(np.mean(np.sum((Q / s @ Rm.T + tm - T) ** 2, axis=1)))
    if rms > tol_mm:
        raise FloorError(f"the L-frame fits only mirrored (rigid fit {rms:.1f} mm, mirrored "
                         f"{rms_m:.1f} mm): the calibration's world is mirrored" if rms_m < tol_mm
                         else f"the L-frame does not fit rigidly ({rms:.1f} mm RMS)")
    R, t = _kabsch(Q, T)  # rigid: the calibration's scale stays the wand's; s is only checked
    return R, t, Q, float(rms), float(s)


def transform_rig(rig: Rig, floor_from_world: np.ndarray) -> Rig:
    """Re-express every camera in a new world frame (``X_new = R X_old + t``)."""
    R = floor_from_world[:3, :3]
    t = floor_from_world[:3, 3]
    cams = []
    for c in rig:
        Rc = c.R @ R.T
        cams.append(c.replace(R=Rc, t=c.t - Rc @ t))
    return Rig(tuple(cams), metadata=rig.metadata)


def align_to_floor(rig: Rig, frames_blobs: Sequence[Sequence[np.ndarray]], lframe: LFrame,
                   scale_tolerance: float = 0.01, tol_px: float = 2.0) -> tuple[Rig, FloorResult]:
    """Put the world's origin and floor at the L-frame.

    Parameters
    ----------
    rig : Rig
        The calibrated cameras (any world frame).
    frames_blobs : sequence of (sequence of (n_i, 2) float)
        For each static L-frame frame, the blobs of each rig camera, px.
    lframe : LFrame
    scale_tolerance : float
        Largest relative difference between the L-frame's measured and given
        size; beyond it the wand length given is taken to be wrong.
    tol_px : float
        Correspondence tolerance, px.

    Returns
    -------
    rig : Rig
        The cameras in the floor's frame (z up, floor at z = 0).
    result : FloorResult

    Raises
    ------
    FloorError
        If the L-frame is missing or does not fit, if its size disagrees with
        the wand's, or if a camera ends up under the floor.
    """
    if not len(frames_blobs):
        raise FloorError("no L-frame frames: the floor and origin cannot be set")
    pts = [find_points(blobs, rig, tol_px=tol_px) for blobs in frames_blobs]
    allp = np.concatenate([p for p in pts if len(p)] or [np.zeros((0, 3))])
    if len(allp) < len(lframe.markers):
        raise FloorError(f"the L-frame was not found: {len(allp)} markers triangulated in "
                         f"{len(frames_blobs)} L-frame frames (it has {len(lframe.markers)})")
    # cluster the static markers over the frames; keep those seen in at least half of them
    clusters: list[list[np.ndarray]] = []
    for p in allp:
        for cl in clusters:
            if np.linalg.norm(cl[0] - p) < 0.01:
                cl.append(p)
                break
        else:
            clusters.append([p])
    need = max(1, len(frames_blobs) // 2)
    P = np.array([np.median(cl, axis=0) for cl in clusters if len(cl) >= need]).reshape(-1, 3)
    R, t, Q, rms, s = fit_lframe(P, lframe)
    warnings: list[str] = []
    if abs(s - 1) > scale_tolerance:
        way = "long" if s > 1 else "short"
        raise FloorError(f"the L-frame measures {100 * (s - 1):+.2f}% against its given size: the "
                         f"wand length given is probably too {way} by {100 * abs(s - 1):.2f}% "
                         f"(divide it by {s:.4f}); the wand sets the scale, and a wrong length "
                         "leaves the reprojection residuals unchanged")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    out = transform_rig(rig, T)
    heights = out.centers()[:, 2]
    axis_z = np.array([c.R[2, 2] for c in out])  # optical axis in the world: third row of R
    low = [c.name for c, h in zip(out, heights) if not h > 0]
    if low:
        raise FloorError(f"camera(s) {low} end up under the floor after the L-frame alignment: "
                         "the world is upside down or mirrored (a flat L-frame's mirror image fits only "
                         "turned over: is it lying face down, or are its arms swapped?)")
    up = [c.name for c, a in zip(out, axis_z) if a > 0]
    if up:
        warnings.append(f"camera(s) {up} look upward, not down at the volume")
        log.warning(warnings[-1])
    res = FloorResult(floor_from_world=T, points=Q @ R.T + t, fit_rms_mm=rms, scale=s,
                      camera_heights_m=heights, axis_z=axis_z, warnings=warnings)
    return out, res
