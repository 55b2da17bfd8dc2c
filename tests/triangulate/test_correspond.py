"""Unlabelled reconstruction: shuffled blobs of several views, spurious ones among them."""

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.rigs import default_studio
from detect.core import empty_detections
from mocap.options import OptionError
from triangulate import (
    OBSERVATION_COLUMNS,
    POINT_COLUMNS,
    TriangulationInputError,
    observed_pixels,
    reconstruct,
)

RIG = default_studio()


def _scene(rng, n_markers, n_frames, noise_px=0.05, spurious_per_view=3, hide=0.15, two_view=0):
    """Detections of random markers (shuffled, with spurious blobs) and the truth.

    Each camera misses a marker with probability ``hide``; the first
    ``two_view`` markers of a frame are seen by two cameras only (90 or 135
    degrees apart).

    Returns the detections table (with a ``marker`` column, -1 for spurious
    blobs) and the markers, (n_frames, n_markers, 3) m.
    """
    rows = []
    X = np.empty((n_frames, n_markers, 3))
    for f in range(n_frames):
        r = 1.2 * np.sqrt(rng.uniform(0, 1, n_markers))
        a = rng.uniform(0, 2 * np.pi, n_markers)
        X[f] = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.1, 2.0, n_markers)])
        p = RIG.project(X[f]) + rng.normal(0, noise_px, (len(RIG), n_markers, 2))
        seen = rng.random((len(RIG), n_markers)) > hide
        c0 = rng.integers(0, len(RIG), two_view)
        seen[:, :two_view] = False
        seen[c0, np.arange(two_view)] = True
        seen[(c0 + rng.integers(2, 4, two_view)) % len(RIG), np.arange(two_view)] = True
        for c, cam in enumerate(RIG):
            keep = seen[c] & cam.in_image(p[c])
            k = rng.poisson(spurious_per_view)
            xs = rng.uniform(0, cam.width - 1, k)
            ys = rng.uniform(0, cam.height - 1, k)
            rows.append(pd.DataFrame({
                "frame": f, "camera": cam.name,
                "x": np.r_[p[c, keep, 0], xs], "y": np.r_[p[c, keep, 1], ys],
                "marker": np.r_[np.flatnonzero(keep), np.full(k, -1)]}))
    det = pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=int(rng.integers(1 << 30)))
    return det.reset_index(drop=True), X


def _truth_views(det, n_frames, n_markers):
    """Number of cameras that saw each marker, (n_frames, n_markers)."""
    m = det[det.marker >= 0]
    n = np.zeros((n_frames, n_markers), dtype=int)
    np.add.at(n, (m.frame.to_numpy(), m.marker.to_numpy()), 1)
    return n


def _markers_of(rec, det):
    """Marker of each point's blobs (n_points, n_cams), -2 unused, and the point's marker."""
    blobs = rec.view_matrix(RIG.names)[0]  # blob ids: the row positions (the table has no blob_id)
    ids = np.where(blobs >= 0, det.marker.to_numpy()[np.maximum(blobs, 0)], -2)
    first = np.array([r[r > -2][0] for r in ids], dtype=int)
    pure = np.all((ids == first[:, None]) | (ids == -2), axis=1) & (first >= 0)
    return blobs, first, pure


