"""The ``noise`` threshold: frames with no marker, reflections, quantised and skewed noise."""

import logging
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import detect.noise_threshold as nt
from datasets.sensor import Sensor
from detect import DetectionInputError, compute_threshold, detect_blobs, detect_markers
from detect.noise_threshold import noise_k, noise_threshold, tile_statistics

SHAPE = (1024, 1280)


def _disc(img, cx, cy, radius, peak, blur=0.7):
    """Add a blurred disc of ``peak`` DN above the image (float) at (cx, cy), radius px."""
    import cv2

    h, w = img.shape
    r = int(radius + 4 * blur + 3)
    x0, y0 = int(cx) - r, int(cy) - r
    sub = 4
    yy, xx = np.mgrid[0:2 * r + 1, 0:2 * r + 1]
    off = (np.arange(sub) + 0.5) / sub - 0.5
    cover = np.zeros((2 * r + 1, 2 * r + 1))
    for dy in off:
        for dx in off:
            cover += (xx + x0 + dx - cx) ** 2 + (yy + y0 + dy - cy) ** 2 <= radius * radius
    cover = cv2.GaussianBlur(cover / sub**2, (0, 0), blur)
    ys, xs = slice(max(y0, 0), min(y0 + 2 * r + 1, h)), slice(max(x0, 0), min(x0 + 2 * r + 1, w))
    img[ys, xs] += peak * cover[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0]
    return img


def _markers(rng, n, shape=SHAPE, margin=30):
    """``n`` marker centres (x, y) at least 12 px apart."""
    pts = []
    while len(pts) < n:
        p = rng.uniform([margin, margin], [shape[1] - margin, shape[0] - margin])
        if all(np.hypot(*(p - q)) > 12 for q in pts):
            pts.append(p)
    return np.array(pts)


def _independent_frame(rng, centres, radius=2.5, peak=60.0, bg=8.0, gain=1.0, read=1.5,
                       reflection=None):
    """An 8-bit frame from plain numpy: blurred discs on ``bg`` DN, Poisson shot noise at
    ``gain`` DN per electron and Gaussian read noise (``read`` DN); a saturated reflection
    ``(x, y, radius)`` optional."""
    img = np.zeros(SHAPE)
    for cx, cy in centres:
        _disc(img, cx, cy, radius, peak)
    if reflection is not None:
        _disc(img, *reflection, 2000.0)
    e = rng.poisson((img + bg) / gain) * gain + rng.normal(0, read, SHAPE)
    return np.clip(np.rint(e), 0, 255).astype(np.uint8)


def _found(det, centres, tol=1.5):
    if len(det) == 0:
        return np.zeros(len(centres), bool)
    d = np.hypot(det.x.to_numpy()[None] - centres[:, 0, None], det.y.to_numpy()[None] - centres[:, 1, None])
    return d.min(axis=1) < tol


def test_k_follows_the_false_alarms_wanted():
    from statistics import NormalDist

    n = 1280 * 1024
    k = noise_k(0.5, n)
    assert n * (1 - NormalDist().cdf(k)) == pytest.approx(0.5, rel=1e-6)
    assert noise_k(0.05, n) > k > noise_k(0.5, 640 * 480)
    with pytest.raises(DetectionInputError, match="false_alarms"):
        noise_k(0.0, n)


@pytest.mark.parametrize("bits", [8, 10, 12, 16])
def test_a_frame_with_no_marker_gives_at_most_a_few_blobs_quickly(bits):
    img = Sensor(bit_depth=bits).background(SHAPE, np.random.default_rng(bits))
    t = compute_threshold(img, "noise")
    assert t.method == "noise" and t.levels.shape == (16, 20)
    assert detect_blobs(img, t, max_blobs=None).n <= 3
    assert len(detect_markers(img, threshold="noise")) <= 3
    # The study's iterative threshold settles in this noise: tens of thousands of "blobs".
    assert detect_blobs(img, "iterative", max_blobs=None).n > 5000
    detect_markers(img, threshold="noise")
    t0 = time.process_time()
    for _ in range(5):
        detect_markers(img, threshold="noise")
    assert (time.process_time() - t0) / 5 < 0.010  # 5 ms measured alone; slack for a busy machine


