"""Deblending: a blob that is two markers at a higher level is split in two.

A threshold just above the background (the ``noise`` method) keeps each
marker's blurred tails, which the centre estimators use, but it also joins two
markers whose tails touch: two 3 px markers whose silhouettes are 0.1 px apart
make one blob at 8 DN over the background and two at half their peak, where the
study's iterative threshold cut them. So each blob that could be two markers
(elongated: the square root of its second moments' eigenvalue ratio at least
``min_elongation``, 1.3; a disc gives 1.0, two touching equal discs 2.2, a
half-hidden disc 1.6) is cut again at half-way between its threshold and its
peak. If it falls apart into two or more parts of at least ``min_part_px``
pixels each, every pixel of the blob goes to the nearest part (by distance to
its pixels): the blobs still cover exactly the pixels above the threshold, only
grouped by marker. A half-hidden or motion-blurred marker stays one part at that
level, and one blob.

The shape statistics of a blob that the regions use live here too: its second
moments, and whether it looks like two merged markers (the ``merged`` flag).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:  # regions imports this module's shape statistics
    from detect.regions import Blobs

__all__ = ["MIN_ELONGATION", "deblend_pixels", "looks_merged", "second_moments", "split_candidates"]

MIN_ELONGATION = 1.3
"""The least elongation (square root of the second moments' eigenvalue ratio) of a blob
that is cut again."""


def split_candidates(blobs: Blobs, min_elongation: float = MIN_ELONGATION,
                     min_area: int = 8) -> np.ndarray:
    """(k,) int: the blobs elongated enough (and of at least ``min_area`` px) to be two markers."""
    c = blobs.cov
    tr = c[:, 0, 0] + c[:, 1, 1]
    half = np.sqrt(0.25 * (c[:, 0, 0] - c[:, 1, 1]) ** 2 + c[:, 0, 1] ** 2)
    lo, hi = 0.5 * tr - half, 0.5 * tr + half
    with np.errstate(invalid="ignore", divide="ignore"):
        elongated = hi > min_elongation**2 * lo
    return np.flatnonzero(elongated & (blobs.area >= min_area))


def deblend_pixels(blobs: Blobs, min_elongation: float = MIN_ELONGATION, min_part_px: int = 3
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """Split the blobs that are two (or more) markers (see the module's notes).

    Parameters
    ----------
    blobs : Blobs
    min_elongation : float
        Blobs less elongated are left as they are.
    min_part_px : int
        Parts of fewer pixels at the higher level do not count (noise).

    Returns
    -------
    tuple or None
        ``(px, py, label, n)``: the same pixels, (m,) int each, grouped by their
        new blob ``label`` (0 .. n-1, numbered again in raster order of each
        blob's first pixel: a split blob's pixels in two or more blobs), for
        :func:`detect.regions.blobs_from_pixels`; None when nothing was split
        (:func:`detect.regions.deblend_blobs` makes the blobs).
    """
    cand = split_candidates(blobs, min_elongation, 2 * min_part_px + 2)
    if len(cand) == 0:
        return None
    lab = blobs.blob_of.copy()
    next_label = blobs.n
    split = False
    level = blobs.level
    for i in cand:
        sl = slice(blobs.starts[i], blobs.starts[i + 1])
        parts = _parts(blobs.px[sl], blobs.py[sl], blobs.value[sl],
                       0.5 * (level[i] + blobs.peak[i]), min_part_px)
        if parts is None:
            continue
        split = True
        new = np.where(parts == 0, i, next_label + parts - 1)
        next_label += int(parts.max())
        lab[sl] = new
    if not split:
        return None
    # Number the blobs again by their first pixel (raster order), and group their pixels.
    h, w = blobs.image.shape
    flat = blobs.py * w + blobs.px
    first = np.full(next_label, np.iinfo(np.int64).max)
    np.minimum.at(first, lab, flat)
    rank = np.empty(next_label, np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(next_label)
    lab = rank[lab]
    order = np.lexsort((flat, lab))
    return blobs.px[order], blobs.py[order], lab[order], next_label


def _parts(x: np.ndarray, y: np.ndarray, v: np.ndarray, level: float,
           min_part_px: int) -> np.ndarray | None:
    """Each pixel's part (0 .. k-1), or None.

    None unless the blob's pixels above ``level`` form k >= 2 parts of at least
    ``min_part_px`` pixels each.
    """
    x0, y0 = int(x.min()), int(y.min())
    hgt, wid = int(y.max()) - y0 + 1, int(x.max()) - x0 + 1
    high = np.zeros((hgt, wid), np.uint8)
    high[y - y0, x - x0] = v > level
    n, comp = cv2.connectedComponents(high, connectivity=8)
    if n < 3:
        return None
    sizes = np.bincount(comp.ravel(), minlength=n)
    keep = np.flatnonzero(sizes >= min_part_px)
    keep = keep[keep > 0]
    if len(keep) < 2:
        return None
    # Every pixel to its nearest part: the distance transform to the parts' pixels (zeros),
    # labelled by the part each nearest zero belongs to.
    seeds = np.isin(comp, keep)
    _, near = cv2.distanceTransformWithLabels((~seeds).astype(np.uint8), cv2.DIST_L2, 5,
                                              labelType=cv2.DIST_LABEL_CCOMP)
    which = np.zeros(int(near.max()) + 1, np.int64)
    which[near[seeds]] = np.searchsorted(keep, comp[seeds])
    return which[near[y - y0, x - x0]]


def second_moments(x, y, lab, area) -> np.ndarray:
    """Second central moments of each blob's pixel positions (+ 1/12: a pixel's extent), (n, 2, 2)."""
    n = len(area)
    if n == 0:
        return np.zeros((0, 2, 2))
    a = np.maximum(area, 1).astype(np.float64)
    xf, yf = x.astype(np.float64), y.astype(np.float64)
    mx = np.bincount(lab, xf, n) / a
    my = np.bincount(lab, yf, n) / a
    # + 1/12: a pixel's own extent.
    sxx = np.bincount(lab, xf * xf, n) / a - mx * mx + 1 / 12
    syy = np.bincount(lab, yf * yf, n) / a - my * my + 1 / 12
    sxy = np.bincount(lab, xf * yf, n) / a - mx * my
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1], cov[:, 1, 0] = sxx, syy, sxy, sxy
    return cov


def looks_merged(x, y, starts, cov, elongation: float = 2.0, solidity: float = 0.88) -> np.ndarray:
    """Elongated and concave blobs (two markers touching); a half-hidden disc stays convex."""
    n = len(cov)
    merged = np.zeros(n, bool)
    if n == 0:
        return merged
    tr = cov[:, 0, 0] + cov[:, 1, 1]
    half = np.sqrt(0.25 * (cov[:, 0, 0] - cov[:, 1, 1]) ** 2 + cov[:, 0, 1] ** 2)
    lo, hi = 0.5 * tr - half, 0.5 * tr + half  # eigenvalues of the 2 x 2 covariances
    cand = np.flatnonzero((hi > elongation**2 * lo) & (np.diff(starts) >= 6))
    for i in cand:  # few: only the elongated blobs
        sl = slice(starts[i], starts[i + 1])
        # Pixel squares' corners: the hull of the blob's area, not of its pixel centres.
        pts = np.stack([x[sl], y[sl]], 1).astype(np.float32)
        corners = (pts[:, None, :] + np.array([[-.5, -.5], [.5, -.5], [.5, .5], [-.5, .5]],
                                              np.float32)[None]).reshape(-1, 2)
        hull = cv2.convexHull(corners)
        merged[i] = (starts[i + 1] - starts[i]) / max(cv2.contourArea(hull), 1e-9) < solidity
    return merged
