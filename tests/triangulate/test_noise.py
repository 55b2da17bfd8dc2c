"""Noise-aware views: the take's 2D noise measured from its residuals; views judged in its units."""

import numpy as np
import pytest

from datasets.projected import ProjectionNoise, project_detections, uneven_studio
from datasets.walking import load_c3d_markers
from triangulate import reconstruct, triangulate_full
from triangulate.noise import FALLBACK_SIGMA_PX

RIG = uneven_studio()


def walk(n_frames):
    P = load_c3d_markers().positions[:n_frames].copy()
    P[..., :2] -= np.nanmean(P[:, :4], axis=(0, 1))[:2]  # the pelvis's mean at x = y = 0
    return P


def errors(rec, take, max_m=0.01):
    """Each point's distance to the nearest true marker of its frame (m) and that marker's flat index."""
    P = take.positions_m
    X = rec.points[["x", "y", "z"]].to_numpy()
    f = rec.points["frame"].to_numpy()
    d = np.linalg.norm(X[:, None] - P[f], axis=2)
    m = d.argmin(axis=1)
    e = d[np.arange(len(X)), m]
    return e[e <= max_m], (f * take.n_markers + m)[e <= max_m]


@pytest.mark.parametrize("noise_px", [0.05, 0.2, 0.5])
def test_3d_error_within_5_percent_of_the_oracle_at_any_noise(noise_px):
    take = project_detections(RIG, walk(60), ProjectionNoise(noise_px=noise_px, spurious_per_camera=3))
    rec = reconstruct(RIG, take.detections)  # no setting changed
    e, idx = errors(rec, take)
    oracle = triangulate_full(RIG, take.observed_px, sigma_px=1.0)  # the true correspondences
    e_oracle = np.linalg.norm(oracle.points - take.positions_m.reshape(-1, 3), axis=1)[idx]
    seen = np.isfinite(take.observed_px[..., 0]).sum(axis=0) >= 2
    assert len(np.unique(idx)) >= 0.99 * seen.sum()  # recall
    rms, rms_oracle = np.sqrt(np.mean(e**2)), np.sqrt(np.mean(e_oracle**2))
    assert rms <= 1.05 * rms_oracle  # measured: 1.010, 1.010, 1.016 x the oracle (1.00, 1.45, 2.14 before)
    np.testing.assert_allclose(rec.noise.scale, noise_px, rtol=0.15)
    assert rec.noise.source == "measured"


def test_reported_sigma_measured_against_the_scatter():
    take = project_detections(RIG, walk(40), ProjectionNoise(noise_px=0.2, spurious_per_camera=0))
    det = take.detections.assign(sigma_px=0.05)  # a detector four times too optimistic
    rec = reconstruct(RIG, det, sigma_floor_px=0.0)
    np.testing.assert_allclose(rec.noise.scale, 4.0, rtol=0.15)
    honest = reconstruct(RIG, take.detections.assign(sigma_px=0.2), sigma_floor_px=0.0)
    np.testing.assert_allclose(honest.noise.scale, 1.0, rtol=0.15)
    # judged in the measured noise, no good view is lost to the optimistic sigma
    assert rec.points["n_cams"].mean() == pytest.approx(honest.points["n_cams"].mean(), rel=0.01)


def test_a_partly_hidden_blob_is_dropped_in_the_measured_noise():
    X = walk(30)
    take = project_detections(RIG, X, ProjectionNoise(noise_px=0.02, spurious_per_camera=0, dropout=0))
    det = take.detections.copy()
    hit = np.flatnonzero((take.marker == 7) & (det["camera"] == "u2").to_numpy())
    det.loc[det.index[hit], "x"] += 0.25  # 12 sigmas: a blob whose centre a tape moved
    rec = reconstruct(RIG, det)
    obs = rec.observations
    used = obs[obs["blob_id"].isin(det["blob_id"].to_numpy()[hit])]
    assert len(used) == 0  # every moved view dropped; before, 0.25 px passed the fixed 0.3 px threshold
    np.testing.assert_allclose(rec.noise.scale, 0.02, rtol=0.2)


def test_a_fixed_sigma_is_used_as_given_and_too_few_points_fall_back():
    take = project_detections(RIG, walk(20), ProjectionNoise(noise_px=0.1, spurious_per_camera=0))
    rec = reconstruct(RIG, take.detections, sigma_px=0.3)
    assert rec.noise.source == "fixed"
    two = take.detections[(take.detections["frame"] == 0) & np.isin(take.marker, [3, 9])]
    few = reconstruct(RIG, two)  # 2 points: fewer residuals than MIN_RESIDUALS
    assert len(few.points) == 2 and few.noise.source == "fallback"
    assert np.all(few.noise.scale == FALLBACK_SIGMA_PX)
