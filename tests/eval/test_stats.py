"""Statistics of the cross-ratio study, against scipy.stats and against known truth."""

import numpy as np
import pytest
from scipy import stats as sps

from eval.stats import (
    StatsInputError,
    bootstrap_spread_test,
    f_test,
    holm,
    mean_interval,
    pitman_morgan_test,
    std_interval,
    summarise,
)


def _sample(n=60, seed=0, scale=0.003, loc=4 / 3):
    return np.random.default_rng(seed).normal(loc, scale, n)


def test_summary_agrees_with_scipy():
    v = _sample()
    s = summarise(v)
    assert s.n == 60
    assert s.mean == pytest.approx(np.mean(v))
    assert s.std == pytest.approx(np.std(v, ddof=1))
    lo, hi = sps.t.interval(0.95, len(v) - 1, loc=np.mean(v), scale=sps.sem(v))
    assert s.mean_ci == pytest.approx((lo, hi), rel=1e-12)
    # scipy's Bayesian intervals with Jeffreys' prior coincide with the frequentist ones:
    # the mean's with Student's t, the std's with the chi-square interval.
    mean_b, _, std_b = sps.bayes_mvs(v, alpha=0.95)
    assert s.mean_ci == pytest.approx(mean_b.minmax, rel=1e-9)
    assert s.std_ci == pytest.approx(std_b.minmax, rel=1e-9)


def test_std_interval_is_the_chi_square_one():
    v = _sample(n=25, seed=3)
    lo, hi = std_interval(v, 0.9)
    df = len(v) - 1
    s2 = np.var(v, ddof=1)
    assert lo**2 == pytest.approx(df * s2 / sps.chi2.ppf(0.95, df))
    assert hi**2 == pytest.approx(df * s2 / sps.chi2.ppf(0.05, df))


def test_intervals_cover_the_truth_at_their_level():
    rng = np.random.default_rng(7)
    x = rng.normal(1.0, 2.0, (1000, 12))
    cover_m = cover_s = 0
    for row in x:
        lo, hi = mean_interval(row)
        cover_m += lo <= 1.0 <= hi
        lo, hi = std_interval(row)
        cover_s += lo <= 2.0 <= hi
    # 95% +- 3 binomial standard deviations (about 2%)
    assert abs(cover_m / 1000 - 0.95) < 0.021
    assert abs(cover_s / 1000 - 0.95) < 0.021


def test_summary_nan_policy_and_bad_input():
    v = np.r_[_sample(10), np.nan]
    with pytest.raises(StatsInputError, match="non-finite"):
        summarise(v)
    assert summarise(v, nan_policy="omit").n == 10
    one = summarise([1.0])
    assert one.n == 1 and np.isnan(one.std) and np.isnan(one.std_ci[0])
    with pytest.raises(StatsInputError, match="one-dimensional"):
        summarise(np.zeros((3, 2)))
    with pytest.raises(StatsInputError, match="confidence"):
        summarise([1.0, 2.0], confidence=1.5)
    with pytest.raises(StatsInputError, match="at least 1"):
        summarise([np.nan], nan_policy="omit")


def test_f_test_agrees_with_scipy_and_its_interval_inverts_it():
    a, b = _sample(40, 1, 0.002), _sample(50, 2, 0.003)
    t = f_test(a, b)
    f = np.var(a, ddof=1) / np.var(b, ddof=1)
    assert t.p_value == pytest.approx(sps.f.cdf(f, 39, 49))
    assert t.ratio == pytest.approx(np.sqrt(f))
    # At the interval's upper end the one-sided test sits exactly at 2.5%.
    hi = t.ratio_ci[1]
    assert sps.f.cdf(f / hi**2, 39, 49) == pytest.approx(0.025)
    assert t.significant()
    assert not f_test(b, a).significant()


def test_f_test_rejects_at_its_level_under_the_null():
    rng = np.random.default_rng(11)
    p = np.array([f_test(rng.normal(size=30), rng.normal(size=30)).p_value for _ in range(1000)])
    assert abs((p < 0.05).mean() - 0.05) < 0.021  # 3 binomial standard deviations
    # and detects a 30% smaller spread most of the time with 60 values
    p1 = np.array([f_test(0.7 * rng.normal(size=60), rng.normal(size=60)).p_value
                   for _ in range(200)])
    assert (p1 < 0.05).mean() > 0.8


