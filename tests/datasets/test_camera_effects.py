"""Real-camera conditions of the simulator, each against a known truth."""

import numpy as np
import pytest

from calib import Camera
from datasets.camera_effects import (
    PRESETS,
    CameraEffects,
    apply_digital_effects,
    apply_effects,
    apply_light_effects,
    far_markers,
    hot_pixels,
    vignetting_map,
)
from datasets.errors import SceneError
from datasets.geometry import SceneFrame
from datasets.render import Extras, Optics, render_signal, render_view
from datasets.sensor import Sensor

CAM = Camera.look_at("c0", (96, 80), 400.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
CAM_B = Camera.look_at("c1", (96, 80), 400.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))


def marker_at(cam, x, y, radius_px):
    return far_markers(cam, [radius_px], [[x, y]])


def centroid(img, bg=0.0):
    w = np.clip(np.asarray(img, float) - bg, 0, None)
    yy, xx = np.indices(w.shape)
    return np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()


def moments(img):
    w = np.asarray(img, float)
    yy, xx = np.indices(w.shape)
    m = w.sum()
    cx, cy = (w * xx).sum() / m, (w * yy).sum() / m
    return cx, cy, (w * (xx - cx) ** 2).sum() / m, (w * (yy - cy) ** 2).sum() / m


# ---------------------------------------------------------------------- wiring
def test_effects_none_renders_the_same_images():
    fr = SceneFrame(positions=[[0.01, 0.02, 1.0], [-0.03, 0.01, 1.2]], radius_m=0.0125)
    ex = Extras(spurious_per_view=2.0, clutter_patches=2)
    a, ta = render_view(CAM, fr, np.random.default_rng(5), extras=ex)
    b, tb = render_view(CAM, fr, np.random.default_rng(5), extras=ex, effects=None)
    c, tc = render_view(CAM, fr, np.random.default_rng(5), extras=ex, effects=CameraEffects())
    assert a.tobytes() == b.tobytes() == c.tobytes()
    assert ta.equals(tb) and ta.equals(tc)
    # ...and any effect changes them.
    d, _ = render_view(CAM, fr, np.random.default_rng(5), extras=ex, effects=PRESETS["jpeg_ir"])
    assert d.tobytes() != a.tobytes()


@pytest.mark.parametrize("field,value", [
    ("halo_fraction", 1.5), ("halo_sigma_px", 0.0), ("motion_blur_px", (1.0,)),
    ("reflections_per_view", -1), ("reflection_radius_px", (5.0, 2.0)), ("reflection_profile", "star"),
    ("vignetting_corner", 0.0), ("background_ramp_e", -1.0), ("pixel_gain_sigma", 0.9),
    ("column_offset_dn", float("nan")), ("hot_pixel_rate", 0.5), ("hot_pixel_level", 0.0),
    ("clip_dn8", 230.0), ("compression", "h264"), ("quality", 0), ("chroma", 1), ("seed", -2),
    ("streak_length_px", -3.0), ("dark", "yes"),
])
def test_invalid_fields_are_refused_by_name(field, value):
    with pytest.raises(SceneError, match=f"CameraEffects.{field} must be"):
        CameraEffects(**{field: value})


def test_presets_and_unknown_preset():
    assert CameraEffects.preset("haloed") == PRESETS["haloed"]
    for name in ("mpeg4_webcam", "jpeg_ir", "haloed", "hot_pixels", "reflections", "vignetted",
                 "far_markers", "motion_blur", "dark"):
        assert isinstance(PRESETS[name], CameraEffects)
    with pytest.raises(SceneError, match="unknown camera-effects preset 'nope'"):
        CameraEffects.preset("nope")
    with pytest.raises(SceneError, match="chroma needs a compression"):
        CameraEffects(chroma=True)


