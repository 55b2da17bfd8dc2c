"""Wand calibration of a studio: observations -> initialisation -> bundle adjustment -> rig.

:func:`calibrate_wand` works from wand observations already ordered in each
image; :func:`calibrate_take` works from a take's raw detections: it finds the
wand in every image (:mod:`detect.pattern`), calibrates, then finds the
L-frame and puts the world's origin and floor where it lies.

Every threshold is relative to the residual noise measured robustly from the
data (1-2 px webcams as well as 0.05 px studio cameras): a calibration whose
residuals are not that noise stops with :class:`CalibrationError` saying
which test failed, with its numbers (see ``CalibrationOptions.max_noise_px``,
``max_rms_ratio`` and ``max_outlier_fraction``); one whose adjustment stopped
at its iteration limit carries a warning with it, also in the rig file's
metadata. Free intrinsics that run far from their guesses (focal length,
distortion's sign, principal point) are held at the guess and the fit
redone, with a warning.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np

from calib.bundle import BundleOptions, BundleResult, _groups, bundle_adjust
from calib.camera import Camera
from calib.errors import CameraModelError
from calib.initialise import (
    initialise,
    normalise_observations,
    orient_by_reprojection,
    triangulate_normalised,
)
from calib.rig import Rig
from calib.wand import Coverage, Wand, coverage
from mocap.errors import MocapError
from mocap.options import OptionError, option, validate

__all__ = ["CalibrationError", "CalibrationOptions", "CalibrationReport", "calibrate_take",
           "calibrate_wand", "triangulate_wand"]

log = logging.getLogger(__name__)


class CalibrationError(MocapError):
    """The calibration cannot be made, or would be wrong, from the input given."""


@dataclass(frozen=True)
class CalibrationOptions:
    """Settings of :func:`calibrate_wand`.

    Attributes
    ----------
    min_frames_per_camera : int
        Frames a camera must see the whole wand in (and share with the cameras
        added before it) to be calibrated; cameras with fewer are left out
        and named.
    min_frames : int
        Frames seen whole by at least two cameras below which the whole
        calibration stops.
    bundle : BundleOptions
        Settings of the adjustment (fixed and shared intrinsics, robust loss).
    plane_warning : float
        Warn when the wand markers' spread across their thinnest direction
        (square root of the smallest over the largest eigenvalue of their
        covariance) is below this: the motion spanned nearly a plane or a line.
    plane_error : float
        Stop (rather than warn) below this spread: the calibration would be
        wrong by centimetres. 0 accepts any motion.
    wand_fit_warning : float
        Warn when the rigid wand's reprojection RMS exceeds that of freely
        triangulated markers by this factor beyond what their degrees of
        freedom explain: the wand's geometry (offsets) is not the one given.
    marginals : bool
        Compute camera-centre uncertainties.
    first_pass_frames : int
        Frames (evenly spread) of the first adjustment, which finds the
        distortion; the second adjusts every frame from there.
    k3 : {"auto", "fixed", "free"}
        The sixth-order radial term: "auto" frees it only where the data
        support it (a likelihood-ratio test on the first pass, p < 0.001);
        "fixed" keeps the initial value; "free" always adjusts it.
    adaptive_loss : bool
        Set the second pass's robust loss scale (3 sigma) and outlier
        threshold (8 sigma) from the noise sigma of the first pass's residuals
        (robust: from their median), in place of the values of ``bundle``.
    max_noise_px : float
        Stop with an error when a camera's residual noise (per axis, from the
        median residual) ends above this, px: no real detector is that noisy,
        the adjustment did not reach the images' minimum.
    max_rms_ratio : float
        Stop with an error when a camera's reprojection RMS over its inliers
        exceeds this factor times the RMS its noise predicts (``sqrt(2)``
        sigma): residuals that are not noise (a systematic misfit).
    max_outlier_fraction : float
        Stop with an error when more than this fraction of a camera's
        observations end as outliers (over 8 sigma with ``adaptive_loss``): a
        calibration that fits only part of its data, or data that are not
        the wand.
    max_focal_drift : float
        Largest relative change of a free focal length from its guess; a
        camera beyond it (or whose k1 or k2 changes sign from a guess of
        magnitude above 0.01, or whose principal point moves more than
        ``max_centre_offset`` of the image width from its guess) is held at
        its guess for those parameters and the fit redone, with a warning.
    max_centre_offset : float
        See ``max_focal_drift``; fraction of the image width.
    refit_drifting : bool
        Redo the fit with drifting intrinsics held (True) or only warn.
    max_held_noise_ratio : float
        The refit with drifting intrinsics held is kept unless its residual
        noise exceeds the free fit's by this factor: then the data determine
        those intrinsics (the guesses were wrong, not the target weak) and
        the free fit is kept, with a warning naming both noises.
    align_floor : bool
        Put the world's origin and floor at the L-frame when the take has one
        (:func:`calibrate_take`); False keeps the first camera's frame.
    floor_scale_tolerance : float
        Largest relative difference between the L-frame's measured and given
        size (:func:`calib.floor.align_to_floor`).
    floor_tol_px : float
        Correspondence tolerance of the L-frame's markers, px.
    """

    min_frames_per_camera: int = option(30, "frames a camera must see the whole wand in to be "
                                        "calibrated", ge=6)
    min_frames: int = option(50, "frames seen whole by two cameras below which calibration stops", ge=6)
    bundle: BundleOptions = field(default_factory=BundleOptions)
    plane_warning: float = option(0.15, "warn when the wand's motion spread its thinnest way is below "
                                  "this (nearly a plane)", ge=0.0)
    plane_error: float = option(0.02, "stop when that spread is below this (the calibration would be "
                                "wrong by centimetres); 0 accepts any motion", ge=0.0)
    wand_fit_warning: float = option(1.5, "warn when the rigid wand fits worse than free markers by "
                                     "this factor", gt=0.0)
    marginals: bool = option(True, "compute camera-centre uncertainties")
    warn_centre_sigma_mm: float = option(3.0, "warn when a camera centre's standard deviation (from the "
                                         "marginals) is above this, mm", gt=0.0)
    max_centre_sigma_mm: float = option(10.0, "stop when a camera centre's standard deviation is above "
                                        "this, mm: the images fit, but the wand's motion does not "
                                        "determine the camera", gt=0.0)
    first_pass_frames: int = option(400, "frames of the first adjustment (finds the distortion)", ge=6)
    k3: str = option("auto", "sixth-order radial term: 'auto' (freed where a likelihood-ratio test "
                     "supports it), 'fixed' or 'free'", choices=("auto", "fixed", "free"))
    adaptive_loss: bool = option(True, "set the second pass's robust scale and outlier threshold from "
                                 "the first pass's noise")
    max_noise_px: float = option(5.0, "stop when a camera's residual noise (per axis, robust) is above "
                                 "this, pixels", gt=0.0)
    max_rms_ratio: float = option(1.5, "stop when a camera's inlier RMS exceeds this times what its "
                                  "noise predicts", gt=1.0)
    max_outlier_fraction: float = option(0.05, "stop when more than this fraction of a camera's "
                                         "observations end as outliers (over 8 noise sigma)",
                                         gt=0.0, le=1.0)
    max_focal_drift: float = option(0.10, "largest relative drift of a free focal length from its guess "
                                    "before it is held and the fit redone", gt=0.0)
    max_centre_offset: float = option(0.10, "largest drift of a free principal point from its guess, "
                                      "fraction of the image width", gt=0.0)
    refit_drifting: bool = option(True, "redo the fit with drifting intrinsics held at their guess "
                                  "(else only warn)")
    max_held_noise_ratio: float = option(1.1, "keep the refit with drifting intrinsics held unless its "
                                         "noise exceeds the free fit's by this factor", gt=1.0)
    align_floor: bool = option(True, "put the world's origin and floor at the L-frame (when the take "
                               "has one)")
    floor_scale_tolerance: float = option(0.01, "largest relative scale disagreement of the L-frame "
                                          "with the wand", gt=0.0)
    floor_tol_px: float = option(2.0, "matching tolerance of the L-frame markers, pixels", gt=0.0)

    def __post_init__(self) -> None:
        if not isinstance(self.bundle, BundleOptions):
            raise OptionError("bundle", f"must be a BundleOptions, got {type(self.bundle).__name__}")
        validate(self)


@dataclass(eq=False)
class CalibrationReport:
    """What a calibration did and how good it is.

    Attributes
    ----------
    cameras : list of str
        Calibrated cameras (rig order).
    excluded : dict of str to str
        Cameras left out, with the reason.
    coverage : Coverage
        Of the input observations (all cameras).
    rms_px : dict of str to float
        Reprojection RMS per calibrated camera, px.
    centre_sigma_mm : dict of str to float
        Camera-centre standard deviation from the marginals, mm.
    outliers : dict of str to int
        Observations over the outlier threshold per camera (left out of the
        second adjustment).
    wand_length_mm : (float, float, int)
        Mean error and standard deviation of the distance between the end
        markers triangulated independently (not from the rigid model), mm,
        and the number of frames.
    wand_fit_ratio : float
        Rigid-wand RMS over free-marker RMS, divided by the ratio their
        degrees of freedom predict (about 1 when the wand is the one given).
    conditioning : float
        Thinnest over widest spread of the wand markers (see
        :attr:`CalibrationOptions.plane_warning`).
    frames_used : int
    iterations : int
    time_s : dict of str to float
        Seconds per stage.
    warnings : list of str
    notes : list of str
    floor : dict or None
        Filled by :func:`calibrate_take` (see :class:`calib.floor.FloorResult`).
    bundle : BundleResult or None
        The second adjustment's result.
    noise_px : dict of str to float
        Residual noise per camera, px per axis (robust, from the median
        inlier residual); the refusal thresholds are relative to it.
    held : dict of str to str
        Cameras whose drifting intrinsics were held at their guesses, and why.
    """

    cameras: list[str]
    excluded: dict[str, str]
    coverage: Coverage
    rms_px: dict[str, float] = field(default_factory=dict)
    centre_sigma_mm: dict[str, float] = field(default_factory=dict)
    outliers: dict[str, int] = field(default_factory=dict)
    wand_length_mm: tuple[float, float, int] = (np.nan, np.nan, 0)
    wand_fit_ratio: float = np.nan
    conditioning: float = np.nan
    frames_used: int = 0
    iterations: int = 0
    time_s: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    floor: dict[str, Any] | None = None
    bundle: BundleResult | None = None
    noise_px: dict[str, float] = field(default_factory=dict)
    held: dict[str, str] = field(default_factory=dict)

    def warn(self, text: str) -> None:
        """Record a warning (and log it)."""
        log.warning(text)
        self.warnings.append(text)

    def metadata(self) -> dict[str, Any]:
        """The summary written to the calibration file's ``[metadata]`` table."""
        m: dict[str, Any] = {
            "method": "wand bundle adjustment (gtsam)",
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "rms_px": {k: float(v) for k, v in self.rms_px.items()},
            "noise_px": {k: float(v) for k, v in self.noise_px.items() if np.isfinite(v)},
            "centre_sigma_mm": {k: float(v) for k, v in self.centre_sigma_mm.items()
                                if np.isfinite(v)},
            "wand_length_error_mm": float(self.wand_length_mm[0]),
            "wand_length_std_mm": float(self.wand_length_mm[1]),
            "frames_used": int(self.frames_used),
            "excluded_cameras": dict(self.excluded),
            "warnings": list(self.warnings),
        }
        if self.floor is not None:
            m["floor"] = {k: v for k, v in self.floor.items() if isinstance(v, (int, float, str))}
        return m


