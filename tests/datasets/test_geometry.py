"""Occluder geometry against brute force."""

import numpy as np

from datasets.geometry import CylinderOccluder, segment_distances


def test_segment_distances_match_dense_sampling():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (40, 3))
    q = rng.uniform(-1, 1, (40, 3))
    a, b = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    s = np.linspace(0, 1, 801)
    seg2 = a + np.outer(s, b - a)
    got = segment_distances(p, q, a, b)
    for i in range(40):
        seg1 = p[i] + np.outer(s, q[i] - p[i])
        brute = np.min(np.linalg.norm(seg1[:, None] - seg2[None], axis=2))
        assert got[i] <= brute + 1e-12 and got[i] > brute - 3e-3
    # Degenerate second segment (a point) and parallel segments.
    d = segment_distances(p, q, a, a)
    brute = [np.min(np.linalg.norm(p[i] + np.outer(s, q[i] - p[i]) - a, axis=1)) for i in range(40)]
    np.testing.assert_allclose(d, brute, atol=3e-3)
    par = segment_distances(np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 1.0, 0.0]]),
                            np.zeros(3), np.array([2.0, 0, 0]))
    np.testing.assert_allclose(par, [1.0])


def test_cylinder_hits_match_a_dense_march():
    cyl = CylinderOccluder((0.0, -0.3, 1.0), (0.1, 0.3, 1.2), 0.05)
    rng = np.random.default_rng(1)
    dirs = rng.normal((0.0, 0.0, 1.0), 0.25, (300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t = cyl.hit_distance(np.zeros(3), dirs)
    assert np.isfinite(t).sum() > 20
    # March each ray and find where it first enters the capped cylinder.
    steps = np.linspace(0, 3, 30001)
    axis = cyl.p1 - cyl.p0
    L = np.linalg.norm(axis)
    u = axis / L
    for k in range(len(dirs)):
        pts = np.outer(steps, dirs[k]) - cyl.p0
        s = pts @ u
        r = np.linalg.norm(pts - np.outer(s, u), axis=1)
        inside = (s >= 0) & (s <= L) & (r <= cyl.radius_m)
        if inside.any():
            assert abs(t[k] - steps[np.argmax(inside)]) < 2e-4
        else:
            assert not np.isfinite(t[k])
