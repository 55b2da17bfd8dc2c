"""Finding the bar and the wand among blobs: synthetic point sets and rendered images."""

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.scenes import BAR_OFFSETS_M, THREE_WAND_OFFSETS_M
from datasets.simulate import simulated_take
from detect import DetectionInputError, detect_markers
from detect.pattern import cross_ratio, find_bar, order_collinear
from detect.pattern_batch import find_bar_batch, find_bar_in_detections


def _homography(rng):
    h = np.eye(3) + rng.normal(0, 0.3, (3, 3))
    h[2, :2] = rng.normal(0, 1e-3, 2)
    return h


def _apply(h, xy):
    p = np.c_[xy, np.ones(len(xy))] @ h.T
    return p[:, :2] / p[:, 2:]


def test_cross_ratio_of_equal_spacing_and_the_study_example():
    pts = np.array([[0, 0], [1, 0], [2, 0], [3, 0]], float)
    assert cross_ratio(pts) == pytest.approx(4 / 3)
    study = np.array([[187, 198], [255, 200], [325, 202], [394, 204]], float)
    assert cross_ratio(study) == pytest.approx(1.32, abs=0.005)      # the study's worked example
    batch = np.stack([pts, study, pts[:, ::-1]])
    np.testing.assert_allclose(cross_ratio(batch)[[0, 2]], 4 / 3)
    pts3 = np.c_[pts, np.zeros(4)]
    assert cross_ratio(pts3) == pytest.approx(4 / 3)
    assert np.isnan(cross_ratio(np.zeros((4, 2))))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, D\)"):
        cross_ratio(np.zeros((3, 2)))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_cross_ratio_is_projectively_invariant(seed):
    rng = np.random.default_rng(seed)
    s = np.sort(rng.uniform(-1, 1, 4))
    s[1:] += np.arange(1, 4) * 0.05                                   # keep the points apart
    d = rng.normal(size=2)
    pts = s[:, None] * d / np.linalg.norm(d) + rng.normal(size=2)
    h = _homography(rng)
    img = _apply(h, pts)
    # the map must keep the points on one side of the line at infinity
    w = (np.c_[pts, np.ones(4)] @ h.T)[:, 2]
    if np.all(w > 0) or np.all(w < 0):
        assert cross_ratio(img) == pytest.approx(cross_ratio(pts), rel=1e-7)


def test_order_collinear_sorts_along_the_line():
    rng = np.random.default_rng(3)
    pts = np.array([[10, 5], [40, 20], [20, 10], [30, 15]], float)
    ordered, order = order_collinear(pts)
    np.testing.assert_array_equal(order, [0, 2, 3, 1])
    ordered_b, _ = order_collinear(np.stack([pts, pts[::-1] + rng.normal(0, 1e-3, (4, 2))]))
    np.testing.assert_allclose(ordered_b[0], ordered_b[1], atol=1e-2)
    vertical = np.array([[0, 9], [0, 1], [0, 5]], float)
    np.testing.assert_array_equal(order_collinear(vertical)[1], [1, 2, 0])


def _bar_image(rng, offsets, n_spurious=0, length_px=300.0):
    d = rng.normal(size=2)
    d /= np.linalg.norm(d)
    h = np.eye(3)
    h[2, :2] = rng.normal(0, 1e-4, 2)                                   # mild perspective
    o = np.asarray(offsets) / offsets[-1]
    markers = _apply(h, (o * length_px)[:, None] * d + [600, 500]) + rng.normal(0, 0.1, (len(o), 2))
    spurious = rng.uniform([0, 0], [1280, 1024], (n_spurious, 2))
    xy = np.r_[markers, spurious]
    perm = rng.permutation(len(xy))
    return xy[perm], np.argsort(perm)[: len(o)]


@pytest.mark.parametrize("seed", range(20))
def test_three_marker_wand_is_found_and_ordered_among_spurious_blobs(seed):
    rng = np.random.default_rng(seed)
    xy, truth = _bar_image(rng, THREE_WAND_OFFSETS_M, n_spurious=6)
    m = find_bar(xy, THREE_WAND_OFFSETS_M)
    assert m is not None and not m.symmetric
    if not m.ambiguous:
        np.testing.assert_array_equal(m.indices, truth)
    assert np.isnan(m.cross_ratio)


