"""The compiled kernel (detect._scan) gives exactly what the numpy / OpenCV paths give."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import detect.noise_threshold as noise_threshold
import detect.regions as regions
import detect.threshold as threshold
from detect import compute_threshold, detect_markers
from detect.threshold import Threshold, _HistogramTail, _ImageTail, _iterative_threshold, histogram

_scan = pytest.importorskip("detect._scan", reason="compiled kernel not built")


@pytest.fixture
def numpy_only(monkeypatch):
    """Run with the kernel switched off, as on an install where it did not compile."""
    monkeypatch.setattr(regions, "_scan", None)
    monkeypatch.setattr(threshold, "_scan", None)
    monkeypatch.setattr(noise_threshold, "_scan", None)


def _image(rng, shape, density, dtype=np.uint8):
    top = 255 if dtype == np.uint8 else 4000
    img = (rng.random(shape) < density) * rng.integers(1, top, shape)
    return img.astype(dtype)


def _blobs_both_ways(img, thr, conn, min_area=1, max_area=None):
    a = regions.find_blobs(img, thr, conn, min_area, max_area)
    saved = regions._scan
    regions._scan = None
    try:
        b = regions.find_blobs(img, thr, conn, min_area, max_area)
    finally:
        regions._scan = saved
    return a, b


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), h=st.integers(1, 45), w=st.integers(1, 45),
       density=st.floats(0.02, 0.8), conn=st.sampled_from([4, 6, 8]), wide=st.booleans())
def test_compiled_blobs_equal_the_numpy_graph(seed, h, w, density, conn, wide):
    rng = np.random.default_rng(seed)
    img = _image(rng, (h, w), density, np.uint16 if wide else np.uint8)
    thr = Threshold(float(rng.integers(0, 200)), "fixed")
    for limits in ((1, None), (2, 12)):
        a, b = _blobs_both_ways(img, thr, conn, *limits)
        for name in ("starts", "px", "py", "value", "area", "bbox", "peak", "border", "merged"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        np.testing.assert_allclose(a.cov, b.cov, atol=1e-9)


def test_compiled_labels_equal_the_reference_labellers_on_a_wide_image():
    rng = np.random.default_rng(5)
    img = _image(rng, (64, 1283), 0.3)              # rows not a multiple of the 16-pixel step
    for conn in (4, 8):
        a = regions.label_bright_pixels(img, 10, conn, "sparse")
        b = regions.label_bright_pixels(img, 10, conn, "opencv")
        for u, v in zip(a, b):
            np.testing.assert_array_equal(u, v)


def test_non_contiguous_images_are_copied_not_misread():
    rng = np.random.default_rng(2)
    big = _image(rng, (60, 80), 0.2)
    view = big[::2, 1::3]
    assert not view.flags.c_contiguous
    a = detect_markers(view, "grey_com", 5.0)
    b = detect_markers(np.ascontiguousarray(view), "grey_com", 5.0)
    assert a.equals(b)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), noise=st.floats(0.2, 8.0), n_spots=st.integers(0, 6),
       mean=st.floats(2, 120))
def test_compiled_iterative_threshold_equals_the_histograms(seed, noise, n_spots, mean):
    rng = np.random.default_rng(seed)
    img = rng.normal(mean, noise, (100, 170))
    for _ in range(n_spots):
        y, x = rng.integers(5, 95), rng.integers(5, 165)
        img[y - 2:y + 3, x - 2:x + 3] += rng.uniform(30, 250)
    img = np.clip(img, 0, 255).astype(np.uint8)
    a = _iterative_threshold(_ImageTail(img))
    b = _iterative_threshold(_HistogramTail(histogram(img)))
    assert (a.value, a.iterations, a.restarted) == (b.value, b.iterations, b.restarted)


def test_kernel_passes_against_numpy():
    rng = np.random.default_rng(9)
    img = rng.integers(0, 256, (37, 101)).astype(np.uint8)
    h, w = img.shape
    for level in (-1, 0, 3, 100, 200, 254, 255):
        n, s = _scan.tail_sums(img, h, w, 1, level)
        sel = img[img > level] if level >= 0 else img.ravel()
        assert (n, s) == (sel.size, int(sel.astype(np.int64).sum()))
        hist = np.frombuffer(_scan.tail_histogram(img, h, w, 1, level), np.int64)
        ref = np.bincount(sel, minlength=256)
        np.testing.assert_array_equal(hist, ref)
    with pytest.raises(ValueError, match="buffer"):
        _scan.tail_sums(img, h + 1, w, 1, 0)
    with pytest.raises(ValueError, match="connectivity"):
        _scan.components(img, h, w, 1, 0, 5)


def test_detection_is_the_same_without_the_kernel(numpy_only):
    rng = np.random.default_rng(4)
    img = np.clip(rng.normal(6, 2, (200, 300)), 0, 255).astype(np.uint8)
    for x, y in ((50, 40), (120.3, 150.7), (250, 20)):
        yy, xx = np.mgrid[:200, :300]
        img = np.maximum(img, (200 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / 8)).astype(np.uint8))
    slow = {t: detect_markers(img, "ellipse", threshold=t) for t in ("iterative", "noise")}
    regions._scan = threshold._scan = noise_threshold._scan = _scan   # back on (restored on exit)
    for t in ("iterative", "noise"):
        fast = detect_markers(img, "ellipse", threshold=t)
        assert len(fast) == 3
        assert fast.equals(slow[t])
    assert compute_threshold(img, "iterative").value == slow["iterative"].threshold.iloc[0]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), density=st.floats(0.01, 0.3), pad=st.integers(0, 4),
       wide=st.booleans())
def test_compiled_patches_equal_numpy(seed, density, pad, wide):
    rng = np.random.default_rng(seed)
    img = _image(rng, (int(rng.integers(3, 40)), int(rng.integers(3, 40))), density,
                 np.uint16 if wide else np.uint8)
    blobs = regions.find_blobs(img, Threshold(0.0, "fixed"))
    if blobs.n == 0:
        return
    idx = np.sort(rng.choice(blobs.n, size=int(rng.integers(1, blobs.n + 1)), replace=False))
    a = blobs.patches(pad, idx)
    saved = regions._scan
    regions._scan = None
    try:
        b = blobs.patches(pad, idx)
    finally:
        regions._scan = saved
    for name in ("index", "x0", "y0", "mask", "others"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.values, b.values)        # NaN where outside, in both
    np.testing.assert_allclose(a.background, b.background, rtol=0, atol=0)
    from detect.rim import _weighted_moments, dilate3

    assert b.near3 is None and b.moments is None               # the numpy path computes them later
    np.testing.assert_array_equal(a.near3, dilate3(b.mask))
    com, cov = _weighted_moments(b)
    if a.moments is None:  # a window held a speck below min_area: moments again from its background
        c2, v2 = _weighted_moments(a)
        np.testing.assert_allclose(c2, com, atol=1e-9)
        np.testing.assert_allclose(v2, cov, atol=1e-8)
        return
    m = a.moments
    np.testing.assert_allclose(np.stack([b.x0 + m[:, 0], b.y0 + m[:, 1]], 1), com, atol=1e-9)
    np.testing.assert_allclose(m[:, 2:], np.stack([cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1]], 1),
                               atol=1e-8)


def test_a_memory_error_while_stacking_windows_leaves_no_buffer_exported(monkeypatch, capfd):
    """The windows are allocated by numpy and filled by the kernel: a MemoryError is numpy's,
    raised before the kernel holds any buffer (once, the error path printed
    ``SystemError: deallocated bytearray object has exported buffers``)."""
    import gc

    img = np.zeros((60, 60), np.uint8)
    img[10:14, 10:14] = 200
    img[30:33, 40:45] = 180
    calls = {"n": 0}
    real = regions._alloc

    def failing(shape, dtype, fail_at):
        calls["n"] += 1
        if calls["n"] == fail_at:
            raise MemoryError("forced")
        return real(shape, dtype)

    for fail_at in range(1, 7):
        calls["n"] = 0
        monkeypatch.setattr(regions, "_alloc", lambda s, d, f=fail_at: failing(s, d, f))
        with pytest.raises(MemoryError, match="forced"):
            detect_markers(img, "ellipse", threshold=100)
        gc.collect()
    monkeypatch.setattr(regions, "_alloc", real)
    assert len(detect_markers(img, "ellipse", threshold=100)) == 2
    err = capfd.readouterr().err
    assert "SystemError" not in err and "exported buffers" not in err


def test_the_kernels_release_every_buffer_on_their_error_paths():
    """A bytearray whose buffer is still exported cannot be resized (BufferError): after each
    refused call, resizing the ones passed must work."""
    img = np.zeros((4, 5), np.uint8)
    i64 = np.zeros(1, np.int64)
    outs = [bytearray(8), bytearray(1), bytearray(1), bytearray(8), bytearray(1), bytearray(39)]
    with pytest.raises(ValueError, match="output arrays"):   # the last one is a byte short
        _scan.patches(img, 4, 5, 1, np.array([0, 1], np.int64), i64, i64, np.zeros(4, np.int64),
                      i64, i64, i64, 1, 0.0, *outs)
    for o in outs:
        o.extend(b"x")
    bad_map = bytearray(7)
    with pytest.raises(ValueError, match="level map"):
        _scan.components(img, 4, 5, 1, 0, 8, bad_map, 2)
    bad_map.extend(b"x")
    bad_img = bytearray(19)
    with pytest.raises(ValueError, match="image buffer"):
        _scan.components(bad_img, 4, 5, 1, 0, 8, np.zeros(4, np.int64), 2)
    bad_img.extend(b"xx")
    with pytest.raises(ValueError, match="image buffer"):
        _scan.tile_stats(bad_img, 4, 5, 1, 2, 2)
    bad_img.extend(b"x")


def _spots_image(rng, shape, n_spots, wide, hot):
    """A noisy background with Gaussian spots of random sizes and some hot pixels."""
    top, bg = (4095, 200.0) if wide else (255, 8.0)
    img = rng.normal(bg, 3.0 if not wide else 12.0, shape)
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    for _ in range(n_spots):
        x, y = rng.uniform(-2, shape[1] + 2), rng.uniform(-2, shape[0] + 2)
        r, a = rng.uniform(0.6, 5.0), rng.uniform(0.05, 1.5) * top
        img += a * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * r * r))
    at = rng.integers(0, img.size, hot)
    img.ravel()[at] = top
    return np.clip(img, 0, top).astype(np.uint16 if wide else np.uint8)


def _columns_both_ways(blobs, grow, base, groups=None):
    from detect.window_stats import window_columns

    fast = window_columns(blobs, grow, base, deviations=True, groups=groups)
    saved = regions._scan
    regions._scan = None
    try:
        slow = window_columns(blobs, grow, base, deviations=True, groups=groups)
    finally:
        regions._scan = saved
    return fast, slow


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), wide=st.booleans(), n_spots=st.integers(1, 12),
       hot=st.integers(0, 20), grow=st.integers(0, 3), method=st.sampled_from(["fixed", "noise"]),
       min_area=st.integers(1, 3), by_level=st.booleans())
def test_compiled_window_sums_equal_numpy_to_the_bit(seed, wide, n_spots, hot, grow, method, min_area,
                                                     by_level):
    """The kernel's window sums (windowed centroid, noise-model coefficients, core, split, ring
    deviations) are numpy's, bit for bit: the same sums in the same order. Windows at the image's
    edges, specks below min_area beside blobs, 8 and 12 bits, every grow, both bases."""
    rng = np.random.default_rng(seed)
    img = _spots_image(rng, (int(rng.integers(8, 70)), int(rng.integers(8, 70))), n_spots, wide, hot)
    if method == "noise":
        thr = compute_threshold(img, "noise", tile_px=16)
    else:
        thr = Threshold(float(np.percentile(img, 90)), "fixed")
    blobs = regions.find_blobs(img, thr, min_area=min_area)
    if blobs.n == 0:
        return
    base = np.asarray(blobs.level, np.float64) if by_level else None
    (ca, ra), (cb, rb) = _columns_both_ways(blobs, grow, base)
    np.testing.assert_array_equal(ca, cb)
    assert ra == rb or (ra[0] == rb[0] == 0)


def test_compiled_window_sums_of_a_window_wider_than_64_px():
    """A blob of 70 px beside small ones: its window (over 64 px, byte masks) and theirs (bit rows,
    in the same group or not) match numpy's."""
    rng = np.random.default_rng(8)
    img = np.clip(rng.normal(10, 2, (140, 160)), 0, 255).astype(np.uint8)
    yy, xx = np.mgrid[:140, :160]
    img = np.maximum(img, (200 * (np.hypot(xx - 60.3, yy - 70.6) < 35)).astype(np.uint8))
    for x, y in ((130, 20), (140, 120), (10, 130), (128, 70)):
        img = np.maximum(img, (150 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / 6)).astype(np.uint8))
    img[5, 150] = img[100, 135] = 255   # specks below min_area
    blobs = regions.find_blobs(img, Threshold(40.0, "fixed"), min_area=2)
    assert blobs.n == 5 and (blobs.bbox[:, 2] - blobs.bbox[:, 0]).max() > 64
    for groups in (None, [np.arange(blobs.n)]):            # grouped by size, or one group of 76 px
        for grow in (1, 2):
            (ca, ra), (cb, rb) = _columns_both_ways(blobs, grow, None, groups)
            np.testing.assert_array_equal(ca, cb)
            assert ra == rb


