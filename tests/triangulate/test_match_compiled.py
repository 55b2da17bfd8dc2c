"""The compiled correspondence search (triangulate._match) against the numpy path it ports.

The numpy path of :func:`triangulate.matching.match_frame` is the reference: on
simulated frames of the default studio (random markers in the volume,
shuffled, some views hidden, spurious blobs, occluded blobs' second centres)
the kernel must find the same points (the same rows, and in the same order,
which numbers the points of ``reconstruct``).
"""

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.rigs import default_studio
from triangulate import ReconstructOptions, matching, reconstruct, rig_arrays
from triangulate.views import undistort_rows

_match = pytest.importorskip("triangulate._match")

RIG = default_studio()
CAMS = rig_arrays(RIG)
N_CAMS = len(RIG)


def _volume(rng, n):
    """Points within 1.2 m of the axis, 0.1 to 2 m up: (n, 3) m."""
    r = 1.2 * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.1, 2.0, n)])


def _frame(rng, n_markers=50, hide=0.1, spurious=0.3, occluded=0.0, two_view=0, noise_px=0.05,
           cameras=None):
    """One frame's observations as ``match_frame`` takes them, and the marker of each.

    Markers at random in the volume, projected with ``noise_px`` noise; each
    view hidden with probability ``hide``; the first ``two_view`` markers seen
    by two cameras only; Poisson(``spurious``) random blobs a view; a fraction
    ``occluded`` of the views made occluded blobs: the blob's centre off by
    2-6 px and its second centre (a second observation of the same blob) at
    the truth, or the other way round. Blobs are numbered in a shuffled order;
    observations are sorted by camera (stably, the second centres after the
    first ones, as ``reconstruct`` orders them).

    Returns cam (M,) int, nrm (M, 2) float, blob (M,) int, marker (M,) int (-1 spurious).
    """
    X = _volume(rng, n_markers)
    px = RIG.project(X) + rng.normal(0, noise_px, (N_CAMS, n_markers, 2))
    seen = rng.random((N_CAMS, n_markers)) > hide
    c0 = rng.integers(0, N_CAMS, two_view)
    seen[:, :two_view] = False
    seen[c0, np.arange(two_view)] = True
    seen[(c0 + rng.integers(2, 4, two_view)) % N_CAMS, np.arange(two_view)] = True
    cam, xy, marker, first, alt_xy = [], [], [], [], []
    for c, camera in enumerate(RIG):
        if cameras is not None and c not in cameras:
            continue
        keep = np.flatnonzero(seen[c] & camera.in_image(px[c]))
        k = rng.poisson(spurious)
        pts = np.concatenate([px[c, keep], _spurious(rng, camera, k)])
        cam.append(np.full(len(pts), c))
        xy.append(pts)
        marker.append(np.r_[keep, np.full(k, -1)])
        occ = rng.random(len(pts)) < occluded
        shift = rng.uniform(2, 6, len(pts))[:, None] * _unit2(rng, len(pts))
        wrong_first = rng.random(len(pts)) < 0.5
        a = pts.copy()
        a[occ & wrong_first] += shift[occ & wrong_first]  # the second centre is the right one
        xy[-1] = np.where((occ & ~wrong_first)[:, None], pts + shift, pts)
        first.append(occ)
        alt_xy.append(a)
    if not cam:
        return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    cam, xy, marker = np.concatenate(cam), np.concatenate(xy), np.concatenate(marker)
    occ, alt_xy = np.concatenate(first), np.concatenate(alt_xy)
    blob = rng.permutation(len(cam))  # shuffled blob numbers
    # the second centres after all first ones, then a stable sort by camera
    o_cam = np.r_[cam, cam[occ]]
    o_xy = np.concatenate([xy, alt_xy[occ]])
    o_blob = np.r_[blob, blob[occ]]
    o_marker = np.r_[marker, marker[occ]]
    order = np.argsort(o_cam, kind="stable")
    o_cam = o_cam[order]
    nrm = undistort_rows(CAMS, o_cam, o_xy[order])
    return o_cam.astype(np.int64), nrm, o_blob[order].astype(np.int64), o_marker[order]


def _spurious(rng, camera, k):
    """k blobs at random in a camera's image, (k, 2) px."""
    return rng.uniform([0, 0], [camera.width - 1, camera.height - 1], (k, 2))