# ---------------------------------------------------------------------- digital
@pytest.mark.parametrize("bits,clip", [(8, 245), (12, round(245 * 4095 / 255))])
def test_saturated_cores_clip_at_the_level(bits, clip):
    sensor = Sensor(bit_depth=bits, marker_peak_e=30_000.0)  # 3 full wells: saturated
    img, truth = render_view(CAM, marker_at(CAM, 40.3, 41.7, 4.0), np.random.default_rng(1),
                             sensor=sensor, effects=CameraEffects(clip_dn8=245.0))
    assert truth.saturated.iloc[0]
    assert img.max() == clip
    assert (img == clip).sum() >= 20  # a whole core, not one pixel


def test_hot_pixels_are_fixed_per_camera():
    eff = CameraEffects(hot_pixel_rate=0.002, hot_pixel_level=1.0)
    fr = SceneFrame(positions=np.zeros((0, 3)), radius_m=0.0125)
    frames = [render_view(CAM, fr, np.random.default_rng(s), effects=eff)[0] for s in (1, 2)]
    where = hot_pixels(eff, (80, 96), "c0")
    assert len(where) == pytest.approx(0.002 * 96 * 80, abs=2)
    for img in frames:
        assert np.all(img.flat[where] >= 127)  # at least half of full scale
        others = np.delete(img.ravel(), where)
        assert others.max() < 20  # background only elsewhere
    other = render_view(CAM_B, fr, np.random.default_rng(1), effects=eff)[0]
    assert not np.array_equal(np.flatnonzero(other >= 127), np.flatnonzero(frames[0] >= 127))


def test_fixed_pattern_noise_per_column_and_pixel():
    eff = CameraEffects(column_offset_dn=2.0, pixel_gain_sigma=0.05)
    flat = np.full((80, 96), 104, np.uint8)  # 100 DN above the black level of 4
    a = apply_digital_effects(flat, eff, "c0").astype(float)
    b = apply_digital_effects(flat, eff, "c0").astype(float)
    np.testing.assert_array_equal(a, b)
    col_spread = a.mean(axis=0).std()
    # 2 DN of column offsets + 5 % of 100 DN gain averaged over 80 rows: about 2 DN.
    assert 1.3 < col_spread < 2.8
    within = (a - a.mean(axis=0)).std()
    assert 4.0 < within < 6.0  # the per-pixel gain: 5 % of 100 DN


def _marker_image(radius_px=4.0, peak_e=6000.0):
    sensor = Sensor(marker_peak_e=peak_e)
    return render_view(CAM, marker_at(CAM, 47.3, 39.6, radius_px), np.random.default_rng(3),
                       sensor=sensor)


@pytest.mark.parametrize("eff,max_rms,max_shift", [
    (CameraEffects(compression="jpeg", quality=75), 3.0, 0.1),
    (CameraEffects(compression="jpeg", quality=50, chroma=True), 4.0, 0.1),
    (CameraEffects(compression="mpeg4"), 5.0, 0.1),
])
def test_compression_is_bounded_and_keeps_the_centre(eff, max_rms, max_shift):
    img, truth = _marker_image()
    out = apply_digital_effects(img, eff, "c0")
    assert out.dtype == np.uint8 and out.shape == img.shape
    d = out.astype(float) - img
    assert 0.3 < np.sqrt(np.mean(d**2)) < max_rms  # lossy, not ruinous
    c0, c1 = centroid(img, 12.0), centroid(out, 12.0)
    assert np.hypot(*(c1 - c0)) < max_shift
    t = truth.iloc[0]
    assert np.hypot(c1[0] - t.x_ellipse, c1[1] - t.y_ellipse) < 0.15


def test_chroma_subsampling_shows_in_the_grey_image():
    img, _ = _marker_image(2.0)
    plain = apply_digital_effects(img, CameraEffects(compression="jpeg", quality=90), "c0")
    chroma = apply_digital_effects(img, CameraEffects(compression="jpeg", quality=90, chroma=True), "c0")
    assert np.abs(chroma.astype(int) - plain).max() >= 3


def test_compression_refuses_more_than_8_bits():
    with pytest.raises(SceneError, match="takes 8-bit images"):
        apply_digital_effects(np.zeros((8, 8), np.uint16), CameraEffects(compression="jpeg"))


