"""The pixel-integrated Gaussian: against a numeric integral, and what its four users computed before."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import ndtr

from datasets import render
from detect.spot_models import gaussian_spot
from mocap.spots import pixel_gaussian
from triangulate import sphere_fit

RNG = np.random.default_rng(7)


def _pdf(u, c, s):
    return np.exp(-0.5 * ((u - c) / s) ** 2) / (s * np.sqrt(2 * np.pi))


def test_weights_are_the_integral_of_the_gaussian_over_each_pixel():
    for c, s in zip(RNG.uniform(-3, 3, 12), RNG.uniform(0.05, 4.0, 12)):
        pix = np.arange(-12.0, 13.0)
        w = pixel_gaussian(pix, c, s)
        brute = [quad(_pdf, p - 0.5, p + 0.5, args=(c, s), epsabs=1e-15, epsrel=1e-13)[0] for p in pix]
        np.testing.assert_allclose(w, brute, rtol=0, atol=1e-12)
        # The pixels tile the line: together they hold the light between their outer edges.
        assert w.sum() == pytest.approx(ndtr((12.5 - c) / s) - ndtr((-12.5 - c) / s), abs=1e-12)


def test_derivatives_are_those_of_the_weights():
    pix = np.arange(-8.0, 9.0)[:, None]
    c, s = RNG.uniform(-2, 2, 6)[None], RNG.uniform(0.3, 3.0, 6)[None]
    w, dc, ds = pixel_gaussian(pix, c, s, derivatives=True)
    np.testing.assert_array_equal(w, pixel_gaussian(pix, c, s))
    h = 1e-6
    np.testing.assert_allclose(dc, (pixel_gaussian(pix, c + h, s) - pixel_gaussian(pix, c - h, s)) / (2 * h),
                               atol=1e-8)
    np.testing.assert_allclose(ds, (pixel_gaussian(pix, c, s + h) - pixel_gaussian(pix, c, s - h)) / (2 * h),
                               atol=1e-8)
    assert w.shape == (17, 6)  # broadcast: pixels x centres


# The formulas each user had before they shared pixel_gaussian, as they were written.
def _old_axis(c, c0, s):
    inv_s = (1.0 / s)[:, None]
    hi, lo = (c + 0.5 - c0[:, None]) * inv_s, (c - 0.5 - c0[:, None]) * inv_s
    p_hi, p_lo = np.exp(-0.5 * hi * hi) / np.sqrt(2 * np.pi), np.exp(-0.5 * lo * lo) / np.sqrt(2 * np.pi)
    return ndtr(hi) - ndtr(lo), -(p_hi - p_lo) * inv_s, -(hi * p_hi - lo * p_lo) * inv_s


def test_the_four_users_compute_what_they_computed_before():
    # detect.spot_models.gaussian_spot: value and Jacobian of the flux-1, background-0 spot.
    k, S = 30, 9
    xs = np.arange(S, dtype=float)[None] + RNG.integers(0, 500, (k, 1))
    ys = np.arange(S, dtype=float)[None] + RNG.integers(0, 500, (k, 1))
    x0, y0 = xs[:, 4] + RNG.uniform(-1, 1, k), ys[:, 4] + RNG.uniform(-1, 1, k)
    s = RNG.uniform(0.2, 3.0, k)
    mu, jac = gaussian_spot(np.column_stack([x0, y0, np.ones(k), np.zeros(k), s]), xs, ys)
    gx, dgx, sgx = _old_axis(xs, x0, s)
    gy, dgy, sgy = _old_axis(ys, y0, s)
    np.testing.assert_allclose(mu, gy[:, :, None] * gx[:, None, :], rtol=0, atol=1e-12)
    np.testing.assert_allclose(jac[..., 0], gy[:, :, None] * dgx[:, None, :], rtol=0, atol=1e-12)
    d_s = gy[:, :, None] * sgx[:, None, :] + sgy[:, :, None] * gx[:, None, :]
    np.testing.assert_allclose(jac[..., 4], d_s, rtol=0, atol=1e-12)
    # datasets.render: glint and clutter patches, and the PSF's pixel-from-cell weights.
    for _ in range(20):
        x0, y0, sig = RNG.uniform(0, 300), RNG.uniform(0, 200), RNG.uniform(0.3, 12)
        half = int(np.ceil(3 * sig)) + 1
        px, py, v = render._gaussian_patch(x0, y0, sig, 1.0, half)
        cx = np.arange(round(x0) - half, round(x0) + half + 1)
        cy = np.arange(round(y0) - half, round(y0) + half + 1)
        old = 2 * np.pi * sig**2 * np.outer(ndtr((cy + 0.5 - y0) / sig) - ndtr((cy - 0.5 - y0) / sig),
                                            ndtr((cx + 0.5 - x0) / sig) - ndtr((cx - 0.5 - x0) / sig))
        np.testing.assert_allclose(v, old.ravel(), rtol=0, atol=1e-12 * 2 * np.pi * sig**2)
        offset, n_pix, nc = int(RNG.integers(-10, 3)), int(RNG.integers(1, 30)), int(RNG.integers(1, 20))
        n, sig = int(RNG.integers(1, 9)), float(RNG.uniform(0.05, 3))
        pix = (offset + np.arange(n_pix, dtype=np.float64))[:, None]
        cell = -0.5 + (np.arange(nc * n) + 0.5)[None, :] / n
        old = ndtr((pix + 0.5 - cell) / sig) - ndtr((pix - 0.5 - cell) / sig)
        new = render._psf_weights_rel(offset, n_pix, nc, n, sig)
        np.testing.assert_allclose(new, old, rtol=0, atol=1e-12)
        # triangulate.sphere_fit: the blur matrix of a window.
        n_pix, margin, ss = int(RNG.integers(3, 30)), int(RNG.integers(0, 5)), int(RNG.integers(1, 9))
        pix = np.arange(n_pix, dtype=np.float64)[:, None]
        cell = -margin - 0.5 + (np.arange((n_pix + 2 * margin) * ss) + 0.5)[None, :] / ss
        old = (ndtr((pix + 0.5 - cell) / sig) - ndtr((pix - 0.5 - cell) / sig)) / ss
        np.testing.assert_allclose(sphere_fit._blur_matrix(n_pix, margin, ss, sig), old, rtol=0, atol=1e-12)

