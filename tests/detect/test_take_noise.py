"""The relative illumination's gradient from the markers' peaks (detect.take_noise)."""

from __future__ import annotations

import cv2
import numpy as np

from detect import detect_blobs, detect_markers
from detect.centres import Centres
from detect.take_noise import (
    MIN_BLOBS,
    fit_illumination,
    illumination_gradient,
    illumination_variance,
    with_image_terms,
)


def _grid_of_discs(falloff: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A second source: 24 equal flat discs (OpenCV, 8x sub-pixel), blurred, times ``1 - falloff r^2``.

    ``r`` px from the image centre: a lens's relative illumination to first order.
    """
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
    r2 = (np.arange(w)[None, :] - 0.5 * (w - 1)) ** 2 + (np.arange(h)[:, None] - 0.5 * (h - 1)) ** 2
    img = img * (1.0 - falloff * r2) + 10.0 + rng.normal(0, 1.0, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), np.array(centres)


def test_the_gradient_of_a_known_falloff_is_found():
    a = 8e-6  # 0.6 of the centre's light at the corners of 400 x 240 px
    img, truth = _grid_of_discs(a)
    b = detect_blobs(img)
    g = illumination_gradient(b)
    assert len(g) == 24
    order = [int(np.argmin(np.hypot(*(np.column_stack([b.bbox[:, 0] + b.bbox[:, 2], b.bbox[:, 1]
                                                        + b.bbox[:, 3]]) / 2 - t).T))) for t in truth]
    dx, dy = truth[:, 0] - 199.5, truth[:, 1] - 119.5
    want = -2 * a * np.column_stack([dx, dy]) / (1 - a * (dx**2 + dy**2))[:, None]
    got = g[order]
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.3 * np.sqrt(np.mean(want**2))


def test_the_centres_move_by_the_gradient_times_the_second_moment():
    img, truth = _grid_of_discs(1.2e-5, seed=1)
    b = detect_blobs(img)
    d = detect_markers(img, "grey_com_bg")
    g = illumination_gradient(b)
    cov = np.asarray(b.cov)
    m2 = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1]) + 1 / 12
    j = [int(np.argmin(np.hypot(d.x - t[0], d.y - t[1]))) for t in truth]
    err = np.concatenate([d.x.to_numpy()[j] - truth[:, 0], d.y.to_numpy()[j] - truth[:, 1]])
    pred = np.concatenate([(g[:, 0] * m2)[j], (g[:, 1] * m2)[j]])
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
    img, _ = _grid_of_discs(1.2e-5, seed=3)
    few = img.copy()
    few[:, 120:] = 10
    assert detect_blobs(few).n < MIN_BLOBS
    assert not illumination_gradient(detect_blobs(few)).any()
    b = detect_blobs(img)
    v = illumination_variance(b)
    assert (v > 0).all()
    c = with_image_terms(Centres.simple(np.zeros(b.n), np.zeros(b.n), np.full(b.n, 0.01)), b)
    assert np.allclose(c.sigma, np.sqrt(1e-4 + v))


def test_a_camera_fit_pooled_over_frames_finds_the_falloff_and_serves_a_frame_with_few_blobs():
    # several frames of one camera (the same lens falloff, markers jittered): the pooled fit
    # gives the gradient of the known ramp, and a frame with too few blobs for its own fit
    # gets its share from the camera's
    a = 8e-6
    frames = [_grid_of_discs(a, seed=s) for s in (4, 5, 6)]
    fit = fit_illumination([detect_blobs(img) for img, _ in frames])
    assert fit is not None and fit.significant and fit.n_blobs >= 60
    x, y = np.array([50.0, 350.0, 200.0]), np.array([40.0, 200.0, 120.0])
    dx, dy = x - 199.5, y - 119.5
    want = -2 * a * np.column_stack([dx, dy]) / (1 - a * (dx**2 + dy**2))[:, None]
    got = fit.gradient(x, y)
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.3 * np.sqrt(np.mean(want**2))
    few = frames[0][0].copy()
    few[:, 120:] = 10
    b = detect_blobs(few)
    assert b.n < MIN_BLOBS and not illumination_gradient(b).any()
    c = Centres.simple(np.zeros(b.n), np.zeros(b.n), np.full(b.n, 0.01))
    wide = with_image_terms(c, b, fit)
    assert (wide.sigma > c.sigma).all()
    # one image through fit_illumination is the image's own fit
    one = detect_blobs(frames[1][0])
    assert np.array_equal(illumination_gradient(one),
                          illumination_gradient(one, fit_illumination([one])))


def test_a_flat_camera_fit_adds_nothing():
    fit = fit_illumination([detect_blobs(_grid_of_discs(0.0, seed=s)[0]) for s in (7, 8)])
    assert fit is not None and not fit.significant
    assert not fit.gradient(np.array([10.0]), np.array([10.0])).any()
