"""The ``noise`` threshold: the local background plus a multiple of its noise, per tile.

A global threshold (iterative, Otsu) splits the image's histogram in two. On
a frame with no marker it splits the noise (tens of thousands of "blobs"),
and one bright reflection drags it up until dim markers vanish. This
threshold asks instead what the background of each part of the image is and
how much it scatters, and keeps the pixels that the background does not
explain.

Per tile of ``tile_px`` x ``tile_px`` pixels (64 by default; the last row and
column of tiles take the remainder of the image):

1. The histogram of every second pixel of every second row (1,024 pixels a
   tile) gives the median ``m`` and the spreads ``m - q(0.159)`` (the lower
   half's), ``q(0.841) - m`` (the upper half's) and ``(q(0.977) - m) / 2``
   (the upper tail's at two sigma); each equals the noise's sigma for
   Gaussian noise. Quantiles spread each bin's count over its width, so a
   quantised background (an 8-bit sensor whose noise is a fraction of a DN)
   still gives finite, continuous estimates; the rounding then counts as
   noise (a variance of 1/12 DN^2 more), which errs on the safe side.
   Three rounds clip the sample to ``m +- 4 s`` about the previous round's
   values (the first round's ``s`` the lower half's, which bright pixels
   cannot inflate), so that marker pixels, a reflection or saturated cores in
   the tile do not count as background.
2. The skew (a shot-noise background has a longer upper tail than a
   Gaussian) is read off the upper tail with the Cornish-Fisher expansion of
   the quantile about the mean ``mu``, ``q(z) = mu + sigma (z + g (z^2 - 1))``
   (``g`` is the skewness over 6): the median is ``mu - g sigma``, so the
   spreads are ``lo = sigma (1 - g)``, ``hi = sigma (1 + g)`` and ``hi2 =
   sigma (1 + 2 g)``, and ``g = (hi2 - hi) / (2 hi - hi2)``. One tile's 1,024
   pixels put only about 23 above its two sigma point, so ``g`` is the median
   over all tiles (the sensor's noise is one process), and 0 when negative or
   when the noise is below 1 DN (where rounding, not the signal, shapes the
   histogram, and the minimum contrast holds the level anyway). The tile's
   noise ``sigma`` is the larger of ``lo / (1 - g)`` and ``hi / (1 + g)``: the
   upper one follows a clipped background (black level at 0), the lower one a
   tile whose upper half is crowded with markers' halos. A gradient within a
   tile (vignetting, uneven light) widens the spread too, as it should: the
   tile's one level must clear all of its background.
3. The background and noise of each tile are replaced by their medians over
   the tile and its eight neighbours: a tile covered by a large marker or a
   reflection (up to nearly half of it) takes its neighbours' values.
4. The tile's level is ``ceil(m + max(sigma (k + g k^2), min_contrast) -
   0.5)`` (``q(k)`` of step 2, from the median): pixels strictly above it are
   marker pixels (the ``- 0.5`` and the ceiling: a pixel reads the integer
   nearest its signal).

The multiple ``k`` follows from the false alarms wanted per frame, ``F``
(``false_alarms``, default 0.5). In background alone each pixel exceeds
``m + k sigma`` with probability ``Q(k) = P(Z > k)`` for Gaussian noise, and
each blob of pure noise has at least one such pixel, so a frame of ``N``
pixels has on average at most ``N Q(k)`` false blobs, of any area. Setting
``N Q(k) = F`` gives ``k = Q^-1(F / N)``: 4.94 for 0.5 false blobs in a
1280 x 1024 frame, 4.65 in 640 x 480 (with ``min_area`` above 1 the false
blobs are fewer still: a noise blob needs that many neighbouring pixels
above the level). For a skewed background the ``k``-sigma point of a
Gaussian falls short of the same tail probability; the skew term moves it
out: for Poisson noise of 8 DN with 1.5 DN of read noise (skewness 0.24,
``g = 0.04``) from 24 to 27-28 DN, and the false blobs of a 1280 x 1024 frame
from 6.4 to 0.2 at 27 DN (exact sums over the Poisson-Gaussian law; 0.3
counted over ten such frames drawn by numpy). ``min_contrast`` (default 4 DN
at 8 bits, scaled by ``2 ** (bit_depth - 8)``: 16 DN at 10 bits, 64 at 12,
1,024 at 16) keeps a level above a background so flat that its noise is all
rounding.

What it finds is everything the background does not explain: markers down to
a few DN of contrast (in the simulator's taped bar take, a marker 96 % hidden
peaking at 10 DN, which the iterative threshold missed), but also faint light
that is no marker (the simulator's ambient clutter patches of 5 to 8 DN).
``min_contrast_dn`` or ``min_area`` raise the bar where that matters. With this
threshold :func:`detect.regions.find_blobs` also splits blobs that are two
markers whose tails touch (:mod:`detect.deblend`).

The cost is one pass over a quarter of the pixels (the compiled kernel
:mod:`detect._scan`; a numpy loop over the tiles without it), and the
labelling compares each pixel with its tile's level in the same vectorised
pass as a single threshold.
"""

