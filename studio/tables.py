"""The summaries of a take's detections and tracks, and the suite's Markdown tables.

The formatter is the base layer's (:func:`mocap.markdown.markdown_table`),
re-exported here for the command line and the reports.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from mocap.markdown import markdown_table, measure_table

__all__ = ["detection_statistics", "markdown_table", "measure_table", "measured", "plural",
           "track_statistics"]


def plural(n: int, word: str) -> str:
    """``n`` and ``word``, with an ``s`` unless ``n`` is 1 (``plural(1, "point")`` is "1 point")."""
    return f"{n} {word}" + ("" if n == 1 else "s")


def detection_statistics(det: pd.DataFrame, cameras: list[str], n_frames: int,
                         judged: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per camera: blobs per image and the fraction judged occluded.

    Parameters
    ----------
    det : DataFrame
        Detections (``frame``, ``camera``, optional ``occluded`` bool).
    cameras : list of str
    n_frames : int
    judged : DataFrame, optional
        The same blobs (same rows, in order) located by an estimator that
        judges occlusion (``two_hypothesis``): its ``occluded`` column is used.

    Returns
    -------
    DataFrame
        Indexed by camera: ``blobs``, ``blobs_per_image``, ``min_per_image``,
        ``max_per_image``, ``occluded_pct`` (NaN when the estimator does not judge it).
    """
    src = det
    if judged is not None and len(judged) == len(det):
        src = judged
    per_image = det.groupby(["camera", "frame"]).size()
    rows = {}
    for cam in cameras:
        counts = per_image.xs(cam, level="camera") if cam in per_image.index.get_level_values(0) \
            else pd.Series(dtype=np.int64)
        n = int(counts.sum())
        full = np.concatenate([counts.to_numpy(np.int64), np.zeros(max(n_frames - len(counts), 0),
                                                                   np.int64)])
        occ = src.loc[src["camera"] == cam, "occluded"] if "occluded" in src else None
        rows[cam] = {"blobs": n, "blobs_per_image": n / max(n_frames, 1),
                     "min_per_image": int(full.min()) if len(full) else 0,
                     "max_per_image": int(full.max()) if len(full) else 0,
                     "occluded_pct": 100.0 * float(occ.astype(bool).mean())
                     if occ is not None and len(occ) else np.nan}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "camera"
    return out


def track_statistics(points: pd.DataFrame) -> dict[str, Any]:
    """Tracks of a tracked points table: how many, their lengths, points left out, gaps filled.

    Returns
    -------
    dict
        ``tracks``, ``length_min`` / ``length_median`` / ``length_max``
        (frames spanned, filled ones included), ``measured_median`` (measured
        points of a track), ``untracked`` (points in no track), ``filled``
        (points interpolated into gaps), ``gaps`` (runs of filled frames).
    """
    if "track" not in points or not len(points):
        return {"tracks": 0, "untracked": len(points), "filled": 0, "gaps": 0}
    kept = points[points["track"] >= 0]
    filled = kept["filled"].to_numpy(bool) if "filled" in kept else np.zeros(len(kept), bool)
    g = kept.assign(_filled=filled).sort_values(["track", "frame"]).groupby("track")
    span = g["frame"].agg(lambda f: int(f.max() - f.min() + 1))
    measured = g["_filled"].agg(lambda v: int((~v.to_numpy(bool)).sum()))
    # A gap is a run of filled frames: a filled point whose predecessor in its track is not filled.
    fl = g["_filled"].apply(lambda v: int(np.sum(np.diff(np.concatenate([[0], v.to_numpy(np.int8)])) == 1)))
    return {"tracks": int(len(span)), "length_min": int(span.min()) if len(span) else 0,
            "length_median": float(span.median()) if len(span) else np.nan,
            "length_max": int(span.max()) if len(span) else 0,
            "measured_median": float(measured.median()) if len(measured) else np.nan,
            "untracked": int((points["track"] < 0).sum()), "filled": int(filled.sum()),
            "gaps": int(fl.sum()) if len(fl) else 0}


def measured(points: pd.DataFrame) -> pd.DataFrame:
    """The points measured (not filled in a gap), row positions reset."""
    if "filled" in points:
        points = points[~points["filled"].to_numpy(bool)]
    return points.reset_index(drop=True)
