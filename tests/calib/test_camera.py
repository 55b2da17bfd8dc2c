"""Camera model against OpenCV and against geometric truth."""

from __future__ import annotations

import dataclasses
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import calib
from calib import Camera, CameraModelError

SIZE = (1280, 1024)

# Realistic lens sets (k1, k2, p1, p2, k3).
DISTORTIONS = {
    "none": (0.0, 0.0, 0.0, 0.0, 0.0),
    "mild_barrel": (-0.08, 0.015, 0.0, 0.0, 0.0),
    "all_five": (-0.28, 0.09, 0.0012, -0.0008, -0.015),
    "pincushion_all_five": (0.12, -0.05, -0.002, 0.0015, 0.01),
    "tangential_only": (0.0, 0.0, 0.003, -0.002, 0.0),
    "k3_only": (0.0, 0.0, 0.0, 0.0, 0.05),
}

# (position, target): a ring of studio cameras, a steep top view, and two poses
# whose rotation is a half turn (exactly, and a hair off it).
POSES = {
    "ring_0": ((4.5, 0.0, 2.6), (0.0, 0.0, 1.0)),
    "ring_135": ((-3.18, 3.18, 2.4), (0.2, -0.1, 0.8)),
    "ring_250": ((-1.5, -4.2, 1.2), (0.0, 0.0, 1.2)),
    "low_up": ((2.0, 1.0, 0.3), (0.0, 0.0, 1.5)),
    "top": ((0.4, 0.3, 5.0), (0.0, 0.0, 0.0)),
    "half_turn": ((0.0, 4.5, 2.6), (0.0, 0.0, 1.0)),
    "near_half_turn": ((1e-5, 4.5, 2.6), (0.0, 0.0, 1.0)),
}


def _camera(pose: str, dist=(0.0,) * 5, focal_px: float = 1100.0, **kw) -> Camera:
    position, target = POSES[pose]
    return Camera.look_at(f"cam_{pose}", SIZE, focal_px, position, target, dist=dist, **kw)


def _points_in_front(cam: Camera, n: int, rng: np.random.Generator, spread: float = 1.2):
    """World points in front of ``cam`` spread over ``spread`` times its pinhole field."""
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    w, h = cam.size
    u = rng.uniform(-0.5, w - 0.5, n)
    v = rng.uniform(-0.5, h - 0.5, n)
    xn = spread * (u - cx) / fx
    yn = spread * (v - cy) / fy
    z = rng.uniform(0.3, 12.0, n)
    pc = np.stack([xn * z, yn * z, z], axis=1)
    return (pc - cam.t) @ cam.R  # R^T (pc - t), as rows


# --------------------------------------------------------------------------- projection


@pytest.mark.parametrize("dist_name", sorted(DISTORTIONS))
@pytest.mark.parametrize("pose", sorted(POSES))
def test_project_matches_opencv(pose, dist_name):
    cam = _camera(pose, DISTORTIONS[dist_name])
    rng = np.random.default_rng(zlib.crc32(f"{pose}/{dist_name}".encode()))
    X = _points_in_front(cam, 200, rng)
    ours = cam.project(X)
    ref, _ = cv2.projectPoints(X, cam.rvec, cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), rtol=0, atol=1e-9)
    # The rotation matrix itself (no Rodrigues round trip) gives the same pixels.
    ref_R, _ = cv2.projectPoints(X, cam.R, cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(ours, ref_R.reshape(-1, 2), rtol=0, atol=1e-9)


@pytest.mark.parametrize("pose", sorted(POSES))
def test_rvec_is_the_rotation(pose):
    cam = _camera(pose)
    np.testing.assert_allclose(cv2.Rodrigues(cam.rvec)[0], cam.R, rtol=0, atol=1e-14)
    np.testing.assert_allclose(
        Rotation.from_rotvec(cam.rvec).as_matrix(), cam.R, rtol=0, atol=1e-14
    )
    assert np.linalg.norm(cam.rvec) <= np.pi + 1e-12


def test_project_single_point_and_doc_example():
    cam = Camera.look_at("cam0", SIZE, 1200.0, (4.5, 0.0, 2.6), (0.0, 0.0, 1.0))
    np.testing.assert_allclose(cam.project([0.0, 0.0, 1.0]), [[639.5, 511.5]], atol=1e-9)
    assert cam.project(np.zeros((0, 3))).shape == (0, 2)


def test_project_pinhole_by_hand():
    # Identity pose: X_cam = X_world, so u = fx X/Z + cx exactly.
    K = np.array([[800.0, 0.0, 320.0], [0.0, 810.0, 240.0], [0.0, 0.0, 1.0]])
    cam = Camera("id", (640, 480), K)
    X = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 5.0], [-1.0, 0.5, 4.0]])
    expected = np.stack([800 * X[:, 0] / X[:, 2] + 320, 810 * X[:, 1] / X[:, 2] + 240], axis=1)
    np.testing.assert_allclose(cam.project(X), expected, rtol=0, atol=1e-12)


