"""Statistics of a sample of cross-ratios (or any measurements): intervals and tests of spread.

- :func:`summarise`: mean and standard deviation with their confidence
  intervals, assuming normality as the study did: Student's t for the mean,
  the chi-square distribution of ``(n - 1) s^2 / sigma^2`` for the standard
  deviation.
- :func:`f_test`: is the spread of sample ``a`` lower than that of ``b``?
  The F-test of two variances (independent, normal samples).
- :func:`pitman_morgan_test`: the same question for *paired* samples (two
  estimators run on the same images): the variances are equal exactly when
  ``a + b`` and ``a - b`` are uncorrelated.
- :func:`bootstrap_spread_test`: the same question without assuming
  normality: the bootstrap distribution of ``log(s_a / s_b)``
  (``scipy.stats.bootstrap``, resampling images jointly when paired).
- :func:`holm`: Holm's step-down adjustment of a family of p-values.

Every distribution is scipy.stats'; the tests check the numbers against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from mocap.errors import MocapError

__all__ = [
    "SpreadTest",
    "StatsInputError",
    "Summary",
    "bootstrap_spread_test",
    "f_test",
    "holm",
    "mean_interval",
    "pitman_morgan_test",
    "std_interval",
    "summarise",
]


class StatsInputError(MocapError):
    """A sample or option given to a statistic is invalid (the message names it)."""


@dataclass(frozen=True)
class Summary:
    """Mean and standard deviation of a sample with their confidence intervals.

    Attributes
    ----------
    n : int
        Finite values used.
    mean, std : float
        Sample mean and standard deviation (``ddof=1``), in the unit of the sample.
    mean_ci, std_ci : (float, float)
        Confidence intervals of the mean (Student t) and of the standard
        deviation (chi-square); NaN when ``n < 2``.
    confidence : float
        Their confidence level (0.95 for 95%).
    """

    n: int
    mean: float
    std: float
    mean_ci: tuple[float, float]
    std_ci: tuple[float, float]
    confidence: float = 0.95


@dataclass(frozen=True)
class SpreadTest:
    """Result of a one-sided test of ``H1: spread(a) < spread(b)``.

    Attributes
    ----------
    method : str
        ``"F"``, ``"Pitman-Morgan"`` or ``"bootstrap"``.
    ratio : float
        ``s_a / s_b``, the ratio of the standard deviations.
    ratio_ci : (float, float)
        Two-sided confidence interval of that ratio at ``confidence``.
    p_value : float
        One-sided p-value of ``H0: spread(a) >= spread(b)``.
    n_a, n_b : int
        Sample sizes (equal when paired).
    confidence : float
    """

    method: str
    ratio: float
    ratio_ci: tuple[float, float]
    p_value: float
    n_a: int
    n_b: int
    confidence: float = 0.95

    def significant(self, alpha: float = 0.05) -> bool:
        """Whether ``p_value < alpha``."""
        return bool(self.p_value < alpha)


# ---------------------------------------------------------------------- checks
def _sample(values, name: str, nan_policy: str = "raise", min_n: int = 1) -> np.ndarray:
    if nan_policy not in ("raise", "omit"):
        raise StatsInputError(f"nan_policy must be 'raise' or 'omit', got {nan_policy!r}")
    try:
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise StatsInputError(f"{name} must be numbers, got {type(values).__name__}") from None
    if v.ndim != 1:
        raise StatsInputError(f"{name} must be one-dimensional (n,), got shape {v.shape}")
    ok = np.isfinite(v)
    if not ok.all():
        if nan_policy == "raise":
            raise StatsInputError(f"{name} has {int((~ok).sum())} non-finite values "
                                  "(pass nan_policy='omit' to drop them)")
        v = v[ok]
    if len(v) < min_n:
        raise StatsInputError(f"{name} needs at least {min_n} finite values, got {len(v)}")
    return v


def _confidence(confidence: float) -> float:
    if not (0.0 < confidence < 1.0):
        raise StatsInputError(f"confidence must be in (0, 1), got {confidence}")
    return float(confidence)


# ---------------------------------------------------------------------- intervals
def mean_interval(values, confidence: float = 0.95) -> tuple[float, float]:
    """Student-t confidence interval of the mean of a normal sample.

    Parameters
    ----------
    values : (n,) float
        The sample, finite, ``n >= 2``.
    confidence : float

    Returns
    -------
    (float, float)
        ``mean -/+ t_{(1+c)/2, n-1} s / sqrt(n)``.

    Examples
    --------
    >>> lo, hi = mean_interval([1.0, 2.0, 3.0])
    >>> round(lo, 4), round(hi, 4)
    (-0.4841, 4.4841)
    """
    v = _sample(values, "values", min_n=2)
    c = _confidence(confidence)
    n = len(v)
    half = sps.t.ppf(0.5 + c / 2, n - 1) * v.std(ddof=1) / np.sqrt(n)
    m = v.mean()
    return float(m - half), float(m + half)


def std_interval(values, confidence: float = 0.95) -> tuple[float, float]:
    """Chi-square confidence interval of the standard deviation of a normal sample.

    Parameters
    ----------
    values : (n,) float
        The sample, finite, ``n >= 2``.
    confidence : float

    Returns
    -------
    (float, float)
        ``s sqrt((n-1) / chi2_{(1+c)/2, n-1})`` to ``s sqrt((n-1) / chi2_{(1-c)/2, n-1})``.

    Examples
    --------
    >>> lo, hi = std_interval(np.arange(60.0))
    >>> round(lo, 3), round(hi, 3)
    (14.803, 21.3)
    """
    v = _sample(values, "values", min_n=2)
    c = _confidence(confidence)
    df = len(v) - 1
    ss = df * v.var(ddof=1)
    lo = np.sqrt(ss / sps.chi2.ppf(0.5 + c / 2, df))
    hi = np.sqrt(ss / sps.chi2.ppf(0.5 - c / 2, df))
    return float(lo), float(hi)


def summarise(values, confidence: float = 0.95, nan_policy: str = "raise") -> Summary:
    """Mean and standard deviation of a sample, with their confidence intervals.

    Parameters
    ----------
    values : (n,) float
        The sample (for example the cross-ratios of one set and estimator).
    confidence : float
        Level of both intervals.
    nan_policy : {"raise", "omit"}
        What to do with non-finite values (images where the bar was not found).

    Returns
    -------
    Summary
        With ``n = 1`` the std and the intervals are NaN.

    Raises
    ------
    StatsInputError
        For a sample that is not 1-D numbers, has no finite value, or has
        non-finite values under ``nan_policy="raise"``; for a bad confidence.
    """
    v = _sample(values, "values", nan_policy, min_n=1)
    c = _confidence(confidence)
    nan2 = (float("nan"), float("nan"))
    if len(v) < 2:
        return Summary(n=len(v), mean=float(v.mean()), std=float("nan"), mean_ci=nan2,
                       std_ci=nan2, confidence=c)
    return Summary(n=len(v), mean=float(v.mean()), std=float(v.std(ddof=1)),
                   mean_ci=mean_interval(v, c), std_ci=std_interval(v, c), confidence=c)


# ---------------------------------------------------------------------- tests of spread
def f_test(a, b, confidence: float = 0.95) -> SpreadTest:
    """F-test of ``H1: var(a) < var(b)`` for independent normal samples.

    Parameters
    ----------
    a, b : (n_a,), (n_b,) float
        Finite samples, each of at least 2 values.
    confidence : float
        Level of the interval of ``s_a / s_b``.

    Returns
    -------
    SpreadTest
        ``p_value = F.cdf(s_a^2 / s_b^2; n_a - 1, n_b - 1)``; the interval of the
        ratio of standard deviations from the F quantiles.
    """
    x = _sample(a, "a", min_n=2)
    y = _sample(b, "b", min_n=2)
    c = _confidence(confidence)
    d1, d2 = len(x) - 1, len(y) - 1
    f = x.var(ddof=1) / y.var(ddof=1)
    lo = f / sps.f.ppf(0.5 + c / 2, d1, d2)
    hi = f / sps.f.ppf(0.5 - c / 2, d1, d2)
    return SpreadTest("F", float(np.sqrt(f)), (float(np.sqrt(lo)), float(np.sqrt(hi))),
                      float(sps.f.cdf(f, d1, d2)), len(x), len(y), c)


def _paired(a, b) -> tuple[np.ndarray, np.ndarray]:
    x = _sample(a, "a", min_n=3)
    y = _sample(b, "b", min_n=3)
    if len(x) != len(y):
        raise StatsInputError(f"paired samples must have equal lengths, got {len(x)} and {len(y)}")
    return x, y


def pitman_morgan_test(a, b, confidence: float = 0.95) -> SpreadTest:
    """Pitman-Morgan test of ``H1: var(a) < var(b)`` for paired normal samples.

    ``cov(a + b, a - b) = var(a) - var(b)``, so the variances are equal exactly
    when the sum and the difference are uncorrelated; their Pearson
    correlation ``r`` is tested with ``t = r sqrt((n-2) / (1-r^2))``, ``n - 2``
    degrees of freedom (one-sided: ``r < 0``). The interval of ``s_a / s_b``
    inverts the same test: with ``F = s_a^2 / s_b^2``, ``k = 1 + 2 t_q^2 (1 - r_ab^2) / (n-2)``,
    the bounds are ``F (k -/+ sqrt(k^2 - 1))``, square-rooted.

    Parameters
    ----------
    a, b : (n,) float
        Paired finite samples (value ``i`` of each from the same image), ``n >= 3``.
    confidence : float

    Returns
    -------
    SpreadTest
    """
    x, y = _paired(a, b)
    c = _confidence(confidence)
    n = len(x)
    s, d = x + y, x - y
    r = float(np.corrcoef(s, d)[0, 1]) if s.std() > 0 and d.std() > 0 else 0.0
    r = float(np.clip(r, -1.0, 1.0))
    df = n - 2
    with np.errstate(divide="ignore"):
        t = r * np.sqrt(df / max(1.0 - r * r, 1e-300))
    p = float(sps.t.cdf(t, df))
    f = x.var(ddof=1) / y.var(ddof=1)
    r_ab = np.corrcoef(x, y)[0, 1] if x.std() > 0 and y.std() > 0 else 0.0
    tq = sps.t.ppf(0.5 + c / 2, df)
    k = 1.0 + 2.0 * tq * tq * (1.0 - r_ab * r_ab) / df
    root = np.sqrt(k * k - 1.0)
    return SpreadTest("Pitman-Morgan", float(np.sqrt(f)),
                      (float(np.sqrt(f * (k - root))), float(np.sqrt(f * (k + root)))),
                      p, n, n, c)


_TINY_VAR = 1e-300  # a resample of identical values has no spread: floored, so log is finite


def _log_std_ratio(x, y, axis=-1):
    vx = np.maximum(np.var(x, axis=axis, ddof=1), _TINY_VAR)
    vy = np.maximum(np.var(y, axis=axis, ddof=1), _TINY_VAR)
    return 0.5 * (np.log(vx) - np.log(vy))


def bootstrap_spread_test(a, b, paired: bool = False, n_resamples: int = 4999,
                          confidence: float = 0.95, seed: int | None = 0) -> SpreadTest:
    """Bootstrap test of ``H1: spread(a) < spread(b)`` that does not assume normality.

    The statistic is ``log(s_a / s_b)``; its bootstrap distribution comes from
    ``scipy.stats.bootstrap`` (percentile method), resampling each sample on
    its own, or the pairs jointly when ``paired``. The one-sided p-value is the
    share of bootstrap values at or above zero (the inversion of the
    percentile interval: the upper one-sided ``1 - alpha`` bound is below zero
    exactly when ``p < alpha``), with the usual ``+1`` so it is never zero.

    Parameters
    ----------
    a, b : (n_a,), (n_b,) float
        Finite samples of at least 3 values (equal lengths when ``paired``).
    paired : bool
        Value ``i`` of ``a`` and of ``b`` come from the same image.
    n_resamples : int
        Bootstrap resamples.
    confidence : float
        Level of the interval of ``s_a / s_b``.
    seed : int or None
        Seed of the resampling (the same seed gives the same answer).

    Returns
    -------
    SpreadTest
    """
    if paired:
        x, y = _paired(a, b)
    else:
        x, y = _sample(a, "a", min_n=3), _sample(b, "b", min_n=3)
    c = _confidence(confidence)
    if int(n_resamples) != n_resamples or n_resamples < 99:
        raise StatsInputError(f"n_resamples must be an integer of at least 99, got {n_resamples}")
    res = sps.bootstrap((x, y), _log_std_ratio, paired=paired, vectorized=True,
                        n_resamples=int(n_resamples), confidence_level=c, method="percentile",
                        rng=np.random.default_rng(seed))
    boot = np.asarray(res.bootstrap_distribution)
    p = (np.count_nonzero(boot >= 0.0) + 1) / (len(boot) + 1)
    lo, hi = res.confidence_interval
    return SpreadTest("bootstrap", float(np.exp(_log_std_ratio(x, y))),
                      (float(np.exp(lo)), float(np.exp(hi))), float(p), len(x), len(y), c)


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values.

    Parameters
    ----------
    p_values : (m,) float
        Unadjusted p-values in [0, 1].

    Returns
    -------
    (m,) float64
        Adjusted p-values, in the input order: reject hypothesis ``i`` at
        family-wise level ``alpha`` when ``adjusted[i] < alpha``.

    Examples
    --------
    >>> holm([0.01, 0.04, 0.03]).round(3).tolist()
    [0.03, 0.06, 0.06]
    """
    p = _sample(p_values, "p_values", min_n=0)
    if np.any((p < 0) | (p > 1)):
        raise StatsInputError("p_values must lie in [0, 1]")
    m = len(p)
    order = np.argsort(p, kind="stable")
    adj = np.maximum.accumulate((m - np.arange(m)) * p[order])
    out = np.empty(m)
    out[order] = np.minimum(adj, 1.0)
    return out
