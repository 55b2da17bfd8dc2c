"""The lens blur measured from the blobs (detect.psf_estimate) and two_hypothesis judging with it."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from calib import Camera
from datasets.geometry import RectOccluder, SceneFrame
from datasets.render import Optics, render_view
from datasets.sensor import Sensor
from detect import compute_threshold, detect_blobs, detect_markers
from detect.batch import detect_take, take_psf
from detect.errors import DetectionInputError
from detect.psf_estimate import DEFAULT_PSF_SIGMA_PX, PsfEstimate, estimate_psf, resolve_psf_sigma


def _render(diameter: float, psf: float, edge: bool, n: int, seed: int = 3):
    """Single-marker 8-bit renders (the simulator), a board's edge across half of it when ``edge``."""
    R, z = 0.0125, 2.0
    f = diameter * z / (2 * R)
    size = int(max(48, 3 * diameter))
    cam = Camera.look_at("t", (size, size), f, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
    sensor = Sensor(bit_depth=8, read_noise_e=8.0, background_e=10.0, marker_peak_e=200 / 0.0255,
                    reference_distance_m=z)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        off = rng.uniform(-0.5, 0.5, 2) * z / f
        p = np.array([off[0], off[1], z])
        kw = {}
        if edge:
            a = rng.uniform(0, 2 * np.pi)
            nrm = np.array([np.cos(a), np.sin(a), 0.0])
            kw["occluders"] = (RectOccluder(p * 0.9 + 0.9 * 5 * R * nrm, 0.9 * 5 * R * nrm,
                                            np.array([-nrm[1], nrm[0], 0]) * 0.5),)
        img, _ = render_view(cam, SceneFrame(positions=[p], radius_m=R, **kw), rng,
                             Optics(psf_sigma_px=psf), sensor)
        out.append(img)
    return out


def _opencv_discs(radius: float, blur: float, n: int, seed: int = 5) -> list[np.ndarray]:
    """A second source: flat discs drawn by OpenCV (16x sub-pixel), cv2.GaussianBlur, Gaussian noise."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = np.zeros((64, 64), np.float64)
        c = 32 + rng.uniform(-0.5, 0.5, 2)
        big = np.zeros((64 * 16, 64 * 16), np.uint8)
        cv2.circle(big, (int(round(c[0] * 16 + 7.5)), int(round(c[1] * 16 + 7.5))), int(radius * 16), 255,
                   -1, lineType=cv2.LINE_8)
        img = cv2.resize(big.astype(np.float64), (64, 64), interpolation=cv2.INTER_AREA) / 255.0 * 180.0
        img = cv2.GaussianBlur(img, (0, 0), blur) + 12.0 + rng.normal(0, 2.0, img.shape)
        out.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    return out


def _blobs(img):
    return detect_blobs(img, threshold=compute_threshold(img, "iterative").value)


@pytest.mark.parametrize("psf", [0.6, 1.5])
def test_blur_of_half_hidden_markers_is_the_lens_blur(psf):
    est = [estimate_psf(_blobs(img)).sigma_px for img in _render(8, psf, True, 8)]
    assert abs(np.median(est) - psf) < 0.25


@pytest.mark.parametrize("psf", [0.6, 1.5])
def test_blur_of_whole_markers_tells_the_lenses_apart(psf):
    est = np.median([estimate_psf(_blobs(img)).sigma_px for img in _render(8, psf, False, 6)])
    # The limb darkening's first term makes a whole disc's edge look a little softer.
    assert psf - 0.1 < est < psf + 0.45


@pytest.mark.parametrize("blur", [0.8, 1.6])
def test_blur_on_a_second_source_opencv_discs(blur):
    est = [estimate_psf(_blobs(img), limb_exponent=0.0).sigma_px for img in _opencv_discs(5.0, blur, 6)]
    assert abs(np.median(est) - blur) < 0.25


def test_no_blob_to_measure_gives_the_default():
    img = np.full((40, 40), 10, np.uint8)
    img[20, 20:22] = 200  # two pixels: too small to measure
    est = estimate_psf(detect_blobs(img, threshold=100.0))
    assert est == PsfEstimate(DEFAULT_PSF_SIGMA_PX, 0)


def test_resolve_keeps_numbers_and_refuses_nonsense():
    b = _blobs(_render(8, 0.6, False, 1)[0])
    assert resolve_psf_sigma(1.2, b) == 1.2
    assert resolve_psf_sigma(PsfEstimate(0.9, 3), b) == 0.9
    assert abs(resolve_psf_sigma("auto", b) - resolve_psf_sigma(None, b)) == 0.0
    for bad in ("wide", -1.0, np.nan):
        with pytest.raises(DetectionInputError, match="psf_sigma_px"):
            resolve_psf_sigma(bad, b)


def test_two_hypothesis_finds_half_hidden_markers_under_a_wide_blur():
    imgs = _render(8, 1.5, True, 12, seed=11)
    flagged = [bool(detect_markers(img, "two_hypothesis", threshold=compute_threshold(img, "iterative").value)
                    .occluded.any()) for img in imgs]
    old = [bool(detect_markers(img, "two_hypothesis", threshold=compute_threshold(img, "iterative").value,
                               psf_sigma_px=0.6).occluded.any()) for img in imgs]
    assert sum(flagged) >= 11
    assert sum(flagged) > sum(old)
    whole = [bool(detect_markers(img, "two_hypothesis").occluded.any()) for img in _render(8, 1.5, False, 12)]
    assert not any(whole)


class _Take(SimpleNamespace):
    def image(self, camera, frame):
        return self.images[camera][frame]


def test_detect_take_pools_the_blur_per_camera():
    sharp, wide = _render(8, 0.6, False, 4, seed=1), _render(8, 1.5, True, 4, seed=2)
    take = _Take(cameras=["a", "b"], frames=[0, 1, 2, 3], images={"a": sharp, "b": wide})
    blobs = {"a": [_blobs(i) for i in sharp], "b": [_blobs(i) for i in wide]}
    psf = take_psf(blobs)
    assert psf["a"] < 1.1 and abs(psf["b"] - 1.5) < 0.3
    det = detect_take(take, "two_hypothesis", threshold="iterative")
    assert det[det.camera == "b"].occluded.sum() >= 3
    assert not det[det.camera == "a"].occluded.any()
