"""Cut-disc fits of occluded blobs (the image radius known from 3D or not); memory on noise frames."""

import numpy as np

from datasets.simulate import simulated_take
from detect.core import detect_blobs
from detect.occlusion import two_hypothesis


def _taped_views(seed: int, frames):
    """Blobs of the taped bar's centre markers in every camera, with their truth."""
    take = simulated_take("bar", frames=6, seed=seed)
    t2 = take.truth2d
    out = []
    for f in frames:
        for cam in take.rig.names:
            blobs = detect_blobs(take.image(cam, f))
            g = t2[(t2.frame == f) & (t2.camera == cam) & (t2.kind == "marker") & t2.marker.isin([1, 2])
                   & (t2.visible_fraction.astype(float) < 0.9)]
            mid = 0.5 * (blobs.bbox[:, :2] + blobs.bbox[:, 2:])
            truth = g[["x_ellipse", "y_ellipse"]].to_numpy(float)
            d = np.linalg.norm(mid[:, None] - truth[None], axis=2)
            near = d.min(axis=1) < 6
            j = np.argmin(d, axis=1)
            radius = np.where(near, g.semi_minor_px.to_numpy(float)[j], np.nan)
            out.append((blobs, near, truth[j], radius))
    return out


def _best_errors(views, held: bool) -> np.ndarray:
    errs = []
    for blobs, near, truth, radius in views:
        c = two_hypothesis(blobs, expected_radius_px=radius if held else None)
        e1 = np.hypot(c.x - truth[:, 0], c.y - truth[:, 1])
        e2 = np.hypot(c.x_alt - truth[:, 0], c.y_alt - truth[:, 1])
        errs.append(np.where(c.occluded, np.fmin(e1, e2), np.nan)[near])
    return np.concatenate(errs)


def test_the_cut_disc_centres_of_taped_markers_are_near_the_truth_with_or_without_a_radius():
    views = _taped_views(seed=2, frames=range(6, 12))
    free, known = _best_errors(views, False), _best_errors(views, True)
    both = np.isfinite(free) & np.isfinite(known)
    assert both.sum() >= 30
    free, known = free[both], known[both]
    # The whole marker's centre from its visible half: a tenth of a pixel typically.
    assert np.median(free) < 0.1 and np.percentile(free, 90) < 0.4
    # A known radius only starts the fit: the same minimum.
    assert abs(np.median(known) - np.median(free)) < 0.02


def test_a_held_parameter_keeps_its_value_and_the_others_fit():
    from functools import partial

    from detect.model_fit import _lm, _normal_matrix
    from detect.spot_models import disc_spot

    rng = np.random.default_rng(3)
    k, S = 20, 15
    xs = np.tile(np.arange(S, dtype=float), (k, 1))
    truth = np.column_stack([rng.uniform(6, 8, k), rng.uniform(6, 8, k), np.full(k, 200.0),
                             np.full(k, 10.0), rng.uniform(3, 4, k)])
    model = partial(disc_spot, blur_px=0.66)
    data = model(truth, xs, xs)[0] + rng.normal(0, 1.0, (k, S, S))
    use = np.ones((k, S, S), bool)
    lower = np.array([0, 0, 1e-9, -np.inf, 0.5])[None].repeat(k, 0)
    upper = np.array([S, S, np.inf, np.inf, S])[None].repeat(k, 0)
    start = truth + np.column_stack([rng.normal(0, 0.3, (k, 2)), np.zeros((k, 3))])
    fixed = np.zeros((k, 5), bool)
    fixed[:, 4] = True
    held = start.copy()
    held[:, 4] *= 1.05  # a radius 5 % too large, held
    v = np.ones(k)
    p_held, _, done, _ = _lm(model, held, data, use, xs, xs, v, 0.0, 40, np.full(k, 1e-3), lower, upper,
                             fixed=fixed)
    p_true, _, done_t, _ = _lm(model, start, data, use, xs, xs, v, 0.0, 40, np.full(k, 1e-3), lower,
                               upper, fixed=fixed)
    assert done.all() and done_t.all()
    assert np.array_equal(p_held[:, 4], held[:, 4]) and np.array_equal(p_true[:, 4], truth[:, 4])
    # Held at the truth the centre is found within the noise; the brightness absorbs a wrong radius.
    assert np.abs(p_true[:, :2] - truth[:, :2]).max() < 0.05
    assert np.abs(p_held[:, :2] - truth[:, :2]).max() < 0.05
    assert np.all(p_held[:, 2] < truth[:, 2])
    H, _, _, _ = _normal_matrix(model, p_true, data, use, xs, xs, v, 0.0, fixed)
    cov = np.linalg.inv(H)
    assert np.allclose(cov[:, 4, 4], 1.0) and np.allclose(cov[:, 4, :4], 0.0)
    assert np.all(np.sqrt(cov[:, 0, 0]) < 0.05)