@pytest.mark.parametrize("seed", range(20))
def test_four_marker_bar_is_found_in_canonical_order(seed):
    rng = np.random.default_rng(100 + seed)
    xy, truth = _bar_image(rng, BAR_OFFSETS_M, n_spurious=8)
    m = find_bar(xy, BAR_OFFSETS_M)
    assert m is not None and m.symmetric and not m.ambiguous
    found = xy[m.indices]
    assert found[-1, 0] > found[0, 0]                                  # first marker on the left
    assert set(m.indices) == set(truth)
    assert m.cross_ratio == pytest.approx(4 / 3, abs=0.01)
    assert m.line_rms_px < 0.5


def test_no_bar_and_bad_input():
    rng = np.random.default_rng(0)
    assert find_bar(rng.uniform(0, 1000, (3, 2)), BAR_OFFSETS_M) is None
    assert find_bar(np.zeros((0, 2)), BAR_OFFSETS_M) is None
    # four collinear points equally spaced are not the 3-marker wand's spacing
    line = np.array([[0, 0], [100, 0], [200, 0]], float)
    assert find_bar(line, THREE_WAND_OFFSETS_M) is None
    with pytest.raises(DetectionInputError, match="increase"):
        find_bar(line, (0.0, 0.5, 0.3))
    with pytest.raises(DetectionInputError, match="shape"):
        find_bar(np.zeros((4, 3)), BAR_OFFSETS_M)


def test_two_bars_in_view_are_ambiguous():
    a = np.array([[100, 100], [200, 100], [300, 100], [400, 100]], float)
    b = a + [0, 400]
    m = find_bar(np.r_[a, b], BAR_OFFSETS_M)
    assert m is not None and m.ambiguous and m.n_candidates == 2


def test_bar_found_in_rendered_study_images():
    take = simulated_take("study", frames=3, seed=4)
    truth = take.truth2d
    taped = set(range(*take.scene.segments["3m_taped"])) | set(range(*take.scene.segments["6m_taped"]))
    found = 0
    for f in take.frames:
        det = detect_markers(take.image("study", f), "grey_com_bg")
        m = find_bar(det[["x", "y"]].to_numpy(), BAR_OFFSETS_M)
        if m is None:
            # a taped centre marker turned away from the camera can vanish: reported, not guessed
            assert f in taped and len(det) < 4
            continue
        assert not m.ambiguous
        t = truth[(truth.frame == f) & (truth.kind == "marker")].sort_values("marker")
        got = det[["x", "y"]].to_numpy()[m.indices]
        ref = t[["x_ellipse", "y_ellipse"]].to_numpy(float)
        if np.hypot(*(got[0] - ref[0])) > np.hypot(*(got[0] - ref[-1])):
            ref = ref[::-1]                                              # symmetric bar
        assert np.all(np.hypot(*(got - ref).T) < 2.0)
        if f not in taped:
            assert m.cross_ratio == pytest.approx(4 / 3, abs=0.01)
        found += 1
    assert found >= 9


def test_wand_observations_from_a_detections_table():
    rng = np.random.default_rng(7)
    rows = []
    truth = {}
    for cam in ("cam0", "cam1", "cam10", "cam2"):
        for f in range(5):
            if cam == "cam2" and f == 3:
                continue                                                 # no image at all
            xy, order = _bar_image(rng, THREE_WAND_OFFSETS_M, n_spurious=2)
            if cam == "cam1" and f == 0:
                xy = xy[:1]                                              # wand not visible
            else:
                truth[cam, f] = xy[order]
            rows.append(pd.DataFrame({"frame": f, "camera": cam, "x": xy[:, 0], "y": xy[:, 1]}))
    det = pd.concat(rows, ignore_index=True)
    obs = find_bar_in_detections(det, THREE_WAND_OFFSETS_M)
    assert obs.cameras == ("cam0", "cam1", "cam2", "cam10")
    assert obs.xy.shape == (4, 5, 3, 2)
    np.testing.assert_array_equal(obs.frames, np.arange(5))
    for (cam, f), xy in truth.items():
        c = obs.cameras.index(cam)
        if np.all(np.isfinite(obs.xy[c, f])):
            np.testing.assert_allclose(obs.xy[c, f], xy)
    assert obs.counts.loc["cam1", "none"] >= 1
    assert obs.counts.loc["cam2", "none"] >= 1
    assert obs.counts[["found", "ambiguous", "none"]].sum(axis=1).eq(5).all()
    assert obs.counts.found.sum() >= 16
    with pytest.raises(DetectionInputError, match="columns"):
        find_bar_in_detections(det.drop(columns="y"), THREE_WAND_OFFSETS_M)