def triangulate_wand(observations: np.ndarray, cameras: Sequence[Camera]) -> np.ndarray:
    """Triangulate every wand marker independently (linear, undistorted rays).

    Parameters
    ----------
    observations : (n_cams, n_frames, n_markers, 2) float, px, NaN = unseen.
    cameras : sequence of Camera, calibrated.

    Returns
    -------
    (n_frames, n_markers, 3) float, metres; NaN where fewer than two views.
    """
    n_c, n_f, n_m, _ = observations.shape
    xn = normalise_observations(observations, cameras)
    R = np.stack([c.R for c in cameras])
    t = np.stack([c.t for c in cameras])
    return triangulate_normalised(R, t, xn.reshape(n_c, -1, 2)).reshape(n_f, n_m, 3)


def _validate(observations, wand: Wand, cameras) -> np.ndarray:
    obs = np.asarray(observations, dtype=np.float64)
    if obs.ndim != 4 or obs.shape[-1] != 2:
        raise CalibrationError(f"observations must have shape (n_cams, n_frames, n_markers, 2), "
                               f"got {obs.shape}")
    if obs.shape[0] != len(cameras):
        raise CalibrationError(f"observations has {obs.shape[0]} cameras but {len(cameras)} "
                               "initial cameras were given")
    if obs.shape[2] != wand.n_markers:
        raise CalibrationError(f"observations has {obs.shape[2]} markers per wand but the wand has "
                               f"{wand.n_markers} offsets {list(wand.offsets_m)}")
    for c in cameras:
        if not isinstance(c, Camera):
            raise CalibrationError(f"cameras must be calib.Camera, got {type(c).__name__}")
    return obs