def test_project_rejects_bad_shapes():
    cam = _camera("ring_0")
    for bad in (np.zeros((4, 2)), np.zeros((2, 3, 3)), np.zeros(4)):
        with pytest.raises(CameraModelError, match="points3d"):
            cam.project(bad)


def test_points_behind_or_on_camera_plane_are_nan():
    cam = _camera("ring_0", DISTORTIONS["all_five"])
    c = cam.center
    forward = cam.R[2]
    right = cam.R[0]
    X = np.stack([
        c - 2.0 * forward,                 # straight behind
        c - 1.0 * forward + 0.3 * right,   # behind, off axis (OpenCV would mirror it)
        c + 2.0 * forward,                 # in front: finite
    ])
    p = cam.project(X)
    assert np.isnan(p[:2]).all()
    assert np.isfinite(p[2]).all()
    # Exactly on the camera plane (Z = 0): identity pose makes Z exactly zero.
    ident = Camera("ident", SIZE, cam.K, dist=cam.dist)
    p0 = ident.project([[0.5, -0.2, 0.0], [0.0, 0.0, 0.0], [0.1, 0.1, -1e-9], [0.1, 0.1, 1.0]])
    assert np.isnan(p0[:3]).all() and np.isfinite(p0[3]).all()
    # OpenCV does return a finite (mirrored) pixel for the second point.
    ref, _ = cv2.projectPoints(X[1:2], cam.rvec, cam.t, cam.K, cam.dist)
    assert np.isfinite(ref).all()


# --------------------------------------------------------------------------- undistortion


def _lens_strategy():
    coef = st.floats(-0.1, 0.1, allow_nan=False)
    tangential = st.floats(-0.005, 0.005, allow_nan=False)
    return st.tuples(coef, coef, tangential, tangential, coef)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dist=_lens_strategy(),
    focal_px=st.floats(1000.0, 1600.0),
    principal_offset=st.tuples(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0)),
    pose=st.sampled_from(sorted(POSES)),
    fractions=st.lists(
        st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.2, 20.0)),
        min_size=1,
        max_size=30,
    ),
)
def test_undistort_inverts_project(dist, focal_px, principal_offset, pose, fractions):
    pp = (639.5 + principal_offset[0], 511.5 + principal_offset[1])
    cam = _camera(pose, dist, focal_px=focal_px, principal_point=pp)
    f = np.asarray(fractions)
    # Ideal normalised coordinates over the pinhole image, then a depth.
    xn = (-0.5 + f[:, 0] * cam.width - pp[0]) / focal_px
    yn = (-0.5 + f[:, 1] * cam.height - pp[1]) / focal_px
    z = f[:, 2]
    pc = np.stack([xn * z, yn * z, z], axis=1)
    X = (pc - cam.t) @ cam.R
    pix = cam.project(X)
    inside = cam.in_image(pix)
    assume(inside.any())
    got = cam.undistort_points(pix[inside], normalized=True)
    truth = np.stack([pc[inside, 0] / pc[inside, 2], pc[inside, 1] / pc[inside, 2]], axis=1)
    np.testing.assert_allclose(got, truth, rtol=0, atol=1e-10)


def _opencv_undistort(cam: Camera, pix: np.ndarray) -> np.ndarray:
    # OpenCV 5's undistortPoints takes termination criteria (EPS 0: run all COUNT steps).
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 300, 0.0)
    out = cv2.undistortPoints(pix.reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K, criteria=criteria)
    return out.reshape(-1, 2)


