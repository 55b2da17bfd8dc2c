"""Occluded blobs' two centres: the other views choose, on constructed occlusions."""

import numpy as np
import pandas as pd
import pytest

from datasets.rigs import default_studio
from triangulate import TriangulationInputError, reconstruct, resolve_hypotheses, triangulate

RIG = default_studio()


def _occluded_views(rng, n, max_ambiguous=3, noise_px=0.05, shift_px=(1.0, 3.0)):
    """Points whose views may offer a wrong centre beside the right one.

    Returns the truth (n, 3), primary and alternative centres (8, n, 2) and
    which of the two is right (8, n) (True: the alternative), ambiguous (8, n).
    """
    r = 1.2 * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    X = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.1, 2.0, n)])
    right = RIG.project(X) + rng.normal(0, noise_px, (8, n, 2))
    k = rng.integers(1, max_ambiguous + 1, n)
    amb = np.argsort(rng.random((8, n)), axis=0) < k[None]  # k random views of each point
    # The wrong centre: the half-disc fit's error, 1-3 px in a random direction.
    phi = rng.uniform(0, 2 * np.pi, (8, n))
    shift = rng.uniform(*shift_px, (8, n))[..., None] * np.stack([np.cos(phi), np.sin(phi)], -1)
    wrong = right + shift
    alt_right = amb & (rng.random((8, n)) < 0.5)
    primary = np.where(alt_right[..., None], wrong, right)
    alt = np.where(amb[..., None], np.where(alt_right[..., None], right, wrong), np.nan)
    return X, primary, alt, alt_right, amb


@pytest.mark.parametrize("max_enumerate", [6, 0])
def test_the_consistent_centre_wins(max_enumerate):
    rng = np.random.default_rng(0)
    X, primary, alt, alt_right, amb = _occluded_views(rng, 3000)
    res = resolve_hypotheses(RIG, primary, alt, max_enumerate=max_enumerate)
    assert np.array_equal(res.ambiguous, amb)
    assert not (res.use_alt & ~amb).any()
    correct = (res.use_alt == alt_right)[amb].mean()
    assert correct > 0.995
    # The chosen centres triangulate as well as the right ones would.
    oracle = triangulate(RIG, np.where(alt_right[..., None], alt, primary))
    err = np.linalg.norm(res.triangulation.points - X, axis=1)
    err_oracle = np.linalg.norm(oracle - X, axis=1)
    err_primary = np.linalg.norm(triangulate(RIG, primary) - X, axis=1)
    assert np.sqrt(np.mean(err**2)) < 1.05 * np.sqrt(np.mean(err_oracle**2))
    assert np.sqrt(np.mean(err_primary**2)) > 3 * np.sqrt(np.mean(err**2))


def test_two_views_with_one_ambiguous():
    """With two views the wrong centre is found off the epipolar line (when it is)."""
    rng = np.random.default_rng(1)
    X, primary, alt, alt_right, amb = _occluded_views(rng, 500, max_ambiguous=1)
    two = np.zeros((8, 500), dtype=bool)
    first = np.argmax(amb, axis=0)
    two[first, np.arange(500)] = True
    two[(first + 2) % 8, np.arange(500)] = True  # a camera 90 degrees round
    primary = np.where(two[..., None], primary, np.nan)
    alt = np.where(two[..., None], alt, np.nan)
    res = resolve_hypotheses(RIG, primary, alt)
    assert (res.use_alt == alt_right)[res.ambiguous].mean() > 0.8


def test_shapes_are_checked():
    p = RIG.project(np.array([[0.0, 0.0, 1.0]]))
    with pytest.raises(TriangulationInputError, match="points2d_alt"):
        resolve_hypotheses(RIG, p, p[:7])
    with pytest.raises(TriangulationInputError, match="max_enumerate"):
        resolve_hypotheses(RIG, p, p, max_enumerate=-1)


def test_reconstruct_records_the_choice_per_camera():
    rng = np.random.default_rng(2)
    n = 30
    X, primary, alt, alt_right, amb = _occluded_views(rng, n, max_ambiguous=2)
    rows = []
    for c, cam in enumerate(RIG):
        rows.append(pd.DataFrame({"frame": 0, "camera": cam.name, "x": primary[c, :, 0],
                                  "y": primary[c, :, 1], "occluded": amb[c],
                                  "x_alt": alt[c, :, 0], "y_alt": alt[c, :, 1], "marker": np.arange(n),
                                  "alt_right": alt_right[c]}))
    det = pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=3).reset_index(drop=True)
    rec = reconstruct(RIG, det, tol_px=4.0)
    pts = rec.points
    assert len(pts) == n and (pts.n_cams >= 7).all()
    obs = rec.observations  # blob ids are the row positions (the table has no blob_id)
    assert (obs.used_alt.to_numpy() == det.alt_right.to_numpy()[obs.blob_id]).mean() > 0.99
    blobs = rec.view_matrix(RIG.names)[0]
    m = det.marker.to_numpy()[blobs.max(axis=1)]
    err = np.linalg.norm(pts[["x", "y", "z"]].to_numpy() - X[m], axis=1)
    assert np.sqrt(np.mean(err**2)) < 3e-4


@pytest.mark.parametrize("max_enumerate", [6, 2, 0])
def test_compiled_choice_is_the_numpy_choice(max_enumerate, monkeypatch):
    """The kernel (triangulate._solve.hypotheses) picks what the numpy path picks, view for view."""
    from triangulate import hypotheses
    from triangulate.views import rig_arrays

    if hypotheses._solve is None:
        pytest.skip("the compiled kernel is not built")
    rig = default_studio()
    cams = rig_arrays(rig)
    rng = np.random.default_rng(3)
    n = 1500
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0.1, 2, n)])
    p = rig.project(X) + rng.normal(0, 0.1, (len(rig), n, 2))
    p[rng.random((len(rig), n)) < 0.2] = np.nan
    alt = p + rng.normal(0, 2, p.shape)
    amb = rng.random((len(rig), n)) < rng.uniform(0, 1, n)[None]  # 0 to 8 ambiguous views a point
    alt[~amb] = np.nan
    swap = (rng.random((len(rig), n)) < 0.5) & amb
    p1 = np.where(swap[..., None], alt, p)
    p2 = np.where(swap[..., None], p, alt)
    fast = hypotheses.choose_hypotheses(cams, p1, p2, max_enumerate=max_enumerate)
    monkeypatch.setattr(hypotheses, "_solve", None)
    ref = hypotheses.choose_hypotheses(cams, p1, p2, max_enumerate=max_enumerate)
    assert fast.sum() > 500
    np.testing.assert_array_equal(fast, ref)
    # the choice is right where the alternative is the truth (2 px against 0.1 px noise)
    good = amb & np.isfinite(p[..., 0]) & (np.isfinite(p[..., 0]).sum(axis=0) >= 4)[None]
    if max_enumerate == 6:
        assert np.mean(fast[good] == swap[good]) > 0.85  # measured 0.90 (up to 8 ambiguous views a point)