def test_window_sums_refuse_inconsistent_arrays_and_release_their_buffers():
    img = np.zeros((6, 6), np.uint8)
    one = np.zeros(1, np.int64)
    out = bytearray(15 * 8 - 1)                              # a byte short
    with pytest.raises(ValueError, match="inconsistent"):
        _scan.window_sums(img, 6, 6, 1, np.array([0, 1], np.int64), one, one, np.zeros(0, np.int64),
                          np.zeros(0, np.int64), one, one, np.array([3], np.int64), 1, 0.0,
                          np.zeros(1), out, True)
    out.extend(b"x")                                         # not exported any more
    with pytest.raises(ValueError, match="outside the image"):
        _scan.window_sums(img, 6, 6, 1, np.array([0, 1], np.int64), np.array([6], np.int64), one,
                          np.zeros(0, np.int64), np.zeros(0, np.int64), one, one,
                          np.array([3], np.int64), 1, 0.0, np.zeros(1), out, True)
    out.extend(b"x")


def test_tail_stats_against_numpy():
    """Count, sum, the image's largest value, and the histogram above the level when its pixels
    are at most ``cap`` (None past it), in one pass; chunks of 8,192 pixels not a divisor."""
    rng = np.random.default_rng(12)
    img = np.clip(rng.normal(12, 4, (301, 517)), 0, 255).astype(np.uint8)
    img[40:44, 100:300] = 230
    h, w = img.shape
    for level in (0, 5, 12, 20, 60, 229, 230, 254, 255):
        sel = img[img > level]
        for cap in (0, sel.size - 1, sel.size, img.size):
            n, s, top, hist = _scan.tail_stats(img, h, w, level, cap)
            assert (n, s, top) == (sel.size, int(sel.astype(np.int64).sum()), int(img.max()))
            if sel.size <= cap:
                np.testing.assert_array_equal(np.frombuffer(hist, np.int64),
                                              np.bincount(sel, minlength=256))
            else:
                assert hist is None
    with pytest.raises(ValueError, match="level"):
        _scan.tail_stats(img, h, w, -1, 10)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), noise=st.floats(0.5, 10.0), mean=st.floats(2, 60),
       n_spots=st.integers(1, 30))
