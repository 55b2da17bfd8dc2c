"""Bundle adjustment of a wand calibration with gtsam.

The unknowns are every camera's pose, every camera's (or lens group's)
intrinsics ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` -- OpenCV's model,
``Cal3DS2`` of gtsam with ``k3`` and without skew -- and the wand's pose in
every frame. The wand is a rigid object of known geometry: its markers sit at
fixed offsets along the x axis of its own frame, so its length and
straightness are exact, not soft. Each frame is one gtsam ``CustomFactor``
whose error and Jacobians are computed for all its observations at once with
numpy; a robust loss (Huber or Cauchy) is applied to every residual
component, so the factor's squared error is exactly the robust cost.

Frames: gtsam's camera poses are world-from-camera. This module converts in
one place, :func:`_pose_from_camera` / :func:`_camera_from_pose`; everywhere
else poses are ``cam_from_world`` as in :class:`calib.Camera`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from calib.camera import Camera
from mocap.errors import MocapError
from mocap.options import OptionError, option, validate

__all__ = ["INTRINSIC_NAMES", "BundleError", "BundleOptions", "BundleResult", "bundle_adjust",
           "wand_markers", "wand_residuals"]

log = logging.getLogger(__name__)

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
"""Order of the intrinsic parameter vector of one camera (or lens group)."""

_CAM0, _INTR0, _WAND0 = 0, 1_000, 10_000  # gtsam keys: cameras, intrinsic groups, wand frames


class BundleError(MocapError):
    """The bundle adjustment cannot run on the input given."""


@dataclass(frozen=True)
class BundleOptions:
    """Settings of :func:`bundle_adjust`.

    Attributes
    ----------
    fixed : tuple of str
        Intrinsic parameters (names of :data:`INTRINSIC_NAMES`) held at their
        initial values in every camera. Default: ``k3`` (OpenCV's usual
        ``CALIB_FIX_K3``; free it when the lenses need it).
    fixed_cameras : tuple of str
        Cameras whose intrinsics are all held fixed.
    fixed_by_camera : tuple of (str, tuple of str)
        Further parameters held fixed in single cameras, e.g.
        ``(("cam3", ("cx", "cy")),)``.
    share : tuple of tuple of str
        Groups of camera names that share one set of intrinsics (same lens
        and sensor); cameras not named have their own.
    loss : {"huber", "cauchy", "none"}
        Robust loss of each residual component.
    loss_scale_px : float
        Scale of the robust loss, px (residuals above it are down-weighted).
    outlier_px : float
        Observations whose residual exceeds this (px) after the adjustment are
        reported as outliers.
    max_iterations : int
        Levenberg-Marquardt iterations at most.
    relative_tolerance : float
        Stop when the cost changes by less than this fraction.
    frames_per_factor : int
        Frames computed together in one gtsam ``CustomFactor`` (numpy
        vectorises within it; fewer Python calls).
    """

    fixed: tuple[str, ...] = option(("k3",), "intrinsics held at their start in every camera",
                                    each_in=INTRINSIC_NAMES)
    fixed_cameras: tuple[str, ...] = option((), "cameras whose intrinsics are all held fixed")
    fixed_by_camera: tuple[tuple[str, tuple[str, ...]], ...] = option(
        (), "further intrinsics held fixed in single cameras", config=False)
    share: tuple[tuple[str, ...], ...] = option((), "groups of cameras sharing one set of intrinsics, "
                                                "e.g. [[\"cam0\", \"cam1\"]]")
    loss: str = option("huber", "robust loss: 'huber', 'cauchy' or 'none'",
                       choices=("huber", "cauchy", "none"))
    loss_scale_px: float = option(2.0, "scale of the robust loss, pixels", gt=0.0)
    outlier_px: float = option(2.0, "residual above which an observation is reported an outlier, "
                               "pixels", gt=0.0)
    max_iterations: int = option(100, "Levenberg-Marquardt iterations at most", ge=1)
    relative_tolerance: float = option(1e-10, "stop when the cost changes by less than this fraction",
                                       gt=0.0)
    frames_per_factor: int = option(8, "frames per gtsam factor (speed only)", ge=1)

    def __post_init__(self) -> None:
        if not isinstance(self.fixed_by_camera, tuple):
            raise OptionError("fixed_by_camera", f"must be a tuple of (camera, names), got "
                              f"{self.fixed_by_camera!r}")
        bad = [n for _, names in self.fixed_by_camera for n in names if n not in INTRINSIC_NAMES]
        if bad:
            raise OptionError("fixed_by_camera", f"has unknown parameter(s) {bad}; choose from "
                              f"{INTRINSIC_NAMES}")
        validate(self)


@dataclass(frozen=True, eq=False)
class BundleResult:
    """What :func:`bundle_adjust` found.

    Attributes
    ----------
    cameras : tuple of Camera
        The adjusted cameras, in input order.
    world_from_wand : (n_frames, 4, 4) float
        The wand's pose in each frame (its markers at ``(offset - mean offset, 0, 0)``
        in its own frame, metres); NaN for frames left out.
    residuals_px : (n_cams, n_frames, n_markers, 2) float
        Observed minus predicted, px; NaN where unobserved.
    outliers : (n_cams, n_frames, n_markers) bool
        Observations whose residual norm exceeds ``outlier_px``.
    rms_px : (n_cams,) float
        Reprojection RMS per camera over its inlier observations, px (the
        root mean square of the 2D residual norms).
    centre_sigma_mm : (n_cams,) float
        Standard deviation of each camera centre from the marginals, mm,
        in the gauge where the centres' mean position and orientation are
        free (the first camera's pose is held during the solve), scaled by
        the a-posteriori noise level of the residuals; NaN if the marginals
        could not be computed.
    iterations : int
    initial_cost, final_cost : float
        Robust cost (half the sum of the robust residuals), px^2.
    time_s : float
    notes : list of str
    converged : bool
        Levenberg-Marquardt stopped by its tolerance, not by
        ``max_iterations``.
    """

    cameras: tuple[Camera, ...]
    world_from_wand: np.ndarray
    residuals_px: np.ndarray
    outliers: np.ndarray
    rms_px: np.ndarray
    centre_sigma_mm: np.ndarray
    iterations: int
    initial_cost: float
    final_cost: float
    time_s: float
    notes: list[str] = field(default_factory=list)
    converged: bool = True


# ---------------------------------------------------------------------- frames (the one place)
def _pose_from_camera(cam: Camera):
    """Gtsam ``Pose3`` world-from-camera of a :class:`Camera` (cam_from_world)."""
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(cam.R.T), cam.center)


def _camera_from_pose(pose, cam: Camera, intrinsics: np.ndarray) -> Camera:
    """A :class:`Camera` from a world-from-camera ``Pose3`` and an intrinsic vector."""
    R_wc = pose.rotation().matrix()
    c = pose.translation()
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intrinsics
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    R = R_wc.T
    return cam.replace(K=K, dist=np.array([k1, k2, p1, p2, k3]), R=R, t=-R @ c)


def _intrinsic_vector(cam: Camera) -> np.ndarray:
    K, d = cam.K, cam.dist
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], d[0], d[1], d[2], d[3], d[4]])


# ---------------------------------------------------------------------- robust residuals
def _robust(r: np.ndarray, loss: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Robust residuals ``psi(r) = sign(r) sqrt(2 rho(r))`` and ``dpsi/dr`` (element-wise)."""
    if loss == "none":
        return r, np.ones_like(r)
    a = np.abs(r)
    if loss == "huber":
        tail = a > k
        psi = r.copy()
        d = np.ones_like(r)
        if np.any(tail):
            s = np.sqrt(2.0 * k * a[tail] - k * k)
            psi[tail] = np.sign(r[tail]) * s
            d[tail] = k / s
        return psi, d
    u = (r / k) ** 2  # cauchy
    s = np.sqrt(np.log1p(u))
    psi = np.sign(r) * k * s
    small = u < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(small, 1.0, (r / (1.0 + u)) / np.where(small, 1.0, psi))
    return psi, d


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], axis=1)


