"""The compiled tracker loop triangulate._track against the numpy path, and hand clusters kept apart."""

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

import triangulate.track_step as track_step
from datasets.projected import ProjectionNoise, project_detections, uneven_studio
from datasets.walking import load_c3d_markers, resample, rigid_clusters
from triangulate import reconstruct
from triangulate.tracks import TrackerConfig, TrackLinker, link_tracks

WALK = load_c3d_markers()  # (340, 55, 3) m at 200 Hz
HAND = (np.array([[0.0, 0.0, 0.0], [0.018, 0.0, 0.0], [0.0, 0.022, 0.0], [0.0, 0.0, 0.016],
                  [0.015, 0.015, 0.012]]),
        np.array([[0.0, 0.0, 0.0], [0.025, 0.0, 0.0], [0.0, 0.0165, 0.0], [0.0, 0.0, 0.02],
                  [-0.013, 0.014, 0.013]]))  # two 5-marker hand clusters, neighbours 16-20 mm apart


def walk_with_hands(rate):
    """(F, 65, 3) m: the walk and a rigid 5-marker cluster 6 cm beside each hand, turning."""
    w = WALK if rate == WALK.rate_hz else resample(WALK, rate)
    P = w.positions.copy()
    P[..., :2] -= np.nanmean(P[:, :4], axis=(0, 1))[:2]
    t = np.arange(len(P)) / rate
    parts = [P]
    for side, (name, turns) in enumerate((("L_", 0.5), ("R_", 0.8))):
        base = P[:, list(w.labels).index(name + "HM2")] + [0.0, 0.06 if side else -0.06, 0.0]
        rot = Rotation.from_rotvec(np.outer(2 * np.pi * turns * t, [0.3, 0.5, 0.8])).as_matrix()
        parts.append(base[:, None] + np.einsum("fij,mj->fmi", rot, HAND[side]))
    return np.concatenate(parts, axis=1)


