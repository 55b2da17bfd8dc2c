"""Near-symmetric marker sets: the mirror relabelling that distances cannot tell, decided by positions."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from triangulate import MarkerSet
from triangulate.labelling import near_symmetries, resolve_mirrors
from triangulate.tracks import TrackingError

# A 5-marker hand cluster, m: swapping markers 1 and 3 keeps every distance within 2.2 mm
HAND = np.array([[0.0, 0.0, 0.0], [0.018, 0.0, 0.0], [0.0, 0.022, 0.0], [0.0, 0.0, 0.016],
                 [0.015, 0.015, 0.012]])


def _distances(p):
    return np.linalg.norm(p[:, None] - p[None], axis=2)


def _moving(rng, n_frames=80, noise_m=0.001):
    """(F, 5, 3) m: the cluster turning in the volume, with noise."""
    rot = Rotation.from_rotvec(np.outer(np.linspace(0, 5, n_frames), [0.3, 0.5, 0.8])).as_matrix()
    noise = rng.normal(0, noise_m, (n_frames, 5, 3))
    return np.array([0.2, 0.1, 1.0]) + np.einsum("fij,mj->fmi", rot, HAND) + noise


def test_near_symmetries_of_the_hand_cluster():
    perms = [p.tolist() for p in near_symmetries(_distances(HAND), 0.003)]
    assert [0, 3, 2, 1, 4] in perms  # the 1 <-> 3 mirror
    assert [0, 1, 2, 3, 4] not in perms  # the identity is not listed
    assert near_symmetries(_distances(HAND), 0.001) == []
    tetra = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3]], float)  # all distances differ
    assert near_symmetries(_distances(tetra), 0.005) == []


def test_mirror_labelling_is_undone_by_the_rigid_fit():
    pos = _moving(np.random.default_rng(0))
    D = _distances(HAND)
    wrong = np.array([0, 3, 2, 1, 4])  # tracks 1 and 3 named after each other: every distance fits
    assert np.abs(D[np.ix_(wrong, wrong)] - D).max() < 0.003
    out = resolve_mirrors(wrong, pos, HAND, D, 0.003)
    assert out.tolist() == [0, 1, 2, 3, 4]
    assert resolve_mirrors(np.arange(5), pos, HAND, D, 0.003).tolist() == [0, 1, 2, 3, 4]  # right: kept


def test_a_track_seen_with_two_partners_only_is_named_by_its_distances():
    rng = np.random.default_rng(1)
    pos = _moving(rng, noise_m=0.0002)
    D = _distances(HAND)
    # Five tracks of the whole take, and a sixth: marker 1 again, later, seen with markers 2 and 4
    # only, named 3 (its distances to 2 and 4 fit 3 within 2.2 mm)
    later = _moving(rng, noise_m=0.0002)
    full = np.full((160, 6, 3), np.nan)
    full[:80, :5] = pos
    full[80:, 5] = later[:, 1]
    full[80:, 2], full[80:, 4] = later[:, 2], later[:, 4]
    marker = np.array([0, 1, 2, 3, 4, 3])
    out = resolve_mirrors(marker, full, HAND, D, 0.003)
    assert out.tolist() == [0, 1, 2, 3, 4, 1]


def test_positions_of_a_marker_set_are_checked():
    with pytest.raises(TrackingError, match="positions_m"):
        MarkerSet("c", ("a", "b", "c"), _distances(HAND[:3]), positions_m=HAND[:2])
    ms = MarkerSet.from_positions("hand", [f"m{k}" for k in range(5)], HAND, tolerance_m=0.003)
    np.testing.assert_allclose(ms.positions_m, HAND)
    assert MarkerSet.from_offsets("bar", ("a", "b"), (0.0, 0.5)).positions_m is None


@pytest.mark.parametrize("noise_m, labelled", [(0.0002, False), (0.001, True)])
def test_a_fit_follows_the_scatter_of_the_distances(noise_m, labelled):
    """Tracks 1.4-2.3 mm off the distances of a set (tolerance 3 mm) fit it only if they scatter as much."""
    import pandas as pd

    from triangulate.marker_sets import label_tracks

    tri = np.array([[0.0, 0.0, 0.0], [0.020, 0.0, 0.0], [0.0, 0.024, 0.0]])
    ms = MarkerSet.from_positions("tri", ("a", "b", "c"), tri, tolerance_m=0.003)
    off = tri * (1 + 0.0015 / 0.022)  # sides 1.4, 1.6, 2.1 mm longer: another cluster, alike
    rng = np.random.default_rng(3)
    rot = Rotation.from_rotvec(np.outer(np.linspace(0, 3, 60), [0.2, 0.9, 0.4])).as_matrix()
    pos = np.einsum("fij,mj->fmi", rot, off) + rng.normal(0, noise_m, (60, 3, 3)) + 1.0
    pts = pd.DataFrame({"frame": np.repeat(np.arange(60), 3), "track": np.tile(np.arange(3), 60),
                        "x": pos[..., 0].ravel(), "y": pos[..., 1].ravel(), "z": pos[..., 2].ravel()})
    out = label_tracks(pts, [ms])
    assert (out["label"] != "").all() == labelled and ((out["label"] != "").any() == labelled)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_seed_of_least_error_wins_over_the_first_that_fits(seed):
    """Three of the hand's five markers (4, 1, 3) on tracks, tracks 1 and 3 seen together 9 frames only.

    Known distances: 4-1 (19.4 mm) and 4-3 (21.6 mm), which markers 0-1 (18 mm) and 0-2 (22 mm)
    fit too within the tolerance: the first four markers' seed names them 0, 1, 2; the seed of
    markers 1, 3, 4 fits them exactly.
    """
    import pandas as pd

    from triangulate.marker_sets import label_tracks

    pos = _moving(np.random.default_rng(seed), n_frames=40, noise_m=0.0006)
    seen = {4: np.arange(40), 1: np.r_[0:20, 31:40], 3: np.arange(11, 30)}  # 1 with 3: frames 11-19
    rows = [pd.DataFrame({"frame": f, "track": t, "x": pos[f, m, 0], "y": pos[f, m, 1], "z": pos[f, m, 2]})
            for t, (m, f) in enumerate(seen.items())]
    pts = pd.concat(rows, ignore_index=True).sort_values("frame", kind="stable")
    ms = MarkerSet.from_positions("hand", [f"m{k}" for k in range(5)], HAND, tolerance_m=0.003)
    out = label_tracks(pts, [ms])
    named = out.groupby("track")["label"].first().to_dict()
    assert named == {0: "m4", 1: "m1", 2: "m3"}
