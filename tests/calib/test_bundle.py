"""Bundle adjustment: Jacobians, convergence to the truth, robust loss and outliers, options."""

import functools

import gtsam
import numpy as np
import pytest

from calib.bundle import BundleError, BundleOptions, _predict, bundle_adjust, wand_markers
from calib.initialise import fit_wand_poses
from datasets.rigs import default_studio
from datasets.scenes import BAR_OFFSETS_M, calibration_scene
from mocap.options import OptionError

OFF = np.array(BAR_OFFSETS_M)


@functools.lru_cache(maxsize=1)
def _clean(n=40):
    sc = calibration_scene(n_frames=12 * n, seed=0, n_lframe_frames=0)
    tr = sc.truth3d()
    X = np.full((12 * n, 4, 3), np.nan)
    X[tr.frame, tr.marker] = tr[["x", "y", "z"]].to_numpy()
    X = X[::12]
    rig = default_studio()
    obs = np.stack([c.project(X.reshape(-1, 3)).reshape(n, 4, 2) for c in rig])
    inside = np.stack([c.in_image(o.reshape(-1, 2)).reshape(n, 4) for c, o in zip(rig, obs)])
    obs[~inside] = np.nan
    T, _ = fit_wand_poses(X, OFF)
    return obs, rig, T


def take(noise_px=0.0, seed=0):
    obs, rig, T = _clean()
    return obs + np.random.default_rng(seed).normal(0, noise_px, obs.shape), rig, T.copy()


def perturbed(rig, T, seed=1):
    rng = np.random.default_rng(seed)
    cams = [rig[0]]
    for c in list(rig)[1:]:
        dR = gtsam.Rot3.Expmap(rng.normal(0, 2e-3, 3)).matrix()
        K = c.K.copy()
        K[0, 0] *= 1.01
        K[1, 1] *= 0.99
        cams.append(c.replace(R=dR @ c.R, t=c.t + rng.normal(0, 0.01, 3), K=K, dist=np.zeros(5)))
    T = T.copy()
    T[:, :3, 3] += rng.normal(0, 0.005, (len(T), 3))
    return cams, T


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    n = 4
    R_wc = np.stack([gtsam.Rot3.Expmap(rng.normal(0, 0.2, 3)).matrix() for _ in range(n)])
    c = rng.normal(0, 0.1, (n, 3)) - [0, 0, 3]
    intr = np.tile([1000.0, 1010, 640, 500, -0.06, 0.02, 1e-3, -2e-3, 0.01], (n, 1))
    W = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 0.2, 3))
    p = np.zeros((n, 3))
    p[:, 0] = np.linspace(-0.5, 0.5, n)

    def uv(Wp, Rc=R_wc, cc=c, ii=intr):
        return _predict(Rc, cc, ii, np.stack([Wp.rotation().matrix()] * n),
                        np.tile(Wp.translation(), (n, 1)), p, False)[0]

    out = _predict(R_wc, c, intr, np.stack([W.rotation().matrix()] * n),
                   np.tile(W.translation(), (n, 1)), p, True)
    eps = 1e-6
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        num = (uv(W.retract(d)) - uv(W.retract(-d))) / (2 * eps)
        np.testing.assert_allclose(out[2][:, :, j], num, atol=1e-5)
        Cp = [gtsam.Pose3(gtsam.Rot3(R_wc[i]), c[i]).retract(d) for i in range(n)]
        Cm = [gtsam.Pose3(gtsam.Rot3(R_wc[i]), c[i]).retract(-d) for i in range(n)]
        up = uv(W, np.stack([q.rotation().matrix() for q in Cp]), np.stack([q.translation() for q in Cp]))
        um = uv(W, np.stack([q.rotation().matrix() for q in Cm]), np.stack([q.translation() for q in Cm]))
        np.testing.assert_allclose(out[3][:, :, j], (up - um) / (2 * eps), atol=1e-5)
    for j in range(9):
        d = np.zeros(9)
        d[j] = 1e-5
        num = (uv(W, ii=intr + d) - uv(W, ii=intr - d)) / 2e-5
        np.testing.assert_allclose(out[4][:, :, j], num, atol=1e-4)