def _wand_fit_ratio(obs, cams, X_free, residuals_rigid) -> float:
    """Rigid over free RMS, normalised by the ratio their degrees of freedom predict."""
    n_f, n_m = X_free.shape[:2]
    pred = np.stack([c.project(X_free.reshape(-1, 3)).reshape(n_f, n_m, 2) for c in cams])
    seen = np.all(np.isfinite(obs), axis=-1)
    free_ok = seen & np.isfinite(pred[..., 0])
    nv = free_ok.sum(axis=0)  # views per marker
    good = nv >= 3
    if not good.any():
        return np.nan
    r_free = np.linalg.norm(obs - pred, axis=-1)[:, good]
    ss_free = np.nansum(r_free ** 2)
    dof_free = np.sum(2 * nv[good] - 3)
    frames = good.all(axis=1)
    r_rigid = np.linalg.norm(residuals_rigid, axis=-1)[:, frames]
    ss_rigid = np.nansum(r_rigid ** 2)
    dof_rigid = np.sum(2 * seen[:, frames].sum(axis=(0, 2)) - 5)
    if dof_free <= 0 or dof_rigid <= 0:
        return np.nan
    return float(np.sqrt((ss_rigid / dof_rigid) / (ss_free / dof_free)))


def _choose_k3(obs, wand: Wand, res: BundleResult, bundle_opt: BundleOptions,
               report: CalibrationReport):
    """Free k3 when a likelihood-ratio test on the first pass says the lenses need it."""
    from scipy.stats import chi2

    free = replace(bundle_opt, fixed=tuple(n for n in bundle_opt.fixed if n != "k3"))
    try:
        res_k3 = _adjust(obs, wand, res.cameras, res.world_from_wand, free, "first pass with k3 free",
                         marginals=False)
    except CalibrationError as e:  # k3 ran away: the data do not support freeing it
        report.notes.append(f"k3 held at its initial value: freeing it diverged ({e})")
        return bundle_opt, res
    n_groups = int(_groups(res.cameras, bundle_opt.share).max() + 1)
    n_res = int(np.isfinite(res_k3.residuals_px).sum())
    n_par = 6 * len(res.cameras) + 5 * int(np.isfinite(res.world_from_wand[:, 0, 0]).sum()) + (
        9 - len(free.fixed)) * n_groups
    var = 2 * res_k3.final_cost / max(n_res - n_par, 1)  # noise variance per residual, px^2
    stat = 2 * max(res.final_cost - res_k3.final_cost, 0.0) / max(var, 1e-300)
    p = float(chi2.sf(stat, n_groups))
    if p < 1e-3:
        report.notes.append(f"k3 adjusted: the likelihood-ratio test on the first pass gives "
                            f"p = {p:.2g} ({n_groups} degrees of freedom)")
        return free, res_k3
    report.notes.append(f"k3 held at its initial value: freeing it is not supported by the data "
                        f"(likelihood-ratio test p = {p:.2g})")
    return bundle_opt, res


