"""Thresholds and regions against hand-made images and the reference labellers."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detect import DetectionInputError, compute_threshold, detect_blobs, detect_markers
from detect.regions import label_bright_pixels
from detect.threshold import _HistogramTail, _ImageTail, _iterative, _iterative_threshold


def test_iterative_threshold_follows_the_study():
    # Two populations: 900 pixels at 10, 100 at 210 -> T = (10 + 210) / 2 = 110.
    img = np.full((10, 100), 10, np.uint8)
    img[:1, :] = 210
    t = compute_threshold(img, "iterative")
    assert t.value == pytest.approx(110.0) and t.method == "iterative" and t.iterations >= 1
    # Bimodal with spread: the fixed point satisfies T = (mean_low + mean_high) / 2.
    rng = np.random.default_rng(0)
    img = np.concatenate([rng.normal(20, 3, 9000), rng.normal(180, 10, 1000)]).clip(0, 255)
    img = img.astype(np.uint8).reshape(100, 100)
    t = compute_threshold(img, "iterative").value
    lo, hi = img[img <= np.floor(t)].mean(), img[img > np.floor(t)].mean()
    assert t == pytest.approx((lo + hi) / 2, abs=0.5)
    # Otsu: the same value as OpenCV's, and it splits the two populations.
    import cv2

    otsu = compute_threshold(img, "otsu").value
    assert otsu == cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0]
    assert (img > otsu).sum() == 1000


def test_iterative_threshold_on_16_bit_images():
    img = np.full((20, 20), 100, np.uint16)
    img[5:8, 5:8] = 4000
    assert compute_threshold(img, "iterative").value == pytest.approx(2050.0)
    hist = np.bincount(img.ravel(), minlength=65536)
    assert _iterative(_HistogramTail(hist))[0] == pytest.approx(2050.0)


def test_fixed_threshold_and_bad_methods():
    img = np.zeros((5, 5), np.uint8)
    assert compute_threshold(img, 12.5).value == 12.5
    with pytest.raises(DetectionInputError, match="threshold"):
        compute_threshold(img, "magic")
    with pytest.raises(DetectionInputError, match="finite"):
        compute_threshold(img, float("nan"))


@pytest.mark.parametrize("bad,msg", [
    (np.zeros((4, 4, 3), np.uint8), "colour"),
    (np.zeros((4, 4), np.float32), "dtype"),
    (np.zeros((4, 4), bool), "dtype"),
    (np.zeros((4, 4), np.int16), "dtype"),
    (np.zeros((0, 4), np.uint8), "empty"),
    (np.zeros(16, np.uint8), "2-D"),
    ([[0, 1], [2, 3]], "numpy array"),
])
def test_bad_images_are_named(bad, msg):
    with pytest.raises(DetectionInputError, match=msg):
        detect_markers(bad)


def test_black_and_saturated_frames_give_empty_tables():
    for img in (np.zeros((30, 40), np.uint8), np.full((30, 40), 255, np.uint8),
                np.full((30, 40), 65535, np.uint16)):
        df = detect_markers(img)
        assert len(df) == 0 and "x_alt" in df.columns


def test_connectivity_4_6_8_on_a_hand_made_pattern():
    img = np.zeros((8, 8), np.uint8)
    img[1, 1] = img[2, 2] = 200  # diagonal down-right: joined in 6 and 8
    img[1, 6] = img[2, 5] = 200  # diagonal down-left: joined in 8 only
    img[5, 2] = img[5, 3] = 200  # side by side: joined in all
    counts = {c: len(detect_markers(img, threshold=100, connectivity=c, min_area=1))  # 1-px blobs: min_area=1
              for c in (4, 6, 8)}
    assert counts == {4: 5, 6: 4, 8: 3}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), conn=st.sampled_from([4, 6, 8]),
       density=st.floats(0.05, 0.6))
def test_sparse_labeller_matches_scipy_and_opencv(seed, conn, density):
    rng = np.random.default_rng(seed)
    img = ((rng.random((40, 57)) < density) * 200).astype(np.uint8)
    ref = label_bright_pixels(img, 100, conn, "scipy")
    got = label_bright_pixels(img, 100, conn, "sparse")
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a, b)
    if conn != 6:
        for a, b in zip(label_bright_pixels(img, 100, conn, "opencv"), got):
            np.testing.assert_array_equal(a, b)


def test_area_filters_border_and_merged_flags():
    img = np.zeros((60, 60), np.uint8)
    yy, xx = np.mgrid[:60, :60]
    img[(xx - 15) ** 2 + (yy - 15) ** 2 <= 16] = 200           # disc r=4, inside
    img[(xx - 0) ** 2 + (yy - 40) ** 2 <= 9] = 200             # cut by the left border
    img[((xx - 40) ** 2 + (yy - 15) ** 2 <= 16) | ((xx - 47) ** 2 + (yy - 15) ** 2 <= 16)] = 200
    img[((yy - 45) ** 2 + (xx - 40) ** 2 <= 16) & (xx >= 40)] = 200  # a half disc: convex
    img[50:52, 10] = 200                                       # 2 px speck
    b = detect_blobs(img, 100, min_area=3)
    assert b.n == 4
    cx = (b.bbox[:, 0] + b.bbox[:, 2]) / 2
    assert b.border.tolist() == [bool(v) for v in (cx < 3)]
    merged = b.merged[np.argmax(b.area)]
    assert merged and b.merged.sum() == 1
    assert detect_blobs(img, 100, min_area=3, max_area=60).n == 3  # drops the merged pair
    with pytest.raises(DetectionInputError, match="min_area"):
        detect_blobs(img, 100, min_area=0)


def test_iterative_threshold_restarts_when_it_settles_in_the_noise():
    rng = np.random.default_rng(1)
    img = rng.normal(20, 3, (200, 200)).clip(0, 255).astype(np.uint8)
    img[50:55, 50:55] = 200  # 25 marker pixels in 40,000
    t = compute_threshold(img, "iterative")
    assert t.restarted and 60 < t.value < 150
    assert len(detect_markers(img)) == 1
    # A clean background needs no restart.
    img2 = np.full((200, 200), 20, np.uint8)
    img2[50:55, 50:55] = 200
    assert not compute_threshold(img2, "iterative").restarted


def test_patches_know_their_blob_and_its_neighbours():
    rng = np.random.default_rng(5)
    img = ((rng.random((50, 70)) < 0.25) * 200).astype(np.uint8)
    b = detect_blobs(img, 100)
    lab = np.full(img.shape, -1)
    lab[b.py, b.px] = b.blob_of
    p = b.patches(pad=3)
    xx, yy = p.grids()
    inside = (xx >= 0) & (xx < 70) & (yy >= 0) & (yy < 50)
    owner = np.where(inside, lab[np.clip(yy, 0, 49).astype(int), np.clip(xx, 0, 69).astype(int)], -1)
    np.testing.assert_array_equal(p.mask, owner == p.index[:, None, None])
    # regions below min_area (single pixels here) are no blob but count among the others
    small = np.zeros(img.shape, bool)
    small[b.small_px[1], b.small_px[0]] = True
    assert small.sum() > 10 and not (small & (lab >= 0)).any()
    tiny = inside & small[np.clip(yy, 0, 49).astype(int), np.clip(xx, 0, 69).astype(int)]
    np.testing.assert_array_equal(p.others, ((owner >= 0) & (owner != p.index[:, None, None])) | tiny)
    np.testing.assert_array_equal(np.isnan(p.values), ~inside)


def test_huge_regions_are_not_fitted_but_markers_beside_them_are():
    from detect.regions import MAX_FIT_AREA_PX

    img = np.full((300, 300), 5, np.uint8)
    img[:120, :120] = 200  # a lit wall: 14,400 px
    yy, xx = np.mgrid[:300, :300]
    img[(xx - 200.3) ** 2 + (yy - 210.6) ** 2 <= 16] = 180  # a marker
    for est in ("gaussian", "circle_ransac", "grey_com_bg"):
        d = detect_markers(img, est, threshold=100)
        big = d.area > MAX_FIT_AREA_PX
        assert big.sum() == 1 and d[~big].x.notna().all()
        if est != "grey_com_bg":
            assert d[big].x.isna().all()
        assert abs(d[~big].x.iloc[0] - 200.3) < 0.3


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), noise=st.floats(0.2, 6.0), n_spots=st.integers(0, 6))
def test_iterative_threshold_without_histogram_matches_the_histogram(seed, noise, n_spots):
    rng = np.random.default_rng(seed)
    img = rng.normal(8, noise, (120, 160))
    for _ in range(n_spots):
        y, x = rng.integers(5, 115), rng.integers(5, 155)
        img[y - 2:y + 3, x - 2:x + 3] += rng.uniform(30, 250)
    img = np.clip(img, 0, 255).astype(np.uint8)
    from detect.threshold import histogram

    a = _iterative_threshold(_ImageTail(img))
    b = _iterative_threshold(_HistogramTail(histogram(img)))
    assert a == b


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), n_spots=st.integers(0, 8))
def test_labelling_reuses_the_thresholds_bright_pixels_exactly(seed, n_spots):
    rng = np.random.default_rng(seed)
    img = rng.normal(6, 1.0, (90, 120))
    for _ in range(n_spots):
        y, x = rng.integers(3, 87), rng.integers(3, 117)
        img[y - 2:y + 3, x - 1:x + 2] += rng.uniform(40, 240)
    img = np.clip(img, 0, 255).astype(np.uint8)
    t = compute_threshold(img, "iterative")
    fresh = label_bright_pixels(img, t.value, 8)
    reused = label_bright_pixels(img, t.value, 8, bright=t.bright)
    for a, b in zip(fresh, reused):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("dtype, bad, good", [(np.uint8, [-5, -0.1, 255, 300], [0, 12.5, 254.5]),
                                              (np.uint16, [-1, 65535, 70000], [0, 4095, 65534])])
def test_fixed_thresholds_out_of_range_are_refused_with_the_range(dtype, bad, good):
    img = np.zeros((8, 8), dtype)
    top = np.iinfo(dtype).max
    for v in bad:
        with pytest.raises(DetectionInputError, match=rf"\[0, {top}\).*got {v:g}"):
            compute_threshold(img, v)
        with pytest.raises(DetectionInputError, match="threshold"):
            detect_markers(img, threshold=v)
    for v in good:
        assert compute_threshold(img, v).value == v


def test_max_blobs_stops_a_runaway_frame_with_a_warning(caplog):
    import logging

    img = np.zeros((60, 60), np.uint8)
    img[::3, ::3] = 200  # 400 one-pixel blobs
    assert detect_blobs(img, 100, min_area=1).n == 400  # 1-px blobs: min_area=1
    with caplog.at_level(logging.WARNING, logger="detect.regions"):
        b = detect_blobs(img, 100, min_area=1, max_blobs=399, where="frame 3, camera 'c1'")
    assert b.n == 0 and b.dropped == 400
    assert "frame 3, camera 'c1': 400 blobs, more than max_blobs=399" in caplog.text
    assert detect_blobs(img, 100, min_area=1, max_blobs=400).n == 400   # at the limit: kept
    assert detect_blobs(img, 100, min_area=2, max_blobs=10).n == 0  # counted after min_area
    assert "max_blobs" not in caplog.text.split("max_blobs=399")[-1]
    with pytest.raises(DetectionInputError, match="max_blobs"):
        detect_blobs(img, 100, max_blobs=0)


def test_window_groups_split_by_size_and_never_exceed_the_pixel_budget():
    img = np.zeros((400, 400), np.uint8)
    img[2:5, 2:300:4] = 200                   # 75 small blobs (1 x 3 px)
    img[100:300, 100:300] = 200               # one 200 x 200 px region
    b = detect_blobs(img, 100)
    groups = b.window_groups(pad=2)
    assert sorted(np.concatenate(groups).tolist()) == list(range(b.n))
    big = int(np.argmax(b.area))
    assert [big] in [g.tolist() for g in groups]         # the big one has a window of its own
    capped = b.window_groups(pad=2, max_pixels=100)
    sizes = [(int((b.bbox[g, 2:] - b.bbox[g, :2]).max()) + 5) ** 2 * len(g) for g in capped]
    assert all(s <= 100 or len(g) == 1 for s, g in zip(sizes, capped))
    sub = b.window_groups(pad=2, index=np.array([0, 5, big]))
    assert sorted(np.concatenate(sub).tolist()) == sorted([0, 5, big])


def test_a_hot_pixel_dropped_by_min_area_stays_out_of_its_neighbours_window():
    """With the default min_area (2) a lone hot pixel is no blob; before it was kept out of the
    marker beside it as another blob's pixel, and it still must be (the rim estimators' RMS on the
    simulator's hot_pixels frames went from 0.015 to 0.067 px when it was not)."""
    import cv2

    yy, xx = np.mgrid[0:60, 0:60]
    disc = (np.hypot(xx - 30.2, yy - 30.7) < 5).astype(np.float32)
    img = np.round(10 + 200 * cv2.GaussianBlur(disc, (0, 0), 0.8)).astype(np.uint8)
    img[30, 37] = 250  # 2 px outside the rim, inside the marker's window
    one = detect_markers(img, "ellipse", threshold=60, min_area=1)
    two = detect_markers(img, "ellipse", threshold=60)
    assert len(one) == 2 and len(two) == 1
    marker = one.iloc[int(np.argmax(one.area))]
    assert two.x[0] == pytest.approx(marker.x, abs=1e-9) and two.y[0] == pytest.approx(marker.y, abs=1e-9)
    assert abs(two.x[0] - 30.2) < 0.05


