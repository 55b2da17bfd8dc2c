"""Floor alignment from the L-frame: origin, z up, and the worlds that must be refused."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import Rig
from calib.floor import FloorError, LFrame, align_to_floor, find_points, transform_rig
from datasets.scenes import L_FRAME_BASE_M, L_FRAME_M

R_MARKER = 0.0125
LF = LFrame.from_xy(L_FRAME_M, L_FRAME_BASE_M + R_MARKER)


def moved(rig, seed=0, scale=1.0):
    """The rig in an arbitrary world frame (as a wand calibration leaves it), optionally scaled."""
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.normal(0, 2, 3)
    r = transform_rig(rig, T)
    if scale != 1.0:
        r = Rig(tuple(c.replace(t=c.t * scale) for c in r))
    return r


def blobs(rig, points, n_frames=3, noise_px=0.05, spurious=3, seed=0):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n_frames):
        per = []
        for c in rig:
            p = c.project(points)
            p = p[c.in_image(p)] + rng.normal(0, noise_px, (len(p[c.in_image(p)]), 2))
            junk = rng.uniform([0, 0], c.size, (spurious, 2))
            per.append(rng.permutation(np.vstack([p, junk])))
        frames.append(per)
    return frames


def test_l_frame_puts_the_world_back(studio_rig):
    truth = studio_rig
    world = moved(truth)
    frames = blobs(truth, LF.markers)  # the images do not depend on the world frame
    rig, res = align_to_floor(world, frames, LF)
    np.testing.assert_allclose(rig.centers(), truth.centers(), atol=2e-3)
    for a, b in zip(rig, truth):
        assert np.degrees(Rotation.from_matrix(a.R @ b.R.T).magnitude()) < 0.05
    assert res.fit_rms_mm < 1 and abs(res.scale - 1) < 1e-3
    assert np.all(res.camera_heights_m > 2) and np.all(res.axis_z < 0)


def test_find_points_ignores_spurious_blobs(studio_rig):
    truth = studio_rig
    P = find_points(blobs(truth, LF.markers, n_frames=1, spurious=6)[0], truth)
    assert len(P) == 4
    d = np.linalg.norm(P[:, None] - LF.markers[None], axis=-1).min(axis=0)
    assert d.max() < 2e-3


def test_missing_l_frame_is_an_error(studio_rig):
    truth = studio_rig
    with pytest.raises(FloorError, match="no L-frame frames"):
        align_to_floor(truth, [], LF)
    empty = [[np.zeros((0, 2)) for _ in truth]]
    with pytest.raises(FloorError, match="not found"):
        align_to_floor(truth, empty, LF)


def test_mirrored_world_is_refused(studio_rig):
    truth = studio_rig
    # the short arm on -y: a flat L-frame's mirror image fits only turned over
    mirrored = LFrame(tuple(map(tuple, LF.markers * [1, -1, 1])))
    with pytest.raises(FloorError, match="under the floor.*mirrored"):
        align_to_floor(truth, blobs(truth, LF.markers), mirrored)


def test_upside_down_world_is_refused(studio_rig):
    truth = studio_rig
    face_down = LFrame(tuple(map(tuple, LF.markers * [1, -1, -1])))  # turned over about x
    with pytest.raises(FloorError, match="under the floor"):
        align_to_floor(truth, blobs(truth, LF.markers), face_down)


def test_wrong_wand_length_shows_in_the_l_frame(studio_rig):
    truth = studio_rig
    world = moved(truth, scale=1.05)  # as if the wand had been declared 5% too long
    with pytest.raises(FloorError, match="wand length"):
        align_to_floor(world, blobs(truth, LF.markers), LF)