def _noise_sigma(r: np.ndarray) -> float:
    """Noise per axis, px, from 2D residual norms: their median over that of a Rayleigh law (1.1774)."""
    r = r[np.isfinite(r)]
    return float(np.median(r) / 1.1774) if r.size else np.nan


def _fit_noise(res: BundleResult) -> float:
    """Residual noise of an adjustment, px per axis, robust (gross outliers left out)."""
    r = np.linalg.norm(res.residuals_px, axis=-1)
    r = r[np.isfinite(r)]
    return _noise_sigma(r[r <= 8 * _noise_sigma(r)])


def _check_convergence(report: CalibrationReport, res: BundleResult, first_converged: bool,
                       obs: np.ndarray, offsets: np.ndarray, bundle_opt: BundleOptions,
                       opt: CalibrationOptions) -> None:
    """Stop, or warn, when the adjusted model does not fit the images to their noise.

    ``obs`` are all the observations (oriented; the first pass's outliers
    included). Per camera, against the adjusted model: the residual noise
    sigma (robust, per axis), the inlier RMS against the ``sqrt(2)`` sigma
    the noise predicts, and the fraction over the outlier threshold (itself
    8 sigma with ``adaptive_loss``). Raises :class:`CalibrationError` naming
    each failed test, its number and its limit, and whether the adjustment
    converged; warns when Levenberg-Marquardt stopped at its iteration limit.
    Fills ``report.noise_px``.
    """
    from calib.bundle import wand_residuals

    names = [c.name for c in res.cameras]
    r = np.linalg.norm(wand_residuals(obs, offsets, res.cameras, res.world_from_wand), axis=-1)
    fin = np.isfinite(r)
    n_obs = fin.sum(axis=(1, 2))
    out = fin & (np.where(fin, r, 0.0) > bundle_opt.outlier_px)
    n_out = out.sum(axis=(1, 2))
    inl = fin & ~out
    sigma = np.array([_noise_sigma(r[i][inl[i]]) for i in range(len(names))])
    rms_in = np.array([np.sqrt(np.mean(r[i][inl[i]] ** 2)) if inl[i].any() else np.nan
                       for i in range(len(names))])
    ratio = rms_in / (np.sqrt(2.0) * sigma)
    frac = n_out / np.maximum(n_obs, 1)
    report.noise_px = dict(zip(names, map(float, sigma)))
    rms_all = float(np.sqrt(np.mean(r[fin] ** 2))) if fin.any() else np.nan
    worst = int(np.nanargmax(rms_in)) if np.isfinite(rms_in).any() else 0
    summary = (f"final reprojection RMS {rms_all:.3g} px over all {int(n_obs.sum())} observations "
               f"(inliers: largest {rms_in[worst]:.3g} px, {names[worst]}; noise "
               f"{np.nanmedian(sigma):.3g} px per axis), "
               f"{100 * n_out.sum() / max(n_obs.sum(), 1):.2f}% of them over {bundle_opt.outlier_px:.3g} px")
    failed = []
    for i, n in enumerate(names):
        why = []
        if not sigma[i] <= opt.max_noise_px:
            why.append(f"residual noise {sigma[i]:.3g} px per axis (limit max_noise_px "
                       f"{opt.max_noise_px:g})")
        if not ratio[i] <= opt.max_rms_ratio:
            why.append(f"inlier RMS {rms_in[i]:.3g} px, {ratio[i]:.2f} times the {np.sqrt(2) * sigma[i]:.3g} "
                       f"px its noise predicts (limit max_rms_ratio {opt.max_rms_ratio:g})")
        if frac[i] > opt.max_outlier_fraction:
            why.append(f"{100 * frac[i]:.1f}% of its {int(n_obs[i])} observations over "
                       f"{bundle_opt.outlier_px:.3g} px (limit max_outlier_fraction "
                       f"{100 * opt.max_outlier_fraction:g}%)")
        if why:
            failed.append(f"{n}: " + ", ".join(why))
    converged = res.converged and first_converged
    if failed:
        state = ("the adjustment converged" if converged else
                 f"the adjustment stopped at its iteration limit ({bundle_opt.max_iterations})")
        raise CalibrationError(
            f"the calibration does not fit its images ({state}): {summary}; " + "; ".join(failed)
            + " (check the focal-length guesses, the wand offsets and the detections)")
    if not converged:
        which = "second" if not res.converged else "first"
        report.warn(f"the bundle adjustment's {which} pass stopped at its iteration limit "
                    f"({bundle_opt.max_iterations}) before converging: {summary}")