def test_compression_ringing_beside_a_marker_is_dropped_and_a_far_dim_marker_kept():
    """On a JPEG frame (quality 75) of two bright saturated markers and one dim marker far from
    them, the ripples beside the bright ones pass the noise threshold but are their satellites."""
    import cv2

    from detect.regions import find_blobs
    from detect.satellites import satellites

    yy, xx = np.mgrid[0:128, 0:160]
    light = np.zeros((128, 160), np.float32)
    for cx, cy, peak in ((40.3, 40.6, 600.0), (100.7, 44.2, 600.0), (120.4, 100.5, 30.0)):
        light += peak * (np.hypot(xx - cx, yy - cy) < 3.5)
    img = np.clip(cv2.GaussianBlur(light, (0, 0), 0.8) + 3, 0, 245).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 75])
    jpeg = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    every = find_blobs(jpeg, compute_threshold(jpeg), satellite_ratio=0)
    kept = find_blobs(jpeg, compute_threshold(jpeg))
    assert every.n > kept.n == 3   # the ripples were blobs; now only the three markers
    assert sorted(np.round(kept.sums(kept.px) / kept.area).astype(int).tolist()) == [40, 101, 120]
    # the rule itself: a blob at 5 % of a neighbour 3 px away goes, one 20 px away stays
    box = np.array([[10, 10, 16, 16], [19, 10, 20, 11], [40, 10, 41, 11]])
    assert satellites(box, np.array([200.0, 10.0, 10.0])).tolist() == [False, True, False]
    assert not satellites(box, np.array([200.0, 30.0, 10.0]))[1]
    assert not satellites(box, np.array([200.0, 10.0, 10.0]), ratio=0).any()
