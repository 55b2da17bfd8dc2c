"""Reconstructed 3D points against the simulator's 3D truth: found, missed, ghosts, error.

Matching is one-to-one per frame: the Hungarian assignment
(``scipy.optimize.linear_sum_assignment``) of points to true markers on their
distance, pairs further apart than ``max_distance_m`` left unmatched. A point
matched to no marker is a ghost (a false correspondence, or a spurious blob
seen consistently); a marker matched to no point is missed.

What a marker "could" have been reconstructed from is counted from the 2D
side: the cameras in which a detection was matched to it
(:func:`eval.matching.match_detections`), so a marker hidden from all but one
camera is not held against the 3D stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from mocap.errors import MocapError

__all__ = ["PointErrors", "PointsInputError", "cameras_seeing", "ghost_rows", "match_points",
           "summarise_points"]


class PointsInputError(MocapError):
    """A points or truth table cannot be matched (a column missing, a bad distance)."""


def match_points(points: pd.DataFrame, truth3d: pd.DataFrame, max_distance_m: float = 0.02
                 ) -> pd.DataFrame:
    """Pair each reconstructed point with the true marker it stands for.

    Parameters
    ----------
    points : pandas.DataFrame
        3D points: ``frame``, ``x``, ``y``, ``z`` (m), any other columns kept.
    truth3d : pandas.DataFrame
        The scene's truth (``frame``, ``marker``, ``x``, ``y``, ``z`` m).
    max_distance_m : float
        Pairs further apart are not matched.

    Returns
    -------
    pandas.DataFrame
        One row per true marker and frame (the truth's columns, with ``x``,
        ``y``, ``z`` renamed ``x_true`` ...), then ``point_row`` (the row
        position in ``points`` of its point, -1 if missed) and the error
        ``dx_mm``, ``dy_mm``, ``dz_mm``, ``error_mm`` (NaN if missed). The
        points matched to no marker (ghosts) are those :func:`ghost_rows` gives.
    """
    if not max_distance_m > 0:
        raise PointsInputError(f"max_distance_m must be positive, got {max_distance_m!r}")
    for name, table in (("points", points), ("truth3d", truth3d)):
        missing = {"frame", "x", "y", "z"} - set(table.columns)
        if missing:
            raise PointsInputError(f"{name} lacks columns {sorted(missing)}")
    truth = truth3d.reset_index(drop=True).rename(columns={"x": "x_true", "y": "y_true",
                                                          "z": "z_true"})
    row_of = np.full(len(truth), -1, np.int64)
    err = np.full((len(truth), 3), np.nan)
    p_xyz = points[["x", "y", "z"]].to_numpy(np.float64)
    t_xyz = truth[["x_true", "y_true", "z_true"]].to_numpy(np.float64)
    t_groups = truth.groupby("frame", sort=False).indices
    for frame, prow in points.groupby("frame", sort=False).indices.items():
        trow = t_groups.get(frame)
        if trow is None:
            continue
        d = np.linalg.norm(p_xyz[prow, None, :] - t_xyz[None, trow, :], axis=2)
        d = np.where(np.isfinite(d), d, 1e9)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] <= max_distance_m
        row_of[trow[c[ok]]] = prow[r[ok]]
        err[trow[c[ok]]] = p_xyz[prow[r[ok]]] - t_xyz[trow[c[ok]]]
    out = truth.copy()
    out["point_row"] = row_of
    out["dx_mm"], out["dy_mm"], out["dz_mm"] = (1e3 * err).T
    out["error_mm"] = 1e3 * np.linalg.norm(err, axis=1)
    return out


def ghost_rows(matched: pd.DataFrame, n_points: int) -> np.ndarray:
    """Row positions of the points that :func:`match_points` matched to no marker (ghosts).

    Parameters
    ----------
    matched : DataFrame
        :func:`match_points` output.
    n_points : int
        Rows of the points table it was given.

    Returns
    -------
    (n_ghosts,) int64 ndarray
    """
    used = np.zeros(n_points, bool)
    rows = matched["point_row"].to_numpy(np.int64)
    used[rows[rows >= 0]] = True
    return np.flatnonzero(~used)


def cameras_seeing(matched2d: pd.DataFrame) -> pd.DataFrame:
    """Cameras in which each marker was detected, per frame.

    Parameters
    ----------
    matched2d : pandas.DataFrame
        :func:`eval.matching.match_detections` output (``frame``, ``camera``,
        ``marker``, ``kind``).

    Returns
    -------
    pandas.DataFrame
        ``frame``, ``marker``, ``n_cams_detected`` (int).
    """
    m = matched2d[(matched2d["kind"] == "marker") & matched2d["marker"].notna()]
    n = m.groupby(["frame", "marker"])["camera"].nunique()
    out = n.rename("n_cams_detected").reset_index()
    out["marker"] = out["marker"].astype(np.int64)
    return out


@dataclass(frozen=True)
class PointErrors:
    """Headline numbers of a reconstruction against the truth.

    Attributes
    ----------
    markers : int
        True markers (frame x marker) detected in at least ``min_cams`` cameras.
    reconstructed : float
        Fraction of them matched to a point.
    ghosts : float
        Points matched to no marker, as a fraction of all points.
    rms_mm : float
        RMS of the 3D error of the matched points, mm.
    rms_mm_3plus : float
        The same for markers detected in 3 or more cameras.
    median_mm, p95_mm : float
        Of the error's length, mm.
    n_points : int
    """

    markers: int
    reconstructed: float
    ghosts: float
    rms_mm: float
    rms_mm_3plus: float
    median_mm: float
    p95_mm: float
    n_points: int


def summarise_points(matched: pd.DataFrame, seeing: pd.DataFrame | None, n_points: int,
                     min_cams: int = 2) -> PointErrors:
    """Summarise :func:`match_points` (with :func:`cameras_seeing` for what could be seen).

    Parameters
    ----------
    matched : pandas.DataFrame
        :func:`match_points` output.
    seeing : pandas.DataFrame or None
        :func:`cameras_seeing` output; None counts every true marker.
    n_points : int
        Points in the reconstruction (for the ghost fraction).
    min_cams : int
        A marker counts when detected in at least this many cameras.
    """
    m = matched
    if seeing is not None:
        m = m.merge(seeing, on=["frame", "marker"], how="left")
        m["n_cams_detected"] = m["n_cams_detected"].fillna(0).astype(np.int64)
        m = m[m["n_cams_detected"] >= min_cams]
    found = m["point_row"] >= 0
    e = m.loc[found, "error_mm"].to_numpy()
    e3 = e if seeing is None else m.loc[found & (m["n_cams_detected"] >= 3), "error_mm"].to_numpy()
    n_ghost = len(ghost_rows(matched, n_points))

    def rms(v):
        return float(np.sqrt(np.mean(v**2))) if len(v) else np.nan

    return PointErrors(markers=int(len(m)), reconstructed=float(found.mean()) if len(m) else np.nan,
                       ghosts=n_ghost / n_points if n_points else 0.0, rms_mm=rms(e),
                       rms_mm_3plus=rms(e3), median_mm=float(np.median(e)) if len(e) else np.nan,
                       p95_mm=float(np.percentile(e, 95)) if len(e) else np.nan,
                       n_points=int(n_points))
