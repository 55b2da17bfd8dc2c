"""One pass over an image's blob windows for everything the uncertainties need.

The pixel-noise model (:mod:`detect.pixel_noise`), the core-whole test
(:mod:`detect.model_error`) and the default ``grey_com_bg`` all look at the
same windows: each blob's pixels and those within 1 px, background
subtracted. :func:`window_stats` computes, once per image's blobs, the
windowed centroid and every sum that the three need, with the parts that
depend on the noise model kept as coefficients of its two parameters
(``var = A v0 + B slope``), so that measuring the noise and using it cost one
pass over the windows. :func:`window_columns` makes that pass: in the compiled
kernel (``detect._scan.window_sums``, one blob's window at a time, its masks as
rows of bits) or, without it, in numpy over the stacked windows of
:meth:`~detect.regions.Blobs.patches`; both add the same terms in the same order
and give the same bits (``tests/detect/test_compiled.py``). With the kernel,
:func:`frame_pass` makes that pass and ``grey_com_bg``'s own (at its ``grow``) and
``grey_com``'s sums over each blob's pixels in one call (``_scan.frame_sums``, which
also makes the window groups), so that a frame costs one call.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from detect.reduce import nan_to_zero

__all__ = ["BLOB_COLUMNS", "CORE_LEVEL", "GATE_SIGMA", "GROW_PX", "MIN_CORE_PX", "N_COLUMNS",
           "WindowStats", "frame_pass", "window_columns", "window_stats"]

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
        Groups of windows (:meth:`~detect.regions.Blobs.window_groups`) the ring variance was
        pooled over (the weight of the image's ``ring_var`` in a take's pooled noise).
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
        return nan_to_zero(out)


def window_stats(blobs) -> WindowStats:
    """:class:`WindowStats` of an image's blobs (computed once per :class:`~detect.regions.Blobs`)."""
    hit = _CACHE.get(blobs)
    if hit is not None:
        return hit
    import detect.regions as regions

    if regions._scan is not None and blobs.n:
        return frame_pass(blobs)[0]
    groups = blobs.window_groups(pad=GROW_PX + 2)
    cols, (n_dev, _, mad) = window_columns(blobs, GROW_PX, deviations=True, groups=groups)
    return _keep(blobs, _stats_of(blobs, cols, n_dev, mad, len(groups)))


def _stats_of(blobs, cols: np.ndarray, n_dev: int, mad: float, n_groups: int) -> WindowStats:
    ring_var = float((1.4826 * mad) ** 2) if n_dev >= 16 else float("nan")
    c = cols.T
    return WindowStats(x=c[0], y=c[1], a=c[2], b=c[3], ac=c[4], bc=c[5], p=c[6], s_peak=c[7],
                       d2=c[8], split=c[9], big=c[10] >= MIN_CORE_PX, area=np.asarray(blobs.area),
                       ring_var=ring_var, ring_n=n_groups)


def _keep(blobs, out):
    try:
        _CACHE[blobs] = out
    except TypeError:  # pragma: no cover - an object without weak references
        pass
    return out


BLOB_COLUMNS = 5
"""Columns of :func:`frame_pass`'s sums over each blob's own pixels: ``sum(I)``, the grey
centroid ``x, y`` (px), ``sum(d2)`` and ``sum(d2 sig)`` (px^2, px^2 DN) with ``d2 = ((x_i -
x)^2 + (y_i - y)^2) / 2`` and ``sig_i = max(I_i - bg, 0)``."""


