"""The compiled per-point passes of the ellipse fit (detect._ellipse) give the numpy path's fits."""

import numpy as np
import pytest

import detect.ellipse as ellipse_module
from detect.ellipse import fit_ellipses

pytest.importorskip("detect._ellipse", reason="compiled kernel not built")


def _points(seed, n=40):
    rng = np.random.default_rng(seed)
    xs, ys, gs = [], [], []
    for g in range(n):
        m = int(rng.integers(0, 40))  # some groups empty or too small
        t = rng.uniform(0, 2 * np.pi, m) if g % 4 else rng.uniform(0, 0.5, m)  # short arcs fail
        a, b, phi = rng.uniform(1, 8), rng.uniform(1, 8), rng.uniform(0, np.pi)
        cx, cy = rng.uniform(0, 1000, 2)
        u, v = a * np.cos(t), b * np.sin(t)
        xs.append(cx + u * np.cos(phi) - v * np.sin(phi) + rng.normal(0, 0.05, m))
        ys.append(cy + u * np.sin(phi) + v * np.cos(phi) + rng.normal(0, 0.05, m))
        gs.append(np.full(m, g))
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(gs), n


def test_compiled_ellipse_fits_equal_the_numpy_ones(monkeypatch):
    for seed in range(5):
        x, y, g, n = _points(seed)
        fast = fit_ellipses(x, y, g, n)
        with monkeypatch.context() as m:
            m.setattr(ellipse_module, "_ellipse", None)
            slow = fit_ellipses(x, y, g, n)
        np.testing.assert_array_equal(fast.ok, slow.ok)
        assert fast.ok.sum() > n // 2 and (~fast.ok).sum() > 0
        for name in ("x", "y", "semi_major", "semi_minor", "rms_px"):
            np.testing.assert_allclose(getattr(fast, name), getattr(slow, name), rtol=1e-9,
                                       atol=1e-9, equal_nan=True, err_msg=name)
        # unsorted groups take the numpy path: the same fits
        order = np.random.default_rng(seed).permutation(len(x))
        shuffled = fit_ellipses(x[order], y[order], g[order], n)
        np.testing.assert_allclose(shuffled.x, fast.x, rtol=1e-9, atol=1e-9, equal_nan=True)


def test_compiled_level_crossings_equal_the_numpy_ones(monkeypatch):
    import detect.rim as rim
    from detect.regions import Patches

    rng = np.random.default_rng(3)
    k, s = 7, 11
    yy, xx = np.mgrid[:s, :s]
    r = np.hypot(xx - rng.uniform(3, 7, (k, 1, 1)), yy - rng.uniform(3, 7, (k, 1, 1)))
    v = 10 + 100 * np.exp(-0.5 * (r / 2.0) ** 2) + rng.normal(0, 2, (k, s, s))
    v[0, :, :2] = np.nan  # outside the image
    others = np.zeros((k, s, s), bool)
    others[1, 7:, 7:] = True
    p = Patches(index=np.arange(k), x0=rng.integers(0, 500, k), y0=rng.integers(0, 500, k),
                values=v, mask=v > 50, others=others, background=np.full(k, 10.0))
    level = np.full(k, 60.0)
    fast = rim.level_crossings(p, level_dn=level)
    with monkeypatch.context() as m:
        m.setattr(rim, "_ellipse", None)
        slow = rim.level_crossings(p, level_dn=level)
    assert len(fast[0]) > 10 * k
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)
