"""Initialisation: wand-centre images, triangulation, wand fits, and poses from no extrinsics."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from calib import Camera
from calib.initialise import (
    InitialisationError,
    fit_wand_poses,
    initialise,
    is_symmetric,
    triangulate_normalised,
    wand_centre_images,
)
from datasets.rigs import default_studio
from datasets.scenes import BAR_OFFSETS_M, THREE_WAND_OFFSETS_M, calibration_scene

OFF = np.array(BAR_OFFSETS_M)


def projected(n=80, wand="bar", seed=0, every=10):
    """Wand markers of n frames, one in ``every`` of a tour, projected by the true studio."""
    sc = calibration_scene(n_frames=every * n, seed=seed, wand=wand, n_lframe_frames=0)
    tr = sc.truth3d()
    m = 4 if wand == "bar" else 3
    X = np.full((every * n, m, 3), np.nan)
    X[tr.frame, tr.marker] = tr[["x", "y", "z"]].to_numpy()
    X = X[::every]
    rig = default_studio()
    obs = np.stack([c.project(X.reshape(-1, 3)).reshape(n, m, 2) for c in rig])
    inside = np.stack([c.in_image(o.reshape(-1, 2)).reshape(n, m) for c, o in zip(rig, obs)])
    obs[~inside] = np.nan
    return obs, rig, X


def test_symmetry():
    assert is_symmetric(OFF) and not is_symmetric(THREE_WAND_OFFSETS_M)


@settings(max_examples=30, deadline=None)
@given(st.floats(-2, 2), st.floats(-2, 2), st.floats(-0.8, 0.8), st.floats(-0.8, 0.8),
       st.floats(0.3, 1.0))
def test_centre_image_is_the_projected_centre_in_either_order(x0, y0, dx, dy, dz):
    d = np.array([dx, dy, dz])
    assume(np.hypot(dx, dy) > 0.2 * np.linalg.norm(d))  # not seen end-on
    X = np.array([x0, y0, 5.0]) + (OFF - 0.5)[:, None] * d / np.linalg.norm(d)
    x = X[:, :2] / X[:, 2:]
    c = X.mean(axis=0)
    expected = c[:2] / c[2]
    np.testing.assert_allclose(wand_centre_images(x, OFF), expected, atol=1e-9)
    np.testing.assert_allclose(wand_centre_images(x[::-1], OFF), expected, atol=1e-9)


def test_triangulation_and_wand_fit_are_exact_without_noise():
    obs, rig, X = projected(20)
    xn = np.stack([c.pixels_to_normalized(o.reshape(-1, 2)) for c, o in zip(rig, obs)])
    R = np.stack([c.R for c in rig])
    t = np.stack([c.t for c in rig])
    Xt = triangulate_normalised(R, t, xn).reshape(X.shape)
    np.testing.assert_allclose(Xt, X, atol=1e-9)
    T, scale = fit_wand_poses(Xt, OFF)
    np.testing.assert_allclose(scale, 1.0, atol=1e-9)
    np.testing.assert_allclose(T[:, :3, 3], X.mean(axis=1), atol=1e-9)
    np.testing.assert_allclose(np.einsum("fij,fik->fjk", T[:, :3, :3], T[:, :3, :3]),
                               np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-12)


@pytest.mark.parametrize("wand", ["bar", "three"])
def test_initialise_finds_the_poses_and_the_wand_order(wand):
    obs, rig, X = projected(80, wand)
    off = OFF if wand == "bar" else np.array(THREE_WAND_OFFSETS_M)
    rng = np.random.default_rng(0)
    flip = (rng.uniform(size=obs.shape[:2]) < 0.5) & (wand == "bar")
    shown = obs.copy()
    shown[flip] = obs[flip][:, ::-1]
    ini = initialise(shown, off, list(rig))  # true intrinsics: poses must come out near exact
    assert sorted(ini.order) == list(range(8)) and not ini.unregistered
    # relative to the first camera (the world), every camera's pose is the truth's
    a = 0
    for i, c in enumerate(ini.cameras):
        R_rel_true = rig[i].R @ rig[a].R.T
        t_rel_true = rig[i].t - R_rel_true @ rig[a].t
        np.testing.assert_allclose(c.R, R_rel_true, atol=1e-6)
        np.testing.assert_allclose(c.t, t_rel_true, atol=1e-5)
    # each view is reordered consistently: either all as the truth or all reversed, per frame
    same = np.all(np.isclose(ini.observations, obs) | np.isnan(obs), axis=(2, 3))
    rev = np.all(np.isclose(ini.observations, obs[:, :, ::-1]) | np.isnan(obs[:, :, ::-1]), axis=(2, 3))
    whole = np.all(np.isfinite(obs), axis=(2, 3))
    per_frame = np.where(whole, np.where(same, 1, np.where(rev, -1, 0)), 0)
    assert np.all(per_frame[whole] != 0)
    for f in range(obs.shape[1]):
        v = per_frame[:, f][whole[:, f]]
        assert len(set(v)) <= 1


def test_no_shared_frames_is_an_error():
    obs, rig, _ = projected(40)
    obs[:, :, 0] = np.nan  # no camera sees the whole wand
    with pytest.raises(InitialisationError, match="no camera pair"):
        initialise(obs, OFF, list(rig))


@pytest.mark.parametrize("focal_error", [-0.05, -0.02, 0.02, 0.05])
def test_initialise_from_focal_guesses_a_few_percent_off(focal_error):
    """An operator's guess: lens focal length off, principal point at the centre, no distortion.

    A short stretch of the tour (120 consecutive frames): PnP by EPnP in RANSAC on the wand
    centres alone gave poses 150-170 degrees off here with the focal 2-5% off (and 90-120
    degrees on the rendered 200-frame take with it 2% off).
    """
    obs, rig, _ = projected(120, seed=2, every=1)
    rng = np.random.default_rng(1)
    obs += rng.normal(0, 0.1, obs.shape)
    flip = rng.uniform(size=obs.shape[:2]) < 0.5
    obs[flip] = obs[flip][:, ::-1]
    guesses = []
    for c in rig:
        w, h = c.size
        f = c.K[0, 0] * (1 + focal_error)
        guesses.append(Camera(c.name, c.size, K=np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2],
                                                           [0, 0, 1]])))
    ini = initialise(obs, OFF, guesses)
    assert not ini.unregistered
    a = 0  # the world is the first camera's frame, whichever pair seeded
    centres = np.stack([c.center for c in ini.cameras])
    true_centres = np.stack([rig[i].center - rig[a].center for i in range(len(rig))])
    true_centres = true_centres @ rig[a].R.T  # in the first camera's frame
    scale = np.linalg.norm(centres, axis=1).sum() / np.linalg.norm(true_centres, axis=1).sum()
    for i, c in enumerate(ini.cameras):
        R_rel_true = rig[i].R @ rig[a].R.T
        angle = np.degrees(np.arccos(np.clip((np.trace(c.R @ R_rel_true.T) - 1) / 2, -1, 1)))
        assert angle < 4.0, (c.name, angle)  # close enough for the adjustment to converge
        baseline = np.linalg.norm(true_centres[ini.order[1]] - true_centres[ini.order[0]])
        assert np.linalg.norm(centres[i] - scale * true_centres[i]) < 0.1 * baseline
