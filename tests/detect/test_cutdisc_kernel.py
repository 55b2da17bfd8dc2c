"""The compiled cut-disc kernel (detect._cutdisc) gives what the numpy path of detect.cut_disc gives."""

import numpy as np
import pytest

import detect.cut_disc as cut_disc_module
from detect.cut_disc import cut_disc, fit_cut_discs, normal_equations

_cutdisc = pytest.importorskip("detect._cutdisc", reason="compiled kernel not built")

S = 17


@pytest.fixture
def numpy_only(monkeypatch):
    """Run with the kernel switched off, as on an install where it did not compile."""
    monkeypatch.setattr(cut_disc_module, "_cutdisc", None)


def _both(fn, *args):
    """``fn(*args)`` with the kernel and with the numpy path."""
    a = fn(*args)
    saved = cut_disc_module._cutdisc
    cut_disc_module._cutdisc = None
    try:
        b = fn(*args)
    finally:
        cut_disc_module._cutdisc = saved
    return a, b


def _windows(k, seed, smear=False):
    """``k`` noisy windows of cut (and whole) discs, the truth and the fits' inputs."""
    rng = np.random.default_rng(seed)
    x0 = rng.integers(0, 1000, k).astype(float)
    y0 = rng.integers(0, 800, k).astype(float)
    xs = x0[:, None] + np.arange(S)
    ys = y0[:, None] + np.arange(S)
    R = rng.uniform(2.5, 5.0, k)
    truth = np.column_stack([x0 + 8 + rng.uniform(-1, 1, k), y0 + 8 + rng.uniform(-1, 1, k),
                             rng.uniform(80, 200, k), rng.uniform(3, 10, k), R,
                             rng.uniform(-np.pi, np.pi, k), rng.uniform(-0.3, 0.3, k) * R])
    truth[::3, 6] = 1e6  # every third a whole disc
    q = truth
    ns = 1
    if smear:
        q = np.column_stack([truth, rng.uniform(-3, 3, (k, 2))])
        ns = 4
    mu, _ = cut_disc(q, xs, ys, 0.68, 0.5, False, ns)
    data = mu + rng.normal(0, 1.5, mu.shape)
    sw = np.full(mu.shape, 1 / 1.5)
    sw[:, :2, :3] = 0.0  # some pixels left out
    return q, data, sw, xs, ys, ns


def test_the_model_and_its_normal_equations_match_the_numpy_path():
    for smear in (False, True):
        q, data, sw, xs, ys, ns = _windows(12, 3, smear)
        for p in (q, np.column_stack([q, np.full(len(q), 0.9)]) if smear else q):
            (mu_c, _), (mu_n, _) = _both(cut_disc, p, xs, ys, 0.68, 0.5, False, ns)
            assert np.abs(mu_c - mu_n).max() < 1e-9
            (Hc, gc, cc), (Hn, gn, cn) = _both(normal_equations, p, xs, ys, data, sw, 0.68, 0.5, ns)
            np.testing.assert_allclose(Hc, Hn, rtol=1e-9, atol=1e-9 * np.abs(Hn).max())
            np.testing.assert_allclose(gc, gn, rtol=1e-8, atol=1e-8 * np.abs(gn).max())
            np.testing.assert_allclose(cc, cn, rtol=1e-9)


def _fit(q, data, sw, xs, ys, ns, reweight=None):
    k, n = q.shape
    rng = np.random.default_rng(1)
    p0 = q.copy()
    p0[:, :2] += rng.uniform(-0.4, 0.4, (k, 2))
    p0[:, 4] *= 1.1
    p0[:, 5] += 0.2
    cut = p0[:, 6] < 1e6
    p0[cut, 6] = 0.0
    lower = np.column_stack([xs[:, 0] - 0.5, ys[:, 0] - 0.5, np.full(k, 1e-6), np.full(k, -np.inf),
                             np.full(k, 0.5), np.full((k, n - 5), -np.inf)])
    upper = np.column_stack([xs[:, -1] + 0.5, ys[:, -1] + 0.5, np.full(k, np.inf),
                             np.full(k, np.inf), np.full(k, float(S)), np.full((k, n - 5), np.inf)])
    free = np.ones((k, n))
    free[~cut, 5:7] = 0.0
    return _both(fit_cut_discs, p0, data, sw, xs, ys, lower, upper, 0.68, 0.5, 12, free,
                 reweight, 1, ns)


