"""Regions: the bright pixels of an image grouped into marker candidates (blobs).

The pixels above the threshold are labelled into connected components
(:mod:`detect.labelling`: the compiled kernel :mod:`detect._scan`, or a numpy
graph, OpenCV or scipy), and each component is described: its pixels, area,
bounding box, peak, second moments, whether it touches the border or looks
like two merged markers. :class:`Blobs` also stacks windows around blobs for
the vectorised estimators (:meth:`Blobs.patches`, grouped by size with
:meth:`Blobs.window_groups`, so that memory stays bounded). A frame with more
blobs than ``max_blobs`` gets none, with a warning (:func:`find_blobs`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from functools import cached_property

import cv2
import numpy as np

from detect import labelling
from detect.deblend import deblend_pixels, looks_merged, second_moments
from detect.errors import DetectionInputError
from detect.labelling import CONNECTIVITY, LABELLERS, map_args, ranges
from detect.satellites import SATELLITE_RATIO, satellites
from detect.threshold import Threshold

try:  # the compiled passes; numpy and OpenCV stand in without them (same results)
    from detect import _scan
except ImportError:  # pragma: no cover - exercised by forcing the fallback in the tests
    _scan = None

__all__ = ["CONNECTIVITY", "DEFAULT_MAX_BLOBS", "DEFAULT_MIN_AREA_PX", "LABELLERS", "MAX_FIT_AREA_PX",
           "MAX_GROUP_WINDOW_PX",
           "Blobs", "Patches", "blobs_from_pixels", "dilate_windows", "drop_satellites", "find_blobs",
           "label_bright_pixels"]

log = logging.getLogger(__name__)

DEFAULT_MAX_BLOBS = 5000
"""Most blobs a frame may have (``max_blobs``): thousands are a threshold in the noise, not
markers; past this many the frame gets no blob and a warning, not minutes of work."""
MAX_GROUP_WINDOW_PX = 1 << 20
"""Most window pixels of one group of stacked windows (:meth:`Blobs.window_groups`): with
the model fits' arrays (about 150 bytes a window pixel) a group then takes at most about
150 MB, however many blobs a frame has and however large."""
MAX_FIT_AREA_PX = 10_000
"""Blobs larger than this (a lit wall, a window, a 113 px disc) are not fitted by the
iterative estimators (RANSAC, model fits): they get NaN centres rather than costing seconds."""
DEFAULT_MIN_AREA_PX = 2
"""Smallest blob kept by default, px. A marker's image is the light of a sphere spread by
the lens's blur and the pixel's own extent (at the least a Gaussian of 0.6 px with the
pixel's 1/12 px^2: a point's image puts under 70 % of its light in its brightest pixel and
one of its neighbours takes over 12 % of the peak), so above a threshold a few noise sigma
over the background a marker covers at least two pixels; a single pixel above it is a hot
pixel, a cosmic hit or an isolated compression artefact (on the simulator's ``hot_pixels``
frames, 35 blobs a 480x360 frame; on its compressed frames about half the false blobs)."""


@dataclass(frozen=True, eq=False)
class Patches:
    """Square windows of the image around blobs, stacked for vectorised estimators.

    Attributes
    ----------
    index : (k,) int
        Which blobs (positions in :class:`Blobs`).
    x0, y0 : (k,) int
        Image column and row of each window's top-left pixel.
    values : (k, s, s) float64
        Pixel values, DN; NaN outside the image.
    mask : (k, s, s) bool
        Pixels of the blob itself.
    others : (k, s, s) bool
        Pixels of other blobs (to keep out of the blob's estimates).
    background : (k,) float64
        Local background, DN: the median of the window's pixels that are at
        least 2 px from the blob and belong to no blob (the threshold's
        mean background if none).
    near3 : (k, s, s) bool or None
        ``mask`` dilated by one pixel (3 x 3), when the compiled kernel made
        the windows (else computed where needed).
    moments : (k, 5) float64 or None
        With ``near3``: the background-subtracted weighted centre and second
        moments ``cx, cy, sxx, syy, sxy`` (window px) over ``near3`` outside
        other blobs.
    """

    index: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    values: np.ndarray
    mask: np.ndarray
    others: np.ndarray
    background: np.ndarray
    near3: np.ndarray | None = None
    moments: np.ndarray | None = None

    @property
    def size(self) -> int:
        """Window side, px."""
        return self.values.shape[1]

    def grids(self) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates of every window pixel: two (k, s, s) float64 arrays (x, y)."""
        r = np.arange(self.size, dtype=np.float64)
        xx = self.x0[:, None, None] + r[None, None, :]
        yy = self.y0[:, None, None] + r[None, :, None]
        return np.broadcast_to(xx, self.values.shape), np.broadcast_to(yy, self.values.shape)


@dataclass(frozen=True, eq=False)
class Blobs:
    """The blobs of one image; their pixels concatenated, grouped by blob.

    Attributes
    ----------
    image : (H, W) uint8 or uint16
        The image they were found in.
    threshold : Threshold
    starts : (n + 1,) int
        Blob ``i`` owns pixels ``starts[i]:starts[i + 1]``.
    px, py : (P,) int
        Pixel columns and rows.
    value : (P,) float64
        Pixel values, DN.
    area : (n,) int
        Pixels per blob.
    bbox : (n, 4) int
        ``(x0, y0, x1, y1)``, inclusive.
    peak : (n,) float64
        Brightest pixel, DN.
    border : (n,) bool
        The blob touches the image border.
    merged : (n,) bool
        The blob looks like two merged markers: elongated (second moments
        more than 2:1) and not convex (solidity below 0.88).
    cov : (n, 2, 2) float64
        Second central moments of the blob's pixel positions, px^2.
    dropped : int
        Blobs found but not kept because there were more than ``max_blobs``
        (then none is kept; 0 otherwise).
    small_px : (2, m) int64 or None
        Columns and rows of the pixels of the regions dropped for having fewer
        than ``min_area`` pixels (hot pixels, specks): they are no blob, but a
        window that holds one counts them among ``others``, so that they stay
        out of the estimates of the blob next to them.
    """

    image: np.ndarray
    threshold: Threshold
    starts: np.ndarray
    px: np.ndarray
    py: np.ndarray
    value: np.ndarray
    area: np.ndarray
    bbox: np.ndarray
    peak: np.ndarray
    border: np.ndarray
    merged: np.ndarray
    cov: np.ndarray
    dropped: int = 0
    small_px: np.ndarray | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        """Number of blobs."""
        return len(self.area)

    @cached_property
    def level(self) -> np.ndarray:
        """(n,) float64: the threshold that applied to each blob, DN.

        For a threshold per tile, its tile's at the centre of the blob's bounding box.
        """
        if self.threshold.levels is None:
            return np.full(self.n, float(self.threshold.value))
        cx = (self.bbox[:, 0] + self.bbox[:, 2]) // 2
        cy = (self.bbox[:, 1] + self.bbox[:, 3]) // 2
        return self.threshold.level_at(cx, cy)

    @cached_property
    def blob_of(self) -> np.ndarray:
        """(P,) int: the blob each pixel belongs to."""
        return np.repeat(np.arange(self.n), np.diff(self.starts))

    def sums(self, weights: np.ndarray) -> np.ndarray:
        """Per-blob sums of a per-pixel quantity: (P,) -> (n,)."""
        return np.bincount(self.blob_of, weights=weights, minlength=self.n)

    def patches(self, pad: int = 2, index: np.ndarray | None = None) -> Patches:
        """Stack square windows around blobs (the blob's bounding box plus ``pad`` px).

        Parameters
        ----------
        pad : int
            Margin around the largest bounding box, px.
        index : (k,) int, optional
            Blobs to take (default all). Windows share one size, that of the
            largest of them: group blobs of similar size (see
            :meth:`window_groups`) when sizes differ widely.
        """
        idx = np.arange(self.n) if index is None else np.asarray(index, dtype=np.int64)
        h, w = self.image.shape
        ext = (self.bbox[idx, 2:] - self.bbox[idx, :2] + 1).max(initial=1)
        s = int(ext + 2 * pad)
        cx = (self.bbox[idx, 0] + self.bbox[idx, 2]) // 2
        cy = (self.bbox[idx, 1] + self.bbox[idx, 3]) // 2
        x0 = cx - (s - 1) // 2
        y0 = cy - (s - 1) // 2
        if _scan is not None:
            return self._rebackground(self._patches_compiled(idx, x0, y0, s))
        r = np.arange(s)
        xx = x0[:, None, None] + r[None, None, :]
        yy = y0[:, None, None] + r[None, :, None]
        inside = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        flat = np.clip(yy, 0, h - 1) * w + np.clip(xx, 0, w - 1)
        values = np.where(inside, self.image.ravel()[flat].astype(np.float64), np.nan)
        # Own pixels scatter straight into their window; other blobs' pixels only
        # into the windows they overlap (few pairs).
        k = len(idx)
        mask = np.zeros((k, s, s), bool)
        others = np.zeros((k, s, s), bool)
        lengths = self.starts[idx + 1] - self.starts[idx]
        rows = ranges(self.starts[idx], lengths)
        win = np.repeat(np.arange(k), lengths)
        mask[win, self.py[rows] - y0[win], self.px[rows] - x0[win]] = True
        b = self.bbox
        ov = ((b[None, :, 0] <= (x0 + s - 1)[:, None]) & (b[None, :, 2] >= x0[:, None])
              & (b[None, :, 1] <= (y0 + s - 1)[:, None]) & (b[None, :, 3] >= y0[:, None]))
        ov[np.arange(k), idx] = False
        wi, bj = np.nonzero(ov)
        if len(wi):
            lens = self.starts[bj + 1] - self.starts[bj]
            prow = ranges(self.starts[bj], lens)
            pw = np.repeat(wi, lens)
            lx, ly = self.px[prow] - x0[pw], self.py[prow] - y0[pw]
            ok = (lx >= 0) & (lx < s) & (ly >= 0) & (ly < s)
            others[pw[ok], ly[ok], lx[ok]] = True
        near = dilate_windows(mask, 2)
        small = self._with_small(Patches(index=idx, x0=x0, y0=y0, values=values, mask=mask,
                                         others=others, background=np.zeros(k))).others
        ring = inside & ~small & ~near
        bg = _masked_median(values.reshape(len(idx), -1), ring.reshape(len(idx), -1))
        bg = np.where(np.isfinite(bg), bg, self.threshold.value)
        return Patches(index=idx, x0=x0, y0=y0, values=values, mask=mask, others=small, background=bg)

    @cached_property
    def _small_image(self) -> np.ndarray | None:
        """(H, W) bool: the pixels of :attr:`small_px`, or None for none."""
        if self.small_px is None or self.small_px.shape[1] == 0:
            return None
        img = np.zeros(self.image.shape, bool)
        img[self.small_px[1], self.small_px[0]] = True
        return img

    def _rebackground(self, p: Patches) -> Patches:
        """The kernel's windows with the pixels below ``min_area`` among ``others``.

        The background of each window that holds such a pixel is taken again without
        it, as the numpy path takes it.
        """
        q = self._with_small(p)
        if q is p:
            return p
        w = np.flatnonzero((q.others & ~p.others).any(axis=(1, 2)))
        if not len(w):
            return q
        k = len(w)
        ring = np.isfinite(p.values[w]) & ~q.others[w] & ~dilate_windows(p.mask[w], 2)
        bg = _masked_median(p.values[w].reshape(k, -1), ring.reshape(k, -1))
        background = q.background.copy()
        background[w] = np.where(np.isfinite(bg), bg, self.threshold.value)
        return replace(q, background=background, moments=None)  # moments: again, from the new background

    def _with_small(self, p: Patches) -> Patches:
        """``p`` with the pixels of regions below ``min_area`` among its ``others``."""
        small = self._small_image
        if small is None or len(p.index) == 0:
            return p
        h, w = small.shape
        r = np.arange(p.size)
        xx = np.clip(p.x0[:, None, None] + r[None, None, :], 0, w - 1)
        yy = np.clip(p.y0[:, None, None] + r[None, :, None], 0, h - 1)
        hit = small[yy, xx] & np.isfinite(p.values)
        if not hit.any():
            return p
        return replace(p, others=p.others | hit)

    def _patches_compiled(self, idx: np.ndarray, x0: np.ndarray, y0: np.ndarray, s: int) -> Patches:
        """:meth:`patches` by the compiled kernel (same arrays, one pass per window).

        The arrays are allocated here and filled by the kernel, which holds every
        buffer only for the call (a MemoryError is numpy's, before the kernel runs).
        """
        image = np.ascontiguousarray(self.image)
        h, w = image.shape
        i64 = np.int64
        k = len(idx)
        values, near3 = _alloc((k, s, s), np.float64), _alloc((k, s, s), np.bool_)
        mask, others = _alloc((k, s, s), np.bool_), _alloc((k, s, s), np.bool_)
        bg, moments = _alloc(k, np.float64), _alloc((k, 5), np.float64)
        _scan.patches(
            image, h, w, image.itemsize, np.ascontiguousarray(self.starts, i64),
            np.ascontiguousarray(self.px, i64), np.ascontiguousarray(self.py, i64),
            np.ascontiguousarray(self.bbox, i64), np.ascontiguousarray(idx, i64),
            np.ascontiguousarray(x0, i64), np.ascontiguousarray(y0, i64), s,
            float(self.threshold.value), values, mask, others, bg, near3, moments)
        return Patches(index=idx, x0=x0, y0=y0, values=values, mask=mask, others=others,
                       background=np.where(np.isfinite(bg), bg, self.threshold.value),
                       near3=near3, moments=moments)

    def window_groups(self, pad: int = 2, overhead_px: float = 20_000.0,
                      index: np.ndarray | None = None,
                      max_pixels: int = MAX_GROUP_WINDOW_PX) -> list[np.ndarray]:
        """Blobs grouped for stacked windows, trading wasted window pixels against calls.

        Each group costs a fixed overhead (one :meth:`patches` call and the
        vectorised passes over it, about as long as processing ``overhead_px``
        window pixels), and each blob a window as large as the largest of its
        group. Starting from one group of all blobs sorted by size, the largest
        blobs are split off while that saves more than the overhead; the loop
        runs once per group (a handful at most). One huge region (a lit wall)
        then costs one window of its own, not one per blob. Last, a group of
        more than ``max_pixels`` window pixels is cut into consecutive groups
        of at most that many (at least one blob each), so that memory stays
        bounded however many blobs a frame has.

        Parameters
        ----------
        pad : int
            Window margin, px (as :meth:`patches`).
        overhead_px : float
            A group's fixed cost in window pixels.
        index : (k,) int, optional
            The blobs to group (default all).
        max_pixels : int
            Most window pixels (blobs times side squared) of a group.

        Returns
        -------
        list of (k,) int
            Blob indices of each group, smallest blobs first.
        """
        idx = np.arange(self.n) if index is None else np.asarray(index, dtype=np.int64)
        if len(idx) == 0:
            return []
        ext = (self.bbox[idx, 2:] - self.bbox[idx, :2] + 1).max(axis=1)
        order = np.argsort(ext, kind="stable")
        side2 = (ext[order] + 2 * pad).astype(np.float64) ** 2
        groups = []
        end = len(order)
        while end > 1:
            i = np.arange(1, end)  # split [0, i) | [i, end)
            split = i * side2[i - 1] + (end - i) * side2[end - 1] + overhead_px
            best = int(np.argmin(split))
            if split[best] >= end * side2[end - 1]:
                break
            groups.append(order[i[best]:end])
            end = int(i[best])
        groups.append(order[:end])
        out = []
        for gr in groups[::-1]:
            per = max(int(max_pixels // (int(ext[gr].max()) + 2 * pad) ** 2), 1)
            for j in range(0, len(gr), per):
                out.append(np.sort(idx[gr[j:j + per]]))
        return out


def dilate_windows(mask: np.ndarray, r: int) -> np.ndarray:
    """Each stacked window's mask dilated by ``r`` px (a ``2 r + 1`` square), on its own.

    Parameters
    ----------
    mask : (k, s, s) bool
    r : int
        Radius, px (0: a copy).

    Returns
    -------
    (k, s, s) bool
        No window's pixels reach into the next one's (the windows are dilated with ``r``
        empty rows between them, as one image for OpenCV).
    """
    k, s = mask.shape[0], mask.shape[-1]
    if r <= 0 or mask.size == 0:
        return mask.astype(bool, copy=True)
    spaced = np.zeros((k, s + r, s), np.uint8)
    spaced[:, :s] = mask
    near = cv2.dilate(spaced.reshape(-1, s), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    return near.reshape(k, s + r, s)[:, :s].astype(bool)


def _alloc(shape, dtype) -> np.ndarray:
    """An uninitialised array for the compiled kernel to fill (one place to fail for want of memory)."""
    return np.empty(shape, dtype)


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median of each row's masked values, (k, m) -> (k,); NaN for a row with none.

    Sorting with the unmasked values pushed to the end (as +inf) is several
    times faster than ``np.nanmedian`` on many short rows.
    """
    v = np.sort(np.where(mask, values, np.inf), axis=1)
    cnt = mask.sum(axis=1)
    lo = np.maximum((cnt - 1) // 2, 0)
    hi = np.maximum(cnt // 2, 0)
    rows = np.arange(len(v))
    med = 0.5 * (v[rows, lo] + v[rows, hi]) if v.shape[1] else np.full(len(v), np.nan)
    return np.where(cnt > 0, med, np.nan)


def label_bright_pixels(image: np.ndarray, value: float | Threshold, connectivity: int = 8,
                        labeller: str = "sparse",
                        bright: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`detect.labelling.label_bright_pixels` with this module's compiled kernel (if any)."""
    return labelling.label_bright_pixels(image, value, connectivity, labeller, bright, kernel=_scan)


def find_blobs(image: np.ndarray, threshold: Threshold, connectivity: int = 8,
               min_area: int = DEFAULT_MIN_AREA_PX, max_area: int | None = None,
               labeller: str = "sparse", max_blobs: int | None = DEFAULT_MAX_BLOBS,
               where: str = "", deblend: bool | None = None,
               satellite_ratio: float | None = None) -> Blobs:
    """Group the pixels above the threshold into blobs and describe them.

    Parameters
    ----------
    image : (H, W) uint8 or uint16
    threshold : Threshold
        One level, or a level per tile (``threshold.levels``).
    connectivity : {4, 6, 8}
        Pixel neighbourhood (6: the study's left-skewed one).
    min_area, max_area : int
        Blobs with fewer or more pixels are dropped.
    labeller : {"sparse", "opencv", "scipy"}
        How to label (all give the same blobs).
    max_blobs : int or None
        Most blobs (after ``min_area`` and ``max_area``) a frame may have
        (:data:`DEFAULT_MAX_BLOBS`); with more, the frame gets no blob at all,
        ``Blobs.dropped`` says how many were found, and a warning is logged
        (naming ``where``, the count and the threshold). None: no limit.
    where : str
        What the image is (e.g. ``"frame 12, camera 'cam3'"``), for the warning.
    deblend : bool, optional
        Split blobs that are two markers at half their peak
        (:func:`detect.deblend.deblend`); default: for the ``noise`` threshold
        (whose low level joins markers whose tails touch), not for the others.
    satellite_ratio : float, optional
        Drop blobs of less than this share of the contrast of a blob within
        8 px (compression ringing, halo specks: :mod:`detect.satellites`);
        default :data:`detect.satellites.SATELLITE_RATIO` (0.1) for a
        threshold that knows its background (``noise``), 0 (none) otherwise.

    Returns
    -------
    Blobs
        Ordered by their first pixel in raster order.
    """
    blobs = _find_blobs(image, threshold, connectivity, min_area, max_area, labeller, max_blobs, where)
    if satellite_ratio is None:
        satellite_ratio = SATELLITE_RATIO if threshold.background is not None else 0.0
    if satellite_ratio > 0 and blobs.n > 1:
        blobs = drop_satellites(blobs, satellite_ratio)
    if (threshold.method == "noise" if deblend is None else deblend) and blobs.n:
        blobs = deblend_blobs(blobs)
    return blobs


def drop_satellites(blobs: Blobs, ratio: float = SATELLITE_RATIO) -> Blobs:
    """The blobs without the satellites of brighter neighbours (:mod:`detect.satellites`).

    Their contrast is the peak over the threshold's background (its value without one);
    the satellites' pixels join :attr:`Blobs.small_px` (kept out of their neighbours' windows).
    """
    cx = blobs.bbox[:, 0] + (blobs.bbox[:, 2] - blobs.bbox[:, 0]) // 2
    cy = blobs.bbox[:, 1] + (blobs.bbox[:, 3] - blobs.bbox[:, 1]) // 2
    bg = blobs.threshold.background_at(cx, cy)
    base = bg if bg is not None else np.full(blobs.n, float(blobs.threshold.value))
    sat = satellites(blobs.bbox, blobs.peak - base, ratio)
    if not sat.any():
        return blobs
    drop = sat[blobs.blob_of]
    keep = ~sat
    lab = (np.cumsum(keep) - 1)[blobs.blob_of[~drop]]
    out = blobs_from_pixels(blobs.image, blobs.threshold, blobs.px[~drop], blobs.py[~drop], lab,
                            int(keep.sum()))
    gone = np.stack([blobs.px[drop], blobs.py[drop]]).astype(np.int64)
    small = gone if blobs.small_px is None else np.concatenate([blobs.small_px, gone], axis=1)
    return replace(out, small_px=small, dropped=blobs.dropped)


def deblend_blobs(blobs: Blobs, **options) -> Blobs:
    """The blobs with those that fall apart half-way up to their peak split (:mod:`detect.deblend`).

    Returns ``blobs`` itself when none is split; ``options`` as
    :func:`detect.deblend.deblend_pixels`.
    """
    cut = deblend_pixels(blobs, **options)
    if cut is None:
        return blobs
    px, py, lab, n = cut
    return replace(blobs_from_pixels(blobs.image, blobs.threshold, px, py, lab, n),
                   small_px=blobs.small_px)


def _find_blobs(image: np.ndarray, threshold: Threshold, connectivity: int, min_area: int,
                max_area: int | None, labeller: str, max_blobs: int | None, where: str) -> Blobs:
    if min_area < 1:
        raise DetectionInputError(f"min_area must be at least 1, got {min_area}")
    if max_area is not None and max_area < min_area:
        raise DetectionInputError(f"max_area ({max_area}) is below min_area ({min_area})")
    if connectivity not in CONNECTIVITY:
        raise DetectionInputError(f"connectivity must be one of {CONNECTIVITY}, got {connectivity}")
    if max_blobs is not None and not (int(max_blobs) == max_blobs and max_blobs >= 1):
        raise DetectionInputError(f"max_blobs must be a positive integer or None, got {max_blobs!r}")
    if labeller == "sparse" and _scan is not None and (
            threshold.levels is not None
            or (threshold.value >= 0 and threshold.value < np.iinfo(image.dtype).max)):
        return _find_blobs_compiled(image, threshold, connectivity, min_area, max_area,
                                    max_blobs, where)
    x, y, lab = label_bright_pixels(image, threshold if threshold.levels is not None
                                    else threshold.value, connectivity, labeller, threshold.bright)
    order = np.argsort(lab, kind="stable")
    x, y, lab = x[order], y[order], lab[order]
    n_all = int(lab.max()) + 1 if len(lab) else 0
    area_all = np.bincount(lab, minlength=n_all)
    keep = area_all >= min_area
    if max_area is not None:
        keep &= area_all <= max_area
    if _too_many(int(keep.sum()), max_blobs, threshold, where):
        return _no_blobs(image, threshold, int(keep.sum()))
    n = n_all
    small = None
    if not keep.all():
        sel = keep[lab]
        tiny = (area_all < min_area)[lab]
        small = np.stack([x[tiny], y[tiny]]).astype(np.int64) if tiny.any() else None
        x, y, lab = x[sel], y[sel], lab[sel]
        lab = (np.cumsum(keep) - 1)[lab]
        n = int(keep.sum())
    blobs = blobs_from_pixels(image, threshold, x, y, lab, n)
    return blobs if small is None else replace(blobs, small_px=small)


def blobs_from_pixels(image: np.ndarray, threshold: Threshold, x: np.ndarray, y: np.ndarray,
                      lab: np.ndarray, n: int) -> Blobs:
    """:class:`Blobs` from labelled pixels.

    ``x, y, lab`` (P,) int: grouped by ``lab`` (0 .. n-1, numbered in raster order of
    each blob's first pixel), in raster order within each blob.
    """
    h, w = image.shape
    area = np.bincount(lab, minlength=n)
    starts = np.concatenate([[0], np.cumsum(area)])
    value = image[y, x].astype(np.float64)
    if n:
        x0 = np.minimum.reduceat(x, starts[:-1])
        x1 = np.maximum.reduceat(x, starts[:-1])
        y0 = np.minimum.reduceat(y, starts[:-1])
        y1 = np.maximum.reduceat(y, starts[:-1])
        peak = np.maximum.reduceat(value, starts[:-1])
    else:
        x0 = x1 = y0 = y1 = np.zeros(0, np.int64)
        peak = np.zeros(0)
    bbox = np.stack([x0, y0, x1, y1], axis=1).astype(np.int64)
    border = (x0 == 0) | (y0 == 0) | (x1 == w - 1) | (y1 == h - 1)
    cov = second_moments(x, y, lab, area)
    merged = looks_merged(x, y, starts, cov)
    return Blobs(image=image, threshold=threshold, starts=starts, px=x, py=y, value=value,
                 area=area, bbox=bbox, peak=peak, border=border, merged=merged, cov=cov)


def _too_many(n: int, max_blobs: int | None, threshold: Threshold, where: str) -> bool:
    """More blobs than ``max_blobs``: log the warning of :func:`find_blobs` and say so."""
    if max_blobs is None or n <= max_blobs:
        return False
    log.warning("%s%d blobs, more than max_blobs=%d: the threshold (%s, %g DN) lies in the "
                "noise or the frame is flooded; no blob kept for this frame",
                f"{where}: " if where else "", n, max_blobs, threshold.method, threshold.value)
    return True


def _no_blobs(image: np.ndarray, threshold: Threshold, dropped: int = 0) -> Blobs:
    """The blobs of a frame that has none (or whose ``dropped`` blobs were refused)."""
    i64, f64 = np.zeros(0, np.int64), np.zeros(0)
    return Blobs(image=image, threshold=threshold, starts=np.zeros(1, np.int64), px=i64, py=i64,
                 value=f64, area=i64, bbox=np.zeros((0, 4), np.int64), peak=f64,
                 border=np.zeros(0, bool), merged=np.zeros(0, bool), cov=np.zeros((0, 2, 2)),
                 dropped=dropped)


def _find_blobs_compiled(image: np.ndarray, threshold: Threshold, connectivity: int,
                         min_area: int, max_area: int | None, max_blobs: int | None = None,
                         where: str = "") -> Blobs:
    """:func:`find_blobs` by the compiled kernel: labelling and per-blob sums in one pass."""
    image = np.ascontiguousarray(image)
    h, w = image.shape
    if hasattr(_scan, "blob_arrays"):
        return _blobs_from_kernel(image, threshold, connectivity, min_area, max_area, max_blobs, where)
    level = 0 if threshold.levels is not None else int(np.floor(threshold.value))
    run_bytes, stat_bytes = _scan.components(image, h, w, image.itemsize, level, connectivity,
                                             *map_args(threshold))
    runs = np.frombuffer(run_bytes, np.int32).reshape(-1, 4).astype(np.int64)
    stats = np.frombuffer(stat_bytes, np.float64).reshape(-1, 11)
    area = stats[:, 0].astype(np.int64)
    keep = area >= min_area
    if max_area is not None:
        keep &= area <= max_area
    if _too_many(int(keep.sum()), max_blobs, threshold, where):
        return _no_blobs(image, threshold, int(keep.sum()))
    small = None
    if not keep.all():
        tiny = runs[(area < min_area)[runs[:, 3]]]
        if len(tiny):
            tl = tiny[:, 2] - tiny[:, 1]
            small = np.stack([ranges(tiny[:, 1], tl), np.repeat(tiny[:, 0], tl)]).astype(np.int64)
        runs = runs[keep[runs[:, 3]]]
        stats, area = stats[keep], area[keep]
    lengths = runs[:, 2] - runs[:, 1]
    x = ranges(runs[:, 1], lengths)
    y = np.repeat(runs[:, 0], lengths)
    n = len(area)
    starts = np.zeros(n + 1, np.int64)
    np.cumsum(area, out=starts[1:])
    bbox = stats[:, 1:5].astype(np.int64)
    x0, y0, x1, y1 = bbox.T
    border = (x0 == 0) | (y0 == 0) | (x1 == w - 1) | (y1 == h - 1)
    a = np.maximum(area, 1).astype(np.float64)
    mx, my = stats[:, 6] / a, stats[:, 7] / a
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0] = stats[:, 8] / a - mx * mx + 1 / 12     # + 1/12: a pixel's own extent
    cov[:, 1, 1] = stats[:, 9] / a - my * my + 1 / 12
    cov[:, 0, 1] = cov[:, 1, 0] = stats[:, 10] / a - mx * my
    merged = looks_merged(x, y, starts, cov)
    return Blobs(image=image, threshold=threshold, starts=starts, px=x, py=y,
                 value=image[y, x].astype(np.float64), area=area, bbox=bbox, peak=stats[:, 5].copy(),
                 border=border, merged=merged, cov=cov, small_px=small)


_MERGED_ELONGATION = looks_merged.__defaults__[0]
"""The elongation of :func:`detect.deblend.looks_merged`'s first test (its default)."""
_ELONGATION_SCREEN = 0.97 * _MERGED_ELONGATION**2
"""The kernel's count of elongated blobs uses this eigenvalue ratio, a little below
``looks_merged``'s, so that rounding can never hide one it would test."""
_MERGED_MIN_AREA_PX = 6
"""The fewest pixels of a blob ``looks_merged`` tests."""


def _blobs_from_kernel(image: np.ndarray, threshold: Threshold, connectivity: int, min_area: int,
                       max_area: int | None, max_blobs: int | None, where: str) -> Blobs:
    """:func:`_find_blobs_compiled` with every per-blob array made by ``_scan.blob_arrays``.

    The same arrays, bit for bit (the kernel does what the numpy lines after
    ``_scan.components`` do, in the same order), as views of one buffer.
    """
    h, w = image.shape
    level = 0 if threshold.levels is not None else int(np.floor(threshold.value))
    levels = (np.ascontiguousarray(threshold.levels, np.int64), int(threshold.tile_px)) \
        if threshold.levels is not None else (None, 0)
    kept, n, p, m, buf, elongated = _scan.blob_arrays(
        image, h, w, image.itemsize, level, connectivity, *levels, int(min_area),
        -1 if max_area is None else int(max_area), -1 if max_blobs is None else int(max_blobs),
        _ELONGATION_SCREEN, _MERGED_MIN_AREA_PX)
    if buf is None:
        _too_many(kept, max_blobs, threshold, where)
        return _no_blobs(image, threshold, kept)
    ints = np.frombuffer(buf, np.int64)
    floats = ints.view(np.float64)
    a1, a2, a3 = p, 2 * p, 3 * p
    a4 = a3 + n + 1
    a5, a6 = a4 + n, a4 + 5 * n
    a7, a8, a9 = a6 + n, a6 + 2 * n, a6 + 6 * n
    x, y, value = ints[:a1], ints[a1:a2], floats[a2:a3]
    starts, area = ints[a3:a4], ints[a4:a5]
    bbox = ints[a5:a6].reshape(n, 4)
    peak, border = floats[a6:a7], ints[a7:a8].astype(bool)
    cov = floats[a8:a9].reshape(n, 2, 2)
    small = ints[a9:a9 + 2 * m].reshape(2, m) if m else None
    # No elongated blob (the kernel's count, on a looser test): none can look merged.
    merged = looks_merged(x, y, starts, cov) if elongated else np.zeros(n, bool)
    return Blobs(image=image, threshold=threshold, starts=starts, px=x, py=y, value=value, area=area,
                 bbox=bbox, peak=peak, border=border, merged=merged, cov=cov, small_px=small)