@pytest.mark.parametrize("dist_name", sorted(DISTORTIONS))
def test_undistort_pixels_matches_opencv_and_truth(dist_name):
    cam = _camera("ring_135", DISTORTIONS[dist_name])
    rng = np.random.default_rng(7)
    X = _points_in_front(cam, 300, rng, spread=1.0)
    pix = cam.project(X)
    inside = cam.in_image(pix)
    X, pix = X[inside], pix[inside]
    assert len(pix) > 100
    ours = cam.undistort_points(pix)
    np.testing.assert_allclose(ours, _opencv_undistort(cam, pix), rtol=0, atol=1e-8)
    # And against truth: the ideal pinhole pixel K (X/Z, Y/Z, 1).
    truth = cam.replace(dist=np.zeros(5)).project(X)
    np.testing.assert_allclose(ours, truth, rtol=0, atol=1e-9)


def test_undistort_zero_distortion_is_identity_and_nan_passes_through():
    cam = _camera("ring_0")
    pix = np.array([[0.0, 0.0], [639.5, 511.5], [1279.0, 1023.0], [np.nan, np.nan]])
    np.testing.assert_allclose(cam.undistort_points(pix), pix, rtol=0, atol=1e-12)
    n = cam.undistort_points(pix, normalized=True)
    np.testing.assert_allclose(n[1], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(n[2], [(1279 - 639.5) / 1100, (1023 - 511.5) / 1100], atol=1e-15)
    assert np.isnan(n[3]).all()
    cam_d = _camera("ring_0", DISTORTIONS["all_five"])
    assert np.isnan(cam_d.undistort_points(pix[3:])).all()


def test_distort_undistort_normalized_functions():
    dist = np.array(DISTORTIONS["all_five"])
    xy = np.array([[0.0, 0.0], [0.3, -0.2], [-0.45, 0.35]])
    d = calib.distort_normalized(xy, dist)
    # Distortion formula written out for the second point.
    x, y = 0.3, -0.2
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    expected = [x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y]
    np.testing.assert_allclose(d[1], expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(d[0], [0.0, 0.0], atol=0)
    np.testing.assert_allclose(calib.undistort_normalized(d, dist), xy, rtol=0, atol=1e-14)


# --------------------------------------------------------------------------- rays and pose


@pytest.mark.parametrize("pose", sorted(POSES))
def test_pixel_rays_point_at_the_world_points(pose):
    cam = _camera(pose, DISTORTIONS["all_five"])
    X = _points_in_front(cam, 100, np.random.default_rng(3), spread=1.0)
    pix = cam.project(X)
    keep = cam.in_image(pix)
    X, pix = X[keep], pix[keep]
    rays = cam.pixel_rays(pix)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, rtol=0, atol=1e-14)
    d = X - cam.center
    np.testing.assert_allclose(rays, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-10)
    rays_cam = cam.pixel_rays(pix, frame="camera")
    pc = cam.to_camera(X)
    np.testing.assert_allclose(rays_cam, pc / np.linalg.norm(pc, axis=1, keepdims=True),
                               atol=1e-10)
    np.testing.assert_allclose(rays_cam, rays @ cam.R.T, atol=1e-14)
    assert (rays_cam[:, 2] > 0).all()


def test_pixel_rays_rejects_unknown_frame():
    with pytest.raises(CameraModelError, match="frame"):
        _camera("ring_0").pixel_rays([[1.0, 2.0]], frame="image")


@pytest.mark.parametrize("pose", sorted(POSES))
def test_look_at_geometry(pose):
    position, target = POSES[pose]
    cam = _camera(pose, DISTORTIONS["all_five"])
    np.testing.assert_allclose(cam.center, position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cam.world_from_cam[:3, 3], position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cam.cam_from_world @ cam.world_from_cam, np.eye(4), atol=1e-14)
    np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(cam.R) == pytest.approx(1.0, abs=1e-14)
    # The target is on the optical axis, so on the principal point.
    dist_m = np.linalg.norm(np.subtract(target, position))
    np.testing.assert_allclose(cam.to_camera(target), [[0.0, 0.0, dist_m]], atol=1e-12)
    np.testing.assert_allclose(cam.project(target), [cam.K[:2, 2]], rtol=0, atol=1e-9)
    np.testing.assert_allclose(cam.to_camera(position), [[0.0, 0.0, 0.0]], atol=1e-12)
    # World up appears up (smaller row); the camera's right appears right.
    up_pix = cam.project(np.add(target, (0.0, 0.0, 0.1)))[0]
    forward = np.subtract(target, position)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right_pix = cam.project(np.add(target, 0.1 * right / np.linalg.norm(right)))[0]
    c = cam.project(target)[0]
    assert up_pix[1] < c[1] - 1.0
    assert abs(up_pix[0] - c[0]) < abs(up_pix[1] - c[1])
    assert right_pix[0] > c[0] + 1.0


def test_look_at_known_pose_and_principal_point():
    # Looking along +x from the origin with z up: camera x = -world y, y = -world z.
    cam = Camera.look_at("c", (640, 480), 500.0, (0.0, 0.0, 0.0), (5.0, 0.0, 0.0),
                         principal_point=(300.0, 250.0))
    np.testing.assert_allclose(cam.R, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(cam.K, [[500, 0, 300], [0, 500, 250], [0, 0, 1]])
    np.testing.assert_allclose(cam.project([5.0, 0.0, 0.0]), [[300.0, 250.0]], atol=1e-12)
    # 1 m to the left (+y) at 5 m depth: 100 px left of the principal point.
    np.testing.assert_allclose(cam.project([5.0, 1.0, 0.0]), [[200.0, 250.0]], atol=1e-12)


def test_look_at_degenerate():
    with pytest.raises(CameraModelError, match="'c'.*target equals position"):
        Camera.look_at("c", SIZE, 1000.0, (1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    with pytest.raises(CameraModelError, match="'c'.*parallel to up"):
        Camera.look_at("c", SIZE, 1000.0, (0.0, 0.0, 3.0), (0.0, 0.0, 0.0))


def test_in_image_bounds_and_margin():
    cam = Camera.look_at("c", (640, 480), 500.0, (3.0, 0.0, 1.0), (0.0, 0.0, 1.0))
    pts = np.array([
        [-0.5, -0.5], [639.5, 479.5], [320.0, 240.0],       # inside (edges included)
        [-0.51, 10.0], [10.0, -0.51], [639.51, 10.0], [10.0, 479.51], [np.nan, 10.0],
    ])
    np.testing.assert_array_equal(cam.in_image(pts), [True] * 3 + [False] * 5)
    np.testing.assert_array_equal(
        cam.in_image(np.array([[1.5, 1.5], [1.49, 300.0], [637.5, 477.5], [637.6, 10.0]]),
                     margin_px=2.0),
        [True, False, True, False],
    )


def test_fov_deg():
    f = 640.0 / np.tan(np.radians(28.0))
    cam = Camera("c", (1280, 1024), np.array([[f, 0, 639.5], [0, f, 511.5], [0, 0, 1]]))
    h, v = cam.fov_deg
    assert h == pytest.approx(56.0, abs=1e-12)
    assert v == pytest.approx(np.degrees(2 * np.arctan(512.0 / f)), abs=1e-12)
    assert (cam.width, cam.height) == (1280, 1024)


# --------------------------------------------------------------------------- validation


def _good_fields() -> dict:
    return dict(
        name="cam_x",
        size=(1280, 1024),
        K=np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 512.0], [0.0, 0.0, 1.0]]),
        dist=np.array(DISTORTIONS["all_five"]),
        R=Rotation.from_rotvec([0.1, -0.4, 0.3]).as_matrix(),
        t=np.array([0.1, -0.2, 3.0]),
    )


def _with(field: str, value, **more) -> dict:
    d = _good_fields()
    d[field] = value
    d.update(more)
    return d


def _K(**entries) -> np.ndarray:
    K = _good_fields()["K"].copy()
    for key, v in entries.items():
        K[int(key[1]), int(key[2])] = v
    return K


_R_GOOD = _good_fields()["R"]

INVALID = {
    "zero_fx": (_with("K", _K(k00=0.0)), "focal"),
    "negative_fy": (_with("K", _K(k11=-1000.0)), "focal"),
    "skew": (_with("K", _K(k01=0.5)), "K must be"),
    "K_bottom_row": (_with("K", _K(k21=0.1)), "K must be"),
    "K_scaled": (_with("K", _K(k22=2.0)), "K must be"),
    "K_lower_left": (_with("K", _K(k10=0.3)), "K must be"),
    "K_inf": (_with("K", _K(k02=np.inf)), "K has non-finite"),
    "K_shape": (_with("K", np.eye(4)), "K must have shape"),
    "R_scaled": (_with("R", 1.01 * _R_GOOD), "not a rotation"),
    "R_reflected": (_with("R", _R_GOOD @ np.diag([1.0, 1.0, -1.0])), "not a rotation"),
    "R_shear": (_with("R", _R_GOOD + np.triu(np.full((3, 3), 1e-3), 1)), "not a rotation"),
    "R_shape": (_with("R", np.zeros(3)), "R must have shape"),
    "R_nan": (_with("R", np.full((3, 3), np.nan)), "R has non-finite"),
    "t_nan": (_with("t", np.array([0.0, np.nan, 1.0])), "t has non-finite"),
    "t_shape": (_with("t", np.zeros((3, 1))), "t must have shape"),
    "t_text": (_with("t", ["a", "b", "c"]), "t is not numeric"),
    "dist_shape": (_with("dist", np.zeros(4)), "dist must have shape"),
    "dist_inf": (_with("dist", np.array([0, 0, 0, 0, -np.inf])), "dist has non-finite"),
    "size_zero": (_with("size", (0, 1024)), "size"),
    "size_negative": (_with("size", (1280, -2)), "size"),
    "size_fraction": (_with("size", (1280.5, 1024)), "size"),
    "size_three": (_with("size", (1280, 1024, 3)), "size"),
    "size_none": (_with("size", None), "size"),
    "size_inf": (_with("size", (np.inf, 1024)), "size"),
    "size_text": (_with("size", ("wide", "tall")), "size"),
    # Finite but absurd values (the camera is 1280 x 1024 px).
    "fx_tiny": (_with("K", _K(k00=1e-300)), "K: focal length fx = 1e-300 px is outside the "
                "plausible range [0.001, 1e+06] px"),
    "fy_huge": (_with("K", _K(k11=1.5e6)), "K: focal length fy = 1500000.0 px is outside"),
    "cx_far": (_with("K", _K(k02=1e12)), "K: principal point cx = 1000000000000.0 px is "
               "outside the plausible range [-2560, 3840] px"),
    "cy_far": (_with("K", _K(k12=-2048.5)), "cy = -2048.5 px is outside the plausible range "
               "[-2048, 3072] px"),
    "k1_huge": (_with("dist", [1e6, 0, 0, 0, 0]), "dist: k1 = 1000000.0 is outside the "
                "plausible range [-1000, 1000]"),
    "k2_huge": (_with("dist", [0, 2e3, 0, 0, 0]), "dist: k2 = 2000.0 is outside"),
    "k3_huge": (_with("dist", [0, 0, 0, 0, -1e9]), "dist: k3 = -1000000000.0 is outside"),
    "p1_huge": (_with("dist", [0, 0, 1.01, 0, 0]), "dist: p1 = 1.01 is outside the "
                "plausible range [-1, 1]"),
    "p2_huge": (_with("dist", [0, 0, 0, -3.0, 0]), "dist: p2 = -3.0 is outside"),
    "t_far": (_with("t", [0.0, 3e4, 4e4]), "t = [0.0, 30000.0, 40000.0] m has length 50000 m, "
              "outside the plausible range [0, 10000] m"),
    "size_bools": (_with("size", (True, True)), "true/false is not a size"),
    "size_numpy_bool": (_with("size", (np.bool_(True), 1024)), "true/false is not a size"),
    "size_strings": (_with("size", ("1280", "1024")), "size must be numbers"),
    "size_string": (_with("size", "12"), "size must be numbers"),
    "size_wide": (_with("size", (65536, 1024)), "size: width = 65536 px is outside [1, 65535] px"),
    "size_tall": (_with("size", (1280, 10**400)), "size: height = 1000000000000"),
    "size_2d_array": (_with("size", np.array([[1280, 1024]])), "size must be numbers"),
}


@pytest.mark.parametrize("case", sorted(INVALID))
def test_invalid_camera_raises_naming_camera(case):
    fields, fragment = INVALID[case]
    with pytest.raises(CameraModelError) as info:
        Camera(**fields)
    msg = str(info.value)
    assert "'cam_x'" in msg
    assert fragment in msg
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("name, problem", [
    ("", "is empty"), (None, "must be a string"), (3, "must be a string"),
    ("../escape", "contains '/'"), ("/etc/passwd", "contains '/'"), ("a\\b", "contains '\\\\'"),
    ("..", "contains '..'"), ("cam..0", "contains '..'"), (".", "starts with '.'"),
    (".hidden", "starts with '.'"), ("cam 1", "contains ' '"), ("tab\there", "contains '\\t'"),
    ("caméra", "contains 'é'"), ("a:b", "contains ':'"), ("x" * 65, "has 65 characters"),
    ("C:\\x", "contains '\\\\'"), ("nul\x00", "contains '\\x00'"),
])
def test_unsafe_name_is_refused(name, problem):
    with pytest.raises(CameraModelError) as info:
        Camera(**_with("name", name))
    msg = str(info.value)
    assert f"camera name {name!r} {problem}" in msg
    assert "allowed: 1 to 64 characters: ASCII letters, digits, '_', '-', '.'" in msg
    # replace() and look_at() build through the same check.
    with pytest.raises(CameraModelError, match="camera name"):
        Camera(**_good_fields()).replace(name=name)
    with pytest.raises(CameraModelError, match="camera name"):
        Camera.look_at(name, SIZE, 1000.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", ["A", "cam_1", "cam0", "28513", "Miqus_3.left", "x" * 64,
                                  "v1.2-rear", "_"])
