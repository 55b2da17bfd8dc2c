"""The compiled kernel triangulate._solve against the numpy path of triangulate.linear (and the truth)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import Rig
from datasets.rigs import default_studio
from triangulate import TriangulationInputError, linear, rig_arrays, triangulate_full, views
from triangulate.views import undistort_rows, undistort_views

pytest.importorskip("triangulate._solve")

RIG = default_studio()


def _strong_lens_rig() -> Rig:
    """The default studio with far stronger (and tangential) distortion on every camera."""
    cams = [c.replace(dist=np.array([-0.28, 0.12, 0.004, -0.003, -0.03]) * (1 + 0.1 * i))
            for i, c in enumerate(RIG.cameras)]
    return Rig(cams)


STRONG = _strong_lens_rig()


def _volume_points(rng, n):
    """Points in the capture volume (within 1.2 m of the axis, 0.1 to 2 m up), (n, 3) m."""
    r = 1.2 * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.1, 2.0, n)])


def _numpy_only(m):
    """Switch the kernel off (triangulation and undistortion), as on an install without it."""
    m.setattr(linear, "_solve", None)
    m.setattr(views, "_solve", None)


def _both(monkeypatch, rig, p, **options):
    """(kernel, numpy) results of triangulate_full on the same input."""
    assert linear._solve is not None
    kernel = triangulate_full(rig, p, **options)
    with monkeypatch.context() as m:
        _numpy_only(m)
        reference = triangulate_full(rig, p, **options)
    return kernel, reference


def _assert_same(a, b):
    assert np.array_equal(a.status, b.status)
    assert np.array_equal(a.used, b.used)
    assert np.array_equal(a.n_views, b.n_views)
    assert a.n_views.dtype == b.n_views.dtype and a.status.dtype == b.status.dtype
    np.testing.assert_allclose(a.points, b.points, rtol=0, atol=1e-9)  # NaN where NaN
    np.testing.assert_allclose(a.rms_px, b.rms_px, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.residuals_px, b.residuals_px, rtol=0, atol=1e-9)
    assert np.array_equal(np.isnan(a.cov_m2), np.isnan(b.cov_m2))
    ok = np.isfinite(b.cov_m2).all(axis=(1, 2))
    scale = np.abs(b.cov_m2[ok]).max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(a.cov_m2[ok] - b.cov_m2[ok]) <= 1e-9 * scale)


def _observe(rig, rng, n, noise_px=0.0, hide=0.0):
    X = _volume_points(rng, n)
    p = rig.project(X)
    if noise_px:
        p = p + rng.normal(0, noise_px, p.shape)
    p[rng.random(p.shape[:2]) < hide] = np.nan
    return X, p


def _outliers(rng, p, fraction, lo=5.0, hi=30.0):
    """Move a fraction of the seen views by lo-hi px in random directions; returns the moved mask."""
    p = p.copy()
    moved = np.isfinite(p[..., 0]) & (rng.random(p.shape[:2]) < fraction)
    phi = rng.uniform(0, 2 * np.pi, moved.sum())
    p[moved] += rng.uniform(lo, hi, moved.sum())[:, None] * np.column_stack([np.cos(phi), np.sin(phi)])
    return p, moved


@pytest.mark.parametrize("refine", [True, False])
def test_noise_free_points_recovered_exactly_as_numpy(monkeypatch, refine):
    rng = np.random.default_rng(0)
    X, p = _observe(RIG, rng, 400, hide=0.4)
    p[1:, 0] = np.nan  # seen by one camera: status 1, never invented
    p[:, 1] = np.nan  # by none
    a, b = _both(monkeypatch, RIG, p, refine=refine)
    _assert_same(a, b)
    seen = np.isfinite(p[..., 0]).sum(axis=0)
    assert np.array_equal(a.status == 1, seen < 2) and a.status[:2].tolist() == [1, 1]
    ok = seen >= 2
    assert np.abs(a.points[ok] - X[ok]).max() < 1e-9
    assert np.isnan(a.points[~ok]).all() and (a.n_views[~ok] == 0).all() and not a.used[:, ~ok].any()


@pytest.mark.parametrize("rig", [RIG, STRONG], ids=["studio", "strong-lens"])
@pytest.mark.parametrize("refine,covariance", [(True, True), (False, True), (True, False)])
def test_noisy_points_with_per_view_sigma(monkeypatch, rig, refine, covariance):
    rng = np.random.default_rng(1)
    X, p = _observe(rig, rng, 600, noise_px=0.2, hide=0.3)
    sigma = rng.uniform(0.05, 0.5, p.shape[:2])
    a, b = _both(monkeypatch, rig, p, refine=refine, sigma_px=sigma, _covariance=covariance)
    _assert_same(a, b)
    assert np.isnan(a.cov_m2).all() != covariance
    ok = a.ok
    assert ok.mean() > 0.95 and np.sqrt(np.mean((a.points[ok] - X[ok]) ** 2)) < 1e-3  # within the noise


def test_strong_lens_rig_undistortion_and_exact_recovery(monkeypatch):
    """Observations near the corners of a strongly distorted lens, some needing the slow undistortion."""
    rng = np.random.default_rng(2)
    X, p = _observe(STRONG, rng, 500, hide=0.2)
    cams = rig_arrays(STRONG)
    with monkeypatch.context() as m:
        _numpy_only(m)
        nrm = undistort_views(cams, p)
    a, b = _both(monkeypatch, STRONG, p)
    _assert_same(a, b)
    ok = np.isfinite(nrm[..., 0]).sum(axis=0) >= 2
    assert np.abs(a.points[ok] - X[ok]).max() < 1e-8
    # The kernel's own undistortion (three Newton steps, then the slow path) is the numpy one.
    out = np.empty_like(p)
    slow = np.empty(p.shape[:2], dtype=bool)
    linear._solve.undistort(cams.kernel_params, p, out, slow)
    fine = ~slow
    np.testing.assert_allclose(out[fine], nrm[fine], rtol=0, atol=1e-14)
    # An extreme lens where three steps do not reach 1e-12: the slow path recomputes those views.
    wild = Rig([c.replace(dist=[0.9, -0.6, 0.05, 0.05, 0.5]) for c in RIG.cameras])
    Xw, pw = _observe(wild, rng, 300)
    slow = np.empty(pw.shape[:2], dtype=bool)
    linear._solve.undistort(rig_arrays(wild).kernel_params, pw, np.empty_like(pw), slow)
    assert slow.any()
    a, b = _both(monkeypatch, wild, pw)
    _assert_same(a, b)


def test_undistort_rows_of_mixed_cameras_is_the_numpy_one(monkeypatch):
    """The kernel's undistortion of observations of mixed cameras (triangulate.views.undistort_rows)."""
    rng = np.random.default_rng(7)
    for rig in (RIG, STRONG):  # through undistort_rows: the kernel, its slow rows again, as numpy
        cams = rig_arrays(rig)
        X, p = _observe(rig, rng, 100, hide=0.2)
        cam = rng.integers(0, len(rig), 333)
        xy = p[cam, rng.integers(0, 100, 333)]
        with_kernel = undistort_rows(cams, cam, xy)
        with monkeypatch.context() as m:
            m.setattr(views, "_solve", None)
            numpy_only = undistort_rows(cams, cam, xy)
        np.testing.assert_allclose(with_kernel, numpy_only, rtol=0, atol=1e-14)
        assert np.array_equal(np.isnan(with_kernel), np.isnan(numpy_only))
    monkeypatch.setattr(views, "_solve", None)  # the reference below: numpy
    for rig in (RIG, STRONG):
        cams = rig_arrays(rig)
        X, p = _observe(rig, rng, 100, hide=0.2)
        cam = rng.integers(0, len(rig), 333)
        xy = p[cam, rng.integers(0, 100, 333)]
        out = np.empty((333, 2))
        slow = np.empty(333, dtype=bool)
        n_slow = linear._solve.undistort_rows(cams.kernel_params, cam.astype(np.int64), xy, out, slow)
        assert n_slow == slow.sum()
        ref = undistort_rows(cams, cam, xy)
        np.testing.assert_allclose(out[~slow], ref[~slow], rtol=0, atol=1e-14)
        # The truth: distorting the result again gives the observation back.
        fine = np.isfinite(out[:, 0]) & ~slow
        for c, camera in enumerate(rig):
            mine = fine & (cam == c)
            assert np.abs(camera.normalized_to_pixels(out[mine]) - xy[mine]).max() < 1e-6
    far = np.full(333, 99, dtype=np.int64)
    with pytest.raises(ValueError, match="camera index"):
        linear._solve.undistort_rows(cams.kernel_params, far, xy, out, slow)


