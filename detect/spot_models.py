"""Spot models for the model-fit estimators: value and Jacobian over pixel windows.

- :func:`gaussian_spot`: a circular Gaussian integrated over each pixel's
  square (:func:`mocap.spots.pixel_gaussian` along each axis). Parameters: centre
  ``(x0, y0)`` px, total flux DN, background DN, width px.
- :func:`disc_spot`: the image of a retroreflective sphere: a disc whose
  brightness falls as ``cos(theta) ** limb_exponent`` towards its rim, blurred
  by a Gaussian of fixed width (PSF and the pixel's square, variance 1/12
  px^2). Parameters: centre, central brightness DN, background DN, radius px.
  Its radial profile is a tabulated exact convolution (:func:`_disc_table`),
  interpolated bicubically.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.interpolate import RectBivariateSpline
from scipy.special import i0e

from mocap.spots import pixel_gaussian

__all__ = ["MIN_WIDTH_PX", "Q_RANGE", "disc_spot", "gaussian_spot"]

MIN_WIDTH_PX = 0.2
"""Smallest Gaussian width or disc radius a fit may take, px."""


def gaussian_spot(params: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                  jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Pixel-integrated circular Gaussian spots on a flat background, and their Jacobian.

    Parameters
    ----------
    params : (k, 5) float
        ``(x0, y0, A, b, s)``: centre column and row px, total flux DN,
        background DN, standard deviation px.
    xs, ys : (k, S) float
        Pixel-centre columns and rows of each window, px.
    jacobian : bool
        Also return the derivatives.

    Returns
    -------
    mu : (k, S, S) float64
        ``b + A * gx[col] * gy[row]`` with ``gx = Phi((x + 1/2 - x0) / s) -
        Phi((x - 1/2 - x0) / s)``, DN; indexed ``[blob, row, col]``.
    jac : (k, S, S, 5) float64 or None
        ``d mu / d params``.
    """
    x0, y0, A, b, s = (params[:, j] for j in range(5))

    def axis(c, c0):
        if not jacobian:
            return pixel_gaussian(c, c0[:, None], s[:, None]), None, None
        return pixel_gaussian(c, c0[:, None], s[:, None], derivatives=True)

    gx, dgx_dc, dgx_ds = axis(xs, x0)
    gy, dgy_dc, dgy_ds = axis(ys, y0)
    G = gy[:, :, None] * gx[:, None, :]
    mu = b[:, None, None] + A[:, None, None] * G
    if not jacobian:
        return mu, None
    Ab = A[:, None, None]
    jac = np.stack([
        Ab * gy[:, :, None] * dgx_dc[:, None, :],
        Ab * dgy_dc[:, :, None] * gx[:, None, :],
        G,
        np.ones_like(G),
        Ab * (gy[:, :, None] * dgx_ds[:, None, :] + dgy_ds[:, :, None] * gx[:, None, :]),
    ], axis=-1)
    return mu, jac


Q_RANGE = (0.01, 4.0)  # blur / radius covered by the disc table
_TABLE_REACH = 8.0  # the table's profile reaches 1 + 8 q radii
_TAU_NODES = np.linspace(0.0, 1.0, 384)


_LQ_NODES = np.linspace(np.log(Q_RANGE[0]), np.log(Q_RANGE[1]), 48)


@lru_cache(maxsize=8)
def _disc_table(limb_exponent: float) -> np.ndarray:
    """Radial profile of a limb-darkened disc blurred by a circular Gaussian, tabulated.

    ``h(t; q) = int_0^1 (1 - u^2)^(e/2) (u / q^2) exp(-(t^2 + u^2) / (2 q^2)) I0(t u / q^2) du``,
    the 2-D convolution of the unit disc's profile (1 at its centre) with a
    Gaussian of standard deviation ``q`` (both in radii), on a grid of
    ``(log q, tau)`` with ``tau = t / (1 + 8 q)`` in [0, 1]. Gauss-Legendre
    quadrature in ``u = sin(phi)`` (smooth at the rim); flux is kept to 5e-5.
    Built once per exponent (about 0.3 s).

    Returns
    -------
    (4, n_q, n_tau) float64
        ``h, dh/dlog q, dh/dtau, d2h/dlog q dtau`` at the nodes, of the bicubic
        interpolating spline: a bicubic Hermite interpolation of them
        reproduces the spline exactly.
    """
    tau = _TAU_NODES
    H = np.empty((len(_LQ_NODES), len(tau)))
    for i, q in enumerate(np.exp(_LQ_NODES)):  # a loop over the table's 48 rows
        t = tau * (1.0 + _TABLE_REACH * q)
        n = int(np.clip(np.ceil(np.pi / 2 / (q / 3)), 48, 480))
        node, wt = np.polynomial.legendre.leggauss(n)
        phi = (node + 1.0) * np.pi / 4.0
        u = np.sin(phi)
        wt = wt * np.pi / 4.0 * np.cos(phi) ** (limb_exponent + 1.0)
        kern = (u / q**2)[None, :] * np.exp(-(t[:, None] - u[None, :]) ** 2 / (2 * q * q)) \
            * i0e(t[:, None] * u[None, :] / q**2)
        H[i] = kern @ wt
    spl = RectBivariateSpline(_LQ_NODES, tau, H, kx=3, ky=3)
    return np.stack([spl(_LQ_NODES, tau, dx=dx, dy=dy) for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1))])