# ---------------------------------------------------------------------- prediction and Jacobians
def _predict(R_wc, c, intr, R_ww, t_ww, p, jacobians: bool):
    """Project wand markers; optionally the Jacobians.

    Parameters
    ----------
    R_wc : (n, 3, 3) world-from-camera rotation per observation.
    c : (n, 3) camera centre per observation, m.
    intr : (n, 9) intrinsics per observation.
    R_ww : (n, 3, 3), t_ww : (n, 3) world-from-wand pose of each observation's frame.
    p : (n, 3) marker position in the wand frame, m.

    Returns
    -------
    uv : (n, 2) px; and if ``jacobians``: J_wand (n, 2, 6), J_cam (n, 2, 6),
    J_intr (n, 2, 9), in gtsam's right-perturbation coordinates (rotation first).
    """
    Xw = np.einsum("nij,nj->ni", R_ww, p) + t_ww
    Xc = np.einsum("nji,nj->ni", R_wc, Xw - c)
    z = Xc[:, 2]
    x = Xc[:, 0] / z
    y = Xc[:, 1] / z
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr.T
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    uv = np.stack([fx * xd + cx, fy * yd + cy], axis=-1)
    if not jacobians:
        return uv, z
    n = len(x)
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    dxd_dx = radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
    dxd_dy = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dy = radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
    # d(uv)/d(x, y)
    D = np.empty((n, 2, 2))
    D[:, 0, 0] = fx * dxd_dx
    D[:, 0, 1] = fx * dxd_dy
    D[:, 1, 0] = fy * dxd_dy
    D[:, 1, 1] = fy * dyd_dy
    # d(x, y)/dXc
    P = np.zeros((n, 2, 3))
    P[:, 0, 0] = 1.0 / z
    P[:, 1, 1] = 1.0 / z
    P[:, 0, 2] = -x / z
    P[:, 1, 2] = -y / z
    A = D @ P  # d(uv)/dXc, (n, 2, 3)
    B = A @ np.transpose(R_wc, (0, 2, 1))  # d(uv)/dXw
    BR = B @ R_ww
    J_wand = np.concatenate([-BR @ _skew(p), BR], axis=2)
    J_cam = np.concatenate([A @ _skew(Xc), -A], axis=2)
    J_intr = np.zeros((n, 2, 9))
    J_intr[:, 0, 0] = xd
    J_intr[:, 1, 1] = yd
    J_intr[:, 0, 2] = 1.0
    J_intr[:, 1, 3] = 1.0
    for j, (gx, gy) in enumerate(((x * r2, y * r2), (x * r2 * r2, y * r2 * r2),
                                  (2 * x * y, r2 + 2 * y * y), (r2 + 2 * x * x, 2 * x * y),
                                  (x * r2 ** 3, y * r2 ** 3))):
        col = (4, 5, 6, 7, 8)[j]
        J_intr[:, 0, col] = fx * gx
        J_intr[:, 1, col] = fy * gy
    return uv, z, J_wand, J_cam, J_intr


