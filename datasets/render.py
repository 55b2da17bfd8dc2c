"""Ray-cast images of retroreflective marker spheres.

Only a region of interest (ROI) around each marker's silhouette is rendered
(:mod:`datasets.raycast`). Every ROI pixel is sampled by ``samples x samples``
rays through sub-pixel positions, each weighted by the share of its cell inside
the silhouette; lens distortion is honoured by undistorting each pixel centre
exactly (Newton) and mapping the sub-pixel offsets through the local inverse
Jacobian of the distortion (under 1e-4 px from exact, see the tests). Each ray
is intersected with the marker sphere, the other markers and
the occluders; rays that reach the marker's surface first and do not land on
tape return light with a brightness ``cos(theta) ** limb_exponent``, ``theta``
the angle between the surface normal and the ray (the LED ring sits at the
lens, so lighting and viewing directions coincide). Exposure falls with the
square of the distance (see :class:`datasets.sensor.Sensor`). The pixel values
are blurred by a Gaussian point-spread function, then read out by the sensor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pandas as pd

from calib.camera import Camera
from datasets.camera_effects import CameraEffects, apply_digital_effects, apply_light_effects
from datasets.errors import SceneError
from datasets.geometry import SceneFrame
from datasets.raycast import box_pixels, cast_markers, marker_boxes
from datasets.sensor import Sensor
from datasets.silhouette import silhouette_ellipse
from mocap.spots import pixel_gaussian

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
    refine : int
        Pixels crossed by the edge of tape, an occluder or another marker are
        cast again with ``refine * samples`` rays along each axis (1: never).
    """

    samples: int = 4
    psf_sigma_px: float = 0.6
    limb_exponent: float = 1.0
    refine: int = 4

    def __post_init__(self) -> None:
        if int(self.samples) != self.samples or self.samples < 1:
            raise SceneError(f"Optics.samples must be a positive integer, got {self.samples}")
        if not (self.psf_sigma_px >= 0 and np.isfinite(self.psf_sigma_px)):
            raise SceneError(f"Optics.psf_sigma_px must be >= 0, got {self.psf_sigma_px}")
        if int(self.refine) != self.refine or self.refine < 1:
            raise SceneError(f"Optics.refine must be a positive integer, got {self.refine}")
        if not (self.limb_exponent >= 0 and np.isfinite(self.limb_exponent)):
            raise SceneError(f"Optics.limb_exponent must be >= 0, got {self.limb_exponent}")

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


def _gaussian_patch(x0: float, y0: float, sigma: float, peak: float, half: int):
    """Pixel-integrated 2D Gaussian spot: (flat pixel x, y arrays, values)."""
    cx, cy = int(round(x0)), int(round(y0))
    xs = np.arange(cx - half, cx + half + 1)
    ys = np.arange(cy - half, cy + half + 1)
    gx = pixel_gaussian(xs, x0, sigma)
    gy = pixel_gaussian(ys, y0, sigma)
    vals = peak * 2 * np.pi * sigma**2 * np.outer(gy, gx)
    X, Y = np.meshgrid(xs, ys)
    return X.ravel(), Y.ravel(), vals.ravel()


def _psf_weights(p0: int, p1: int, c0: int, nc: int, n: int, sigma: float) -> np.ndarray:
    """Share of a Gaussian PSF from each cell centre that lands in each pixel, along one axis.

    Pixels ``p0..p1``; cells: ``n`` per pixel over pixels ``c0 .. c0 + nc - 1``.
    Returns (p1 - p0 + 1, nc * n) float (cached: it depends only on the offsets).
    """
    return _psf_weights_rel(int(p0 - c0), int(p1 - p0 + 1), int(nc), int(n), float(sigma))


@lru_cache(maxsize=4096)
def _psf_weights_rel(offset: int, n_pix: int, nc: int, n: int, sigma: float) -> np.ndarray:
    pix = (offset + np.arange(n_pix, dtype=np.float64))[:, None]
    cell = -0.5 + (np.arange(nc * n) + 0.5)[None, :] / n
    w = pixel_gaussian(pix, cell, sigma)
    w.setflags(write=False)
    return w