def _unit2(rng, n):
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([np.cos(a), np.sin(a)])


def _both(cam, nrm, blob, opts, seed_pairs=None, monkeypatch=None):
    """match_frame by the kernel and by the numpy path."""
    assert matching._match is not None
    fast = matching.match_frame(CAMS, cam, nrm, blob, opts, seed_pairs)
    monkeypatch.setattr(matching, "_match", None)
    try:
        ref = matching.match_frame(CAMS, cam, nrm, blob, opts, seed_pairs)
    finally:
        monkeypatch.undo()
    return fast, ref


def _rows(S):
    """The rows of S as a sorted list of tuples (a set of rows, multiplicity kept)."""
    return sorted(map(tuple, S.tolist()))


def _check(cam, nrm, blob, opts, monkeypatch, seed_pairs=None):
    fast, ref = _both(cam, nrm, blob, opts, seed_pairs, monkeypatch)
    assert fast.dtype == np.int64 and fast.shape[1] == N_CAMS
    assert _rows(fast) == _rows(ref)
    np.testing.assert_array_equal(fast, ref)  # the order too: it numbers reconstruct's points
    return fast


def _pure(S, marker):
    """Rows whose observations are all one true marker's."""
    ids = np.where(S >= 0, marker[np.maximum(S, 0)], -2)
    first = np.array([r[r > -2][0] for r in ids])
    return ((ids == first[:, None]) | (ids == -2)).all(axis=1) & (first >= 0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 90), hide=st.sampled_from([0.1, 0.3]),
       spurious=st.sampled_from([0.3, 3.0]), min_views=st.sampled_from([2, 3]))
def test_random_frames_same_points(seed, n, hide, spurious, min_views):
    rng = np.random.default_rng(seed)
    cam, nrm, blob, marker = _frame(rng, n, hide=hide, spurious=spurious)
    with pytest.MonkeyPatch.context() as mp:
        S = _check(cam, nrm, blob, ReconstructOptions(min_views=min_views), mp)
    # Not a vacuous agreement: most markers are found, from their own blobs.
    if min_views == 3 and hide == 0.1:
        assert _pure(S, marker).sum() >= 0.8 * n


def test_the_benchmark_frame_and_its_points(monkeypatch):
    """The issue's frame: 50 markers, 10% hidden, 0.3 spurious blobs a view, 0.05 px noise."""
    for seed in range(10):
        rng = np.random.default_rng(seed)
        cam, nrm, blob, marker = _frame(rng, 50)
        S = _check(cam, nrm, blob, ReconstructOptions(), monkeypatch)
        assert len(S) >= 48 and _pure(S, marker).mean() >= 0.95


@pytest.mark.parametrize("seed", range(8))
def test_occluded_blobs_second_centres(seed, monkeypatch):
    """Two observations share a blob index: at most one of them is used, the right one mostly."""
    rng = np.random.default_rng(100 + seed)
    cam, nrm, blob, marker = _frame(rng, 40, occluded=0.2, spurious=1.0)
    assert len(np.unique(blob)) < len(blob)
    for opts in (ReconstructOptions(), ReconstructOptions(min_views=3)):
        S = _check(cam, nrm, blob, opts, monkeypatch)
        used = blob[S[S >= 0]]
        assert len(np.unique(used)) == len(used)  # each blob once


@pytest.mark.parametrize("seed", range(6))
def test_two_view_pairs(seed, monkeypatch):
    """min_views=2: markers seen by two cameras only come as lone epipolar pairs."""
    rng = np.random.default_rng(200 + seed)
    cam, nrm, blob, marker = _frame(rng, 30, two_view=8, spurious=0.5, noise_px=0.02)
    S = _check(cam, nrm, blob, ReconstructOptions(min_views=2), monkeypatch)
    assert ((S >= 0).sum(axis=1) == 2).sum() >= 3  # the lone pairs were exercised
    S3 = _check(cam, nrm, blob, ReconstructOptions(min_views=3), monkeypatch)
    assert ((S3 >= 0).sum(axis=1) >= 3).all()


@pytest.mark.parametrize("opts", [ReconstructOptions(tol_px=1.0), ReconstructOptions(tol_px=4.0),
                                  ReconstructOptions(max_rounds=1), ReconstructOptions(min_support=4),
                                  ReconstructOptions(pair_tol_px=2.0, min_angle_deg=20.0)])