def table(P, rng, noise_m=0.0, dropout=0.0, spurious=0.0):
    fr, mk = np.nonzero(rng.random(P.shape[:2]) >= dropout)
    xyz = P[fr, mk] + rng.normal(0.0, noise_m, (len(fr), 3))
    gf = np.repeat(np.arange(len(P)), rng.poisson(spurious, len(P)))
    lo, hi = P.reshape(-1, 3).min(axis=0), P.reshape(-1, 3).max(axis=0)
    xyz = np.concatenate([xyz, rng.uniform(lo, hi, (len(gf), 3))])
    df = pd.DataFrame({"frame": np.r_[fr, gf], "truth": np.r_[mk, np.full(len(gf), -1)],
                       "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})
    df = df.sample(frac=1.0, random_state=int(rng.integers(1 << 30))).reset_index(drop=True)
    df["n_cams"] = 3
    return df


def switches(tracked):
    """Consecutive points of a track that belong to different true markers (spurious points count)."""
    rows = tracked[tracked["track"] >= 0].sort_values(["track", "frame"], kind="stable")
    t, m = rows["track"].to_numpy(), rows["truth"].to_numpy()
    return int(np.sum((t[1:] == t[:-1]) & (m[1:] != m[:-1])))


def both(monkeypatch, points, rate, config=None):
    config = config if config is not None else TrackerConfig()
    assert track_step._track is not None
    compiled = link_tracks(points, rate, config)
    with monkeypatch.context() as m:
        m.setattr(track_step, "_track", None)
        numpy = link_tracks(points, rate, config)
    return compiled, numpy


needs_kernel = pytest.mark.skipif(track_step._track is None, reason="triangulate._track not built")


@needs_kernel
@pytest.mark.parametrize("rate", [30.0, 100.0, 200.0])
def test_compiled_tracks_equal_numpy_on_a_reconstructed_take(monkeypatch, rate):
    """Walk + hand clusters in the uneven studio, 0.2 px, 10 stray blobs a camera, reconstructed."""
    P = walk_with_hands(rate)[:60]
    take = project_detections(uneven_studio(), P, ProjectionNoise(noise_px=0.2, spurious_per_camera=10.0,
                                                                  seed=3))
    points = reconstruct(uneven_studio(), take.detections).points
    compiled, numpy = both(monkeypatch, points, rate)
    assert len(compiled) == len(points)
    np.testing.assert_array_equal(compiled["track"].to_numpy(), numpy["track"].to_numpy())
    assert compiled["track"].max() >= P.shape[1] - 1  # not trivially equal: every marker tracked


@needs_kernel
@pytest.mark.parametrize("rate", [30.0, 200.0])
def test_compiled_tracks_equal_numpy_with_clusters_dropouts_and_spurious_points(monkeypatch, rate):
    w = WALK if rate == 200.0 else resample(WALK, rate)
    c = rigid_clusters(w.n_frames, rate, 0)
    P = np.concatenate([w.positions, c.positions], axis=1)
    df = table(P, np.random.default_rng(5), 0.001, 0.05, 3.0)
    for config in (TrackerConfig(), TrackerConfig(group_ratio=0.0, neighbours=0),
                   TrackerConfig(max_missed=2, min_length=5, spacing_fraction=0.4)):
        compiled, numpy = both(monkeypatch, df, rate, config)
        np.testing.assert_array_equal(compiled["track"].to_numpy(), numpy["track"].to_numpy())


@needs_kernel
def test_compiled_blocks_carry_the_state_like_one_call(monkeypatch):
    P = walk_with_hands(100.0)
    df = table(P, np.random.default_rng(6), 0.0005, 0.03, 2.0).sort_values("frame", kind="stable")
    frames, xyz = df["frame"].to_numpy(np.int64), df[["x", "y", "z"]].to_numpy()
    whole = TrackLinker(100.0).link(frames, xyz)
    with monkeypatch.context() as m:
        m.setattr(track_step, "_track", None)
        linker = TrackLinker(100.0)
        cut = np.searchsorted(frames, [40, 41, 100])
        parts = [linker.link(f, x) for f, x in zip(np.split(frames, cut), np.split(xyz, cut))]
    np.testing.assert_array_equal(whole, np.concatenate(parts))


@pytest.mark.parametrize("rate", [30.0, 100.0, 200.0])
def test_hand_clusters_keep_their_identities(rate):
    """Fed true positions, clusters 16-20 mm apart on a wrist moving up to 67 mm a frame: no switch."""
    P = walk_with_hands(rate)
    tracked = link_tracks(table(P, np.random.default_rng(7)), rate)
    assert switches(tracked) == 0
    kept = tracked[tracked["track"] >= 0]
    assert (kept.groupby("track")["truth"].nunique() == 1).all()
    assert kept["truth"].nunique() == P.shape[1]  # every marker tracked


@pytest.mark.parametrize("rate", [30.0, 100.0])
def test_hand_clusters_with_noise_dropouts_and_spurious_points(rate):
    """0.3 mm RMS 3D noise, 3 % dropouts, 3 spurious points a frame: at most 1 switch in 10,000."""
    P = walk_with_hands(rate)
    tracked = link_tracks(table(P, np.random.default_rng(8), 0.0003, 0.03, 3.0), rate)
    assert switches(tracked) <= P.shape[0] * P.shape[1] / 10_000


def test_without_the_group_pass_a_fast_hand_cluster_switches():
    """The group pass is what keeps the clusters apart at 30 Hz (the test above is not vacuous)."""
    P = walk_with_hands(30.0)
    tracked = link_tracks(table(P, np.random.default_rng(7)), 30.0, TrackerConfig(group_ratio=0.0))
    assert switches(tracked) > 0


def nearest_switches(tracked, P):
    """Consecutive measured points of a track whose nearest true markers differ (the benchmarks' count)."""
    rows = tracked[tracked["track"] >= 0].sort_values(["track", "frame"], kind="stable")
    X, f = rows[["x", "y", "z"]].to_numpy(), rows["frame"].to_numpy()
    near = np.argmin(np.linalg.norm(P[f] - X[:, None], axis=2), axis=1)  # the walk has no gap
    t = rows["track"].to_numpy()
    return int(np.sum((t[1:] == t[:-1]) & (near[1:] != near[:-1])))


@pytest.mark.parametrize("rate, noise_px", [(30.0, 0.05), (30.0, 0.2), (100.0, 0.05), (100.0, 0.2)])
def test_reconstructed_hand_clusters_switch_at_most_once_in_10000(rate, noise_px):
    """Walk + hand clusters in the uneven studio, 3 stray blobs a camera, reconstructed, then tracked."""
    P = walk_with_hands(rate)
    rig = uneven_studio()
    take = project_detections(rig, P, ProjectionNoise(noise_px=noise_px, spurious_per_camera=3.0, seed=0))
    tracked = link_tracks(reconstruct(rig, take.detections).points, rate)
    assert nearest_switches(tracked, P) <= P.shape[0] * P.shape[1] / 10_000
