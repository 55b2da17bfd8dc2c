"""3D metrics of a triangulated bar against a bar of known geometry."""

import numpy as np
import pytest

from eval.bar3d import Bar3DInputError, bar_metrics, summarise_bar

OFFSETS = np.array([0.0, 1 / 3, 2 / 3, 1.0])


def _bars(n=50, seed=0, noise_m=0.0):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = rng.uniform(-1, 1, (n, 3))
    p = c[:, None] + (OFFSETS - 0.5)[None, :, None] * d[:, None]
    return p + noise_m * rng.standard_normal(p.shape), d


def test_perfect_bar_has_no_error():
    p, _ = _bars()
    m = bar_metrics(p, OFFSETS)
    assert m.cross_ratio == pytest.approx(np.full(50, 4 / 3))
    assert np.abs(m.length_error_mm).max() < 1e-9
    assert np.abs(m.distance_error_mm).max() < 1e-9
    assert m.straightness_rms_mm.max() < 1e-9
    assert m.pairs == ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def test_known_deformations_are_measured_in_mm():
    p, d = _bars(n=10, seed=2)
    q = p.copy()
    q[:, 3] += 0.002 * d                       # last marker 2 mm further out along the bar
    m = bar_metrics(q, OFFSETS)
    assert m.length_error_mm == pytest.approx(np.full(10, 2.0))
    k = m.pairs.index((2, 3))
    assert m.distance_error_mm[:, k] == pytest.approx(np.full(10, 2.0))
    assert m.distance_error_mm[:, m.pairs.index((0, 1))] == pytest.approx(np.zeros(10), abs=1e-9)
    assert m.straightness_rms_mm == pytest.approx(np.zeros(10), abs=1e-9)
    # a 3 mm sideways kink of marker 1: the line fit spreads it over the four markers
    perp = np.cross(d, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    r = p.copy()
    r[:, 1] += 0.003 * perp
    m2 = bar_metrics(r, OFFSETS)
    # exact value of the total-least-squares residual of one point moved by h (small h):
    # the residuals are h * (e_1 - projection on span(1, t)), t the offsets
    t = OFFSETS - OFFSETS.mean()
    e = np.array([0, 1.0, 0, 0])
    A = np.c_[np.ones(4), t]
    res = e - A @ np.linalg.lstsq(A, e, rcond=None)[0]
    assert m2.straightness_rms_mm == pytest.approx(np.full(10, 3.0 * np.sqrt(np.mean(res**2))), rel=1e-3)
    assert m2.straightness_max_mm == pytest.approx(np.full(10, 3.0 * np.abs(res).max()), rel=1e-3)


def test_missing_markers_give_nan_where_they_are_involved():
    p, _ = _bars(n=3)
    p[1, 2] = np.nan
    m = bar_metrics(p, OFFSETS, frames=[10, 11, 12])
    assert np.isnan(m.cross_ratio[1]) and np.isnan(m.straightness_rms_mm[1])
    assert np.isfinite(m.length_error_mm[1])            # the ends are there
    assert np.isnan(m.distance_error_mm[1, m.pairs.index((1, 2))])
    t = m.table()
    assert t["frame"].tolist() == [10, 11, 12]
    assert {"cross_ratio_error", "d03_error_mm", "straightness_max_mm"} <= set(t.columns)


def test_summary_over_a_take_matches_its_definition():
    p, _ = _bars(n=200, seed=4, noise_m=0.0005)         # 0.5 mm noise per coordinate
    m = bar_metrics(p, OFFSETS)
    s = summarise_bar(m)
    le = m.length_error_mm
    assert s.loc["length_error_mm", "mean"] == pytest.approx(le.mean())
    assert s.loc["length_error_mm", "std"] == pytest.approx(le.std(ddof=1))
    assert s.loc["length_error_mm", "rms"] == pytest.approx(np.sqrt(np.mean(le**2)))
    # the distance between two markers with 0.5 mm isotropic noise each: std = 0.5 * sqrt(2) mm
    assert s.loc["length_error_mm", "std_lo"] < 0.5 * np.sqrt(2) < s.loc["length_error_mm", "std_hi"]
    assert s.loc["distance_error_mm", "n"] == 200 * 6
    assert s.loc["cross_ratio_error", "mean_lo"] < 0 + 3e-3
    with pytest.raises(Bar3DInputError):
        summarise_bar("not metrics")


def test_three_marker_wand_and_bad_shapes():
    wand = np.array([[0, 0, 0], [0.15, 0, 0], [0.5, 0, 0.0]])
    m = bar_metrics(wand, (0.0, 0.15, 0.5))
    assert np.isnan(m.cross_ratio[0]) and np.isnan(m.true_cross_ratio)
    assert m.length_error_mm[0] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(Bar3DInputError, match=r"\(n_frames, 4, 3\)"):
        bar_metrics(np.zeros((5, 3, 3)), OFFSETS)
    with pytest.raises(Bar3DInputError, match="increasing"):
        bar_metrics(np.zeros((5, 4, 3)), (0, 1, 0.5, 2))
    with pytest.raises(Bar3DInputError, match="frames"):
        bar_metrics(np.zeros((5, 4, 3)), OFFSETS, frames=[1, 2])
