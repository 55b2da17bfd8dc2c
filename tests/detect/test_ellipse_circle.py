"""Rim-point estimators (ellipse, occlusion filter, circle RANSAC, two-hypothesis) against rendered truth."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import Camera
from datasets.geometry import SceneFrame
from datasets.render import Optics, render_signal, render_view
from datasets.sensor import Sensor
from detect import DetectionInputError, detect_blobs, detect_markers, get_estimator
from detect.circle import fit_circles, ransac_circles
from detect.ellipse import _positive_eigenvector, fit_ellipses, level_crossings, rim_points
from detect.regions import Patches

# Camera at the origin looking along +z: world = camera frame, no distortion.
CAM = Camera.look_at("c", (320, 240), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
# 12-bit sensor, peak about 2000 DN at 2 m (gain 0.41 DN/e).
SENSOR12 = Sensor(bit_depth=12, marker_peak_e=4900.0, reference_distance_m=2.0)
THRESHOLD = 300.0  # DN, fixed: the tests measure the estimators, not the threshold
RIM_ESTIMATORS = ("ellipse", "ellipse_occlusion_filter", "circle_ransac", "two_hypothesis")


def scene(seed, n=20, z=(1.6, 2.4), radius_m=0.01, taped=False):
    """n markers on a jittered 6x4 grid (well apart, inside the image), random depth.

    Taped markers carry tape over the hemisphere facing a random direction
    perpendicular to their line of sight (so its edge passes through the centre).
    """
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(6) - 2.5, np.arange(4) - 1.5)
    cells = np.column_stack([gx.ravel(), gy.ravel()])[rng.permutation(24)[:n]]
    depth = rng.uniform(*z, n)
    xy = (cells * 45 + rng.uniform(-6, 6, (n, 2))) * depth[:, None] / 800.0
    pos = np.column_stack([xy, depth])
    axis = None
    if taped:
        a = rng.standard_normal((n, 3))
        a -= (np.sum(a * pos, 1) / np.sum(pos * pos, 1))[:, None] * pos
        axis = a / np.linalg.norm(a, axis=1, keepdims=True)
    return SceneFrame(positions=pos, radius_m=radius_m, tape_axis=axis), rng


def noisy(frame, rng, sensor=SENSOR12):
    return render_view(CAM, frame, rng, Optics(), sensor)


def noise_free(frame, sensor=SENSOR12):
    sig = render_signal(CAM, frame, Optics(), sensor)
    return np.rint(sensor.expected_dn(sig.dense())).astype(sensor.dtype), sig.truth


def matched(df, truth):
    """Truth rows nearest each detection (by the grey centroid of the detection table)."""
    tx, ty = truth.x_ellipse.to_numpy(), truth.y_ellipse.to_numpy()
    d = np.hypot(df.x.to_numpy()[:, None] - tx, df.y.to_numpy()[:, None] - ty)
    j = np.argmin(np.where(np.isfinite(d), d, np.inf), axis=1)
    assert len(np.unique(j)) == len(truth) == len(df)
    return tx[j], ty[j], truth.semi_minor_px.to_numpy()[j]


def centre_errors(img, truth, est, **kw):
    ref = detect_markers(img, "grey_com", threshold=THRESHOLD)
    tx, ty, r = matched(ref, truth)
    df = detect_markers(img, est, threshold=THRESHOLD, **kw)
    return df, np.hypot(df.x - tx, df.y - ty).to_numpy(), (tx, ty, r)


# ---------------------------------------------------------------------- level crossings
def hand_patch(row, background=0.0):
    v = np.zeros((1, 4, 4))
    v[0, 1] = row  # image columns 6..9 of row 1
    return Patches(index=np.array([0]), x0=np.array([6]), y0=np.array([0]), values=v,
                   mask=v > 15, others=np.zeros(v.shape, bool), background=np.array([background]))


def test_level_crossing_reproduces_the_study_example():
    # Level 20, pixel x=6 has 10 and x=7 has 40: the crossing is at 6.33 on that row.
    x, y, g, d = level_crossings(hand_patch([10, 40, 40, 40]), level_dn=np.array([20.0]))
    assert x[0] == pytest.approx(6 + 10 / 30, abs=1e-12) and y[0] == 1.0 and d[0] == 30.0
    # The same as the study's plain half maximum (relative to zero) of a 40 DN peak...
    x2, *_ = level_crossings(hand_patch([10, 40, 40, 40]), 0.5, "zero")
    assert x2[0] == pytest.approx(6 + 10 / 30, abs=1e-12)
    # ...and half-way between background (10) and peak: level 25 -> 6.5.
    x3, *_ = level_crossings(hand_patch([10, 40, 40, 40], background=10.0), 0.5)
    assert x3[0] == pytest.approx(6.5, abs=1e-12)
    # Column crossings: between row 0 (0 DN) and row 1 (40 DN) at y = 0.5, and down at 1.5.
    col = x[1:] == np.round(x[1:])
    assert np.allclose(np.sort(y[1:][col])[:3], 0.5) and np.allclose(np.sort(y[1:][col])[-3:], 1.5)
    assert (g == 0).all()


def test_level_crossings_skip_other_blobs_and_the_image_outside():
    p = hand_patch([10, 40, 40, 40])
    others = p.others.copy()
    others[0, 1, 0] = True  # pixel x=6 belongs to another blob
    values = p.values.copy()
    values[0, 0, :] = np.nan  # row 0 is outside the image
    q = Patches(index=p.index, x0=p.x0, y0=p.y0, values=values, mask=p.mask, others=others,
                background=p.background)
    x, y, _, _ = level_crossings(q, level_dn=np.array([20.0]))
    assert not np.any(np.isclose(x, 6 + 1 / 3)) and not np.any(y < 1)
    with pytest.raises(DetectionInputError, match="level_dn"):
        level_crossings(q, level_dn=np.array([1.0, 2.0]))
    with pytest.raises(DetectionInputError, match="level"):
        level_crossings(q, level=1.5)


# ---------------------------------------------------------------------- fits
def sampled_ellipses(rng, k, n_points=(8, 40)):
    xs, ys, gs, truth = [], [], [], []
    for i in range(k):
        cx, cy = rng.uniform(-500, 1500, 2)
        a = rng.uniform(1.0, 30.0)
        b = a * rng.uniform(0.3, 1.0)
        th = rng.uniform(-np.pi / 2, np.pi / 2)
        t = rng.uniform(0, 2 * np.pi, rng.integers(*n_points))
        xs.append(cx + a * np.cos(t) * np.cos(th) - b * np.sin(t) * np.sin(th))
        ys.append(cy + a * np.cos(t) * np.sin(th) + b * np.sin(t) * np.cos(th))
        gs.append(np.full(len(t), i))
        truth.append((cx, cy, a, b, th))
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(gs), np.array(truth)


def test_fit_ellipses_recovers_exact_ellipses():
    rng = np.random.default_rng(0)
    x, y, g, truth = sampled_ellipses(rng, 30)
    order = rng.permutation(len(x))  # groups in any order
    f = fit_ellipses(x[order], y[order], g[order], 31)  # group 30 has no points
    assert f.ok[:30].all() and not f.ok[30] and np.isnan(f.x[30])
    np.testing.assert_allclose(f.x[:30], truth[:, 0], atol=1e-9)
    np.testing.assert_allclose(f.y[:30], truth[:, 1], atol=1e-9)
    np.testing.assert_allclose(f.semi_major[:30], truth[:, 2], atol=1e-9)
    np.testing.assert_allclose(f.semi_minor[:30], truth[:, 3], atol=1e-9)
    circ = truth[:, 3] / truth[:, 2] < 0.999  # the angle of a near-circle is undefined
    dth = np.angle(np.exp(2j * (f.angle_rad[:30] - truth[:, 4]))) / 2
    assert np.abs(dth[circ]).max() < 1e-7
    assert f.rms_px[:30].max() < 1e-9


def test_fit_ellipses_agrees_with_opencv_on_noisy_points():
    rng = np.random.default_rng(1)
    x, y, g, _ = sampled_ellipses(rng, 10, (15, 40))
    x, y = x + rng.normal(0, 0.05, len(x)), y + rng.normal(0, 0.05, len(x))
    f = fit_ellipses(x, y, g, 10)
    for i in range(10):
        pts = np.column_stack([x[g == i], y[g == i]]).astype(np.float32)
        (cx, cy), (w, h), _ = cv2.fitEllipseDirect(pts)
        # OpenCV works in float32: agreement to its precision.
        assert np.hypot(f.x[i] - cx, f.y[i] - cy) < 2e-3 * max(w, h)
        assert f.semi_major[i] == pytest.approx(max(w, h) / 2, rel=2e-3)


def test_closed_form_eigenvector_matches_numpy_eig():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(500, 6, 3)) * rng.uniform(0.01, 10, (500, 1, 1))
    S = A.transpose(0, 2, 1) @ A  # positive definite "reduced scatter" matrices
    M = np.stack([S[:, 2] / 2, -S[:, 1], S[:, 0] / 2], axis=1)
    w, V = np.linalg.eig(M)
    V = V.real
    cond = 4 * V[:, 0] * V[:, 2] - V[:, 1] ** 2
    assert ((cond > 0).sum(axis=1) == 1).all()  # exactly one elliptic eigenvector
    ref = V[np.arange(500), :, np.argmax(cond > 0, axis=1)]
    got = _positive_eigenvector(M)
    err = np.minimum(np.linalg.norm(ref - got, axis=1), np.linalg.norm(ref + got, axis=1))
    assert err.max() < 1e-8


def test_fit_ellipses_rejects_bad_input_and_degenerate_groups():
    with pytest.raises(DetectionInputError, match="same|one length"):
        fit_ellipses(np.zeros(3), np.zeros(4), np.zeros(3, int), 1)
    with pytest.raises(DetectionInputError, match="group"):
        fit_ellipses(np.zeros(3), np.zeros(3), np.array([0, 1, 5]), 2)
    with pytest.raises(DetectionInputError, match="finite"):
        fit_ellipses(np.array([0, np.nan, 1.0]), np.zeros(3), np.zeros(3, int), 1)
    line = np.arange(10.0)
    f = fit_ellipses(line, 2 * line, np.zeros(10, int), 1)  # collinear: no ellipse
    assert not f.ok[0] and np.isnan(f.x[0])


def test_fit_circles_exact_arcs_and_prior():
    rng = np.random.default_rng(3)
    k = 20
    cx, cy = rng.uniform(-100, 100, (2, k))
    r = rng.uniform(1, 20, k)
    t = rng.uniform(0, 2 * np.pi, (k, 1)) + np.linspace(0, 2.0, 9)  # 115 degree arcs
    x = (cx[:, None] + r[:, None] * np.cos(t)).ravel()
    y = (cy[:, None] + r[:, None] * np.sin(t)).ravel()
    g = np.repeat(np.arange(k), 9)
    f = fit_circles(x, y, g, k)
    np.testing.assert_allclose(np.column_stack([f.x, f.y, f.radius]), np.column_stack([cx, cy, r]),
                               atol=1e-9)
    # A heavy prior at the true radius keeps it; one elsewhere pulls the radius towards it.
    f2 = fit_circles(x, y, g, k, radius_prior=r, prior_weight=1e3)
    np.testing.assert_allclose(f2.radius, r, atol=1e-9)
    f3 = fit_circles(x, y, g, k, radius_prior=1.2 * r, prior_weight=1e6)
    np.testing.assert_allclose(f3.radius, 1.2 * r, rtol=1e-3)


def test_ransac_ignores_outliers():
    rng = np.random.default_rng(4)
    k = 30
    t = rng.uniform(0, 2 * np.pi, (k, 30))
    x = 5 + 4 * np.cos(t) + rng.normal(0, 0.02, t.shape)
    y = -3 + 4 * np.sin(t) + rng.normal(0, 0.02, t.shape)
    bad = np.zeros(t.shape, bool)
    bad[:, :8] = True  # 8 of the 30 points (at random angles) 1.5 px inside the circle
    x, y = np.where(bad, x - 1.5 * np.cos(t), x), np.where(bad, y - 1.5 * np.sin(t), y)
    g = np.repeat(np.arange(k), 30)
    fit, inl = ransac_circles(x.ravel(), y.ravel(), g, k, np.random.default_rng(0))
    assert fit.ok.all()
    assert np.abs(fit.x - 5).max() < 0.03 and np.abs(fit.y + 3).max() < 0.03
    assert np.abs(fit.radius - 4).max() < 0.03
    assert not (inl & bad.ravel()).any() and inl[~bad.ravel()].mean() > 0.95


# ---------------------------------------------------------------------- accuracy on renders
@pytest.mark.parametrize("render", ["noise_free", "noisy"])
def test_ellipse_and_circle_centres_match_the_silhouette_centre(render):
    frame, rng = scene(seed=10, n=24, z=(1.9, 2.1))  # radius about 4 px
    img, truth = noise_free(frame) if render == "noise_free" else noisy(frame, rng)
    assert 1700 < truth.peak_dn.median() < 2300
    for est, tol in (("ellipse", 0.05), ("circle_ransac", 0.05)):
        df, err, _ = centre_errors(img, truth, est)
        rms = np.sqrt(np.mean(err**2))
        assert rms < tol, (est, render, rms)
        assert np.isfinite(df.sigma_px).all() and (df.sigma_px < 0.1).all()


def test_zero_based_level_also_works_on_a_dark_background():
    frame, rng = scene(seed=11, n=24, z=(1.9, 2.1))
    img, truth = noisy(frame, rng)
    _, err, _ = centre_errors(img, truth, "ellipse", relative_to="zero")
    assert np.sqrt(np.mean(err**2)) < 0.05


def test_two_hypothesis_finds_the_centre_of_half_taped_markers():
    errs, grey, flags, prim = [], [], [], []
    for seed in (20, 21):  # 2 x 20 = 40 random half-taped markers, 3.3 - 5 px radius
        frame, rng = scene(seed, n=20, taped=True)
        img, truth = noisy(frame, rng)
        assert (truth.taped_fraction > 0.4).all()
        df, e1, (tx, ty, r) = centre_errors(img, truth, "two_hypothesis")
        e2 = np.hypot(df.x_alt - tx, df.y_alt - ty).to_numpy()
        errs.append(np.fmin(e1, np.where(np.isfinite(e2), e2, np.inf)) / r)
        prim.append(e1 / r)
        flags.append(df.occluded.to_numpy())
        g = detect_markers(img, "grey_com", threshold=THRESHOLD)
        grey.append(np.hypot(g.x - tx, g.y - ty).to_numpy() / r)
    best, grey, flags, prim = map(np.concatenate, (errs, grey, flags, prim))
    assert flags.mean() >= 0.9
    assert np.mean(best < 0.15) >= 0.9, np.sort(best)
    assert np.mean(prim < 0.15) >= 0.8  # the primary is usually the right one
    assert grey.mean() > 0.25  # the centroid is pulled ~0.4 radii towards the lit half


def test_two_hypothesis_with_expected_radius():
    frame, rng = scene(22, n=20, taped=True)
    img, truth = noisy(frame, rng)
    blobs = detect_blobs(img, THRESHOLD)
    tx, ty = truth.x_ellipse.to_numpy(), truth.y_ellipse.to_numpy()
    c = get_estimator("grey_com")(blobs)
    j = np.argmin(np.hypot(c.x[:, None] - tx, c.y[:, None] - ty), axis=1)
    r = truth.semi_minor_px.to_numpy()[j]
    out = get_estimator("two_hypothesis")(blobs, expected_radius_px=r)
    e = np.hypot(out.x - tx[j], out.y - ty[j]) / r
    assert out.occluded.all() and np.mean(e < 0.15) >= 0.9
    with pytest.raises(DetectionInputError, match="expected_radius_px"):
        get_estimator("two_hypothesis")(blobs, expected_radius_px=r[:3])


def test_circle_ransac_is_robust_to_tape_and_uses_the_expected_radius():
    frame, rng = scene(24, n=20, taped=True)
    img, truth = noisy(frame, rng)
    df, err, (_, _, r) = centre_errors(img, truth, "circle_ransac")
    assert np.mean(err / r) < 0.12  # the arc outvotes the tape edge (ellipse: ~0.38 radii)
    blobs = detect_blobs(img, THRESHOLD)
    fn = get_estimator("circle_ransac")
    same = fn(blobs, expected_radius_px=np.median(r))
    np.testing.assert_allclose(same.x, df.x, atol=1e-12)
    # On round markers, an expected radius a third of the true one leaves no plausible circle.
    frame, rng = scene(25, n=20)
    img, truth = noisy(frame, rng)
    small = np.median(truth.semi_minor_px) / 3
    assert np.isnan(fn(detect_blobs(img, THRESHOLD), expected_radius_px=small).x).all()


def test_two_hypothesis_leaves_unoccluded_markers_alone():
    flags = []
    for seed in (30, 31):  # 40 unoccluded markers
        frame, rng = scene(seed, n=20)
        img, truth = noisy(frame, rng)
        df = detect_markers(img, "two_hypothesis", threshold=THRESHOLD)
        el = detect_markers(img, "ellipse", threshold=THRESHOLD)
        ok = ~df.occluded.to_numpy()
        flags.append(~ok)
        np.testing.assert_array_equal(df.x[ok], el.x[ok])
        assert df.x_alt[ok].isna().all() and df.y_alt[ok].isna().all()
    assert np.concatenate(flags).mean() < 0.1


def test_occlusion_filter_runs_on_taped_markers():
    frame, rng = scene(23, n=20, taped=True)
    img, truth = noisy(frame, rng)
    df, err, (_, _, r) = centre_errors(img, truth, "ellipse_occlusion_filter")
    assert np.isfinite(df.x).all() and np.isfinite(df.y).all()
    # It fails, as in the study: still far from the centre (measured about 0.35 radii).
    assert np.mean(err / r) > 0.1
    with pytest.raises(DetectionInputError, match="max_step"):
        detect_markers(img, "ellipse_occlusion_filter", threshold=THRESHOLD, max_step=-1)


# ---------------------------------------------------------------------- edge cases
@pytest.mark.parametrize("est", RIM_ESTIMATORS)
def test_no_blobs_and_one_pixel_blobs(est):
    fn = get_estimator(est)
    img = np.full((40, 40), 5, np.uint16)
    assert len(fn(detect_blobs(img, 100.0))) == 0
    img[10, 12] = 900  # 1-px blobs: min_area=1
    img[30, 25:27] = 900  # and a 2-pixel blob: 6 crossings, on an ellipse about (25.5, 30)
    out = fn(detect_blobs(img, 100.0, min_area=1))
    assert len(out) == 2 and np.isnan(out.x[0]) and np.isnan(out.y[0])
    assert np.isnan(out.x[1]) or (out.x[1] == pytest.approx(25.5) and out.y[1] == pytest.approx(30))


@pytest.mark.parametrize("est", RIM_ESTIMATORS)
def test_bad_level_is_rejected(est):
    img = np.zeros((20, 20), np.uint8)
    img[8:11, 8:11] = 200
    with pytest.raises(DetectionInputError, match="level"):
        detect_markers(img, est, threshold=50.0, level=0.0)
    with pytest.raises(DetectionInputError, match="relative_to"):
        detect_markers(img, est, threshold=50.0, relative_to="peak")


_SHIFT_IMG = None


def shift_image():
    """One rendered marker (radius ~5 px, noisy) in a 90 x 90 image, rendered once."""
    global _SHIFT_IMG
    if _SHIFT_IMG is None:
        cam = Camera.look_at("c", (90, 90), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
        fr = SceneFrame(positions=[(0.00031, -0.00017, 1.6)], radius_m=0.01)
        _SHIFT_IMG, _ = render_view(cam, fr, np.random.default_rng(5), Optics(), SENSOR12)
    return _SHIFT_IMG


@settings(max_examples=25, deadline=None)
@given(dx=st.integers(-30, 30), dy=st.integers(-30, 30))
def test_centres_shift_with_the_image(dx, dy):
    img = shift_image()
    moved = np.roll(img, (dy, dx), axis=(0, 1))  # the marker stays inside: the margin is noise
    for est in ("ellipse", "circle_ransac", "two_hypothesis"):
        a = detect_markers(img, est, threshold=THRESHOLD)
        b = detect_markers(moved, est, threshold=THRESHOLD)
        assert len(a) == len(b) == 1
        assert b.x[0] - a.x[0] == pytest.approx(dx, abs=1e-9)
        assert b.y[0] - a.y[0] == pytest.approx(dy, abs=1e-9)


def test_rim_points_cover_the_rim():
    frame, rng = scene(40, n=24, z=(1.9, 2.1))
    img, truth = noisy(frame, rng)
    blobs = detect_blobs(img, THRESHOLD)
    rim = rim_points(blobs, moments=True)
    assert (rim.counts >= 20).all() and (np.diff(rim.blob) >= 0).all()
    # The half-maximum rim of a Lambertian sphere blurred by 0.6 px: about 0.81 radii.
    c = get_estimator("ellipse")(blobs)
    tx, ty = truth.x_ellipse.to_numpy(), truth.y_ellipse.to_numpy()
    j = np.argmin(np.hypot(c.x[:, None] - tx, c.y[:, None] - ty), axis=1)
    d = np.hypot(rim.x - c.x[rim.blob], rim.y - c.y[rim.blob]) / truth.semi_minor_px.to_numpy()[j][rim.blob]
    assert 0.78 < np.median(d) < 0.86
    np.testing.assert_allclose(rim.com, np.column_stack([c.x, c.y]), atol=0.05)


def test_circle_ransac_on_blobs_without_rim_points_gives_nan_and_a_reason(caplog):
    """A 1x1 image and a saturated 120 px blob that fills its image have no level crossing:
    ``fit_circles`` got zero rows and raised UFuncTypeError (an int64 normal matrix)."""
    import logging

    with caplog.at_level(logging.INFO, logger="detect.circle"):
        one = detect_markers(np.array([[1]], np.uint8), "circle_ransac", threshold="otsu",
                             min_area=1)  # 1-px blobs: min_area=1
        full = detect_markers(np.full((10, 12), 255, np.uint8), "circle_ransac", threshold=100)
    for d, area in ((one, 1), (full, 120)):
        assert d.area.tolist() == [area]
        assert d[["x", "y", "sigma_px"]].isna().all().all()
    assert caplog.text.count("too few rim points") == 2


def test_fits_to_no_points_give_nan_not_an_error():
    from detect.circle import fit_circles, ransac_circles
    from detect.ellipse import fit_ellipses, segment_sums

    none = np.zeros(0)
    g = np.zeros(0, np.int64)
    assert segment_sums(g, np.zeros((0, 4)), 3).dtype == np.float64
    assert np.isnan(fit_circles(none, none, g, 2).x).all()
    fit, inl = ransac_circles(none, none, g, 2, np.random.default_rng(0))
    assert np.isnan(fit.x).all() and len(inl) == 0
    assert np.isnan(fit_ellipses(none, none, g, 2).x).all()