class _BlockFactor:
    """Error function of one ``CustomFactor`` over a block of frames (all their observations).

    Keys are ``[wand poses..., camera poses..., intrinsic groups...]``; each
    observation names its slot in each of the three lists.
    """

    def __init__(self, keys, n_w, n_c, wand_slot, cam_slot, intr_slot, p, meas, loss, k):
        self.keys, self.n_w, self.n_c = keys, n_w, n_c
        self.n_i = len(keys) - n_w - n_c
        self.wand_slot, self.cam_slot, self.intr_slot = wand_slot, cam_slot, intr_slot
        self.p, self.meas = p, meas
        self.loss, self.k = loss, k
        self._rows = [np.repeat(slot == s, 2)  # the Jacobian rows of each key, in key order
                      for slot, n in ((wand_slot, n_w), (cam_slot, n_c), (intr_slot, self.n_i))
                      for s in range(n)]

    def __call__(self, this, values, H):
        keys, n_w, n_c = self.keys, self.n_w, self.n_c
        wands = [values.atPose3(key) for key in keys[:n_w]]
        poses = [values.atPose3(key) for key in keys[n_w:n_w + n_c]]
        R_ww = np.stack([q.rotation().matrix() for q in wands])[self.wand_slot]
        t_ww = np.stack([q.translation() for q in wands])[self.wand_slot]
        R_wc = np.stack([q.rotation().matrix() for q in poses])[self.cam_slot]
        c = np.stack([q.translation() for q in poses])[self.cam_slot]
        intr = np.stack([values.atVector(key) for key in keys[n_w + n_c:]])[self.intr_slot]
        out = _predict(R_wc, c, intr, R_ww, t_ww, self.p, H is not None)
        r = (out[0] - self.meas).ravel()
        psi, d = _robust(r, self.loss, self.k)
        if H is not None:
            n = len(self.p)
            dd = d.reshape(n, 2, 1)
            blocks = [(out[2] * dd).reshape(2 * n, 6), (out[3] * dd).reshape(2 * n, 6),
                      (out[4] * dd).reshape(2 * n, 9)]
            counts = (n_w, n_c, self.n_i)
            j = 0
            for which in range(3):
                J = blocks[which]
                for _ in range(counts[which]):
                    sel = self._rows[j]
                    m = np.zeros_like(J)
                    m[sel] = J[sel]
                    H[j] = m
                    j += 1
        return psi