# ---------------------------------------------------------------------- light
def test_vignetting_keeps_the_centre_and_darkens_the_corners():
    v = vignetting_map((81, 101), 0.5)
    assert v[40, 50] == pytest.approx(1.0)
    for r, c in ((0, 0), (0, 100), (80, 0), (80, 100)):
        assert v[r, c] == pytest.approx(0.5)
    assert np.all(np.diff(v[40, 50:]) < 0)  # falls off monotonically
    sensor = Sensor(background_e=10.0)
    sig, _ = apply_light_effects(np.full((81, 101), 1000.0), CameraEffects(vignetting_corner=0.5),
                                 np.random.default_rng(0), sensor)
    # All light, background included, is dimmed: total at a corner = half of 1010 e.
    assert sig[40, 50] + 10 == pytest.approx(1010.0)
    assert sig[0, 0] + 10 == pytest.approx(505.0)


def test_background_ramp_rises_across_the_image():
    sig, _ = apply_light_effects(np.zeros((20, 50)), CameraEffects(background_ramp_e=300.0),
                                 np.random.default_rng(0))
    assert sig[:, 0].max() == pytest.approx(0.0) and sig[:, -1].min() == pytest.approx(300.0)
    img, _ = render_view(CAM, SceneFrame(positions=np.zeros((0, 3)), radius_m=0.01),
                         np.random.default_rng(0), effects=CameraEffects(background_ramp_e=400.0))
    # 400 e at a gain of 251/10000 DN/e: 10 DN more on the right than on the left.
    assert img[:, -4:].mean() - img[:, :4].mean() == pytest.approx(400 * 0.0251, abs=1.0)


def test_motion_blur_elongates_along_the_velocity():
    optics = Optics(psf_sigma_px=0.6)
    fr = marker_at(CAM, 40.2, 38.7, 3.0)
    s = render_signal(CAM, fr, optics)
    still = s.dense()
    dx, dy = 8.0, 6.0  # 10 px along (0.8, 0.6)
    moved, truth = apply_light_effects(still, CameraEffects(motion_blur_px=(dx, dy)),
                                       np.random.default_rng(0), truth=s.truth)
    assert moved.sum() == pytest.approx(still.sum(), rel=1e-6)
    cx0, cy0, *_ = moments(still)
    cx1, cy1, *_ = moments(moved)
    assert np.hypot(cx1 - cx0, cy1 - cy0) < 0.02  # centred on the mid-exposure place
    # Variance along the velocity grows by L^2 / 12, across it not at all.
    w = np.asarray(moved)
    yy, xx = np.indices(w.shape)
    u = ((xx - cx1) * 0.8 + (yy - cy1) * 0.6)
    v = (-(xx - cx1) * 0.6 + (yy - cy1) * 0.8)
    w0 = still
    u0 = ((xx - cx0) * 0.8 + (yy - cy0) * 0.6)
    v0 = (-(xx - cx0) * 0.6 + (yy - cy0) * 0.8)
    var = lambda ww, a: (ww * a**2).sum() / ww.sum()  # noqa: E731
    assert var(w, u) - var(w0, u0) == pytest.approx(100 / 12, rel=0.03)
    assert var(w, v) == pytest.approx(var(w0, v0), rel=0.02)
    assert truth.peak_e.iloc[0] < 0.7 * s.truth.peak_e.iloc[0]  # the smear lowers the peak


def test_halo_and_streak_keep_the_light_and_spread_it():
    s = render_signal(CAM, marker_at(CAM, 48.0, 40.0, 3.0))
    still = s.dense()
    eff = CameraEffects(halo_fraction=0.1, halo_sigma_px=6.0, streak_fraction=0.1,
                        streak_length_px=12.0, streak_angle_deg=0.0)
    out, _ = apply_light_effects(still, eff, np.random.default_rng(0))
    assert out.sum() == pytest.approx(still.sum(), rel=1e-3)
    assert out[40, 60] > 1e-3 * still.max() > still[40, 60]  # light 12 px away, where none was
    assert out[40, 56] > 3 * out[40, 40]  # the tail points along +x
    cx, cy = centroid(out)
    assert cx > centroid(still)[0] + 0.3  # a one-sided tail pulls the centroid
    assert cy == pytest.approx(centroid(still)[1], abs=0.02)


