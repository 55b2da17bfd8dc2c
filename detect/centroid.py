"""Centres of mass: the study's binary and grey-level centroids, and a background-subtracted one.

- ``binary_com``: the mean of the blob's pixel coordinates (the original
  system's estimator, the study's baseline).
- ``grey_com``: ``sum(I x) / sum(I)`` over the blob's pixels, exactly as the
  study defines it. Raw intensities carry the background and the threshold
  cuts the marker's tails, so it is pulled towards the pixel grid.
- ``grey_com_bg``: the same over a window around the blob (its pixels and
  those within ``grow`` px, other blobs excluded) with the local background
  (or the threshold, ``subtract="threshold"``) subtracted first, so the
  tails count and the background does not.

All three are vectorised over blobs (``numpy.bincount`` over the pixels).
Their uncertainties follow from the pixel noise: with independent pixels of
variance ``v_i``, ``var(x) = sum(w_i^2 (x_i - x)^2 v_i) / (sum w_i)^2``.
"""

from __future__ import annotations

import numpy as np

from detect.centres import Centres, register
from detect.errors import DetectionInputError
from detect.model_error import window_terms
from detect.pixel_noise import PixelNoise, pixel_noise_of
from detect.reduce import nan_to_zero
from detect.regions import Blobs
from detect.window_stats import GATE_SIGMA, GROW_PX, MIN_CORE_PX, frame_pass, window_columns, window_stats

__all__ = ["binary_com", "grey_com", "grey_com_bg"]


def _noise_variance(dn: np.ndarray, gain_e_per_dn: float | None, read_dn: float) -> np.ndarray:
    """Per-pixel noise variance, DN^2: shot noise (if the gain is known) + read noise + rounding."""
    v = np.full_like(dn, read_dn**2 + 1 / 12, dtype=np.float64)
    if gain_e_per_dn:
        v = v + np.maximum(dn, 0) / gain_e_per_dn
    return v


def _noise_model(blobs: Blobs, gain_e_per_dn: float | None, read_noise_dn: float | None,
                 pixel_noise: PixelNoise | None) -> PixelNoise:
    """The pixel noise for the uncertainty: the sensor's when given, else :mod:`detect.pixel_noise`'s."""
    if gain_e_per_dn is None and read_noise_dn is None:
        return pixel_noise_of(blobs, pixel_noise)
    if gain_e_per_dn is not None and not (np.isfinite(gain_e_per_dn) and gain_e_per_dn > 0):
        raise DetectionInputError(f"gain_e_per_dn must be a positive number, got {gain_e_per_dn!r}")
    read = 0.5 if read_noise_dn is None else float(read_noise_dn)
    if not (np.isfinite(read) and read >= 0):
        raise DetectionInputError(f"read_noise_dn must be a number >= 0, got {read_noise_dn!r}")
    return PixelNoise(read**2 + 1 / 12, 1.0 / gain_e_per_dn if gain_e_per_dn else 0.0)


@register("binary_com")
def binary_com(blobs: Blobs, **_) -> Centres:
    """Mean of the blob's pixel coordinates.

    Its uncertainty is that of the region's outline: about ``0.3 / sqrt(perimeter)``
    px for a disc (each rim pixel in or out at random); reported as NaN.
    """
    if blobs.n == 0:
        return Centres.empty()
    a = blobs.area.astype(np.float64)
    return Centres.simple(blobs.sums(blobs.px) / a, blobs.sums(blobs.py) / a)


@register("grey_com")
def grey_com(blobs: Blobs, gain_e_per_dn: float | None = None, read_noise_dn: float | None = None,
             pixel_noise: PixelNoise | None = None, **_) -> Centres:
    """Intensity-weighted centroid of the blob's pixels, as the study defines it.

    Its ``sigma`` adds three parts in quadrature: the pixel noise propagated
    (``var(x) = sum((x_i - x)^2 v_i) / (sum I_i)^2``, ``v_i`` from the pixel
    noise model, the signal taken over the threshold's background at the
    blob, or the blob's dimmest pixel for a threshold without one), its own
    bias (the pull of the background its raw weights carry and the tails the
    threshold cuts off), estimated by its difference from the
    background-subtracted centroid of the blob and its 1-px surroundings
    (:func:`detect.model_error.window_terms`), and the light asymmetry of
    :mod:`detect.model_error`.

    Parameters
    ----------
    blobs : Blobs
    gain_e_per_dn : float, optional
        Electrons per DN, for the shot-noise part of the uncertainty.
    read_noise_dn : float, optional
        Read noise, DN RMS, for the uncertainty (0.5 when only the gain is given).
    pixel_noise : PixelNoise, optional
        The pixel-noise model (a take's); measured from the image when neither
        it nor the sensor's gain and read noise are given.
    """
    if blobs.n == 0:
        return Centres.empty()
    if _kernel() is not None:
        return _grey_com_compiled(blobs, gain_e_per_dn, read_noise_dn, pixel_noise)
    w = blobs.value
    sw = blobs.sums(w)
    x = blobs.sums(w * blobs.px) / sw
    y = blobs.sums(w * blobs.py) / sw
    lab = blobs.blob_of
    bg = _blob_background(blobs)
    sig = np.maximum(w - bg[lab], 0.0)
    noise = _noise_model(blobs, gain_e_per_dn, read_noise_dn, pixel_noise)
    v = noise.variance(sig)
    var_x = blobs.sums((blobs.px - x[lab]) ** 2 * v) / sw**2
    var_y = blobs.sums((blobs.py - y[lab]) ** 2 * v) / sw**2
    win = window_terms(blobs, noise)
    with np.errstate(invalid="ignore"):
        bias = nan_to_zero(0.5 * ((win.x - x) ** 2 + (win.y - y) ** 2))
    return Centres.simple(x, y, np.sqrt(0.5 * (var_x + var_y) + bias + win.excess))