# ---------------------------------------------------------------------- the adjustment
def _groups(cameras: Sequence[Camera], share) -> np.ndarray:
    names = [c.name for c in cameras]
    group = np.arange(len(cameras))
    for members in share:
        idx = []
        for m in members:
            if m not in names:
                raise BundleError(f"BundleOptions.share names camera {m!r}, not in the rig {names}")
            idx.append(names.index(m))
        for i in idx[1:]:
            group[i] = group[idx[0]]
    _, inv = np.unique(group, return_inverse=True)
    return inv


def _wand_pose3(T: np.ndarray):
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3])


def _optimize(lm, params, progress: Callable[[int, float], None] | None):
    """The Levenberg-Marquardt loop of gtsam, one iteration at a time (to report each): its own stop rules.

    As ``NonlinearOptimizer::defaultOptimize``: iterate until the relative or
    absolute decrease of the error is within the tolerances, the error is
    within ``errorTol``, lambda passes its upper bound, or the iterations run out.
    """
    import gtsam

    current = lm.error()
    if current <= params.getErrorTol():
        return lm.values()
    while True:
        lm.iterate()
        new = lm.error()
        if progress is not None:
            progress(lm.iterations(), new)
        if lm.lambda_() >= params.getlambdaUpperBound() or lm.iterations() >= params.getMaxIterations():
            break
        if gtsam.checkConvergence(params.getRelativeErrorTol(), params.getAbsoluteErrorTol(),
                                  params.getErrorTol(), current, new):
            break
        current = new
    return lm.values()