@pytest.mark.parametrize("profile", ["disc", "gaussian"])
def test_reflections_are_saturated_and_in_the_truth(profile):
    eff = CameraEffects(reflections_per_view=3, reflection_radius_px=(2.0, 8.0),
                        reflection_profile=profile)
    fr = marker_at(CAM, 48.0, 40.0, 3.0)
    img, truth = render_view(CAM, fr, np.random.default_rng(4), effects=eff)
    spur = truth[truth.kind == "spurious"]
    assert len(truth) == 4 and len(spur) == 3 and (truth.kind == "marker").sum() == 1
    assert np.all(spur.marker == -1)
    assert np.all((spur.semi_major_px >= 2.0) & (spur.semi_major_px <= 8.0))
    assert spur.saturated.all()
    for x, y in zip(spur.x_ellipse, spur.y_ellipse):
        assert img[int(round(y)), int(round(x))] == 255


def test_dark_frame_has_no_light_and_no_truth():
    sensor = Sensor(bit_depth=12)
    fr = SceneFrame(positions=[[0.0, 0.0, 1.0]], radius_m=0.0125)
    img, truth = render_view(CAM, fr, np.random.default_rng(0), sensor=sensor,
                             extras=Extras(spurious_per_view=3.0), effects=CameraEffects(dark=True))
    assert len(truth) == 0
    # Background and noise only: black 4 DN + 10 e at 0.41 DN/e, read noise 8 e (3.3 DN).
    g = sensor.gain_dn_per_e
    assert img.mean() == pytest.approx(4 + 10 * g, abs=0.3)
    assert img.std() == pytest.approx(g * np.sqrt(8**2 + 10), rel=0.1)
    assert img.max() < 4 + 10 * g + 7 * g * np.sqrt(74)


def test_far_markers_have_the_radius_asked_for():
    fr = far_markers(CAM, [1.5, 2.5], [[30.2, 20.7], [60.5, 50.1]])
    t = render_signal(CAM, fr).truth
    np.testing.assert_allclose(t.semi_minor_px, [1.5, 2.5], rtol=1e-3)
    np.testing.assert_allclose(t[["x_ellipse", "y_ellipse"]], [[30.2, 20.7], [60.5, 50.1]], atol=0.02)
    with pytest.raises(SceneError, match="radius_px must be positive"):
        far_markers(CAM, [0.0], [[1, 1]])


def test_apply_effects_on_a_finished_image():
    img, truth = _marker_image(4.0, peak_e=30_000.0)
    out, t = apply_effects(img, CameraEffects(clip_dn8=240.0, reflections_per_view=1,
                                              reflection_radius_px=(3.0, 3.0)),
                           np.random.default_rng(0), truth)
    assert out.max() == 240 and len(t) == 2 and t.kind.iloc[1] == "spurious"
    yy, xx = np.indices(img.shape)
    far = np.ones(img.shape, bool)
    for x, y in zip(t.x_ellipse, t.y_ellipse):
        far &= np.hypot(xx - x, yy - y) > 10
    np.testing.assert_array_equal(out[far], img[far])  # background untouched (no noise redrawn)


def test_simulated_take_with_effects(tmp_path):
    from datasets.simulate import simulate

    eff = CameraEffects(clip_dn8=240.0, reflections_per_view=1, reflection_radius_px=(4.0, 4.0))
    take = simulate("study", tmp_path / "t", frames=1, seed=2, progress=False, workers=1, effects=eff)
    plain = simulate("study", tmp_path / "p", frames=1, seed=2, progress=False, workers=1)
    assert take.manifest["params"]["camera_effects"]["clip_dn8"] == 240.0
    img, ref = take.image(take.cameras[0], 0), plain.image(plain.cameras[0], 0)
    assert img.max() == 240 and ref.max() == 255
    spur = take.truth2d[take.truth2d.kind == "spurious"]
    assert len(spur) == len(take) * len(take.cameras)  # one reflection a view
    assert (take.truth2d.kind == "marker").sum() == (plain.truth2d.kind == "marker").sum()