def frame_pass(blobs, grow: int | None = None, blob_background: np.ndarray | None = None,
               blob_sums: bool = False) -> tuple[WindowStats, np.ndarray | None, np.ndarray | None]:
    """Everything ``grey_com`` and ``grey_com_bg`` need, from one call of the compiled kernel.

    ``detect._scan.frame_sums`` makes the windows of :meth:`~detect.regions.Blobs.window_groups`
    itself and adds, sharing one map of the regions' pixels: the sums of :func:`window_stats`
    (the blob and its 1-px surroundings, with the ring deviations), those of
    :func:`window_columns` at ``grow`` (background subtracted: ``grey_com_bg``'s own pass), and
    with ``blob_sums`` each blob's own pixels' sums of ``grey_com``. Each part is kept with the
    blobs (weakly), so a later call asks the kernel only for what is missing.

    Parameters
    ----------
    blobs : Blobs
        The blobs of one image (the compiled kernel must be in use).
    grow : int, optional
        Also :func:`window_columns` ``(blobs, grow)`` (background subtracted).
    blob_background : (n,) float64, optional
        The background each blob's signal ``sig_i`` is taken over, DN (default, or NaN
        entries: the blob's dimmest pixel less one).
    blob_sums : bool
        Also the sums over each blob's own pixels (:data:`BLOB_COLUMNS`).

    Returns
    -------
    stats : WindowStats
    grown : (n, N_COLUMNS) float64 or None
        The columns at ``grow`` (None without ``grow``).
    blob : (n, BLOB_COLUMNS) float64 or None
        The blob sums (None without ``blob_sums``).
    """
    import detect.regions as regions
    from detect.regions import MAX_GROUP_WINDOW_PX

    extra = _EXTRA.get(blobs)
    if extra is None:
        extra = {}
    stats = _CACHE.get(blobs)
    want_grow = grow is not None and ("grow", grow) not in extra
    want_blob = blob_sums and "blob" not in extra
    if stats is None or want_grow or want_blob:
        n = blobs.n
        out1 = np.empty((n, N_COLUMNS))
        out2 = np.empty((n, N_COLUMNS)) if want_grow and grow != GROW_PX else None
        ob = np.empty((n, BLOB_COLUMNS)) if want_blob else None
        bbg = None if blob_background is None else np.ascontiguousarray(blob_background, np.float64)
        small = blobs.small_px if blobs.small_px is not None else _NO_SMALL
        image = blobs.image if blobs.image.flags.c_contiguous else np.ascontiguousarray(blobs.image)
        h, w = image.shape
        n_dev, _, mad, n_groups = regions._scan.frame_sums(
            image, h, w, image.itemsize, _i64(blobs.starts), _i64(blobs.px), _i64(blobs.py),
            _i64(small[0]), _i64(small[1]), _i64(blobs.bbox), float(blobs.threshold.value),
            _GROUP_OVERHEAD_PX, MAX_GROUP_WINDOW_PX, GROW_PX, out1,
            -1 if out2 is None else int(grow), out2, bbg, ob)
        if stats is None:
            stats = _keep(blobs, _stats_of(blobs, out1, n_dev, mad, n_groups))
        extra[("grow", GROW_PX)] = out1
        if want_grow:
            extra[("grow", grow)] = out1 if grow == GROW_PX else out2
        if want_blob:
            extra["blob"] = ob
        try:
            _EXTRA[blobs] = extra
        except TypeError:  # pragma: no cover - an object without weak references
            pass
    return (stats, None if grow is None else extra[("grow", grow)],
            extra.get("blob") if blob_sums else None)


_EXTRA: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_NO_SMALL = np.zeros((2, 0), np.int64)
_GROUP_OVERHEAD_PX = 20_000.0
"""The window groups' overhead of :meth:`~detect.regions.Blobs.window_groups` (its default)."""


