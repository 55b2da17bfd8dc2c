"""Ghost-free points: duplicated rows, the capture volume, the box, unambiguous two-view points."""

import logging

import numpy as np
import pandas as pd
import pytest

from calib import Rig
from datasets.rigs import default_studio
from datasets.walking import load_c3d_markers
from mocap.options import OptionError
from triangulate.correspond import ReconstructOptions, reconstruct
from triangulate.views import rig_arrays

RIG = default_studio()


def table(rig, X, frame=0, skip=()):
    """Detections of points X (N, 3) in every camera of ``rig``; ``skip``: (camera, point) unseen."""
    px = rig.project(np.asarray(X, float))
    rows = [(frame, rig.names[c], *px[c, i]) for c in range(len(rig)) for i in range(len(X))
            if (c, i) not in skip and np.isfinite(px[c, i, 0])]
    return pd.DataFrame(rows, columns=["frame", "camera", "x", "y"])


def near(points, X, tol=1e-3):
    P = points[["x", "y", "z"]].to_numpy()
    return np.array([len(P) > 0 and np.linalg.norm(P - x, axis=1).min() < tol for x in np.atleast_2d(X)])


def test_duplicated_rows_are_merged_with_a_warning(caplog):
    X = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.4], [-0.4, 0.1, 0.6]])
    det = table(RIG, X)
    once = reconstruct(RIG, det)
    twice = pd.concat([det, det.iloc[:5]], ignore_index=True).sample(frac=1.0, random_state=2)
    with caplog.at_level(logging.WARNING, logger="triangulate.correspond"):
        rec = reconstruct(RIG, twice)
    assert "5 detection rows repeat" in caplog.text
    assert len(rec.points) == len(once.points) == 3 and rec.points["n_cams"].tolist() == [8, 8, 8]
    np.testing.assert_allclose(np.sort(rec.points[["x", "y", "z"]].to_numpy(), axis=0),
                               np.sort(once.points[["x", "y", "z"]].to_numpy(), axis=0), atol=1e-9)


@pytest.mark.parametrize("kw, key", [
    ({"box_min_m": (0.0, 0.0, 1.0), "box_max_m": (1.0, 1.0, 0.5)}, "box_min_m"),  # min > max on z
    ({"box_min_m": (0.0, 0.0, 0.0)}, "box_max_m"),
    ({"box_max_m": (1.0, 1.0, 1.0)}, "box_min_m"),
    ({"box_min_m": (0.0, 0.0), "box_max_m": (1.0, 1.0, 1.0)}, "box_min_m"),
    ({"box_min_m": (0.0, 0.0, np.nan), "box_max_m": (1.0, 1.0, 1.0)}, "box_min_m"),
    ({"floor": "maybe"}, "floor"),
    ({"floor_margin_m": -0.1}, "floor_margin_m"),
])
def test_bad_volume_options_name_the_field(kw, key):
    with pytest.raises(OptionError) as e:
        ReconstructOptions(**kw)
    assert e.value.key == key and str(e.value).startswith(key)


def test_box_and_floor_drop_points_outside():
    X = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [0.0, 0.0, -0.5], [0.0, 0.3, 0.05]])
    det = table(RIG, X)
    assert near(reconstruct(RIG, det).points, X).all()  # no floor calibration: all kept
    assert near(reconstruct(RIG, det, floor="on").points, X).tolist() == [True, True, False, True]
    floored = Rig(RIG.cameras, metadata={"floor": {"method": "L-frame"}})
    assert near(reconstruct(floored, det).points, X).tolist() == [True, True, False, True]
    assert near(reconstruct(floored, det, floor="off").points, X).all()
    assert near(reconstruct(floored, det, floor_margin_m=0.6).points, X).all()
    boxed = reconstruct(RIG, det, box_min_m=(-0.2, -1.0, 0.0), box_max_m=(0.2, 1.0, 2.0))
    assert near(boxed.points, X).tolist() == [True, False, False, True]


def test_two_view_point_dropped_when_a_free_blob_shares_its_epipolar_line():
    rig = Rig(RIG.cameras[:3])
    c0, c1 = rig.centers()[:2]
    A = np.array([0.1, 0.2, 1.0])
    on_plane = A + 0.25 * (c1 - c0) / np.linalg.norm(c1 - c0)  # in the plane of A and the two centres
    off_plane = on_plane + np.array([0.0, 0.0, 0.2])
    for B, kept in ((on_plane, False), (off_plane, True)):
        # A seen by cameras 0 and 1 only; B only by camera 1: a blob no point explains, which on the
        # plane lies on A's epipolar line in camera 1 (either of the two could be A's view there)
        det = table(rig, [A, B], skip={(2, 0), (0, 1), (2, 1)})
        rec = reconstruct(rig, det)
        assert near(rec.points, A)[0] == kept
        assert len(rec.points) == int(kept)  # nor a point of A's ray with B's blob


