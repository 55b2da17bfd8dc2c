"""The pixel noise of an image, measured from the image: what every estimator's ``sigma_px`` uses.

A centre's uncertainty follows from the noise of the pixels it is computed
from. At a marker's pixels that noise is not the background's: shot noise
grows with the light, and a real camera adds more (per-pixel gain spread,
compression, the residue of motion within the exposure). None of this is
known in advance, so it is measured, per image (and, through
:func:`detect.batch.detect_take`, pooled over a take), with the model

    var(pixel) = v0 + slope * max(value - background, 0)          (DN^2)

``v0`` is the background's variance: the robust (MAD) spread of the windows'
background pixels (those at least 2 px from any blob), pooled over the
image's blobs (the local background: the ``noise`` threshold's tiles of 64 px
take in gradients of the light too), or the tiles' noise when the windows
have too few; at least the rounding's 1/12 DN^2. ``slope`` (DN^2 per DN:
``1 / gain`` for a shot-noise-limited sensor) is read off the blobs
themselves by **splitting each blob's pixels in two**, the two colours of a
checkerboard: the background-subtracted centroid of the white pixels and
that of the black ones see independent noise (for noise independent from
pixel to pixel) and, for a spot more than about a pixel wide, the same
signal (a checkerboard's sampling of a smooth spot has its first alias at
the spatial frequency ``(1/2, 1/2)`` cycles a pixel). Each half's centroid
has about twice the full centroid's variance, so

    var(x) ~ ((x_white - x_black)^2 + (y_white - y_black)^2) / 8

per coordinate, one sample a blob with two degrees of freedom (so it is
``var`` times a chi-square of 2 degrees over 2, of median ``ln 2``). The
propagated variance of the same centroid is linear in the model's two
parameters, ``var_b = A_b v0 + B_b slope`` (``A_b = sum(d_i^2) / W^2``, ``B_b
= sum(d_i^2 s_i) / W^2`` over the window's pixels, ``s_i`` their signal,
``d_i`` their distance from the centre per axis, ``W`` the signal's sum), so
``slope`` is the value at which the median over the blobs of ``split_b /
var_b`` is ``ln 2``; the median makes one odd blob (a hot pixel, a
reflection's sharp-edged plateau, an occluded marker) count for nothing.
Blobs of fewer than :data:`MIN_SPLIT_AREA_PX` pixels take no part (the two
halves of a pixel or two are not two samples of one spot).

What this measures is all the noise that is independent from pixel to
pixel, whatever its source: on the simulator's frames (``tests/detect/
test_pixel_noise.py``) it finds the sensor's ``1 / gain`` within 10-40 % (the
rounding to integers adds to it) and the 2 % pixel-gain spread of the
``hot_pixels`` preset as extra slope. Noise correlated between neighbouring
pixels (compression's 8 x 8 blocks, column offsets) is seen only in part:
the estimators add a model term for what the noise model misses (their own
modules say which).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from detect.errors import DetectionInputError
from detect.reduce import median

__all__ = ["MIN_SPLIT_AREA_PX", "PixelNoise", "estimate_pixel_noise", "pixel_noise_of", "pool_pixel_noise",
           "split_centroids", "solve_slope"]

MIN_SPLIT_AREA_PX = 4
"""Blobs of fewer pixels do not take part in the split estimate of the slope."""
_LN2 = float(np.log(2.0))
_ROUNDING = 1.0 / 12.0

_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class PixelNoise:
    """The pixel-noise model ``v0 + slope * signal`` of an image or a take (see the module).

    Attributes
    ----------
    v0 : float
        Background variance, DN^2 (at least 1/12, the rounding).
    slope : float
        Variance per DN of signal over the background, DN^2 / DN (>= 0).
    n_blobs : int
        Blobs the slope was measured on (0: no blob could be used; the slope
        is then 0, or the take's).
    """

    v0: float
    slope: float
    n_blobs: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.v0) and self.v0 > 0 and np.isfinite(self.slope) and self.slope >= 0):
            raise DetectionInputError(f"PixelNoise needs v0 > 0 and slope >= 0 (finite), got "
                                      f"v0={self.v0!r}, slope={self.slope!r}")

    def variance(self, signal: np.ndarray) -> np.ndarray:
        """Variance of pixels of ``signal`` DN over the background (any shape, float): DN^2."""
        return self.v0 + self.slope * np.maximum(signal, 0.0)

    @property
    def gain_e_per_dn(self) -> float | None:
        """``1 / slope`` (the gain a shot-noise-limited sensor would have), None for no slope."""
        return 1.0 / self.slope if self.slope > 0 else None

    @property
    def read_noise_dn(self) -> float:
        """The background's noise with the rounding taken out, DN (>= 0)."""
        return float(np.sqrt(max(self.v0 - _ROUNDING, 0.0)))


def split_centroids(values: np.ndarray, weights: np.ndarray, xx: np.ndarray,
                    yy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per window: the centroid, its propagated-variance coefficients and the split variance.

    Parameters
    ----------
    values : (k, s, s) float64
        Unused pixels hold 0 in ``weights``; ``values`` itself is only shape.
    weights : (k, s, s) float64
        Background-subtracted signal of the pixels that take part (0 elsewhere), DN.
    xx, yy : (k, s, s) float64
        Pixel coordinates, px.

    Returns
    -------
    xy : (k, 2) float64
        The weighted centroid, px (NaN for no weight).
    ab : (k, 2) float64
        ``A, B`` of the module's notes: ``var = A v0 + B slope`` per axis, px^2 / DN^2 and px^2 / DN.
    split : (k,) float64
        The split estimate of the per-axis variance, px^2 (NaN when a half has no weight).
    """
    del values
    par = ((xx.astype(np.int64) + yy.astype(np.int64)) & 1).astype(bool)
    w_w = np.where(par, weights, 0.0)
    w_b = weights - w_w
    with np.errstate(invalid="ignore", divide="ignore"):
        sw, s_w, s_b = (a.sum(axis=(1, 2)) for a in (weights, w_w, w_b))
        x = (weights * xx).sum(axis=(1, 2)) / sw
        y = (weights * yy).sum(axis=(1, 2)) / sw
        dxw = (w_w * xx).sum(axis=(1, 2)) / s_w - (w_b * xx).sum(axis=(1, 2)) / s_b
        dyw = (w_w * yy).sum(axis=(1, 2)) / s_w - (w_b * yy).sum(axis=(1, 2)) / s_b
        used = weights > 0
        d2 = 0.5 * ((xx - x[:, None, None]) ** 2 + (yy - y[:, None, None]) ** 2)
        a = np.where(used, d2, 0.0).sum(axis=(1, 2)) / sw**2
        b = (d2 * weights).sum(axis=(1, 2)) / sw**2
        split = (dxw**2 + dyw**2) / 8.0
    return np.column_stack([x, y]), np.column_stack([a, b]), split


def solve_slope(split: np.ndarray, ab: np.ndarray, v0: float) -> tuple[float, int]:
    """The slope at which the median of ``split / (A v0 + B slope)`` is ``ln 2``: (slope, blobs used).

    ``split`` (k,) and ``ab`` (k, 2) as :func:`split_centroids` returns them;
    non-finite rows are left out. A slope of 0 when even that makes the
    median fall below ``ln 2`` (the background's noise explains the split).
    """
    ok = np.isfinite(split) & np.isfinite(ab).all(axis=1) & (ab[:, 1] > 0)
    s, a, b = split[ok], ab[ok, 0], ab[ok, 1]
    if len(s) == 0:
        return 0.0, 0
    # Each ratio falls with the slope and crosses ln 2 at its own slope_i: the median ratio is
    # above ln 2 exactly when more than half the slope_i are above the slope, so the slope
    # sought is the median of the slope_i.
    slope_i = (s / _LN2 - a * v0) / b
    return max(median(slope_i), 0.0), len(s)


def estimate_pixel_noise(blobs) -> PixelNoise:
    """Measure the pixel-noise model of one image's blobs (see the module's notes).

    Parameters
    ----------
    blobs : Blobs
        The blobs of one image.

    Returns
    -------
    PixelNoise
        With ``v0`` from the windows' background (the threshold's tiles when
        the windows have too few background pixels) and ``slope`` from the split.
    """
    return pool_pixel_noise([blobs])


def pool_pixel_noise(many: list) -> PixelNoise:
    """One pixel-noise model from the blobs of several images of one camera (a take's).

    ``v0`` is the window-weighted mean of the images' background variances and
    the slope is solved once over all their blobs (:func:`solve_slope`), so a
    take's few-marker frames pool into one estimate. The sums come from
    :func:`detect.window_stats.window_stats` (the blob and its 1-px surroundings).
    """
    from detect.window_stats import window_stats

    stats = [window_stats(b) for b in many]
    rings = [(st.ring_var, st.ring_n) for st in stats if np.isfinite(st.ring_var)]
    if len(rings) == 1:   # numpy's weighted mean of one value, without its overhead (same bits)
        v0 = float(rings[0][0] * rings[0][1]) / float(rings[0][1])
    elif rings:
        v0 = float(np.average([v for v, _ in rings], weights=[k for _, k in rings]))
    else:
        tiles = [float(np.median(b.threshold.noise)) ** 2 for b in many
                 if b.threshold.noise is not None]
        v0 = float(np.median(tiles)) if tiles else 1.0
    v0 = max(v0, _ROUNDING)
    if len(stats) == 1:
        return _one_image(stats[0], v0)
    split = np.concatenate([st.split[st.area >= MIN_SPLIT_AREA_PX] for st in stats]
                           or [np.zeros(0)])
    ab = np.concatenate([np.column_stack([st.a, st.b])[st.area >= MIN_SPLIT_AREA_PX]
                         for st in stats] or [np.zeros((0, 2))])
    slope, used = solve_slope(split, ab, v0)
    return PixelNoise(v0, slope, used)


def _one_image(st, v0: float) -> PixelNoise:
    """:func:`solve_slope` over one image's window stats, in fewer array operations (same bits)."""
    a, b, split = st.a, st.b, st.split
    ok = (st.area >= MIN_SPLIT_AREA_PX) & (b > 0) & np.isfinite(split) & np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return PixelNoise(v0, 0.0, 0)
    if ok.all():
        slope_i = (split / _LN2 - a * v0) / b
    else:
        slope_i = (split[ok] / _LN2 - a[ok] * v0) / b[ok]
    return PixelNoise(v0, max(median(slope_i), 0.0), len(slope_i))


def pixel_noise_of(blobs, noise: PixelNoise | None = None) -> PixelNoise:
    """The pixel noise to use for ``blobs``: ``noise`` when given, else measured once and kept."""
    if noise is not None:
        if not isinstance(noise, PixelNoise):
            raise DetectionInputError(f"pixel_noise must be a PixelNoise, got {type(noise).__name__}")
        return noise
    try:
        return _CACHE[blobs]
    except (KeyError, TypeError):
        pass
    est = estimate_pixel_noise(blobs)
    try:
        _CACHE[blobs] = est
    except TypeError:  # pragma: no cover - an object without weak references
        pass
    return est