def _kernel():
    """The compiled kernel ``detect._scan`` when in use (looked up each call: tests switch it off)."""
    import detect.regions as regions

    return regions._scan


def _grey_com_compiled(blobs: Blobs, gain_e_per_dn: float | None, read_noise_dn: float | None,
                       pixel_noise: PixelNoise | None) -> Centres:
    """:func:`grey_com` from :func:`detect.window_stats.frame_pass`'s one kernel call.

    The same centres, bit for bit; ``sigma`` the same terms, the propagated variance summed as
    ``(v0 sum(d2) + slope sum(d2 sig)) / sum(I)^2`` (the last digits may differ).
    """
    tiles = blobs.threshold.background is not None and blobs.threshold.levels is not None
    _, _, bs = frame_pass(blobs, blob_background=_blob_background(blobs) if tiles else None,
                           blob_sums=True)
    noise = _noise_model(blobs, gain_e_per_dn, read_noise_dn, pixel_noise)
    out = np.empty((blobs.n, 3))
    _kernel().centroid_sigma(frame_pass(blobs, grow=GROW_PX)[1], float(noise.v0),
                             float(noise.slope), GATE_SIGMA**2, float(MIN_CORE_PX), 2, out, bs)
    return Centres.simple(out[:, 0], out[:, 1], out[:, 2])


def _grey_com_sigma_numpy(st, bs: np.ndarray, noise: PixelNoise) -> np.ndarray:
    """The sigma of :func:`_grey_com_compiled` in numpy (the kernel's, bit for bit; for the tests)."""
    sw, x, y = bs[:, 0], bs[:, 1], bs[:, 2]
    v0, slope = noise.v0, noise.slope
    with np.errstate(invalid="ignore"):
        var = (bs[:, 3] * v0 + bs[:, 4] * slope) / (sw * sw)
        bias = nan_to_zero(0.5 * ((st.x - x) ** 2 + (st.y - y) ** 2))
    return np.sqrt(var + bias + st.excess(noise))