def test_iterative_threshold_kernel_and_opencv_paths_agree(seed, noise, mean, n_spots):
    """The passes the kernel saves (one per level, the histogram a step further down, the hint
    on the restart) change nothing: the OpenCV path's threshold, iterations and restart."""
    rng = np.random.default_rng(seed)
    img = rng.normal(mean, noise, (120, 200))
    for _ in range(n_spots):
        y, x = rng.integers(3, 117), rng.integers(3, 197)
        img[y - 2:y + 3, x - 2:x + 3] += rng.uniform(20, 250)
    img = np.clip(img, 0, 255).astype(np.uint8)
    a = _iterative_threshold(_ImageTail(img))
    saved = threshold._scan
    threshold._scan = None
    try:
        b = _iterative_threshold(_ImageTail(img))
    finally:
        threshold._scan = saved
    assert (a.value, a.iterations, a.restarted) == (b.value, b.iterations, b.restarted)


def test_median3x3_equals_numpy_with_nans_and_edges():
    rng = np.random.default_rng(21)
    for shape in ((2, 1, 1), (2, 1, 5), (2, 4, 1), (2, 16, 20), (3, 7, 9)):
        g = rng.normal(size=shape).round(1)             # ties too
        g[rng.random(shape) < 0.15] = np.nan
        fast = noise_threshold._median3x3(g)
        saved = noise_threshold._scan
        noise_threshold._scan = None
        try:
            slow = noise_threshold._median3x3(g)
        finally:
            noise_threshold._scan = saved
        np.testing.assert_array_equal(fast, slow)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), wide=st.booleans(), n_spots=st.integers(1, 12),
       hot=st.integers(0, 20), grow=st.integers(0, 3), method=st.sampled_from(["fixed", "noise"]),
       min_area=st.integers(1, 3), max_pixels=st.sampled_from([None, 300]))
