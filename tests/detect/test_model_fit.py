"""Model-fit estimators (gaussian, disc_psf): models, fits, and Monte Carlo against the Cramér-Rao bound."""

import cv2
import numpy as np
import pytest

from calib.camera import Camera
from datasets.geometry import SceneFrame
from datasets.render import Optics, render_signal, render_view
from datasets.sensor import Sensor
from detect import ESTIMATORS, DetectionInputError, detect_blobs, detect_markers
from detect.model_fit import _disc_table, disc_psf, disc_spot, gaussian, gaussian_spot
from eval.crb import centre_crb

CAM = Camera.look_at("c", (160, 120), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
SENSOR12 = Sensor(bit_depth=12, marker_peak_e=230.0)  # a 4 px-radius marker peaks at ~1460 DN
KNOWN = dict(gain_e_per_dn=1 / SENSOR12.gain_dn_per_e,
             read_noise_dn=SENSOR12.read_noise_e * SENSOR12.gain_dn_per_e,
             black_level_dn=SENSOR12.black_level_dn, saturation_dn=SENSOR12.max_dn)


def _marker(radius_m=0.005, x=0.0123, y=0.0071):
    return SceneFrame(positions=[[x, y, 1.0]], radius_m=radius_m)


def _noise_free(frame, sensor, optics=Optics()):
    sig = render_signal(CAM, frame, optics, sensor)
    img = np.clip(np.rint(sensor.expected_dn(sig.dense())), 0, sensor.max_dn).astype(sensor.dtype)
    return img, sig.truth.iloc[0]


def test_registered():
    assert "gaussian" in ESTIMATORS and "disc_psf" in ESTIMATORS


@pytest.mark.parametrize("model, params", [
    (gaussian_spot, [[9.3, 10.1, 500.0, 8.0, 1.7], [9.0, 9.0, 100.0, 2.0, 0.9]]),
    (disc_spot, [[9.3, 10.1, 500.0, 8.0, 4.2], [9.0, 9.0, 100.0, 2.0, 0.9]]),
])
def test_jacobian_matches_finite_differences(model, params):
    p = np.array(params)
    xs = np.tile(np.arange(20.0), (2, 1))
    _, jac = model(p, xs, xs)
    for j in range(5):
        e = np.zeros(5)
        e[j] = 1e-5 * max(1.0, abs(p[0, j]))
        num = (model(p + e, xs, xs, jacobian=False)[0] - model(p - e, xs, xs, jacobian=False)[0]) / (2 * e[j])
        assert np.abs(num - jac[..., j]).max() < 1e-5 * np.abs(jac[..., j]).max() + 1e-9


def test_models_hold_their_flux():
    xs = np.arange(40.0)[None]
    mu, _ = gaussian_spot(np.array([[19.6, 20.2, 1000.0, 0.0, 2.0]]), xs, xs, jacobian=False)
    assert mu.sum() == pytest.approx(1000.0, rel=1e-6)
    mu, _ = disc_spot(np.array([[19.6, 20.2, 10.0, 0.0, 8.0]]), xs, xs, jacobian=False)
    assert mu.sum() == pytest.approx(10.0 * 2 * np.pi * 64 / 3, rel=1e-3)  # limb-darkened: 2/3 of the disc


def test_disc_table_tends_to_the_limb_darkened_disc():
    table = _disc_table(1.0)
    t = np.linspace(0, 1, 384)[:300] * (1 + 8 * 0.01)  # q = 0.01: the first row, inside the disc
    inside = t < 0.9
    assert np.abs(table[0, 0][:300][inside] - np.sqrt(1 - t[inside] ** 2)).max() < 1e-3


def test_gaussian_recovers_a_synthetic_gaussian_spot():
    xs = np.arange(64.0)[None]
    truth = (30.37, 25.81)
    mu, _ = gaussian_spot(np.array([[*truth, 2e5, 20.0, 1.3]]), xs, xs, jacobian=False)
    img = np.rint(mu[0]).astype(np.uint16)
    d = detect_markers(img, "gaussian", threshold=100.0, gain_e_per_dn=1.0, read_noise_dn=1.0)
    assert len(d) == 1
    assert abs(d.x[0] - truth[0]) < 1e-3 and abs(d.y[0] - truth[1]) < 1e-3
    assert 0 < d.sigma_px[0] < 0.01


def _physical_render(frame, sensor, psf_sigma_px=0.6, up=4):
    """Blur, then integrate over pixels: ray-cast unblurred at 4x resolution, blur, bin 4x4.

    The renderer bins first and then blurs with a kernel sampled on the pixel grid, which
    keeps the binning's aliasing (a phase-dependent centroid shift of ~0.0015 px at 4 px
    radius that no blur removes); a lens blurs before the pixels integrate.
    """
    fine = Camera.look_at("f", (160 * up, 120 * up), 800.0 * up, (0, 0, 0), (0, 0, 1.0),
                          up=(0, -1, 0))
    sig = render_signal(fine, frame, Optics(samples=4, psf_sigma_px=0), sensor)
    e = cv2.GaussianBlur(sig.dense(), (0, 0), psf_sigma_px * up, borderType=cv2.BORDER_CONSTANT)
    e = e.reshape(120, up, 160, up).mean(axis=(1, 3))
    t = sig.truth.iloc[0]
    truth = ((t.x_ellipse - (up - 1) / 2) / up, (t.y_ellipse - (up - 1) / 2) / up)
    return np.rint(sensor.expected_dn(e) * 10).astype(np.uint16), truth


@pytest.mark.parametrize("phase", [(0.1, 0.3), (0.25, 0.5), (0.37, 0.81)])
def test_unbiased_on_physically_blurred_markers(phase):
    sensor = Sensor(bit_depth=16, full_well_e=1e5, marker_peak_e=230.0)
    frame = _marker(x=(phase[0] + 0.5) / 800, y=(phase[1] + 0.5) / 800)
    img, truth = _physical_render(frame, sensor)
    for est in ("gaussian", "disc_psf"):
        d = detect_markers(img, est, threshold=200.0)
        assert abs(d.x[0] - truth[0]) < 5e-4 and abs(d.y[0] - truth[1]) < 5e-4, est


@pytest.fixture(scope="module")
def monte_carlo():
    """200 noisy renders of one fixed 4 px-radius, 12-bit marker (peak ~1460 DN)."""
    frame = _marker()
    rng = np.random.default_rng(20240611)
    out = {"known": [], "unknown": [], "sigma_known": [], "sigma_unknown": []}
    for _ in range(200):
        img, tr = render_view(CAM, frame, rng, Optics(), SENSOR12)
        truth = np.array([tr.x_ellipse[0], tr.y_ellipse[0]])
        blobs = detect_blobs(img, 40.0)
        assert blobs.n == 1
        for key, opts in (("known", KNOWN), ("unknown", dict(saturation_dn=4095))):
            c = gaussian(blobs, **opts)
            out[key].append([c.x[0], c.y[0]] - truth)
            out["sigma_" + key].append(c.sigma[0])
    img, tr = _noise_free(frame, SENSOR12)
    c = gaussian(detect_blobs(img, 40.0), **KNOWN)
    out["noise_free"] = np.array([c.x[0] - tr.x_ellipse, c.y[0] - tr.y_ellipse])
    out["crb"] = centre_crb(CAM, frame, 0, sensor=SENSOR12).sigma
    return {k: np.asarray(v) for k, v in out.items()}


def _rms(err):
    return float(np.sqrt(np.mean(err**2)))  # per coordinate, over x and y


def test_gaussian_rms_is_within_1p5x_of_the_bound(monte_carlo):
    err = monte_carlo["known"]
    assert np.all(np.isfinite(err))
    ratio = _rms(err) / monte_carlo["crb"]
    print(f"gaussian RMS / CRB = {ratio:.3f} (RMS {_rms(err):.5f} px, CRB {monte_carlo['crb']:.5f} px)")
    assert 0.9 <= ratio <= 1.5  # measured 1.12


def test_gaussian_is_unbiased_and_its_sigma_is_calibrated(monte_carlo):
    err = monte_carlo["known"]
    rms = _rms(err)
    # Noise adds no bias: the mean over noisy images is the noise-free image's fit ...
    assert np.all(np.abs(err.mean(axis=0) - monte_carlo["noise_free"]) < 0.2 * rms)
    # ... and that is within 0.002 px of the truth: the simulator's pixel binning (before
    # its blur) shifts every estimator by ~0.0015 px at this sub-pixel phase (see
    # test_unbiased_on_physically_blurred_markers for markers blurred before binning).
    assert np.all(np.abs(monte_carlo["noise_free"]) < 0.002)
    assert np.all(np.abs(err.mean(axis=0)) < 0.3 * rms)
    assert np.mean(monte_carlo["sigma_known"]) / rms == pytest.approx(1.0, abs=0.25)


def test_gaussian_estimates_the_noise_when_not_told(monte_carlo):
    err = monte_carlo["unknown"]
    rms = _rms(err)
    assert rms < 1.05 * _rms(monte_carlo["known"])
    # The shot-noise slope from one marker's residuals: noisier, and conservative.
    assert 0.8 < np.mean(monte_carlo["sigma_unknown"]) / rms < 1.4


def test_disc_psf_is_near_the_bound_for_a_large_marker():
    frame = _marker(radius_m=0.01)  # 8 px radius
    rng = np.random.default_rng(7)
    err = {"gaussian": [], "disc_psf": []}
    sig = []
    for _ in range(120):
        img, tr = render_view(CAM, frame, rng, Optics(), SENSOR12)
        blobs = detect_blobs(img, 40.0)
        truth = np.array([tr.x_ellipse[0], tr.y_ellipse[0]])
        for name, fn in (("gaussian", gaussian), ("disc_psf", disc_psf)):
            c = fn(blobs, **KNOWN)
            err[name].append([c.x[0], c.y[0]] - truth)
            if name == "disc_psf":
                sig.append(c.sigma[0])
    crb = centre_crb(CAM, frame, 0, sensor=SENSOR12, check_step=False).sigma
    r_disc = _rms(np.array(err["disc_psf"])) / crb
    r_gauss = _rms(np.array(err["gaussian"])) / crb
    print(f"8 px radius: disc_psf RMS / CRB = {r_disc:.3f}, gaussian {r_gauss:.3f}")
    assert r_disc < 1.25 and r_disc < r_gauss  # measured ~1.12 and ~1.40
    assert np.mean(sig) == pytest.approx(crb, rel=0.1)  # its own sigma is the bound


@pytest.mark.parametrize("bits, peak_e, radius_m", [
    (12, 920.0, 0.005),     # 4x full scale
    (8, 920.0, 0.005),      # uint8: full scale 255 by default
    (12, 20000.0, 0.005),   # 30x full scale: a flat top with steep flanks
    (12, 920.0, 0.01),
])
@pytest.mark.parametrize("estimator", ["gaussian", "disc_psf"])
def test_saturated_markers_are_fitted_on_their_flanks(bits, peak_e, radius_m, estimator):
    sensor = Sensor(bit_depth=bits, marker_peak_e=peak_e)
    img, tr = _noise_free(_marker(radius_m), sensor)
    assert tr.saturated
    opts = {} if bits == 8 else dict(saturation_dn=sensor.max_dn)
    d = detect_markers(img, estimator, threshold=20.0, **opts)
    assert len(d) == 1
    assert abs(d.x[0] - tr.x_ellipse) < 0.1 and abs(d.y[0] - tr.y_ellipse) < 0.1


def test_neighbouring_blobs_and_the_border():
    frame = SceneFrame(positions=[[0.0123, 0.0071, 1.0], [0.0123 + 0.015, 0.0071, 1.0],
                                  [-0.0985, 0.0, 1.0]], radius_m=0.005)
    img, truth = render_view(CAM, frame, np.random.default_rng(3), Optics(), SENSOR12)
    d = detect_markers(img, "gaussian", threshold=40.0, **KNOWN)
    assert len(d) == 3
    inner = d[~d.border].sort_values("x")
    t = truth[~truth.at_border].sort_values("x_ellipse")
    assert np.abs(inner.x.to_numpy() - t.x_ellipse.to_numpy()).max() < 0.05
    assert np.abs(inner.y.to_numpy() - t.y_ellipse.to_numpy()).max() < 0.05
    edge = d[d.border]
    assert len(edge) == 1  # half outside the image: a finite fit or NaN, never garbage
    if np.isfinite(edge.x.iloc[0]):
        assert -1.0 <= edge.x.iloc[0] <= 6.0


def test_empty_image_and_bad_options():
    img = np.full((50, 50), 5, np.uint8)
    assert len(detect_markers(img, "gaussian", threshold=100.0)) == 0
    img[20:23, 20:23] = 200
    with pytest.raises(DetectionInputError, match="gain_e_per_dn"):
        detect_markers(img, "gaussian", threshold=100.0, gain_e_per_dn=-1.0)
    with pytest.raises(DetectionInputError, match="pad"):
        detect_markers(img, "gaussian", threshold=100.0, pad=0)
    with pytest.raises(DetectionInputError, match="psf_sigma_px"):
        detect_markers(img, "disc_psf", threshold=100.0, psf_sigma_px=-1.0)
