"""Deblending: markers whose tails touch at the noise threshold are split at half their peak."""

import numpy as np

from datasets.sensor import Sensor
from detect import compute_threshold, detect_blobs, detect_markers
from detect.deblend import split_candidates
from detect.regions import deblend_blobs as deblend
from detect.regions import find_blobs


def _discs(shape, discs, bg=4.0, noise=0.5, seed=0, blur=0.6):
    """Lambertian spheres' images (brightness ``sqrt(1 - (d / r)^2)``, as the renderer's),
    pixel-integrated and blurred, on a noisy background."""
    import cv2

    img = np.full(shape, 0.0)
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    for cx, cy, r, peak in discs:
        sub = np.zeros(shape)
        for dy in (-0.375, -0.125, 0.125, 0.375):
            for dx in (-0.375, -0.125, 0.125, 0.375):
                q = ((xx + dx - cx) ** 2 + (yy + dy - cy) ** 2) / (r * r)
                sub += np.sqrt(np.clip(1 - q, 0, None))
        img += peak * sub / 16
    img = cv2.GaussianBlur(img, (0, 0), blur) + bg
    rng = np.random.default_rng(seed)
    return np.clip(np.rint(img + rng.normal(0, noise, shape)), 0, 255).astype(np.uint8)


def test_two_markers_whose_tails_touch_are_two_blobs():
    """Two 3 px markers 0.1 px apart (as in the default studio's render of seed 201, where the
    iterative threshold at 58 DN cut them): one blob at the noise threshold's 8 DN, two at
    half their peak."""
    img = _discs((64, 64), [(30.2, 27.7, 2.9, 120.0), (27.1, 32.8, 3.0, 130.0)])
    t = compute_threshold(img, "noise")
    joined = find_blobs(img, t, deblend=False)
    assert joined.n == 1 and len(split_candidates(joined)) == 1
    split = find_blobs(img, t)
    assert split.n == 2
    # The same pixels, all of them, grouped by marker.
    assert sorted(zip(split.px, split.py)) == sorted(zip(joined.px, joined.py))
    assert split.area.sum() == joined.area.sum()
    d = detect_markers(img, "grey_com_bg", threshold="noise")
    truth = np.array([[30.2, 27.7], [27.1, 32.8]])
    err = np.hypot(d.x.to_numpy()[:, None] - truth[None, :, 0], d.y.to_numpy()[:, None] - truth[None, :, 1])
    assert (err.min(axis=0) < 0.5).all()


def test_one_marker_stays_one_blob_half_hidden_or_elongated():
    half = _discs((64, 64), [(32.0, 32.0, 6.0, 150.0)])
    half[:, 32:] = np.minimum(half[:, 32:], 5)           # the right half hidden
    streak = _discs((64, 64), [(20 + 2 * k, 32.0, 2.5, 40.0) for k in range(12)])  # motion blur
    for img in (half, streak):
        t = compute_threshold(img, "noise")
        b = find_blobs(img, t, deblend=False)
        assert b.n == 1 and len(split_candidates(b)) == 1
        assert find_blobs(img, t).n == 1


def test_deblending_keeps_the_blob_order_and_leaves_round_blobs_alone():
    img = _discs((80, 120), [(10.0, 10.0, 3.0, 100.0), (60.2, 40.7, 2.9, 120.0), (57.1, 45.8, 3.0, 130.0),
                             (100.0, 70.0, 3.0, 100.0)])
    t = compute_threshold(img, "noise")
    b = find_blobs(img, t)
    assert b.n == 4
    first = b.py[b.starts[:-1]] * img.shape[1] + b.px[b.starts[:-1]]
    assert (np.diff(first) > 0).all()                    # raster order of first pixels
    round_only = find_blobs(img[:, :40].copy(), compute_threshold(img[:, :40].copy(), "noise"))
    assert deblend(round_only) is round_only


def test_a_noise_frame_has_nothing_to_split():
    img = Sensor(bit_depth=12).background((256, 320), np.random.default_rng(0))
    b = detect_blobs(img, "noise")
    assert deblend(b) is b