def bundle_adjust(observations: np.ndarray, offsets_m: np.ndarray, cameras: Sequence[Camera],
                  world_from_wand: np.ndarray, options: BundleOptions | None = None,
                  marginals: bool = True,
                  progress: Callable[[int, float], None] | None = None) -> BundleResult:
    """Refine cameras and wand poses by Levenberg-Marquardt in gtsam.

    Parameters
    ----------
    observations : (n_cams, n_frames, n_markers, 2) float
        Wand marker images, px, markers in wand order (consistent with the
        wand's direction in ``world_from_wand``); NaN where unseen.
    offsets_m : (n_markers,) float
        Marker positions along the wand, metres.
    cameras : sequence of Camera
        Initial cameras (intrinsics and cam_from_world poses), one per row of
        ``observations``. The first camera's pose is held fixed (the gauge).
    world_from_wand : (n_frames, 4, 4) float
        Initial wand poses; frames with NaN, or seen by fewer than two
        cameras, are left out.
    options : BundleOptions, optional
    marginals : bool
        Compute the camera-centre standard deviations (costs a few seconds
        for thousands of frames).
    progress : callable, optional
        Called after each Levenberg-Marquardt iteration as
        ``progress(iteration, cost)`` (cost: half the sum of squared, robustly
        weighted residuals, px^2).

    Returns
    -------
    BundleResult

    Raises
    ------
    BundleError
        For inconsistent shapes or no usable frame.
    """
    import gtsam

    t0 = time.perf_counter()
    opt = options or BundleOptions()
    obs = np.asarray(observations, dtype=np.float64)
    off = np.asarray(offsets_m, dtype=np.float64)
    n_cams, n_frames, n_m, _ = obs.shape
    if len(cameras) != n_cams or len(off) != n_m or np.shape(world_from_wand) != (n_frames, 4, 4):
        raise BundleError(f"bundle_adjust: observations {obs.shape}, offsets {off.shape}, "
                          f"{len(cameras)} cameras and world_from_wand {np.shape(world_from_wand)} "
                          "do not agree")
    seen = np.all(np.isfinite(obs), axis=-1)  # (c, f, m)
    cams_per_frame = seen.any(axis=2).sum(axis=0)
    use = (cams_per_frame >= 2) & np.all(np.isfinite(world_from_wand), axis=(1, 2))
    if not use.any():
        raise BundleError("bundle_adjust: no frame is seen by two cameras with an initial wand pose")
    group = _groups(cameras, opt.share)
    n_groups = group.max() + 1
    p_all = np.zeros((n_m, 3))
    p_all[:, 0] = off - off.mean()

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, cam in enumerate(cameras):
        values.insert(_CAM0 + i, _pose_from_camera(cam))
    graph.add(gtsam.PriorFactorPose3(_CAM0, _pose_from_camera(cameras[0]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)))
    for g in range(n_groups):
        members = np.flatnonzero(group == g)
        values.insert(_INTR0 + g, _intrinsic_vector(cameras[members[0]]))
        fixed = np.array([n in opt.fixed for n in INTRINSIC_NAMES])
        if any(cameras[m].name in opt.fixed_cameras for m in members):
            fixed[:] = True
        for cam_name, names in opt.fixed_by_camera:
            if any(cameras[m].name == cam_name for m in members):
                fixed |= np.array([n in names for n in INTRINSIC_NAMES])
        scale = np.array([1e3, 1e3, 1e3, 1e3, 1.0, 1.0, 1.0, 1.0, 1.0])
        prec = np.where(fixed, 1.0 / (1e-9 * scale) ** 2, 0.0)
        if fixed.any():
            graph.add(gtsam.PriorFactorVector(_INTR0 + g, _intrinsic_vector(cameras[members[0]]),
                                              gtsam.noiseModel.Diagonal.Precisions(prec)))
    roll = gtsam.noiseModel.Diagonal.Precisions(np.array([1.0, 0, 0, 0, 0, 0]))
    frames = np.flatnonzero(use)
    for f in frames:
        pose = _wand_pose3(world_from_wand[f])
        values.insert(_WAND0 + int(f), pose)
        graph.add(gtsam.PriorFactorPose3(_WAND0 + int(f), pose, roll))  # the unobservable roll
    for block in np.array_split(frames, max(1, int(np.ceil(len(frames) / opt.frames_per_factor)))):
        ci, fi, mi = np.nonzero(seen[:, block, :])
        fr = block[fi]
        cams_b = np.unique(ci)
        groups_b = np.unique(group[cams_b])
        keys = ([_WAND0 + int(f) for f in block] + [_CAM0 + int(c) for c in cams_b]
                + [_INTR0 + int(g) for g in groups_b])
        fn = _BlockFactor(keys, len(block), len(cams_b), fi, np.searchsorted(cams_b, ci),
                          np.searchsorted(groups_b, group[ci]), p_all[mi], obs[ci, fr, mi],
                          opt.loss, opt.loss_scale_px)
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * len(ci)), keys, fn))

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(opt.max_iterations)
    params.setRelativeErrorTol(opt.relative_tolerance)
    params.setAbsoluteErrorTol(0.0)
    params.setDiagonalDamping(True)
    ordering = gtsam.Ordering()  # wand poses first: the reduced camera system stays small
    for key in [_WAND0 + int(f) for f in frames] + [_CAM0 + i for i in range(n_cams)] + [
            _INTR0 + g for g in range(n_groups)]:
        ordering.push_back(key)
    params.setOrdering(ordering)
    initial_cost = graph.error(values)
    lm = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = _optimize(lm, params, progress)
    final_cost = graph.error(result)
    iterations = lm.iterations()
    log.info("bundle: %d frames, cost %.4g -> %.4g px^2 in %d iterations", len(frames),
             initial_cost, final_cost, iterations)

    out_cams = tuple(_camera_from_pose(result.atPose3(_CAM0 + i), cam,
                                       result.atVector(_INTR0 + int(group[i])))
                     for i, cam in enumerate(cameras))
    wfw = np.full((n_frames, 4, 4), np.nan)
    for f in frames:
        wfw[f] = result.atPose3(_WAND0 + int(f)).matrix()
    residuals = wand_residuals(obs, off, out_cams, wfw)
    norm = np.linalg.norm(residuals, axis=-1)
    outliers = norm > opt.outlier_px
    inl = np.isfinite(norm) & ~outliers
    rms = np.array([np.sqrt(np.mean(norm[i][inl[i]] ** 2)) if inl[i].any() else np.nan
                    for i in range(n_cams)])
    sigma = np.full(n_cams, np.nan)
    notes: list[str] = []
    if marginals:
        n_res = 2 * int(inl.sum())
        n_par = 6 * (n_cams - 1) + 5 * len(frames) + n_groups * (len(INTRINSIC_NAMES) - len(opt.fixed))
        s0 = np.sqrt(np.nansum(np.where(inl[..., None], residuals, 0.0) ** 2) / max(n_res - n_par, 1))
        try:
            sigma = s0 * _centre_sigma_mm(graph, result, n_cams)
        except RuntimeError as e:  # an indefinite system: report, do not fail the calibration
            notes.append(f"marginals not computed: {e}")
    return BundleResult(cameras=out_cams, world_from_wand=wfw, residuals_px=residuals,
                        outliers=outliers, rms_px=rms, centre_sigma_mm=sigma,
                        iterations=int(iterations), initial_cost=float(initial_cost),
                        final_cost=float(final_cost), time_s=time.perf_counter() - t0,
                        notes=notes, converged=bool(iterations < opt.max_iterations))