def test_converges_to_the_truth_from_a_perturbed_start():
    obs, rig, T = take()
    cams, T0 = perturbed(rig, T)
    res = bundle_adjust(obs, OFF, cams, T0, BundleOptions(), marginals=False)
    for a, b in zip(res.cameras, rig):
        np.testing.assert_allclose(a.center, b.center, atol=1e-6)
        np.testing.assert_allclose(a.K, b.K, rtol=1e-7)
        np.testing.assert_allclose(a.dist, b.dist, atol=1e-6)
    assert np.nanmax(np.abs(res.residuals_px)) < 1e-4 and res.final_cost < 1e-8


def test_rms_at_the_noise_level_and_marginals():
    obs, rig, T = take(noise_px=0.1, seed=2)
    res = bundle_adjust(obs, OFF, list(rig), T)
    expected = 0.1 * np.sqrt(2)
    assert np.all((res.rms_px > 0.85 * expected) & (res.rms_px < 1.02 * expected))
    err_mm = 1e3 * np.linalg.norm(np.stack([c.center for c in res.cameras]) - rig.centers(), axis=1)
    assert np.all(np.isfinite(res.centre_sigma_mm)) and np.all(res.centre_sigma_mm > 0)
    # the first camera is the gauge: compare the others' errors with the marginals, loosely
    assert np.all(err_mm[1:] < 6 * res.centre_sigma_mm[1:] + 0.2)


def test_robust_loss_reports_outliers_and_resists_them():
    obs, rig, T = take(noise_px=0.05, seed=3)
    rng = np.random.default_rng(0)
    seen = np.flatnonzero(np.isfinite(obs[..., 0]).ravel())
    bad = rng.choice(seen, 20, replace=False)
    flat = obs.reshape(-1, 2)
    flat[bad] += rng.choice([-1, 1], (20, 2)) * 15.0
    res = bundle_adjust(obs, OFF, list(rig), T, BundleOptions(loss="huber", loss_scale_px=0.5),
                        marginals=False)
    found = np.flatnonzero(res.outliers.ravel())
    assert set(bad) <= set(found) and len(found) <= 25
    plain = bundle_adjust(obs, OFF, list(rig), T, BundleOptions(loss="none", max_iterations=10),
                          marginals=False)

    def worst_mm(r):
        return 1e3 * np.max(np.linalg.norm(np.stack([c.center for c in r.cameras]) - rig.centers(), axis=1))

    assert worst_mm(res) < worst_mm(plain)
    cauchy = bundle_adjust(obs, OFF, list(rig), T, BundleOptions(loss="cauchy", loss_scale_px=0.5,
                                                                   max_iterations=10), marginals=False)
    assert worst_mm(cauchy) < worst_mm(plain)


def test_fixed_parameters_stay_and_options_are_checked():
    obs, rig, T = take(noise_px=0.05, seed=4)
    cams, T0 = perturbed(rig, T)
    res = bundle_adjust(obs, OFF, cams, T0, BundleOptions(fixed=("k3", "p1", "p2")), marginals=False)
    for a, b in zip(res.cameras, cams):
        assert a.dist[2] == pytest.approx(b.dist[2], abs=1e-12) and a.dist[4] == pytest.approx(0, abs=1e-12)
    res = bundle_adjust(obs, OFF, cams, T0, BundleOptions(fixed_by_camera=(("cam2", ("cx", "fy")),)),
                        marginals=False)
    assert res.cameras[2].K[0, 2] == pytest.approx(cams[2].K[0, 2], abs=1e-9)
    assert res.cameras[2].K[1, 1] == pytest.approx(cams[2].K[1, 1], abs=1e-9)
    assert abs(res.cameras[2].K[0, 0] - cams[2].K[0, 0]) > 1e-3  # fx stays free
    with pytest.raises(OptionError, match="fixed has 'k4', which is not one of fx"):
        BundleOptions(fixed=("k4",))
    with pytest.raises(OptionError, match="fixed_by_camera has unknown parameter"):
        BundleOptions(fixed_by_camera=(("cam1", ("f",)),))
    with pytest.raises(OptionError, match="loss must be one of"):
        BundleOptions(loss="l1")
    with pytest.raises(BundleError, match="do not agree"):
        bundle_adjust(obs[:7], OFF, cams, T0)


def test_wand_markers_follow_the_pose():
    T = np.eye(4)[None].repeat(2, 0)
    T[1, :3, 3] = [1, 2, 3]
    X = wand_markers(OFF, T)
    np.testing.assert_allclose(X[1, :, 0], OFF - 0.5 + 1)
    np.testing.assert_allclose(np.linalg.norm(X[:, -1] - X[:, 0], axis=1), 1.0)
