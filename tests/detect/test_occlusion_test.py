"""The likelihood-ratio occlusion test of two_hypothesis on rendered markers, against the truth.

Single markers rendered as in benchmarks/bench_detect.py (8-bit sensor, random sub-pixel
positions): unoccluded in every condition (sizes, dim, saturated, blurred, JPEG), and half
taped or half hidden by a board's edge.
"""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from calib import Camera
from datasets.geometry import RectOccluder, SceneFrame
from datasets.render import Optics, render_view
from datasets.sensor import Sensor
from detect import compute_threshold, detect_markers
from detect.core import detect_blobs
from detect.errors import DetectionInputError
from detect.occlusion import two_hypothesis
from detect.occlusion_test import MIN_RADIUS_PX, hidden_fraction

OPEN = {"min_axis_ratio": 2.0}  # the pre-screen passes every blob: the test alone decides


def _images(diameter, peak_dn=200.0, psf=0.6, tape=False, edge=False, n=30, seed=0,
            quality=None, clip=None, effects=None):
    """Single-marker images and the truth (as benchmarks/bench_detect.py marker_images)."""
    R, z = 0.0125, 2.0
    f = diameter * z / (2 * R)
    size = int(max(48, 3 * diameter))
    cam = Camera.look_at("b", (size, size), f, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
    sensor = Sensor(bit_depth=8, read_noise_e=8.0, background_e=10.0,
                    marker_peak_e=peak_dn / 0.0255 * (1.0 if diameter >= 5 else 1.6),
                    reference_distance_m=z)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        off = rng.uniform(-0.5, 0.5, 2) * z / f
        p = np.array([off[0], off[1], z])
        kw = {}
        a = rng.uniform(0, 2 * np.pi)
        nrm = np.array([np.cos(a), np.sin(a), 0.0])
        if tape:
            kw["tape_axis"] = [nrm]
        if edge:
            c = p * 0.9 + 0.9 * 5 * R * nrm
            kw["occluders"] = (RectOccluder(c, 0.9 * 5 * R * nrm, np.array([-nrm[1], nrm[0], 0]) * 0.5),)
        img, t = render_view(cam, SceneFrame(positions=[p], radius_m=R, **kw), rng,
                             Optics(psf_sigma_px=psf), sensor, effects=effects)
        if quality is not None:
            img = cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1],
                               cv2.IMREAD_GRAYSCALE)
        if clip is not None:
            img = np.minimum(img, clip).astype(np.uint8)
        out.append((img, t.iloc[0]))
    return out


def _flags(images, **options):
    """Whether the blob nearest the truth was flagged, per image (NaN where none was found)."""
    out = []
    for img, t in images:
        d = detect_markers(img, "two_hypothesis", threshold=compute_threshold(img, "iterative").value,
                           **options)
        dist = np.hypot(d.x.to_numpy() - t.x_ellipse, d.y.to_numpy() - t.y_ellipse)
        if not np.isfinite(dist).any():
            out.append(np.nan)
            continue
        out.append(float(d.occluded.iloc[int(np.nanargmin(dist))]))
    return np.array(out)


UNOCCLUDED = {
    "2 px": dict(diameter=2),
    "3 px": dict(diameter=3),
    "5 px": dict(diameter=5),
    "8 px": dict(diameter=8),
    "14 px": dict(diameter=14),
    "25 px": dict(diameter=25, n=15),
    "8 px dim": dict(diameter=8, peak_dn=30),
    "8 px blurred": dict(diameter=8, psf=1.5),
    "5 px saturated": dict(diameter=5, peak_dn=765),
    "14 px saturated": dict(diameter=14, peak_dn=765),
    "8 px saturated, clipped at 240": dict(diameter=8, peak_dn=765, clip=240),
    "5 px JPEG 70": dict(diameter=5, quality=70),
    "8 px saturated JPEG 70": dict(diameter=8, peak_dn=765, quality=70),
    "14 px JPEG 90": dict(diameter=14, quality=90),
    "25 px JPEG 70": dict(diameter=25, quality=70, n=15),
}


def test_unoccluded_markers_are_not_flagged_in_any_condition():
    pooled = []
    for name, kw in UNOCCLUDED.items():
        f = _flags(_images(seed=3, **kw), **OPEN)
        found = f[np.isfinite(f)]
        assert len(found) >= 0.9 * len(f), name
        assert found.sum() <= 1, (name, found.mean())
        pooled.append(found)
    pooled = np.concatenate(pooled)
    assert len(pooled) >= 350 and pooled.mean() <= 0.01


