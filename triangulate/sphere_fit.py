"""Taped markers located in 3D by fitting the sphere's image in every view at once.

A marker with tape over part of its surface images as a crescent whose
shape depends on where the camera stands: a 2D estimator of one view sees
only its crescent, and its centre is biased by the unknown edge (the
two-hypothesis fits of :mod:`detect.occlusion` reach 0.05 px typical, 0.2 px
in the tail, on the studio's half-taped bar: ten times their Cramér-Rao
bound). Across the views, though, the unknowns are few and shared: the
sphere's centre ``X`` (world, 3), the axis ``a`` of its hidden cap (world, 2
angles), and per view a brightness and a background. :func:`fit_taped_spheres`
fits exactly that model to the pixels of all the views of a point:

- each view's window (the blob's, from :meth:`detect.regions.Blobs.patches`)
  is sampled by ``supersample x supersample`` rays a pixel, undistorted
  through the camera model (so lens distortion is honoured);
- each ray is cast against the sphere (radius ``R`` known): it hits at
  ``t = d.C - sqrt(disc)``, ``disc = (d.C)^2 - |C|^2 + R^2``; the surface
  there is lit with brightness ``(sqrt(disc) / R) ** limb_exponent``
  (retroreflection: the light source sits at the lens) unless it lies on the
  cap ``n . a > cap_cos`` (0: a hemisphere), whose edge is anti-aliased over
  one ray cell;
- the rays' light is blurred by a Gaussian point-spread function and
  integrated over each pixel exactly (two small matrix products a view, as
  the renderer of :mod:`datasets.render` does);
- each view's brightness and background enter linearly and are solved in
  closed form for any ``(X, a)`` (variable projection): the nonlinear fit
  has five parameters whatever the number of views, solved by
  Levenberg-Marquardt (:func:`scipy.optimize.least_squares`) from the first
  triangulation and the best of a set of cap axes spread over the sphere.

The centre found is the sphere's centre, not an image centre: the
perspective eccentricity is part of the model. The model is that of tape,
a cap of the sphere itself; a marker hidden by something in front of it
(a limb, another marker) is not a sphere with a cap, and fitting it so moves
its point away (on the walking take: from 0.05 to 0.6 mm): select only the
taped markers' points there. The cost is that of a
ray-cast renderer in the loop: tens of milliseconds a point, a step for the
few taped markers of a take (the cross-ratio bar's centre markers), not for
every marker of a frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from calib import Rig
from detect.core import detect_blobs
from mocap.spots import pixel_gaussian
from triangulate.correspond import Reconstruction, blob_ids, blob_rows
from triangulate.linear import TriangulationInputError, rig_arrays
from triangulate.views import RigArrays, undistort_normalized_fast

__all__ = ["SphereFit", "SphereView", "fit_sphere_views", "fit_taped_spheres", "sphere_views"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class SphereView:
    """One camera's window onto one marker, ready for the model.

    Attributes
    ----------
    cam : int
        Camera index in the rig.
    values : (S, S) float, DN
        The window's pixels.
    use : (S, S) bool
        Pixels the fit uses (in the image, unsaturated, not another blob's).
    rays : (Ny, Nx, 3) float
        Unit directions, camera frame, of the sub-pixel rays of the window
        and its margin (or of the square where the sphere's image can be).
    by, bx : (S, Ny), (S, Nx) float
        Share of a ray cell's light that the blur puts in each window row
        and column (over the cells per pixel squared).
    focal_px : float
        The camera's mean focal length.
    """

    cam: int
    values: np.ndarray
    use: np.ndarray
    rays: np.ndarray
    by: np.ndarray
    bx: np.ndarray
    focal_px: float


@dataclass(frozen=True)
class SphereFit:
    """Result of :func:`fit_sphere_views`.

    Attributes
    ----------
    point : (3,) float, m
        Sphere centre, world frame.
    axis : (3,) float
        Unit axis of the hidden cap, world frame; NaN if the whole sphere fitted better.
    rms_dn : float
        RMS residual over the pixels used, DN.
    n_views : int
        Views fitted.
    success : bool
        The optimiser converged and the point moved less than ``max_move_m``.
    """

    point: np.ndarray
    axis: np.ndarray
    rms_dn: float
    n_views: int
    success: bool


def _blur_matrix(n_pix: int, margin: int, ss: int, sigma: float) -> np.ndarray:
    """(n_pix, (n_pix + 2 margin) ss): share of each cell's blurred light falling in each pixel."""
    pix = np.arange(n_pix, dtype=np.float64)[:, None]
    cell = -margin - 0.5 + (np.arange((n_pix + 2 * margin) * ss) + 0.5)[None, :] / ss
    if sigma <= 1e-6:
        w = ((cell >= pix - 0.5) & (cell < pix + 0.5)).astype(np.float64)
    else:
        w = pixel_gaussian(pix, cell, sigma)
    return w / ss


def sphere_views(cams: RigArrays, cam: int, values: np.ndarray, use: np.ndarray, x0: int, y0: int,
                 supersample: int = 5, psf_sigma_px: float = 0.6,
                 around: tuple[float, float, float] | None = None) -> SphereView:
    """Prepare one window for the model: its sub-pixel rays and blur matrices.

    Parameters
    ----------
    cams : RigArrays
    cam : int
        Camera index.
    values, use : (S, S) float, bool
        The window's pixels (DN) and which to fit.
    x0, y0 : int
        Image column and row of the window's top-left pixel.
    supersample : int
        Rays per pixel along each axis.
    psf_sigma_px : float
        Standard deviation of the lens blur, px.
    around : (x, y, r) float, optional
        Where the sphere's image can be (its centre and a reach, px): only
        the rays of that square are cast (light starts nowhere else; the
        blur still spreads it over the whole window). A marker of a few
        pixels lights a tenth of its window's rays.

    Returns
    -------
    SphereView
    """
    S = values.shape[0]
    ss = int(supersample)
    margin = int(np.ceil(3.0 * psf_sigma_px)) + 1
    n_f = (S + 2 * margin) * ss
    sub = -margin - 0.5 + (np.arange(n_f) + 0.5) / ss  # window px of the cells
    cols = rows = np.arange(n_f)
    if around is not None:
        cx, cy, reach = around
        cols = np.flatnonzero(np.abs(x0 + sub - cx) <= reach)
        rows = np.flatnonzero(np.abs(y0 + sub - cy) <= reach)
        if not (len(cols) and len(rows)):
            cols = rows = np.arange(n_f)
    gx, gy = np.meshgrid(x0 + sub[cols], y0 + sub[rows])
    K = cams.K[cam]
    xd = np.stack([(gx - K[0, 2]) / K[0, 0], (gy - K[1, 2]) / K[1, 1]], axis=-1).reshape(-1, 2)
    nrm = undistort_normalized_fast(xd, cams.dist[:, cam, 0])
    d = np.concatenate([nrm, np.ones((len(nrm), 1))], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = _blur_matrix(S, margin, ss, psf_sigma_px)
    return SphereView(cam=int(cam), values=np.asarray(values, np.float64), use=np.asarray(use, bool),
                      rays=d.reshape(len(rows), len(cols), 3), by=b[:, rows], bx=b[:, cols],
                      focal_px=float(cams.focal[cam]))


def _gradient(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.gradient`` of a 2-D array (central differences, one-sided at the edges), in a few slices."""
    gy, gx = np.empty_like(g), np.empty_like(g)
    gx[:, 1:-1] = 0.5 * (g[:, 2:] - g[:, :-2])
    gx[:, 0], gx[:, -1] = g[:, 1] - g[:, 0], g[:, -1] - g[:, -2]
    gy[1:-1] = 0.5 * (g[2:] - g[:-2])
    gy[0], gy[-1] = g[1] - g[0], g[-1] - g[-2]
    return gy, gx


def _shape(view: SphereView, C: np.ndarray, R: float, a: np.ndarray, cap_cos: float,
           limb_exponent: float) -> np.ndarray:
    """The unit-brightness image (S, S) of a sphere at camera-frame ``C`` with cap axis ``a`` hidden."""
    d = view.rays
    b = d @ C
    disc = b * b - (C @ C - R * R)
    root = np.sqrt(np.maximum(disc, 0.0))
    light = np.minimum(root / R, 1.0)
    if limb_exponent != 1.0:
        light = light**limb_exponent
    if not a.any() or cap_cos >= 1.0:  # nothing hidden
        return view.by @ light @ view.bx.T
    # The cap: n . a > cap_cos, with n = (t d - C) / R the normal where the ray meets the sphere
    # (or, for rays that miss, where it passes closest: continuous across the limb).
    g = ((b - root) * (d @ a) - C @ a) / R - cap_cos
    gy_, gx_ = _gradient(g)
    slope = np.sqrt(gx_ * gx_ + gy_ * gy_)
    with np.errstate(divide="ignore", invalid="ignore"):
        lit = np.clip(0.5 - g / slope, 0.0, 1.0)
    lit = np.where(slope > 0, lit, (g <= 0).astype(np.float64))
    return view.by @ (light * lit) @ view.bx.T


def _axis(angles: np.ndarray) -> np.ndarray:
    th, ph = angles
    return np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def _linear_fit(s: np.ndarray, y: np.ndarray):
    """Brightness and background ``y ~ A s + b`` by least squares; None if degenerate."""
    n, sx, sxx = len(s), s.sum(), s @ s
    sy, sxy = y.sum(), s @ y
    det = n * sxx - sx * sx
    if det <= 1e-12 * max(n * sxx, 1e-300):
        return None
    A = (n * sxy - sx * sy) / det
    return A, (sy - A * sx) / n


def _residuals(views, cams: RigArrays, X: np.ndarray, a: np.ndarray, R: float, cap_cos: float,
               limb_exponent: float) -> np.ndarray:
    """Residuals of every view's used pixels after its best brightness and background, DN."""
    out = []
    for v in views:
        C = cams.R[v.cam] @ X + cams.t[v.cam]
        s = _shape(v, C, R, cams.R[v.cam] @ a, cap_cos, limb_exponent)[v.use]
        y = v.values[v.use]
        ab = _linear_fit(s, y)
        out.append(y - y.mean() if ab is None else y - ab[0] * s - ab[1])
    return np.concatenate(out) if out else np.zeros(0)


def _fibonacci_axes(n: int) -> np.ndarray:
    """(n, 2) polar and azimuth angles of points spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    return np.column_stack([np.arccos(1.0 - 2.0 * i / n), np.pi * (1.0 + 5**0.5) * i % (2 * np.pi)])


def fit_sphere_views(cams: RigArrays, views: list[SphereView], start: np.ndarray, radius_m: float,
                     cap_cos: float = 0.0, limb_exponent: float = 1.0, n_axes: int = 48,
                     max_move_m: float = 0.005, also_bare: bool = True) -> SphereFit:
    """Fit one sphere with a hidden cap to its views.

    Parameters
    ----------
    cams : RigArrays
    views : list of SphereView
        At least two.
    start : (3,) float, m
        First estimate of the centre (the triangulated point).
    radius_m : float
        Sphere radius.
    cap_cos : float
        The hidden cap is ``n . a > cap_cos`` (0: a hemisphere, as half-taped markers).
    limb_exponent : float
        Brightness ``cos(theta) ** limb_exponent`` of the lit surface.
    n_axes : int
        Cap axes tried at ``start`` before the fit (spread over the sphere).
    max_move_m : float
        A fit that moves the point further than this from ``start`` fails.
    also_bare : bool
        Also fit the whole sphere, nothing hidden, and keep it where it fits
        better (``axis`` is then NaN); the model that explains the views ten
        times better at ``start`` is fitted alone.

    Returns
    -------
    SphereFit
    """
    X0 = np.asarray(start, np.float64)
    if len(views) < 2 or not np.all(np.isfinite(X0)):
        return SphereFit(X0, np.full(3, np.nan), np.nan, len(views), False)
    R = float(radius_m)

    def cost(dx_mm, angles):
        return _residuals(views, cams, X0 + 1e-3 * dx_mm, _axis(angles), R, cap_cos, limb_exponent)

    tried = _fibonacci_axes(int(n_axes))
    costs = [float(np.sum(cost(np.zeros(3), ang) ** 2)) for ang in tried]
    ang0 = tried[int(np.argmin(costs))]
    bare = lambda p: _residuals(views, cams, X0 + 1e-3 * p, np.zeros(3), R, 1.0, limb_exponent)  # noqa: E731
    # Where one model explains the views ten times better at the first estimate only it is fitted:
    # a taped marker's crescents against a whole sphere differ by hundreds of times there (and no
    # cap can hide half of a marker from cameras all round it: an untaped one is bare).
    c_bare = float(np.sum(bare(np.zeros(3)) ** 2)) if also_bare else np.inf
    res = axis = None
    if c_bare > 0.1 * min(costs):  # unless the whole sphere is ten times better at the start
        res = least_squares(lambda p: cost(p[:3], p[3:]), np.r_[0.0, 0.0, 0.0, ang0], method="lm",
                            diff_step=1e-4, x_scale=np.r_[0.01, 0.01, 0.01, 0.1, 0.1], max_nfev=400)
        axis = _axis(res.x[3:])
    if c_bare < 10.0 * min(costs):  # unless a cap is ten times better at the start
        fit_bare = least_squares(bare, np.zeros(3), method="lm", diff_step=1e-4, x_scale=np.full(3, 0.01),
                                 max_nfev=200)
        if res is None or fit_bare.cost < res.cost:
            res, axis = fit_bare, np.full(3, np.nan)
    X = X0 + 1e-3 * res.x[:3]
    moved = float(np.linalg.norm(X - X0))
    ok = bool(res.success) and moved <= max_move_m
    rms = float(np.sqrt(np.mean(res.fun**2))) if len(res.fun) else np.nan
    return SphereFit(point=X, axis=axis, rms_dn=rms, n_views=len(views), success=ok)


def _candidate_views(rig: Rig, detections: pd.DataFrame, used: np.ndarray, groups: dict,
                     point_frame: np.ndarray, proj: np.ndarray, reach_px: float = 1.0) -> np.ndarray:
    """The blob of every camera at each point's projection: (n_points, n_cams) row positions, -1 none.

    The blobs the point was triangulated from (``used``, row positions), and in
    the other cameras the blob with a centre (either hypothesis) within
    ``reach_px`` of the projection that no other point uses and that does not
    look like two merged markers: the views the robust steps dropped as
    inconsistent are the partly hidden ones, which the model explains.
    ``proj`` (n_cams, n_points, 2) px: the points' projections.
    """
    used = used.copy()
    taken = np.zeros(len(detections) + 1, bool)
    taken[used[used >= 0]] = True
    if "merged" in detections:
        taken[:-1] |= detections["merged"].to_numpy(bool)
    xy = detections[["x", "y"]].to_numpy(np.float64)
    xy_alt = detections[["x_alt", "y_alt"]].to_numpy(np.float64) if "x_alt" in detections else xy
    for ci, name in enumerate(rig.names):
        for p in np.flatnonzero(used[:, ci] < 0):
            idx = groups.get((int(point_frame[p]), name))
            if idx is None or not np.isfinite(proj[ci, p]).all():
                continue
            d = np.fmin(np.hypot(*(xy[idx] - proj[ci, p]).T), np.hypot(*(xy_alt[idx] - proj[ci, p]).T))
            d = np.where(np.isfinite(d) & ~taken[idx], d, np.inf)
            k = int(np.argmin(d))
            if d[k] <= reach_px:
                used[p, ci] = idx[k]
                taken[idx[k]] = True
    return used


def _used_rows(rig: Rig, reconstruction: Reconstruction, ids: np.ndarray) -> np.ndarray:
    """Row positions in the detections of the blobs each point used: (n_points, n_cams) int, -1 none."""
    view_ids, _ = reconstruction.view_matrix(rig.names)
    used = np.full(view_ids.shape, -1, np.int64)
    seen = view_ids >= 0
    used[seen] = blob_rows(ids, view_ids[seen])
    return used


def _blob_of_row(blobs, x: float, y: float, area: int, peak: float, reach_px: float = 3.0) -> int:
    """The blob (index in ``blobs``) a detections row describes; -1 none.

    The blob of the row's ``area`` and ``peak`` whose box is nearest the row's
    centre, within ``reach_px`` of the box: an occluded blob's centre (the
    hidden marker's) may lie outside its visible pixels' box.
    """
    if not (np.isfinite(x) and np.isfinite(y)):
        return -1
    b = blobs.bbox
    dx = np.maximum(np.maximum(b[:, 0] - x, x - b[:, 2]), 0.0)
    dy = np.maximum(np.maximum(b[:, 1] - y, y - b[:, 3]), 0.0)
    d = np.hypot(dx, dy)
    same = (blobs.area == area) & (np.isnan(peak) | (blobs.peak == peak)) & (d <= reach_px)
    hit = np.flatnonzero(same)
    return int(hit[np.argmin(d[hit])]) if len(hit) else -1


def fit_taped_spheres(rig: Rig, images: Callable[[str, int], np.ndarray], detections: pd.DataFrame,
                      reconstruction: Reconstruction, radius_m: float, *, select: np.ndarray | None = None,
                      cap_cos: float = 0.0, supersample: int = 5, psf_sigma_px: float = 0.6,
                      limb_exponent: float = 1.0, pad: int = 3, threshold: str | float | None = None,
                      connectivity: int = 8, min_area: int = 1, max_area: int | None = None,
                      max_blobs: int | None = None) -> pd.DataFrame:
    """Move taped markers' points to the centre of the sphere that best explains all their views.

    Parameters
    ----------
    rig : Rig
    images : callable
        ``images(camera, frame)`` -> the (H, W) uint8 / uint16 image the
        detections came from (``SimulatedTake.image`` has this signature).
    detections : DataFrame
        The detections table the points were made from (``blob_id``, ``x``,
        ``y``, ``area``, ``threshold``, ``occluded``; any row order): each
        view's blob is found again in its image at the detection's threshold,
        by its centre and area.
    reconstruction : Reconstruction
        :func:`triangulate.reconstruct` of ``detections`` (its points and
        observations).
    radius_m : float
        Marker radius, m.
    select : (n_points,) bool, optional
        Points to fit; default those with a blob the detector judged occluded
        among their views. Their views: the blobs they were triangulated
        from, and in the other cameras a blob at their projection (the
        robust steps drop partly hidden views, which the model explains).
    cap_cos, limb_exponent
        The model (see :func:`fit_sphere_views`).
    supersample, psf_sigma_px, pad
        Rays per pixel per axis, the lens blur (px), the window margin (px).
    threshold : str or float, optional
        The threshold the detection used (a method such as ``"noise"``, or a
        level in DN): each view's image is thresholded again so, and its blob
        found by centre and area. Default: each row's own ``threshold`` level
        (exact for a threshold that is one level per image).
    connectivity, min_area, max_area, max_blobs
        As the detection was made.

    Returns
    -------
    DataFrame
        A copy of the points with ``x, y, z`` of the fitted points replaced
        and two columns added: ``sphere_fit`` (bool, the point was fitted
        and the fit converged) and ``fit_rms_dn`` (float, NaN where not fitted).

    Raises
    ------
    TriangulationInputError
        For a non-positive radius, observations that do not belong to the
        detections, or a ``select`` of the wrong length.
    """
    if not (np.isscalar(radius_m) and radius_m > 0):
        raise TriangulationInputError(f"radius_m must be a positive number, got {radius_m!r}")
    points = reconstruction.points
    out = points.copy()
    out["sphere_fit"] = False
    out["fit_rms_dn"] = np.nan
    if not len(points):
        return out
    if select is not None:
        select = np.asarray(select, bool)
        if select.shape != (len(points),):
            raise TriangulationInputError(f"select must be of shape ({len(points)},), got {select.shape}")
    missing = [c for c in ("frame", "camera", "x", "y", "area", "threshold") if c not in detections.columns]
    if missing:
        raise TriangulationInputError(f"detections lack column(s) {missing} (the detector's table)")
    cams = rig_arrays(rig)
    ids = blob_ids(detections)
    frame = detections["frame"].to_numpy(np.int64)
    camera = detections["camera"].to_numpy(object)
    det_xy = detections[["x", "y"]].to_numpy(np.float64)
    det_area = detections["area"].to_numpy(np.int64)
    det_peak = (detections["peak"].to_numpy(np.float64) if "peak" in detections
                else np.full(len(detections), np.nan))
    det_level = detections["threshold"].to_numpy(np.float64)
    # Each image's rows (positions in the table), found once: (frame, camera) -> positions.
    groups = pd.DataFrame({"frame": frame, "camera": camera}).groupby(["frame", "camera"], sort=False).indices
    xyz = out[["x", "y", "z"]].to_numpy(float).copy()
    proj = rig.project(xyz)  # (n_cams, n_points, 2) px
    point_frame = points["frame"].to_numpy(np.int64)
    used = _used_rows(rig, reconstruction, ids)
    rows = _candidate_views(rig, detections, used, groups, point_frame, proj)
    occ = detections["occluded"].to_numpy(bool) if "occluded" in detections else np.zeros(len(ids), bool)
    if select is None:
        select = ((rows >= 0) & occ[np.maximum(rows, 0)]).any(axis=1)
    blob_cache: dict = {}  # the blobs of the images of the current frame (points come frame by frame)
    # Where each sphere's image can be: its projection, and its radius plus 1.5 px (the fit moves it less).
    dist = np.linalg.norm(xyz[None] - cams.centers[:, None], axis=2)  # (n_cams, n_points) m
    reach = cams.focal[:, None] * radius_m / dist + 1.5
    n_fit = 0
    for p in np.flatnonzero(select):
        if blob_cache and next(iter(blob_cache))[0][0] != point_frame[p]:
            blob_cache.clear()
        views = []
        for ci, r in enumerate(rows[p]):
            if r < 0:
                continue
            level = float(det_level[r]) if threshold is None else threshold
            key = ((int(frame[r]), camera[r]), level)
            if key not in blob_cache:
                kw = {} if max_blobs is None else {"max_blobs": max_blobs}
                blob_cache[key] = detect_blobs(images(key[0][1], key[0][0]), threshold=level,
                                               connectivity=connectivity, min_area=min_area,
                                               max_area=max_area, **kw)
            blobs = blob_cache[key]
            k = _blob_of_row(blobs, *det_xy[r], int(det_area[r]), float(det_peak[r]))
            if k < 0:
                log.warning("fit_taped_spheres: blob %d (camera %s, frame %d) not found again in its image",
                            int(ids[r]), key[0][1], key[0][0])
                continue
            win = blobs.patches(pad=pad, index=np.array([k]))
            sat = float(np.iinfo(blobs.image.dtype).max)
            values = win.values[0]
            use = ~win.others[0] & np.isfinite(values) & (values < sat)
            views.append(sphere_views(cams, ci, np.nan_to_num(values), use, int(win.x0[0]), int(win.y0[0]),
                                      supersample, psf_sigma_px, around=(*proj[ci, p], reach[ci, p])))
        fit = fit_sphere_views(cams, views, xyz[p], radius_m, cap_cos, limb_exponent)
        if fit.success:
            xyz[p] = fit.point
            out.iloc[p, out.columns.get_loc("sphere_fit")] = True
            out.iloc[p, out.columns.get_loc("fit_rms_dn")] = fit.rms_dn
            n_fit += 1
    out[["x", "y", "z"]] = xyz
    log.info("fit_taped_spheres: %d of %d selected points fitted", n_fit, int(select.sum()))
    return out
