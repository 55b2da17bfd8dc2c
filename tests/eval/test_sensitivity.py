"""Monte-Carlo sensitivity of the cross-ratio, and the spacing study."""

import numpy as np
import pytest

from datasets.rigs import study_rig
from eval.sensitivity import (
    SensitivityInputError,
    bar_image_points,
    cr_gradient_1d,
    cr_std_curve,
    mm_per_px,
    position_std_px,
    spacing_study,
)

CAM = study_rig()[0]


def test_bar_image_points_are_the_bar_as_the_camera_sees_it():
    p = bar_image_points(CAM, 3.0, n_poses=50, seed=1)
    assert p.shape == (50, 4, 2)
    from eval import cross_ratio

    assert np.allclose(cross_ratio(p), 4 / 3, atol=1e-9)  # a perspective image of the bar
    # its centre is on the optical axis, and a 1 m bar at 3 m spans at most f / 3 px
    mid = p.mean(axis=1)
    span = np.linalg.norm(p[:, 3] - p[:, 0], axis=1)
    assert np.all(span < 1.02 * 640 / 3)
    assert np.all(span > 0.5 * 640 / 3)  # at least 40 degrees from the line of sight
    assert np.allclose(np.median(mid, axis=0), CAM.K[:2, 2], atol=15)
    # at 6 m it is about half as long
    p6 = bar_image_points(CAM, 6.0, n_poses=50, seed=1)
    assert np.linalg.norm(p6[:, 3] - p6[:, 0], axis=1).mean() == pytest.approx(span.mean() / 2, rel=0.05)


def test_curve_is_linear_at_small_noise_and_matches_the_first_order_spread():
    p = bar_image_points(CAM, 6.0, n_poses=100, seed=0)
    c = cr_std_curve(p, [0.0, 0.05, 0.1, 0.2, 0.5], n_trials=200, seed=0)
    assert c.cr_std[0] == 0.0
    assert np.all(np.diff(c.cr_std) > 0)
    assert c.cr_std[1:] / c.sigma_px[1:] == pytest.approx(np.full(4, c.slope), rel=0.05)
    # first-order prediction: std = sigma * RMS over poses of |grad CR| in the image
    h = 1e-4
    g = np.zeros((len(p), 8))
    from eval import cross_ratio

    flat = p.reshape(len(p), 8)
    for k in range(8):
        e = np.zeros(8)
        e[k] = h
        up, down = (flat + e).reshape(-1, 4, 2), (flat - e).reshape(-1, 4, 2)
        g[:, k] = (cross_ratio(up) - cross_ratio(down)) / (2 * h)
    predicted = np.sqrt(np.mean(np.sum(g**2, axis=1)))
    assert c.slope == pytest.approx(predicted, rel=0.05)


def test_study_translation_orders_of_magnitude():
    # The study: a CR std of 0.0036 at 6 m is about 0.14 px; 0.0077 about 0.3 px.
    c = cr_std_curve(bar_image_points(CAM, 6.0, n_poses=200), np.linspace(0, 1, 11), n_trials=40)
    assert 0.08 < position_std_px(0.0036, c) < 0.2
    assert 0.18 < position_std_px(0.0077, c) < 0.4
    # the inverse is exact on the curve and extrapolates beyond it
    assert position_std_px(c.cr_std[5], c) == pytest.approx(c.sigma_px[5])
    assert position_std_px(2 * c.cr_std[-1], c) > c.sigma_px[-1]
    assert np.isnan(position_std_px(np.nan, c))
    assert mm_per_px(CAM, 6.0) == pytest.approx(6000 / 640)


def test_gradient_is_the_derivative():
    x = np.array([0.0, 0.3, 0.55, 1.0])
    cr, g = cr_gradient_1d(x)
    h = 1e-6
    num = [(cr_gradient_1d(x + h * e)[0] - cr_gradient_1d(x - h * e)[0]) / (2 * h) for e in np.eye(4)]
    assert g == pytest.approx(np.array(num), rel=1e-6)
    assert cr_gradient_1d(np.array([0, 1, 2, 3.0]))[0] == pytest.approx(4 / 3)


def test_spacing_study_searches_every_arrangement():
    s = spacing_study(step=0.01, min_gap=0.05)
    assert np.all(s.a >= 0.05 - 1e-9) and np.all(s.b - s.a >= 0.05 - 1e-9)
    # the minima really are minima of the grid, and equal spacing is on the grid's scale
    for key in ("abs_std", "rel_std", "rel_excess_std"):
        a, b, v = s.best[key]
        assert v == pytest.approx(getattr(s, key).min())
        assert v <= s.equal[key] + 1e-12
    # a symmetric problem: the scale-free optimum is symmetric about the bar's centre
    a, b, _ = s.best["rel_excess_std"]
    assert a + b == pytest.approx(1.0, abs=0.011)


def test_bad_input_is_named():
    with pytest.raises(SensitivityInputError, match="points_px"):
        cr_std_curve(np.zeros((3, 3, 2)), [0.1])
    with pytest.raises(SensitivityInputError, match="sigma_px"):
        cr_std_curve(bar_image_points(CAM, 3.0, 5), [-1.0])
    with pytest.raises(SensitivityInputError, match="distance_m"):
        bar_image_points(CAM, -3.0)
    with pytest.raises(SensitivityInputError, match="min_gap"):
        spacing_study(min_gap=0.5)
