"""Ray-cast images of retroreflective marker spheres.

Only a region of interest (ROI) around each marker's silhouette is rendered.
Every ROI pixel is sampled by ``samples x samples`` rays through sub-pixel
positions; lens distortion is honoured by undistorting each pixel centre
exactly (Newton) and mapping the sub-pixel offsets through the local inverse
Jacobian of the distortion (error below 1e-6 px for a mild lens, see the
tests). Each ray is intersected with the marker sphere, the other markers and
the occluders; rays that reach the marker's surface first and do not land on
tape return light with a brightness ``cos(theta) ** limb_exponent``, ``theta``
the angle between the surface normal and the ray (the LED ring sits at the
lens, so lighting and viewing directions coincide). Exposure falls with the
square of the distance (see :class:`datasets.sensor.Sensor`). The pixel values
are blurred by a Gaussian point-spread function, then read out by the sensor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd

from calib.camera import Camera, _distortion_jacobian
from datasets.geometry import SceneFrame, segment_distances, sphere_hit_distance
from datasets.sensor import Sensor
from datasets.silhouette import silhouette_boundary, silhouette_ellipse

__all__ = ["Optics", "Extras", "ViewSignal", "render_signal", "render_view", "TRUTH2D_COLUMNS"]

TRUTH2D_COLUMNS = [
    "frame", "camera", "marker", "kind", "x_proj", "y_proj", "x_ellipse", "y_ellipse",
    "x_light", "y_light", "semi_major_px", "semi_minor_px", "angle_deg", "depth_m", "visible_fraction",
    "taped_fraction", "blocked_fraction", "occluded", "at_border", "peak_e", "peak_dn",
    "saturated",
]
"""Columns of the 2D truth, one row per marker (or glint) per view:

- ``frame``, ``camera``, ``marker`` (id; -1 for a glint), ``kind`` ("marker" or "spurious");
- ``x_proj, y_proj``: projection of the sphere's centre, px (what 3D needs);
- ``x_ellipse, y_ellipse``: centre of the whole silhouette ellipse, computed in
  ideal pixels and then distorted, px (what a perfect fit to the unoccluded
  disc finds; radially outward of the projection under perspective);
- ``x_light, y_light``: centroid of the marker's own light before blur, over
  the ray sub-samples, px (the limit of a perfect grey-level centroid; moves
  with tape and occlusion, NaN when nothing is lit);
- ``semi_major_px, semi_minor_px, angle_deg``: the silhouette ellipse;
- ``depth_m``: depth of the centre in the camera frame;
- ``visible_fraction``, ``taped_fraction``, ``blocked_fraction``: shares of the
  silhouette's rays that are lit, land on tape, or are hidden by an occluder or
  another marker; ``occluded`` is true when any ray is not lit;
- ``at_border``: the silhouette reaches the image border;
- ``peak_e``, ``peak_dn``: brightest expected pixel after blur, electrons and
  DN (unclipped); ``saturated``: ``peak_dn`` at or above full scale.