def _hermite_basis(x: np.ndarray, nodes: np.ndarray):
    """Cell index, step and cubic Hermite basis (values and x-derivatives) on uniform nodes."""
    step = nodes[1] - nodes[0]
    i = np.clip(((x - nodes[0]) / step).astype(np.int64), 0, len(nodes) - 2)
    u = (x - nodes[i]) / step
    u2, u3 = u * u, u * u * u
    val = (2 * u3 - 3 * u2 + 1, (u3 - 2 * u2 + u) * step, -2 * u3 + 3 * u2, (u3 - u2) * step)
    der = ((6 * u2 - 6 * u) / step, 3 * u2 - 4 * u + 1, (6 * u - 6 * u2) / step, 3 * u2 - 2 * u)
    return i, val, der


def _profile(table: np.ndarray, lq: np.ndarray, tau: np.ndarray, derivatives: bool):
    """The tabulated profile and its derivatives in ``tau`` and ``log q`` at each window pixel.

    Bicubic Hermite interpolation of the table: first along ``log q`` for
    each window (one row per window), then along ``tau`` for its pixels.

    Parameters
    ----------
    table : (4, n_q, n_tau) float
        From :func:`_disc_table`.
    lq : (k,) float
        ``log(q)`` of each window, within the table.
    tau : (k, S, S) float in [0, 1]
    derivatives : bool
        Also return ``dh/dtau`` and ``dh/dlog q`` (else None).
    """
    k = len(lq)
    iq, bq, dq = _hermite_basis(lq, _LQ_NODES)
    T, Tq, Tt, Tqt = table

    def along_q(v, dv, basis):  # (k, n_tau) rows from the values and q-derivatives
        return ((basis[0][:, None] * v[iq] + basis[1][:, None] * dv[iq])
                + (basis[2][:, None] * v[iq + 1] + basis[3][:, None] * dv[iq + 1]))

    flat = tau.reshape(k, -1)
    it, bt, dt = _hermite_basis(flat, _TAU_NODES)
    off = (np.arange(k) * len(_TAU_NODES))[:, None]
    j0, j1 = (it + off).ravel(), (it + 1 + off).ravel()

    def along_t(v, dv, basis):
        v, dv = v.ravel(), dv.ravel()
        out = basis[0] * v[j0].reshape(flat.shape) + basis[1] * dv[j0].reshape(flat.shape) \
            + basis[2] * v[j1].reshape(flat.shape) + basis[3] * dv[j1].reshape(flat.shape)
        return out.reshape(tau.shape)

    rows, rows_t = along_q(T, Tq, bq), along_q(Tt, Tqt, bq)
    h = along_t(rows, rows_t, bt)
    if not derivatives:
        return h, None, None
    h_tau = along_t(rows, rows_t, dt)
    h_lq = along_t(along_q(T, Tq, dq), along_q(Tt, Tqt, dq), bt)
    return h, h_tau, h_lq


def disc_spot(params: np.ndarray, xs: np.ndarray, ys: np.ndarray, blur_px: float = 0.66,
              limb_exponent: float = 1.0,
              jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Blurred, limb-darkened discs on a flat background, and their Jacobian.

    Parameters
    ----------
    params : (k, 5) float
        ``(x0, y0, A, b, R)``: centre column and row px, the unblurred
        disc's central brightness DN, background DN, disc radius px.
    xs, ys : (k, S) float
        Pixel-centre columns and rows of each window, px.
    blur_px : float
        Standard deviation of the Gaussian the disc is blurred by, px: the
        point-spread function and the pixel's own extent together
        (``sqrt(psf^2 + 1/12)``).
    limb_exponent : float
        The disc's brightness is ``(1 - rho^2 / R^2) ** (limb_exponent / 2)``:
        ``cos(theta) ** limb_exponent`` on a sphere lit and seen from the lens.
    jacobian : bool
        Also return the derivatives.

    Returns
    -------
    mu : (k, S, S) float64
        Model DN, indexed ``[blob, row, col]``.
    jac : (k, S, S, 5) float64 or None
        ``d mu / d params``.
    """
    table = _disc_table(float(limb_exponent))
    x0, y0, A, b, R = (params[:, j, None, None] for j in range(5))
    dx = xs[:, None, :] - x0
    dy = ys[:, :, None] - y0
    r = np.sqrt(dx * dx + dy * dy)
    q = blur_px / R
    reach = 1.0 + _TABLE_REACH * q
    t = r / R
    h, h_tau, h_lq = _profile(table, np.log(np.clip(q[:, 0, 0], *Q_RANGE)),
                              np.minimum(t / reach, 1.0), jacobian)
    mu = b + A * h
    if not jacobian:
        return mu, None
    h_tau = np.where(t < reach, h_tau, 0.0)
    h_t = h_tau / reach
    h_q = h_lq / q - h_tau * _TABLE_REACH * t / reach**2
    with np.errstate(invalid="ignore", divide="ignore"):
        d_r = np.where(r > 1e-12, A * h_t / (R * np.maximum(r, 1e-300)), 0.0)  # d mu/dr / r
    jac = np.stack([
        -d_r * dx,
        -d_r * dy,
        np.broadcast_to(h, mu.shape),
        np.ones_like(mu),
        -A * (h_t * t + h_q * q) / R,
    ], axis=-1)
    return mu, jac
