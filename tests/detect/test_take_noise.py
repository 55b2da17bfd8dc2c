"""The relative illumination's gradient from the markers' peaks (detect.take_noise)."""

from __future__ import annotations

import cv2
import numpy as np

from detect import detect_blobs, detect_markers
from detect.centres import Centres
from detect.take_noise import MIN_BLOBS, illumination_gradient, illumination_variance, with_image_terms


def _grid_of_discs(gain_ramp: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A second source: 24 equal flat discs (OpenCV, 16x sub-pixel), blurred, times ``1 + gain_ramp x``."""
    rng = np.random.default_rng(seed)
    h, w = 240, 400
    big = np.zeros((h * 8, w * 8), np.uint8)
    centres = []
    for yy in np.linspace(30, h - 30, 4):
        for xx in np.linspace(30, w - 30, 6):
            c = np.round((np.array([xx, yy]) + rng.uniform(-0.5, 0.5, 2)) * 8 + 3.5)
            centres.append((c - 3.5) / 8)  # the drawn centre, px of the image
            cv2.circle(big, (int(c[0]), int(c[1])), 8 * 5, 255, -1)
    img = cv2.resize(big.astype(np.float64), (w, h), interpolation=cv2.INTER_AREA) / 255.0 * 150.0
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    x = np.arange(w)[None, :] - 0.5 * (w - 1)
    img = img * (1.0 + gain_ramp * x) + 10.0 + rng.normal(0, 1.0, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), np.array(centres)


def test_the_gradient_of_a_known_ramp_is_found():
    img, _ = _grid_of_discs(1e-3)
    g = illumination_gradient(detect_blobs(img))
    assert len(g) == 24
    assert np.allclose(g[:, 0], 1e-3 / (1 + 1e-3 * np.linspace(-170, 170, 6).repeat(1)).mean(), rtol=0.35)
    assert np.abs(g[:, 1]).max() < 3e-4


def test_the_centres_move_by_the_gradient_times_the_second_moment():
    img, truth = _grid_of_discs(2e-3, seed=1)
    b = detect_blobs(img)
    d = detect_markers(img, "grey_com_bg")
    g = illumination_gradient(b)
    cov = np.asarray(b.cov)
    m2 = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1]) + 1 / 12
    j = [int(np.argmin(np.hypot(d.x - t[0], d.y - t[1]))) for t in truth]
    err = d.x.to_numpy()[j] - truth[:, 0]
    pred = (g[:, 0] * m2)[j]
    slope = float(pred @ err / (pred @ pred))
    assert 0.6 < slope < 1.4
    assert np.sqrt(np.mean((err - pred) ** 2)) < 0.5 * np.sqrt(np.mean(err**2))


def test_equal_markers_without_a_ramp_give_no_term():
    img, _ = _grid_of_discs(0.0, seed=2)
    b = detect_blobs(img)
    assert not illumination_gradient(b).any()
    c = Centres.simple(np.zeros(b.n), np.zeros(b.n), np.full(b.n, 0.01))
    assert with_image_terms(c, b) is c


def test_too_few_blobs_give_no_term_and_the_term_widens_sigma():
    img, _ = _grid_of_discs(2e-3, seed=3)
    few = img.copy()
    few[:, 120:] = 10
    assert detect_blobs(few).n < MIN_BLOBS
    assert not illumination_gradient(detect_blobs(few)).any()
    b = detect_blobs(img)
    v = illumination_variance(b)
    assert (v > 0).all()
    c = with_image_terms(Centres.simple(np.zeros(b.n), np.zeros(b.n), np.full(b.n, 0.01)), b)
    assert np.allclose(c.sigma, np.sqrt(1e-4 + v))
