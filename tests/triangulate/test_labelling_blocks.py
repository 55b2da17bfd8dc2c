"""Labelling in blocks of frames (memory flat with the take): the labels and statistics of one pass."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from triangulate import MarkerSet
from triangulate.labelling import pair_stats, pair_stats_blocks, resolve_mirrors, resolve_mirrors_blocks
from triangulate.marker_sets import label_position_blocks, label_positions

HAND = np.array([[0.0, 0.0, 0.0], [0.018, 0.0, 0.0], [0.0, 0.022, 0.0], [0.0, 0.0, 0.016],
                 [0.015, 0.015, 0.012]])


def _blocks(pos, size):
    return lambda: (pos[lo:lo + size] for lo in range(0, len(pos), size))


def _distances(p):
    return np.linalg.norm(p[:, None] - p[None], axis=2)


def _hand(rng, n_frames=80, noise_m=0.001, at=(0.2, 0.1, 1.0)):
    rot = Rotation.from_rotvec(np.outer(np.linspace(0, 5, n_frames), [0.3, 0.5, 0.8])).as_matrix()
    return np.array(at) + np.einsum("fij,mj->fmi", rot, HAND) + rng.normal(0, noise_m, (n_frames, 5, 3))


def _grid(n_frames, n_markers=16, seed=0, hidden=0.05):
    """(F, n, 3) m: a swaying, wobbling grid 0.12 m apart, ``hidden`` of the samples NaN, and a late track."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n_markers)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n_markers] * 0.12
    base = np.column_stack([g - g.mean(axis=0), np.full(n_markers, 1.0)])
    t = np.arange(n_frames)[:, None, None] / 100.0
    sway = np.concatenate([0.4 * np.sin(0.7 * t), 0.3 * np.cos(0.5 * t), 0.1 * np.sin(1.3 * t)], axis=2)
    pos = base[None] + sway + 0.004 * np.sin(3.0 * t + rng.uniform(0, 6, (1, n_markers, 1)))
    pos[rng.random(pos.shape[:2]) < hidden] = np.nan
    return pos, base


@pytest.mark.parametrize("size", [1, 7, 64, 500])
def test_pair_statistics_in_blocks_are_one_passes(size):
    pos, base = _grid(300)
    expected = _distances(base)[np.triu_indices(len(base), 1)]
    med, spread = pair_stats(pos, 10, expected, 0.003)
    bmed, bspread, together = pair_stats_blocks(_blocks(pos, size), pos.shape[1], 10, expected, 0.003)
    near = np.zeros(med.shape, bool)
    for d in np.unique(expected):
        near |= np.abs(med - d) <= 2 * 0.003
    np.testing.assert_array_equal(bmed[near], med[near])  # the exact percentiles: the same values
    np.testing.assert_array_equal(bspread[near], spread[near])
    np.testing.assert_allclose(bmed, med, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(bspread, spread, rtol=1e-6, atol=1e-12)
    seen = np.isfinite(pos[..., 0]).astype(float)
    want = (seen.T @ seen) > 0
    np.fill_diagonal(want, False)
    np.testing.assert_array_equal(together, want)


@pytest.mark.parametrize("size", [1, 3, 13, 80])
def test_mirror_fit_in_blocks_is_one_passes(size):
    rng = np.random.default_rng(0)
    pos = _hand(rng)
    pos[rng.random(pos.shape[:2]) < 0.15] = np.nan  # runs of frames cut by what is seen
    D = _distances(HAND)
    for marker in (np.array([0, 3, 2, 1, 4]), np.arange(5)):
        want = resolve_mirrors(marker, pos, HAND, D, 0.003)
        assert resolve_mirrors_blocks(marker, _blocks(pos, size), HAND, D, 0.003).tolist() == want.tolist()
    # a sixth track seen with two partners only: decided by its distances, from its own frames
    later = _hand(rng, noise_m=0.0002)
    full = np.full((160, 6, 3), np.nan)
    full[:80, :5] = _hand(rng, noise_m=0.0002)
    full[80:, 5] = later[:, 1]
    full[80:, 2], full[80:, 4] = later[:, 2], later[:, 4]
    marker = np.array([0, 1, 2, 3, 4, 3])
    want = resolve_mirrors(marker, full, HAND, D, 0.003)
    assert want.tolist() == [0, 1, 2, 3, 4, 1]
    assert resolve_mirrors_blocks(marker, _blocks(full, size), HAND, D, 0.003).tolist() == want.tolist()


@pytest.mark.parametrize("size", [5, 37, 1000])
def test_labels_in_blocks_are_one_passes(size):
    """A grid set (symmetric: the mirror fit runs) and two hand clusters with a track in pieces."""
    rng = np.random.default_rng(4)
    grid, base = _grid(400, 16, seed=1)
    h1, h2 = _hand(rng, 400, 0.0003, (0.5, 0.5, 1.0)), _hand(rng, 400, 0.0003, (-0.5, 0.4, 1.1))
    pos = np.concatenate([grid, h1, h2], axis=1)
    piece = np.full((400, 1, 3), np.nan)  # h2's marker 1 tracked in two pieces
    piece[250:, 0] = pos[250:, 16 + 5 + 1]
    pos[250:, 16 + 5 + 1] = np.nan
    pos = np.concatenate([pos, piece], axis=1)
    sets = [MarkerSet.from_positions("grid", [f"g{i}" for i in range(16)], base[:16], tolerance_m=0.01),
            MarkerSet.from_positions("h1", [f"a{i}" for i in range(5)], HAND, tolerance_m=0.003),
            MarkerSet.from_positions("h2", [f"b{i}" for i in range(5)], HAND, tolerance_m=0.003)]
    lab, mset = label_positions(pos, sets)
    blab, bmset = label_position_blocks(_blocks(pos, size), pos.shape[1], sets)
    assert (lab != "").sum() >= 20  # most tracks named
    assert blab.tolist() == lab.tolist() and bmset.tolist() == mset.tolist()