def test_frame_sums_equal_the_window_groups_and_numpy_sums(seed, wide, n_spots, hot, grow, method,
                                                           min_area, max_pixels):
    """frame_sums makes window_groups' windows itself (sorted by size, split, cut at max_pixels)
    and gives, in one call, numpy's window columns at grow 1 (with the ring deviations) and at
    ``grow``, bit for bit, and grey_com's sums over each blob's own pixels."""
    rng = np.random.default_rng(seed)
    img = _spots_image(rng, (int(rng.integers(8, 90)), int(rng.integers(8, 90))), n_spots, wide, hot)
    thr = (compute_threshold(img, "noise", tile_px=16) if method == "noise"
           else Threshold(float(np.percentile(img, 90)), "fixed"))
    blobs = regions.find_blobs(img, thr, min_area=min_area)
    if blobs.n == 0:
        return
    saved = regions.MAX_GROUP_WINDOW_PX
    if max_pixels is not None:   # small groups: the cut into pieces of at most max_pixels
        regions.MAX_GROUP_WINDOW_PX = max_pixels
    try:
        _check_frame_sums(rng, blobs, grow)
    finally:
        regions.MAX_GROUP_WINDOW_PX = saved


def _check_frame_sums(rng, blobs, grow):
    from detect.window_stats import GROW_PX, frame_pass, window_stats

    bg = None if rng.random() < 0.5 else rng.uniform(0, 50, blobs.n)
    st_, grown, bs = frame_pass(blobs, grow=grow, blob_background=bg, blob_sums=True)
    groups = blobs.window_groups(pad=GROW_PX + 2, max_pixels=regions.MAX_GROUP_WINDOW_PX)
    assert st_.ring_n == len(groups)
    (c1, r1), _ = _columns_both_ways(blobs, GROW_PX, None, groups)
    np.testing.assert_array_equal(np.column_stack([st_.x, st_.y, st_.a, st_.b, st_.ac, st_.bc, st_.p,
                                                   st_.s_peak, st_.d2, st_.split]), c1[:, :10])
    (c2, _), (c2_numpy, _) = _columns_both_ways(
        blobs, grow, None, blobs.window_groups(pad=grow + 2, max_pixels=regions.MAX_GROUP_WINDOW_PX))
    np.testing.assert_array_equal(grown, c2)
    np.testing.assert_array_equal(grown, c2_numpy)
    ring = float((1.4826 * r1[2]) ** 2) if r1[0] >= 16 else float("nan")
    np.testing.assert_array_equal(st_.ring_var, ring)
    w, lab = blobs.value, blobs.blob_of
    sw = blobs.sums(w)
    x, y = blobs.sums(w * blobs.px) / sw, blobs.sums(w * blobs.py) / sw
    np.testing.assert_array_equal(bs[:, 0], sw)
    np.testing.assert_array_equal(bs[:, 1], x)       # the same sums in the same order
    np.testing.assert_array_equal(bs[:, 2], y)
    lo = np.full(blobs.n, np.inf)
    np.minimum.at(lo, lab, w)
    b0 = lo - 1.0 if bg is None else bg
    d2 = 0.5 * ((blobs.px - x[lab]) ** 2 + (blobs.py - y[lab]) ** 2)
    np.testing.assert_allclose(bs[:, 3], blobs.sums(d2), rtol=1e-12)
    np.testing.assert_allclose(bs[:, 4], blobs.sums(d2 * np.maximum(w - b0[lab], 0.0)), rtol=1e-12)
    assert window_stats(blobs) is st_                 # kept with the blobs: no second pass


