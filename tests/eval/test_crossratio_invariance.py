"""The cross-ratio is a projective invariant (hypothesis), 4/3 for equal spacing."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from eval import cross_ratio, order_collinear

finite = st.floats(-1.0, 1.0, allow_nan=False)


def _homography(entries):
    H = np.eye(3) + np.asarray(entries, dtype=float).reshape(3, 3)
    return H


def _apply(H, p):
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:]


@settings(max_examples=200, deadline=None)
@given(positions=st.lists(st.floats(-5, 5, allow_nan=False), min_size=4, max_size=4, unique=True),
       h=st.lists(finite, min_size=9, max_size=9),
       origin=st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
       angle=st.floats(0, 2 * np.pi))
def test_cross_ratio_is_unchanged_by_any_projective_map(positions, h, origin, angle):
    t = np.sort(np.asarray(positions))
    assume(np.min(np.diff(t)) > 0.05)
    d = np.array([np.cos(angle), np.sin(angle)])
    p = np.asarray(origin) + t[:, None] * d
    H = _homography(h)
    assume(abs(np.linalg.det(H)) > 0.05)
    w = np.c_[p, np.ones(4)] @ H.T
    # the line must not cross the line at infinity between the points (the order is kept)
    assume(np.all(w[:, 2] > 0.05) or np.all(w[:, 2] < -0.05))
    q = _apply(H, p)
    spread = np.min(np.linalg.norm(np.diff(q, axis=0), axis=1)) / np.ptp(q, axis=0).max()
    assume(spread > 1e-3)
    assert float(cross_ratio(q)) == pytest.approx(float(cross_ratio(p)), rel=1e-6)
    # and of the points put back in order along their image line
    ordered, order = order_collinear(q[::-1])
    assert float(cross_ratio(ordered)) == pytest.approx(float(cross_ratio(p)), rel=1e-6)


@given(start=st.floats(-100, 100), step=st.floats(0.1, 100), angle=st.floats(0, 2 * np.pi),
       dim=st.sampled_from([2, 3]))
def test_equal_spacing_gives_four_thirds(start, step, angle, dim):
    d = np.zeros(dim)
    d[0], d[1] = np.cos(angle), np.sin(angle)
    p = start + step * np.arange(4)[:, None] * d
    assert float(cross_ratio(p)) == pytest.approx(4 / 3, rel=1e-9)


def test_vectorised_and_the_studys_worked_example():
    # The study's image example, (i, j) = (row, column): CR = 1.32.
    ij = np.array([[187, 198], [255, 200], [325, 202], [394, 204]], dtype=float)
    assert float(cross_ratio(ij)) == pytest.approx(1.32, abs=0.005)
    batch = np.stack([ij, ij[:, ::-1], np.c_[np.arange(4.0), np.zeros(4), np.zeros(4)][:, :2]])
    out = cross_ratio(batch)
    assert out.shape == (3,)
    assert out[0] == pytest.approx(out[1]) and out[2] == pytest.approx(4 / 3)
    assert cross_ratio(np.zeros((5, 2, 4, 3))).shape == (5, 2)
    with pytest.raises(ValueError, match="4, D"):
        cross_ratio(np.zeros((3, 2)))