def test_two_view_point_kept_when_the_competing_blob_is_a_verified_points():
    # B on A's epipolar plane is seen by all three cameras: its blob in camera 1 lies on A's
    # epipolar line but is B's view (three consistent rays), and a blob is one marker's: A's two
    # blobs have no other reading. (Before, any blob on the line made A ambiguous: the hand
    # clusters lost 0.6-0.7 % of their markers so, 98.2 -> 98.9 % recall at 0.2 px, ghosts equal.)
    rig = Rig(RIG.cameras[:3])
    c0, c1 = rig.centers()[:2]
    A = np.array([0.1, 0.2, 1.0])
    B = A + 0.25 * (c1 - c0) / np.linalg.norm(c1 - c0)
    det = table(rig, [A, B], skip={(2, 0)})  # A seen by cameras 0 and 1 only; B by all three
    rec = reconstruct(rig, det)
    assert near(rec.points, np.vstack([A, B])).all() and len(rec.points) == 2
    assert rec.points["n_cams"].sort_values().tolist() == [2, 3]
    # a stray blob on the same line in camera 1 competes again
    stray = table(rig, [A + 0.5 * (c1 - c0) / np.linalg.norm(c1 - c0)], skip={(0, 0), (2, 0)})
    rec = reconstruct(rig, pd.concat([det, stray], ignore_index=True))
    assert near(rec.points, B).all() and not near(rec.points, A)[0]


def walk_detections(n_frames, noise=0.2, spurious=10, merge_px=4.0, seed=0):
    """Real markers (the bundled Qualisys walk) seen by the default studio, with stray blobs."""
    rng = np.random.default_rng(seed)
    pos = load_c3d_markers().positions[:n_frames]
    size = np.array([c.size for c in RIG.cameras], float)
    rows, truth = [], []
    for f in range(n_frames):
        X = pos[f][np.isfinite(pos[f, :, 0])]
        px = RIG.project(X)
        vis = np.isfinite(px[..., 0]) & (px >= 0).all(axis=2) & (px < size[:, None]).all(axis=2)
        for c in range(len(RIG)):
            d = np.linalg.norm(px[c][:, None] - px[c][None], axis=2)
            np.fill_diagonal(d, np.inf)
            vis[c] &= ~(d < merge_px).any(axis=1)  # merged blobs: neither is usable
        truth.append(X[vis.sum(axis=0) >= 2])
        for c in range(len(RIG)):
            xy = np.vstack([px[c][vis[c]] + rng.normal(0, noise, (vis[c].sum(), 2)),
                            rng.uniform(0, size[c], (spurious, 2))])
            rows.append(pd.DataFrame({"frame": f, "camera": RIG.names[c], "x": xy[:, 0], "y": xy[:, 1]}))
    det = pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=seed)
    return det, truth


def score(points, truth, tol=0.01):
    found = ghosts = 0
    for f, T in enumerate(truth):
        P = points.loc[points["frame"] == f, ["x", "y", "z"]].to_numpy()
        d = np.linalg.norm(P[:, None] - T[None], axis=2) if len(P) else np.full((0, len(T)), np.inf)
        found += int((d.min(axis=0, initial=np.inf) < tol).sum())
        ghosts += int((d.min(axis=1, initial=np.inf) >= tol).sum())
    return found / sum(len(T) for T in truth), ghosts / max(len(points), 1)


def test_real_motion_with_stray_blobs_few_ghosts_full_recall():
    det, truth = walk_detections(100)
    # By default: the volume, the unambiguous pairs and the two-view points' support in the
    # neighbouring frames. Measured: 100 %, 0.00 % (0 of 5500 points).
    recall, ghosts = score(reconstruct(RIG, det).points, truth)
    assert recall >= 0.99 and ghosts <= 0.005
    rec = reconstruct(RIG, det, floor="on", pair_max_hidden=2)  # the studio's world is on its floor
    recall, ghosts = score(rec.points, truth)
    assert recall >= 0.99 and ghosts <= 0.005  # measured 100 %, 0.00 %
    # Without the support rule: 3.5 % (0.54 % with pair_max_hidden=2, which drops markers a body
    # hides from all but two cameras on the rendered walk); without any rule 4.3 %.
    assert 0.01 < score(reconstruct(RIG, det, floor="on", pair_support_m=0.0).points, truth)[1] < 0.06
    old = reconstruct(RIG, det, unambiguous_pairs=False, volume=False, pair_max_hidden=6, pair_support_m=0.0)
    assert score(old.points, truth)[1] > 0.03


