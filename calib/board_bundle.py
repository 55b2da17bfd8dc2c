"""Board calibration of a whole studio: a ChArUco board or chessboard seen by several cameras.

:func:`calibrate_board` takes the board's corners in every camera's images
(a table: ``frame, camera, corner_id, x, y``) and finds every camera's
intrinsics, distortion and pose:

1. each camera's intrinsics from its own views (``cv2.calibrateCamera``
   from the focal guess; ``k3`` fixed), which also gives the board's pose
   in each of its views;
2. the cameras' relative poses along a spanning tree of the camera graph
   (edges weighted by the frames two cameras share; the relative pose of
   an edge is the chordal mean of its shared frames' rotations and the
   median of their translations);
3. one bundle adjustment in gtsam of all cameras (pose, ``fx fy cx cy k1 k2
   p1 p2``) and all board poses, the board a rigid plane of exact geometry
   (the factors of :mod:`calib.bundle`), with a robust loss whose scale is a
   multiple of the residual noise estimated robustly (median absolute
   deviation) from the data, in two passes.

The world is the board's frame (:mod:`calib.board` conventions: x along the
columns, y down the rows, z into the board) in a chosen frame, or (``world=
"floor"``) the floor under a board lying face up in ``floor_frames``: z up,
the origin under the board's origin (the printed face ``board_thickness_m``
above the floor), x along the board's x (its columns); the board's pose is the
mean of its poses in those frames (each adjusted like any other frame), so
several still frames average their noise.
:func:`calib.board_corners.board_corners` turns images into the corners table.
"""

from __future__ import annotations

import logging
import time
from typing import Sequence

import cv2
import numpy as np
import pandas as pd

from calib.board import Charuco, Chessboard
from calib.board_corners import BoardCalibrationError, board_object_points, check_corners, corner_views
from calib.board_floor import floor_from_poses
from calib.board_options import BoardCalibrationOptions, BoardCalibrationReport
from calib.bundle import (
    _CAM0,
    _INTR0,
    _WAND0,
    INTRINSIC_NAMES,
    _BlockFactor,
    _camera_from_pose,
    _intrinsic_vector,
    _optimize,
    _pose_from_camera,
    _wand_pose3,
)
from calib.camera import Camera
from calib.rig import Rig

__all__ = ["BoardCalibrationError", "BoardCalibrationOptions", "BoardCalibrationReport",
           "calibrate_board"]

log = logging.getLogger(__name__)


def _components(n: int, shared: np.ndarray) -> list[list[int]]:
    seen, comps = set(), []
    for s in range(n):
        if s in seen:
            continue
        stack, comp = [s], []
        seen.add(s)
        while stack:
            i = stack.pop()
            comp.append(i)
            for j in np.flatnonzero(shared[i] > 0):
                if int(j) not in seen:
                    seen.add(int(j))
                    stack.append(int(j))
        comps.append(sorted(comp))
    return comps