def test_the_compiled_fit_finds_the_numpy_fits_minimum():
    """Same starts, steps and stopping rules: the same centres within the fit's tolerance."""
    for smear in (False, True):
        q, data, sw, xs, ys, ns = _windows(30, 7, smear)
        (pc, cc, _), (pn, cn, _) = _fit(q, data, sw, xs, ys, ns)
        # within a small share of the centre's own uncertainty (about 0.03 px here)
        assert np.abs(pc[:, :2] - pn[:, :2]).max() < 5e-3
        # the same minimum: costs within the stopping rule's slack (0.1 + 3e-4 cost)
        assert np.all(np.abs(cc - cn) <= 0.2 + 1e-3 * cn)
        # and near the truth
        assert np.median(np.hypot(*(pc[:, :2] - q[:, :2]).T)) < 0.1


def test_the_compiled_fit_calls_the_reweighting_as_the_numpy_one():
    q, data, sw, xs, ys, ns = _windows(20, 11)
    seen = []

    def reweight(p, rows, resid):
        seen.append((p.copy(), rows.copy(), np.asarray(resid, np.float64).copy()))
        return sw * 0.5

    (pc, cc, swc), (pn, cn, swn) = _fit(q, data, sw, xs, ys, ns, reweight)
    (p1, r1, e1), (p2, r2, e2) = seen
    np.testing.assert_array_equal(r1, r2)
    assert np.abs(p1[:, :2] - p2[:, :2]).max() < 1e-3
    assert np.abs(e1 - e2).max() < 1e-2 * np.abs(e2).max()
    np.testing.assert_allclose(swc, swn, rtol=1e-6)
    assert np.all(np.abs(cc - cn) <= 0.2 + 1e-3 * cn)
    # the cost is that under the new weights: a quarter of chi-square (about one a pixel)
    n_px = (sw > 0).sum(axis=(1, 2))
    assert 0.15 < np.median(cc / n_px) < 0.35


