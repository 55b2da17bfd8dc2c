"""Simulated takes on disk: images match the renderer, truth is consistent, seeds repeat."""

import numpy as np
import pandas as pd
import pytest

from datasets.render import TRUTH2D_COLUMNS, render_view
from datasets.scenes import study_scene
from datasets.simulate import frame_rng, simulate, simulated_take, summarise_truth


@pytest.fixture(scope="module")
def study_take(tmp_path_factory):
    return simulate("study", tmp_path_factory.mktemp("s") / "take", frames=3, seed=5,
                    progress=False, workers=1)


def test_study_take_layout_and_truth(study_take):
    take = study_take
    assert take.cameras == ["study"] and len(take) == 12
    assert take.manifest["scene"] == "study" and take.manifest["seed"] == 5
    assert take.manifest["params"]["segments"]["6m_taped"] == [9, 12]
    t2 = take.truth2d
    assert list(t2.columns) == TRUTH2D_COLUMNS
    assert len(take.truth3d) == 12 * 4
    assert (t2.groupby("frame").size() == 4).all()
    # Truth agrees with the rig: projected centres are the rig's projections.
    t3 = take.truth3d.sort_values(["frame", "marker"])
    proj = take.rig[0].project(t3[["x", "y", "z"]].to_numpy())
    t2s = t2.sort_values(["frame", "marker"])
    np.testing.assert_allclose(t2s[["x_proj", "y_proj"]].to_numpy(), proj, atol=1e-9)
    # Taped sets (frames 3-5 and 9-11): the centre markers lose the part of the
    # disc the orthographic law predicts, (1 + cos phi) / 2 for a tape axis at
    # phi to the line of sight; the outer markers and the bare sets lose nothing.
    scene = study_scene(n_images=3, seed=5)
    centre = take.rig[0].center
    for f, fr in enumerate(scene.frames):
        vis = t2s[t2s.frame == f].visible_fraction.to_numpy()
        if f in (3, 4, 5, 9, 10, 11):
            for k in (1, 2):
                los = centre - fr.positions[k]
                cos_phi = fr.tape_axis[k] @ los / np.linalg.norm(los)
                assert vis[k] == pytest.approx((1 - cos_phi) / 2, abs=0.03)
            assert vis[0] == 1 and vis[3] == 1
        else:
            assert np.all(vis == 1)
    # Saturation at 3 m, none at 6 m.
    assert t2[t2.frame < 3].saturated.any() and not t2[t2.frame >= 6].saturated.any()


def test_images_on_disk_are_the_renderers(study_take):
    scene = study_scene(n_images=3, seed=5)
    cam = scene.rig[0]
    for f in (0, 7):
        img, _ = render_view(cam, scene.frames[f], frame_rng(5, f, 0), scene.optics, scene.sensor)
        assert np.array_equal(study_take.image("study", f), img)


def test_same_seed_same_take(tmp_path, study_take):
    # A pool of two rendering processes makes the same take as one process.
    again = simulate("study", tmp_path / "again", frames=3, seed=5, progress=False, workers=2)
    pd.testing.assert_frame_equal(again.truth2d, study_take.truth2d)
    for f in study_take.frames:
        assert np.array_equal(again.image("study", f), study_take.image("study", f))
    other = simulate("study", tmp_path / "other", frames=3, seed=6, progress=False)
    assert not np.array_equal(other.image("study", 0), study_take.image("study", 0))


def test_calibration_take_and_summary(tmp_path):
    take = simulate("calibration", tmp_path / "cal", frames=4, seed=0, progress=False,
                    n_lframe_frames=2)
    assert len(take) == 6 and len(take.cameras) == 8
    img = take.image("cam0", 0)
    assert img.dtype == np.uint8 and img.shape == (1024, 1280)
    s = summarise_truth(take.truth2d, len(take))
    assert list(s.index) == take.cameras
    assert (s.markers_per_image > 2).all()


def test_simulate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown scene"):
        simulate("nope", tmp_path / "x")
    with pytest.raises(ValueError, match="frames"):
        simulate("study", tmp_path / "x", frames=0)
    with pytest.raises(ValueError, match="workers"):
        simulate("study", tmp_path / "x", frames=1, workers=0)
    assert not (tmp_path / "x").exists()


def test_in_memory_take_matches_the_take_on_disk(study_take):
    mem = simulated_take("study", frames=3, seed=5)
    assert len(mem) == len(study_take) and mem.cameras == study_take.cameras
    for f in (0, 5, 11):
        assert np.array_equal(mem.image("study", f), study_take.image("study", f))
    pd.testing.assert_frame_equal(mem.truth2d, study_take.truth2d)
    pd.testing.assert_frame_equal(mem.truth3d, study_take.truth3d)
    frames = [f for f, _ in mem.iter_camera("study")]
    assert frames == study_take.frames
    with pytest.raises(KeyError, match="no frame"):
        mem.image("study", 12)
    with pytest.raises(KeyError, match="no camera"):
        mem.image("cam9", 0)


def test_truth_in_a_pool_equals_the_serial_truth():
    from datasets.simulate import simulated_take

    a = simulated_take("bar", frames=2, seed=9)
    b = simulated_take("bar", frames=2, seed=9)
    pd.testing.assert_frame_equal(a.compute_truth(workers=2), b.truth2d)