def test_grey_com_and_grey_com_bg_from_one_kernel_call_equal_numpy():
    """grey_com's and grey_com_bg's centres by frame_sums are the numpy path's, bit for bit; their
    sigma to the last digits (the propagated variance summed in another order)."""
    rng = np.random.default_rng(12)
    img = _spots_image(rng, (120, 150), 14, False, 6)
    for thr in ("iterative", "noise", 30.0):
        for est, opts in (("grey_com", {}), ("grey_com_bg", {}), ("grey_com_bg", {"grow": 3}),
                          ("grey_com", {"gain_e_per_dn": 2.0})):
            fast = detect_markers(img, est, threshold=thr, **opts)
            saved = regions._scan, threshold._scan, noise_threshold._scan
            regions._scan = threshold._scan = noise_threshold._scan = None
            try:
                slow = detect_markers(img, est, threshold=thr, **opts)
            finally:
                regions._scan, threshold._scan, noise_threshold._scan = saved
            assert len(fast) > 3
            for c in fast.columns:
                if c == "sigma_px":
                    np.testing.assert_allclose(fast[c], slow[c], rtol=1e-12, err_msg=f"{est} {thr}")
                else:
                    assert fast[c].equals(slow[c]), (est, thr, c)


def test_frame_sums_refuse_inconsistent_arrays():
    img = np.zeros((6, 6), np.uint8)
    one = np.zeros(1, np.int64)
    none = np.zeros(0, np.int64)
    box = np.array([[0, 0, 0, 0]], np.int64)
    out = np.zeros((1, 15))
    with pytest.raises(ValueError, match="inconsistent"):
        _scan.frame_sums(img, 6, 6, 1, np.array([0, 1], np.int64), one, one, none, none, box, 0.0,
                         20000.0, 1 << 20, 1, np.zeros((1, 14)), -1, None, None, None)
    with pytest.raises(ValueError, match="inconsistent"):     # grow2 without its output
        _scan.frame_sums(img, 6, 6, 1, np.array([0, 1], np.int64), one, one, none, none, box, 0.0,
                         20000.0, 1 << 20, 1, out, 2, None, None, None)
    with pytest.raises(ValueError, match="bounding box"):
        _scan.frame_sums(img, 6, 6, 1, np.array([0, 1], np.int64), one, one, none, none,
                         np.array([[0, 0, -1, 0]], np.int64), 0.0, 20000.0, 1 << 20, 1, out, -1,
                         None, None, None)
    n_dev, med, mad, groups = _scan.frame_sums(img, 6, 6, 1, np.array([0, 1], np.int64), one, one,
                                               none, none, box, 0.0, 20000.0, 1 << 20, 1, out, -1,
                                               None, None, None)
    assert groups == 1 and n_dev > 0 and med == 0.0


