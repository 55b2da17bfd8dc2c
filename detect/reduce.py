"""numpy's ``median`` and ``nan_to_num(x, nan=0.0)`` for the small per-frame arrays, fast.

Detection reduces a few dozen values many times a frame (the slope's median over the
blobs, the tiles' skew, the excess terms), where numpy's general functions spend ten
times longer in Python than in arithmetic. These give the same values, bit for bit: the
median is the middle element after a partition (the mean of the two middle ones, ``(a +
b) / 2``, for an even count), NaN when any value is NaN; ``nan_to_zero`` maps NaN to 0 and
leaves infinities to :func:`numpy.nan_to_num` (the largest finite values), which only a
non-finite input reaches.
"""

from __future__ import annotations

import numpy as np

__all__ = ["median", "nan_to_zero"]


def median(values: np.ndarray) -> float:
    """``float(np.median(values))`` of a 1-D float array (NaN for none or any NaN)."""
    v = np.asarray(values, np.float64).ravel()
    n = len(v)
    if n == 0 or np.isnan(v).any():
        return float(np.median(v)) if n else float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(v, k)[k])
    p = np.partition(v, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2)


def nan_to_zero(values: np.ndarray) -> np.ndarray:
    """``np.nan_to_num(values, nan=0.0)`` of a float array."""
    out = np.where(np.isnan(values), 0.0, values)
    if not np.isfinite(out).all():
        return np.nan_to_num(out, nan=0.0)
    return out
