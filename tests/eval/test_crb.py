"""The Cramér-Rao bound: the Fisher machinery against the analytic bound, and rendered markers."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.special import ndtr

from calib.camera import Camera
from datasets.crb_images import crb_images
from datasets.geometry import SceneFrame
from datasets.sensor import Sensor
from eval.crb import CRBInputError, centre_crb, fisher_information, image_crb, pixel_variance_dn2

CAM = Camera.look_at("c", (160, 120), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
MARKER = SceneFrame(positions=[[0.0123, 0.0071, 1.0]], radius_m=0.005)  # 4 px radius, off-grid


def _gaussian_image(x0, y0, s, n_photons, size=41):
    """Pixel-integrated Gaussian spot: (size, size) expected photons per pixel."""
    c = np.arange(size, dtype=float)
    gx = ndtr((c + 0.5 - x0) / s) - ndtr((c - 0.5 - x0) / s)
    gy = ndtr((c + 0.5 - y0) / s) - ndtr((c - 0.5 - y0) / s)
    return n_photons * np.outer(gy, gx)


@pytest.mark.parametrize("s", [1.0, 2.0, 3.0])
def test_fisher_of_a_gaussian_spot_gives_the_analytic_bound(s):
    # Pure Poisson noise, N photons, width s: sigma_x = s / sqrt(N) (plus pixelation: s^2 + 1/12).
    n, h = 1e5, 1e-4
    x0, y0 = 20.3, 19.8
    mu = _gaussian_image(x0, y0, s, n)
    d = np.stack([
        (_gaussian_image(x0 + h, y0, s, n) - _gaussian_image(x0 - h, y0, s, n)) / (2 * h),
        (_gaussian_image(x0, y0 + h, s, n) - _gaussian_image(x0, y0 - h, s, n)) / (2 * h),
        mu / n,                                                  # total flux
        (_gaussian_image(x0, y0, s + h, n) - _gaussian_image(x0, y0, s - h, n)) / (2 * h),
    ]).reshape(4, -1)
    F = fisher_information(d, np.maximum(mu.ravel(), 1e-300))
    cov = np.linalg.inv(F)
    analytic = s / np.sqrt(n)
    assert np.sqrt(cov[0, 0]) == pytest.approx(analytic, rel=0.10)
    assert np.sqrt(cov[1, 1]) == pytest.approx(analytic, rel=0.10)
    assert np.sqrt(cov[0, 0]) == pytest.approx(np.sqrt(s * s + 1 / 12) / np.sqrt(n), rel=0.01)



def test_image_crb_of_arrays_gives_the_analytic_bound():
    # Shot noise only (gain 1, no background or read noise): sigma_x = sqrt(s^2 + 1/12) / sqrt(N).
    n, s, h, x0, y0 = 1e5, 1.5, 1e-4, 20.3, 19.8
    mu = _gaussian_image(x0, y0, s, n)
    d = np.stack([
        (_gaussian_image(x0 + h, y0, s, n) - _gaussian_image(x0 - h, y0, s, n)) / (2 * h),
        (_gaussian_image(x0, y0 + h, s, n) - _gaussian_image(x0, y0 - h, s, n)) / (2 * h),
        mu / n,
    ]).reshape(3, -1)
    shot = SimpleNamespace(gain_dn_per_e=1.0, background_e=0.0, read_noise_e=0.0)
    b = image_crb(mu.ravel(), d, shot, params=("x", "y", "flux"))
    assert b.sigma_x == pytest.approx(np.sqrt(s * s + 1 / 12) / np.sqrt(n), rel=0.01)
    assert b.sigma == pytest.approx(b.sigma_x, rel=0.01) and b.n_pixels == mu.size and b.n_saturated == 0
    core = (mu > 0.5 * mu.max()).ravel()
    clipped = image_crb(mu.ravel(), d, shot, saturated=core, params=("x", "y", "flux"))
    assert clipped.n_saturated == core.sum() and clipped.sigma > 1.05 * b.sigma  # the core told most
    with pytest.raises(CRBInputError, match="saturated"):
        image_crb(mu.ravel(), d, shot, saturated=np.ones(mu.size, bool), params=("x", "y", "flux"))
    with pytest.raises(CRBInputError, match="derivatives"):
        image_crb(mu.ravel(), d[:2], shot, params=("x", "y", "flux"))


def test_centre_crb_is_the_bound_of_the_simulators_images_as_before():
    """The bound of the rendered marker: the same numbers as when eval rendered them itself."""
    sensor = Sensor(bit_depth=12, marker_peak_e=230.0)
    b = centre_crb(CAM, MARKER, 0, sensor=sensor)
    img = crb_images(CAM, MARKER, 0, sensor=sensor)
    again = image_crb(img.signal_e, img.derivatives, sensor, img.saturated)
    assert (b.sigma_x, b.sigma_y, b.n_pixels) == (again.sigma_x, again.sigma_y, again.n_pixels)
    np.testing.assert_array_equal(b.fisher, again.fisher)
    # Values of centre_crb before the rendering moved to datasets.crb_images.
    assert b.sigma_x == pytest.approx(0.005293566341757762, rel=1e-9)
    assert b.sigma_y == pytest.approx(0.005373451238258051, rel=1e-9)
    assert b.step_change == pytest.approx(0.0015252748012408723, rel=1e-6)
    assert b.n_pixels == 286

def test_fisher_information_validates_and_ignores_infinite_variance():
    d = np.array([[1.0, 2.0, 3.0]])
    assert fisher_information(d, np.array([1.0, 4.0, np.inf]))[0, 0] == pytest.approx(2.0)
    with pytest.raises(CRBInputError, match="variance"):
        fisher_information(d, np.ones(2))
    with pytest.raises(CRBInputError, match="derivatives"):
        fisher_information(np.ones(3), np.ones(3))
    with pytest.raises(CRBInputError, match="positive"):
        fisher_information(d, np.array([1.0, 0.0, 1.0]))


def test_pixel_variance_is_shot_read_and_rounding():
    s = Sensor(bit_depth=12)
    g = s.gain_dn_per_e
    v = pixel_variance_dn2(np.array([0.0, 1000.0]), s)
    assert v[1] - v[0] == pytest.approx(g * g * 1000)
    assert v[0] == pytest.approx(g * g * (s.background_e + s.read_noise_e**2) + 1 / 12)


def test_bound_scales_as_one_over_root_brightness():
    # Near-pure shot noise (little read noise and background, no saturation): 4x light, 1/2 the bound.
    quiet = dict(bit_depth=16, full_well_e=200_000.0, read_noise_e=0.5, background_e=0.5)
    b1 = centre_crb(CAM, MARKER, 0, sensor=Sensor(marker_peak_e=200.0, **quiet), check_step=False)
    b4 = centre_crb(CAM, MARKER, 0, sensor=Sensor(marker_peak_e=800.0, **quiet), check_step=False)
    assert b1.n_saturated == b4.n_saturated == 0
    assert b1.sigma / b4.sigma == pytest.approx(2.0, rel=0.05)


def test_bright_marker_bound_is_small_and_its_derivatives_converged():
    sensor = Sensor(bit_depth=12, marker_peak_e=230.0)  # peak ~1460 DN
    b = centre_crb(CAM, MARKER, 0, sensor=sensor)
    assert 0 < b.sigma < 0.1
    assert b.sigma == pytest.approx(np.sqrt((b.sigma_x**2 + b.sigma_y**2) / 2))
    assert b.sigma_x == pytest.approx(b.sigma_y, rel=0.1)  # a round marker
    assert b.step_change < 0.02
    assert b.params == ("x", "y", "amplitude", "background", "radius")
    assert b.fisher.shape == (5, 5)
    assert np.allclose(b.fisher, b.fisher.T)
    assert b.n_saturated == 0 and b.n_pixels > 100


def test_saturated_pixels_carry_no_information():
    # The same gain and light, 12 bits (saturated core) versus 16 bits (nothing saturates).
    s12 = Sensor(bit_depth=12, marker_peak_e=1500.0)
    s16 = Sensor(bit_depth=16, marker_peak_e=1500.0,
                 full_well_e=(2**16 - 1 - 4.0) / s12.gain_dn_per_e)
    assert s16.gain_dn_per_e == pytest.approx(s12.gain_dn_per_e)
    b12 = centre_crb(CAM, MARKER, 0, sensor=s12, check_step=False)
    b16 = centre_crb(CAM, MARKER, 0, sensor=s16, check_step=False)
    assert b12.n_saturated > 10 and b16.n_saturated == 0
    assert np.isfinite(b12.sigma) and b12.sigma > 1.1 * b16.sigma


def test_other_markers_render_with_it():
    two = SceneFrame(positions=[[0.0123, 0.0071, 1.0], [-0.03, 0.0, 1.0]], radius_m=0.005)
    sensor = Sensor(bit_depth=12, marker_peak_e=230.0)
    b_two = centre_crb(CAM, two, 0, sensor=sensor, check_step=False)
    b_one = centre_crb(CAM, MARKER, 0, sensor=sensor, check_step=False)
    assert b_two.sigma == pytest.approx(b_one.sigma, rel=0.01)  # far apart: no effect


def test_bad_inputs_raise():
    with pytest.raises(CRBInputError, match="marker"):
        centre_crb(CAM, MARKER, 3)
    with pytest.raises(CRBInputError, match="step_px"):
        centre_crb(CAM, MARKER, 0, step_px=0.0)
    behind = SceneFrame(positions=[[0.0, 0.0, -1.0]], radius_m=0.005)
    with pytest.raises(CRBInputError, match="view"):
        centre_crb(CAM, behind, 0)
    absent = SceneFrame(positions=[[np.nan] * 3], radius_m=0.005)
    with pytest.raises(CRBInputError, match="absent"):
        centre_crb(CAM, absent, 0)