def test_pitman_morgan_is_a_correlation_test_and_uses_the_pairing():
    # the image's own error (pose, pixel phase) is shared by both estimators; theirs differ
    rng = np.random.default_rng(5)
    common = rng.normal(0, 2.0, 600)
    a = common + rng.normal(0, 0.05, 600)
    b = common + rng.normal(0, 0.5, 600)
    t = pitman_morgan_test(a, b)
    r, _ = sps.pearsonr(a + b, a - b)
    tt = r * np.sqrt(598 / (1 - r**2))
    assert t.p_value == pytest.approx(sps.t.cdf(tt, 598))
    assert t.significant()
    # the F-test, blind to the pairing, cannot see this difference
    assert not f_test(a, b).significant()
    # at the interval's ends the rescaled samples are exactly at the two-sided 5% boundary
    for end in t.ratio_ci:
        r_end, _ = sps.pearsonr(a / end + b, a / end - b)
        t_end = r_end * np.sqrt(598 / (1 - r_end**2))
        assert abs(t_end) == pytest.approx(sps.t.ppf(0.975, 598), rel=1e-6)
    with pytest.raises(StatsInputError, match="equal lengths"):
        pitman_morgan_test(a, b[:-1])


def test_bootstrap_test_detects_a_lower_spread_and_is_reproducible():
    rng = np.random.default_rng(2)
    a = rng.laplace(0, 0.6, 60)
    b = rng.laplace(0, 1.0, 60)
    t1 = bootstrap_spread_test(a, b, seed=4)
    t2 = bootstrap_spread_test(a, b, seed=4)
    assert t1 == t2
    assert t1.ratio == pytest.approx(np.std(a, ddof=1) / np.std(b, ddof=1))
    assert t1.ratio_ci[0] < t1.ratio < t1.ratio_ci[1]
    assert t1.significant()
    assert not bootstrap_spread_test(b, a, seed=4).significant()
    # the interval is scipy's percentile interval of log(s_a/s_b)
    res = sps.bootstrap((a, b), lambda x, y, axis=-1: 0.5 * np.log(np.var(x, ddof=1, axis=axis)
                                                                   / np.var(y, ddof=1, axis=axis)),
                        n_resamples=4999, method="percentile", rng=np.random.default_rng(4))
    assert t1.ratio_ci == pytest.approx(tuple(np.exp(res.confidence_interval)))


def test_bootstrap_is_near_its_level_on_heavy_tails_where_the_f_test_is_not():
    rng = np.random.default_rng(9)
    n_rep = 150
    rej_boot = rej_f = 0
    for _ in range(n_rep):
        a, b = rng.standard_t(3, 60), rng.standard_t(3, 60)
        rej_boot += bootstrap_spread_test(a, b, n_resamples=499, seed=None).p_value < 0.05
        rej_f += f_test(a, b).p_value < 0.05
    # Student t with 3 degrees of freedom: the F-test rejects a true null far too often.
    assert rej_f / n_rep > 0.12
    assert rej_boot / n_rep < 0.12


def test_paired_bootstrap_uses_the_pairing():
    rng = np.random.default_rng(5)
    common = rng.normal(0, 2.0, 600)
    a = common + rng.normal(0, 0.05, 600)
    b = common + rng.normal(0, 0.5, 600)
    assert bootstrap_spread_test(a, b, paired=True).significant()
    assert not bootstrap_spread_test(a, b, paired=False).significant()


def test_holm_against_its_definition():
    p = np.array([0.01, 0.04, 0.03, 0.5])
    adj = holm(p)
    # sorted 0.01, 0.03, 0.04, 0.5 times 4, 3, 2, 1 -> 0.04, 0.09, 0.08 -> monotone 0.09, 0.5
    assert adj.tolist() == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert holm([]).shape == (0,)
    with pytest.raises(StatsInputError, match=r"\[0, 1\]"):
        holm([1.2])
