"""Detections against the simulator's 2D truth: which blob is which marker, and how far off.

Matching is one-to-one per image (camera and frame): the Hungarian assignment
(``scipy.optimize.linear_sum_assignment``) of detections to truth rows on the
distance to the truth's silhouette-ellipse centre, pairs further apart than
``max_distance_px`` left unmatched.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

__all__ = ["match_detections", "summarise_errors"]


def match_detections(detections: pd.DataFrame, truth2d: pd.DataFrame,
                     max_distance_px: float = 3.0) -> pd.DataFrame:
    """Pair each detection with the marker (or glint) it images.

    Parameters
    ----------
    detections : DataFrame
        Columns ``frame``, ``camera``, ``x``, ``y`` (px) at least (``detect`` output).
    truth2d : DataFrame
        The take's 2D truth (``datasets.render.TRUTH2D_COLUMNS``).
    max_distance_px : float
        Pairs further apart are not matched.

    Returns
    -------
    DataFrame
        The detections with the matched truth's ``marker``, ``kind``,
        ``x_ellipse``, ``y_ellipse``, ``x_proj``, ``y_proj``,
        ``visible_fraction``, ``occluded`` (as ``true_occluded``), ``saturated``,
        ``semi_minor_px``, and ``dx``, ``dy`` (estimate minus ellipse centre,
        px); NaN where unmatched. ``truth.attrs["unmatched"]`` is not used; see
        :func:`summarise_errors` for the misses.
    """
    cols = ["marker", "kind", "x_ellipse", "y_ellipse", "x_proj", "y_proj", "visible_fraction",
            "occluded", "saturated", "semi_minor_px"]
    out = detections.reset_index(drop=True).copy()
    matched = {c: np.full(len(out), np.nan, dtype=object if c == "kind" else np.float64)
               for c in cols}
    groups = truth2d.groupby(["frame", "camera"], sort=False).indices
    for (frame, cam), rows in out.groupby(["frame", "camera"], sort=False).indices.items():
        trows = groups.get((frame, cam))
        if trows is None:
            continue
        t = truth2d.iloc[trows]
        xy = out.loc[rows, ["x", "y"]].to_numpy(np.float64)
        txy = t[["x_ellipse", "y_ellipse"]].to_numpy(np.float64)
        d = np.hypot(xy[:, None, 0] - txy[None, :, 0], xy[:, None, 1] - txy[None, :, 1])
        d = np.where(np.isfinite(d), d, 1e9)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] <= max_distance_px
        for name in cols:
            vals = t[name].to_numpy()
            matched[name][rows[r[ok]]] = vals[c[ok]]
    for name in cols:
        out["true_occluded" if name == "occluded" else name] = matched[name]
    out["dx"] = out["x"] - out["x_ellipse"].astype(np.float64)
    out["dy"] = out["y"] - out["y_ellipse"].astype(np.float64)
    return out


def summarise_errors(matched: pd.DataFrame, truth2d: pd.DataFrame) -> dict:
    """Headline numbers of a matched detections table.

    Returns
    -------
    dict
        ``n_markers`` (truth markers at least partly visible), ``found`` (matched
        to a marker), ``missed``, ``spurious`` (detections matched to no
        marker), ``rms_px_unoccluded`` / ``rms_px_occluded`` (per-axis RMS of
        the error against the ellipse centre), ``median_px_unoccluded`` and
        ``p90_px_unoccluded`` (of the radial error: markers that touch in the
        image merge into one blob, and those few outliers dominate an RMS),
        ``bias_px_unoccluded``.
    """
    vis = truth2d[(truth2d["kind"] == "marker") & (truth2d["visible_fraction"] > 0)]
    on_marker = matched[matched["kind"] == "marker"]
    found = on_marker.drop_duplicates(["frame", "camera", "marker"])
    occ = on_marker["true_occluded"].astype(bool)

    def rms(df):
        e = df[["dx", "dy"]].to_numpy(np.float64)
        return float(np.sqrt(np.mean(e**2))) if len(e) else float("nan")

    clear = on_marker[~occ]
    e = clear[["dx", "dy"]].to_numpy(np.float64)
    bias = e.mean(axis=0) if len(clear) else [np.nan] * 2
    radial = np.hypot(e[:, 0], e[:, 1])
    pct = np.percentile(radial, [50, 90]) if len(radial) else [np.nan, np.nan]
    return {"n_markers": len(vis), "found": len(found), "missed": len(vis) - len(found),
            "spurious": int((matched["kind"] != "marker").sum()),
            "rms_px_unoccluded": rms(clear), "rms_px_occluded": rms(on_marker[occ]),
            "median_px_unoccluded": float(pct[0]), "p90_px_unoccluded": float(pct[1]),
            "bias_px_unoccluded": float(np.hypot(*bias))}