def test_options(opts, monkeypatch):
    for seed in range(3):
        cam, nrm, blob, _ = _frame(np.random.default_rng(300 + seed), 60, hide=0.2, spurious=2.0,
                                   occluded=0.05)
        _check(cam, nrm, blob, opts, monkeypatch)


def test_seed_pairs_given(monkeypatch):
    """The second search (all camera pairs among the blobs left) does the work when the first has few."""
    one = np.zeros((N_CAMS, N_CAMS), dtype=bool)
    one[0, 1] = one[1, 0] = True
    for seed in range(3):
        cam, nrm, blob, marker = _frame(np.random.default_rng(400 + seed), 50, spurious=1.0)
        for pairs in (one, np.zeros_like(one), np.ones_like(one)):
            S = _check(cam, nrm, blob, ReconstructOptions(), monkeypatch, seed_pairs=pairs)
            assert _pure(S, marker).sum() >= 40


def test_small_and_degenerate_frames(monkeypatch):
    opts = ReconstructOptions()
    rng = np.random.default_rng(5)
    # empty, and a single observation
    for m in (0, 1):
        cam, nrm, blob, _ = _frame(rng, 1, hide=0.0, spurious=0.0)
        S = _check(cam[:m], nrm[:m], blob[:m], opts, monkeypatch)
        assert S.shape == (0, N_CAMS)
    # one camera only: no pair, no point
    cam, nrm, blob, _ = _frame(rng, 30, cameras={3})
    assert len(cam) > 10
    assert len(_check(cam, nrm, blob, opts, monkeypatch)) == 0
    # a camera without observations (others see everything)
    cam, nrm, blob, marker = _frame(rng, 40, cameras={0, 1, 2, 4, 5, 6, 7}, spurious=1.0)
    S = _check(cam, nrm, blob, opts, monkeypatch)
    assert (S[:, 3] == -1).all() and _pure(S, marker).sum() >= 35
    # two cameras only
    cam, nrm, blob, marker = _frame(rng, 20, cameras={0, 2}, hide=0.0, spurious=0.0, noise_px=0.01)
    S = _check(cam, nrm, blob, opts, monkeypatch)
    assert len(S) >= 10 and ((S >= 0).sum(axis=1) == 2).all()
    # observations without coordinates (NaN: reconstruct never passes them) take part in nothing
    cam, nrm, blob, marker = _frame(rng, 40, spurious=1.0)
    nrm = nrm.copy()
    nrm[::7] = np.nan
    S = _check(cam, nrm, blob, opts, monkeypatch)
    assert len(S) >= 30 and not np.isin(S, np.arange(0, len(cam), 7)).any()
    # the same marker twice (two blobs on one point): numpy and kernel agree on which
    cam, nrm, blob, _ = _frame(rng, 30, hide=0.0, spurious=0.0)
    cam2, nrm2 = np.r_[cam, cam], np.concatenate([nrm, nrm])
    order = np.argsort(cam2, kind="stable")
    _check(cam2[order], nrm2[order], np.r_[blob, blob + len(blob)][order], opts, monkeypatch)


def test_kernel_rejects_bad_arrays():
    cam, nrm, blob, _ = _frame(np.random.default_rng(6), 20)
    opts = ReconstructOptions()
    rest = (CAMS.R, CAMS.t, CAMS.centers, CAMS.focal, CAMS.dlt_basis, CAMS.seed_pairs, N_CAMS,
            opts.tol_px, 2.5, 0.5, 1e-3, 3, 2, 20)
    with pytest.raises(ValueError, match="sorted"):
        _match.match(cam[::-1].copy(), nrm, blob, *rest)
    with pytest.raises(ValueError, match="sizes"):
        _match.match(cam, nrm[:-1].copy(), blob, *rest)
    with pytest.raises(ValueError, match="blob"):
        _match.match(cam, nrm, -blob - 1, *rest)
    out = np.frombuffer(_match.match(cam, nrm, blob, *rest), dtype=np.int64)
    assert out.flags.writeable and len(out) % N_CAMS == 0 and len(out) > 0
    none = _match.match(cam[:0], nrm[:0], blob[:0], *rest)  # the kernel alone takes an empty frame
    assert len(none) == 0


