"""The images a Cramér-Rao bound of a marker's centre needs, rendered by the simulator.

:func:`crb_images` renders, for one marker of a scene frame seen by one
camera, the expected (noise-free) signal of a window around the marker and
the derivatives of its expected DN with respect to the marker's image
position ``(x, y)`` (px), its brightness (a scale of its signal), the
background (an additive DN) and its image radius (px). The statistics (the
Fisher information and the bound) are :mod:`eval.crb`'s, which takes these
arrays as inputs.

The derivatives in ``x``, ``y`` and radius are central differences of
re-rendered images: the sphere is moved perpendicular to its line of sight
so that its image moves by about ``step_px`` along the image axes (the
actual move of the silhouette's centre, ``x_ellipse``, is measured from the
truth and the derivatives mapped through it), and its radius is changed so
that its image radius changes by about ``step_px``. The other markers, tape
and occluders are rendered with it (their light is known, not estimated).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from calib.camera import Camera
from datasets.errors import SceneError
from datasets.geometry import SceneFrame
from datasets.render import Optics, render_signal
from datasets.sensor import Sensor

__all__ = ["CRB_PARAMS", "CRBImages", "crb_images"]

CRB_PARAMS = ("x", "y", "amplitude", "background", "radius")
"""Parameters of the derivative images, in the order of :attr:`CRBImages.derivatives`."""

_NEGLIGIBLE_E = 1e-3  # expected signal below which a pixel is not the marker's, electrons


@dataclass(frozen=True, eq=False)
class CRBImages:
    """A marker's expected image over a window, and the derivatives of its DN.

    Attributes
    ----------
    shape : (int, int)
        Image ``(height, width)``.
    flat_index : (n,) int64
        The window's pixels, ``row * width + col``: those with the marker's
        light (expected signal above 1e-3 e-), grown by ``margin_px``.
    signal_e : (n,) float64
        Expected signal of the window (the marker's and any other light), electrons.
    own_e : (n,) float64
        The marker's own part of ``signal_e``, electrons.
    saturated : (n,) bool
        Pixels whose expected DN is at or above the sensor's full scale.
    derivatives : (5, n) float64
        ``d (expected DN) / d parameter`` for :data:`CRB_PARAMS`: DN per px
        (x, y), DN per unit relative brightness, DN per DN (background, all
        ones), DN per image px of radius.
    derivatives_half_step : (5, n) float64 or None
        The same with half the step (when asked for), to check convergence.
    step_px : float
        The finite-difference step, px.
    params : tuple of str
        :data:`CRB_PARAMS`.
    """

    shape: tuple[int, int]
    flat_index: np.ndarray
    signal_e: np.ndarray
    own_e: np.ndarray
    saturated: np.ndarray
    derivatives: np.ndarray
    derivatives_half_step: np.ndarray | None
    step_px: float
    params: tuple[str, ...] = CRB_PARAMS


def _check(camera: Camera, frame: SceneFrame, marker: int, optics: Optics, sensor: Sensor,
           step_px: float) -> None:
    if not isinstance(camera, Camera):
        raise SceneError(f"camera must be a calib.Camera, got {type(camera).__name__}")
    if not isinstance(frame, SceneFrame):
        raise SceneError(f"frame must be a SceneFrame, got {type(frame).__name__}")
    if int(marker) != marker or not 0 <= marker < frame.n_markers:
        raise SceneError(f"marker must be a row of the frame, 0 .. {frame.n_markers - 1}, got {marker}")
    if not np.all(np.isfinite(frame.positions[marker])):
        raise SceneError(f"marker {marker} is absent from the frame (NaN position)")
    if not (np.isfinite(step_px) and 0 < step_px <= 0.5):
        raise SceneError(f"step_px must be in (0, 0.5], got {step_px}")
    if not isinstance(optics, Optics):
        raise SceneError(f"optics must be an Optics, got {type(optics).__name__}")
    if not isinstance(sensor, Sensor):
        raise SceneError(f"sensor must be a Sensor, got {type(sensor).__name__}")


class _Renderer:
    """Renders the frame with marker ``i`` moved or resized; returns window signals."""

    def __init__(self, camera: Camera, frame: SceneFrame, marker: int, optics: Optics,
                 sensor: Sensor) -> None:
        self.camera, self.frame, self.i = camera, frame, marker
        self.optics, self.sensor = optics, sensor
        self.flat: np.ndarray | None = None

    def __call__(self, offset_m: np.ndarray | None = None, radius_m: float | None = None):
        pos = self.frame.positions.copy()
        rad = self.frame.radius_m.copy()
        if offset_m is not None:
            pos[self.i] += offset_m
        if radius_m is not None:
            rad[self.i] = radius_m
        fr = replace(self.frame, positions=pos, radius_m=rad)
        sig = render_signal(self.camera, fr, self.optics, self.sensor)
        row = np.flatnonzero(sig.truth["marker"].to_numpy() == self.frame.marker_ids[self.i])
        if len(row) != 1:
            raise SceneError(f"marker {self.i} is not in the camera's view")
        t = sig.truth.iloc[row[0]]
        dense = sig.dense().ravel()
        return (dense if self.flat is None else dense[self.flat]), t


def _window(own_e: np.ndarray, shape: tuple[int, int], margin_px: int) -> np.ndarray:
    """Flat indices of the pixels with the marker's signal, grown by ``margin_px``."""
    m = (own_e.reshape(shape) > _NEGLIGIBLE_E).astype(np.uint8)
    k = 2 * margin_px + 1
    m = cv2.dilate(m, np.ones((k, k), np.uint8))
    return np.flatnonzero(m.ravel())


def _derivatives(render: _Renderer, base_e: np.ndarray, own_e: np.ndarray, step_px: float) -> np.ndarray:
    """(5, n) derivatives of the window's expected DN w.r.t. CRB_PARAMS."""
    cam, fr, i = render.camera, render.frame, render.i
    g = render.sensor.gain_dn_per_e
    cc = cam.to_camera(fr.positions[i][None])[0]
    dist = float(np.linalg.norm(cc))
    los = cc / dist
    e1 = np.array([1.0, 0.0, 0.0]) - los[0] * los  # camera x, made perpendicular to the sight line
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(los, e1)  # camera y, roughly (down)
    scale = step_px * dist / cam.K[0, 0]  # metres that move the image by about step_px
    d_move, shift = [], []
    for e in (e1, e2):
        dw = cam.R.T @ (e * scale)  # world-frame move
        sp, tp = render(offset_m=dw)
        sm, tm = render(offset_m=-dw)
        d_move.append(g * (sp - sm) / 2.0)  # DN per move of `scale` metres
        shift.append([(tp.x_ellipse - tm.x_ellipse) / 2.0, (tp.y_ellipse - tm.y_ellipse) / 2.0])
    M = np.array(shift).T  # (2, 2): image shift (x, y) per unit move along (e1, e2)
    d_xy = np.linalg.solve(M.T, np.array(d_move))  # rows: d mu / dx, d mu / dy
    r0 = float(fr.radius_m[i])
    dr = step_px * dist / cam.K[0, 0]
    sp, tp = render(radius_m=r0 + dr)
    sm, tm = render(radius_m=r0 - dr)
    d_rad = g * (sp - sm) / (tp.semi_minor_px - tm.semi_minor_px)
    return np.vstack([d_xy, g * own_e, np.ones_like(base_e), d_rad])


def crb_images(camera: Camera, frame: SceneFrame, marker: int, optics: Optics = Optics(),
               sensor: Sensor = Sensor(), step_px: float = 0.01, margin_px: int = 2,
               half_step: bool = False) -> CRBImages:
    """Render one marker's expected image over a window and the derivatives of its DN.

    Parameters
    ----------
    camera : Camera
    frame : SceneFrame
        The scene; the other markers, tape and occluders are rendered with it.
    marker : int
        Row of ``frame`` whose image is differentiated.
    optics : Optics
        As rendered; the derivatives use at least 8 x 8 rays a pixel.
    sensor : Sensor
        Exposure and gain (DN per electron), full scale (saturation).
    step_px : float
        Finite-difference step: image move of the centre and of the radius, px.
    margin_px : int
        Pixels around the marker's light added to the window (they inform
        the background).
    half_step : bool
        Also differentiate with half the step
        (:attr:`CRBImages.derivatives_half_step`).

    Returns
    -------
    CRBImages

    Raises
    ------
    SceneError
        For a bad argument, a marker absent from the frame, or a marker out
        of the camera's view.
    """
    _check(camera, frame, marker, optics, sensor, step_px)
    opt = replace(optics, samples=max(8, int(optics.samples)))
    render = _Renderer(camera, frame, marker, opt, sensor)
    base, _ = render()
    pos = frame.positions.copy()
    pos[marker] = np.nan
    rest = render_signal(camera, replace(frame, positions=pos), opt, sensor).dense().ravel()
    own = base - rest
    shape = (camera.height, camera.width)
    flat = _window(own, shape, int(margin_px))
    render.flat = flat
    base, own = base[flat], own[flat]
    saturated = sensor.expected_dn(base) >= sensor.max_dn
    d = _derivatives(render, base, own, step_px)
    d_half = _derivatives(render, base, own, step_px / 2) if half_step else None
    return CRBImages(shape=shape, flat_index=flat, signal_e=base, own_e=own, saturated=saturated,
                     derivatives=d, derivatives_half_step=d_half, step_px=float(step_px))
