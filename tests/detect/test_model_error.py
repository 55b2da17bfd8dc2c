"""The core-whole test of detect.model_error: silent on symmetric spots, counts a flare tail."""

import numpy as np

from detect import detect_blobs, detect_markers
from detect.model_error import core_excess, window_terms
from detect.pixel_noise import PixelNoise


def _spot(tail: float, seed: int = 0):
    """A Gaussian spot of sigma 2 px at (30.3, 29.6) with ``tail`` DN of flare streaking to +x."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:60, 0:60].astype(float)
    img = 5 + 200 * np.exp(-((xx - 30.3) ** 2 + (yy - 29.6) ** 2) / 8.0)
    img += tail * np.exp(-np.abs(yy - 29.6) ** 2 / 2) * (xx > 31) * np.exp(-(xx - 31) / 6.0)
    return np.clip(np.round(img + rng.normal(0, 0.8, img.shape)), 0, 255).astype(np.uint8)


def test_a_symmetric_spot_adds_nothing_and_a_flare_tail_is_counted():
    noise = PixelNoise(0.7, 0.02)
    flat = window_terms(detect_blobs(_spot(0.0)), noise)
    # at most the window's own truncation of the Gaussian's tails (a real bias of 0.01 px)
    assert flat.excess[0] < 0.02**2
    img = _spot(12.0)
    terms = window_terms(detect_blobs(img), noise)
    shift = terms.x[0] - 30.3  # the tail pulls the whole centroid to +x
    assert shift > 0.1
    assert np.sqrt(terms.excess[0]) > 0.5 * shift / np.sqrt(2)
    assert terms.excess[0] > 10 * flat.excess[0]
    d = detect_markers(img, "grey_com_bg", pixel_noise=noise)
    assert d.sigma_px[0] > 0.3 * abs(d.x[0] - 30.3)


def test_core_excess_on_empty_and_weightless_windows():
    z = np.zeros((2, 5, 5))
    xx = np.broadcast_to(np.arange(5.0), (2, 5, 5))
    assert core_excess(z, xx, xx, z + 1).tolist() == [0.0, 0.0]
    assert core_excess(np.zeros((0, 5, 5)), xx[:0], xx[:0], z[:0]).shape == (0,)
