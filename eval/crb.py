"""The Cramér-Rao lower bound of a marker's image centre, from its expected image and derivatives.

No unbiased estimator of a marker's centre can have a variance below the
inverse of the Fisher information of its image. For independent pixels with
expected value ``mu_i(theta)`` (DN) and variance ``v_i`` (DN^2) the Fisher
information of the parameters ``theta`` is::

    F = sum_i (d mu_i / d theta) (d mu_i / d theta)^T / v_i

(the Gaussian approximation of the pixel noise, exact for pure Poisson noise
in the limit of many electrons, and what the read-out's Poisson + Gaussian
+ rounding noise gives per pixel). The variance is the sensor's::

    v = gain^2 (S + B) + gain^2 read^2 + 1/12        (DN^2)

with ``S`` the signal and ``B`` the background electrons. The parameters are
the centre as an image shift ``(x, y)`` (px) and three nuisances: the
marker's brightness (a scale of its signal), the background (an additive
DN) and its radius (image px).

This module holds the statistics only and takes arrays: :func:`image_crb`
bounds the centre from the mean image, the derivative images and the noise
model. The images come from the simulator
(:func:`datasets.crb_images.crb_images`); :func:`centre_crb` does both for
one marker of a scene frame (it imports the simulator when called).

Saturated pixels (expected DN at or above full scale) carry no information
about the centre: they are given zero information, so the bound of a
saturated marker is that of its unsaturated flanks. Clipping at zero and the
rounding's non-Gaussian shape are ignored (the rounding is in the variance).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np

from mocap.errors import MocapError

if TYPE_CHECKING:  # the simulator's types, for the convenience only
    from calib.camera import Camera
    from datasets.geometry import SceneFrame
    from datasets.render import Optics
    from datasets.sensor import Sensor

__all__ = ["CRB", "CRB_PARAMS", "CRBInputError", "NoiseModel", "centre_crb", "fisher_information",
           "image_crb", "pixel_variance_dn2"]

log = logging.getLogger(__name__)

CRB_PARAMS = ("x", "y", "amplitude", "background", "radius")
"""Parameters of :func:`centre_crb`, in the order of :attr:`CRB.fisher`."""


class NoiseModel(Protocol):
    """What the pixel variance needs of a sensor (a :class:`datasets.sensor.Sensor` has it)."""

    @property
    def gain_dn_per_e(self) -> float:
        """DN per electron."""

    background_e: float
    read_noise_e: float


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


def pixel_variance_dn2(signal_e: np.ndarray, sensor: NoiseModel) -> np.ndarray:
    """Noise variance of pixels read out by ``sensor``, DN^2.

    Parameters
    ----------
    signal_e : (...) float
        Expected signal electrons on top of the sensor's background.
    sensor : NoiseModel
        Gain (DN per electron), background and read noise (electrons), as
        :class:`datasets.sensor.Sensor` has them.

    Returns
    -------
    (...) float64
        ``gain^2 (S + B) + gain^2 read^2 + 1/12``.
    """
    g = sensor.gain_dn_per_e
    s = np.asarray(signal_e, dtype=np.float64)
    return g * g * (s + sensor.background_e + sensor.read_noise_e**2) + 1.0 / 12.0


def _bound(derivs: np.ndarray, variance: np.ndarray):
    F = fisher_information(derivs, variance)
    cov = np.linalg.inv(F)
    sx, sy = np.sqrt(cov[0, 0]), np.sqrt(cov[1, 1])
    return F, float(sx), float(sy), float(np.sqrt(0.5 * (sx * sx + sy * sy)))


def image_crb(mean_e: np.ndarray, derivatives: np.ndarray, noise: NoiseModel,
              saturated: np.ndarray | None = None, params: tuple[str, ...] = CRB_PARAMS) -> CRB:
    """Cramér-Rao lower bound of an image centre from its mean image and derivative images.

    Parameters
    ----------
    mean_e : (n,) float
        Expected signal of each pixel of the window, electrons (on top of
        the sensor's background).
    derivatives : (p, n) float
        Derivative of each pixel's expected DN with respect to each
        parameter, DN per unit of the parameter; rows 0 and 1 the centre's
        column and row (px).
    noise : NoiseModel
        The read-out's noise (:func:`pixel_variance_dn2`).
    saturated : (n,) bool, optional
        Pixels at or above full scale: given no information.
    params : tuple of str
        Names of the ``p`` parameters.

    Returns
    -------
    CRB
        ``sigma_x``, ``sigma_y``, ``sigma`` in px; ``step_change`` NaN.

    Raises
    ------
    CRBInputError
        For mismatched shapes, every pixel saturated, or derivatives that
        are not finite.

    Examples
    --------
    >>> from types import SimpleNamespace
    >>> noise = SimpleNamespace(gain_dn_per_e=1.0, background_e=0.0, read_noise_e=0.0)
    >>> d = np.array([[1.0, -1.0, 0.0], [0.0, 1.0, 1.0]])
    >>> round(image_crb(np.array([1.0, 1.0, 1.0]), d, noise, params=("x", "y")).sigma_x, 4)
    0.8498
    """
    mean = np.asarray(mean_e, dtype=np.float64)
    d = np.asarray(derivatives, dtype=np.float64)
    if mean.ndim != 1 or d.ndim != 2 or d.shape != (len(params), len(mean)) or len(params) < 2:
        raise CRBInputError(f"mean_e (n,) and derivatives ({len(params)}, n) for params {params} "
                            f"(x and y first) are needed, got shapes {mean.shape} and {d.shape}")
    sat = np.zeros(len(mean), dtype=bool) if saturated is None else np.asarray(saturated, dtype=bool)
    if sat.shape != mean.shape:
        raise CRBInputError(f"saturated must be {mean.shape}, got shape {sat.shape}")
    if sat.all():
        raise CRBInputError("every pixel of the image is saturated")
    variance = np.where(sat, np.inf, pixel_variance_dn2(mean, noise))
    F, sx, sy, s = _bound(d, variance)
    return CRB(sigma_x=sx, sigma_y=sy, sigma=s, fisher=F, params=tuple(params), n_pixels=len(mean),
               n_saturated=int(sat.sum()))


def centre_crb(camera: Camera, frame: SceneFrame, marker: int, optics: Optics | None = None,
               sensor: Sensor | None = None, step_px: float = 0.01, margin_px: int = 2,
               check_step: bool = True) -> CRB:
    """Cramér-Rao lower bound of the image centre of one rendered marker.

    Renders the images with :func:`datasets.crb_images.crb_images` (the
    simulator, imported here), then bounds the centre with :func:`image_crb`.

    Parameters
    ----------
    camera : Camera
    frame : SceneFrame
        The scene; the other markers, tape and occluders are rendered with it
        (their light is known, not estimated).
    marker : int
        Row of ``frame`` whose centre is bounded.
    optics : Optics, optional
        As rendered (default ``Optics()``); derivatives use at least 8 x 8 rays a pixel.
    sensor : Sensor, optional
        Exposure, gain and noise (default ``Sensor()``).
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
    >>> from calib.camera import Camera
    >>> from datasets.geometry import SceneFrame
    >>> from datasets.sensor import Sensor
    >>> cam = Camera.look_at("c", (160, 120), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
    >>> fr = SceneFrame(positions=[[0.01, 0.0, 1.0]], radius_m=0.005)
    >>> b = centre_crb(cam, fr, 0, sensor=Sensor(bit_depth=12, marker_peak_e=230))
    >>> bool(0.001 < b.sigma < 0.05)
    True
    """
    from datasets.crb_images import crb_images
    from datasets.errors import SceneError
    from datasets.render import Optics
    from datasets.sensor import Sensor

    optics = Optics() if optics is None else optics
    sensor = Sensor() if sensor is None else sensor
    try:
        img = crb_images(camera, frame, marker, optics, sensor, step_px, margin_px, half_step=check_step)
    except SceneError as e:
        raise CRBInputError(str(e)) from None
    try:
        b = image_crb(img.signal_e, img.derivatives, sensor, img.saturated, img.params)
    except CRBInputError as e:
        raise CRBInputError(f"marker {marker}: {e}") from None
    if not check_step:
        return b
    half = image_crb(img.signal_e, img.derivatives_half_step, sensor, img.saturated, img.params)
    change = abs(half.sigma / b.sigma - 1.0)
    if change > 0.02:
        log.warning("centre_crb: bound changes by %.1f%% when the step is halved", 100 * change)
    return replace(b, step_change=float(change))