def _check_determined(report: CalibrationReport, opt: CalibrationOptions) -> None:
    """Stop, or warn, when the marginals say a camera's centre is poorly determined.

    A fit can reproduce its images to the noise and still leave a camera
    free to slide: a short, flat or narrow wand motion constrains depth and
    focal length together only weakly. The marginals' centre standard
    deviations say so (on simulated takes they match the centres' true
    errors within a factor of about 1.5): above ``max_centre_sigma_mm`` the
    calibration is refused, above ``warn_centre_sigma_mm`` it carries a
    warning; each names the cameras and their numbers.
    """
    sig = {k: v for k, v in report.centre_sigma_mm.items() if np.isfinite(v)}
    if not sig:
        return
    listed = ", ".join(f"{k} {v:.1f} mm" for k, v in sorted(sig.items(), key=lambda kv: -kv[1]))
    worst = max(sig.values())
    hint = ("wave the wand through more of the volume, in every direction, for longer (the motion "
            "spans " + (f"{report.conditioning:.2f}" if np.isfinite(report.conditioning) else "?")
            + " of its widest in its thinnest direction)")
    if worst > opt.max_centre_sigma_mm:
        raise CalibrationError(f"the camera centres are poorly determined: standard deviations {listed} "
                               f"(limit max_centre_sigma_mm {opt.max_centre_sigma_mm:g}) although the "
                               f"images fit to their noise: {hint}")
    if worst > opt.warn_centre_sigma_mm:
        report.warn(f"camera centres determined only to {listed} (warning above warn_centre_sigma_mm "
                    f"{opt.warn_centre_sigma_mm:g}): {hint}")


def _adjust(obs, wand: Wand, cams, T, bundle_opt: BundleOptions, stage: str, **kw) -> BundleResult:
    """:func:`bundle_adjust`, a camera model that runs away turned into a :class:`CalibrationError`.

    :class:`calib.Camera` refuses implausible values (e.g. ``|p1| > 1``): an
    adjustment that diverges raises that from inside; the error names the
    stage, the camera and the parameter.
    """
    try:
        return bundle_adjust(obs, wand.offsets, cams, T, bundle_opt, **kw)
    except CameraModelError as e:
        raise CalibrationError(
            f"the bundle adjustment's {stage} diverged: {e}; the data do not determine the free "
            "intrinsics (a short or narrow wand motion): wave the wand through more of the volume, "
            "or hold or share intrinsics (bundle.fixed, bundle.share)") from None


def _drifting(guess: Sequence[Camera], fitted: Sequence[Camera], bundle_opt: BundleOptions,
              opt: CalibrationOptions) -> dict[str, tuple[tuple[str, ...], str]]:
    """Free intrinsics that ran far from their guesses, per camera: ``{name: (params, why)}``.

    Focal length beyond ``opt.max_focal_drift`` (relative), k1 or k2 changed
    in sign from a guess of magnitude above 0.01, a principal point moved
    more than ``opt.max_centre_offset`` of the image width.
    """
    held = set(bundle_opt.fixed)
    out = {}
    for g, f in zip(guess, fitted):
        if g.name in bundle_opt.fixed_cameras:
            continue
        params, why = [], []
        for k, name in ((0, "fx"), (1, "fy")):
            d = f.K[k, k] / g.K[k, k] - 1
            if name not in held and abs(d) > opt.max_focal_drift:
                params.append(name)
                why.append(f"{name} {g.K[k, k]:.1f} -> {f.K[k, k]:.1f} px ({100 * d:+.1f}%)")
        for k, name in ((0, "k1"), (1, "k2")):
            if name not in held and abs(g.dist[k]) > 0.01 and np.sign(f.dist[k]) != np.sign(g.dist[k]):
                params.append(name)
                why.append(f"{name} {g.dist[k]:+.4g} -> {f.dist[k]:+.4g} (sign flipped)")
        moved = np.hypot(*(f.K[:2, 2] - g.K[:2, 2]))
        if not {"cx", "cy"} & held and moved > opt.max_centre_offset * g.size[0]:
            params += ["cx", "cy"]
            why.append(f"principal point moved {moved:.0f} px")
        if params:
            out[g.name] = (tuple(params), ", ".join(why))
    return out


def _iterations(say: Callable[[str], None], label: str) -> Callable[[int, float], None]:
    """A bundle adjustment's per-iteration report, as a line for ``say``."""
    def report(k: int, cost: float) -> None:
        say(f"bundle adjustment, {label}: iteration {k}, cost {cost:.6g} px^2")
    return report