@pytest.mark.parametrize("min_views", [2, 3])
def test_shuffled_blobs_with_spurious_ones(min_views):
    rng = np.random.default_rng(0)
    n_frames, n_markers = 3, 40
    det, X = _scene(rng, n_markers, n_frames, hide=0.3, two_view=4)
    # The search itself: without the two-view filters (the markers are new each frame: no support in
    # the frames beside; these two-view markers are in the image of
    # all 8 cameras, hidden in 6: pair_max_hidden=2 drops them, as test_ghosts shows).
    rec = reconstruct(RIG, det, min_views=min_views, pair_max_hidden=8, unambiguous_pairs=False,
                      pair_support_m=0.0)
    if min_views == 2:
        strict = reconstruct(RIG, det, min_views=2, pair_max_hidden=2)
        assert (strict.points.n_cams >= 3).all() and (rec.points.n_cams == 2).sum() >= 12
    pts = rec.points
    assert list(pts.columns) == POINT_COLUMNS
    views = _truth_views(det, n_frames, n_markers)
    blobs, first, pure = _markers_of(rec, det)
    # Each point's blobs are one marker's (no spurious blob, no mixing), each blob used once.
    if min_views == 3:
        assert pure.all()
    else:  # chance pairs of spurious blobs can make a two-view ghost: rarely
        assert (~pure).sum() <= 1 and (pts.n_cams[~pure] == 2).all()
    used = blobs[blobs >= 0]
    assert len(used) == len(np.unique(used))
    assert np.array_equal(pts.n_cams.to_numpy(), (blobs >= 0).sum(axis=1))
    # Every marker seen by min_views or more cameras is found, once, with all its blobs.
    got = set(zip(pts.frame[pure], first[pure]))
    want = {(f, m) for f, m in zip(*np.nonzero(views >= min_views))}
    assert got == want and pure.sum() == len(want)
    assert (views == 2).sum() >= 3  # the two-view case is exercised
    fp = pts.frame.to_numpy()[pure]
    assert np.array_equal(pts.n_cams.to_numpy()[pure], views[fp, first[pure]])
    # Positions within the noise: 0.05 px is about 0.2 mm at 4.5 m.
    err = np.linalg.norm(pts[["x", "y", "z"]].to_numpy()[pure] - X[fp, first[pure]], axis=1)
    many = pts.n_cams.to_numpy()[pure] >= 3
    assert np.sqrt(np.mean(err[many] ** 2)) < 2e-4
    assert err.max() < 1e-3
    assert pts.rms_px.max() < 0.3
    assert (pts.groupby("frame").point.apply(lambda s: list(s) == list(range(len(s))))).all()


def test_noise_free_blobs_give_exact_points():
    rng = np.random.default_rng(3)
    det, X = _scene(rng, 25, 1, noise_px=0.0, spurious_per_view=0, hide=0.0)
    rec = reconstruct(RIG, det)
    pts = rec.points
    first = det.marker.to_numpy()[rec.view_matrix(RIG.names)[0][:, 0]]
    assert len(pts) == 25 and (pts.n_cams == 8).all()
    assert np.abs(pts[["x", "y", "z"]].to_numpy() - X[0, first]).max() < 1e-9


def test_bad_input_and_empty_frames():
    rng = np.random.default_rng(4)
    det, _ = _scene(rng, 5, 1)
    bad = det.copy()
    bad.loc[0, "camera"] = "cam9"
    with pytest.raises(TriangulationInputError, match=r"\['cam9'\].*rig does not have"):
        reconstruct(RIG, bad)
    with pytest.raises(TriangulationInputError, match="lack column"):
        reconstruct(RIG, det.drop(columns="y"))
    with pytest.raises(TriangulationInputError, match="unknown option"):
        reconstruct(RIG, det, tolerance=1.0)
    with pytest.raises(OptionError, match="tol_px"):
        reconstruct(RIG, det, tol_px=-1.0)
    with pytest.raises(TriangulationInputError, match="min_views is 9 but the rig has 8 cameras"):
        reconstruct(RIG, det, min_views=9, min_support=9)
    # No detections at all, and the detector's own empty table.
    for empty in (det.iloc[:0], empty_detections()):
        out = reconstruct(RIG, empty)
        assert len(out) == 0 and list(out.points.columns) == POINT_COLUMNS
        assert len(out.observations) == 0 and list(out.observations.columns) == OBSERVATION_COLUMNS
    # A frame seen by one camera only gives no point (never an invented one).
    one = det[det.camera == "cam2"]
    assert len(reconstruct(RIG, one)) == 0
    # Frames without points are listed in the result.
    two = pd.concat([det, one.assign(frame=7)], ignore_index=True)
    out = reconstruct(RIG, two)
    assert set(out.points.frame) == {0} and out.frames.tolist() == [0, 7]
    # Blob ids must be unique (two takes' tables concatenated would mix their blobs).
    with pytest.raises(TriangulationInputError, match="blob_id must be unique"):
        reconstruct(RIG, det.assign(blob_id=0))


