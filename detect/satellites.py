"""Satellites: faint blobs right beside a far brighter one, made of its light.

A bright spot does not only light its own pixels. Compression rings around
its edges (JPEG and MPEG-4 quantise each 8 x 8 block's frequencies, and the
lost ones come back as ripples of both signs over the block), a lens throws
a halo and flare tails around it. Ripples a few DN above a dark background
pass the ``noise`` threshold, whose noise is that of the background: on the
simulator's compressed frames (``jpeg_ir`` at quality 75, ``mpeg4_webcam``),
20-75 blobs a 480x360 frame after the minimum area, every one within 6 px
(gap between bounding boxes) of a marker and at 2-8 % of its contrast (99 %
below 7.6 %, none above 10 %).

A marker beside another is as bright as its neighbour within a factor of a
few (retroreflectors of one kind at similar distances), so a blob whose
contrast over the background is below :data:`SATELLITE_RATIO` of a blob
within :data:`SATELLITE_GAP_PX` of it is taken for that blob's satellite and
dropped. The price: a genuine marker at less than a tenth of the contrast of
a neighbour within 8 px is lost too (``satellite_ratio=0`` keeps all).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SATELLITE_GAP_PX", "SATELLITE_RATIO", "satellites"]

SATELLITE_RATIO = 0.1
"""A blob of less than this share of a neighbour's contrast is its satellite."""
SATELLITE_GAP_PX = 8
"""Neighbours: bounding boxes at most this far apart, px (one compression block)."""
_CHUNK = 2_000_000  # pairs compared at once


def satellites(bbox: np.ndarray, contrast: np.ndarray, ratio: float = SATELLITE_RATIO,
               gap_px: int = SATELLITE_GAP_PX) -> np.ndarray:
    """Which blobs are satellites of a brighter neighbour (see the module).

    Parameters
    ----------
    bbox : (n, 4) int
        ``x0, y0, x1, y1`` of each blob, px (inclusive).
    contrast : (n,) float
        Peak over the background of each blob, DN.
    ratio : float
        :data:`SATELLITE_RATIO`; 0 finds none.
    gap_px : int
        :data:`SATELLITE_GAP_PX`.

    Returns
    -------
    (n,) bool
    """
    n = len(contrast)
    out = np.zeros(n, bool)
    if n < 2 or not ratio > 0:
        return out
    contrast = np.asarray(contrast, np.float64)
    top = float(np.max(contrast))
    dim = np.flatnonzero(contrast < ratio * top)
    bright = np.flatnonzero(contrast > np.min(contrast) / ratio)
    if len(dim) == 0 or len(bright) == 0:
        return out
    b = np.asarray(bbox, np.int64)
    step = max(1, _CHUNK // len(bright))
    for s in range(0, len(dim), step):
        d = dim[s:s + step]
        gx = np.maximum(b[bright, None, 0] - b[None, d, 2], b[None, d, 0] - b[bright, None, 2])
        gy = np.maximum(b[bright, None, 1] - b[None, d, 3], b[None, d, 1] - b[bright, None, 3])
        near = np.maximum(gx, gy) <= gap_px
        brighter = contrast[bright, None] * ratio > contrast[None, d]
        out[d] = (near & brighter).any(axis=0)
    return out
