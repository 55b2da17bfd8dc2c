"""The pixel-integrated Gaussian: the share of a blurred point's light that each pixel collects.

A 1-D Gaussian of standard deviation ``s`` centred at ``c`` puts the share::

    w(p) = Phi((p + 1/2 - c) / s) - Phi((p - 1/2 - c) / s)

of its light in the pixel centred at ``p`` (pixel edges at ``p +- 1/2``;
``Phi`` the standard normal distribution function). A circular 2-D Gaussian
is separable: the share of the pixel ``(col, row)`` is ``w_x(col) w_y(row)``.
The spot models of the detector, the simulator's point-spread function and
glints, and the taped-sphere fit all use :func:`pixel_gaussian`.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

__all__ = ["pixel_gaussian"]

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


def pixel_gaussian(pixels_px: np.ndarray | float, centres_px: np.ndarray | float,
                   sigma_px: np.ndarray | float, derivatives: bool = False
                   ) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Share of a 1-D Gaussian's integral that falls in each unit-wide pixel, and its derivatives.

    The arguments broadcast against each other (numpy rules), so a column of
    pixels and a row of centres give the (pixels, centres) matrix.

    Parameters
    ----------
    pixels_px : array_like of float
        Pixel centres, px (the pixel spans ``p - 1/2 .. p + 1/2``).
    centres_px : array_like of float
        Centres of the Gaussians, px, same axis as ``pixels_px``.
    sigma_px : array_like of float
        Standard deviations, px, > 0.
    derivatives : bool
        Also return the derivatives with respect to the centre and to sigma.

    Returns
    -------
    w : ndarray of float64
        ``Phi((p + 1/2 - c) / s) - Phi((p - 1/2 - c) / s)``, in [0, 1], of
        the broadcast shape (dimensionless).
    dw_dc : ndarray of float64
        Only with ``derivatives``: ``d w / d c``, 1 / px.
    dw_ds : ndarray of float64
        Only with ``derivatives``: ``d w / d s``, 1 / px.

    Examples
    --------
    >>> w = pixel_gaussian(np.arange(-5.0, 6.0), 0.0, 1.0)
    >>> round(float(w.sum()), 6), round(float(w[5]), 4)
    (1.0, 0.3829)
    """
    p = np.asarray(pixels_px, dtype=np.float64)
    c = np.asarray(centres_px, dtype=np.float64)
    s = np.asarray(sigma_px, dtype=np.float64)
    hi = (p + 0.5 - c) / s
    lo = (p - 0.5 - c) / s
    w = ndtr(hi) - ndtr(lo)
    if not derivatives:
        return w
    p_hi = _INV_SQRT_2PI * np.exp(-0.5 * hi * hi)
    p_lo = _INV_SQRT_2PI * np.exp(-0.5 * lo * lo)
    return w, -(p_hi - p_lo) / s, -(hi * p_hi - lo * p_lo) / s