def _blob_background(blobs: Blobs) -> np.ndarray:
    """Each blob's background, DN: the threshold's tile background, else its dimmest pixel less one."""
    if blobs.threshold.background is not None and blobs.threshold.levels is not None:
        t = blobs.threshold
        nty, ntx = t.background.shape
        cx = blobs.sums(blobs.px) / blobs.area
        cy = blobs.sums(blobs.py) / blobs.area
        tx = np.minimum(np.maximum(cx.astype(np.int64) // t.tile_px, 0), ntx - 1)
        ty = np.minimum(np.maximum(cy.astype(np.int64) // t.tile_px, 0), nty - 1)
        return t.background[ty, tx].astype(np.float64)
    lo = np.full(blobs.n, np.inf)
    np.minimum.at(lo, blobs.blob_of, blobs.value)
    return lo - 1.0


@register("grey_com_bg")
def grey_com_bg(blobs: Blobs, subtract: str = "background", grow: int | None = None,
                gain_e_per_dn: float | None = None, read_noise_dn: float | None = None,
                pixel_noise: PixelNoise | None = None, **_) -> Centres:
    """Background-subtracted grey centroid over a window around each blob.

    Parameters
    ----------
    blobs : Blobs
    subtract : {"background", "threshold"}
        Subtract the local background (median of the window's ring, see
        :class:`~detect.regions.Patches`) or the threshold.
    grow : int, optional
        The blob's pixels and those within ``grow`` px (a square
        neighbourhood) take part; pixels of other blobs never do. Default: 2
        (the tails a threshold at mid-height cuts off), 1 for the ``noise``
        threshold, whose blobs reach down to the background's noise already
        (more would add noise, not signal: on the benchmark's 8-bit markers of
        3 to 25 px, 1 px is as accurate as the iterative threshold with 2 px,
        or better; 2 px is up to 36 % worse).
    gain_e_per_dn, read_noise_dn, pixel_noise
        For the uncertainty, as :func:`grey_com`.

    Notes
    -----
    ``sigma`` is the pixel noise propagated (the model of
    :mod:`detect.pixel_noise`, measured from the image unless given) and the
    light asymmetry of :mod:`detect.model_error` (the core-whole test), in
    quadrature.
    """
    if subtract not in ("background", "threshold"):
        raise DetectionInputError(f"subtract must be 'background' or 'threshold', got {subtract!r}")
    if blobs.n == 0:
        return Centres.empty()
    if grow is None:
        grow = 1 if blobs.threshold.method == "noise" else 2
    if not (int(grow) == grow and grow >= 0):
        raise DetectionInputError(f"grow must be a whole number of pixels >= 0, got {grow!r}")
    grow = int(grow)
    if (_kernel() is not None and subtract == "background" and grow != GROW_PX
            and gain_e_per_dn is None and read_noise_dn is None and pixel_noise is None):
        # the noise measured and the centroid at its own grow from one kernel call
        cols = frame_pass(blobs, grow=grow)[1]
        return Centres.simple(*_sigma_compiled(cols, pixel_noise_of(blobs), 1))
    noise = _noise_model(blobs, gain_e_per_dn, read_noise_dn, pixel_noise)
    if grow == GROW_PX and subtract == "background":  # the sums the noise was measured from
        if _kernel() is not None:
            return Centres.simple(*_sigma_compiled(frame_pass(blobs, grow=GROW_PX)[1], noise, 0))
        st = window_stats(blobs)
        bad = ~np.isfinite(st.x) | ~np.isfinite(st.y)
        sigma = np.sqrt(st.var(noise) + st.excess(noise))
        sigma[bad] = np.nan
        return Centres.simple(st.x, st.y, sigma)
    base = None if subtract == "background" else np.asarray(blobs.level, np.float64)
    cols = window_columns(blobs, grow, base)[0]
    if _kernel() is not None:
        return Centres.simple(*_sigma_compiled(cols, noise, 1))
    return Centres.simple(*_windowed_centroid(cols, noise))


def _sigma_compiled(cols: np.ndarray, noise: PixelNoise, mode: int):
    """x, y, sigma from window columns by the kernel's ``centroid_sigma`` (numpy's bits).

    ``mode`` 1: :func:`_windowed_centroid`; 0: ``WindowStats.var + WindowStats.excess`` with
    a NaN sigma where the centre is not finite (the ``grow == GROW_PX`` path).
    """
    out = np.empty((len(cols), 3))
    _kernel().centroid_sigma(cols, float(noise.v0), float(noise.slope), GATE_SIGMA**2,
                             float(MIN_CORE_PX), mode, out)
    return out[:, 0], out[:, 1], out[:, 2]


def _windowed_centroid(cols: np.ndarray, noise: PixelNoise):
    """x, y, sigma of each blob from its window sums (:func:`detect.window_stats.window_columns`).

    Only what rises above the base counts (the kernel's weights are ``max(value - base,
    0)``): a pixel below it (noise, or a window whose background is brighter than the
    blob's rim) would weigh negatively and could throw the centre out of the blob, even out
    of the image. ``sigma`` is the pixel noise propagated over the used pixels and the
    core-whole excess of :func:`detect.model_error.core_excess` (whole: the pixels of
    positive weight), in quadrature.
    """
    x, y = cols[:, 0].copy(), cols[:, 1].copy()
    v0, slope = noise.v0, noise.slope
    with np.errstate(invalid="ignore"):
        var = cols[:, 2] * v0 + cols[:, 3] * slope
        var_w = cols[:, 13] * v0 + cols[:, 14] * slope
        var_c = cols[:, 4] * v0 + cols[:, 5] * slope
        vd = np.maximum(var_c - var_w, 0.0) + cols[:, 6] * (v0 + slope * cols[:, 12])
        d2 = cols[:, 8]
        ex = np.where((cols[:, 10] >= MIN_CORE_PX) & (d2 > GATE_SIGMA**2 * vd), d2 - vd, 0.0)
    sigma = np.sqrt(var + nan_to_zero(ex))
    bad = ~np.isfinite(x) | ~np.isfinite(y)
    x[bad] = np.nan
    y[bad] = np.nan
    sigma[bad] = np.nan
    return x, y, sigma