# ---------------------------------------------------------------------- initialisation
def _pose(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    T[:3, 3] = np.ravel(tvec)
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _intrinsics(cam: Camera, i_views, obj, fixed) -> tuple[Camera, float, dict[int, np.ndarray]]:
    """One camera's intrinsics from its views and the board's pose in each (camera-from-board)."""
    frames = sorted(i_views)
    objs = [obj[i_views[f][0]].astype(np.float32) for f in frames]
    imgs = [i_views[f][1].astype(np.float32).reshape(-1, 1, 2) for f in frames]
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    for name, flag in (("k1", cv2.CALIB_FIX_K1), ("k2", cv2.CALIB_FIX_K2), ("k3", cv2.CALIB_FIX_K3)):
        if name in fixed:
            flags |= flag
    if "p1" in fixed or "p2" in fixed:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if "cx" in fixed or "cy" in fixed:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    try:
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            objs, imgs, tuple(cam.size), cam.K.copy(), cam.dist.copy(), flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    except cv2.error as e:
        raise BoardCalibrationError(f"camera {cam.name!r}: its {len(frames)} views of the board "
                                    f"give no intrinsics ({e.err})") from None
    K = np.asarray(K, dtype=np.float64)
    K[0, 1] = 0.0
    dist = np.asarray(dist, dtype=np.float64).ravel()[:5]
    dist = np.pad(dist, (0, 5 - len(dist)))
    poses = {f: _pose(r, t) for f, r, t in zip(frames, rvecs, tvecs)}
    return cam.replace(K=K, dist=dist), float(rms), poses


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """Chordal mean rotation and median translation of several (4, 4) poses."""
    U, _, Vt = np.linalg.svd(np.sum([T[:3, :3] for T in Ts], axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = np.median([T[:3, 3] for T in Ts], axis=0)
    return out


def _spanning_tree(root: int, shared: np.ndarray) -> list[tuple[int, int]]:
    """Edges (parent, child) of the maximum spanning tree by shared frames (Prim), from ``root``."""
    n = len(shared)
    inside, edges = {root}, []
    while len(inside) < n:
        best = max(((shared[i, j], i, j) for i in inside for j in range(n) if j not in inside
                    and shared[i, j] > 0), default=None)
        if best is None:
            break
        edges.append((best[1], best[2]))
        inside.add(best[2])
    return edges


# ---------------------------------------------------------------------- the adjustment
def _adjust(cams, frames, k_ref, W, obs, opt, scale_px):
    """One Levenberg-Marquardt pass; returns (cameras, board poses, graph, values, iterations)."""
    import gtsam

    ci, fk, pts, meas = obs
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    fixed = np.array([n in opt.fixed for n in INTRINSIC_NAMES])
    scale = np.array([1e3, 1e3, 1e3, 1e3, 1.0, 1.0, 1.0, 1.0, 1.0])
    for i, cam in enumerate(cams):
        values.insert(_CAM0 + i, _pose_from_camera(cam))
        values.insert(_INTR0 + i, _intrinsic_vector(cam))
        if fixed.any():
            prec = np.where(fixed, 1.0 / (1e-9 * scale) ** 2, 0.0)
            graph.add(gtsam.PriorFactorVector(_INTR0 + i, _intrinsic_vector(cam),
                                              gtsam.noiseModel.Diagonal.Precisions(prec)))
    for k in range(len(frames)):
        values.insert(_WAND0 + k, _wand_pose3(W[k]))
    graph.add(gtsam.PriorFactorPose3(_WAND0 + k_ref, _wand_pose3(W[k_ref]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)))
    n_blocks = max(1, int(np.ceil(len(frames) / opt.frames_per_factor)))
    for block in np.array_split(np.arange(len(frames)), n_blocks):
        sel = np.flatnonzero(np.isin(fk, block))
        cams_b = np.unique(ci[sel])
        keys = ([_WAND0 + int(k) for k in block] + [_CAM0 + int(c) for c in cams_b]
                + [_INTR0 + int(c) for c in cams_b])
        slot_c = np.searchsorted(cams_b, ci[sel])
        fn = _BlockFactor(keys, len(block), len(cams_b), np.searchsorted(block, fk[sel]), slot_c,
                          slot_c, pts[sel], meas[sel], opt.loss, scale_px)
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * len(sel)), keys, fn))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(opt.max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(0.0)
    params.setDiagonalDamping(True)
    ordering = gtsam.Ordering()
    for key in ([_WAND0 + k for k in range(len(frames))] + [_CAM0 + i for i in range(len(cams))]
                + [_INTR0 + i for i in range(len(cams))]):
        ordering.push_back(key)
    params.setOrdering(ordering)
    lm = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = _optimize(lm, params, None)
    out = [_camera_from_pose(result.atPose3(_CAM0 + i), c, result.atVector(_INTR0 + i))
           for i, c in enumerate(cams)]
    W2 = np.stack([result.atPose3(_WAND0 + k).matrix() for k in range(len(frames))])
    return out, W2, graph, result, int(lm.iterations())


def _residuals(cams, W, obs) -> np.ndarray:
    """Observed minus predicted corners, (n_obs, 2) px."""
    ci, fk, pts, meas = obs
    res = np.empty_like(meas)
    for i, cam in enumerate(cams):
        s = ci == i
        X = np.einsum("nij,nj->ni", W[fk[s], :3, :3], pts[s]) + W[fk[s], :3, 3]
        res[s] = meas[s] - cam.project(X)
    return res


def _robust_sigma(res: np.ndarray, floor: float) -> float:
    r = res[np.isfinite(res)]
    return max(float(1.4826 * np.median(np.abs(r - np.median(r)))), floor) if r.size else floor


def _pose_std(graph, result, n_cams: int, s0: float) -> tuple[np.ndarray, np.ndarray]:
    """Each camera's centre std (mm) and rotation std (deg, root of the summed variances)."""
    import gtsam

    marg = gtsam.Marginals(graph, result)
    centre, rot = np.empty(n_cams), np.empty(n_cams)
    for i in range(n_cams):
        cov = marg.marginalCovariance(_CAM0 + i)
        R = result.atPose3(_CAM0 + i).rotation().matrix()
        centre[i] = 1e3 * s0 * np.sqrt(max(np.trace(R @ cov[3:, 3:] @ R.T), 0.0))
        rot[i] = np.degrees(s0 * np.sqrt(max(np.trace(cov[:3, :3]), 0.0)))
    return centre, rot


def calibrate_board(corners: pd.DataFrame, board: Chessboard | Charuco, cameras: Sequence[Camera], *,
                    options: BoardCalibrationOptions | None = None) -> tuple[Rig, BoardCalibrationReport]:
    """Calibrate a studio from a board seen by several cameras at once.

    Parameters
    ----------
    corners : pandas.DataFrame
        Columns ``frame`` (int), ``camera`` (str), ``corner_id`` (int, row of
        :func:`board_object_points`), ``x``, ``y`` (float, px, distorted image).
    board : Chessboard or Charuco
        The board (its geometry is exact, metres).
    cameras : sequence of Camera
        Initial guesses: names, image sizes and intrinsics (a focal guess;
        distortion may be zero). Their poses are ignored.
    options : BoardCalibrationOptions, optional

    Returns
    -------
    rig : Rig
        The calibrated cameras, in the order given; world = the board's frame
        in ``report.world_frame``.
    report : BoardCalibrationReport

    Raises
    ------
    BoardCalibrationError
        For a malformed table, a camera that never sees the board (or too
        few times), cameras not connected by frames they share (the groups are
        named), or too few frames.
    """
    t0 = time.perf_counter()
    opt = options or BoardCalibrationOptions()
    cams = list(cameras)
    names = [c.name for c in cams]
    if not cams:
        raise BoardCalibrationError("no cameras given")
    obj = board_object_points(board)
    df = check_corners(corners, names, len(obj))
    views = corner_views(df, names, opt.min_corners)
    frames = np.array(sorted({f for _, f in views}), dtype=int)
    if len(frames) < opt.min_views:
        raise BoardCalibrationError(f"too few frames: {len(frames)} show the board with >= "
                                    f"{opt.min_corners} corners (needs {opt.min_views})")
    by_cam = [{f: v for (i, f), v in views.items() if i == c} for c in range(len(cams))]
    for c, v in enumerate(by_cam):
        if not v:
            raise BoardCalibrationError(f"camera {names[c]!r} never sees the board (0 views with >= "
                                        f"{opt.min_corners} corners)")
        if len(v) < opt.min_views:
            raise BoardCalibrationError(f"camera {names[c]!r} sees the board in {len(v)} frames "
                                        f"(needs {opt.min_views})")
    n = len(cams)
    shared = np.zeros((n, n), int)
    for a in range(n):
        for b in range(a + 1, n):
            shared[a, b] = shared[b, a] = len(by_cam[a].keys() & by_cam[b].keys())
    comps = _components(n, shared)
    if len(comps) > 1:
        groups = " | ".join(str([names[i] for i in g]) for g in comps)
        raise BoardCalibrationError(f"cameras not connected by frames in which two of them see the "
                                    f"board: separate groups {groups}")
    if opt.world == "floor":
        if not opt.floor_frames:
            raise BoardCalibrationError("world='floor' needs floor_frames: the frames in which the "
                                        "board lies on the floor (got none)")
        absent = sorted(set(opt.floor_frames) - set(frames.tolist()))
        if absent:
            raise BoardCalibrationError(f"floor_frames {absent}: no camera sees the board there with "
                                        f">= {opt.min_corners} corners")
    # 1. intrinsics
    init_rms, cam_from_board = {}, []
    for c in range(n):
        cams[c], init_rms[names[c]], poses = _intrinsics(cams[c], by_cam[c], obj, opt.fixed)
        cam_from_board.append(poses)
    # 2. world frame and spanning tree
    count = {int(f): sum(f in v for v in by_cam) for f in frames}
    if opt.world_frame >= 0:
        if opt.world_frame not in count:
            raise BoardCalibrationError(f"world_frame {opt.world_frame}: no camera sees the board "
                                        f"there with >= {opt.min_corners} corners")
        f0 = opt.world_frame
    else:
        f0 = max(count, key=lambda f: (count[f], -f))
    seers = [c for c in range(n) if f0 in by_cam[c]]
    root = max(seers, key=lambda c: (shared[c].sum(), -c))
    cam_from_root = {root: np.eye(4)}
    tree = []
    warnings: list[str] = []
    for p, ch in _spanning_tree(root, shared):
        common = sorted(by_cam[p].keys() & by_cam[ch].keys())
        rel = _mean_pose([cam_from_board[ch][f] @ _inv(cam_from_board[p][f]) for f in common])
        cam_from_root[ch] = rel @ cam_from_root[p]
        tree.append((names[p], names[ch], len(common)))
        if len(common) < 3:
            warnings.append(f"cameras {names[p]!r} and {names[ch]!r} are linked by only "
                            f"{len(common)} shared frame(s): their relative pose is weak")
    root_from_world = cam_from_board[root][f0]
    for c in range(n):
        T = cam_from_root[c] @ root_from_world
        cams[c] = cams[c].replace(R=T[:3, :3], t=T[:3, 3])
    W = []
    for f in frames:
        c = max((c for c in range(n) if f in by_cam[c]), key=lambda c: len(by_cam[c][f][0]))
        W.append(cams[c].world_from_cam @ cam_from_board[c][f])
    W = np.stack(W)
    k_ref = int(np.searchsorted(frames, f0))
    W[k_ref] = np.eye(4)
    # 3. bundle adjustment, two passes with the loss scaled to the noise
    keys = sorted(views)
    ci = np.concatenate([np.full(len(views[k][0]), k[0]) for k in keys])
    fk = np.concatenate([np.full(len(views[k][0]), np.searchsorted(frames, k[1])) for k in keys])
    pts = np.concatenate([obj[views[k][0]] for k in keys])
    meas = np.concatenate([views[k][1] for k in keys])
    obs = (ci, fk, pts, meas)
    sigma = _robust_sigma(_residuals(cams, W, obs), opt.min_noise_px)
    iterations, converged = 0, True
    for _ in range(2):
        cams, W, graph, result, it = _adjust(cams, frames, k_ref, W, obs, opt,
                                             opt.loss_sigmas * sigma)
        iterations += it
        converged = it < opt.max_iterations
        sigma = _robust_sigma(_residuals(cams, W, obs), opt.min_noise_px)
    res = _residuals(cams, W, obs)
    world = f"board frame {f0}"
    if opt.world == "floor":
        F, moved = floor_from_poses([W[int(np.searchsorted(frames, f))] for f in opt.floor_frames],
                                    opt.board_thickness_m)
        if moved[0] > opt.floor_still_deg or moved[1] > opt.floor_still_mm:
            warnings.append(f"the board moved during floor_frames: its poses spread {moved[0]:.3f} deg "
                            f"and {moved[1]:.2f} mm about their mean (the floor is the mean)")
        Finv = _inv(F)
        cams = [c.replace(R=(c.cam_from_world @ Finv)[:3, :3], t=(c.cam_from_world @ Finv)[:3, 3])
                for c in cams]
        W = np.einsum("ij,njk->nik", F, W)
        world = f"floor under the board in frames {sorted(opt.floor_frames)}"
        below = [c.name for c in cams if c.center[2] < 0]
        if below:
            warnings.append(f"camera(s) {below} below the floor (z < 0): is the board face up in "
                            "floor_frames?")
    norm = np.linalg.norm(res, axis=1)
    out = norm > opt.outlier_sigmas * sigma
    rms, n_corners, n_out, n_views = {}, {}, {}, {}
    for c, name in enumerate(names):
        s = ci == c
        inl = s & ~out
        rms[name] = float(np.sqrt(np.mean(norm[inl] ** 2))) if inl.any() else float("nan")
        n_corners[name], n_out[name], n_views[name] = int(s.sum()), int((s & out).sum()), len(by_cam[c])
        if n_out[name] > 0.05 * s.sum():
            warnings.append(f"camera {name!r}: {n_out[name]} of {int(s.sum())} corners are outliers "
                            f"(over {opt.outlier_sigmas * sigma:.2f} px)")
        f_guess, f_end = cameras[c].K[0, 0], cams[c].K[0, 0]
        if abs(f_end / f_guess - 1) > opt.focal_drift_warning:
            warnings.append(f"camera {name!r}: focal length {f_end:.1f} px is "
                            f"{100 * (f_end / f_guess - 1):+.1f} % from its guess {f_guess:.1f} px")
    if not converged:
        warnings.append(f"the adjustment stopped at its iteration limit ({opt.max_iterations})")
    std, rot_std = np.full(n, np.nan), np.full(n, np.nan)
    if opt.marginals:
        n_par = 6 * n + 6 * (len(frames) - 1) + n * (len(INTRINSIC_NAMES) - len(opt.fixed))
        s0 = np.sqrt(np.sum(res[~out] ** 2) / max(2 * int((~out).sum()) - n_par, 1))
        try:
            std, rot_std = _pose_std(graph, result, n, s0)
        except RuntimeError as e:
            warnings.append(f"camera-centre uncertainties not computed: {e}")
    for w in warnings:
        log.warning("calibrate_board: %s", w)
    report = BoardCalibrationReport(
        cameras=tuple(names), rms_px=rms, n_corners=n_corners, n_views=n_views, outliers=n_out,
        centre_std_mm=dict(zip(names, map(float, std))),
        rotation_std_deg=dict(zip(names, map(float, rot_std))), initial_rms_px=init_rms, noise_px=sigma,
        frames=frames, world_from_board=W, world_frame=int(f0), tree=tree, iterations=iterations,
        converged=converged, time_s=time.perf_counter() - t0, warnings=warnings, world=world,
        residuals_px={name: norm[(ci == c) & ~out] for c, name in enumerate(names)})
    meta = {"source": "calib.calibrate_board", "world": world,
            "rms_px": {k: round(v, 4) for k, v in rms.items()}, "noise_px": round(sigma, 4)}
    return Rig(tuple(cams), metadata=meta), report
