"""One pass over an image's blob windows for everything the uncertainties need.

The pixel-noise model (:mod:`detect.pixel_noise`), the core-whole test
(:mod:`detect.model_error`) and the default ``grey_com_bg`` all look at the
same windows: each blob's pixels and those within 1 px, background
subtracted. :func:`window_stats` computes, once per image's blobs, the
windowed centroid and every sum that the three need, with the parts that
depend on the noise model kept as coefficients of its two parameters
(``var = A v0 + B slope``), so that measuring the noise and using it cost one
pass over the windows.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

__all__ = ["CORE_LEVEL", "GATE_SIGMA", "MIN_CORE_PX", "WindowStats", "window_stats"]

CORE_LEVEL = 0.2
"""The core's weights: the whole window's less this share of the blob's peak (above the background)."""
GATE_SIGMA = 4.0
"""A core-whole (or fit-centroid) difference counts when it exceeds this many of its own sigma."""
MIN_CORE_PX = 16
"""Cores of fewer pixels are not tested: a core of a few pixels has a sampling bias of its own
(pixel locking) that the test would take for asymmetry (on the simulator's markers of 1.5-2.5
px radius, 12 px still let it fire on 0.2 of them; 16 px on none)."""
GROW_PX = 1
"""The windowed centroid's pixels: the blob's and those within this many px (a square)."""

_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class WindowStats:
    """Per blob of one image (n,), from its window (the blob and its 1-px surroundings).

    Attributes
    ----------
    x, y : float64
        Background-subtracted centroid, px (NaN without weight).
    a, b : float64
        Its variance per axis is ``a v0 + b slope``, px^2 (per DN^2, per DN).
    ac, bc : float64
        The same for the core's centroid.
    p, s_peak : float64
        The core's level moves with the peak pixel: ``p (v0 + slope s_peak)`` px^2
        more variance of the core-whole difference (``s_peak`` the peak's signal, DN).
    d2 : float64
        The core-whole difference squared, per axis, px^2.
    split : float64
        The checkerboard split estimate of the centroid's variance per axis, px^2.
    big : bool
        The core has at least :data:`MIN_CORE_PX` pixels.
    area : int64
        The blob's pixels.
    ring_var : float
        Robust variance of the windows' background pixels (2 px and more from any blob),
        DN^2; NaN with fewer than 16 of them.
    ring_n : int
        Windows the ring variance was pooled over.
    """

    x: np.ndarray
    y: np.ndarray
    a: np.ndarray
    b: np.ndarray
    ac: np.ndarray
    bc: np.ndarray
    p: np.ndarray
    s_peak: np.ndarray
    d2: np.ndarray
    split: np.ndarray
    big: np.ndarray
    area: np.ndarray
    ring_var: float
    ring_n: int

    def var(self, noise) -> np.ndarray:
        """The centroid's pixel-noise variance per axis under ``noise`` (a PixelNoise), px^2."""
        return self.a * noise.v0 + self.b * noise.slope

    def excess(self, noise) -> np.ndarray:
        """The core-whole test's variance under ``noise`` (:mod:`detect.model_error`), px^2."""
        with np.errstate(invalid="ignore"):
            vd = (np.maximum((self.ac - self.a) * noise.v0 + (self.bc - self.b) * noise.slope, 0.0)
                  + self.p * (noise.v0 + noise.slope * self.s_peak))
            out = np.where(self.big & (self.d2 > GATE_SIGMA**2 * vd), self.d2 - vd, 0.0)
        return np.nan_to_num(out, nan=0.0)