def test_safe_names_are_accepted(name):
    assert Camera(**_with("name", name)).name == name


def test_limits_name_helpers():
    assert calib.limits.camera_name_problem("cam0") is None
    assert calib.limits.camera_name_problem("../x") == "contains '/' (a path separator)"
    assert calib.limits.check_camera_name("cam_1") == "cam_1"
    with pytest.raises(CameraModelError, match=r"^rig\.toml: camera name '\.\.'"):
        calib.limits.check_camera_name("..", "rig.toml")


def test_valid_edge_cases_accepted():
    cam = Camera(**_with("size", (640.0, np.int64(480))))
    assert cam.size == (640, 480) and all(type(v) is int for v in cam.size)
    # Every bound is inclusive: 1280 x 1024 px allows cx in [-2560, 3840], cy in [-2048, 3072].
    edges = [
        _with("K", _K(k00=1e-3, k11=1e6, k02=-2560.0, k12=3072.0)),
        _with("K", _K(k00=1e6, k11=1e-3, k02=3840.0, k12=-2048.0)),
        _with("dist", [1e3, -1e3, 1.0, -1.0, -1e3]),
        _with("t", [6e3, 0.0, -8e3]),  # |t| = 1e4 m
        _with("size", (65535, 1), K=np.array([[1e3, 0, 32767.0], [0, 1e3, 0.0], [0, 0, 1]])),
    ]
    for fields in edges:
        cam = Camera(**fields)
        for f in ("K", "dist", "t"):
            np.testing.assert_array_equal(getattr(cam, f), fields[f])
    # A wide lens fitted with the 5-term model: k2 and k3 large and nearly cancelling.
    wide = Camera(**_with("dist", [-0.38, 3.21, 0.0011, -0.0009, -41.7]))
    assert wide.project([[0.0, 0.0, 5.0]]).shape == (1, 2)
    # Defaults: no distortion, identity pose.
    c = Camera("d", (10, 10), np.array([[12.0, 0.0, 4.5], [0.0, 12.0, 4.5], [0.0, 0.0, 1.0]]))
    np.testing.assert_array_equal(c.dist, np.zeros(5))
    np.testing.assert_array_equal(c.R, np.eye(3))
    np.testing.assert_array_equal(c.t, np.zeros(3))