class _WithoutBlobArrays:
    """The kernel as it was before ``blob_arrays``: components() and numpy after it."""

    def __getattr__(self, name):
        if name == "blob_arrays":
            raise AttributeError(name)
        return getattr(_scan, name)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), wide=st.booleans(), n_spots=st.integers(0, 12),
       hot=st.integers(0, 30), method=st.sampled_from(["fixed", "noise"]),
       min_area=st.integers(1, 4), max_area=st.sampled_from([None, 30]),
       max_blobs=st.sampled_from([None, 3, 5000]))
def test_blob_arrays_equal_the_components_path(seed, wide, n_spots, hot, method, min_area, max_area,
                                               max_blobs):
    """Blobs whose arrays the kernel makes (blob_arrays) are those numpy made from components():
    every array bit for bit, with the same dtypes, writable; the pixels below min_area; the
    max_blobs refusal."""
    rng = np.random.default_rng(seed)
    img = _spots_image(rng, (int(rng.integers(1, 90)), int(rng.integers(1, 90))), n_spots, wide, hot)
    thr = (compute_threshold(img, "noise", tile_px=16) if method == "noise"
           else Threshold(float(np.percentile(img, 90)), "fixed"))
    args = (img, thr, 8, min_area, max_area, max_blobs)
    a = regions._find_blobs_compiled(*args)
    saved = regions._scan
    regions._scan = _WithoutBlobArrays()
    try:
        b = regions._find_blobs_compiled(*args)
    finally:
        regions._scan = saved
    assert a.n == b.n and a.dropped == b.dropped
    for name in ("starts", "px", "py", "value", "area", "bbox", "peak", "border", "merged", "cov"):
        u, v = getattr(a, name), getattr(b, name)
        assert u.dtype == v.dtype and u.shape == v.shape, name
        np.testing.assert_array_equal(u, v, err_msg=name)
        assert u.flags.writeable, name
    if b.small_px is None:
        assert a.small_px is None
    else:
        np.testing.assert_array_equal(a.small_px, b.small_px)
        assert a.small_px.dtype == np.int64