@pytest.mark.parametrize("case", ["gauss", "poisson", "poisson_read", "gauss12", "poisson16"])
def test_independent_noise_gives_at_most_a_few_blobs(case):
    """Noise drawn by numpy alone, not by the suite's sensor model."""
    rng = np.random.default_rng(7)
    img = {
        "gauss": lambda: np.rint(rng.normal(8, 2, SHAPE)).clip(0, 255).astype(np.uint8),
        "poisson": lambda: rng.poisson(8, SHAPE).clip(0, 255).astype(np.uint8),
        "poisson_read": lambda: np.rint(rng.poisson(8, SHAPE) + rng.normal(0, 1.5, SHAPE))
        .clip(0, 255).astype(np.uint8),
        "gauss12": lambda: np.rint(rng.normal(200, 20, SHAPE)).clip(0, 4095).astype(np.uint16),
        "poisson16": lambda: rng.poisson(1000, SHAPE).astype(np.uint16),
    }[case]()
    assert detect_blobs(img, "noise", max_blobs=None).n <= 5
    assert detect_blobs(img, "otsu", max_blobs=None).n > 100  # a global threshold: hundreds or more


def test_the_level_clears_gaussian_noise_by_k_sigma():
    rng = np.random.default_rng(3)
    img = np.rint(rng.normal(40, 3, (512, 512))).astype(np.uint8)
    t = compute_threshold(img, "noise")
    k = noise_k(0.5, img.size)
    assert np.median(t.background) == pytest.approx(40, abs=0.15)
    assert np.median(t.noise) == pytest.approx(np.sqrt(9 + 1 / 12), rel=0.08)
    assert np.all(np.abs(t.levels - (40 + k * 3)) <= 1.6)


def test_a_quantised_background_whose_noise_is_a_fraction_of_a_dn():
    """76 % of the pixels read 4, the rest 3 or 5: the MAD is 0, the level must not be 4."""
    img = Sensor(bit_depth=8).background((256, 320), np.random.default_rng(0))
    assert np.median(np.abs(img - np.median(img))) == 0
    t = compute_threshold(img, "noise")
    assert (t.levels >= 8).all()                      # the minimum contrast of 4 DN
    assert detect_blobs(img, t).n == 0


def test_a_saturated_reflection_hides_no_marker_next_to_it():
    rng = np.random.default_rng(11)
    centres = _markers(rng, 52)
    lost = {}
    for radius in (5, 10, 20):
        spot = (640.0, 512.0, float(radius))
        keep = np.hypot(centres[:, 0] - spot[0], centres[:, 1] - spot[1]) > radius + 8
        img = _independent_frame(rng, centres, peak=60.0, reflection=spot)
        for method in ("iterative", "noise"):
            found = _found(detect_markers(img, threshold=method), centres)
            lost[radius, method] = int((~found & keep).sum())
    assert all(lost[r, "noise"] == 0 for r in (5, 10, 20)), lost
    assert lost[20, "iterative"] > 20, lost  # the global threshold jumps over the dim markers


def test_markers_around_a_large_reflection_in_the_same_tile():
    img = np.full((256, 256), 10.0)
    _disc(img, 100, 100, 20, 3000)                 # saturated, 20 px radius
    for cx, cy in [(130, 100), (100, 131), (75, 75), (128, 128)]:
        _disc(img, cx, cy, 2.5, 40)
    rng = np.random.default_rng(0)
    img = np.clip(np.rint(img + rng.normal(0, 1.0, img.shape)), 0, 255).astype(np.uint8)
    d = detect_markers(img, threshold="noise")
    assert _found(d, np.array([(130, 100), (100, 131), (75, 75), (128, 128)], float)).all()


def test_an_uneven_background_gets_its_own_level_per_tile():
    yy, xx = np.mgrid[:512, :640]
    bg = 10 + 50 * (xx / 640.0)                      # 10 DN on the left, 60 on the right
    rng = np.random.default_rng(5)
    centres = np.array([[40.0, 256.0], [600.0, 256.0], [320.0, 100.0]])
    img = bg.copy()
    for cx, cy in centres:
        _disc(img, cx, cy, 3.0, 35.0)
    img = np.clip(np.rint(img + rng.normal(0, 1.0, img.shape)), 0, 255).astype(np.uint8)
    t = compute_threshold(img, "noise")
    assert t.levels[:, 0].max() < t.levels[:, -1].min()
    d = detect_markers(img, threshold="noise")
    assert len(d) == 3 and _found(d, centres).all()
    # The level that applied to each blob is its tile's.
    assert d.threshold.nunique() == 3