@pytest.mark.parametrize("refine", [True, False])
def test_robust_views_match_numpy_and_drop_the_moved_views(monkeypatch, refine):
    rng = np.random.default_rng(3)
    X, p = _observe(RIG, rng, 800, noise_px=0.05, hide=0.2)
    po, moved = _outliers(rng, p, 0.12)
    # Points with only two views, which disagree: status 3.
    po[:, :5] = RIG.project(X[:5])
    po[2:, :5] = np.nan
    po[1, :5] += (0.0, 25.0)
    a, b = _both(monkeypatch, RIG, po, robust=True, threshold_px=1.0, refine=refine)
    _assert_same(a, b)
    assert (a.status[:5] == 3).all() and np.isnan(a.points[:5]).all()
    seen = np.isfinite(po[..., 0])
    clean = (seen & ~moved).sum(axis=0) >= 3  # enough good views for the best pair to find them
    clean[:5] = False
    assert np.array_equal(a.used[:, clean], (seen & ~moved)[:, clean])
    assert np.abs(a.points[clean] - X[clean]).max() < 2e-3
    # And without the robust option the same moved views are kept, as in numpy.
    a, b = _both(monkeypatch, RIG, po, refine=refine)
    _assert_same(a, b)


def test_blocks_larger_than_the_block(monkeypatch):
    """More points than _BLOCK: the kernel takes numpy's blocks (its Gauss-Newton stop test is per block)."""
    rng = np.random.default_rng(4)
    X, p = _observe(RIG, rng, 700, noise_px=0.3, hide=0.3)
    po, _ = _outliers(rng, p, 0.1)
    monkeypatch.setattr(linear, "_BLOCK", 128)
    for options in ({}, {"robust": True, "threshold_px": 1.0}):
        a, b = _both(monkeypatch, RIG, po, **options)
        _assert_same(a, b)
    monkeypatch.undo()
    X, p = _observe(RIG, rng, linear._BLOCK + 300, noise_px=0.1, hide=0.3)
    a, b = _both(monkeypatch, RIG, _outliers(rng, p, 0.1)[0], robust=True, threshold_px=1.0)
    _assert_same(a, b)