OCCLUDED = {
    "6 px half taped": dict(diameter=6, tape=True),
    "8 px half taped": dict(diameter=8, tape=True),
    "14 px half taped": dict(diameter=14, tape=True),
    "25 px half taped": dict(diameter=25, tape=True, n=15),
    "6 px edge": dict(diameter=6, edge=True),
    "14 px edge": dict(diameter=14, edge=True),
    "8 px half taped, dim": dict(diameter=8, tape=True, peak_dn=30),
    "8 px half taped, saturated": dict(diameter=8, tape=True, peak_dn=765),
    "8 px half taped, JPEG 70": dict(diameter=8, tape=True, quality=70),
}


@pytest.mark.parametrize("name", list(OCCLUDED))
def test_half_hidden_markers_of_3_px_radius_and_more_are_flagged(name):
    f = _flags(_images(seed=4, **OCCLUDED[name]))
    assert np.isfinite(f).all() and f.mean() >= 0.95, f.mean()


def test_motion_blurred_markers_are_not_flagged_unless_hidden():
    """A disc smeared by motion (6.3 px: the ``motion_blur`` preset) is no cut disc: the whole
    disc smeared by a free blur explains it. Without the blur in the models most are flagged."""
    from datasets.camera_effects import PRESETS

    blur = PRESETS["motion_blur"]
    whole = [im for d in (8, 12) for im in _images(d, n=15, seed=7, effects=blur)]
    f = _flags(whole, **OPEN)
    assert np.isfinite(f).all() and f.sum() == 0
    assert np.mean(_flags(whole, motion_blur=False, **OPEN)) > 0.3
    hidden = [im for d, kw in ((8, {"tape": True}), (12, {"tape": True}), (10, {"edge": True}))
              for im in _images(d, n=10, seed=8, effects=blur, **kw)]
    assert np.nanmean(_flags(hidden)) >= 0.9


def test_half_taped_saturated_markers_on_jpeg_frames_are_flagged():
    """Saturated, clipped at 245 DN and JPEG q75 compressed (the ``jpeg_ir`` preset's frame)."""
    imgs = _images(10, peak_dn=765, tape=True, n=20, seed=9, quality=75, clip=245)
    assert np.nanmean(_flags(imgs)) >= 0.9
    plain = _images(10, peak_dn=765, n=20, seed=9, quality=75, clip=245)
    assert np.nansum(_flags(plain, **OPEN)) == 0


def test_the_smeared_cut_disc_model_and_its_jacobian():
    from detect.cut_disc import cut_disc

    S = 20
    xs = np.tile(np.arange(S, dtype=float), (2, 1))
    p = np.array([[9.3, 10.1, 150.0, 5.0, 3.5, 0.7, 0.8, 3.0, 1.5],
                  [10.3, 9.1, 100.0, 5.0, 4.5, 2.7, 1e6, -2.0, 4.5]])
    for rows in ([0], [1]):
        mu, J = cut_disc(p[rows], xs[rows], xs[rows], 0.68, 0.5, True, 6)
        for j in range(9):
            dp = np.zeros((1, 9))
            dp[0, j] = 1e-5
            num = (cut_disc(p[rows] + dp, xs[rows], xs[rows], 0.68, 0.5, False, 6)[0]
                   - cut_disc(p[rows] - dp, xs[rows], xs[rows], 0.68, 0.5, False, 6)[0]) / 2e-5
            assert np.abs(num - J[:, j]).max() < 1e-6 * max(1.0, np.abs(num).max()), (rows, j)
    # Without blur (or one disc) the 9-parameter model is the 7-parameter one.
    still = p.copy()
    still[:, 7:] = 0.0
    assert np.allclose(cut_disc(still, xs, xs, 0.68, 0.5, False, 6)[0],
                       cut_disc(p[:, :7], xs, xs, 0.68, 0.5, False)[0])
    # The smear spreads the light along (lx, ly): the same total, and a variance along the
    # smear larger by L^2 / 12 (a uniform smear of length L), none across it.
    whole = p[1:].copy()
    sharp = whole.copy()
    sharp[:, 7:] = 0.0
    u = whole[0, 7:] / np.hypot(*whole[0, 7:])
    yy, xx = np.mgrid[:S, :S].astype(float)
    out = []
    for q in (whole, sharp):
        img = cut_disc(q, xs[1:], xs[1:], 0.68, 0.5, False, 40)[0][0] - 5.0
        along, across = xx * u[0] + yy * u[1], yy * u[0] - xx * u[1]
        m = [np.average(t, weights=img) for t in (along, across)]
        out.append((img.sum(), np.average((along - m[0]) ** 2, weights=img),
                    np.average((across - m[1]) ** 2, weights=img)))
    (s1, va1, vc1), (s0, va0, vc0) = out
    assert abs(s1 / s0 - 1.0) < 1e-3 and abs(vc1 - vc0) < 0.02
    assert abs((va1 - va0) / (np.sum(whole[0, 7:] ** 2) / 12.0) - 1.0) < 0.05