"""


_NEGLIGIBLE_E = 1e-3


@dataclass(frozen=True)
class Optics:
    """Lens-side rendering settings.

    Parameters
    ----------
    samples : int
        Rays per pixel along each axis (``samples**2`` rays a pixel).
    psf_sigma_px : float
        Standard deviation of the Gaussian point-spread function, px; 0 = no blur.
    limb_exponent : float
        Brightness ``cos(theta) ** limb_exponent``; 1 is Lambertian, 0 uniform.
    """

    samples: int = 4
    psf_sigma_px: float = 0.6
    limb_exponent: float = 1.0

    def __post_init__(self) -> None:
        if int(self.samples) != self.samples or self.samples < 1:
            raise ValueError(f"Optics.samples must be a positive integer, got {self.samples}")
        if not (self.psf_sigma_px >= 0 and np.isfinite(self.psf_sigma_px)):
            raise ValueError(f"Optics.psf_sigma_px must be >= 0, got {self.psf_sigma_px}")
        if not (self.limb_exponent >= 0 and np.isfinite(self.limb_exponent)):
            raise ValueError(f"Optics.limb_exponent must be >= 0, got {self.limb_exponent}")

    @property
    def pad_px(self) -> int:
        """Margin added around each silhouette so the blur stays inside the ROI."""
        return int(np.ceil(4.0 * self.psf_sigma_px)) + 1


@dataclass(frozen=True)
class Extras:
    """Light that is not a marker.

    Parameters
    ----------
    spurious_per_view : float
        Mean number of small spurious reflections (glints) per image (Poisson).
    spurious_sigma_px : (float, float)
        Range of their Gaussian widths, px.
    spurious_peak_fraction : (float, float)
        Range of their peak signal as a fraction of the full well.
    clutter_patches : int
        Faint, diffuse static patches per camera (ambient infrared).
    clutter_sigma_px : (float, float)
        Range of their Gaussian widths, px.
    clutter_peak_e : (float, float)
        Range of their peaks, electrons.
    seed : int
        Seed of the static clutter (per camera, combined with the camera name).
    """

    spurious_per_view: float = 0.0
    spurious_sigma_px: tuple[float, float] = (0.5, 1.2)
    spurious_peak_fraction: tuple[float, float] = (0.3, 1.0)
    clutter_patches: int = 0
    clutter_sigma_px: tuple[float, float] = (4.0, 12.0)
    clutter_peak_e: tuple[float, float] = (50.0, 300.0)
    seed: int = 0


@dataclass(frozen=True, eq=False)
class ViewSignal:
    """Expected signal (electrons, before noise) of one view, kept sparse.

    Attributes
    ----------
    shape : (int, int)
        Image ``(height, width)``.
    flat_index : (P,) int64
        Flat pixel indices ``row * width + col``; a pixel may appear more than
        once (overlapping ROIs), its values then add.
    electrons : (P,) float64
        Expected signal electrons, blurred.
    truth : pandas.DataFrame
        One row per rendered marker or glint, columns :data:`TRUTH2D_COLUMNS`
        except ``frame`` and ``camera``.
    """

    shape: tuple[int, int]
    flat_index: np.ndarray
    electrons: np.ndarray
    truth: pd.DataFrame = field(repr=False)

    def dense(self) -> np.ndarray:
        """The expected signal as a (height, width) float64 image, electrons."""
        h, w = self.shape
        return np.bincount(self.flat_index, weights=self.electrons, minlength=h * w).reshape(h, w)


# ---------------------------------------------------------------------- ROI geometry
def _rois(camera: Camera, centers_cam: np.ndarray, radius: np.ndarray, pad: int):
    """Pixel bounding boxes (x0, y0, x1, y1 inclusive) of visible silhouettes, and which."""
    w, h = camera.size
    dist = np.linalg.norm(centers_cam, axis=1)
    with np.errstate(invalid="ignore"):
        sin_b = radius / dist
        u_z = centers_cam[:, 2] / dist
        # The whole cone in front of the camera plane (with margin), finite rows only.
        ok = np.isfinite(dist) & (dist > radius * 1.001) & (u_z > sin_b + 0.02)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx, np.zeros((0, 4), dtype=np.int64)
    bnd = silhouette_boundary(centers_cam[idx], radius[idx], n_points=24)
    m = len(idx)
    px = camera.normalized_to_pixels(bnd.reshape(-1, 2)).reshape(m, -1, 2)
    # Distortion far outside the field of view can fold; drop markers far off-image.
    lo = np.nanmin(px, axis=1)
    hi = np.nanmax(px, axis=1)
    x0 = np.floor(lo[:, 0]).astype(np.int64) - pad
    y0 = np.floor(lo[:, 1]).astype(np.int64) - pad
    x1 = np.ceil(hi[:, 0]).astype(np.int64) + pad
    y1 = np.ceil(hi[:, 1]).astype(np.int64) + pad
    inside = (x1 >= 0) & (y1 >= 0) & (x0 <= w - 1) & (y0 <= h - 1)
    big = (hi - lo).max(axis=1) < max(w, h)  # guard against folded distortion
    keep = inside & big & np.all(np.isfinite(px), axis=(1, 2))
    box = np.stack([x0, y0, x1, y1], axis=1)[keep]
    return idx[keep], box


def _subpixel_normalized(camera: Camera, px: np.ndarray, py: np.ndarray, n: int,
                         centres: np.ndarray | None = None):
    """Undistorted normalised coordinates of the n x n sub-samples of each pixel.

    Each pixel centre is undistorted exactly (Newton); the sub-pixel offsets
    are mapped through the inverse Jacobian of the distortion at that centre.

    Returns
    -------
    xs : (P, n*n, 2) float
        Undistorted normalised coordinates.
    jac : (4, P) float
        ``(J00, J01, J10, J11)`` of the map from distorted to ideal pixels at
        each pixel centre (the identity without distortion).

    ``centres``, if given, are the pixel centres already undistorted, (P, 2).
    """
    K = camera.K
    fx, fy = K[0, 0], K[1, 1]
    o = (np.arange(n) + 0.5) / n - 0.5
    ox, oy = np.meshgrid(o, o)
    dxd = ox.ravel() / fx  # offsets in distorted normalised units
    dyd = oy.ravel() / fy
    if centres is None:
        centres = camera.pixels_to_normalized(np.stack([px, py], axis=1).astype(np.float64))
    if not np.any(camera.dist):
        one, zero = np.ones(len(px)), np.zeros(len(px))
        xs = centres[:, None, :] + np.stack([dxd, dyd], axis=-1)[None, :, :]
        return xs, np.stack([one, zero, zero, one])
    a, b, c, d = _distortion_jacobian(centres[:, 0], centres[:, 1], camera.dist)
    det = a * d - b * c
    # Inverse Jacobian applied to the distorted offsets.
    ux = (d[:, None] * dxd[None, :] - b[:, None] * dyd[None, :]) / det[:, None]
    uy = (-c[:, None] * dxd[None, :] + a[:, None] * dyd[None, :]) / det[:, None]
    xs = np.stack([centres[:, 0:1] + ux, centres[:, 1:2] + uy], axis=-1)
    return xs, np.stack([d / det, -b / det * fx / fy, -c / det * fy / fx, a / det])


def _cell_coverage(dist: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fraction of a ray's sub-cell inside an edge at signed distance ``dist`` (px, + inside).

    The cell is a parallelogram whose extents along the edge normal are ``a``
    and ``b`` (px); the covered fraction is the distribution function of the
    sum of two uniform variables of those widths (a trapezoid), exact for a
    straight edge.
    """
    A = np.maximum(a, b)
    B = np.maximum(np.minimum(a, b), 1e-12)
    lo, mid = (A + B) / 2, (A - B) / 2
    s = np.clip(dist, -lo, lo)
    ramp_lo = (s + lo) ** 2 / (2 * A * B)
    ramp_hi = 1 - (lo - s) ** 2 / (2 * A * B)
    linear = (s + A / 2) / A
    return np.where(s <= -mid, ramp_lo, np.where(s >= mid, ramp_hi, linear))