def test_a_rendered_walk_frame():
    """One frame of the simulated walk, rendered and detected: every marker found, no ghost."""
    from scipy.spatial import cKDTree

    from datasets.simulate import simulated_take
    from detect.batch import detect_take

    take = simulated_take("walk", frames=1, seed=5)
    det = detect_take(take, "two_hypothesis")
    rec = reconstruct(take.rig, det)
    pts = rec.points
    t3 = take.truth3d
    # The observations name the detector's blobs by id, with the pixels the table holds.
    obs = rec.observations
    assert len(obs) == pts.n_cams.sum() and obs.blob_id.is_unique
    xy = observed_pixels(det, obs.blob_id.to_numpy(), obs.used_alt.to_numpy())
    assert np.array_equal(xy, obs[["x_px", "y_px"]].to_numpy())
    m = obs.merge(pts, on=["frame", "point"])
    for cam in take.rig:
        g = m[m.camera == cam.name]
        r = np.hypot(*(cam.project(g[["x", "y", "z"]].to_numpy()) - g[["x_px", "y_px"]].to_numpy()).T)
        assert np.allclose(r, g.residual_px, atol=1e-6)
    d, i = cKDTree(t3[["x", "y", "z"]].to_numpy()).query(pts[["x", "y", "z"]].to_numpy())
    assert (d < 0.005).all()  # no ghost
    found = t3.marker.to_numpy()[i]
    assert len(set(found)) == len(found)
    assert len(found) >= 0.97 * len(t3)  # every walker marker is seen by 3 or more cameras
    assert np.median(d) < 1e-4 and np.sqrt(np.mean(d**2)) < 3e-4


