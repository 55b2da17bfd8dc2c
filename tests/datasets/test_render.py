"""The renderer against geometry and physics with known answers."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import Camera
from calib.camera import undistort_normalized
from datasets.geometry import RectOccluder, SceneFrame
from datasets.raycast import _subpixel_normalized
from datasets.render import Optics, render_signal, render_view
from datasets.sensor import Sensor
from datasets.silhouette import perspective_offset_px, silhouette_boundary, silhouette_ellipse

# A camera at the origin looking along +z (world = camera frame), no distortion.
CAM0 = Camera.look_at("c0", (1280, 1024), 1000.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
UNIFORM = Optics(psf_sigma_px=0.0, limb_exponent=0.0)


def centroid(img):
    y, x = np.indices(img.shape)
    return np.array([(img * x).sum(), (img * y).sum()]) / img.sum()


def test_camera_frame_is_world_frame():
    np.testing.assert_allclose(CAM0.R, np.eye(3), atol=1e-15)


@pytest.mark.parametrize("pos,R", [((0.31, 0.17, 1.0), 0.04), ((-0.42, 0.28, 1.2), 0.04),
                                   ((0.3107, 0.1713, 2.0), 0.004), ((-0.211, 0.137, 2.0), 0.0025)])
def test_centroid_converges_on_silhouette_ellipse_centre(pos, R):
    # Noise-free, unblurred, uniformly bright, no distortion.
    fr = SceneFrame(positions=[pos], radius_m=R)
    light, image = [], []
    for n in (2, 4, 16):
        s = render_signal(CAM0, fr, Optics(samples=n, psf_sigma_px=0, limb_exponent=0))
        t = s.truth.iloc[0]
        light.append(np.hypot(t.x_light - t.x_ellipse, t.y_light - t.y_ellipse))
        image.append(centroid(s.dense()))
    # The ellipse centre is not the projected centre: the offset is resolved.
    assert np.hypot(t.x_ellipse - t.x_proj, t.y_ellipse - t.y_proj) > 1e-4
    # The light's centroid converges on it...
    assert light[2] < 2e-6 and light[2] < light[0]
    # ...and so does the pixel image's, as far as pixel binning allows: the grey
    # centroid of pixel areas is not the area centroid (a real sensor's bias,
    # ~1e-2 px at 2 px radius, ~1e-5 px at 40 px).
    binning_limit = 1e-2 if t.semi_minor_px < 3 else 2e-4
    assert np.hypot(*(image[2] - [t.x_ellipse, t.y_ellipse])) < binning_limit
    assert np.hypot(*(image[1] - image[2])) < 2e-3


def test_rim_coverage_is_exact_for_a_straight_edge():
    from datasets.raycast import _cell_coverage

    # A unit square cut by a line at 30 degrees, at many offsets: compare with
    # brute-force sampling of the square.
    th = np.radians(30.0)
    a, b = np.abs(np.cos(th)), np.abs(np.sin(th))
    g = (np.arange(400) + 0.5) / 400 - 0.5
    X, Y = np.meshgrid(g, g)
    for d in (-0.7, -0.5, -0.2, 0.0, 0.1, 0.45, 0.69):
        brute = np.mean(np.cos(th) * X + np.sin(th) * Y < d)
        assert _cell_coverage(np.array(d), np.array(a), np.array(b)) == pytest.approx(brute, abs=2e-3)


@pytest.mark.parametrize("pos,R", [((0.3, 0.2, 1.0), 0.05), ((-1.0, 0.4, 2.0), 0.0125),
                                   ((0.0, 0.0, 3.0), 0.02), ((2.0, -1.5, 2.5), 0.2)])
def test_perspective_offset_matches_analytic(pos, R):
    K = CAM0.K
    C = np.array([pos])
    ell = silhouette_ellipse(K, C, R)
    proj = CAM0.project(C)[0]
    r_p = np.hypot(*(proj - K[:2, 2]))
    expected = perspective_offset_px(r_p, C[0, 2], R)
    radial = (proj - K[:2, 2]) / r_p if r_p > 0 else np.zeros(2)
    np.testing.assert_allclose(ell.center[0] - proj, expected * radial, atol=1e-9)


def test_ellipse_boundary_lies_on_conic_and_axes_match():
    C = np.array([[0.6, -0.3, 1.5], [0.0, 0.0, 2.0]])
    R = np.array([0.1, 0.05])
    ell = silhouette_ellipse(CAM0.K, C, R)
    bnd = silhouette_boundary(C, R, 48)  # normalised
    px = bnd * 1000.0 + CAM0.K[:2, 2]
    h = np.concatenate([px, np.ones(px.shape[:2] + (1,))], axis=2)
    vals = np.einsum("nsi,nij,nsj->ns", h, ell.conic, h)
    scale = np.abs(ell.conic).max(axis=(1, 2))[:, None]
    assert np.abs(vals / scale).max() < 1e-9
    # Farthest and nearest boundary points from the centre give the semi-axes.
    r = np.linalg.norm(px - ell.center[:, None, :], axis=2)
    np.testing.assert_allclose(r.max(axis=1), ell.semi_axes[:, 0], rtol=2e-3)
    np.testing.assert_allclose(r.min(axis=1), ell.semi_axes[:, 1], rtol=2e-3)
    # On-axis sphere: a circle of radius f * tan(beta).
    beta = np.arcsin(0.05 / 2.0)
    np.testing.assert_allclose(ell.semi_axes[1], 1000 * np.tan(beta), rtol=1e-12)


def test_half_tape_facing_sideways_hides_half_the_disc():
    c = np.array([0.1, 0.05, 2.0])
    # Tape boundary plane contains the line of sight: exactly half hidden by symmetry.
    side = np.cross(c, [0.0, 1.0, 0.0])
    fr = SceneFrame(positions=[c], radius_m=0.03, tape_axis=[side / np.linalg.norm(side)])
    t = render_signal(CAM0, fr, Optics(samples=8, psf_sigma_px=0)).truth.iloc[0]
    assert t.taped_fraction == pytest.approx(0.5, abs=2e-3)
    assert t.visible_fraction == pytest.approx(0.5, abs=2e-3)
    assert t.occluded


@pytest.mark.parametrize("phi_deg", [30.0, 60.0, 120.0])
def test_tape_fraction_follows_orthographic_law_for_a_far_marker(phi_deg):
    # Tape axis at angle phi to the direction towards the camera: the hidden
    # part of the disc is (1 + cos phi) / 2 when the sphere is small and far.
    c = np.array([0.0, 0.0, 20.0])
    phi = np.radians(phi_deg)
    axis = np.array([np.sin(phi), 0.0, -np.cos(phi)])  # -z points to the camera
    fr = SceneFrame(positions=[c], radius_m=0.2, tape_axis=[axis])
    t = render_signal(CAM0, fr, Optics(samples=8, psf_sigma_px=0)).truth.iloc[0]
    assert t.taped_fraction == pytest.approx((1 + np.cos(phi)) / 2, abs=0.01)


def test_lambertian_shading_mean_is_two_thirds_of_the_peak():
    c = np.array([0.0, 0.0, 20.0])
    R = 0.25
    sensor = Sensor(marker_peak_e=1000.0, reference_distance_m=20.0)
    lam = render_signal(CAM0, SceneFrame(positions=[c], radius_m=R),
                        Optics(samples=8, psf_sigma_px=0), sensor)
    flat = render_signal(CAM0, SceneFrame(positions=[c], radius_m=R), UNIFORM, sensor)
    # Orthographic limit: the mean of cos(theta) over the disc is 2/3.
    assert lam.electrons.sum() / flat.electrons.sum() == pytest.approx(2 / 3, abs=2e-3)
    assert flat.dense().max() == pytest.approx(1000.0)


def test_exposure_falls_with_distance_squared():
    sensor = Sensor(marker_peak_e=1000.0, reference_distance_m=2.0)
    near = render_signal(CAM0, SceneFrame(positions=[(0, 0, 2.0)], radius_m=0.05), UNIFORM, sensor)
    far = render_signal(CAM0, SceneFrame(positions=[(0, 0, 4.0)], radius_m=0.05), UNIFORM, sensor)
    assert near.dense().max() == pytest.approx(1000.0)
    assert far.dense().max() == pytest.approx(250.0)
    # Total light: area / 4 and brightness / 4.
    assert far.electrons.sum() / near.electrons.sum() == pytest.approx(1 / 16, rel=0.01)


def test_subpixel_rays_honour_distortion():
    cam = Camera.look_at("d", (1280, 1024), 1100.0, (4, 0, 2.6), (0, 0, 1),
                         dist=(-0.08, 0.03, 4e-4, -3e-4, 0.002))
    px = np.array([3.0, 640.0, 1270.0, 100.0])
    py = np.array([5.0, 512.0, 1000.0, 900.0])
    n = 4
    approx, _ = _subpixel_normalized(cam, px, py, n)
    o = (np.arange(n) + 0.5) / n - 0.5
    ox, oy = np.meshgrid(o, o)
    sub = np.stack([px[:, None] + ox.ravel(), py[:, None] + oy.ravel()], axis=-1).reshape(-1, 2)
    exact = cam.pixels_to_normalized(sub).reshape(approx.shape)
    err_px = np.abs(approx - exact).max() * 1100.0
    assert err_px < 1e-4
    # Sanity: the map is really non-trivial here.
    lin = (sub - cam.K[:2, 2]) / 1100.0
    assert np.abs(undistort_normalized(lin, cam.dist) - lin).max() * 1100 > 5


def test_distorted_render_centroid_is_near_the_distorted_ellipse_centre():
    cam = Camera.look_at("d", (1280, 1024), 1100.0, (0, 0, 0), (0, 0, 1), up=(0, -1, 0),
                         dist=(-0.08, 0.03, 0, 0, 0))
    fr = SceneFrame(positions=[(0.35, 0.25, 1.0)], radius_m=0.01)
    s = render_signal(cam, fr, Optics(samples=12, psf_sigma_px=0, limb_exponent=0))
    t = s.truth.iloc[0]
    c = centroid(s.dense())
    undistorted = cam.project(np.array([[0.35, 0.25, 1.0]]))[0]
    # Under distortion the silhouette is no longer an ellipse: its light
    # centroid departs from the distorted ellipse centre by a second-order
    # amount (here an 11 px radius marker 470 px off-centre, k1 = -0.08).
    assert np.hypot(*(c - [t.x_ellipse, t.y_ellipse])) < 0.03
    assert np.hypot(*(undistorted - [t.x_proj, t.y_proj])) < 1e-9


def test_rect_occluder_hides_half_and_markers_hide_each_other():
    c = np.array([0.0, 0.0, 2.0])
    # A board at z = 1 covering x > 0 (in the camera frame) hides half the disc.
    board = RectOccluder(center=(0.5, 0.0, 1.0), half_u=(0.5, 0, 0), half_v=(0, 0.5, 0))
    fr = SceneFrame(positions=[c], radius_m=0.03, occluders=(board,))
    t = render_signal(CAM0, fr, Optics(samples=8, psf_sigma_px=0)).truth.iloc[0]
    assert t.blocked_fraction == pytest.approx(0.5, abs=3e-3)
    # Two markers in line: the far one is hidden, the near one untouched.
    fr2 = SceneFrame(positions=[(0, 0, 1.0), (0.0, 0.0, 2.0)], radius_m=[0.02, 0.02])
    tt = render_signal(CAM0, fr2, Optics(samples=4, psf_sigma_px=0)).truth
    assert tt.visible_fraction.iloc[0] == 1.0 and not tt.occluded.iloc[0]
    assert tt.visible_fraction.iloc[1] == 0.0


def test_close_marker_saturates_and_far_marker_does_not():
    sensor = Sensor(bit_depth=8, marker_peak_e=15_000.0, reference_distance_m=3.0)
    rng = np.random.default_rng(0)
    img, t = render_view(CAM0, SceneFrame(positions=[(0, 0, 3.0), (0.5, 0, 6.0)], radius_m=0.0125),
                         rng, sensor=sensor)
    assert img.dtype == np.uint8
    assert img.max() == 255
    assert t.saturated.tolist() == [True, False]
    assert t.peak_dn.iloc[1] < 200


def test_same_seed_same_image_and_bit_depths():
    fr = SceneFrame(positions=[(0.1, 0.0, 2.0), (-0.2, 0.1, 3.0)], radius_m=0.0125)
    a, _ = render_view(CAM0, fr, np.random.default_rng(7))
    b, _ = render_view(CAM0, fr, np.random.default_rng(7))
    c, _ = render_view(CAM0, fr, np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    img12, _ = render_view(CAM0, fr, np.random.default_rng(7), sensor=Sensor(bit_depth=12))
    assert img12.dtype == np.uint16 and img12.max() > 255 and img12.max() <= 4095


def test_background_noise_follows_the_sensor_law():
    sensor = Sensor(bit_depth=12, read_noise_e=30.0, background_e=400.0, black_level_dn=20.0)
    img, _ = render_view(CAM0, SceneFrame(positions=np.zeros((0, 3)), radius_m=0.01),
                         np.random.default_rng(1), sensor=sensor)
    g = sensor.gain_dn_per_e
    assert img.mean() == pytest.approx(20.0 + g * 400.0, abs=0.05)
    expected_var = g**2 * (400.0 + 30.0**2) + 1 / 12
    assert img.astype(float).var() == pytest.approx(expected_var, rel=0.02)


def test_marker_signal_is_poisson_in_the_roi():
    sensor = Sensor(bit_depth=16, full_well_e=65535.0, read_noise_e=0.0, background_e=0.0,
                    black_level_dn=0.0, marker_peak_e=900.0, reference_distance_m=2.0)
    fr = SceneFrame(positions=[(0, 0, 2.0)], radius_m=0.05)
    sig = render_signal(CAM0, fr, UNIFORM, sensor)
    inner = np.isclose(sig.dense(), 900.0)
    assert inner.sum() > 500
    samples = np.stack([render_view(CAM0, fr, np.random.default_rng(s), UNIFORM, sensor)[0][inner]
                        for s in range(3)]).astype(float)
    assert samples.mean() == pytest.approx(900.0, rel=0.01)
    assert samples.var() == pytest.approx(900.0, rel=0.08)


def test_occluders_treat_each_marker_alike_alone_or_together():
    from datasets.geometry import CylinderOccluder, DiscOccluder

    rng = np.random.default_rng(4)
    pos = np.column_stack([rng.uniform(-0.4, 0.4, 12), rng.uniform(-0.3, 0.3, 12),
                           rng.uniform(2.0, 3.0, 12)])
    occ = (CylinderOccluder((-0.5, 0.0, 1.5), (0.5, 0.05, 1.5), 0.03),
           DiscOccluder((0.1, 0.1, 1.2), (0, 0, 1), 0.08))
    together = render_signal(CAM0, SceneFrame(positions=pos, radius_m=0.02, occluders=occ),
                             Optics(samples=4, psf_sigma_px=0)).truth
    alone = [render_signal(CAM0, SceneFrame(positions=pos[k:k + 1], radius_m=0.02, occluders=occ),
                           Optics(samples=4, psf_sigma_px=0)).truth.blocked_fraction.iloc[0]
             for k in range(len(pos))]
    np.testing.assert_allclose(together.blocked_fraction, alone)
    assert 0 < np.count_nonzero(together.blocked_fraction) < len(pos)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 12), bits=st.sampled_from([8, 10, 12]),
       samples=st.integers(1, 5), sigma=st.floats(0.0, 1.5))
def test_random_scenes_render_without_surprises(seed, n, bits, samples, sigma):
    """Markers anywhere (behind, at the border, overlapping, inside occluders): no crash, sane truth."""
    from datasets.geometry import CylinderOccluder, DiscOccluder
    from datasets.render import Extras

    rng = np.random.default_rng(seed)
    cam = Camera.look_at("r", (320, 240), 300.0, (3, 0, 2), (0, 0, 1), dist=(-0.1, 0.02, 0, 0, 0))
    pos = rng.uniform(-3, 3, (n, 3))
    axis = np.where(rng.random((n, 1)) < 0.5, rng.standard_normal((n, 3)), 0.0)
    occ = (CylinderOccluder(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3) + 0.1, 0.05),
           DiscOccluder(rng.uniform(-1, 1, 3), rng.standard_normal(3) + 1e-3, 0.2))
    fr = SceneFrame(positions=pos, radius_m=rng.uniform(0.005, 0.2, n), tape_axis=axis,
                    tape_cos=rng.uniform(-0.5, 0.5, n), occluders=occ)
    img, t = render_view(cam, fr, rng, Optics(samples=samples, psf_sigma_px=sigma),
                         Sensor(bit_depth=bits), Extras(spurious_per_view=1.0, clutter_patches=1))
    assert img.shape == (240, 320) and img.dtype == (np.uint8 if bits == 8 else np.uint16)
    assert img.max() <= 2**bits - 1
    mk = t[t.kind == "marker"]
    assert mk.marker.is_unique and set(mk.marker) <= set(range(n))
    for col in ("visible_fraction", "taped_fraction", "blocked_fraction"):
        assert mk[col].dropna().between(0, 1 + 1e-12).all()
    total = mk.visible_fraction + mk.taped_fraction + mk.blocked_fraction
    assert np.allclose(total.dropna(), 1.0)
    assert np.all(np.isfinite(mk[["x_proj", "y_proj", "x_ellipse", "y_ellipse"]].to_numpy()))
    # Every rendered marker is in front of the camera.
    assert (mk.depth_m > 0).all()


def test_occluder_prefilter_loses_nothing():
    """Blocked fractions equal those of testing every ray against every occluder."""
    from dataclasses import dataclass

    from datasets.geometry import CylinderOccluder, DiscOccluder, RectOccluder, SphereOccluder

    @dataclass(frozen=True)
    class Everywhere:  # same occluder, but a bounding capsule that admits every ray
        inner: object

        def hit_distance(self, origin, dirs):
            return self.inner.hit_distance(origin, dirs)

        def bounding_capsule(self):
            return np.zeros(3), np.zeros(3), 1e9

    rng = np.random.default_rng(11)
    cam = Camera.look_at("o", (640, 480), 500.0, (3.0, 0.5, 2.0), (0, 0, 1))
    pos = rng.uniform(-0.5, 0.5, (40, 3)) + [0, 0, 1]
    occ = (CylinderOccluder((1.5, -0.6, 1.2), (1.5, 0.6, 1.0), 0.04),
           SphereOccluder((1.0, 0.1, 1.1), 0.2),
           DiscOccluder((2.0, 0.2, 0.9), (1, 0, 0.2), 0.15),
           RectOccluder((1.2, -0.2, 0.8), (0, 0.3, 0), (0, 0, 0.05)))
    a = render_signal(cam, SceneFrame(positions=pos, radius_m=0.0125, occluders=occ)).truth
    b = render_signal(cam, SceneFrame(positions=pos, radius_m=0.0125,
                                      occluders=tuple(Everywhere(o) for o in occ))).truth
    np.testing.assert_array_equal(a.blocked_fraction, b.blocked_fraction)
    assert (a.blocked_fraction > 0).sum() >= 5


def test_edge_refinement_sharpens_taped_and_occluded_markers():
    """Pixels crossed by tape or occluder edges are cast again with more rays."""
    from datasets.geometry import CylinderOccluder

    cam = Camera.look_at("e", (640, 480), 900.0, (3.0, 0.0, 1.0), (0, 0, 1))
    rng = np.random.default_rng(2)
    errs = {1: [], 4: []}
    for _ in range(8):
        p = np.array([0.0, *rng.uniform(-0.3, 0.3, 2)]) + [0, 0, 1]
        ax = np.array([0.0, *rng.standard_normal(2)])
        rod = CylinderOccluder(p + [1.0, 0.004, -0.2], p + [1.0, 0.004, 0.2], 0.002)
        for fr in (SceneFrame(positions=[p], radius_m=0.01, tape_axis=[ax / np.linalg.norm(ax)]),
                   SceneFrame(positions=[p], radius_m=0.01, occluders=(rod,))):
            ref = centroid(render_signal(cam, fr, Optics(samples=32, psf_sigma_px=0, refine=4)).dense())
            for r in (1, 4):
                s = render_signal(cam, fr, Optics(samples=4, psf_sigma_px=0, refine=r))
                errs[r].append(np.hypot(*(centroid(s.dense()) - ref)))
    rms = {r: np.sqrt(np.mean(np.square(v))) for r, v in errs.items()}
    assert rms[4] < 0.7 * rms[1]
    assert rms[4] < 0.006


@pytest.mark.parametrize("sigma", [0.6, 1.0])
def test_blur_acts_before_the_pixels_integrate(sigma):
    """The PSF spreads each ray cell's light and the pixels integrate it: the image's grey
    centroid then equals the light centroid (no pixel-grid error), and light is conserved."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 2.0)
        fr = SceneFrame(positions=[p], radius_m=0.005)  # about 2.5 px radius
        blurred = render_signal(CAM0, fr, Optics(psf_sigma_px=sigma))
        sharp = render_signal(CAM0, fr, Optics(psf_sigma_px=0.0))
        t = blurred.truth.iloc[0]
        assert np.hypot(*(centroid(blurred.dense()) - [t.x_light, t.y_light])) < 2e-5
        assert blurred.electrons.sum() == pytest.approx(sharp.electrons.sum(), rel=1e-4)
        # The unblurred image keeps the pixel-binning offset the blur removes.
        assert np.hypot(*(centroid(sharp.dense()) - [t.x_light, t.y_light])) > 1e-4
