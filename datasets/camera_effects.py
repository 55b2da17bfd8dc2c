"""What real cameras add to a clean render: compression, clipping, flare, bad pixels, motion.

The renderer (:mod:`datasets.render`) draws ideal images: a linear sensor,
uniform background, a perfect lens. :class:`CameraEffects` lists the ways a
low-cost infrared camera departs from that, every one off by default, and
:func:`render_view` (``effects=``) applies them in two stages:

- **on the light**, electrons before digitisation (:func:`apply_light_effects`,
  on the dense expected signal of the view): motion blur within the exposure
  (the light smeared along an image velocity, a kernel centred on the
  mid-exposure position, so the truth centres stay right), strobe reflections
  and glints (saturated discs or Gaussians of 1-20 px radius, with truth rows of
  kind ``"spurious"``), a broad halo and a directional flare streak (shares of
  each pixel's light spread by a Gaussian and by a one-sided fading line), an
  uneven ambient background (a linear ramp) and vignetting (``cos^4``-like
  fall-off of all light, background included), and ``dark`` (no light at all:
  background and noise only). The sensor's shot and read noise then act on the
  result, so the noise follows the light.
- **on the digital image** (:func:`apply_digital_effects`): fixed-pattern noise
  (a per-pixel gain and a per-column offset), hot pixels (fixed places and
  levels per camera), a saturation level below full scale (set on the 8-bit
  scale, 240-255, scaled for more bits), and compression: JPEG at a quality
  (``cv2.imencode``) or one MPEG-4 Part 2 frame (``cv2.VideoWriter`` 'mp4v' into
  a temporary file and read back; a lone frame is an intra frame at FFmpeg's
  default quantiser, about 9 kB for 640x480, the size of a 3.5 Mbit/s stream at
  50 fps; no inter-frame artefacts). ``chroma=True`` encodes a colour image (the
  blue channel's infrared response 0.8 of the others) and reads it back as the
  mean of its channels, as readers that average the channels do, so the 4:2:0
  chroma subsampling shows in the grey image.

Fixed-per-camera patterns are seeded by ``seed``, the camera's name and the
image size: every frame of a camera has the same hot pixels and gains.
:data:`PRESETS` names typical conditions (``CameraEffects.preset(name)``);
:func:`far_markers` places markers at the depth that gives a chosen image radius.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache

import cv2
import numpy as np
import pandas as pd

from calib.camera import Camera
from datasets.compression import round_trip
from datasets.errors import SceneError
from datasets.geometry import SceneFrame
from datasets.light_maps import line_convolve, ramp, vignetting_map
from datasets.sensor import Sensor

__all__ = ["CameraEffects", "PRESETS", "apply_digital_effects", "apply_effects", "apply_light_effects",
           "far_markers", "hot_pixels", "vignetting_map"]

COMPRESSIONS = ("none", "jpeg", "mpeg4")
REFLECTION_PROFILES = ("disc", "gaussian")


@dataclass(frozen=True)
class CameraEffects:
    """Real-camera conditions; every one off by default.

    Parameters
    ----------
    dark : bool
        No light reaches the sensor (markers and glints removed): background and noise only.
    motion_blur_px : (float, float)
        Image displacement ``(dx, dy)`` of everything lit during the exposure, px;
        the light is spread evenly from ``-d/2`` to ``+d/2`` around its mid-exposure place.
    halo_fraction : float
        Share of each pixel's light scattered into a broad Gaussian halo (0-1).
    halo_sigma_px : float
        Standard deviation of the halo, px (> 0).
    streak_fraction : float
        Share of each pixel's light thrown into a directional flare tail (0-1).
    streak_length_px : float
        Length of the tail, px (> 0); its light fades as ``exp(-3 t / length)``.
    streak_angle_deg : float
        Direction of the tail in the image, degrees from +x towards +y.
    reflections_per_view : int
        Strobe reflections drawn per view (fixed count, >= 0), at uniform places.
    reflection_radius_px : (float, float)
        Range of their radii, px (uniform; 1-20 typical); a Gaussian's sigma is half the radius.
    reflection_profile : {"disc", "gaussian"}
        Shape of a reflection: a disc with anti-aliased rim, or a Gaussian.
    reflection_peak : float
        Peak of a reflection, in full wells (> 0; >= 1 saturates).
    vignetting_corner : float
        Relative brightness at the image corners (0 < v <= 1; 1 = none), ``cos^4``-like:
        ``1 / (1 + (r / r0)^2)^2`` with ``r`` the distance from the image centre.
    background_ramp_e : float
        Extra ambient light rising linearly across the image from 0 to this, electrons (>= 0).
    background_ramp_angle_deg : float
        Direction in which the ramp rises, degrees from +x towards +y.
    pixel_gain_sigma : float
        Per-pixel gain non-uniformity (PRNU), standard deviation of ``gain - 1`` (0-0.5).
    column_offset_dn : float
        Standard deviation of a per-column offset, DN (>= 0).
    hot_pixel_rate : float
        Share of pixels that are hot (0-0.01).
    hot_pixel_level : float
        Brightest hot pixel, fraction of full scale (0-1]; each hot pixel reads at least
        a level drawn uniformly between half and all of it.
    clip_dn8 : float
        Saturation level on the 8-bit scale (240-255), scaled by ``max_dn / 255`` for more bits.
    compression : {"none", "jpeg", "mpeg4"}
        Lossy coding of the digital image (8-bit images only).
    quality : int
        JPEG quality (1-100).
    chroma : bool
        Encode as colour (4:2:0) and read back as the mean of the channels.
    seed : int
        Seed of the fixed patterns (with the camera's name and the image size).
    """

    dark: bool = False
    motion_blur_px: tuple[float, float] = (0.0, 0.0)
    halo_fraction: float = 0.0
    halo_sigma_px: float = 8.0
    streak_fraction: float = 0.0
    streak_length_px: float = 15.0
    streak_angle_deg: float = 0.0
    reflections_per_view: int = 0
    reflection_radius_px: tuple[float, float] = (1.0, 20.0)
    reflection_profile: str = "disc"
    reflection_peak: float = 3.0
    vignetting_corner: float = 1.0
    background_ramp_e: float = 0.0
    background_ramp_angle_deg: float = 0.0
    pixel_gain_sigma: float = 0.0
    column_offset_dn: float = 0.0
    hot_pixel_rate: float = 0.0
    hot_pixel_level: float = 1.0
    clip_dn8: float = 255.0
    compression: str = "none"
    quality: int = 75
    chroma: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        def need(name: str, ok: bool, expected: str) -> None:
            if not ok:
                raise SceneError(f"CameraEffects.{name} must be {expected}, got {getattr(self, name)!r}")

        def num(v) -> bool:
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) \
                and bool(np.isfinite(v))

        def pair(v) -> bool:
            return isinstance(v, (tuple, list)) and len(v) == 2 and all(num(a) for a in v)

        need("dark", isinstance(self.dark, bool), "True or False")
        need("motion_blur_px", pair(self.motion_blur_px), "a pair of finite numbers (dx, dy), px")
        for name in ("halo_fraction", "streak_fraction"):
            v = getattr(self, name)
            need(name, num(v) and 0 <= v <= 1, "a fraction in [0, 1]")
        for name in ("halo_sigma_px", "streak_length_px", "reflection_peak"):
            v = getattr(self, name)
            need(name, num(v) and v > 0, "a positive number")
        for name in ("streak_angle_deg", "background_ramp_angle_deg"):
            need(name, num(getattr(self, name)), "a finite angle in degrees")
        need("reflections_per_view", isinstance(self.reflections_per_view, (int, np.integer))
             and not isinstance(self.reflections_per_view, bool) and self.reflections_per_view >= 0,
             "an integer >= 0")
        r = self.reflection_radius_px
        need("reflection_radius_px", pair(r) and 0 < r[0] <= r[1] <= 200,
             "a pair (low, high) with 0 < low <= high <= 200 px")
        need("reflection_profile", self.reflection_profile in REFLECTION_PROFILES,
             f"one of {REFLECTION_PROFILES}")
        v = self.vignetting_corner
        need("vignetting_corner", num(v) and 0 < v <= 1, "in (0, 1]")
        v = self.background_ramp_e
        need("background_ramp_e", num(v) and v >= 0, "a number of electrons >= 0")
        v = self.pixel_gain_sigma
        need("pixel_gain_sigma", num(v) and 0 <= v <= 0.5, "in [0, 0.5]")
        v = self.column_offset_dn
        need("column_offset_dn", num(v) and v >= 0, "a number of DN >= 0")
        v = self.hot_pixel_rate
        need("hot_pixel_rate", num(v) and 0 <= v <= 0.01, "a share of pixels in [0, 0.01]")
        v = self.hot_pixel_level
        need("hot_pixel_level", num(v) and 0 < v <= 1, "a fraction of full scale in (0, 1]")
        v = self.clip_dn8
        need("clip_dn8", num(v) and 240 <= v <= 255, "a level on the 8-bit scale in [240, 255]")
        need("compression", self.compression in COMPRESSIONS, f"one of {COMPRESSIONS}")
        q = self.quality
        need("quality", isinstance(q, (int, np.integer)) and not isinstance(q, bool) and 1 <= q <= 100,
             "an integer in [1, 100]")
        need("chroma", isinstance(self.chroma, bool), "True or False")
        need("seed", isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool)
             and self.seed >= 0, "an integer >= 0")
        if self.chroma and self.compression == "none":
            raise SceneError("CameraEffects.chroma needs a compression ('jpeg' or 'mpeg4'), got 'none'")

    # ------------------------------------------------------------------ queries
    @property
    def acts_on_light(self) -> bool:
        """Any effect of the first stage (before digitisation) is on."""
        return bool(self.dark or any(self.motion_blur_px) or self.halo_fraction or self.streak_fraction
                    or self.reflections_per_view or self.vignetting_corner < 1
                    or self.background_ramp_e)

    @property
    def acts_on_image(self) -> bool:
        """Any effect of the second stage (on the digital image) is on."""
        return bool(self.pixel_gain_sigma or self.column_offset_dn or self.hot_pixel_rate
                    or self.clip_dn8 < 255 or self.compression != "none")

    @classmethod
    def preset(cls, name: str) -> "CameraEffects":
        """One of :data:`PRESETS`.

        Raises
        ------
        SceneError
            For an unknown name, naming the presets.
        """
        try:
            return PRESETS[name]
        except KeyError:
            raise SceneError(f"unknown camera-effects preset {name!r}; choose one of {sorted(PRESETS)}") \
                from None

    def to_dict(self) -> dict:
        """Parameters as a JSON-serialisable dict."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in fields(self)}


PRESETS: dict[str, CameraEffects] = {
    "mpeg4_webcam": CameraEffects(compression="mpeg4", chroma=True, clip_dn8=250.0,
                                  column_offset_dn=0.5),
    "jpeg_ir": CameraEffects(compression="jpeg", quality=75, clip_dn8=245.0),
    "haloed": CameraEffects(halo_fraction=0.08, halo_sigma_px=6.0, streak_fraction=0.05,
                            streak_length_px=12.0, streak_angle_deg=30.0),
    "hot_pixels": CameraEffects(hot_pixel_rate=2e-4, hot_pixel_level=1.0, pixel_gain_sigma=0.02,
                                column_offset_dn=1.0),
    "reflections": CameraEffects(reflections_per_view=2, reflection_radius_px=(1.0, 20.0)),
    "vignetted": CameraEffects(vignetting_corner=0.5, background_ramp_e=400.0,
                               background_ramp_angle_deg=20.0),
    "far_markers": CameraEffects(clip_dn8=250.0),
    "motion_blur": CameraEffects(motion_blur_px=(6.0, 2.0)),
    "dark": CameraEffects(dark=True),
}
"""Named conditions. ``far_markers`` is meant with :func:`far_markers` (markers of 1.5-2.5 px
radius); ``dark`` gives frames without light; the others as their fields say."""


# ---------------------------------------------------------------------- light
def _reflections(shape, effects: CameraEffects, sensor: Sensor, rng: np.random.Generator):
    """Reflections' electrons (dense) and their truth rows (a dict of columns)."""
    h, w = shape
    k = effects.reflections_per_view
    out = np.zeros(shape)
    r = rng.uniform(*effects.reflection_radius_px, k)
    x = rng.uniform(0, w - 1, k)
    y = rng.uniform(0, h - 1, k)
    peak = effects.reflection_peak * sensor.full_well_e
    for xi, yi, ri in zip(x, y, r):  # a few spots a view: vectorised within each
        half = int(np.ceil(ri + 3 if effects.reflection_profile == "disc" else 2 * ri + 3))
        c0, c1 = max(int(xi) - half, 0), min(int(xi) + half + 1, w)
        r0, r1 = max(int(yi) - half, 0), min(int(yi) + half + 1, h)
        yy, xx = np.mgrid[r0:r1, c0:c1]
        d = np.hypot(xx - xi, yy - yi)
        if effects.reflection_profile == "disc":
            v = np.clip(ri + 0.5 - d, 0.0, 1.0)
        else:
            v = np.exp(-0.5 * (d / (ri / 2)) ** 2)
        out[r0:r1, c0:c1] += peak * v
    nan = np.full(k, np.nan)
    rows = {"marker": np.full(k, -1), "kind": np.full(k, "spurious", dtype=object),
            "x_proj": x, "y_proj": y, "x_ellipse": x, "y_ellipse": y, "x_light": x, "y_light": y,
            "semi_major_px": r, "semi_minor_px": r, "angle_deg": nan, "depth_m": nan,
            "visible_fraction": np.ones(k), "taped_fraction": np.zeros(k),
            "blocked_fraction": np.zeros(k), "occluded": np.zeros(k, bool),
            "at_border": (x - r < 0) | (y - r < 0) | (x + r > w - 1) | (y + r > h - 1),
            "peak_e": np.full(k, peak)}
    return out, rows


def _peaks(signal: np.ndarray, truth: pd.DataFrame) -> np.ndarray:
    """Brightest expected pixel (electrons) near each truth row's centre in ``signal``."""
    h, w = signal.shape
    out = np.zeros(len(truth))
    xs, ys = truth["x_ellipse"].to_numpy(float), truth["y_ellipse"].to_numpy(float)
    rad = np.nan_to_num(truth["semi_major_px"].to_numpy(float), nan=1.0)
    for i, (x, y, r) in enumerate(zip(xs, ys, rad)):  # one window a marker
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        half = int(np.ceil(r)) + 2
        c0, c1 = max(int(round(x)) - half, 0), min(int(round(x)) + half + 1, w)
        r0, r1 = max(int(round(y)) - half, 0), min(int(round(y)) + half + 1, h)
        if c1 > c0 and r1 > r0:
            out[i] = signal[r0:r1, c0:c1].max()
    return out


def apply_light_effects(signal: np.ndarray, effects: CameraEffects, rng: np.random.Generator,
                        sensor: Sensor = Sensor(), truth: pd.DataFrame | None = None):
    """The first stage: the effects that act on the light, before the sensor's noise.

    Order: ``dark``, motion blur, reflections, halo and streak (of all light,
    reflections included), background ramp, vignetting (of everything, the
    sensor's uniform background included: the result may be negative where the
    background is dimmed, down to ``-sensor.background_e``).

    Parameters
    ----------
    signal : (height, width) float64
        Expected signal electrons of the view, on top of ``sensor.background_e``.
    effects : CameraEffects
    rng : numpy.random.Generator
        Draws the reflections.
    sensor : Sensor
        Full well (reflection peaks) and background (vignetting).
    truth : pandas.DataFrame, optional
        The view's truth (columns of :data:`datasets.render.TRUTH2D_COLUMNS`):
        emptied by ``dark``, reflections appended as rows of kind ``"spurious"``,
        ``peak_e``, ``peak_dn`` and ``saturated`` recomputed from the new light.

    Returns
    -------
    signal : (height, width) float64, electrons
    truth : pandas.DataFrame or None
    """
    sig = np.zeros(signal.shape) if effects.dark else np.asarray(signal, np.float64)
    if effects.dark and truth is not None:
        truth = truth.iloc[:0]
    dx, dy = effects.motion_blur_px
    if dx or dy:
        sig = line_convolve(sig, dx, dy, centred=True)
    rows = None
    if effects.reflections_per_view and not effects.dark:
        spots, rows = _reflections(sig.shape, effects, sensor, rng)
        sig = sig + spots
    flare = 1.0 - effects.halo_fraction - effects.streak_fraction
    if effects.halo_fraction or effects.streak_fraction:
        out = max(flare, 0.0) * sig
        if effects.halo_fraction:
            s = effects.halo_sigma_px
            k = 2 * int(np.ceil(4 * s)) + 1
            out += effects.halo_fraction * cv2.GaussianBlur(sig, (k, k), s, borderType=cv2.BORDER_CONSTANT)
        if effects.streak_fraction:
            a = np.radians(effects.streak_angle_deg)
            ln = effects.streak_length_px
            out += effects.streak_fraction * line_convolve(
                sig, ln * np.cos(a), ln * np.sin(a), centred=False, fade=3.0)
        sig = out
    if effects.background_ramp_e:
        sig = sig + ramp(sig.shape, effects.background_ramp_e, effects.background_ramp_angle_deg)
    if effects.vignetting_corner < 1:
        v = vignetting_map(sig.shape, effects.vignetting_corner)
        sig = sig * v + (v - 1.0) * sensor.background_e
    if truth is not None:
        truth = truth.reset_index(drop=True)
        if rows is not None and len(rows["marker"]):
            add = pd.DataFrame({c: rows[c] for c in truth.columns if c in rows})
            truth = pd.concat([truth[add.columns], add], ignore_index=True) if len(truth) else add
        truth = truth.copy()
        truth["peak_e"] = _peaks(sig, truth) if len(truth) else np.zeros(0)
        truth["peak_dn"] = sensor.expected_dn(truth["peak_e"].to_numpy())
        truth["saturated"] = truth["peak_dn"] >= sensor.max_dn
    return sig, truth


# ---------------------------------------------------------------------- image
@lru_cache(maxsize=64)
def _fixed_pattern(seed: int, camera: str, shape: tuple[int, int], gain_sigma: float,
                   column_dn: float, hot_rate: float):
    """Per-camera gain map, column offsets, hot pixel indices and levels (read-only)."""
    h, w = shape
    rng = np.random.default_rng(np.random.SeedSequence([seed, h, w, *camera.encode()]))
    gain = 1.0 + gain_sigma * rng.standard_normal(shape) if gain_sigma else None
    cols = column_dn * rng.standard_normal(w) if column_dn else None
    n_hot = int(round(hot_rate * h * w))
    hot = np.unique(rng.integers(0, h * w, n_hot)) if n_hot else np.zeros(0, np.int64)
    level = rng.uniform(0.5, 1.0, len(hot))
    for a in (gain, cols, hot, level):
        if a is not None:
            a.setflags(write=False)
    return gain, cols, hot, level


def hot_pixels(effects: CameraEffects, shape: tuple[int, int], camera: str = "") -> np.ndarray:
    """Flat indices ``row * width + col`` of a camera's hot pixels: (n,) int64, sorted."""
    return _fixed_pattern(effects.seed, camera, tuple(shape), effects.pixel_gain_sigma,
                          effects.column_offset_dn, effects.hot_pixel_rate)[2]


def apply_digital_effects(image: np.ndarray, effects: CameraEffects, camera: str = "",
                          sensor: Sensor = Sensor()) -> np.ndarray:
    """The second stage: fixed-pattern noise, hot pixels, clipping, compression.

    Parameters
    ----------
    image : (height, width) uint8 or uint16
        Digital image, DN (its dtype's full scale ``max_dn`` is the sensor's).
    effects : CameraEffects
    camera : str
        Camera name: seeds the fixed patterns with ``effects.seed``.
    sensor : Sensor
        Its ``black_level_dn`` (the gain map acts above it) and ``max_dn``.

    Returns
    -------
    (height, width), the dtype of ``image``, DN

    Raises
    ------
    SceneError
        Compression of an image of more than 8 bits.
    """
    if not effects.acts_on_image:
        return image
    if effects.compression != "none" and image.dtype != np.uint8:
        raise SceneError(f"CameraEffects.compression {effects.compression!r} takes 8-bit images, "
                         f"got {image.dtype}")
    max_dn = sensor.max_dn
    out = image
    gain, cols, hot, level = _fixed_pattern(effects.seed, camera, image.shape, effects.pixel_gain_sigma,
                                            effects.column_offset_dn, effects.hot_pixel_rate)
    if gain is not None or cols is not None:
        f = image.astype(np.float64)
        if gain is not None:
            f = sensor.black_level_dn + (f - sensor.black_level_dn) * gain
        if cols is not None:
            f = f + cols
        out = np.clip(np.rint(f), 0, max_dn).astype(image.dtype)
    if len(hot):
        out = out.copy() if out is image else out
        lv = np.rint(level * effects.hot_pixel_level * max_dn).astype(image.dtype)
        out.flat[hot] = np.maximum(out.flat[hot], lv)
    if effects.clip_dn8 < 255:
        clip = int(round(effects.clip_dn8 * max_dn / 255))
        out = np.minimum(out, np.array(clip, image.dtype))
    if effects.compression != "none":
        out = round_trip(out, effects.compression, effects.quality, effects.chroma)
    return out


def apply_effects(image: np.ndarray, effects: CameraEffects, rng: np.random.Generator,
                  truth: pd.DataFrame | None = None, *, camera: str = "",
                  sensor: Sensor = Sensor()):
    """Both stages on a finished image (when the expected signal is not at hand).

    The light effects act on ``(image - black) / gain`` as if it were the
    expected signal (so they blur the noise too, and the noise is not redrawn):
    an approximation; :func:`datasets.render.render_view` with ``effects=`` is exact.

    Parameters
    ----------
    image : (height, width) uint8 or uint16, DN
    effects : CameraEffects
    rng : numpy.random.Generator
    truth : pandas.DataFrame, optional
        Updated as by :func:`apply_light_effects`.
    camera : str
    sensor : Sensor
        The sensor that made ``image``.

    Returns
    -------
    image : (height, width), the dtype of ``image``, DN
    truth : pandas.DataFrame or None
    """
    if effects.acts_on_light:
        e = (image.astype(np.float64) - sensor.black_level_dn) / sensor.gain_dn_per_e - sensor.background_e
        e, truth = apply_light_effects(e, effects, rng, sensor, truth)
        dn = sensor.black_level_dn + sensor.gain_dn_per_e * (e + sensor.background_e)
        image = np.clip(np.rint(dn), 0, sensor.max_dn).astype(image.dtype)
    return apply_digital_effects(image, effects, camera, sensor), truth


# ---------------------------------------------------------------------- scenes
def far_markers(camera: Camera, radius_px: np.ndarray, pixels: np.ndarray,
                radius_m: float = 0.0125) -> SceneFrame:
    """Markers placed at the depth where their image has a given radius (long range).

    Parameters
    ----------
    camera : Camera
    radius_px : (n,) float
        Wanted image radius of each marker, px (e.g. 1.5-2.5), from the focal
        length (``radius_m * fx / depth``; off-centre and distorted images differ a little).
    pixels : (n, 2) float
        Where each marker's centre projects, px.
    radius_m : float
        Marker radius, metres.

    Returns
    -------
    SceneFrame

    Raises
    ------
    SceneError
        For a non-positive radius or mismatched lengths.
    """
    r = np.atleast_1d(np.asarray(radius_px, np.float64))
    px = np.asarray(pixels, np.float64).reshape(-1, 2)
    if len(r) != len(px):
        raise SceneError(f"far_markers: {len(r)} radii for {len(px)} pixels")
    if not (np.all(np.isfinite(r)) and np.all(r > 0)):
        raise SceneError(f"far_markers: radius_px must be positive, got {r}")
    depth = radius_m * camera.K[0, 0] / r
    rays = camera.pixel_rays(px, frame="camera")
    rays = rays / rays[:, 2:3]
    pts_c = rays * depth[:, None]
    pts_w = (pts_c - camera.t) @ camera.R
    return SceneFrame(positions=pts_w, radius_m=radius_m)
