"""The Cramér-Rao lower bound of a marker's image centre, from the simulator's own image model.

No unbiased estimator of a marker's centre can have a variance below the
inverse of the Fisher information of its image. For independent pixels with
expected value ``mu_i(theta)`` (DN) and variance ``v_i`` (DN^2) the Fisher
information of the parameters ``theta`` is::

    F = sum_i (d mu_i / d theta) (d mu_i / d theta)^T / v_i

(the Gaussian approximation of the pixel noise, exact for pure Poisson noise
in the limit of many electrons, and what the read-out's Poisson + Gaussian
+ rounding noise gives per pixel). Here ``mu`` is the renderer's expected
image (:func:`datasets.render.render_signal`, read out without noise) and the
variance is the sensor's (:class:`datasets.sensor.Sensor`)::

    v = gain^2 (S + B) + gain^2 read^2 + 1/12        (DN^2)

with ``S`` the signal and ``B`` the background electrons. The parameters are
the centre as an image shift ``(x, y)`` (px) and three nuisances: the
marker's brightness (a scale of its signal), the background (an additive
DN) and its radius (image px). The derivatives in ``x``, ``y`` and radius are
central differences of re-rendered images: the sphere is moved perpendicular
to its line of sight so that its image moves by about ``step_px`` along the
image axes (the actual move of the silhouette's centre, ``x_ellipse``, is
measured from the truth and the derivatives mapped through it), and its radius
is changed so that its image radius changes by about ``step_px``.

Saturated pixels (expected DN at or above full scale) carry no information
about the centre: they are given zero information, so the bound of a
saturated marker is that of its unsaturated flanks. Clipping at zero and the
rounding's non-Gaussian shape are ignored (the rounding is in the variance).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import cv2
import numpy as np

from calib.camera import Camera
from datasets.geometry import SceneFrame
from datasets.render import Optics, render_signal
from datasets.sensor import Sensor
from mocap.errors import MocapError

__all__ = ["CRB", "CRBInputError", "centre_crb", "fisher_information", "pixel_variance_dn2"]

log = logging.getLogger(__name__)

CRB_PARAMS = ("x", "y", "amplitude", "background", "radius")
"""Parameters of :func:`centre_crb`, in the order of :attr:`CRB.fisher`."""

_NEGLIGIBLE_E = 1e-3  # expected signal below which a pixel is not the marker's, electrons


class CRBInputError(MocapError):
    """An input to the bound is invalid (the message names it)."""


@dataclass(frozen=True, eq=False)
class CRB:
    """Cramér-Rao lower bound of a marker's image centre.

    Attributes
    ----------
    sigma_x, sigma_y : float
        Lower bounds of the standard deviation of an unbiased estimate of the
        centre's column and row, px.
    sigma : float
        Their RMS, ``sqrt((sigma_x^2 + sigma_y^2) / 2)``, px: the bound of the
        per-coordinate RMS error.
    fisher : (p, p) float64
        Fisher information of the parameters ``params`` (units: 1 / (unit_i unit_j)).
    params : tuple of str
        Parameter names, ``("x", "y", "amplitude", "background", "radius")``:
        px, px, relative scale of the signal, DN, image px.
    n_pixels : int
        Pixels of the window the information is summed over.
    n_saturated : int
        Of those, pixels at or above full scale (given zero information).
    step_change : float
        Relative change of ``sigma`` when the finite-difference step is
        halved (NaN when not checked); below 0.02 means the derivatives
        have converged.
    """

    sigma_x: float
    sigma_y: float
    sigma: float
    fisher: np.ndarray
    params: tuple[str, ...]
    n_pixels: int
    n_saturated: int
    step_change: float = float("nan")


def fisher_information(derivatives: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Fisher information of independent Gaussian pixels with known variance.

    Parameters
    ----------
    derivatives : (p, n) float
        Derivative of each pixel's expected value with respect to each
        parameter, DN per unit of the parameter.
    variance : (n,) float
        Each pixel's noise variance, DN^2; ``inf`` gives a pixel no
        information (for example a saturated one).

    Returns
    -------
    (p, p) float64
        ``F = D diag(1 / v) D^T``.

    Raises
    ------
    CRBInputError
        For mismatched shapes, non-finite derivatives or a variance that is
        not positive.

    Examples
    --------
    >>> fisher_information(np.array([[1.0, 2.0]]), np.array([1.0, 4.0]))
    array([[2.]])
    """
    d = np.asarray(derivatives, dtype=np.float64)
    v = np.asarray(variance, dtype=np.float64)
    if d.ndim != 2:
        raise CRBInputError(f"derivatives must be (p, n), got shape {d.shape}")
    if v.shape != (d.shape[1],):
        raise CRBInputError(f"variance must be ({d.shape[1]},) to match derivatives {d.shape}, "
                            f"got shape {v.shape}")
    if not np.all(np.isfinite(d)):
        raise CRBInputError("derivatives have non-finite values")
    if not np.all(v > 0):
        raise CRBInputError("variance must be positive (inf for no information)")
    w = 1.0 / v
    return (d * w) @ d.T