_ORDER_SCENE = _scene(np.random.default_rng(7), 20, 1, spurious_per_view=2, two_view=2)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_order_of_the_blobs_does_not_matter(seed):
    det, _ = _ORDER_SCENE
    det = det.assign(blob_id=np.arange(len(det)) * 3 + 11)  # ids that are not row positions
    ref = reconstruct(RIG, det)
    perm = np.random.default_rng(seed).permutation(len(det))
    out = reconstruct(RIG, det.iloc[perm].reset_index(drop=True))
    key = [f"blob_{n}" for n in RIG.names]
    # The same blobs (by id, whatever the row order) make the same points.
    a_ids, b_ids = ref.view_matrix(RIG.names)[0], out.view_matrix(RIG.names)[0]
    assert sorted(map(tuple, a_ids)) == sorted(map(tuple, b_ids))
    xyz_ref = ref.points.assign(**dict(zip(key, a_ids.T))).set_index(key)[["x", "y", "z"]].sort_index()
    xyz = out.points.assign(**dict(zip(key, b_ids.T))).set_index(key)[["x", "y", "z"]].sort_index()
    assert np.abs(xyz.to_numpy() - xyz_ref.to_numpy()).max() < 1e-9


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_search_helpers_against_plain_references(seed):
    """Packed-key row sorting, the greedy winners, run minima and blob numbering, by brute force."""
    from triangulate.detection_table import _blob_in_frame_sorted, blob_in_frame
    from triangulate.matching import _smallest_of_runs, _unique_rows, _winners

    rng = np.random.default_rng(seed)
    n, k, m = int(rng.integers(1, 60)), int(rng.integers(1, 10)), int(rng.integers(2, 700))
    S = np.where(rng.random((n, k)) < 0.4, -1, rng.integers(0, m, (n, k)))
    S[rng.integers(0, n, n // 3)] = S[rng.integers(0, n, n // 3)]  # repeated rows
    got = _unique_rows(S)
    rows = [tuple(r) for r in S]
    want = sorted({r: i for i, r in reversed(list(enumerate(rows)))}.items())  # first index of each
    assert [rows[i] for i in got] == [r for r, _ in want] and list(got) == [i for _, i in want]
    # Winners: a candidate wins if, for every blob it uses, it has the highest score (ties: lowest index).
    blob = rng.integers(0, max(1, m // 2), m)
    score = rng.integers(0, 4, n).astype(float)  # ties are common
    best = {}
    for i in range(n):
        for o in S[i][S[i] >= 0]:
            b = blob[o]
            if b not in best or score[i] > score[best[b]]:
                best[b] = i
    ref = np.array([all(best[blob[o]] == i for o in S[i][S[i] >= 0]) for i in range(n)])
    assert np.array_equal(_winners(S, blob, score), ref)
    # The smallest value of each run of keys, the first of equal ones.
    key = np.sort(rng.integers(0, 8, n))
    val = rng.integers(0, 3, n).astype(float)
    sel = _smallest_of_runs(key, val)
    ref = [np.flatnonzero(key == kk)[np.argmin(val[key == kk])] for kk in np.unique(key)]
    assert list(sel) == ref
    # Blob numbers within a frame: the rank of the row among the frame's rows.
    frame = np.sort(rng.integers(0, 4, m))
    row = rng.permutation(m)[rng.integers(0, m, m)]  # rows repeat (a blob's two centres)
    # and a table sorted by frame: each row in one frame, the frames ascending with the rows
    # (the running count's way, without a sort)
    row_frame = np.sort(rng.integers(0, 4, m))
    sorted_rows = rng.integers(0, m, m)
    order = np.argsort(row_frame[sorted_rows], kind="stable")
    for rows, frames in ((row, frame), (sorted_rows[order], row_frame[sorted_rows[order]])):
        rank = blob_in_frame(rows, frames)
        assert np.array_equal(rank, _blob_in_frame_sorted(rows, frames))
        for f in np.unique(frames):
            sl = frames == f
            assert np.array_equal(rank[sl], np.unique(rows[sl], return_inverse=True)[1])


def test_a_view_off_by_many_of_its_sigma_is_dropped_though_within_the_pixel_threshold():
    rng = np.random.default_rng(11)
    X = np.column_stack([rng.uniform(-0.8, 0.8, 30), rng.uniform(-0.8, 0.8, 30), rng.uniform(0.3, 1.8, 30)])
    p = RIG.project(X) + rng.normal(0, 0.01, (len(RIG), 30, 2))
    # One view of every point partly hidden: its centre off by 0.15 px (15 sigmas; within the
    # first triangulation's threshold, the search tolerance).
    bad_cam = rng.integers(0, len(RIG), 30)
    angle = rng.uniform(0, 2 * np.pi, 30)
    p[bad_cam, np.arange(30)] += 0.15 * np.column_stack([np.cos(angle), np.sin(angle)])
    det = pd.DataFrame({"frame": 0, "camera": np.repeat(RIG.names, 30), "x": p[..., 0].ravel(),
                        "y": p[..., 1].ravel(), "sigma_px": 0.01,
                        "marker": np.tile(np.arange(30), len(RIG))})
    errs = {}
    for k in (0.0, 3.0):
        rec = reconstruct(RIG, det, robust_sigma=k)
        pts = rec.points
        assert len(pts) == 30
        rows = rec.view_matrix(RIG.names)[0]
        marker = det.marker.to_numpy()[rows.max(axis=1)]
        dropped = rows[np.arange(30), bad_cam[marker]] < 0
        errs[k] = np.linalg.norm(pts[["x", "y", "z"]].to_numpy() - X[marker], axis=1)
        if k == 0.0:
            assert not dropped.any()  # within the pixel threshold: kept
        else:
            assert dropped.all() and (pts.n_cams == len(RIG) - 1).all()
    assert np.sqrt(np.mean(errs[3.0] ** 2)) < 0.5 * np.sqrt(np.mean(errs[0.0] ** 2))
    with pytest.raises(OptionError, match="robust_sigma"):
        reconstruct(RIG, det, robust_sigma=-1.0)


def test_two_view_candidates_mutually_best_pairs_ranked_jointly():
    from triangulate.matching import best_candidates, lone_candidates

    blob = np.arange(10)
    # blob 0 has two partners (1 better than 2), 2 also pairs with 3 (its best), 4 ties 5 and 6,
    # 7-8 lies beyond the tolerance
    pq = np.array([[0, 1], [0, 2], [2, 3], [4, 5], [4, 6], [7, 8]])
    e = np.array([0.1, 0.3, 0.05, 0.2, 0.2, 0.6])
    assert best_candidates(pq, e, blob, 0.5).tolist() == [0, 2, 3]  # ties to the earlier candidate
    assert lone_candidates(pq, e, blob, 0.5).tolist() == []  # every blob within 0.5 px has a rival
    assert lone_candidates(pq, e, blob, 0.7).tolist() == [5]
    # a chain: 1-2 is the best of 1 and 2, so 0-1 and 2-3 lose their blobs
    chain = np.array([[0, 1], [1, 2], [2, 3]])
    assert best_candidates(chain, np.array([0.2, 0.1, 0.3]), blob, 0.5).tolist() == [1]
    # 2-3 first; 1-2 loses blob 2, after which 0-1 is the best of blob 1 (a second round)
    assert best_candidates(chain, np.array([0.3, 0.2, 0.1]), blob, 0.5).tolist() == [0, 2]
    # the two centres of an occluded blob (two observations, one blob): one pair of blobs, its best
    two = np.array([[0, 2], [1, 2]])
    assert best_candidates(two, np.array([0.3, 0.1]), np.array([0, 0, 1]), 0.5).tolist() == [1]
    assert best_candidates(pq[:0], e[:0], blob, 0.5).tolist() == []


def test_the_observations_table_is_built_when_read_and_travels_unbuilt():
    """The observations table is made on first access from its arrays: the same table, before or after
    pickling (a pool's worker sends the result back unbuilt), and built once."""
    import pickle

    from triangulate.reconstruction import ObservationArrays

    det, _ = _scene(np.random.default_rng(21), 25, 6, two_view=2)
    rec = reconstruct(RIG, det)
    assert isinstance(rec.__dict__["_observations"], ObservationArrays)
    back = pickle.loads(pickle.dumps(rec))
    assert isinstance(back.__dict__["_observations"], ObservationArrays)
    obs = rec.observations
    assert obs is rec.observations and list(obs.columns) == OBSERVATION_COLUMNS
    pd.testing.assert_frame_equal(back.observations, obs)
    pd.testing.assert_frame_equal(back.points, rec.points)
    # one row per view used: as many as the points' views, blob ids of the table, residuals small
    assert len(obs) == int(rec.points["n_cams"].sum())
    assert set(obs["blob_id"]) <= set(range(len(det)))
    assert obs["residual_px"].max() < 1.0
    assert rec.unused_blobs == len(det) - len(obs)


def test_a_long_table_of_arrow_strings_and_one_of_objects_give_the_same_points():
    """Over 4096 rows an Arrow string column's cameras are looked up by pyarrow; object names by
    factorisation: the same points, and the same refusal of a camera the rig does not have."""
    det, _ = _scene(np.random.default_rng(22), 40, 14)
    assert len(det) > 4096
    arrow = det.assign(camera=det["camera"].astype("string[pyarrow]"))
    objects = det.assign(camera=det["camera"].astype(object))
    pd.testing.assert_frame_equal(reconstruct(RIG, arrow).points, reconstruct(RIG, objects).points)
    for table in (arrow, objects):
        bad = table.copy()
        bad.loc[bad.index[7], "camera"] = "cam9"
        with pytest.raises(TriangulationInputError, match=r"\['cam9'\].*rig does not have"):
            reconstruct(RIG, bad)


@pytest.mark.parametrize("span", [40, 10_000, 2**61])
def test_the_order_by_frame_and_camera_is_lexsorts(span):
    """One stable sort of a packed key (int16 for a block of frames, int64 beyond, the two keys'
    lexsort where the key would overflow): lexsort's order, ties in row order."""
    from triangulate.detection_table import _by_frame_and_camera

    rng = np.random.default_rng(span % 1000)
    frame = rng.integers(0, span, 5000) + 7
    frame[::3] = frame[0]  # many ties
    cam = rng.integers(0, 8, 5000)
    assert np.array_equal(_by_frame_and_camera(frame, cam, 8), np.lexsort((cam, frame)))