def calibrate_wand(observations: np.ndarray, wand: Wand | Sequence[float], cameras: Sequence[Camera],
                   options: CalibrationOptions | None = None,
                   progress: Callable[[str], None] | None = None) -> tuple[Rig, CalibrationReport]:
    """Calibrate cameras from wand observations: intrinsics and poses.

    The world frame of the result is the first calibrated camera's, scaled
    in metres by the wand (use :func:`calib.floor.align_to_floor` for the
    floor's frame).

    Parameters
    ----------
    observations : (n_cams, n_frames, n_markers, 2) float
        Wand markers in each image, px, in wand order (for a symmetric wand
        each image's order may be reversed), NaN where unseen.
    wand : Wand or (n_markers,) float
        The wand, or its marker offsets in metres.
    cameras : sequence of Camera
        Initial cameras: intrinsic guesses (focal length, principal point,
        distortion); extrinsics ignored.
    options : CalibrationOptions, optional
    progress : callable, optional
        Called with a short text as each stage starts.

    Returns
    -------
    rig : Rig
        The calibrated cameras (those that could be calibrated).
    report : CalibrationReport

    Raises
    ------
    CalibrationError
        For inconsistent input, fewer than two calibratable cameras, too few
        frames, wand motion confined to a plane or a line, an
        initialisation that fails, or an adjustment that does not converge
        to the images to their noise, or diverges (the failed test and its
        numbers named; see ``max_noise_px``, ``max_rms_ratio`` and
        ``max_outlier_fraction``).
    calib.wand.WandError
        For invalid wand offsets.
    """
    opt = options or CalibrationOptions()
    wand = Wand.of(wand)
    obs = _validate(observations, wand, cameras)
    say = progress or (lambda text: None)
    names = [c.name for c in cameras]
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    cov = coverage(obs, [c.size for c in cameras], names)
    report = CalibrationReport(cameras=[], excluded={}, coverage=cov)
    keep = []
    for i, n in enumerate(names):
        if cov.frames_whole[i] < opt.min_frames_per_camera:
            report.excluded[n] = (f"sees the whole wand in {cov.frames_whole[i]} frames "
                                  f"(needs {opt.min_frames_per_camera})")
        else:
            keep.append(i)
    if len(keep) < 2:
        raise CalibrationError(
            "fewer than two cameras see the wand often enough to calibrate: "
            + "; ".join(f"{k} {v}" for k, v in report.excluded.items()))
    whole = np.all(np.isfinite(obs[keep]), axis=(2, 3)).sum(axis=0)
    n_usable = int((whole >= 2).sum())
    if n_usable < opt.min_frames:
        raise CalibrationError(f"too few wand frames: {n_usable} frames are seen whole by two or "
                               f"more cameras (needs {opt.min_frames})")
    for n, why in report.excluded.items():
        report.warn(f"camera {n} is not calibrated: it {why}")

    say(f"initialising {len(keep)} cameras from {n_usable} frames")
    sub = [cameras[i] for i in keep]
    try:
        ini = initialise(obs[keep], wand.offsets, sub, min_frames=opt.min_frames_per_camera)
    except ValueError as e:
        raise CalibrationError(f"initialisation failed: {e}") from None
    report.notes.extend(ini.notes)
    for j in ini.unregistered:
        report.excluded[sub[j].name] = "could not be added by PnP (too few frames shared with the others)"
        report.warn(f"camera {sub[j].name} is not calibrated: {report.excluded[sub[j].name]}")
    reg = [j for j in range(len(sub)) if ini.cameras[j] is not None]
    if len(reg) < 2:
        raise CalibrationError("fewer than two cameras could be initialised")
    cams = [ini.cameras[j] for j in reg]
    obs_r = ini.observations[reg]
    T = ini.world_from_wand
    times["initialise"] = time.perf_counter() - t0

    # conditioning of the wand motion
    from calib.bundle import wand_markers

    Xw = wand_markers(wand.offsets, T).reshape(-1, 3)
    Xw = Xw[np.all(np.isfinite(Xw), axis=1)]
    ev = np.sort(np.linalg.eigvalsh(np.cov(Xw.T)))
    report.conditioning = float(np.sqrt(max(ev[0], 0.0) / ev[-1]))
    if report.conditioning < opt.plane_warning:
        shape = "a line" if np.sqrt(max(ev[1], 0.0) / ev[-1]) < opt.plane_warning else "a plane"
        text = (f"the wand motion spans nearly {shape}: its thinnest spread is "
                f"{report.conditioning:.4f} of its widest")
        if report.conditioning < opt.plane_error:
            raise CalibrationError(f"{text} (below {opt.plane_error}): the calibration would be "
                                   "poorly determined; wave the wand through the whole volume")
        report.warn(f"{text} (warning below {opt.plane_warning}); intrinsics and depth may be "
                    "poorly determined")

    if wand.symmetric:
        obs_r = orient_by_reprojection(obs_r, wand.offsets, cams, T)
    t1 = time.perf_counter()
    say(f"bundle adjustment: {len(cams)} cameras, {int(np.isfinite(T[:, 0, 0]).sum())} frames")
    known = np.flatnonzero(np.isfinite(T[:, 0, 0]))
    first = np.zeros(len(T), bool)
    first[known[np.linspace(0, len(known) - 1, min(len(known), opt.first_pass_frames)).astype(int)]] = True
    obs_first = np.where(first[None, :, None, None], obs_r, np.nan)
    T_first = np.where(first[:, None, None], T, np.nan)
    res = _adjust(obs_first, wand, cams, T_first, opt.bundle, "first pass", marginals=False,
                  progress=_iterations(say, "first pass"))
    bundle_opt = opt.bundle
    drift = _drifting(cams, res.cameras, bundle_opt, opt)
    if drift:
        text = "; ".join(f"{n}: {why}" for n, (_, why) in drift.items())
        if opt.refit_drifting:
            held_opt = replace(bundle_opt, fixed_by_camera=bundle_opt.fixed_by_camera + tuple(
                (n, params) for n, (params, _) in drift.items()))
            res_held = _adjust(obs_first, wand, cams, T_first, held_opt, "first pass (drifting "
                               "intrinsics held)", marginals=False,
                               progress=_iterations(say, "first pass, again"))
            s_free, s_held = _fit_noise(res), _fit_noise(res_held)
            noises = (f"residual noise {s_held:.3g} px per axis held, {s_free:.3g} px free, "
                      f"limit max_held_noise_ratio {opt.max_held_noise_ratio:g}")
            if s_held <= opt.max_held_noise_ratio * s_free:
                report.held = {n: why for n, (_, why) in drift.items()}
                bundle_opt, res = held_opt, res_held
                report.warn(f"free intrinsics ran far from their guesses on this target ({text}): the "
                            f"fit was redone with them held at the guesses, which fits as well ({noises}"
                            "): the target does not determine them (give better guesses, or a longer, "
                            "wider wand motion)")
            else:
                report.warn(f"free intrinsics ran far from their guesses ({text}); held at the guesses "
                            f"they do not fit the images ({noises}): the data determine them, they are "
                            "kept free (check the guesses)")
        else:
            report.warn(f"free intrinsics ran far from their guesses on this target ({text}): they are "
                        "probably wrong (refit_drifting is off)")
    first_converged = res.converged
    if opt.k3 == "free" and "k3" in bundle_opt.fixed:
        bundle_opt = replace(bundle_opt, fixed=tuple(n for n in bundle_opt.fixed if n != "k3"))
    elif opt.k3 == "auto" and "k3" in bundle_opt.fixed:
        bundle_opt, res = _choose_k3(obs_first, wand, res, bundle_opt, report)
    if opt.adaptive_loss:  # the robust scale and outlier threshold from the first pass's noise
        sigma = _fit_noise(res)
        bundle_opt = replace(bundle_opt, loss_scale_px=max(3 * sigma, 1e-3),
                             outlier_px=max(8 * sigma, 1e-3))
        report.notes.append(f"noise of the first pass {sigma:.4f} px per axis: robust loss scale "
                            f"{bundle_opt.loss_scale_px:.4f} px, outliers over "
                            f"{bundle_opt.outlier_px:.4f} px")
    # second pass, every frame: wand poses from the adjusted cameras, views reordered by them,
    # the first pass's outliers left out
    from calib.initialise import fit_wand_poses

    T2, _ = fit_wand_poses(triangulate_wand(obs_r, res.cameras), wand.offsets)
    T2 = np.where(np.isfinite(T2), T2, T)
    T2[first] = res.world_from_wand[first]
    obs2 = orient_by_reprojection(obs_r, wand.offsets, res.cameras, T2) if wand.symmetric else obs_r
    obs_all = obs2
    with np.errstate(invalid="ignore"):
        first_out = np.linalg.norm(res.residuals_px, axis=-1) > max(bundle_opt.outlier_px,
                                                                    opt.bundle.outlier_px)
    obs2 = np.where(first_out[..., None], np.nan, obs2)
    say("bundle adjustment: second pass")
    res = _adjust(obs2, wand, res.cameras, T2, bundle_opt, "second pass", marginals=opt.marginals,
                  progress=_iterations(say, "second pass"))
    times["bundle"] = time.perf_counter() - t1
    report.bundle = res
    report.notes.extend(res.notes)
    report.iterations = res.iterations
    report.frames_used = int(np.isfinite(res.world_from_wand[:, 0, 0]).sum())
    cam_names = [c.name for c in res.cameras]
    report.cameras = cam_names
    obs2 = np.where(res.outliers[..., None], np.nan, obs2)
    n_out = np.isfinite(obs_r[..., 0]).sum(axis=(1, 2)) - np.isfinite(obs2[..., 0]).sum(axis=(1, 2))
    report.rms_px = dict(zip(cam_names, map(float, res.rms_px)))
    report.centre_sigma_mm = dict(zip(cam_names, map(float, res.centre_sigma_mm)))
    report.outliers = dict(zip(cam_names, map(int, n_out)))
    if n_out.sum():
        report.notes.append(f"{int(n_out.sum())} observations over {bundle_opt.outlier_px:.3g} px are "
                            "outliers (down-weighted by the robust loss, left out of the statistics)")
    _check_convergence(report, res, first_converged, obs_all, wand.offsets, bundle_opt, opt)
    _check_determined(report, opt)

    X = triangulate_wand(obs2, res.cameras)
    L = np.linalg.norm(X[:, -1] - X[:, 0], axis=1)
    L = L[np.isfinite(L)]
    err = 1e3 * (L - wand.length_m)
    report.wand_length_mm = (float(err.mean()), float(err.std(ddof=1)), int(len(L)))
    report.wand_fit_ratio = _wand_fit_ratio(obs2, res.cameras, X,
                                           np.where(res.outliers[..., None], np.nan, res.residuals_px))
    if report.wand_fit_ratio > opt.wand_fit_warning:
        report.warn(f"the wand's geometry does not fit the images: the rigid wand's residuals are "
                    f"{report.wand_fit_ratio:.2f} times those of freely triangulated markers "
                    f"(expected about 1): check the wand offsets {list(wand.offsets_m)} m")
    times["total"] = time.perf_counter() - t0
    report.time_s = times
    rig = Rig(tuple(res.cameras), metadata=report.metadata())
    return rig, report