def test_given_normalized_coordinates_and_one_sigma_per_point(monkeypatch):
    """The reconstruct call: the undistorted coordinates given, sigma per view, no covariance."""
    rng = np.random.default_rng(5)
    X, p = _observe(RIG, rng, 60, noise_px=0.05, hide=0.1)
    cams = rig_arrays(RIG)
    nrm = np.asfortranarray(undistort_views(cams, p))  # any layout
    sigma = np.asfortranarray(rng.uniform(0.05, 0.2, p.shape[:2]))
    options = dict(robust=True, threshold_px=2.0, sigma_px=sigma, _cams=cams, _normalized=nrm,
                   _covariance=False)
    a, b = _both(monkeypatch, RIG, _outliers(rng, p, 0.1)[0], **options)
    _assert_same(a, b)
    a, b = _both(monkeypatch, RIG, p, sigma_px=rng.uniform(0.05, 0.2, p.shape[1]))  # broadcast (N,)
    _assert_same(a, b)
    some = rng.random(p.shape[1]) < 0.5  # and points of any layout (a boolean index keeps it)
    a, b = _both(monkeypatch, RIG, np.asfortranarray(p)[:, some], sigma_px=0.1)
    _assert_same(a, b)
    assert np.abs(a.points[a.ok] - X[some][a.ok]).max() < 1e-3