def _same_match(got, ref):
    """A batched result equals find_bar's: the same blobs in the same order, the same figures."""
    if ref is None:
        return got is None
    if got is None or got.ambiguous != ref.ambiguous or got.n_candidates != ref.n_candidates:
        return False
    np.testing.assert_array_equal(got.indices, ref.indices)
    for name in ("cross_ratio", "line_rms_px", "spacing_error", "score"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-12, atol=1e-12,
                                   equal_nan=True)
    return True


def _random_images(rng, offsets, n_images, n_blobs):
    """Bars (some with perspective, noise and spurious blobs), lines of equal spacing, pure noise."""
    out = []
    for _ in range(n_images):
        kind = rng.integers(0, 4)
        if kind == 0:                                                    # random blobs
            xy = rng.uniform(0, 1280, (n_blobs, 2))
        elif kind == 1:                                                  # equally spaced line
            d = rng.normal(size=2)
            xy = np.arange(n_blobs)[:, None] * 60 * d / np.linalg.norm(d) + [300, 300]
            xy = xy + rng.normal(0, rng.choice([0.0, 0.5, 3.0]), xy.shape)
        else:                                                            # the bar and spurious blobs
            xy, _ = _bar_image(rng, offsets, n_spurious=n_blobs - len(offsets),
                               length_px=rng.uniform(5, 400))
            if kind == 3 and n_blobs > len(offsets):                     # a spurious blob on the line
                xy[-1] = xy[0] + rng.uniform(-0.3, 1.3) * (xy[1] - xy[0])
        out.append(xy)
    return np.stack(out)


@pytest.mark.parametrize("offsets", [BAR_OFFSETS_M, THREE_WAND_OFFSETS_M])
@pytest.mark.parametrize("extra", [0, 1, 2, 4])
def test_batch_equals_find_bar_on_random_images(offsets, extra):
    rng = np.random.default_rng(11 + extra)
    xy = _random_images(rng, offsets, 150, len(offsets) + extra)
    xy[3, 0] = np.nan                                                    # a NaN blob goes one by one
    res = find_bar_batch(xy, offsets)
    assert len(res) == len(xy)
    same = [_same_match(res.match(k), find_bar(xy[k], offsets)) for k in range(len(xy))]
    assert all(same), np.flatnonzero(~np.array(same))
    assert 0 < res.found.sum() < len(xy)                                 # both outcomes exercised
    tight = find_bar_batch(xy, offsets, line_tol_px=0.2, line_tol_rel=0.0, cr_tol=0.01)
    assert all(_same_match(tight.match(k), find_bar(xy[k], offsets, line_tol_px=0.2, line_tol_rel=0.0,
                                                    cr_tol=0.01)) for k in range(len(xy)))


def test_batch_ambiguity_and_bad_input():
    a = np.array([[100, 100], [200, 100], [300, 100], [400, 100]], float)
    two = np.r_[a, a + [0, 400]][None]
    res = find_bar_batch(two, BAR_OFFSETS_M)
    assert res.found[0] and res.ambiguous[0] and res.n_candidates[0] == 2
    assert _same_match(res.match(0), find_bar(two[0], BAR_OFFSETS_M))
    assert not find_bar_batch(a[None, :3], BAR_OFFSETS_M).found.any()   # fewer blobs than markers
    with pytest.raises(DetectionInputError, match="shape"):
        find_bar_batch(a, BAR_OFFSETS_M)
    with pytest.raises(DetectionInputError, match="unknown bar options"):
        find_bar_batch(a[None], BAR_OFFSETS_M, line_tol=3.0)


def test_detections_table_equals_image_by_image_on_rendered_take():
    take = simulated_take("calibration", frames=2, seed=3)
    det = pd.concat([detect_markers(take.image(c.name, f), "grey_com_bg").assign(frame=f, camera=c.name)
                     for f in take.frames for c in take.rig], ignore_index=True)
    rng = np.random.default_rng(0)
    extra = det.sample(12, random_state=1).assign(x=lambda d: d.x + rng.uniform(-200, 200, len(d)))
    det = pd.concat([det, extra], ignore_index=True)                     # some images with spurious blobs
    off = take.scene.params["wand_offsets_m"]
    obs = find_bar_in_detections(det, off)
    assert obs.counts.found.sum() > 0
    for (cam, f), g in det.groupby(["camera", "frame"]):
        m = find_bar(g[["x", "y"]].to_numpy(float), off)
        got = obs.xy[obs.cameras.index(cam), list(obs.frames).index(f)]
        if m is None or m.ambiguous:
            assert np.isnan(got).all()
        else:
            np.testing.assert_array_equal(got, g[["x", "y"]].to_numpy(float)[m.indices])