def test_occlusion_flags_and_centres_are_the_same_without_the_kernel(numpy_only):
    """The numpy path on a studio frame: the same blobs flagged, centres within 0.01 px."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    import bench_detect

    from detect import compute_threshold
    from detect.core import detect_blobs
    from detect.occlusion import two_hypothesis

    img = bench_detect.occluded_studio_frame()
    blobs = detect_blobs(img, compute_threshold(img, "iterative").value)
    slow = two_hypothesis(blobs)
    cut_disc_module._cutdisc = _cutdisc
    fast = two_hypothesis(blobs)
    np.testing.assert_array_equal(fast.occluded, slow.occluded)
    assert fast.occluded.sum() == 5
    assert np.abs(fast.x - slow.x).max() < 0.01 and np.abs(fast.y - slow.y).max() < 0.01
    np.testing.assert_allclose(fast.sigma, slow.sigma, rtol=0.02)


def test_costs_and_asymmetry_match_the_numpy_path():
    from detect.cut_disc import fit_costs
    from detect.motion_blur_test import asymmetry

    q, data, sw, xs, ys, ns = _windows(12, 5)
    cc, cn = _both(fit_costs, q, xs, ys, data, sw, 0.68, 0.5, ns)
    np.testing.assert_allclose(cc, cn, rtol=1e-9)
    assert np.all(cc > 0)
    mask = data - q[:, 3, None, None] > 20.0
    za, zn = _both(asymmetry, data, sw, mask, q[:, 3], q[:, 5], xs, ys)
    np.testing.assert_allclose(za, zn, rtol=1e-9, atol=1e-9)
    # cut discs are asymmetric about their centre along the edge's normal, whole ones are not
    cut = q[:, 6] < 1e6
    assert np.median(np.abs(za[cut])) > 3 * np.median(np.abs(za[~cut]))


def test_size_groups_without_the_search_are_window_groups_own():
    """The one-group shortcut gives what Blobs.window_groups gives, and defers to it otherwise."""
    from detect import compute_threshold
    from detect.core import detect_blobs
    from detect.occlusion_test import _GROUP_OVERHEAD_PX, _size_groups

    rng = np.random.default_rng(2)
    img = np.full((200, 400), 5, np.uint8)
    for i in range(30):  # spots of 1-9 px and one lit patch of 120 px
        r = int(rng.integers(1, 10))
        x, y = 12 + 12 * (i % 10) + rng.integers(0, 2), 20 + 60 * (i // 10)
        img[y - r // 2:y + r // 2 + 1, x - r // 2:x + r // 2 + 1] = 200
    img[70:190, 260:380] = 250
    blobs = detect_blobs(img, compute_threshold(img, "iterative").value)
    for index in (np.arange(blobs.n)[::-1], rng.permutation(blobs.n)[:8],
                  np.flatnonzero(blobs.area < 100)):
        fitted = np.arange(len(index))
        order = np.argsort(index, kind="stable")
        ref = [order[np.searchsorted(index[order], g)]
               for g in blobs.window_groups(pad=2, index=index, overhead_px=_GROUP_OVERHEAD_PX)]
        got = _size_groups(blobs, index, fitted, 2)
        assert len(got) == len(ref)
        for a, b in zip(got, ref):
            np.testing.assert_array_equal(index[a], index[b])
    assert len(_size_groups(blobs, np.arange(blobs.n), np.arange(blobs.n), 2)) == 2  # the patch alone


def test_the_windows_noise_and_clipped_cores_match_the_numpy_formulas():
    rng = np.random.default_rng(4)
    k, s = 6, 13
    data = rng.normal(20, 3, (k, s, s))
    mask = np.zeros((k, s, s), bool)
    mask[:, 4:9, 4:9] = True
    data[mask] += 150
    data[1, 5:8, 5:8] = 240.0  # a clipped core below full scale
    data[2, 6, 6] = 255.0      # one pixel at full scale
    ring = ~np.pad(np.ones((k, 9, 9), bool), ((0, 0), (2, 2), (2, 2)))
    ring[3] = False
    ring[3, 0, :10] = True     # a ring of 10 pixels: the pooled variance
    bg = np.nanmedian(np.where(ring, data, np.nan).reshape(k, -1), axis=1)
    bg[3] = 20.0
    use0 = rng.random((k, s, s)) > 0.05
    v, top, contrast, use = np.empty(k), np.empty(k), np.empty((k, s, s)), use0.astype(np.uint8)
    _cutdisc.prepare(data, ring.astype(np.uint8), mask.astype(np.uint8), use, bg, 7.5, 255.0,
                     v, top, contrast, k, s)
    for w in range(k):
        dev = (data[w] - bg[w])[ring[w]]
        half = (len(dev) - 1) // 2
        med = np.sort(dev)[half]
        mad = np.sort(np.abs(dev - med))[half]
        want = max((1.4826 * mad) ** 2, 1 / 12) if len(dev) >= 16 else 7.5
        assert v[w] == pytest.approx(want, rel=1e-12)
        t = data[w][mask[w]].max()
        tol = max(1.0, 2 * np.sqrt(want), 0.02 * max(t - bg[w], 0.0))
        plateau = (mask[w] & (data[w] >= t - tol)).sum() >= 3
        clip = min(t - tol if plateau else 255.0, 255.0)
        np.testing.assert_array_equal(use[w].astype(bool), use0[w] & (data[w] < clip))
        assert top[w] == t
    np.testing.assert_allclose(contrast, np.maximum(data - bg[:, None, None], 0.0))
    assert not use[1].astype(bool)[5:8, 5:8].any() and use[2].astype(bool)[5, 5]


def test_the_centres_sigma_matches_the_numpy_covariance():
    from detect.occlusion_test import _centre_sigma

    for smear in (False, True):
        q, data, sw, xs, ys, ns = _windows(10, 8, smear)
        scale = np.linspace(1.0, 3.0, len(q))
        fast, slow = _both(_centre_sigma, q, xs, ys, sw, scale, 0.68, 0.5, ns)
        np.testing.assert_allclose(fast, slow, rtol=1e-6)
        cut = q[:, 6] < 1e6  # a whole disc's edge parameters are not defined: no covariance
        assert np.all((fast[cut] > 0.005) & (fast[cut] < 0.5)) and np.isnan(fast[~cut]).all()
    # a window without pixels: no covariance
    fast, slow = _both(_centre_sigma, q[:1], xs[:1], ys[:1], 0 * sw[:1], scale[:1], 0.68, 0.5, ns)
    assert np.isnan(fast[0]) and np.isnan(slow[0])


def test_the_windows_masks_match_the_opencv_dilations():
    from detect import compute_threshold
    from detect.core import detect_blobs
    from detect.occlusion_test import _Windows

    rng = np.random.default_rng(6)
    img = rng.integers(0, 12, (120, 160)).astype(np.uint8)
    for _ in range(40):  # crowded spots: other blobs in most windows, some at the border
        x, y, r = rng.integers(0, 160), rng.integers(0, 120), rng.integers(1, 4)
        img[max(y - r, 0):y + r + 1, max(x - r, 0):x + r + 1] = 200
    blobs = detect_blobs(img, compute_threshold(img, "iterative").value)
    idx = np.arange(blobs.n)
    fast = _Windows(blobs, idx, 2)
    cut_disc_module._cutdisc = None
    try:
        slow = _Windows(blobs, idx, 2)
    finally:
        cut_disc_module._cutdisc = _cutdisc
    for name in ("data", "ring", "use"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    assert (~fast.use).any() and fast.ring.any()