def test_two_view_point_kept_only_with_a_point_near_it_in_a_neighbouring_frame():
    from triangulate.ghosts import unsupported_pairs

    frame = np.array([0, 0, 1, 1, 2, 5])
    X = np.array([[0.0, 0, 1], [1.0, 0, 1], [0.1, 0, 1], [2.0, 0, 1], [1.9, 0.0, 1.0], [3.0, 0, 1]])
    n_views = np.array([5, 2, 2, 2, 4, 2])
    out = unsupported_pairs(frame, X, n_views, 0.25)
    # frame 0's pair: frame 1 has points, none within 0.25 m; frame 1's first pair: frame 0's point
    # 0.1 m away; its second: frame 2's 0.1 m away; frame 5: no neighbour has points, not judged
    assert out.tolist() == [False, True, False, False, False, False]
    assert not unsupported_pairs(frame, X, n_views, 1.5).any()
    # a point seen by only two cameras for many frames supports itself: kept
    t = np.arange(30)
    walk = np.column_stack([0.01 * t, np.zeros(30), np.ones(30)])
    assert not unsupported_pairs(t, walk, np.full(30, 2), 0.25).any()


def test_frames_of_independent_poses_do_not_judge_each_others_pairs():
    from triangulate.ghosts import unsupported_pairs

    # a bar placed anew each frame (1 m apart): its 3-view markers have no neighbour in the next
    # frame, so that frame says nothing of the pairs; the same pair in a continuing take is dropped
    frame = np.repeat(np.arange(3), 3)
    X = np.array([[0.0, 0, 1], [0.1, 0, 1], [0.2, 0, 1], [1.0, 0, 1], [1.1, 0, 1], [1.2, 0, 1],
                  [2.0, 0, 1], [2.1, 0, 1], [2.2, 0, 1]])
    n_views = np.array([3, 3, 2] * 3)
    assert not unsupported_pairs(frame, X, n_views, 0.25).any()
    still = X.copy()
    still[:, 0] = np.tile([0.0, 0.1, 0.2], 3)
    still[5] = [0.9, 0, 1]  # frame 1's pair lies 0.7 m from every point of frames 0 and 2
    assert unsupported_pairs(frame, still, n_views, 0.25).tolist() == [False] * 5 + [True] + [False] * 3


def test_pure_clutter_gives_almost_no_points():
    rng = np.random.default_rng(5)
    rows = [pd.DataFrame({"frame": f, "camera": c.name, "x": rng.uniform(0, c.size[0], 10),
                          "y": rng.uniform(0, c.size[1], 10)}) for f in range(100) for c in RIG.cameras]
    det = pd.concat(rows, ignore_index=True)
    rec = reconstruct(RIG, det, floor="on", pair_max_hidden=2)
    assert len(rec.points) <= 20  # measured 16 in 100 frames of 80 stray blobs (195 before)
    assert (rec.points["z"] >= -0.1).all()
    assert len(reconstruct(RIG, det, floor="on", min_views=3).points) == 0


def test_compiled_ambiguity_is_the_numpy_test(monkeypatch):
    """ambiguous_pairs by the kernel (triangulate._match.ambiguous) and by numpy agree pair for pair."""
    from triangulate import ghosts
    from triangulate.views import rig_arrays, undistort_rows

    if ghosts._match is None:
        pytest.skip("the compiled kernel is not built")
    cams = rig_arrays(RIG)
    rng = np.random.default_rng(4)
    frame, cam, xy = [], [], []
    for f in range(6):
        for c, camera in enumerate(RIG.cameras):
            k = 60
            frame.append(np.full(k, f))
            cam.append(np.full(k, c))
            xy.append(rng.uniform(0, 1, (k, 2)) * camera.size)
    frame, cam, xy = np.concatenate(frame), np.concatenate(cam), np.concatenate(xy)
    row = np.arange(len(frame))
    nrm = undistort_rows(cams, cam, xy)
    blocks = frame * len(RIG) + cam
    p = rng.integers(0, len(frame), 4000)
    other = (cam[p] + rng.integers(1, len(RIG), len(p))) % len(RIG)  # q: the same frame, another camera
    lo = np.searchsorted(blocks, frame[p] * len(RIG) + other)
    q = lo + rng.integers(0, 60, len(p))
    for tol in (0.5, 2.0, 8.0):
        fast = ghosts.ambiguous_pairs(cams, frame, cam, row, nrm, p, q, tol)
        with monkeypatch.context() as mp:
            mp.setattr(ghosts, "_match", None)
            ref = ghosts.ambiguous_pairs(cams, frame, cam, row, nrm, p, q, tol)
        assert 0 < fast.sum() < len(p)
        np.testing.assert_array_equal(fast, ref)