def _gaussian_patch(x0: float, y0: float, sigma: float, peak: float, half: int):
    """Pixel-integrated 2D Gaussian spot: (flat pixel x, y arrays, values)."""
    from scipy.special import ndtr

    cx, cy = int(round(x0)), int(round(y0))
    xs = np.arange(cx - half, cx + half + 1)
    ys = np.arange(cy - half, cy + half + 1)
    gx = ndtr((xs + 0.5 - x0) / sigma) - ndtr((xs - 0.5 - x0) / sigma)
    gy = ndtr((ys + 0.5 - y0) / sigma) - ndtr((ys - 0.5 - y0) / sigma)
    vals = peak * 2 * np.pi * sigma**2 * np.outer(gy, gx)
    X, Y = np.meshgrid(xs, ys)
    return X.ravel(), Y.ravel(), vals.ravel()


@dataclass(frozen=True, eq=False)
class _Cast:
    """Per-pixel result of ray casting the cast boxes of ``m`` markers."""

    mi: np.ndarray         # (P,) int: marker (row in the rendered subset) of each box pixel
    starts: np.ndarray     # (m + 1,) int: ranges of each marker's box pixels
    shade_sum: np.ndarray  # (P,) float: sum over a box pixel's rays of cover * lit * shading
    n_hit: np.ndarray      # (m,) rays meeting the sphere (silhouette area, in rays)
    n_lit: np.ndarray      # (m,) of those, lit (visible, untaped)
    n_tape: np.ndarray     # (m,) of those, on tape
    n_block: np.ndarray    # (m,) of those, behind another marker or an occluder
    lit_xy: np.ndarray     # (m, 2) px: light-weighted centroid of the lit rays (NaN if none)


