"""The moving take: real walking data, body occluders clear of the skin markers, clusters."""

import json
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from datasets.geometry import CylinderOccluder, SphereOccluder
from datasets.walking import (
    MarkerDataError,
    load_c3d_markers,
    resample,
    rigid_clusters,
    walking_scene,
)
from mocap.trajectories import Trajectories

HEAD = ["L_HDF", "L_HDB", "R_HDB", "R_HDF"]
FEET = ["L_FCC", "L_FM1", "L_FM5", "R_FCC", "R_FM1", "R_FM5"]
PELVIS = ["L_IAS", "R_IAS", "L_IPS", "R_IPS"]
N_WALKER = 55
CAMERAS = np.array([[4.5 * np.cos(a), 4.5 * np.sin(a), 2.6]
                    for a in np.deg2rad(np.arange(0, 360, 45))])


@pytest.fixture(scope="module")
def raw():
    return load_c3d_markers()


@pytest.fixture(scope="module")
def scene():
    return walking_scene()  # 120 Hz, whole take, seed 0


@pytest.fixture(scope="module")
def scene200():
    return walking_scene(rate_hz=200.0)


def _segment_clearance(points, occluder):
    """Distance (n,) from points to the occluder's surface (capsule distance for cylinders)."""
    if isinstance(occluder, SphereOccluder):
        return np.linalg.norm(points - occluder.center, axis=1) - occluder.radius_m
    axis = occluder.p1 - occluder.p0
    u = np.clip((points - occluder.p0) @ axis / (axis @ axis), 0, 1)
    closest = occluder.p0 + u[:, None] * axis
    return np.linalg.norm(points - closest, axis=1) - occluder.radius_m


def _blocked(frame, cam):
    """(n_markers,) bool: the ray from ``cam`` to each marker centre hits an occluder first."""
    v = frame.positions - cam
    dist = np.linalg.norm(v, axis=1)
    hits = np.min([o.hit_distance(cam, v / dist[:, None]) for o in frame.occluders], axis=0)
    return hits < dist


# --- the C3D file ---------------------------------------------------------------------------

def test_bundled_file_loads_with_its_known_content(raw):
    assert raw.positions.shape == (340, 55, 3)
    assert raw.rate_hz == 200.0
    assert len(raw.labels) == 55 and raw.labels[:4] == ("L_IAS", "L_IPS", "R_IPS", "R_IAS")
    assert not np.isnan(raw.positions).any()  # the file has no gaps
    head_z = np.stack([raw.marker(s)[:, 2] for s in HEAD])
    # A short subject: the headband is at 1.42-1.50 m (metres, so mm were converted).
    assert 1.35 < head_z.min() and head_z.max() < 1.9
    # z is up: in every frame the highest marker is a head marker.
    top = np.argmax(raw.positions[:, :, 2], axis=1)
    assert {raw.labels[i] for i in top} <= set(HEAD)
    feet_z = np.stack([raw.marker(s)[:, 2] for s in FEET])
    assert feet_z.min() > 0 and np.all(feet_z.min(axis=1) < 0.15)
    pelvis = np.mean([raw.marker(s) for s in PELVIS], axis=0)
    walked = pelvis[-1] - pelvis[0]
    assert 2.0 < walked[0] < 3.5 and abs(walked[1]) < 0.1


def test_missing_and_corrupt_files_are_rejected(tmp_path, raw):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_c3d_markers(tmp_path / "nope.c3d")
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"this is not a c3d file" * 10)
    with pytest.raises(MarkerDataError, match="bad.c3d"):
        load_c3d_markers(bad)
    truncated = tmp_path / "truncated.c3d"
    truncated.write_bytes(Path(raw.source).read_bytes()[:3000])
    with pytest.raises(MarkerDataError, match="truncated.c3d"):
        load_c3d_markers(truncated)
    with pytest.raises(MarkerDataError, match="no marker labelled"):
        raw.marker("NOSE")
    with pytest.raises(MarkerDataError, match="positions"):
        Trajectories(("a",), np.zeros((3, 2, 3)), 100.0)


# --- resampling -----------------------------------------------------------------------------

def test_resample_same_rate_reproduces_the_recording(raw):
    same = resample(raw, 200.0)
    np.testing.assert_allclose(same.positions, raw.positions, rtol=0, atol=1e-9)


def test_resample_to_120_hz_matches_at_shared_times(raw):
    r120 = resample(raw, 120.0)
    assert r120.n_frames == 204  # 1.695 s * 120 Hz -> frames 0..203
    assert r120.rate_hz == 120.0 and not np.isnan(r120.positions).any()
    # Shared times every 1/40 s: original frames 0, 5, 10, ... and new frames 0, 3, 6, ...
    err = np.linalg.norm(r120.positions[::3] - raw.positions[::5][:68], axis=-1)
    assert err.max() < 0.5e-3


