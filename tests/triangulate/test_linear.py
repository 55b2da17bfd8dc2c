"""Labelled triangulation against points of known position in the default studio."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from calib import Rig, RigFileError
from datasets.rigs import default_studio
from triangulate import STATUS, TriangulationInputError, triangulate, triangulate_full

RIG = default_studio()


def _volume_points(rng, n):
    """Points in the capture volume (within 1.2 m of the axis, 0.1 to 2 m up), (n, 3) m."""
    r = 1.2 * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.1, 2.0, n)])


def test_noise_free_points_are_recovered_exactly_with_unseen_views():
    rng = np.random.default_rng(0)
    X = _volume_points(rng, 5000)
    p = RIG.project(X)
    hide = rng.random(p.shape[:2]) < 0.5
    hide[:, :10] = True
    hide[:2, :10] = False  # the first ten points: exactly two views
    p[hide] = np.nan
    tri = triangulate_full(RIG, p)
    seen = (~hide).sum(axis=0)
    ok = seen >= 2
    assert np.array_equal(tri.ok, ok)
    assert np.abs(tri.points[ok] - X[ok]).max() < 1e-9
    assert tri.rms_px[ok].max() < 1e-6
    assert np.array_equal(tri.n_views[ok], seen[ok])
    assert np.array_equal(tri.used, ~hide & ok[None])
    # The plain linear solution is exact too.
    lin = triangulate(RIG, p, refine=False)
    assert np.abs(lin[ok] - X[ok]).max() < 1e-9


def test_a_point_seen_by_one_camera_is_nan_and_reported(caplog):
    X = np.array([[0.0, 0.0, 1.0], [0.2, 0.1, 1.5]])
    p = RIG.project(X)
    p[1:, 1] = np.nan
    with caplog.at_level("INFO", logger="triangulate.linear"):
        tri = triangulate_full(RIG, p)
    assert np.isfinite(tri.points[0]).all()
    assert np.isnan(tri.points[1]).all() and np.isnan(tri.rms_px[1])
    assert tri.status.tolist() == [0, 1] and STATUS[1].startswith("seen by fewer")
    assert tri.n_views.tolist() == [8, 0]
    assert "fewer than 2 cameras" in caplog.text


def test_noisy_points_are_within_their_covariance():
    """With Gaussian 2D noise the 3D errors follow the predicted covariance (chi-square, 3 dof)."""
    rng = np.random.default_rng(1)
    X = _volume_points(rng, 4000)
    p = RIG.project(X)
    p[rng.random(p.shape[:2]) < 0.3] = np.nan
    sigma = 0.2
    pn = p + rng.normal(0, sigma, p.shape)
    tri = triangulate_full(RIG, pn, sigma_px=sigma)
    ok = tri.ok
    e = tri.points[ok] - X[ok]
    m2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(tri.cov_m2[ok]), e)
    assert stats.kstest(m2, stats.chi2(3).cdf).pvalue > 0.001
    assert abs(m2.mean() - 3) < 0.15
    # The reprojection RMS matches the noise: E|r|^2 = 2 sigma^2 (n - 1.5) / n per view.
    n = tri.n_views[ok]
    expected = 2 * sigma**2 * (n - 1.5) / n
    assert abs(np.mean(tri.rms_px[ok] ** 2) / np.mean(expected) - 1) < 0.05
    # Refinement beats (or equals) the linear solution.
    lin = triangulate(RIG, pn, refine=False)
    assert np.mean(np.sum(e**2, 1)) <= np.mean(np.sum((lin[ok] - X[ok]) ** 2, 1))


def test_robust_option_rejects_inconsistent_views():
    rng = np.random.default_rng(2)
    n = 1500
    X = _volume_points(rng, n)
    p = RIG.project(X) + rng.normal(0, 0.05, (8, n, 2))
    bad = np.zeros(p.shape[:2], dtype=bool)
    bad[rng.integers(0, 8, n), np.arange(n)] = True  # one wrong view a point
    two = rng.random(n) < 0.3
    bad[rng.integers(0, 8, n)[two], np.flatnonzero(two)] = True  # a second one for some
    offset = rng.uniform(5, 40, bad.sum())[:, None] * np.array([[0.6, 0.8]])
    p[bad] += offset
    plain = triangulate_full(RIG, p)
    robust = triangulate_full(RIG, p, robust=True, threshold_px=1.0)
    err_plain = np.linalg.norm(plain.points - X, axis=1)
    err = np.linalg.norm(robust.points - X, axis=1)
    assert np.median(err_plain) > 1e-3
    assert err.max() < 5e-4
    assert np.array_equal(robust.used, ~bad)
    assert robust.rms_px.max() < 0.2
    # Two views that disagree: which is wrong is unknown, so no point (status 3), never a wrong one.
    q = RIG.project(X[:3])
    q[2:] = np.nan
    q[1, 0] += (0.0, 25.0)
    tri = triangulate_full(RIG, q, robust=True, threshold_px=1.0)
    assert tri.status.tolist() == [3, 0, 0] and np.isnan(tri.points[0]).all()
    assert np.abs(tri.points[1:] - X[1:3]).max() < 1e-9


def test_bad_input_is_named():
    p = RIG.project(np.zeros((3, 3)) + [0, 0, 1])
    with pytest.raises(TriangulationInputError, match="7 cameras but the rig has 8"):
        triangulate(RIG, p[:7])
    with pytest.raises(TriangulationInputError, match="shape"):
        triangulate(RIG, p[..., 0])
    q = p.copy()
    q[0, 0, 0] = np.inf
    with pytest.raises(TriangulationInputError, match="infinite"):
        triangulate(RIG, q)
    with pytest.raises(TriangulationInputError, match="calib.Rig"):
        triangulate(object(), p)
    with pytest.raises(TriangulationInputError, match="sigma_px"):
        triangulate(RIG, p, sigma_px=0.0)
    # A rig with a camera of NaN parameters is refused when read.
    doc = RIG.to_dict()
    doc["cam_03"]["translation"] = [float("nan"), 0.0, 1.0]
    with pytest.raises(RigFileError, match="cam3.*translation"):
        Rig.from_dict(doc)


def test_empty_input():
    tri = triangulate_full(RIG, np.zeros((8, 0, 2)))
    assert tri.points.shape == (0, 3) and len(tri) == 0


@settings(max_examples=40, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.0, 2.2),
       st.lists(st.booleans(), min_size=8, max_size=8))
def test_project_then_triangulate_is_identity(x, y, z, seen):
    X = np.array([[x, y, z]])
    p = RIG.project(X)
    p[~np.array(seen)] = np.nan
    inside = np.array([c.in_image(p[i])[0] for i, c in enumerate(RIG)]) & np.array(seen)
    p[~inside] = np.nan
    out = triangulate(RIG, p)
    if inside.sum() >= 2:
        assert np.abs(out - X).max() < 1e-8
    else:
        assert np.isnan(out).all()


def test_fast_undistortion_equals_calibs():
    from calib import distort_normalized, undistort_normalized
    from triangulate.linear import undistort_normalized_fast

    rng = np.random.default_rng(5)
    xy = np.column_stack([rng.uniform(-0.6, 0.6, 2000), rng.uniform(-0.5, 0.5, 2000)])
    for cam in RIG:
        xd = distort_normalized(xy, cam.dist)
        fast = undistort_normalized_fast(xd, cam.dist)
        assert np.abs(fast - undistort_normalized(xd, cam.dist)).max() < 1e-12
        assert np.abs(fast - xy).max() < 1e-12
    # A strong lens: the fixed steps do not converge far out, the fallback does.
    strong = np.array([-0.3, 0.1, 0.001, -0.001, 0.0])
    xd = distort_normalized(xy, strong)
    fast = undistort_normalized_fast(xd, strong)
    ref = undistort_normalized(xd, strong)
    same = np.isfinite(ref).all(axis=1)
    assert np.array_equal(np.isfinite(fast).all(axis=1), same)
    assert np.abs(fast[same] - ref[same]).max() < 1e-12
    nan = xd.copy()
    nan[0] = np.nan
    assert np.isnan(undistort_normalized_fast(nan, strong)[0]).all()


def test_closed_form_normal_equations_match_the_explicit_sums():
    """The per-rig bases of the linear and Gauss-Newton systems give the sums they stand for."""
    from triangulate.linear import _linear_xyw, _normal_equations, _pixel_metric, _solve_sym3
    from triangulate.views import project_views, rig_arrays, undistort_views

    cams = rig_arrays(RIG)
    assert rig_arrays(RIG) is cams  # built once per rig
    rng = np.random.default_rng(11)
    X = _volume_points(rng, 40)
    nrm = undistort_views(cams, RIG.project(X) + rng.normal(0, 0.3, (8, 40, 2)))
    w = rng.uniform(0.0, 2.0, (8, 40))
    x, y = nrm[..., 0], nrm[..., 1]
    # DLT rows x r3 - r1, y r3 - r2 with right-hand sides t1 - x t3, t2 - y t3, weighted.
    R, t = cams.R, cams.t
    ax = x[..., None] * R[:, None, 2] - R[:, None, 0]
    ay = y[..., None] * R[:, None, 2] - R[:, None, 1]
    bx = t[:, None, 0] - x * t[:, None, 2]
    by = t[:, None, 1] - y * t[:, None, 2]
    A = np.einsum("cn,cni,cnj->nij", w, ax, ax) + np.einsum("cn,cni,cnj->nij", w, ay, ay)
    b = np.einsum("cn,cni->ni", w, ax * bx[..., None] + ay * by[..., None])
    got, ok = _linear_xyw(cams, x, y, w)
    assert ok.all()
    assert np.allclose(got, np.linalg.solve(A, b[..., None])[..., 0], rtol=0, atol=1e-12)
    # Gauss-Newton: J^T W J and J^T W e of the normalised residuals at a point off the solution.
    W = _pixel_metric(cams, nrm, np.ones((8, 40)))
    X0 = got + rng.normal(0, 0.01, got.shape)
    H, g = _normal_equations(cams, nrm, X0, np.ones((8, 40), bool), W)
    Xc = np.einsum("cij,nj->cni", R, X0) + t[:, None]
    iz = 1.0 / Xc[..., 2]
    xp, yp = Xc[..., 0] * iz, Xc[..., 1] * iz
    J = np.stack([iz[..., None] * (R[:, None, 0] - xp[..., None] * R[:, None, 2]),
                  iz[..., None] * (R[:, None, 1] - yp[..., None] * R[:, None, 2])], axis=2)  # (c, n, 2, 3)
    Wm = np.stack([np.stack([W[0], W[1]], -1), np.stack([W[1], W[2]], -1)], -2)  # (c, n, 2, 2)
    e = np.stack([x - xp, y - yp], -1)
    H_ref = np.einsum("cnki,cnkl,cnlj->nij", J, Wm, J)
    g_ref = np.einsum("cnki,cnkl,cnl->ni", J, Wm, e)
    assert np.allclose(H.reshape(-1, 3, 3), H_ref, rtol=1e-12, atol=1e-9 * np.abs(H_ref).max())
    assert np.allclose(g, g_ref, rtol=1e-12, atol=1e-9 * np.abs(g_ref).max())
    # The closed-form 3x3 solve and inverse, and its degenerate case.
    sol, ok, inv = _solve_sym3(H, g)
    assert ok.all()
    assert np.allclose(sol, np.linalg.solve(H.reshape(-1, 3, 3), g[..., None])[..., 0], rtol=1e-10)
    assert np.allclose(inv, np.linalg.inv(H.reshape(-1, 3, 3)), rtol=1e-10)
    flat = np.zeros((1, 9))
    flat[0, [0, 4]] = 1.0  # rank 2
    assert not _solve_sym3(flat, np.ones((1, 3)))[1][0]
    # The projection written out equals the camera model's.
    assert np.allclose(project_views(cams, X), RIG.project(X), rtol=0, atol=1e-9)