def test_blob_arrays_refuse_a_bad_image_and_release_it():
    bad_img = bytearray(19)
    with pytest.raises(ValueError, match="image buffer"):
        _scan.blob_arrays(bad_img, 4, 5, 1, 0, 8, None, 0, 1, -1, -1, 3.9, 6)
    bad_img.extend(b"x")                                     # not exported any more
    kept, n, p, m, buf, _ = _scan.blob_arrays(np.eye(4, 5, dtype=np.uint8), 4, 5, 1, 0, 8, None, 0,
                                              1, -1, 0, 3.9, 6)
    assert (kept, buf) == (1, None)                          # one diagonal blob, max_blobs 0
    kept, n, p, m, buf, elongated = _scan.blob_arrays(np.eye(8, 8, dtype=np.uint8), 8, 8, 1, 0, 8,
                                                      None, 0, 1, -1, -1, 3.9, 6)
    assert (kept, n, p, m, elongated) == (1, 1, 8, 0, 1)     # a diagonal line: elongated


def test_blob_arrays_keep_looks_merged_on_touching_and_elongated_blobs():
    """Two touching discs look merged, a straight bar does not: the kernel's screen of elongated
    blobs leaves looks_merged's verdict as it was."""
    yy, xx = np.mgrid[:60, :80]
    img = np.zeros((60, 80), np.uint8)
    img[(np.hypot(xx - 15, yy - 15) < 5.6) | (np.hypot(xx - 26, yy - 15) < 5.6)] = 200   # touching
    img[40:43, 10:40] = 150                                                            # a bar
    img[30:35, 60:65] = 180                                                            # a square
    thr = Threshold(50.0, "fixed")
    a = regions._find_blobs_compiled(img, thr, 8, 2, None, None)
    saved = regions._scan
    regions._scan = _WithoutBlobArrays()
    try:
        b = regions._find_blobs_compiled(img, thr, 8, 2, None, None)
    finally:
        regions._scan = saved
    assert a.merged.tolist() == b.merged.tolist() == [True, False, False]
    only_square = img.copy()
    only_square[:45, :45] = 0
    assert not regions._find_blobs_compiled(only_square, thr, 8, 2, None, None).merged.any()


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 40), v0=st.floats(1 / 12, 50.0),
       slope=st.sampled_from([0.0, 0.01, 0.3, 2.0]), odd=st.floats(0.0, 0.3))