def test_a_flooded_frame_and_a_tiny_image():
    assert len(detect_markers(np.full((480, 640), 255, np.uint8), threshold="noise")) == 0
    assert len(detect_markers(np.full((480, 640), 4095, np.uint16), threshold="noise")) == 0
    one = detect_markers(np.array([[1]], np.uint8), threshold="noise")
    assert len(one) == 0
    img = np.zeros((20, 20), np.uint8)
    img[5:8, 5:8] = 200
    d = detect_markers(img, threshold="noise")
    assert d[["x", "y", "area"]].to_numpy().tolist() == [[6.0, 6.0, 9.0]]


def test_options_and_their_errors():
    img = Sensor(bit_depth=12).background((128, 128), np.random.default_rng(0))
    a = compute_threshold(img, "noise", tile_px=32, false_alarms=0.01, min_contrast_dn=100)
    assert a.levels.shape == (4, 4) and a.tile_px == 32
    assert (a.levels >= np.floor(a.background + 100 - 0.5)).all()
    assert compute_threshold(img, "noise", bit_depth=16).value > compute_threshold(img, "noise").value
    with pytest.raises(DetectionInputError, match="noise"):
        compute_threshold(img, "noise", tiles=3)
    with pytest.raises(DetectionInputError, match="takes no options"):
        compute_threshold(img, "iterative", tile_px=3)
    with pytest.raises(DetectionInputError, match="tile_px"):
        compute_threshold(img, "noise", tile_px=1)
    with pytest.raises(DetectionInputError, match="min_contrast_dn"):
        compute_threshold(img, "noise", min_contrast_dn=-1)
    with pytest.raises(DetectionInputError, match="bit_depth"):
        compute_threshold(np.zeros((8, 8), np.uint8), "noise", bit_depth=12)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), h=st.integers(1, 150), w=st.integers(1, 150),
       tile=st.integers(2, 70), wide=st.booleans(), spread=st.floats(0.0, 300.0))
def test_compiled_tile_statistics_equal_the_numpy_loop(seed, h, w, tile, wide, spread):
    rng = np.random.default_rng(seed)
    top = 65535 if wide else 255
    img = np.clip(np.rint(rng.normal(top * 0.1, spread, (h, w))), 0, top)
    img[rng.random((h, w)) < 0.05] = top                    # saturated specks
    img = img.astype(np.uint16 if wide else np.uint8)
    a = tile_statistics(img, tile)
    saved = nt._scan
    nt._scan = None
    try:
        b = tile_statistics(img, tile)
    finally:
        nt._scan = saved
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)


def test_the_threshold_is_the_same_without_the_compiled_kernels(monkeypatch):
    import detect.regions as regions

    rng = np.random.default_rng(2)
    img = _independent_frame(rng, _markers(rng, 20))[:300, :400].copy()
    t = noise_threshold(img)
    fast = detect_blobs(img, t)
    monkeypatch.setattr(nt, "_scan", None)
    monkeypatch.setattr(regions, "_scan", None)
    t2 = noise_threshold(img)
    np.testing.assert_array_equal(t.levels, t2.levels)
    for labeller in ("sparse", "opencv", "scipy"):
        slow = detect_blobs(img, t2, labeller=labeller)
        for name in ("starts", "px", "py", "area", "bbox", "peak"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)


def test_the_level_map_labels_exactly_the_pixels_above_their_tiles_level():
    rng = np.random.default_rng(4)
    for dtype, top in ((np.uint8, 255), (np.uint16, 4095)):
        img = rng.integers(0, top, (97, 203)).astype(dtype)
        levels = rng.integers(0, top, (3, 6)).astype(np.int64)
        from detect.threshold import Threshold

        t = Threshold(float(np.median(levels)), "noise", levels=levels, tile_px=32)
        b = detect_blobs(img, t, max_blobs=None, min_area=1)  # 1-px blobs: min_area=1
        above = img > t.pixel_levels(img.shape)
        got = np.zeros_like(above)
        got[b.py, b.px] = True
        np.testing.assert_array_equal(got, above)


def test_a_noisy_take_warns_and_stops_at_max_blobs(caplog):
    img = Sensor(bit_depth=10).background((512, 640), np.random.default_rng(0))
    with caplog.at_level(logging.WARNING, logger="detect.regions"):
        d = detect_markers(img, threshold="iterative", frame=7, camera="cam3", min_area=1)
    assert len(d) == 0
    assert "frame 7, camera 'cam3'" in caplog.text and "max_blobs=5000" in caplog.text