def test_bad_input_is_refused_as_by_numpy(monkeypatch):
    p = RIG.project(_volume_points(np.random.default_rng(6), 4))
    for options, match in [({"sigma_px": 0.0}, "sigma_px must be positive"),
                           ({"sigma_px": np.full((8, 4), np.nan)}, "sigma_px must be positive"),
                           ({"sigma_px": np.ones(3)}, "sigma_px must be a scalar or of shape"),
                           ({"threshold_px": -1.0}, "threshold_px must be positive"),
                           ({"threshold_px": 0.0, "sigma_px": -1.0}, "sigma_px must be positive")]:
        with pytest.raises(TriangulationInputError, match=match):
            triangulate_full(RIG, p, **options)
        with monkeypatch.context() as m, pytest.raises(TriangulationInputError, match=match):
            _numpy_only(m)
            triangulate_full(RIG, p, **options)
    a, b = _both(monkeypatch, RIG, np.zeros((8, 0, 2)), sigma_px=-1.0)  # nothing to weigh: no error
    _assert_same(a, b)
    assert a.points.shape == (0, 3)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 40), hide=st.floats(0.0, 0.8),
       outliers=st.floats(0.0, 0.4), noise=st.floats(0.0, 1.0), refine=st.booleans(),
       robust=st.booleans(), threshold=st.floats(0.5, 5.0), strong=st.booleans())
def test_any_configuration_matches_numpy(seed, n, hide, outliers, noise, refine, robust, threshold, strong):
    rig = STRONG if strong else RIG
    rng = np.random.default_rng(seed)
    _, p = _observe(rig, rng, n, noise_px=noise, hide=hide)
    p, _ = _outliers(rng, p, outliers, 2.0, 50.0)
    options = dict(refine=refine, robust=robust, threshold_px=threshold)
    a = triangulate_full(rig, p, **options)
    saved, linear._solve = linear._solve, None  # (hypothesis and the monkeypatch fixture do not mix)
    try:
        b = triangulate_full(rig, p, **options)
    finally:
        linear._solve = saved
    _assert_same(a, b)


@pytest.mark.parametrize("kernel", [True, False])
def test_a_view_behind_its_camera_does_not_hide_an_outlier(monkeypatch, kernel):
    """A point behind one camera that has a blob at its mirror image (the DLT rows cannot tell)
    and an outlier view: the outlier is still found (the view behind has no weight)."""
    if not kernel:
        _numpy_only(monkeypatch)
    rig = RIG
    C0 = rig[0].center
    X = C0 + 0.6 * (C0 - np.array([0.0, 0.0, 1.0])) / np.linalg.norm(C0 - np.array([0.0, 0.0, 1.0]))
    p = rig.project(X[None])
    Xc = np.array([cam.R @ X + cam.t for cam in rig])
    seen = (Xc[:, 2] > 0) & np.array([cam.in_image(p[i])[0] for i, cam in enumerate(rig)])
    assert seen.sum() >= 3 and not seen[0]
    obs = np.where(seen[:, None, None], p, np.nan)
    obs[0, 0] = rig[0].normalized_to_pixels((Xc[0, :2] / Xc[0, 2])[None])[0]
    bad = np.flatnonzero(seen)[0]
    obs[bad, 0] += [8.0, -6.0]  # an outlier view
    tri = triangulate_full(rig, obs, robust=True, threshold_px=2.0)
    assert not tri.used[bad, 0] and not tri.used[0, 0]
    assert np.linalg.norm(tri.points[0] - X) < 1e-6