def _cast(camera: Camera, frame: SceneFrame, idx: np.ndarray, Cc: np.ndarray, R: np.ndarray,
          box: np.ndarray, n: int, limb_exponent: float) -> _Cast:
    m = len(idx)
    mi_box, px, py, box_starts = _box_pixels(box)
    # Drop the pixels that lie wholly outside their silhouette: the first-order
    # distance to the rim never overstates the distance outside, and a pixel's
    # cells reach at most ~0.75 px from its centre.
    centres = camera.pixels_to_normalized(np.stack([px, py], axis=1).astype(np.float64))
    conic = silhouette_ellipse(camera.K, Cc, R).conic
    keep = np.flatnonzero(_rim_distance(camera, centres, conic[mi_box]) > -1.0)
    mi, px, py, centres = mi_box[keep], px[keep], py[keep], centres[keep]
    starts = np.searchsorted(mi, np.arange(m + 1))

    xs, jac = _subpixel_normalized(camera, px, py, n, centres)  # (P, S, 2)
    inv = 1.0 / np.sqrt(xs[..., 0] ** 2 + xs[..., 1] ** 2 + 1.0)
    dx, dy, dz = xs[..., 0] * inv, xs[..., 1] * inv, inv  # unit rays, camera frame, (P, S)
    cx, cy, cz = (Cc[mi, k][:, None] for k in range(3))
    b = dx * cx + dy * cy + dz * cz
    disc = b * b - (cx * cx + cy * cy + cz * cz - (R[mi] ** 2)[:, None])
    # Each ray stands for a 1/n x 1/n px cell: the share of that cell inside the
    # silhouette (an exact conic in ideal pixels) replaces a 0/1 hit at the rim.
    cover = _silhouette_coverage(camera, xs, jac, conic[mi], n)
    hit = cover > 0
    t = np.where(hit, b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    blocked = np.zeros_like(hit)

    def rays(i):
        sl = slice(starts[i], starts[i + 1])
        return sl, np.stack([dx[sl].ravel(), dy[sl].ravel(), dz[sl].ravel()], axis=1)

    # Other markers in front: pairs of overlapping boxes (a loop over pairs, not pixels).
    if m > 1:
        ov = ((box[:, None, 0] <= box[None, :, 2]) & (box[None, :, 0] <= box[:, None, 2])
              & (box[:, None, 1] <= box[None, :, 3]) & (box[None, :, 1] <= box[:, None, 3]))
        np.fill_diagonal(ov, False)
        for i, j in zip(*np.nonzero(ov)):
            sl, dd = rays(i)
            tj = sphere_hit_distance(np.zeros(3), dd, Cc[j], R[j]).reshape(t[sl].shape)
            blocked[sl] |= tj < t[sl]
    # Occluders: only the lit-able rays of markers whose sight line passes within
    # reach of the occluder's bounding capsule (the marker's rays stay within R of it).
    if frame.occluders and m:
        cam_c = camera.center
        centres_w = frame.positions[idx]
        caps = [occ.bounding_capsule() for occ in frame.occluders]
        near = segment_distances(np.broadcast_to(cam_c, centres_w.shape), centres_w,
                                 np.array([c[0] for c in caps]), np.array([c[1] for c in caps]))
        reach = np.array([c[2] for c in caps])[None, :] + 1.01 * R[:, None] + 1e-9
        for k, occ in enumerate(frame.occluders):
            cand = np.flatnonzero(near[:, k] <= reach[:, k])
            if len(cand) == 0:
                continue
            rows = _rows_of(cand, starts)
            sub = hit[rows]
            if not sub.any():
                continue
            pr, ps = np.nonzero(sub)
            rr = rows[pr]
            dd = np.stack([dx[rr, ps], dy[rr, ps], dz[rr, ps]], axis=1)
            to = occ.hit_distance(cam_c, dd @ camera.R)
            blocked[rr, ps] |= to < t[rr, ps]

    tt = np.where(hit, t, 0.0)
    nx, ny, nz = dx * tt - cx, dy * tt - cy, dz * tt - cz
    # Unit normals; for rim cells whose ray just misses, at the ray's closest point.
    rinv = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-300)
    nx, ny, nz = nx * rinv, ny * rinv, nz * rinv
    axis_c = frame.tape_axis[idx] @ camera.R.T  # tape axes in the camera frame
    has_tape = np.any(axis_c != 0, axis=1)
    taped = np.zeros_like(hit)
    if np.any(has_tape):
        ax, ay, az = (axis_c[mi, k][:, None] for k in range(3))
        taped = hit & has_tape[mi][:, None] & (
            nx * ax + ny * ay + nz * az > frame.tape_cos[idx][mi][:, None])
    lit = hit & ~blocked & ~taped
    if limb_exponent:
        cos_theta = np.clip(-(nx * dx + ny * dy + nz * dz), 0.0, 1.0)
        shade = np.where(lit, cover * cos_theta**limb_exponent, 0.0)
    else:
        shade = np.where(lit, cover, 0.0)

    def per_marker(mask):
        return np.bincount(mi, weights=np.where(mask, cover, 0.0).sum(axis=1), minlength=m)

    # First moments of the light over the sub-sample positions (distorted pixels).
    o = (np.arange(n) + 0.5) / n - 0.5
    ox, oy = (g.ravel() for g in np.meshgrid(o, o))
    shade_sum = shade.sum(axis=1)
    w_tot = np.bincount(mi, weights=shade_sum, minlength=m)
    mx = np.bincount(mi, weights=px * shade_sum + shade @ ox, minlength=m)
    my = np.bincount(mi, weights=py * shade_sum + shade @ oy, minlength=m)
    with np.errstate(invalid="ignore", divide="ignore"):
        lit_xy = np.stack([mx / w_tot, my / w_tot], axis=1)

    box_shade = np.zeros(len(mi_box))
    box_shade[keep] = shade_sum
    return _Cast(mi=mi_box, starts=box_starts, shade_sum=box_shade, n_hit=per_marker(hit),
                 lit_xy=lit_xy,
                 n_lit=per_marker(lit), n_tape=per_marker(taped),
                 n_block=per_marker(hit & blocked & ~taped))


