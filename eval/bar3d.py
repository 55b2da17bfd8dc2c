"""Accuracy of a triangulated bar: its cross-ratio, length, inter-marker distances and straightness.

A rigid bar with markers at known offsets along a straight line is the
studio's 3D ruler. For each frame of a take, :func:`bar_metrics` measures the
triangulated markers against the bar's known geometry:

- the 3D cross-ratio of the first four markers (4/3 for the study's bar);
- the length error: distance between the end markers minus the true one, mm;
- every inter-marker distance minus the true one, mm (pairs ``(i, j)``, ``i < j``);
- the straightness residual: RMS (and largest) distance of the markers from
  their total-least-squares 3D line, mm.

:func:`summarise_bar` gives, per metric, the count, mean, standard deviation,
RMS and the 95% intervals of :func:`eval.stats.summarise` over the take.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pandas as pd

from eval.stats import summarise
from mocap.errors import MocapError

__all__ = ["BAR_METRIC_COLUMNS", "Bar3DInputError", "BarMetrics", "bar_metrics", "summarise_bar"]

BAR_METRIC_COLUMNS = ("cross_ratio", "cross_ratio_error", "length_error_mm", "straightness_rms_mm",
                      "straightness_max_mm")
"""Per-frame scalar metrics of :meth:`BarMetrics.table` (besides the pair distances)."""


class Bar3DInputError(MocapError):
    """Triangulated bar points or offsets are invalid (the message names them)."""


@dataclass(frozen=True, eq=False)
class BarMetrics:
    """Per-frame 3D metrics of a triangulated bar.

    Attributes
    ----------
    cross_ratio : (n,) float64
        3D cross-ratio of the first four markers (NaN with fewer than four
        markers or a missing one).
    true_cross_ratio : float
        The offsets' cross-ratio (NaN for fewer than four markers).
    length_error_mm : (n,) float64
        ``|p_last - p_first| - (offset_last - offset_first)``, mm.
    distance_error_mm : (n, n_pairs) float64
        ``|p_j - p_i| - (offset_j - offset_i)`` for each pair of :attr:`pairs`, mm.
    pairs : tuple of (int, int)
        Marker pairs ``(i, j)``, ``i < j``, in the order of the columns above.
    straightness_rms_mm, straightness_max_mm : (n,) float64
        RMS and largest distance of the markers from their best-fit 3D line, mm.
    frames : (n,) int64
        Frame number of each row.
    """

    cross_ratio: np.ndarray
    true_cross_ratio: float
    length_error_mm: np.ndarray
    distance_error_mm: np.ndarray
    pairs: tuple[tuple[int, int], ...]
    straightness_rms_mm: np.ndarray
    straightness_max_mm: np.ndarray
    frames: np.ndarray

    def table(self) -> pd.DataFrame:
        """One row per frame: ``frame``, :data:`BAR_METRIC_COLUMNS`, then ``d{i}{j}_error_mm``."""
        cols = {"frame": self.frames, "cross_ratio": self.cross_ratio,
                "cross_ratio_error": self.cross_ratio - self.true_cross_ratio,
                "length_error_mm": self.length_error_mm,
                "straightness_rms_mm": self.straightness_rms_mm,
                "straightness_max_mm": self.straightness_max_mm}
        for k, (i, j) in enumerate(self.pairs):
            cols[f"d{i}{j}_error_mm"] = self.distance_error_mm[:, k]
        return pd.DataFrame(cols)


def _check(points3d, offsets_m) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points3d, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    off = np.asarray(offsets_m, dtype=np.float64)
    if off.ndim != 1 or off.size < 3 or not np.all(np.isfinite(off)) or np.any(np.diff(off) <= 0):
        raise Bar3DInputError(f"offsets_m must be 3 or more increasing finite values (m), got {offsets_m!r}")
    if p.ndim != 3 or p.shape[1:] != (off.size, 3):
        raise Bar3DInputError(f"points3d must be (n_frames, {off.size}, 3) m to match the "
                              f"{off.size} offsets, got shape {np.shape(points3d)}")
    return p, off


def bar_metrics(points3d: np.ndarray, offsets_m=(0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0),
                frames=None) -> BarMetrics:
    """3D metrics of a triangulated bar in every frame.

    Parameters
    ----------
    points3d : (n_frames, M, 3) or (M, 3) float
        Triangulated markers, m, in the order of ``offsets_m`` (the bar's
        first marker first); NaN where a marker was not reconstructed (that
        frame's metrics involving it are NaN).
    offsets_m : (M,) float
        True marker positions along the bar, m, increasing.
    frames : (n_frames,) int, optional
        Frame numbers (default ``0 .. n_frames - 1``).

    Returns
    -------
    BarMetrics

    Raises
    ------
    Bar3DInputError
        For points whose shape does not match the offsets, bad offsets, or
        frames of the wrong length.

    Examples
    --------
    >>> bar = np.array([[0, 0, 0], [1 / 3, 0, 0], [2 / 3, 0, 0], [1.001, 0, 0]])
    >>> m = bar_metrics(bar)
    >>> round(float(m.length_error_mm[0]), 6)
    1.0
    """
    from detect.pattern import cross_ratio

    p, off = _check(points3d, offsets_m)
    n, m = p.shape[:2]
    fr = np.arange(n, dtype=np.int64) if frames is None else np.asarray(frames, dtype=np.int64)
    if fr.shape != (n,):
        raise Bar3DInputError(f"frames must be ({n},), got shape {fr.shape}")
    pairs = tuple(combinations(range(m), 2))
    i, j = np.array(pairs).T
    dist_mm = 1000.0 * np.linalg.norm(p[:, j] - p[:, i], axis=-1)        # (n, n_pairs)
    err = dist_mm - 1000.0 * (off[j] - off[i])[None, :]
    length = err[:, pairs.index((0, m - 1))]
    if m >= 4:
        cr = cross_ratio(p[:, :4])
        true_cr = float(cross_ratio(off[:4, None]))
    else:
        cr, true_cr = np.full(n, np.nan), float("nan")
    ok = np.all(np.isfinite(p), axis=(1, 2))
    rms = np.full(n, np.nan)
    mx = np.full(n, np.nan)
    if ok.any():
        q = p[ok]
        c = q - q.mean(axis=1, keepdims=True)
        _, _, vt = np.linalg.svd(c, full_matrices=False)
        u = vt[:, 0, :]                                                   # (k, 3) line direction
        perp = c - np.einsum("kmd,kd->km", c, u)[..., None] * u[:, None, :]
        r = 1000.0 * np.linalg.norm(perp, axis=-1)                         # (k, M) mm
        rms[ok] = np.sqrt(np.mean(r**2, axis=1))
        mx[ok] = r.max(axis=1)
    return BarMetrics(cross_ratio=cr, true_cross_ratio=true_cr, length_error_mm=length,
                      distance_error_mm=err, pairs=pairs, straightness_rms_mm=rms,
                      straightness_max_mm=mx, frames=fr)


def summarise_bar(metrics: BarMetrics, confidence: float = 0.95) -> pd.DataFrame:
    """Summaries of a take's bar metrics.

    Parameters
    ----------
    metrics : BarMetrics
    confidence : float
        Level of the intervals.

    Returns
    -------
    DataFrame
        Index ``metric`` (``cross_ratio``, ``cross_ratio_error``,
        ``length_error_mm``, ``straightness_rms_mm``, ``straightness_max_mm``,
        ``d{i}{j}_error_mm``, and ``distance_error_mm`` pooling every pair);
        columns ``n`` (values: frames, or frame-pairs for the pooled row), ``mean``, ``std``, ``rms``,
        ``max_abs``, ``mean_lo``, ``mean_hi``, ``std_lo``, ``std_hi``. Rows with
        no value are NaN.
    """
    if not isinstance(metrics, BarMetrics):
        raise Bar3DInputError(f"metrics must be a BarMetrics, got {type(metrics).__name__}")
    t = metrics.table().drop(columns="frame")
    series = {c: t[c].to_numpy() for c in t.columns}
    series["distance_error_mm"] = metrics.distance_error_mm.ravel()
    rows = {}
    for name, v in series.items():
        v = v[np.isfinite(v)]
        if len(v) == 0:
            rows[name] = dict.fromkeys(["n", "mean", "std", "rms", "max_abs", "mean_lo", "mean_hi",
                                        "std_lo", "std_hi"], np.nan) | {"n": 0}
            continue
        s = summarise(v, confidence)
        rows[name] = {"n": s.n, "mean": s.mean, "std": s.std, "rms": float(np.sqrt(np.mean(v**2))),
                      "max_abs": float(np.abs(v).max()), "mean_lo": s.mean_ci[0],
                      "mean_hi": s.mean_ci[1], "std_lo": s.std_ci[0], "std_hi": s.std_ci[1]}
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "metric"
    out["n"] = out["n"].astype(np.int64)
    return out