def calibrate_take(detections, wand: Wand | Sequence[float], cameras: Sequence[Camera], *,
                   wand_frames: Sequence[int] | None = None, lframe=None,
                   lframe_frames: Sequence[int] | None = None,
                   options: CalibrationOptions | None = None, require_floor: bool = True,
                   progress: Callable[[str], None] | None = None) -> tuple[Rig, CalibrationReport]:
    """Calibrate from a take's raw detections: find the wand, calibrate, then set the floor.

    Parameters
    ----------
    detections : pandas.DataFrame
        The take's detections (columns ``frame``, ``camera``, ``x``, ``y``, px).
    wand : Wand or (n_markers,) float
    cameras : sequence of Camera
        Initial cameras (intrinsic guesses, extrinsics ignored), named as in
        the detections' ``camera`` column.
    wand_frames : sequence of int, optional
        Frames of the wand (default: every frame not in ``lframe_frames``).
    lframe : calib.floor.LFrame, optional
    lframe_frames : sequence of int, optional
        Static frames of the L-frame (the wand out of the volume).
    options : CalibrationOptions, optional
    require_floor : bool
        Without an L-frame, stop (True, default) or keep the first camera's
        frame with a warning (False).
    progress : callable, optional
        Called with a short text as each stage starts.

    Returns
    -------
    rig : Rig
        In the floor's frame (origin at the L-frame's corner, z up).
    report : CalibrationReport

    Raises
    ------
    CalibrationError, calib.floor.FloorError
    """
    from calib.floor import align_to_floor
    from calib.wand import wand_observations

    say = progress or (lambda text: None)
    wand = Wand.of(wand)
    names = [c.name for c in cameras]
    for col in ("frame", "camera", "x", "y"):
        if col not in detections.columns:
            raise CalibrationError(f"detections have no {col!r} column")
    lset = set(int(f) for f in (lframe_frames or ()))
    if wand_frames is None:
        wand_frames = sorted(set(int(f) for f in detections["frame"].unique()) - lset)
    opts = options if options is not None else CalibrationOptions()
    if not opts.align_floor:
        lframe, lset = None, set()
    if (lframe is None or not lset) and require_floor and opts.align_floor:
        raise CalibrationError("no L-frame (or no L-frame frames) given: the floor and origin "
                               "cannot be set (allow the first camera's frame explicitly to go on)")
    say(f"finding the wand in {len(wand_frames)} frames x {len(names)} cameras")
    t0 = time.perf_counter()
    det = detections[detections["frame"].isin(list(wand_frames))]
    obs, counts, _ = wand_observations(det, wand, cameras=names, frames=list(wand_frames))
    t_find = time.perf_counter() - t0
    rig, report = calibrate_wand(obs, wand, cameras, options, progress)
    report.time_s = {"find wand": t_find, **report.time_s}
    report.notes.append("wand found per camera (images found / ambiguous / none): " + ", ".join(
        f"{n} {int(r.found)}/{int(r.ambiguous)}/{int(r.none)}" for n, r in counts.iterrows()))
    if lframe is None or not lset:
        report.warn("no L-frame used: the world frame is the first camera's, not the floor's")
        return rig, report
    say(f"finding the L-frame in {len(lset)} frames")
    lf = detections[detections["frame"].isin(sorted(lset))]
    frames_blobs = []
    for _, g in lf.groupby("frame"):
        frames_blobs.append([g.loc[g["camera"] == c.name, ["x", "y"]].to_numpy(float) for c in rig])
    rig_f, floor = align_to_floor(rig, frames_blobs, lframe, scale_tolerance=opts.floor_scale_tolerance,
                                  tol_px=opts.floor_tol_px)
    report.time_s["total"] = time.perf_counter() - t0
    for w in floor.warnings:
        report.warn(w)
    report.floor = floor.summary()
    return Rig(rig_f.cameras, metadata=report.metadata()), report
