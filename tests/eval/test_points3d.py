"""3D points against the truth: constructed reconstructions with known misses and ghosts."""

import numpy as np
import pandas as pd
import pytest

from eval.points3d import cameras_seeing, ghost_rows, match_points, summarise_points


def _truth(n_frames=3, n_markers=5, seed=0):
    rng = np.random.default_rng(seed)
    rows = [(f, m, *rng.uniform(-1, 1, 3)) for f in range(n_frames) for m in range(n_markers)]
    return pd.DataFrame(rows, columns=["frame", "marker", "x", "y", "z"])


def test_errors_misses_and_ghosts_are_counted():
    truth = _truth()
    rng = np.random.default_rng(1)
    pts = truth[["frame", "x", "y", "z"]].copy()
    pts[["x", "y", "z"]] += rng.normal(0, 0.001, (len(pts), 3))
    missed = pts.index[[2, 7]]
    pts = pts.drop(missed)
    ghost = pd.DataFrame({"frame": [1], "x": [5.0], "y": [5.0], "z": [5.0]})
    pts = pd.concat([pts, ghost], ignore_index=True).sample(frac=1, random_state=3)
    m = match_points(pts, truth)
    assert (m.point_row < 0).sum() == 2
    assert set(m.index[m.point_row < 0]) == set(missed)
    ghosts = ghost_rows(m, len(pts))
    assert len(ghosts) == 1 and pts.iloc[ghosts[0]].x == 5.0
    found = m[m.point_row >= 0]
    back = pts.iloc[found.point_row.to_numpy()]
    np.testing.assert_allclose(found.dx_mm, 1e3 * (back.x.to_numpy() - found.x_true.to_numpy()))
    s = summarise_points(m, None, len(pts))
    assert s.markers == 15 and s.reconstructed == pytest.approx(13 / 15)
    assert s.ghosts == pytest.approx(1 / 14)
    assert s.rms_mm == pytest.approx(np.sqrt(3) * 1.0, rel=0.4)      # 1 mm per axis


def test_markers_seen_by_one_camera_are_not_held_against_the_reconstruction():
    truth = _truth(n_frames=1, n_markers=3)
    det = pd.DataFrame({"frame": 0, "camera": ["a", "b", "a", "a", "b", "c"],
                        "marker": [0, 0, 1, 2, 2, 2], "kind": "marker"})
    seeing = cameras_seeing(det)
    assert dict(zip(seeing.marker, seeing.n_cams_detected)) == {0: 2, 1: 1, 2: 3}
    pts = truth[truth.marker != 1][["frame", "x", "y", "z"]]
    s = summarise_points(match_points(pts, truth), seeing, len(pts))
    assert s.markers == 2 and s.reconstructed == 1.0 and s.ghosts == 0.0
    with pytest.raises(ValueError, match="columns"):
        match_points(pts.drop(columns="z"), truth)