def test_arrays_are_read_only_copies():
    fields = _good_fields()
    cam = Camera(**fields)
    for name in ("K", "dist", "R", "t"):
        arr = getattr(cam, name)
        assert arr.dtype == np.float64
        assert not arr.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1.0
    fields["K"][0, 0] = 5.0
    fields["t"][0] = 99.0
    assert cam.K[0, 0] == 1000.0 and cam.t[0] == 0.1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.name = "other"


def test_replace_revalidates_and_keeps_original():
    cam = Camera(**_good_fields())
    moved = cam.replace(t=[1.0, 2.0, 3.0], name="cam_y")
    assert moved.name == "cam_y" and cam.name == "cam_x"
    np.testing.assert_array_equal(moved.t, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(moved.K, cam.K)
    np.testing.assert_array_equal(moved.R, cam.R)
    np.testing.assert_array_equal(moved.dist, cam.dist)
    assert not moved.t.flags.writeable
    with pytest.raises(CameraModelError, match="'cam_x'.*focal"):
        cam.replace(K=_K(k00=-5.0))
    with pytest.raises(CameraModelError, match="'cam_x'.*not a rotation"):
        cam.replace(R=-np.eye(3))
    with pytest.raises(TypeError):
        cam.replace(focal=3.0)


def test_repr_names_camera():
    r = repr(_camera("ring_0"))
    assert "cam_ring_0" in r and "(1280, 1024)" in r and "4.500" in r