def test_below_the_radius_limit_nothing_is_flagged_and_above_it_most_are():
    # 1 px radius: a half-taped marker is a smaller whole one (below MIN_RADIUS_PX = 1.5).
    assert MIN_RADIUS_PX == 1.5
    assert np.nansum(_flags(_images(2, tape=True, seed=5), **OPEN)) == 0
    # 2 px radius: most, not all; 2.5 px: all.
    assert np.nanmean(_flags(_images(4, tape=True, seed=5))) >= 0.7
    assert np.nanmean(_flags(_images(5, tape=True, seed=5))) >= 0.95


def test_an_unflagged_blob_keeps_the_ellipse_centre_exactly():
    img = np.hstack([im for im, _ in _images(8, n=3, seed=6)])
    blobs = detect_blobs(img, compute_threshold(img, "iterative").value)
    c = two_hypothesis(blobs, **OPEN)
    e = detect_markers(img, "ellipse", threshold=blobs.threshold.value)
    assert blobs.n == 3 and not c.occluded.any()
    assert np.array_equal(c.x, e.x.to_numpy()) and np.array_equal(c.y, e.y.to_numpy())


def test_hidden_fraction_of_a_disc_cut_by_a_line():
    assert np.allclose(hidden_fraction(np.array([0.0, 3.0, -3.0, 6.0]), np.full(4, 3.0)),
                       [0.5, 0.0, 1.0, 0.0])
    u = 0.5  # a chord at half the radius hides (acos u - u sqrt(1 - u^2)) / pi
    assert np.isclose(hidden_fraction(np.array([u]), np.array([1.0]))[0], 0.19550, atol=1e-5)


def test_bad_test_options_are_refused():
    img, _ = _images(8, n=1)[0]
    blobs = detect_blobs(img, 60.0)
    for bad in ({"false_alarm": 0.0}, {"false_alarm": 1.5}, {"min_hidden_fraction": 1.0},
                {"gain_e_per_dn": -1.0}, {"shift_sigma_ratio": -0.5}):
        with pytest.raises(DetectionInputError):
            two_hypothesis(blobs, **OPEN, **bad)


def _frame(n=50, n_taped=5, seed=1):
    """A 1280 x 1024 studio frame, 50 markers of 2.5-4.5 px radius, 5 of them half taped."""
    from datasets.rigs import default_studio

    rng = np.random.default_rng(seed)
    cam = default_studio()[0]
    rho = 1.3 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    pos = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 2.0, n)])
    axis = np.zeros((n, 3))
    for i in range(n_taped):
        v = pos[i] - cam.center
        a = np.cross(v / np.linalg.norm(v), rng.normal(size=3))
        axis[i] = a / np.linalg.norm(a)
    img, t = render_view(cam, SceneFrame(positions=pos, radius_m=0.0125, tape_axis=axis), rng)
    return img, t


def test_a_studio_frame_flags_exactly_its_five_taped_markers():
    img, t = _frame()
    blobs = detect_blobs(img, compute_threshold(img, "iterative").value)
    c = two_hypothesis(blobs)
    assert c.occluded.sum() == 5
    # its cost (0.5-0.6 ms a flagged blob) is measured by benchmarks/bench_detect.py, not here


def test_the_first_call_in_a_fresh_process_needs_no_set_up_to_flag():
    code = (
        "import time, cv2, numpy as np\n"
        "from detect.core import detect_blobs\n"
        "from detect.occlusion import two_hypothesis\n"
        "img = np.full((64, 64), 5.0)\n"
        "yy, xx = np.mgrid[:64, :64]\n"
        "img[((xx - 30.3) ** 2 + (yy - 31.6) ** 2 < 25) & (xx < 30)] = 200\n"
        "img = cv2.GaussianBlur(img, (0, 0), 0.6) + np.random.default_rng(0).normal(0, 2, img.shape)\n"
        "img = np.clip(np.rint(img), 0, 255).astype(np.uint8)\n"
        "b = detect_blobs(img, 100.0)\n"
        "t0 = time.process_time(); c = two_hypothesis(b); dt = time.process_time() - t0\n"
        "print(dt, bool(c.occluded[0]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    dt, flagged = out.stdout.split()
    assert flagged == "True" and float(dt) >= 0  # its time (7-11 ms) is the benchmark's to report