def test_reconstruct_same_table(monkeypatch):
    """End to end: the points table is the same with and without the kernels (numbering included).

    Without them: the numpy search frame by frame, the numpy hypotheses and two-view ambiguity."""
    from triangulate import ghosts, hypotheses

    rows = []
    rng = np.random.default_rng(7)
    for f in range(4):
        X = _volume(rng, 40)
        p = RIG.project(X) + rng.normal(0, 0.05, (N_CAMS, 40, 2))
        for c, camera in enumerate(RIG):
            keep = (rng.random(40) > 0.15) & camera.in_image(p[c])
            k = rng.poisson(1.0)
            xy = np.concatenate([p[c, keep], _spurious(rng, camera, k)])
            occ = rng.random(len(xy)) < 0.1
            alt = np.where(occ[:, None], xy, np.nan)
            xy = np.where(occ[:, None], xy + 4 * _unit2(rng, len(xy)), xy)
            rows.append(pd.DataFrame({"frame": f, "camera": camera.name, "x": xy[:, 0], "y": xy[:, 1],
                                      "occluded": occ, "x_alt": alt[:, 0], "y_alt": alt[:, 1]}))
    det = pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=3).reset_index(drop=True)
    for min_views in (2, 3):
        fast = reconstruct(RIG, det, min_views=min_views)
        with monkeypatch.context() as mp:
            mp.setattr(matching, "_match", None)
            mp.setattr(ghosts, "_match", None)
            mp.setattr(hypotheses, "_solve", None)
            ref = reconstruct(RIG, det, min_views=min_views)
        assert len(fast) >= 150
        assert fast.observations.used_alt.any()
        pd.testing.assert_frame_equal(fast.points, ref.points)
        pd.testing.assert_frame_equal(fast.observations, ref.observations)


@pytest.mark.parametrize("kernel", [True, False])
def test_match_frame_refuses_unsorted_cameras_on_both_paths(kernel, monkeypatch):
    from triangulate import TriangulationInputError

    if not kernel:
        monkeypatch.setattr(matching, "_match", None)
    cam, nrm, blob, _ = _frame(np.random.default_rng(8), 20)
    with pytest.raises(TriangulationInputError, match="sorted"):
        matching.match_frame(CAMS, cam[::-1].copy(), nrm, blob, ReconstructOptions())
    with pytest.raises(TriangulationInputError, match="sorted"):
        matching.match_frame(CAMS, np.where(cam == cam.max(), N_CAMS, cam), nrm, blob, ReconstructOptions())


def test_match_frames_is_match_frame_of_each_frame(monkeypatch):
    """The kernel's whole-table call: each frame's rows of match_frame, in table indices, frame by frame."""
    rng = np.random.default_rng(11)
    parts = [_frame(rng, 30, spurious=1.0, occluded=0.1, two_view=3) for _ in range(5)]
    parts.insert(2, _frame(rng, 1, hide=0.0)[:3] + (None,))  # a frame of few observations
    cam = np.concatenate([p[0] for p in parts])
    nrm = np.concatenate([p[1] for p in parts])
    blob = np.concatenate([p[2] for p in parts])
    bounds = np.cumsum([0] + [len(p[0]) for p in parts])
    opts = ReconstructOptions()
    rows, frame = matching.match_frames(CAMS, cam, nrm, blob, opts, bounds)
    for f, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
        one = matching.match_frame(CAMS, cam[lo:hi], nrm[lo:hi], blob[lo:hi], opts)
        np.testing.assert_array_equal(rows[frame == f], np.where(one >= 0, one + lo, -1))
    assert (np.diff(frame) >= 0).all() and len(rows) > 100
    monkeypatch.setattr(matching, "_match", None)
    ref_rows, ref_frame = matching.match_frames(CAMS, cam, nrm, blob, opts, bounds)
    assert _rows(np.column_stack([ref_frame, ref_rows])) == _rows(np.column_stack([frame, rows]))


def test_match_frames_refuses_bad_bounds_and_unsorted_cameras():
    from triangulate import TriangulationInputError

    cam, nrm, blob, _ = _frame(np.random.default_rng(12), 20)
    opts = ReconstructOptions()
    with pytest.raises(TriangulationInputError, match="bounds"):
        matching.match_frames(CAMS, cam, nrm, blob, opts, np.array([0, len(cam) - 1]))
    with pytest.raises(TriangulationInputError, match="sorted"):
        matching.match_frames(CAMS, cam[::-1].copy(), nrm, blob, opts, np.array([0, len(cam)]))
