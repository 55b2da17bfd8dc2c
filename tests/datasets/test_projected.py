"""Projected detections: markers through the full camera model, merges, dropouts, strays, truth kept."""

import numpy as np
import pytest

from datasets.errors import SceneError
from datasets.projected import ProjectionNoise, project_detections, uneven_studio


def test_exact_projection_and_truth_without_noise():
    rig = uneven_studio()
    X = np.array([[[0.0, 0.0, 1.0], [0.4, -0.2, 1.3], [-0.3, 0.3, 0.5]]] * 2)
    take = project_detections(rig, X, ProjectionNoise(noise_px=0, dropout=0, spurious_per_camera=0))
    det = take.detections
    assert len(det) == 2 * 3 * len(rig) and det["blob_id"].is_unique
    px = rig.project(X[0])
    for (cam, m), xy in zip(zip(det["camera"], take.marker), det[["x", "y"]].to_numpy()):
        np.testing.assert_allclose(xy, px[rig.names.index(cam), m], atol=1e-9)
    assert np.isfinite(take.observed_px).all()


def test_merged_blobs_dropped_and_strays_marked():
    rig = uneven_studio()
    X = np.array([[[0.0, 0.0, 1.0], [0.0005, 0.0, 1.0], [0.5, 0.3, 1.2]]])  # two 0.5 mm apart: one blob
    take = project_detections(rig, X, ProjectionNoise(noise_px=0, dropout=0, spurious_per_camera=5, seed=3))
    assert not np.isin(take.marker, [0, 1]).any() and (take.marker == 2).sum() == len(rig)
    strays = take.detections[take.marker == -1]
    sizes = {c.name: c.size for c in rig.cameras}
    assert len(strays) > 0 and all(0 <= x < sizes[c][0] and 0 <= y < sizes[c][1]
                                   for c, x, y in strays[["camera", "x", "y"]].itertuples(index=False))


def test_noise_and_dropout_rates():
    rig = uneven_studio()
    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, 0.2], [1, 1, 1.8], (50, 40, 3))
    take = project_detections(rig, X, ProjectionNoise(noise_px=0.3, dropout=0.1, spurious_per_camera=0,
                                                      merge_px=0))
    clean = project_detections(rig, X, ProjectionNoise(noise_px=0, dropout=0, spurious_per_camera=0,
                                                       merge_px=0))
    kept = np.isfinite(take.observed_px[..., 0]).sum() / np.isfinite(clean.observed_px[..., 0]).sum()
    assert kept == pytest.approx(0.9, abs=0.01)
    d = (take.observed_px - clean.observed_px)[np.isfinite(take.observed_px[..., 0])]
    assert d.std() == pytest.approx(0.3, rel=0.03)


@pytest.mark.parametrize("kw", [{"noise_px": -1}, {"dropout": 1.0}, {"merge_px": np.nan}])
def test_bad_settings_name_the_field(kw):
    with pytest.raises(SceneError, match=list(kw)[0]):
        ProjectionNoise(**kw)


def test_positions_of_the_wrong_shape_are_refused():
    with pytest.raises(SceneError, match="n_frames, n_markers, 3"):
        project_detections(uneven_studio(), np.zeros((4, 3)))