def test_two_hypothesis_memory_is_bounded_on_a_frame_with_no_marker():
    """A 12-bit frame of sensor noise, thresholded by the iterative method and with no blob
    limit: 663 blobs, one of them a 34,627 px web of noise. The half-disc refinement used to
    stack every flagged blob's window at the size of that one: 6.65 GB at its peak (and
    322 s) on this 256 x 320 frame, out of memory on a whole one. Grouped by size, with
    blobs past MAX_FIT_AREA_PX left out, the test takes a few MB; and noise is not a
    marker cut by an edge: hardly any blob is flagged (the shape cues flagged over 100)."""
    import tracemalloc

    from datasets.sensor import Sensor
    from detect import detect_markers

    img = Sensor(bit_depth=12).background((256, 320), np.random.default_rng(0))
    tracemalloc.start()
    try:
        d = detect_markers(img, "two_hypothesis", threshold="iterative", max_blobs=None,
                           min_area=1)  # 1-px blobs: min_area=1
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(d) == 663 and d.occluded.sum() <= 6
    assert peak < 150 * 2**20


def test_the_occlusion_test_leaves_out_huge_blobs_and_fits_the_others(monkeypatch):
    import cv2

    import detect.occlusion as occlusion
    from detect.regions import MAX_FIT_AREA_PX

    img = np.full((300, 300), 6.0)
    yy, xx = np.mgrid[:300, :300]
    rng = np.random.default_rng(1)
    img[((xx - 170) ** 2 + (yy - 150) ** 2 <= 85**2) & (xx < 170)] = 200   # a huge half disc
    centres = [(20.5, 20.3), (40.2, 280.7), (280.6, 30.1)]
    for cx, cy in centres:
        img[((xx - cx) ** 2 + (yy - cy) ** 2 <= 36) & (xx < cx)] = 200     # half discs, r = 6 px
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img = np.clip(np.rint(img + rng.normal(0, 1, img.shape)), 0, 255).astype(np.uint8)
    blobs = detect_blobs(img, 100.0)
    assert blobs.n == 4 and blobs.area.max() > MAX_FIT_AREA_PX
    seen = {}
    real = occlusion.occlusion_test

    def spy(b, index, *args, **kw):
        out = real(b, index, *args, **kw)
        seen.update(test=out)
        return out

    monkeypatch.setattr(occlusion, "occlusion_test", spy)
    c = two_hypothesis(blobs, psf_sigma_px=0.3, limb_exponent=0.0)
    huge = int(np.argmax(blobs.area))
    test = seen["test"]
    assert huge in test.index.tolist()
    at = test.index.tolist().index(huge)
    assert np.isnan(test.xy[at]).all() and not c.occluded[huge]   # not fitted, not judged
    for i in set(range(4)) - {huge}:
        assert c.occluded[i]
        cx, cy = min(centres, key=lambda p: np.hypot(p[0] - c.x[i], p[1] - c.y[i]))
        # (a flat, unblurred half disc is not the test's model: near, not exact)
        assert np.hypot(c.x[i] - cx, c.y[i] - cy) < 0.5