def pixel_variance_dn2(signal_e: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Noise variance of pixels read out by ``sensor``, DN^2.

    Parameters
    ----------
    signal_e : (...) float
        Expected signal electrons on top of the sensor's background.
    sensor : Sensor

    Returns
    -------
    (...) float64
        ``gain^2 (S + B) + gain^2 read^2 + 1/12``.
    """
    g = sensor.gain_dn_per_e
    s = np.asarray(signal_e, dtype=np.float64)
    return g * g * (s + sensor.background_e + sensor.read_noise_e**2) + 1.0 / 12.0


def _check(camera: Camera, frame: SceneFrame, marker: int, step_px: float) -> None:
    if not isinstance(camera, Camera):
        raise CRBInputError(f"camera must be a calib.Camera, got {type(camera).__name__}")
    if not isinstance(frame, SceneFrame):
        raise CRBInputError(f"frame must be a SceneFrame, got {type(frame).__name__}")
    if int(marker) != marker or not 0 <= marker < frame.n_markers:
        raise CRBInputError(f"marker must be a row of the frame, 0 .. {frame.n_markers - 1}, "
                            f"got {marker}")
    if not np.all(np.isfinite(frame.positions[marker])):
        raise CRBInputError(f"marker {marker} is absent from the frame (NaN position)")
    if not (np.isfinite(step_px) and 0 < step_px <= 0.5):
        raise CRBInputError(f"step_px must be in (0, 0.5], got {step_px}")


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
            raise CRBInputError(f"marker {self.i} is not in the camera's view")
        t = sig.truth.iloc[row[0]]
        dense = sig.dense().ravel()
        return (dense if self.flat is None else dense[self.flat]), t


def _window(own_e: np.ndarray, shape: tuple[int, int], margin_px: int) -> np.ndarray:
    """Flat indices of the pixels with the marker's signal, grown by ``margin_px``."""
    m = (own_e.reshape(shape) > _NEGLIGIBLE_E).astype(np.uint8)
    k = 2 * margin_px + 1
    m = cv2.dilate(m, np.ones((k, k), np.uint8))
    return np.flatnonzero(m.ravel())


def _derivatives(render: _Renderer, base_e: np.ndarray, own_e: np.ndarray, step_px: float):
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


def _bound(derivs: np.ndarray, variance: np.ndarray):
    F = fisher_information(derivs, variance)
    cov = np.linalg.inv(F)
    sx, sy = np.sqrt(cov[0, 0]), np.sqrt(cov[1, 1])
    return F, float(sx), float(sy), float(np.sqrt(0.5 * (sx * sx + sy * sy)))


def centre_crb(camera: Camera, frame: SceneFrame, marker: int, optics: Optics = Optics(),
               sensor: Sensor = Sensor(), step_px: float = 0.01, margin_px: int = 2,
               check_step: bool = True) -> CRB:
    """Cramér-Rao lower bound of the image centre of one rendered marker.

    Parameters
    ----------
    camera : Camera
    frame : SceneFrame
        The scene; the other markers, tape and occluders are rendered with it
        (their light is known, not estimated).
    marker : int
        Row of ``frame`` whose centre is bounded.
    optics : Optics
        As rendered; derivatives use at least 8 x 8 rays a pixel.
    sensor : Sensor
        Exposure, gain and noise.
    step_px : float
        Finite-difference step: image move of the centre and of the radius, px.
    margin_px : int
        Pixels around the marker's light (expected signal above 1e-3 e-)
        added to the window (they inform the background).
    check_step : bool
        Also compute the bound with half the step and report the relative
        change in :attr:`CRB.step_change`.

    Returns
    -------
    CRB
        ``sigma_x``, ``sigma_y``, ``sigma`` in px.

    Raises
    ------
    CRBInputError
        For a bad argument, a marker out of view, or a marker with no
        unsaturated light.

    Examples
    --------
    >>> cam = Camera.look_at("c", (160, 120), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
    >>> fr = SceneFrame(positions=[[0.01, 0.0, 1.0]], radius_m=0.005)
    >>> b = centre_crb(cam, fr, 0, sensor=Sensor(bit_depth=12, marker_peak_e=230))
    >>> bool(0.001 < b.sigma < 0.05)
    True
    """
    _check(camera, frame, marker, step_px)
    if not isinstance(optics, Optics):
        raise CRBInputError(f"optics must be an Optics, got {type(optics).__name__}")
    if not isinstance(sensor, Sensor):
        raise CRBInputError(f"sensor must be a Sensor, got {type(sensor).__name__}")
    opt = replace(optics, samples=max(8, int(optics.samples)))
    render = _Renderer(camera, frame, marker, opt, sensor)
    base, _ = render()
    pos = frame.positions.copy()
    pos[marker] = np.nan
    rest = render_signal(camera, replace(frame, positions=pos), opt, sensor).dense().ravel()
    own = base - rest
    flat = _window(own, (camera.height, camera.width), int(margin_px))
    render.flat = flat
    base, own = base[flat], own[flat]
    variance = pixel_variance_dn2(base, sensor)
    saturated = sensor.expected_dn(base) >= sensor.max_dn
    variance = np.where(saturated, np.inf, variance)
    if saturated.all():
        raise CRBInputError(f"marker {marker}: every pixel of its image is saturated")
    F, sx, sy, s = _bound(_derivatives(render, base, own, step_px), variance)
    change = float("nan")
    if check_step:
        _, _, _, s2 = _bound(_derivatives(render, base, own, step_px / 2), variance)
        change = abs(s2 / s - 1.0)
        if change > 0.02:
            log.warning("centre_crb: bound changes by %.1f%% when the step is halved", 100 * change)
    return CRB(sigma_x=sx, sigma_y=sy, sigma=s, fisher=F, params=CRB_PARAMS,
               n_pixels=len(flat), n_saturated=int(saturated.sum()), step_change=change)