def wand_markers(offsets_m: np.ndarray, world_from_wand: np.ndarray) -> np.ndarray:
    """World positions of the wand's markers in every frame.

    Parameters
    ----------
    offsets_m : (n_markers,) float, metres along the wand.
    world_from_wand : (n_frames, 4, 4) float.

    Returns
    -------
    (n_frames, n_markers, 3) float, metres.
    """
    off = np.asarray(offsets_m, dtype=np.float64)
    p = np.zeros((len(off), 3))
    p[:, 0] = off - off.mean()
    return np.einsum("fij,mj->fmi", world_from_wand[:, :3, :3], p) + world_from_wand[:, None, :3, 3]


def wand_residuals(observations: np.ndarray, offsets_m: np.ndarray, cameras: Sequence[Camera],
                   world_from_wand: np.ndarray) -> np.ndarray:
    """Observed minus projected wand markers, (n_cams, n_frames, n_markers, 2) px, NaN = unseen."""
    X = wand_markers(offsets_m, world_from_wand)
    n_f, n_m, _ = X.shape
    pred = np.stack([c.project(X.reshape(-1, 3)).reshape(n_f, n_m, 2) for c in cameras])
    return observations - pred


def _centre_sigma_mm(graph, result, n_cams: int) -> np.ndarray:
    """Camera-centre standard deviations, mm, with the rigid gauge projected out."""
    import gtsam

    keys = gtsam.KeyVector([_CAM0 + i for i in range(n_cams)])
    cov = gtsam.Marginals(graph, result).jointMarginalCovariance(keys).fullMatrix()
    # centre = t + R v: the translation block of each pose, rotated to the world frame
    J = np.zeros((3 * n_cams, 6 * n_cams))
    C = np.zeros((n_cams, 3))
    for i in range(n_cams):
        pose = result.atPose3(_CAM0 + i)
        J[3 * i:3 * i + 3, 6 * i + 3:6 * i + 6] = pose.rotation().matrix()
        C[i] = pose.translation()
    S = J @ cov @ J.T
    # inner constraints: remove the centres' common translation and rotation about their mean
    d = C - C.mean(axis=0)
    G = np.zeros((3 * n_cams, 6))
    for i in range(n_cams):
        G[3 * i:3 * i + 3, :3] = np.eye(3)
        G[3 * i:3 * i + 3, 3:] = -_skew(d[i:i + 1])[0]
    Q, _ = np.linalg.qr(G)
    Pm = np.eye(3 * n_cams) - Q @ Q.T
    S = Pm @ S @ Pm.T
    return 1e3 * np.sqrt(np.maximum(np.einsum("ii->i", S).reshape(n_cams, 3).sum(axis=1), 0.0))