def _box_pixels(box: np.ndarray):
    """Flat pixel coordinates of a list of inclusive boxes, row-major within each box.

    Returns ``(marker index, x, y, starts)``: (P,), (P,), (P,) int and (m + 1,) int.
    """
    bw = box[:, 2] - box[:, 0] + 1
    bh = box[:, 3] - box[:, 1] + 1
    npix = bw * bh
    starts = np.concatenate([[0], np.cumsum(npix)])
    mi = np.repeat(np.arange(len(box)), npix)
    local = np.arange(starts[-1]) - starts[mi]
    return mi, box[mi, 0] + local % bw[mi], box[mi, 1] + local // bw[mi], starts


def _rows_of(markers: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Pixel rows (indices into the cast arrays) of the given markers, concatenated."""
    lengths = starts[markers + 1] - starts[markers]
    first = np.repeat(starts[markers] - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return first + np.arange(lengths.sum())


def _rim_distance(camera: Camera, xy: np.ndarray, Q: np.ndarray, grad: bool = False):
    """First-order signed distance (ideal px, + inside) of points to silhouette conics.

    Parameters
    ----------
    xy : (P, ...) float, undistorted normalised coordinates (last axis 2).
    Q : (P, 3, 3) float, each point's conic in ideal pixels (negative inside).
    grad : bool
        Also return the unit outward normal ``(ex, ey)``.
    """
    K = camera.K
    u = K[0, 0] * xy[..., 0] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    shape = (len(Q),) + (1,) * (u.ndim - 1)
    q00, q01, q02 = (Q[:, 0, k].reshape(shape) for k in range(3))
    q11, q12, q22 = Q[:, 1, 1].reshape(shape), Q[:, 1, 2].reshape(shape), Q[:, 2, 2].reshape(shape)
    gx = 2 * (q00 * u + q01 * v + q02)
    gy = 2 * (q01 * u + q11 * v + q12)
    q = u * (q00 * u + 2 * q01 * v + 2 * q02) + v * (q11 * v + 2 * q12) + q22
    gn = np.maximum(np.hypot(gx, gy), 1e-300)
    if grad:
        return -q / gn, gx / gn, gy / gn
    return -q / gn


def _silhouette_coverage(camera: Camera, xs: np.ndarray, jac: np.ndarray, Q: np.ndarray,
                         n: int) -> np.ndarray:
    """Share of each ray's sub-cell inside its marker's silhouette, (P, S) float in [0, 1]."""
    dist, ex, ey = _rim_distance(camera, xs, Q, grad=True)
    j00, j01, j10, j11 = (j[:, None] for j in jac)
    h = 1.0 / n
    # Cell extents along the normal: the cell is J times a square of side h.
    a = h * np.abs(j00 * ex + j10 * ey)
    b = h * np.abs(j01 * ex + j11 * ey)
    return _cell_coverage(dist, a, b)


def _blur(box: np.ndarray, values: np.ndarray, starts: np.ndarray, optics: Optics,
          size: tuple[int, int]):
    """Blur each marker's cast box into a box padded for the PSF, clipped to the image.

    Returns flat x and y (P,) int arrays and a list of per-marker value arrays.
    """
    w, h = size
    pad = optics.pad_px if optics.psf_sigma_px > 0 else 0
    big_box = np.clip(box + [-pad, -pad, pad, pad], 0, [w - 1, h - 1, w - 1, h - 1])
    _, px, py, _ = _box_pixels(big_box)
    vs = []
    for i in range(len(box)):
        x0, y0, x1, y1 = box[i]
        bx0, by0, bx1, by1 = big_box[i]
        big = np.zeros((by1 - by0 + 1, bx1 - bx0 + 1))
        big[y0 - by0:y1 - by0 + 1, x0 - bx0:x1 - bx0 + 1] = (
            values[starts[i]:starts[i + 1]].reshape(y1 - y0 + 1, x1 - x0 + 1))
        if pad:
            big = cv2.GaussianBlur(big, (0, 0), optics.psf_sigma_px,
                                   borderType=cv2.BORDER_CONSTANT)
        vs.append(big.ravel())
    return px, py, vs


# ---------------------------------------------------------------------- main render
def render_signal(camera: Camera, frame: SceneFrame, optics: Optics = Optics(),
                  sensor: Sensor = Sensor(), extras: Extras | None = None,
                  rng: np.random.Generator | None = None) -> ViewSignal:
    """Ray-cast the expected (noise-free) signal of one camera's view.

    Parameters
    ----------
    camera : Camera
    frame : SceneFrame
        Markers, tape and occluders at this instant.
    optics : Optics
    sensor : Sensor
        Only its exposure (``marker_peak_e`` at ``reference_distance_m``) is used here.
    extras : Extras, optional
        Spurious reflections (drawn with ``rng``) and static clutter.
    rng : numpy.random.Generator, optional
        Needed only when ``extras.spurious_per_view > 0``.

    Returns
    -------
    ViewSignal
    """
    w, h = camera.size
    n = int(optics.samples)
    Cc_all = camera.to_camera(frame.positions) if frame.n_markers else np.zeros((0, 3))
    idx, box = _rois(camera, Cc_all, frame.radius_m, 1)
    at_border = (box[:, 0] < 0) | (box[:, 1] < 0) | (box[:, 2] > w - 1) | (box[:, 3] > h - 1)
    box = np.clip(box, 0, [w - 1, h - 1, w - 1, h - 1])
    m = len(idx)
    Cc = Cc_all[idx]
    R = frame.radius_m[idx]
    cast = _cast(camera, frame, idx, Cc, R, box, n, optics.limb_exponent)
    dist = np.linalg.norm(Cc, axis=1)
    values = cast.shade_sum / n**2 * sensor.peak_e_at(dist)[cast.mi]
    with np.errstate(invalid="ignore", divide="ignore"):
        vis = cast.n_lit / cast.n_hit
        tape_frac = cast.n_tape / cast.n_hit
        block_frac = cast.n_block / cast.n_hit

    px, py, values = _blur(box, values, cast.starts, optics, (w, h))
    starts = np.concatenate([[0], np.cumsum([len(v) for v in values])])
    values = np.concatenate(values) if m else np.zeros(0)
    peak_sig = np.array([values[starts[i]:starts[i + 1]].max(initial=0.0) for i in range(m)])

    ell = silhouette_ellipse(camera.K, Cc, R) if m else None
    proj = camera.project(frame.positions[idx]) if m else np.zeros((0, 2))
    if m:
        K = camera.K
        ideal = ell.center
        nrm = np.stack([(ideal[:, 0] - K[0, 2]) / K[0, 0], (ideal[:, 1] - K[1, 2]) / K[1, 1]], 1)
        ell_px = camera.normalized_to_pixels(nrm)
    else:
        ell_px = np.zeros((0, 2))
    truth = {
        "marker": frame.marker_ids[idx],
        "kind": np.full(m, "marker", dtype=object),
        "x_proj": proj[:, 0], "y_proj": proj[:, 1],
        "x_ellipse": ell_px[:, 0], "y_ellipse": ell_px[:, 1],
        "x_light": cast.lit_xy[:, 0], "y_light": cast.lit_xy[:, 1],
        "semi_major_px": ell.semi_axes[:, 0] if m else np.zeros(0),
        "semi_minor_px": ell.semi_axes[:, 1] if m else np.zeros(0),
        "angle_deg": np.degrees(ell.angle_rad) if m else np.zeros(0),
        "depth_m": Cc[:, 2],
        "visible_fraction": vis, "taped_fraction": tape_frac, "blocked_fraction": block_frac,
        "occluded": cast.n_lit < cast.n_hit * (1 - 1e-9), "at_border": at_border,
        "peak_e": peak_sig,
    }
    flat = [py * w + px]
    vals = [values]
    if extras is not None:
        fx, vx, trows = _extras_signal(camera, sensor, extras, rng)
        flat.append(fx)
        vals.append(vx)
        if trows is not None:
            truth = {k: np.concatenate([np.asarray(v), np.asarray(trows[k])]) for k, v in truth.items()}
    df = pd.DataFrame(truth)
    df["peak_dn"] = sensor.expected_dn(df["peak_e"].to_numpy())
    df["saturated"] = df["peak_dn"] >= sensor.max_dn
    return ViewSignal(shape=(h, w), flat_index=np.concatenate(flat).astype(np.int64),
                      electrons=np.concatenate(vals), truth=df)


def _extras_signal(camera: Camera, sensor: Sensor, extras: Extras, rng):
    """Static clutter and random glints: flat indices, electrons, glint truth rows."""
    w, h = camera.size
    xs, ys, vs = [], [], []
    seed = np.random.SeedSequence([extras.seed, *camera.name.encode()])
    crng = np.random.default_rng(seed)
    for _ in range(extras.clutter_patches):
        s = crng.uniform(*extras.clutter_sigma_px)
        x, y, v = _gaussian_patch(crng.uniform(0, w - 1), crng.uniform(0, h - 1), s,
                                  crng.uniform(*extras.clutter_peak_e), int(np.ceil(3 * s)))
        xs.append(x), ys.append(y), vs.append(v)
    rows = None
    draw = rng is not None and extras.spurious_per_view > 0
    k = int(rng.poisson(extras.spurious_per_view)) if draw else 0
    if k:
        gx = rng.uniform(0, w - 1, k)
        gy = rng.uniform(0, h - 1, k)
        gs = rng.uniform(*extras.spurious_sigma_px, k)
        gp = rng.uniform(*extras.spurious_peak_fraction, k) * sensor.full_well_e
        peaks = []
        for x0, y0, s, p in zip(gx, gy, gs, gp):
            x, y, v = _gaussian_patch(x0, y0, s, p, int(np.ceil(4 * s)) + 1)
            xs.append(x), ys.append(y), vs.append(v)
            peaks.append(v.max())
        nan = np.full(k, np.nan)
        rows = {
            "marker": np.full(k, -1), "kind": np.full(k, "spurious", dtype=object),
            "x_proj": gx, "y_proj": gy, "x_ellipse": gx, "y_ellipse": gy,
            "x_light": gx, "y_light": gy,
            "semi_major_px": gs, "semi_minor_px": gs, "angle_deg": nan, "depth_m": nan,
            "visible_fraction": np.ones(k), "taped_fraction": np.zeros(k),
            "blocked_fraction": np.zeros(k), "occluded": np.zeros(k, bool),
            "at_border": np.zeros(k, bool), "peak_e": np.array(peaks),
        }
    if not xs:
        return np.zeros(0, np.int64), np.zeros(0), rows
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    v = np.concatenate(vs)
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    return (y[ok] * w + x[ok]).astype(np.int64), v[ok], rows


def render_view(camera: Camera, frame: SceneFrame, rng: np.random.Generator,
                optics: Optics = Optics(), sensor: Sensor = Sensor(),
                extras: Extras | None = None) -> tuple[np.ndarray, pd.DataFrame]:
    """Render one camera's image of a scene frame, with noise.

    Parameters
    ----------
    camera : Camera
    frame : SceneFrame
    rng : numpy.random.Generator
        Source of all randomness (noise, glints): same seed, same image.
    optics, sensor, extras
        See :class:`Optics`, :class:`~datasets.sensor.Sensor`, :class:`Extras`.

    Returns
    -------
    image : (height, width) uint8 or uint16, DN
    truth : pandas.DataFrame
        One row per marker (or glint) whose image reaches into the frame;
        columns :data:`TRUTH2D_COLUMNS` without ``frame`` and ``camera``.
    """
    sig = render_signal(camera, frame, optics, sensor, extras, rng)
    img = sensor.background(sig.shape, rng)
    # Pixels whose expected signal is below 1e-3 electrons keep their background
    # value: the shift of their mean is a millionth of a DN.
    lit = sig.electrons > _NEGLIGIBLE_E
    idx, e = sig.flat_index[lit], sig.electrons[lit]
    if len(idx):
        order = np.argsort(idx, kind="stable")
        idx, e = idx[order], e[order]
        first = np.concatenate([[True], idx[1:] != idx[:-1]])
        if not first.all():  # overlapping regions: add their signals
            e = np.add.reduceat(e, np.flatnonzero(first))
            idx = idx[first]
        img.flat[idx] = sensor.digitise(e, rng)
    return img, sig.truth
