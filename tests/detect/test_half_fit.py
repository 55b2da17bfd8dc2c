"""Half-disc fits of occluded blobs with the marker's image radius held (known from 3D)."""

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
        sel = near & c.occluded
        e1 = np.hypot(c.x - truth[:, 0], c.y - truth[:, 1])
        e2 = np.hypot(c.x_alt - truth[:, 0], c.y_alt - truth[:, 1])
        errs.append(np.fmin(e1, e2)[sel])
    return np.concatenate(errs)


def test_a_known_radius_shortens_the_tail_of_the_hypotheses_errors():
    views = _taped_views(seed=2, frames=range(6, 12))
    free, held = _best_errors(views, False), _best_errors(views, True)
    assert len(free) >= 30 and len(held) == len(free)
    # Half an arc trades its radius against its centre along the arc's axis: with the
    # radius known the worst views come closer to the truth, the typical ones stay.
    assert np.percentile(held, 90) < 0.9 * np.percentile(free, 90)
    assert np.median(held) < 1.2 * np.median(free)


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
