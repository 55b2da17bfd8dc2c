"""The measured pixel noise and the honesty of sigma_px: against known truth, two image models."""

import cv2
import numpy as np
import pytest

from calib import Camera
from datasets.camera_effects import PRESETS, CameraEffects
from datasets.geometry import SceneFrame
from datasets.render import render_view
from datasets.sensor import Sensor
from detect import detect_blobs, detect_markers
from detect.errors import DetectionInputError
from detect.pixel_noise import PixelNoise, estimate_pixel_noise, solve_slope

GAIN = 25.0          # electrons per DN of the OpenCV-drawn images
READ_E = 10.0


def _drawn_frames(n_frames=4, seed=3, blur=0.8, up=16):
    """An image model independent of the renderer: discs drawn by OpenCV at 16x, averaged down,
    blurred by cv2.GaussianBlur, Poisson and read noise, 8-bit; (images, truth (n, 2) per image)."""
    rng = np.random.default_rng(seed)
    out = []
    h, w = 200, 300
    for _ in range(n_frames):
        fine = np.zeros((h * up, w * up), np.uint8)
        truth = []
        for gy in range(4):
            for gx in range(6):
                cx = (gx + 0.5) * w / 6 + rng.uniform(-0.5, 0.5)
                cy = (gy + 0.5) * h / 4 + rng.uniform(-0.5, 0.5)
                r = rng.uniform(2.5, 6.0)
                # pixel (i, j) of the coarse image covers fine pixels [up*i, up*i + up): its
                # centre is at fine (up*i + (up-1)/2), so coarse c maps to fine up*c + (up-1)/2
                cv2.circle(fine, (int(round((cx * up + (up - 1) / 2) * 16)),
                                  int(round((cy * up + (up - 1) / 2) * 16))),
                           int(round(r * up * 16)), 255, -1, cv2.LINE_AA, shift=4)
                truth.append((cx, cy))
        light = cv2.resize(fine.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)
        light = cv2.GaussianBlur(light, (0, 0), blur)
        e = 10.0 + light * 0.7 * 255 * GAIN
        dn = (rng.poisson(e) + rng.normal(0, READ_E, e.shape)) / GAIN + 3.0
        out.append((np.clip(np.round(dn), 0, 255).astype(np.uint8), np.array(truth)))
    return out


def _ratio(frames, estimator):
    """Measured RMS error per axis over the mean reported sigma, and the RMS."""
    err, sig = [], []
    for img, truth in frames:
        d = detect_markers(img, estimator)
        xy = d[["x", "y"]].to_numpy()
        for t in truth:
            k = np.argmin(np.hypot(*(xy - t).T))
            if np.hypot(*(xy[k] - t)) < 2.0 and np.isfinite(d.sigma_px.iloc[k]):
                err.append(xy[k] - t)
                sig.append(d.sigma_px.iloc[k])
    rms = float(np.sqrt(np.mean(np.square(err))))
    return rms / float(np.mean(sig)), rms, len(sig)


@pytest.fixture(scope="module")
def drawn():
    return _drawn_frames()


def test_the_split_finds_the_shot_noise_slope_of_an_independent_image_model(drawn):
    slopes = [estimate_pixel_noise(detect_blobs(img)).slope for img, _ in drawn]
    # 1 / gain = 0.04 DN^2 a DN; the rounding to whole DN and the blur's correlation add some
    assert 0.7 / GAIN < np.median(slopes) < 1.6 / GAIN


@pytest.mark.parametrize("estimator", ["grey_com", "grey_com_bg", "ellipse", "circle_ransac", "gaussian"])
def test_sigma_matches_the_scatter_on_opencv_drawn_discs(drawn, estimator):
    # measured 1.16, 1.17, 1.36, 1.35, 1.06; disc_psf is left out: its limb-darkened disc is not
    # these flat discs, and the misfit is symmetric, so nothing in the data shows it (1.63 here)
    ratio, rms, n = _ratio(drawn, estimator)
    assert n >= 80
    assert 0.7 <= ratio <= 1.4, (ratio, rms)