def _i64(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous int64 array (itself when it is one)."""
    if a.dtype == np.int64 and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a, np.int64)


N_COLUMNS = 15
"""Columns of :func:`window_columns` (those of the kernel ``detect._scan.window_sums``)."""


def window_columns(blobs, grow: int, base: np.ndarray | None = None,
                   deviations: bool = False,
                   groups: list[np.ndarray] | None = None) -> tuple[np.ndarray, tuple[int, float, float]]:
    """Every blob's window sums: the compiled kernel's one pass, or numpy's over stacked windows.

    Parameters
    ----------
    blobs : Blobs
        The blobs of one image.
    grow : int
        The centroid's pixels: the blob's and those within ``grow`` px (a square), outside
        every other region; the window is the blob's group's (:meth:`Blobs.window_groups`)
        with a margin of ``grow + 2`` px.
    base : (n,) float64, optional
        What the weights subtract, DN (default: each window's background; NaN entries too).
    deviations : bool
        Also pool the deviations from their window's background of the windows' pixels 2 px
        and more from any region.
    groups : list of (k,) int, optional
        ``blobs.window_groups(pad=grow + 2)`` when the caller has them.

    Returns
    -------
    columns : (n, N_COLUMNS) float64
        Per blob, in the order of ``detect._scan.window_sums`` (see ``_scan.c``): x, y (px),
        a, b, ac, bc, p, peak (DN), d2 (px^2), split (px^2), core pixels, background (DN),
        the peak's signal (DN), aw, bw. Both paths give the same bits (the same sums in the
        same order).
    ring : (int, float, float)
        How many deviations were pooled, their median and their median absolute deviation
        about it, DN (0, NaN, NaN without ``deviations`` or without such pixels).
    """
    import detect.regions as regions

    pad = int(grow) + 2
    n = blobs.n
    if base is not None:
        base = np.ascontiguousarray(base, np.float64)
    if groups is None:
        groups = blobs.window_groups(pad=pad)
    if regions._scan is not None and n:
        x0, y0, side = _window_frames(blobs, pad, groups)
        small = blobs.small_px if blobs.small_px is not None else np.zeros((2, 0), np.int64)
        i64 = np.int64
        cols = np.empty((n, N_COLUMNS))
        image = np.ascontiguousarray(blobs.image)
        h, w = image.shape
        used = regions._scan.window_sums(
            image, h, w, image.itemsize, np.ascontiguousarray(blobs.starts, i64),
            np.ascontiguousarray(blobs.px, i64), np.ascontiguousarray(blobs.py, i64),
            np.ascontiguousarray(small[0], i64), np.ascontiguousarray(small[1], i64),
            x0, y0, side, int(grow), float(blobs.threshold.value),
            np.full(n, np.nan) if base is None else base, cols, bool(deviations))
        return cols, used
    cols = np.full((n, N_COLUMNS), np.nan)
    devs: list[np.ndarray] = []
    for idx in groups:
        pt = blobs.patches(pad=pad, index=idx)
        cols[idx] = _columns(pt, int(grow), None if base is None else base[idx])
        if deviations:
            devs.append(_ring_deviations(pt))
    dev = np.concatenate(devs) if devs else np.zeros(0)
    if len(dev) == 0:
        return cols, (0, float("nan"), float("nan"))
    med = float(np.median(dev))
    return cols, (len(dev), med, float(np.median(np.abs(dev - med))))


def _window_frames(blobs, pad: int, groups: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each blob's window as :meth:`Blobs.patches` makes it for its group: x0, y0, side (int64)."""
    n = blobs.n
    x0, y0, side = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    bb = np.asarray(blobs.bbox, np.int64)
    cx = (bb[:, 0] + bb[:, 2]) // 2
    cy = (bb[:, 1] + bb[:, 3]) // 2
    ext = (bb[:, 2:] - bb[:, :2] + 1).max(axis=1)
    for idx in groups:
        side[idx] = max(int(ext[idx].max()), 1) + 2 * pad
    np.subtract(cx, (side - 1) // 2, out=x0)
    np.subtract(cy, (side - 1) // 2, out=y0)
    return x0, y0, side


def _columns(pt, grow: int, base: np.ndarray | None) -> np.ndarray:
    """:func:`window_columns` of one group's stacked windows (numpy), (k, N_COLUMNS).

    Over the used pixels only (a third of a window or less), as per-window bincounts: the
    kernel's sums in its order.
    """
    from detect.regions import dilate_windows

    k, s, _ = pt.mask.shape
    use = dilate_windows(pt.mask, grow) & ~pt.others & np.isfinite(pt.values)
    bg = pt.background
    b0 = bg if base is None else np.where(np.isnan(base), bg, base)
    xx, yy = (np.asarray(g) for g in pt.grids())
    at = np.flatnonzero(use)
    g = at // (s * s)
    val = pt.values.reshape(-1)[at]
    wv = np.maximum(val - b0[g], 0.0)
    sp = np.maximum(val - bg[g], 0.0) if base is not None else wv
    xv, yv = xx.reshape(-1)[at], yy.reshape(-1)[at]
    w_all = np.zeros(k * s * s)
    w_all[at] = wv
    w_all = w_all.reshape(k, -1)
    top = np.argmax(w_all, axis=1) if k and s else np.zeros(k, np.int64)
    s_peak = w_all[np.arange(k), top] if k and s else np.zeros(k)
    sp_all = np.zeros(k * s * s)
    sp_all[at] = sp
    sp_peak = np.where(s_peak > 0, sp_all.reshape(k, -1)[np.arange(k), top], 0.0) if k else s_peak
    par = ((xv.astype(np.int64) + yv.astype(np.int64)) & 1).astype(bool)

    def tot(v: np.ndarray) -> np.ndarray:
        return np.bincount(g, v, k)

    out = np.empty((k, N_COLUMNS))
    with np.errstate(invalid="ignore", divide="ignore"):
        sw = tot(wv)
        x, y = tot(wv * xv) / sw, tot(wv * yv) / sw
        dx, dy = xv - x[g], yv - y[g]
        q = 0.5 * (dx * dx + dy * dy)
        pos = wv > 0
        out[:, 2], out[:, 3] = tot(q) / sw**2, tot(q * sp) / sw**2
        out[:, 13] = tot(np.where(pos, q, 0.0)) / sw**2
        out[:, 14] = tot(np.where(pos, q * sp, 0.0)) / sw**2
        cv = np.maximum(wv - CORE_LEVEL * s_peak[g], 0.0)
        sc = tot(cv)
        xc, yc = tot(cv * xv) / sc, tot(cv * yv) / sc
        inside = (cv > 0).astype(np.float64)
        ex, ey = xv - xc[g], yv - yc[g]
        qc = 0.5 * (ex * ex + ey * ey) * inside
        out[:, 4], out[:, 5] = tot(qc) / sc**2, tot(qc * sp) / sc**2
        gx, gy = tot(ex * inside) / sc, tot(ey * inside) / sc
        out[:, 6] = CORE_LEVEL**2 * 0.5 * (gx * gx + gy * gy)
        out[:, 8] = 0.5 * ((x - xc) ** 2 + (y - yc) ** 2)
        ww = np.where(par, wv, 0.0)
        wb = wv - ww
        s_w, s_b = tot(ww), tot(wb)
        dxs = tot(ww * xv) / s_w - tot(wb * xv) / s_b
        dys = tot(ww * yv) / s_w - tot(wb * yv) / s_b
        out[:, 9] = (dxs * dxs + dys * dys) / 8.0
    out[:, 0], out[:, 1], out[:, 7] = x, y, s_peak
    out[:, 10], out[:, 11], out[:, 12] = tot(inside), bg, sp_peak
    return out


def _ring_deviations(pt) -> np.ndarray:
    """Deviations from the window's background of its pixels 2 px and more from any blob, DN."""
    from detect.regions import dilate_windows

    near = dilate_windows(pt.mask | pt.others, 2)
    ring = ~near & np.isfinite(pt.values)
    return (pt.values - pt.background[:, None, None])[ring]