def test_centroid_sigma_equals_the_numpy_formulas_to_the_bit(seed, n, v0, slope, odd):
    """centroid_sigma gives _windowed_centroid's x, y, sigma (mode 1) and WindowStats' var +
    excess (mode 0), bit for bit, NaN and infinite columns included."""
    from detect.centroid import _sigma_compiled, _windowed_centroid
    from detect.pixel_noise import PixelNoise
    from detect.window_stats import MIN_CORE_PX, N_COLUMNS, WindowStats

    rng = np.random.default_rng(seed)
    cols = rng.uniform(0, 1, (n, N_COLUMNS)) * rng.choice([1e-4, 1e-2, 1.0, 30.0], (n, N_COLUMNS))
    cols[:, 10] = rng.integers(0, 40, n)
    cols[:, 8] = rng.choice([0.0, 1e-3, 0.5], n) * rng.uniform(0, 1, n)
    cols[rng.uniform(0, 1, cols.shape) < odd] = np.nan
    cols[rng.uniform(0, 1, cols.shape) < odd / 4] = np.inf
    noise = PixelNoise(v0, slope)
    for a, b in zip(_sigma_compiled(cols, noise, 1), _windowed_centroid(cols, noise)):
        np.testing.assert_array_equal(a, b)
    c = cols.T
    st_ = WindowStats(x=c[0], y=c[1], a=c[2], b=c[3], ac=c[4], bc=c[5], p=c[6], s_peak=c[7],
                      d2=c[8], split=c[9], big=c[10] >= MIN_CORE_PX, area=np.ones(n, np.int64),
                      ring_var=1.0, ring_n=1)
    with np.errstate(invalid="ignore"):
        sigma = np.sqrt(st_.var(noise) + st_.excess(noise))
    sigma[~np.isfinite(st_.x) | ~np.isfinite(st_.y)] = np.nan
    x, y, s = _sigma_compiled(cols, noise, 0)
    np.testing.assert_array_equal(x, st_.x)
    np.testing.assert_array_equal(y, st_.y)
    np.testing.assert_array_equal(s, sigma)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 40), v0=st.floats(1 / 12, 50.0),
       slope=st.sampled_from([0.0, 0.01, 0.3, 2.0]), odd=st.floats(0.0, 0.3))
def test_grey_com_sigma_in_the_kernel_equals_its_numpy_formula(seed, n, v0, slope, odd):
    """centroid_sigma's mode 2 (grey_com from frame_sums's blob sums and the window columns) is
    _grey_com_sigma_numpy's, bit for bit, NaN and infinite entries included."""
    from detect.centroid import GATE_SIGMA, MIN_CORE_PX, _grey_com_sigma_numpy
    from detect.pixel_noise import PixelNoise
    from detect.window_stats import BLOB_COLUMNS, N_COLUMNS, WindowStats

    rng = np.random.default_rng(seed)
    cols = rng.uniform(0, 1, (n, N_COLUMNS)) * rng.choice([1e-4, 1e-2, 1.0, 30.0], (n, N_COLUMNS))
    cols[:, 10] = rng.integers(0, 40, n)
    bs = rng.uniform(0.1, 50, (n, BLOB_COLUMNS))
    for a in (cols, bs):
        a[rng.uniform(0, 1, a.shape) < odd] = np.nan
        a[rng.uniform(0, 1, a.shape) < odd / 4] = np.inf
    noise = PixelNoise(v0, slope)
    out = np.empty((n, 3))
    _scan.centroid_sigma(cols, v0, slope, GATE_SIGMA**2, float(MIN_CORE_PX), 2, out, bs)
    c = cols.T
    st_ = WindowStats(x=c[0], y=c[1], a=c[2], b=c[3], ac=c[4], bc=c[5], p=c[6], s_peak=c[7],
                      d2=c[8], split=c[9], big=c[10] >= MIN_CORE_PX, area=np.ones(n, np.int64),
                      ring_var=1.0, ring_n=1)
    with np.errstate(invalid="ignore", over="ignore"):
        ref = _grey_com_sigma_numpy(st_, bs, noise)
    np.testing.assert_array_equal(out[:, 0], bs[:, 1])
    np.testing.assert_array_equal(out[:, 1], bs[:, 2])
    np.testing.assert_array_equal(out[:, 2], ref)
    with pytest.raises(ValueError, match="inconsistent"):       # mode 2 needs the blob sums
        _scan.centroid_sigma(cols, v0, slope, 16.0, 16.0, 2, out)