CAM = Camera.look_at("t", (320, 240), 600.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))


def _rendered(effects, radius_px=(3.0, 6.0), n_frames=3, seed=5):
    """Markers on a grid rendered by the suite's renderer: (image, truth (n, 2)) per frame."""
    rng = np.random.default_rng(seed)
    sensor = Sensor(bit_depth=8, marker_peak_e=8000.0, reference_distance_m=2.0)
    out = []
    for _ in range(n_frames):
        gx, gy = np.meshgrid((np.arange(5) + 0.5) * 64, (np.arange(4) + 0.5) * 60)
        px = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-0.5, 0.5, (20, 2))
        r = rng.uniform(*radius_px, 20) * 2.0 / 600.0
        pos = np.column_stack([(px - CAM.K[:2, 2]) / 600.0 * 2.0, np.full(20, 2.0)])
        img, truth = render_view(CAM, SceneFrame(positions=pos, radius_m=r), rng, sensor=sensor,
                                 effects=effects)
        t = truth[truth.kind == "marker"]
        out.append((img, t[["x_ellipse", "y_ellipse"]].to_numpy()))
    return out


@pytest.mark.parametrize("condition", ["clean", "far_markers", "motion_blur"])
@pytest.mark.parametrize("estimator", ["grey_com_bg", "gaussian", "disc_psf"])
def test_sigma_matches_the_scatter_on_rendered_conditions(condition, estimator):
    effects = CameraEffects() if condition == "clean" else PRESETS[condition]
    rr = (1.5, 2.5) if condition == "far_markers" else (3.0, 6.0)
    ratio, rms, n = _ratio(_rendered(effects, rr), estimator)
    assert n >= 50
    # far markers' cores clip (250 DN): the split reads some of their sharp edges' sampling as
    # noise, so sigma errs on the large side there (0.69-0.82 for the fits over three seeds)
    low = 0.6 if condition == "far_markers" else 0.7
    assert low <= ratio <= 1.4, (ratio, rms)


def test_a_dark_frame_with_hot_pixels_gives_no_blob():
    img, truth = render_view(CAM, SceneFrame(positions=np.zeros((0, 3)), radius_m=0.01),
                             np.random.default_rng(0), sensor=Sensor(),
                             effects=PRESETS["hot_pixels"].__class__(
                                 **{**PRESETS["hot_pixels"].__dict__, "dark": True}))
    assert (img >= 200).sum() >= 5          # the hot pixels are there
    assert len(detect_markers(img)) == 0    # and none is a blob (one pixel is no marker)
    assert len(detect_markers(img, min_area=1)) >= 5


def test_the_slope_solver_inverts_a_known_model():
    rng = np.random.default_rng(1)
    ab = np.column_stack([rng.uniform(1e-6, 2e-6, 400), rng.uniform(1e-5, 3e-5, 400)])
    var = ab[:, 0] * 0.3 + ab[:, 1] * 0.05
    split = var * rng.chisquare(2, 400) / 2.0
    slope, used = solve_slope(split, ab, 0.3)
    assert used == 400
    assert slope == pytest.approx(0.05, rel=0.2)
    assert solve_slope(np.zeros(0), np.zeros((0, 2)), 0.3) == (0.0, 0)


def test_pixel_noise_refuses_bad_values_and_a_given_model_is_used():
    with pytest.raises(DetectionInputError, match="v0"):
        PixelNoise(0.0, 0.1)
    with pytest.raises(DetectionInputError, match="slope"):
        PixelNoise(1.0, -0.1)
    img, _ = _drawn_frames(1)[0]
    small = detect_markers(img, "grey_com_bg", pixel_noise=PixelNoise(0.1, 0.001))
    big = detect_markers(img, "grey_com_bg", pixel_noise=PixelNoise(0.1, 0.1))
    assert big.sigma_px.median() > 1.5 * small.sigma_px.median()
    with pytest.raises(DetectionInputError, match="PixelNoise"):
        detect_markers(img, "grey_com_bg", pixel_noise=0.1)
