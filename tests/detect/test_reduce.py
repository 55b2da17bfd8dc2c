"""detect.reduce gives numpy's median and nan_to_num(nan=0) bit for bit."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from detect.reduce import median, nan_to_zero


@settings(max_examples=300, deadline=None)
@given(values=st.lists(st.one_of(st.floats(-1e300, 1e300), st.sampled_from([np.nan, np.inf, -np.inf])),
                       min_size=0, max_size=40))  # pixel sums: no pair of middles overflows
def test_median_and_nan_to_zero_equal_numpy(values):
    x = np.array(values, np.float64)
    with np.errstate(invalid="ignore"):  # inf and -inf in the middle: NaN on both sides
        expected = float(np.median(x)) if len(x) else float("nan")
        got = median(x)
    assert got == expected or (np.isnan(got) and np.isnan(expected))
    np.testing.assert_array_equal(nan_to_zero(x), np.nan_to_num(x, nan=0.0))


def test_median_of_integers_is_their_float_median():
    levels = np.array([[29, 31, 30], [28, 31, 33]], np.int64)
    assert median(levels) == 30.5 == float(np.median(levels))