def window_stats(blobs) -> WindowStats:
    """:class:`WindowStats` of an image's blobs (computed once per :class:`~detect.regions.Blobs`)."""
    hit = _CACHE.get(blobs)
    if hit is not None:
        return hit
    import cv2

    n = blobs.n
    cols = {k: np.full(n, np.nan) for k in ("x", "y", "a", "b", "ac", "bc", "p", "s_peak", "d2",
                                             "split")}
    big = np.zeros(n, bool)
    rings: list[np.ndarray] = []
    pad = GROW_PX + 2
    for idx in blobs.window_groups(pad=pad):
        pt = blobs.patches(pad=pad, index=idx)
        k, s, _ = pt.mask.shape
        near = cv2.dilate(pt.mask.astype(np.uint8).reshape(-1, s),
                          np.ones((2 * GROW_PX + 1,) * 2, np.uint8)).reshape(k, s, s).astype(bool)
        use = near & ~pt.others & np.isfinite(pt.values)
        sig = np.where(use, pt.values - pt.background[:, None, None], 0.0)
        w = np.maximum(sig, 0.0)
        xx, yy = (np.asarray(g) for g in pt.grids())
        for key, val in zip(cols, _sums(w, use, xx, yy), strict=True):
            cols[key][idx] = val
        big[idx] = _core_pixels(w, use) >= MIN_CORE_PX
        rings.append(_ring_deviations(pt))
    dev = np.concatenate(rings) if rings else np.zeros(0)
    ring_var = float("nan")
    if len(dev) >= 16:
        ring_var = float((1.4826 * np.median(np.abs(dev - np.median(dev)))) ** 2)
    out = WindowStats(**cols, big=big, area=np.asarray(blobs.area), ring_var=ring_var,
                      ring_n=len(rings))
    try:
        _CACHE[blobs] = out
    except TypeError:  # pragma: no cover - an object without weak references
        pass
    return out


def _core_pixels(w: np.ndarray, use: np.ndarray) -> np.ndarray:
    peak = w.reshape(len(w), -1).max(axis=1) if w.size else np.zeros(len(w))
    return ((w > CORE_LEVEL * peak[:, None, None]) & use).sum(axis=(1, 2))


def _sums(w: np.ndarray, use: np.ndarray, xx: np.ndarray, yy: np.ndarray):
    """x, y, a, b, ac, bc, p, s_peak, d2, split of each window (see :class:`WindowStats`).

    Over the used pixels only (a third of a window or less), as per-window bincounts.
    """
    k = len(w)
    s_peak = w.reshape(k, -1).max(axis=1) if w.size else np.zeros(0)
    at = np.flatnonzero(use)
    g = at // (w.shape[1] * w.shape[2])
    wv, xv, yv = w.reshape(-1)[at], xx.reshape(-1)[at], yy.reshape(-1)[at]
    cv = np.maximum(wv - CORE_LEVEL * s_peak[g], 0.0)
    par = ((xv.astype(np.int64) + yv.astype(np.int64)) & 1).astype(bool)

    def tot(v: np.ndarray) -> np.ndarray:
        return np.bincount(g, v, k)

    with np.errstate(invalid="ignore", divide="ignore"):
        sw = tot(wv)
        x, y = tot(wv * xv) / sw, tot(wv * yv) / sw
        dx, dy = xv - x[g], yv - y[g]
        q = 0.5 * (dx * dx + dy * dy)
        a, b = tot(q) / sw**2, tot(q * wv) / sw**2
        sc = tot(cv)
        xc, yc = tot(cv * xv) / sc, tot(cv * yv) / sc
        inside = (cv > 0).astype(np.float64)
        ex, ey = xv - xc[g], yv - yc[g]
        qc = 0.5 * (ex * ex + ey * ey) * inside
        ac, bc = tot(qc) / sc**2, tot(qc * wv) / sc**2
        gx, gy = tot(ex * inside) / sc, tot(ey * inside) / sc
        p = CORE_LEVEL**2 * 0.5 * (gx * gx + gy * gy)
        d2 = 0.5 * ((x - xc) ** 2 + (y - yc) ** 2)
        ww = np.where(par, wv, 0.0)
        wb = wv - ww
        s_w, s_b = tot(ww), tot(wb)
        dxs = tot(ww * xv) / s_w - tot(wb * xv) / s_b
        dys = tot(ww * yv) / s_w - tot(wb * yv) / s_b
        split = (dxs * dxs + dys * dys) / 8.0
    return x, y, a, b, ac, bc, p, s_peak, d2, split


def _ring_deviations(pt) -> np.ndarray:
    """Deviations from the window's background of its pixels 2 px and more from any blob, DN."""
    import cv2

    k, s, _ = pt.mask.shape
    near = cv2.dilate((pt.mask | pt.others).astype(np.uint8).reshape(-1, s),
                      np.ones((5, 5), np.uint8)).reshape(k, s, s).astype(bool)
    ring = ~near & np.isfinite(pt.values)
    return (pt.values - pt.background[:, None, None])[ring]
