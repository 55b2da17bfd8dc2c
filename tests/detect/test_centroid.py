"""Centroid estimators against rendered truth, and the invariants every estimator keeps."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import Camera
from datasets.geometry import SceneFrame
from datasets.render import Optics, render_view
from datasets.sensor import Sensor
from detect import ESTIMATORS, detect_blobs, detect_markers
from detect.pixel_noise import PixelNoise

CAM = Camera.look_at("c", (200, 160), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
SENSOR12 = Sensor(bit_depth=12, marker_peak_e=6000.0, reference_distance_m=2.0)


def rendered_markers(n, seed, radius_m=0.01, z=2.0, sensor=SENSOR12, taped=False):
    """n single-marker images at random sub-pixel positions: (images, truth rows)."""
    rng = np.random.default_rng(seed)
    imgs, truth = [], []
    for _ in range(n):
        p = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), z])
        axis = None
        if taped:  # tape over the half facing a random direction across the line of sight
            a = rng.uniform(0, 2 * np.pi)
            axis = [[np.cos(a), np.sin(a), 0.0]]
        fr = SceneFrame(positions=[p], radius_m=radius_m, tape_axis=axis)
        img, t = render_view(CAM, fr, rng, Optics(), sensor)
        imgs.append(img)
        truth.append(t.iloc[0])
    return imgs, truth


def errors(est, imgs, truth, **kw):
    e = []
    for img, t in zip(imgs, truth):
        d = detect_markers(img, est, **kw)
        assert len(d) == 1
        e.append([d.x.iloc[0] - t.x_ellipse, d.y.iloc[0] - t.y_ellipse])
    return np.array(e)


def test_grey_level_beats_binary_and_background_subtraction_removes_the_bias():
    """At the study's iterative threshold (mid-height) the plain centroids lose the tails it
    cuts; the noise threshold keeps them, and grey_com comes within 1.5x of grey_com_bg."""
    imgs, truth = rendered_markers(40, seed=1)
    rms = {(est, thr): np.sqrt(np.mean(np.sum(errors(est, imgs, truth, threshold=thr) ** 2, axis=1)))
           for est in ("binary_com", "grey_com", "grey_com_bg") for thr in ("iterative", "noise")}
    for thr in ("iterative", "noise"):
        assert rms["grey_com", thr] < rms["binary_com", thr]
        assert rms["grey_com_bg", thr] < 0.05
    assert rms["grey_com_bg", "iterative"] < 0.6 * rms["grey_com", "iterative"]
    assert rms["grey_com", "noise"] < 0.2 * rms["grey_com", "iterative"]   # measured 0.0073 vs 0.076
    assert rms["grey_com", "noise"] < 1.5 * rms["grey_com_bg", "noise"]
    assert rms["grey_com_bg", "noise"] < 1.1 * rms["grey_com_bg", "iterative"]


def test_reported_uncertainty_matches_the_scatter():
    imgs, truth = rendered_markers(60, seed=2)
    e = errors("grey_com_bg", imgs, truth, gain_e_per_dn=1 / SENSOR12.gain_dn_per_e,
               read_noise_dn=SENSOR12.read_noise_e * SENSOR12.gain_dn_per_e)
    sig = np.array([detect_markers(i, "grey_com_bg", gain_e_per_dn=1 / SENSOR12.gain_dn_per_e)
                    .sigma_px.iloc[0] for i in imgs[:10]])
    emp = np.sqrt(np.mean(e**2))
    assert 0.5 < np.median(sig) / emp < 2.0


def test_tape_pulls_the_centroid_by_a_large_fraction_of_the_radius():
    imgs, truth = rendered_markers(20, seed=3, taped=True)
    e = np.linalg.norm(errors("grey_com", imgs, truth), axis=1)
    r = np.array([t.semi_minor_px for t in truth])
    assert np.mean(e / r) > 0.25  # the visible half's centroid is ~0.42 r away


@pytest.mark.parametrize("est", ["binary_com", "grey_com", "grey_com_bg"])
def test_whole_pixel_shifts_shift_the_centres_exactly(est):
    imgs, _ = rendered_markers(1, seed=4)
    img = imgs[0]
    shifted = np.zeros_like(img)
    shifted[3:, 5:] = img[:-3, :-5]
    a = detect_markers(img, est, threshold=300.0)
    b = detect_markers(shifted, est, threshold=300.0)
    np.testing.assert_allclose(b.x.to_numpy() - a.x.to_numpy(), 5, atol=1e-9)
    np.testing.assert_allclose(b.y.to_numpy() - a.y.to_numpy(), 3, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), bits=st.sampled_from([8, 16]), est=st.sampled_from(ESTIMATORS))
def test_no_estimator_crashes_on_random_images_and_centres_stay_near_their_blob(seed, bits, est):
    rng = np.random.default_rng(seed)
    top = 255 if bits == 8 else 65535
    img = (rng.random((48, 64)) ** 6 * top).astype(np.uint8 if bits == 8 else np.uint16)
    d = detect_markers(img, est)
    assert list(d.columns)[:9] == ["frame", "camera", "x", "y", "area", "peak", "occluded",
                                   "x_alt", "y_alt"]
    ok = np.isfinite(d.x) & ~d.occluded
    b = detect_markers(img, "binary_com")
    # Unoccluded estimates stay inside the blob's bounding box (+0.5 px; tested exactly in
    # test_centres): a connected blob of area A spans at most A px a side, so its pixel mean is
    # within sqrt(2) A + 0.5 px of any such centre. (A bound of 3 + sqrt(A) px failed on a
    # 14 px random snake where circle_ransac's rim circle sat 7 px from the pixel mean.)
    assert np.all(np.hypot(d.x[ok] - b.x[ok], d.y[ok] - b.y[ok]) <= np.sqrt(2) * b.area[ok] + 0.5)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_centroids_lie_inside_their_blobs_bounding_box(seed):
    from detect import detect_blobs, get_estimator

    rng = np.random.default_rng(seed)
    img = (rng.random((40, 50)) ** 4 * 255).astype(np.uint8)
    blobs = detect_blobs(img, "iterative")
    for est in ("binary_com", "grey_com"):
        c = get_estimator(est)(blobs)
        x0, y0, x1, y1 = blobs.bbox.T
        assert np.all((c.x >= x0) & (c.x <= x1) & (c.y >= y0) & (c.y <= y1))


@pytest.mark.parametrize("dark_px", [1, 2])
def test_grey_com_bg_stays_in_a_blob_whose_surroundings_are_brighter_than_its_rim(dark_px):
    """The window's background (90 DN) is brighter than the dark pixels just beside the blob:
    signed weights ``value - background`` put the centre 5 px outside the blob (x = 17), or
    gave NaN with a finite sigma. Only what rises above the background counts now."""
    img = np.full((30, 30), 90, np.uint8)
    img[13:16, 10 - dark_px:10] = 0
    img[13:16, 10:13] = 130
    d = detect_markers(img, "grey_com_bg", threshold=100)
    assert d[["x", "y"]].to_numpy().tolist() == [[11.0, 14.0]]
    assert np.isfinite(d.sigma_px).all()


@pytest.mark.parametrize("compiled", [True, False])
def test_grey_com_bg_with_no_weight_gives_nan_and_nan_sigma(compiled, monkeypatch):
    import detect.regions as regions
    from detect.centroid import _windowed_centroid
    from detect.window_stats import window_columns

    if not compiled:
        monkeypatch.setattr(regions, "_scan", None)
    img = np.full((20, 20), 200, np.uint8)
    img[8:11, 8:11] = 201
    blobs = detect_blobs(img, 200.5)
    cols, _ = window_columns(blobs, 2, base=np.array([250.0]))  # a base above every pixel
    x, y, sigma = _windowed_centroid(cols, PixelNoise(0.25, 0.0))
    assert np.isnan(x).all() and np.isnan(y).all() and np.isnan(sigma).all()