from __future__ import annotations

from functools import lru_cache
from statistics import NormalDist

import numpy as np

from detect.errors import DetectionInputError
from detect.level import Threshold, check_image
from detect.reduce import median, nan_to_zero

try:  # the compiled tile statistics; a numpy loop over the tiles stands in without it
    from detect import _scan
except ImportError:  # pragma: no cover - exercised by forcing the fallback in the tests
    _scan = None

__all__ = ["DEFAULT_FALSE_ALARMS", "DEFAULT_TILE_PX", "MIN_CONTRAST_8BIT_DN", "noise_k",
           "noise_threshold", "tile_grid", "tile_statistics"]

DEFAULT_TILE_PX = 64
"""Side of the tiles, px: 320 tiles in a 1280 x 1024 frame, each of 1,024 sampled pixels."""
DEFAULT_FALSE_ALARMS = 0.5
"""False blobs allowed per frame of background alone, on average (Gaussian noise)."""
MIN_CONTRAST_8BIT_DN = 4.0
"""The least contrast over the background at 8 bits, DN; ``2 ** (bits - 8)`` times that at more."""
_STEP = 2          # every second pixel of every second row
_CLIP = 4.0        # the sample is clipped to the median +- 4 spreads
_ROUNDS = 3
_BINS = 4096       # most bins of a tile's histogram (uint16: wider bins past that)
_P_LO, _P_HI, _P_HI2 = 0.15866, 0.84134, 0.97725   # -1, +1, +2 sigma
_MAX_SKEW = 0.3    # g (skewness / 6) at most: a Poisson law of 1 count has 0.17


def noise_k(false_alarms: float, n_pixels: int) -> float:
    """The multiple of the noise for ``false_alarms`` false blobs in ``n_pixels`` (see the module).

    >>> round(noise_k(0.5, 1280 * 1024), 2)
    4.94
    """
    if not (np.isfinite(false_alarms) and 0 < false_alarms):
        raise DetectionInputError(f"false_alarms must be a positive number per frame, got {false_alarms!r}")
    return _noise_k(float(false_alarms), max(int(n_pixels), 1))


@lru_cache(maxsize=64)
def _noise_k(false_alarms: float, n_pixels: int) -> float:
    """:func:`noise_k` of checked arguments (a take's frames share them)."""
    p = min(false_alarms / n_pixels, 0.5)
    return float(NormalDist().inv_cdf(1.0 - p))


