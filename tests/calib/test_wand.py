"""Wand geometry, observations from a detections table, and coverage."""

import numpy as np
import pandas as pd
import pytest

from calib.wand import Wand, WandError, coverage, wand_observations
from datasets.rigs import default_studio
from datasets.scenes import THREE_WAND_OFFSETS_M, calibration_scene


def test_wand_geometry():
    assert Wand((0.0, 1 / 3, 2 / 3, 1.0)).symmetric
    w = Wand(THREE_WAND_OFFSETS_M)
    assert not w.symmetric and w.length_m == pytest.approx(0.5) and w.n_markers == 3
    for bad in ((0.0, 1.0), (0.0, 0.5, 0.4), (0.0, np.nan, 1.0)):
        with pytest.raises(WandError):
            Wand(bad)


def test_coverage_counts_frames_pairs_and_area():
    obs = np.full((3, 10, 3, 2), np.nan)
    obs[0, :6] = [[10, 10], [20, 20], [30, 30]]  # whole, top-left corner only
    obs[1, 3:9] = [[600, 500], [900, 800], [1270, 1010]]
    obs[2, 0, 0] = [5, 5]  # partial
    cov = coverage(obs, [(1280, 1024)] * 3, ["a", "b", "c"], grid=(4, 4))
    np.testing.assert_array_equal(cov.frames_whole, [6, 6, 0])
    np.testing.assert_array_equal(cov.frames_partial, [0, 0, 1])
    assert cov.pairs[0, 1] == 3 and cov.pairs[0, 0] == 6
    assert cov.area_fraction[0] == pytest.approx(1 / 16) and cov.area_fraction[1] == pytest.approx(3 / 16)
    t = cov.table()
    assert t.loc["a", "best_pair"].startswith("b (3)")
    with pytest.raises(WandError):
        coverage(obs, [(1280, 1024)] * 2, ["a", "b"])


def test_observations_from_detections_match_the_projection():
    sc = calibration_scene(n_frames=20, seed=0, wand="three", n_lframe_frames=0)
    rig = default_studio()
    tr = sc.truth3d()
    rows = []
    rng = np.random.default_rng(0)
    for f, g in tr.groupby("frame"):
        P = g[["x", "y", "z"]].to_numpy()
        for c in rig:
            p = c.project(P)
            p = np.vstack([p[c.in_image(p)], rng.uniform([0, 0], c.size, (2, 2))])  # + clutter
            rows.append(pd.DataFrame({"frame": f, "camera": c.name, "x": p[:, 0], "y": p[:, 1]}))
    det = pd.concat(rows, ignore_index=True)
    obs, counts, frames = wand_observations(det, Wand(THREE_WAND_OFFSETS_M), cameras=rig.names)
    assert obs.shape == (8, 20, 3, 2) and list(frames) == list(range(20))
    X = np.full((20, 3, 3), np.nan)
    X[tr.frame, tr.marker] = tr[["x", "y", "z"]].to_numpy()
    truth = np.stack([c.project(X.reshape(-1, 3)).reshape(20, 3, 2) for c in rig])
    found = np.isfinite(obs[..., 0]).all(axis=-1)
    assert found.mean() > 0.8
    np.testing.assert_allclose(obs[found], truth[found], atol=1e-9)  # right markers, right order
    assert int(counts["found"].sum()) == int(found.sum())