def test_resample_interpolates_smooth_motion_and_keeps_gaps():
    t = np.arange(101) / 100.0
    pos = np.zeros((101, 2, 3))
    pos[:, :, 0] = np.sin(2 * np.pi * 1.3 * t)[:, None]
    pos[40:50, 1] = np.nan  # marker 1 is unseen for 0.40-0.49 s
    out = resample(Trajectories(("a", "b"), pos, 100.0), 330.0)
    tn = np.arange(out.n_frames) / 330.0
    assert out.n_frames == 331
    np.testing.assert_allclose(out.positions[:, 0, 0], np.sin(2 * np.pi * 1.3 * tn), atol=1e-5)
    gap = (tn > 0.39 + 1e-9) & (tn < 0.50 - 1e-9)
    assert np.isnan(out.positions[gap, 1]).all()
    assert np.isfinite(out.positions[~gap, 1]).all()
    np.testing.assert_allclose(out.positions[~gap, 1, 0], np.sin(2 * np.pi * 1.3 * tn[~gap]),
                               atol=2e-4)
    with pytest.raises(MarkerDataError, match="rate_hz"):
        resample(out, 0.0)


# --- the scene ------------------------------------------------------------------------------

def test_scene_layout_and_params(scene, scene200):
    assert len(scene.frames) == 204 and len(scene200.frames) == 340
    assert scene.rate_hz == 120.0
    assert len(scene.labels) == 67 and scene.labels[55:59] == ("C0_M0", "C0_M1", "C0_M2", "C0_M3")
    f = scene.frames[0]
    np.testing.assert_array_equal(f.marker_ids, np.arange(67))
    assert f.labels == scene.labels and np.all(f.radius_m == 0.007)
    assert all(isinstance(o, CylinderOccluder | SphereOccluder) for o in f.occluders)
    json.dumps(scene.params)
    names = {s["name"] for s in scene.params["segment_list"]}
    for s in "LR":
        assert {f"{s}_thigh", f"{s}_shank", f"{s}_upper_arm", f"{s}_forearm"} <= names
    assert {"head", "torso_C", "torso_L", "torso_R"} <= names
    radii = {s["name"]: s["radius_m"] for s in scene.params["segment_list"]}
    assert 0.05 <= radii["L_thigh"] <= 0.075 and 0.06 <= radii["head"] <= 0.09
    assert 0.06 <= radii["torso_L"] <= 0.10 and 0.02 <= radii["R_shank"] <= 0.05


def test_walk_is_centred_in_the_studio(scene):
    pos = scene.positions
    idx = [scene.labels.index(s) for s in PELVIS]
    pelvis = pos[:, idx].mean(axis=1)
    np.testing.assert_allclose(pelvis[:, :2].mean(axis=0), 0.0, atol=1e-9)
    assert 0.8 < pelvis[:, 2].mean() < 1.0  # heights kept
    assert np.abs(pos[:, :N_WALKER, :2]).max() < 1.6


def test_long_takes_play_back_and_forth():
    s = walking_scene(n_frames=400, rate_hz=200.0, with_clusters=False)
    pos = s.positions
    assert pos.shape == (400, 55, 3) and s.params["loop"] == "ping-pong"
    np.testing.assert_array_equal(pos[340:], pos[338:278:-1])
    bare = walking_scene(n_frames=3, segments=False)
    assert all(f.occluders == () for f in bare.frames) and bare.frames[0].n_markers == 67
    for bad in ({"n_frames": 0}, {"rate_hz": -1.0}, {"marker_radius_m": 0.0}):
        with pytest.raises(MarkerDataError):
            walking_scene(**bad)


@pytest.mark.parametrize("which", ["scene", "scene200"])
def test_no_marker_touches_an_occluder_in_any_frame(which, request):
    s = request.getfixturevalue(which)
    clearance = 0.007 + 0.002
    worst = np.inf
    for f in s.frames:
        assert len(f.occluders) == len(s.params["segment_list"])
        for o in f.occluders:
            worst = min(worst, _segment_clearance(f.positions, o).min())
    assert worst >= clearance - 1e-12
    assert worst < clearance + 0.002  # the radii are as large as the markers allow


def test_rays_agree_with_the_clearance(scene200):
    """hit_distance, independently: rays out of the skin escape, rays into a segment hit it."""
    clearance = 0.009
    for f in scene200.frames[::17]:
        for o in f.occluders:
            # From every studio camera, a ray at the occluder's centre hits it in front.
            centre, _ = o.bounding_sphere()
            v = centre - CAMERAS
            dist = np.linalg.norm(v, axis=1)
            for cam, d, dv in zip(CAMERAS, dist, v / dist[:, None], strict=True):
                assert o.hit_distance(cam, dv[None])[0] < d
            # The markers nearest this occluder, shooting rays away from / toward its axis.
            gap = _segment_clearance(f.positions, o)
            for m in np.argsort(gap)[:6]:
                x = f.positions[m]
                if isinstance(o, SphereOccluder):
                    foot, interior = o.center, True
                else:
                    axis = o.p1 - o.p0
                    u = (x - o.p0) @ axis / (axis @ axis)
                    foot, interior = o.p0 + np.clip(u, 0, 1) * axis, 0 < u < 1
                n = (x - foot) / np.linalg.norm(x - foot)
                assert np.isinf(o.hit_distance(x, n[None])[0])
                inward = o.hit_distance(x, -n[None])[0]
                assert clearance - 1e-9 <= inward < np.inf
                if interior:
                    assert inward == pytest.approx(gap[m], abs=1e-9)