def tile_grid(shape: tuple[int, int], tile_px: int) -> tuple[int, int]:
    """Tiles along rows and columns, ``(nty, ntx)``: ``side // tile_px``, at least 1."""
    h, w = shape
    return max(h // tile_px, 1), max(w // tile_px, 1)


def bit_depth_of(image: np.ndarray) -> int:
    """The bit depth an image was recorded at, as far as it shows.

    8 for ``uint8``; for ``uint16`` the smallest of 10, 12, 14 and 16 that holds
    its largest value (a dark frame may read low).
    """
    if image.dtype == np.uint8:
        return 8
    top = int(image.max())
    for bits in (10, 12, 14):
        if top < 2**bits:
            return bits
    return 16


def tile_statistics(image: np.ndarray, tile_px: int = DEFAULT_TILE_PX) -> np.ndarray:
    """Robust background statistics of each tile (steps 1 and 2 of the module's notes).

    Parameters
    ----------
    image : (H, W) uint8 or uint16
    tile_px : int
        Tile side, px.

    Returns
    -------
    (nty, ntx, 5) float64
        Per tile: the median ``m`` (DN), the lower, upper and upper-tail
        spreads (DN) and the pixels left in the clipped sample.
    """
    check_image(image)
    if int(tile_px) != tile_px or tile_px < 2:
        raise DetectionInputError(f"tile_px must be an integer of at least 2, got {tile_px!r}")
    image = np.ascontiguousarray(image)
    h, w = image.shape
    nty, ntx = tile_grid(image.shape, int(tile_px))
    if _scan is not None:
        raw = _scan.tile_stats(image, h, w, image.itemsize, int(tile_px), _STEP)
        return np.frombuffer(raw, np.float64).reshape(nty, ntx, 5).copy()
    out = np.empty((nty, ntx, 5))
    off = _STEP // 2
    for ty in range(nty):
        y0, y1 = ty * tile_px, (h if ty == nty - 1 else (ty + 1) * tile_px)
        ys = y0 + (off if y1 - y0 > off else 0)
        for tx in range(ntx):
            x0, x1 = tx * tile_px, (w if tx == ntx - 1 else (tx + 1) * tile_px)
            xs = x0 + (off if x1 - x0 > off else 0)
            out[ty, tx] = _robust(image[ys:y1:_STEP, xs:x1:_STEP].ravel())
    return out


def _robust(sample: np.ndarray) -> np.ndarray:
    """Step 1 of the module's notes for one tile's sample (the kernel's ``tile_robust``)."""
    vmin, vmax = int(sample.min()), int(sample.max())
    shift = 0
    while (vmax - vmin) >> shift >= _BINS:
        shift += 1
    width = float(1 << shift)
    hist = np.bincount((sample.astype(np.int64) - vmin) >> shift)
    cum = np.concatenate([[0], np.cumsum(hist)])
    nb = len(hist)

    def q(p: float, b0: int, b1: int) -> float:
        lo, total = cum[b0], cum[b1 + 1] - cum[b0]
        if total <= 0:
            return np.nan
        target = lo + p * total
        a = b0 + int(np.searchsorted(cum[b0 + 1:b1 + 2], target, side="right"))
        a = min(a, b1)
        in_bin = cum[a + 1] - cum[a]
        frac = (target - cum[a]) / in_bin if in_bin > 0 else 0.5
        return vmin - 0.5 + (a + frac) * width

    def bin_of(v: float) -> int:
        j = np.floor((v + 0.5 - vmin) / width)
        return int(min(max(j, 0), nb - 1))

    b0, b1 = 0, nb - 1
    m = q(0.5, b0, b1)
    s = m - q(_P_LO, b0, b1)
    lo = hi = hi2 = np.nan
    for rnd in range(_ROUNDS):
        c0, c1 = bin_of(m - _CLIP * s), bin_of(m + _CLIP * s)
        if rnd > 0 and (c0, c1) == (b0, b1):
            break
        b0, b1 = c0, c1
        m = q(0.5, b0, b1)
        lo = m - q(_P_LO, b0, b1)
        hi = q(_P_HI, b0, b1) - m
        hi2 = 0.5 * (q(_P_HI2, b0, b1) - m)
        s = max(lo, hi)
    return np.array([m, lo, hi, hi2, float(cum[b1 + 1] - cum[b0])])


def _median3x3(grids: np.ndarray) -> np.ndarray:
    """Median of each cell and its eight neighbours (edges repeat), over the last two axes.

    The compiled kernel's, or numpy's sort of the nine (the same values: NaN sorts last).
    """
    h, w = grids.shape[-2:]
    if _scan is not None and grids.size:
        src = np.ascontiguousarray(grids, np.float64)
        out = np.empty_like(src)
        _scan.median3x3(src, src.size // (h * w), h, w, out)
        return out
    p = np.pad(grids, [(0, 0)] * (grids.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    stack = np.stack([p[..., i:i + h, j:j + w] for i in range(3) for j in range(3)])
    stack.sort(axis=0)
    return stack[4]


def noise_threshold(image: np.ndarray, *, tile_px: int = DEFAULT_TILE_PX,
                    false_alarms: float = DEFAULT_FALSE_ALARMS,
                    min_contrast_dn: float | None = None, bit_depth: int | None = None) -> Threshold:
    """The per-tile threshold of the module's notes.

    Parameters
    ----------
    image : (H, W) uint8 or uint16
    tile_px : int
        Tile side, px (at least 2).
    false_alarms : float
        False blobs allowed per frame of background alone, on average; sets ``k``.
    min_contrast_dn : float, optional
        The least level over the background, DN; default
        ``MIN_CONTRAST_8BIT_DN * 2 ** (bit_depth - 8)``.
    bit_depth : int, optional
        The sensor's bit depth, for the default ``min_contrast_dn``; default
        from the image (:func:`bit_depth_of`).

    Returns
    -------
    Threshold
        ``method="noise"``; ``levels`` (nty, ntx) int64, the tiles' levels
        (DN); ``background`` (the median) and ``noise`` (sigma, before the
        skew term) (nty, ntx) float64, DN; ``value`` the median of the
        levels (a summary: a blob's own level is :meth:`Threshold.level_at`
        its position).

    Raises
    ------
    DetectionInputError
        For a bad image or option.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> img = rng.normal(20, 2, (256, 256)).round().astype(np.uint8)
    >>> t = noise_threshold(img)
    >>> t.levels.shape, int(np.median(t.levels))
    ((4, 4), 29)
    """
    check_image(image)
    if bit_depth is None:
        bit_depth = bit_depth_of(image)
    if bit_depth not in range(1, 17) or (image.dtype == np.uint8 and bit_depth > 8):
        raise DetectionInputError(f"bit_depth must be 1..8 for uint8 or 9..16 for uint16, got {bit_depth!r}")
    if min_contrast_dn is None:
        min_contrast_dn = MIN_CONTRAST_8BIT_DN * 2.0 ** (bit_depth - 8)
    if not (np.isfinite(min_contrast_dn) and min_contrast_dn > 0):
        raise DetectionInputError(f"min_contrast_dn must be a positive number of DN, got {min_contrast_dn!r}")
    k = noise_k(false_alarms, image.size)
    st = tile_statistics(image, tile_px)
    m, lo, hi, hi2 = (st[..., j] for j in range(4))
    with np.errstate(invalid="ignore", divide="ignore"):
        g = np.where(np.fmax(lo, hi) >= 1.0, (hi2 - hi) / (2.0 * hi - hi2), 0.0)
    g = min(max(median(nan_to_zero(g)), 0.0), _MAX_SKEW)
    sigma = np.fmax(lo / (1.0 - g), hi / (1.0 + g))
    background, noise = _median3x3(np.stack([m, sigma]))
    top = float(np.iinfo(image.dtype).max)
    over = np.maximum(noise * (k + g * k * k), float(min_contrast_dn))
    levels = np.minimum(np.maximum(np.ceil(background + over - 0.5), 0), top).astype(np.int64)
    return Threshold(median(levels), "noise", levels=levels, tile_px=int(tile_px),
                     background=background, noise=noise)