def _blur(box: np.ndarray, cells: np.ndarray, starts: np.ndarray, scale: np.ndarray,
          optics: Optics, size: tuple[int, int]):
    """Blur each marker's light by the PSF on its n x n sub-pixel grid, then bin into pixels.

    A lens blurs the light before the pixels collect it, so the PSF acts on the
    fine grid of ray cells (one cell per ray), not on pixel values: blurring
    pixel values would keep the pixel grid's sampling error (about 1e-3 px in
    a centroid). Each cell's light is spread by the Gaussian from its centre
    and integrated exactly over each pixel (normal distribution differences,
    separable, so two small matrix products a marker). Without blur the pixel
    value is the mean of its cells.

    Parameters
    ----------
    box : (m, 4) int, the cast boxes.
    cells : (P, n*n) float, per box pixel and cell: lit coverage x shading.
    starts : (m + 1,) int, each marker's range of box pixels.
    scale : (m,) float, electrons of a fully lit, head-on cell (the exposure).

    Returns flat x and y (Q,) int arrays of the padded boxes (clipped to the
    image) and a list of per-marker electron arrays.
    """
    w, h = size
    n = int(round(np.sqrt(cells.shape[1])))
    # A blur of a millionth of a pixel moves no light between pixels (and would overflow
    # the weights' arithmetic): treat it as none.
    pad = optics.pad_px if optics.psf_sigma_px > 1e-6 else 0
    big_box = np.clip(box + [-pad, -pad, pad, pad], 0, [w - 1, h - 1, w - 1, h - 1])
    _, px, py, _ = box_pixels(big_box)
    vs = []
    for i in range(len(box)):
        x0, y0, x1, y1 = box[i]
        bw, bh = x1 - x0 + 1, y1 - y0 + 1
        c = cells[starts[i]:starts[i + 1]]
        if not pad:
            vs.append(c.mean(axis=1) * scale[i])
            continue
        bx0, by0, bx1, by1 = big_box[i]
        # Separable: pixel value = sum over cells of the cell's light times the share
        # of a Gaussian centred on the cell that falls in the pixel.
        dy = _psf_weights(by0, by1, y0, bh, n, optics.psf_sigma_px)
        dx = _psf_weights(bx0, bx1, x0, bw, n, optics.psf_sigma_px)
        fine = c.reshape(bh, bw, n, n).transpose(0, 2, 1, 3).reshape(bh * n, bw * n)
        vs.append((dy @ fine @ dx.T).ravel() * (scale[i] / n**2))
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
    idx, box = marker_boxes(camera, Cc_all, frame.radius_m, 1)
    at_border = (box[:, 0] < 0) | (box[:, 1] < 0) | (box[:, 2] > w - 1) | (box[:, 3] > h - 1)
    box = np.clip(box, 0, [w - 1, h - 1, w - 1, h - 1])
    m = len(idx)
    Cc = Cc_all[idx]
    R = frame.radius_m[idx]
    cast = cast_markers(camera, frame, idx, Cc, R, box, n, optics.limb_exponent, optics.refine)
    dist = np.linalg.norm(Cc, axis=1)
    scale = sensor.peak_e_at(dist)
    with np.errstate(invalid="ignore", divide="ignore"):
        vis = cast.n_lit / cast.n_hit
        tape_frac = cast.n_tape / cast.n_hit
        block_frac = cast.n_block / cast.n_hit

    px, py, values = _blur(box, cast.cells, cast.starts, scale, optics, (w, h))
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
                extras: Extras | None = None,
                effects: CameraEffects | None = None) -> tuple[np.ndarray, pd.DataFrame]:
    """Render one camera's image of a scene frame, with noise.

    Parameters
    ----------
    camera : Camera
    frame : SceneFrame
    rng : numpy.random.Generator
        Source of all randomness (noise, glints): same seed, same image.
    optics, sensor, extras
        See :class:`Optics`, :class:`~datasets.sensor.Sensor`, :class:`Extras`.
    effects : CameraEffects, optional
        Real-camera conditions (:mod:`datasets.camera_effects`); None (default)
        renders exactly as without them. Effects on the light make the whole
        frame's noise drawn afresh (about 100 ms for 1280x1024).

    Returns
    -------
    image : (height, width) uint8 or uint16, DN
    truth : pandas.DataFrame
        One row per marker (or glint) whose image reaches into the frame;
        columns :data:`TRUTH2D_COLUMNS` without ``frame`` and ``camera``.
    """
    sig = render_signal(camera, frame, optics, sensor, extras, rng)
    if effects is not None and effects.acts_on_light:
        light, truth = apply_light_effects(sig.dense(), effects, rng, sensor, sig.truth)
        # Rounding (and the filters' FFT) may leave the total light a hair below zero.
        img = sensor.digitise(np.maximum(light, -sensor.background_e), rng)
        return apply_digital_effects(img, effects, camera.name, sensor), truth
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
    if effects is not None:
        img = apply_digital_effects(img, effects, camera.name, sensor)
    return img, sig.truth
