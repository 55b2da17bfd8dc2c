"""Gap filling's fit check: the Python-float error is numpy's to the bit."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from triangulate.gaps import _fill_error, _fill_error_numpy


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 10))
def test_the_fill_error_is_numpys_to_the_bit(seed, ctx):
    """Random tracks (gaps of 1-10 frames, 1-12 measured frames each side, 1 m offsets and
    sub-millimetre wobble, so that the sums' rounding matters): the same float, for every ctx
    (8 and more: numpy's own formula)."""
    rng = np.random.default_rng(seed)
    before, after = int(rng.integers(1, 13)), int(rng.integers(1, 13))
    a = int(rng.integers(100, 100_000))
    b = a + int(rng.integers(1, 11))
    t_ok = np.r_[np.sort(a - 1 - rng.choice(30, before, replace=False)),
                 np.sort(b + rng.choice(30, after, replace=False))].astype(np.int64)
    start, v = rng.uniform(-2, 2, 3), rng.normal(0, 0.01, 3)
    xyz = start + (t_ok - a)[:, None] * v + rng.normal(0, 1e-4, (len(t_ok), 3))
    if rng.random() < 0.3:
        xyz[before:] += rng.normal(0, 0.05, 3)  # two markers joined: the lines disagree
    got = _fill_error(t_ok, xyz, before, a, b, ctx)
    want = _fill_error_numpy(t_ok, xyz, before, a, b, ctx)
    assert isinstance(got, float) and got == want and got >= 0


def test_the_fill_error_of_straight_motion_is_nothing_and_of_a_jump_is_half_of_it():
    t_ok = np.array([0, 1, 2, 3, 7, 8, 9, 10])
    xyz = np.column_stack([0.01 * t_ok, np.zeros(8), np.ones(8)])
    assert _fill_error(t_ok, xyz, 4, 4, 7, 4) < 1e-12
    xyz[4:, 1] += 0.2  # the after side 0.2 m away: lines 0.2 m apart everywhere
    assert abs(_fill_error(t_ok, xyz, 4, 4, 7, 4) - 0.1) < 1e-12
