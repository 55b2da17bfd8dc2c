"""Scenes: the study's protocol, the studio bar, the calibration take; rigs."""

import numpy as np
import pytest

from datasets.rigs import STUDY_CAMERA_HEIGHT_M, default_studio, study_rig
from datasets.scenes import (
    BAR_OFFSETS_M,
    L_FRAME_M,
    THREE_WAND_OFFSETS_M,
    bar_scene,
    calibration_scene,
    make_scene,
    study_scene,
)


def test_default_studio_geometry():
    rig = default_studio()
    assert len(rig) == 8 and rig.names == [f"cam{i}" for i in range(8)]
    c = rig.centers()
    np.testing.assert_allclose(np.hypot(c[:, 0], c[:, 1]), 4.5, atol=1e-12)
    np.testing.assert_allclose(c[:, 2], 2.6, atol=1e-12)
    for cam in rig:
        assert cam.size == (1280, 1024)
        assert cam.fov_deg[0] == pytest.approx(56.0, abs=0.3)
        assert -0.08 < cam.dist[0] < -0.04  # mild barrel distortion
        # Aimed at 1 m above the floor centre: it projects near the principal point.
        p = cam.project(np.array([[0.0, 0.0, 1.0]]))[0]
        assert np.hypot(*(p - cam.K[:2, 2])) < 1e-6


def test_study_camera():
    cam = study_rig()[0]
    assert cam.size == (768, 576) and cam.K[0, 0] == 640.0 and not np.any(cam.dist)
    np.testing.assert_allclose(cam.center, [0, 0, STUDY_CAMERA_HEIGHT_M])


def test_study_protocol_sets_and_bar_geometry():
    s = study_scene(n_images=12, seed=3)
    assert s.segments == {"3m": (0, 12), "3m_taped": (12, 24), "6m": (24, 36), "6m_taped": (36, 48)}
    cam = s.rig[0]
    for name, (a, b) in s.segments.items():
        dist = 3.0 if name.startswith("3m") else 6.0
        for fr in s.frames[a:b]:
            p = fr.positions
            # Bar centre on the optical axis at the camera's height, markers equally spaced, 1 m.
            np.testing.assert_allclose(p.mean(axis=0), [dist, 0, STUDY_CAMERA_HEIGHT_M], atol=1e-12)
            np.testing.assert_allclose(np.linalg.norm(p[3] - p[0]), 1.0, atol=1e-12)
            np.testing.assert_allclose(np.diff(np.linalg.norm(p - p[0], axis=1)), 1 / 3, atol=1e-12)
            px = cam.project(p)
            assert np.all(cam.in_image(px, margin_px=5))
            gaps = np.linalg.norm(np.diff(px, axis=0), axis=1)
            assert gaps.min() > 4 * 640 * 0.025 / dist  # four diameters apart at least
            taped = fr.taped
            assert taped.tolist() == ([False, True, True, False] if "taped" in name else [False] * 4)
            if "taped" in name:
                # Tape faces the bar's centre on both centre markers.
                centre = p.mean(axis=0)
                for k in (1, 2):
                    assert fr.tape_axis[k] @ (centre - p[k]) > 0


def test_scenes_are_deterministic_from_the_seed():
    a, b, c = study_scene(5, seed=1), study_scene(5, seed=1), study_scene(5, seed=2)
    assert all(np.array_equal(x.positions, y.positions) for x, y in zip(a.frames, b.frames))
    assert not np.array_equal(a.frames[0].positions, c.frames[0].positions)


def test_bar_scene_in_the_studio():
    s = bar_scene(n_frames=20, seed=0)
    assert s.segments == {"bare": (0, 20), "taped": (20, 40)}
    t = s.truth3d()
    assert len(t) == 40 * 4
    assert not t[t.frame < 20].taped.any() and t[t.frame >= 20].taped.sum() == 40
    assert np.hypot(t.x, t.y).max() < 1.6 and t.z.min() > 0


@pytest.mark.parametrize("wand,offsets", [("bar", BAR_OFFSETS_M), ("three", THREE_WAND_OFFSETS_M)])
def test_calibration_take_wand_and_lframe(wand, offsets):
    n = 1200  # 10 s at 120 Hz
    s = calibration_scene(n_frames=n, seed=0, wand=wand, n_lframe_frames=5)
    n_w = len(offsets)
    assert s.segments == {"wand": (0, n), "lframe": (n, n + 5)}
    t = s.truth3d()
    w = t[t.segment == "wand"]
    pos = w.sort_values(["frame", "marker"])[["x", "y", "z"]].to_numpy().reshape(n, n_w, 3)
    # Rigid wand with the given offsets.
    d = np.linalg.norm(pos - pos[:, :1], axis=2)
    np.testing.assert_allclose(d, np.broadcast_to(offsets, d.shape), atol=1e-12)
    # Smooth motion at 120 Hz: under 4 m/s, and the take covers the volume.
    speed = np.linalg.norm(np.diff(pos.mean(axis=1), axis=0), axis=1) * 120
    assert speed.max() < 4.0
    centre = pos.mean(axis=1)
    assert np.ptp(centre[:, 0]) > 1.5 and np.ptp(centre[:, 1]) > 1.5 and np.ptp(centre[:, 2]) > 0.8
    assert 0.8 < speed.mean() < 1.6
    assert centre[:, 2].min() > 0.2
    # The L-frame lies on the floor at its known layout.
    lf = t[t.segment == "lframe"]
    first = lf[lf.frame == n].sort_values("marker")
    np.testing.assert_allclose(first[["x", "y"]].to_numpy(), np.array(L_FRAME_M), atol=1e-12)
    assert np.all(first.z < 0.03)
    # Most wand frames are seen whole by at least two cameras.
    rig = s.rig
    proj = rig.project(pos.reshape(-1, 3)).reshape(len(rig), n, n_w, 2)
    seen = np.stack([rig[i].in_image(proj[i].reshape(-1, 2)).reshape(n, n_w).all(axis=1)
                     for i in range(len(rig))])
    assert np.mean(seen.sum(axis=0) >= 2) > 0.9


def test_make_scene_rejects_unknown():
    with pytest.raises(ValueError, match="unknown scene"):
        make_scene("nope")
    with pytest.raises(ValueError, match="wand"):
        calibration_scene(n_frames=5, wand="stick")
