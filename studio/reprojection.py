"""Reprojection residuals of a take's 3D points in its cameras: overall and per camera and frame.

Split from :mod:`studio.pipeline` (which re-exports both functions).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from calib import Rig

__all__ = ["reprojection_by_camera", "reprojection_summary"]


def _observed(rig: Rig, points: pd.DataFrame, observations: pd.DataFrame):
    """Each observation's point position (m), camera index and observed pixel (px)."""
    if not len(observations) or not len(points):
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64)
    key = pd.MultiIndex.from_arrays([points["frame"].to_numpy(np.int64), points["point"].to_numpy(np.int64)])
    p = key.get_indexer(pd.MultiIndex.from_arrays([observations["frame"].to_numpy(np.int64),
                                                   observations["point"].to_numpy(np.int64)]))
    c = pd.Index(rig.names).get_indexer(observations["camera"].to_numpy(object))
    ok = (p >= 0) & (c >= 0)
    xyz = points[["x", "y", "z"]].to_numpy(np.float64)[p[ok]]
    seen = observations[["x_px", "y_px"]].to_numpy(np.float64)[ok]
    return xyz, c[ok], seen, observations["frame"].to_numpy(np.int64)[ok]


def _residuals(rig: Rig, xyz, cam, seen) -> np.ndarray:
    r = np.full_like(seen, np.nan)
    for ci, camera in enumerate(rig):
        sel = cam == ci
        if sel.any():
            r[sel] = camera.project(xyz[sel]) - seen[sel]
    return r


def reprojection_summary(rig: Rig, points: pd.DataFrame, observations: pd.DataFrame) -> pd.DataFrame:
    """Reprojection residual of each camera over a take: its used views against the 3D points.

    The points may be the final ones (the taped-sphere fit's), so the
    residuals are recomputed, not read from the observations.

    Returns
    -------
    DataFrame
        Indexed by camera: ``views``, ``rms_px`` (per axis), ``p95_px`` (of the
        radial residual).
    """
    xyz, cam, seen, _ = _observed(rig, points, observations)
    r = _residuals(rig, xyz, cam, seen)
    rows = {}
    for ci, name in enumerate(rig.names):
        e = r[cam == ci]
        rows[name] = {"views": len(e),
                      "rms_px": float(np.sqrt(np.mean(e**2))) if len(e) else np.nan,
                      "p95_px": float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 95)) if len(e) else np.nan}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "camera"
    return out


def reprojection_by_camera(rig: Rig, points: pd.DataFrame, observations: pd.DataFrame) -> pd.DataFrame:
    """Per-frame reprojection RMS of each camera (for the recording's plots).

    Returns
    -------
    DataFrame
        ``frame`` and one column ``reprojection_rms_px/<camera>`` per camera
        (NaN where the camera contributed nothing to the frame).
    """
    frames = np.unique(points["frame"].to_numpy(np.int64)) if len(points) else np.zeros(0, np.int64)
    out = pd.DataFrame({"frame": frames})
    xyz, cam, seen, f = _observed(rig, points, observations)
    r2 = np.sum(_residuals(rig, xyz, cam, seen) ** 2, axis=1) / 2  # per axis
    for ci, name in enumerate(rig.names):
        sel = cam == ci
        ms = pd.Series(r2[sel]).groupby(f[sel]).mean()
        out[f"reprojection_rms_px/{name}"] = np.sqrt(ms.reindex(frames).to_numpy())
    return out