def test_the_body_occludes_markers_from_a_studio_camera(scene):
    cam = np.array([4.5, 0.0, 2.6])  # the walker comes towards this camera
    blocked = np.array([_blocked(f, cam) for f in scene.frames])[:, :N_WALKER]
    fraction = blocked.mean()
    assert 0.05 < fraction < 0.5
    sometimes = blocked.any(axis=0) & ~blocked.all(axis=0)
    assert sometimes.sum() >= 5  # markers that disappear and reappear
    by_label = dict(zip(scene.labels, blocked.mean(axis=0), strict=False))
    # The back faces away from the camera, the chest towards it.
    assert min(by_label["L_IPS"], by_label["R_IPS"], by_label["CV7"]) > 0.9
    assert max(by_label["SXS"], by_label["L_IAS"], by_label["R_IAS"], by_label["SNJ"]) < 0.1
    behind = np.array([_blocked(f, np.array([-4.5, 0.0, 2.6])) for f in scene.frames[::4]])
    assert behind[:, scene.labels.index("SXS")].mean() > 0.9  # from behind, the chest is hidden


# --- clusters -------------------------------------------------------------------------------

def test_clusters_are_rigid_separate_and_inside_the_volume():
    c = rigid_clusters(300, 120.0, seed=5, n_clusters=3)
    pos = c.positions
    assert pos.shape == (300, 12, 3) and c.labels[4] == "C1_M0"
    for k in range(3):
        m = pos[:, 4 * k:4 * k + 4]
        d = np.stack([np.linalg.norm(m[:, a] - m[:, b], axis=1)
                      for a, b in combinations(range(4), 2)])
        assert np.ptp(d, axis=1).max() < 1e-9
        d0 = np.sort(d[:, 0])
        assert 0.05 <= d0[0] and d0[-1] <= 0.15 and np.diff(d0).min() >= 0.005
        e = m[0, 1:] - m[0, 0]
        assert abs(np.linalg.det(e)) / 6 > 1e-5  # not coplanar
        assert np.ptp(m[:, 0], axis=0).max() > 0.2  # the cluster does move
    assert np.abs(pos[..., :2]).max() < 1.5 - 0.007
    assert pos[..., 2].min() > 0.3 + 0.007 and pos[..., 2].max() < 2.0 - 0.007
    assert np.abs(pos[..., 1]).min() >= 0.6  # the walkway stays free
    for a, b in combinations(range(3), 2):
        gap = np.linalg.norm(pos[:, 4 * a:4 * a + 4, None] - pos[:, None, 4 * b:4 * b + 4], axis=-1)
        assert gap.min() > 0.03
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1) * 120.0
    accel = np.linalg.norm(np.diff(pos, 2, axis=0), axis=-1) * 120.0**2
    assert speed.max() < 4.0 and accel.max() < 30.0  # smooth, hand-held speeds


def test_scene_is_deterministic_in_the_seed(scene):
    again = walking_scene(n_frames=20, seed=0)
    np.testing.assert_array_equal(again.positions, scene.positions[:20])
    for fa, fb in zip(again.frames, scene.frames[:20], strict=False):
        for oa, ob in zip(fa.occluders, fb.occluders, strict=True):
            assert oa.radius_m == ob.radius_m
            np.testing.assert_array_equal(oa.bounding_sphere()[0], ob.bounding_sphere()[0])
    other = walking_scene(n_frames=20, seed=1)
    np.testing.assert_array_equal(other.positions[:, :N_WALKER], again.positions[:, :N_WALKER])
    assert np.abs(other.positions[:, N_WALKER:] - again.positions[:, N_WALKER:]).max() > 0.05


def test_cylinder_miss_by_a_ray_perpendicular_to_its_axis_does_not_warn():
    # Regression (geometry.py): inf * 0 in the axial coordinate raised a RuntimeWarning,
    # an error under this suite's pytest settings; horizontal rays past upright limbs do this.
    leg = CylinderOccluder([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.1)
    hits = leg.hit_distance(np.array([-5.0, 3.0, 0.5]), np.array([[1.0, 0.0, 0.0]]))
    assert np.isinf(hits[0])
    hits = leg.hit_distance(np.array([-5.0, 0.0, 0.5]), np.array([[1.0, 0.0, 0.0]]))
    assert hits[0] == pytest.approx(4.9)