def test_two_view_tolerance_follows_the_measured_noise():
    """A stray blob 0.3 px off a two-view point's epipolar line: ambiguous at 0.5 px, not at 0.02 px."""
    rig = Rig(RIG.cameras[:3])
    cams = rig_arrays(rig)
    c0, c1 = rig.centers()[:2]
    A = np.array([0.1, 0.2, 1.0])
    on_plane = A + 0.25 * (c1 - c0) / np.linalg.norm(c1 - c0)
    normal = np.cross(c1 - c0, A - c0)
    normal /= np.linalg.norm(normal)
    px_per_m = cams.focal[1] / np.linalg.norm(on_plane - c1)
    B = on_plane + normal * 0.3 / px_per_m  # its blob in camera 1 about 0.3 px off A's epipolar line
    rng = np.random.default_rng(2)
    others = np.column_stack([rng.uniform(-0.6, 0.6, (12, 2)), rng.uniform(0.3, 1.6, 12)])
    # A seen by cameras 0 and 1 only, B by camera 1 only (a blob no point explains)
    det = table(rig, np.vstack([A, B, others]), skip={(2, 0), (0, 1), (2, 1)})
    det[["x", "y"]] += rng.normal(0, 0.02, (len(det), 2))
    rec = reconstruct(rig, det)
    assert rec.noise.source == "measured" and rec.noise.scale.max() < 0.04
    assert near(rec.points, np.vstack([A, others])).all()  # A kept: nothing else within 3 sigmas
    assert len(rec.points) == 13
    fixed = reconstruct(rig, det, pair_tol_sigma=0.0)  # 0.5 px whatever the noise: B's blob competes
    assert not near(fixed.points, A)[0] and near(fixed.points, others).all()


def test_compiled_neighbour_support_is_the_numpy_test(monkeypatch):
    """unsupported_pairs by the kernel (_match.near_in_frame) and by numpy agree point for point."""
    from triangulate import ghosts

    if ghosts._match is None or not hasattr(ghosts._match, "near_in_frame"):
        pytest.skip("the compiled kernel is not built")
    rng = np.random.default_rng(9)
    # frames of 0-40 points (some frames missing), moving 0-0.3 m a frame: every case of the rule
    n = rng.integers(0, 40, 300)
    n[rng.random(300) < 0.1] = 0
    frame = np.repeat(np.arange(300), n)
    X = rng.uniform(-1, 1, (len(frame), 3)) * 0.6 + np.array([0, 0, 1.0]) + \
        rng.uniform(0, 0.3, (len(frame), 1)) * frame[:, None] % 2.0
    n_views = rng.choice([2, 2, 3, 4, 8], len(frame))
    for radius in (0.05, 0.25, 0.6):
        fast = ghosts.unsupported_pairs(frame, X, n_views, radius)
        for df in (-1, 1):
            idx = np.flatnonzero(n_views == 2)
            got = ghosts._near_in_frame(frame, X, idx, df, radius ** 2)
            with monkeypatch.context() as mp:
                mp.setattr(ghosts, "_match", None)
                want = ghosts._near_in_frame(frame, X, idx, df, radius ** 2)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
        with monkeypatch.context() as mp:
            mp.setattr(ghosts, "_match", None)
            ref = ghosts.unsupported_pairs(frame, X, n_views, radius)
        assert 0 < fast.sum() < (n_views == 2).sum()
        np.testing.assert_array_equal(fast, ref)
    with pytest.raises(ValueError, match="ascending"):
        ghosts._match.near_in_frame(frame[::-1].copy(), X, np.zeros(1, np.int64), 1, 1.0,
                                    np.zeros(1, np.uint8), np.zeros(1, np.uint8))
