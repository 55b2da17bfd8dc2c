"""Smooth maps of light for the simulator's camera effects: a segment's smear, vignetting, a ramp.

Used by :mod:`datasets.camera_effects`: the light of a view smeared along a segment
(motion blur within the exposure, a flare tail) by the segment's exact transfer
function, the ``cos^4``-like fall-off of a lens (vignetting) and a linear ramp of
ambient light.
"""

from __future__ import annotations

import numpy as np

__all__ = ["line_convolve", "ramp", "vignetting_map"]


def line_convolve(img: np.ndarray, dx: float, dy: float, centred: bool, fade: float = 0.0) -> np.ndarray:
    """Light spread along a segment ``(dx, dy)`` px, convolved exactly in the Fourier domain.

    The segment runs from ``-d/2`` to ``+d/2`` (``centred``) or from 0 to ``d``, with
    weights ``exp(-fade * t)`` for ``t`` in [0, 1] along it, normalised to keep the light.
    The transfer function of the continuous segment is used (no interpolation of
    pixels, which would blur by a further 1/6 px^2), on an image padded by the
    segment's length so nothing wraps round.

    Parameters
    ----------
    img : (height, width) float64
        Light, electrons.
    dx, dy : float
        The segment, px.
    centred : bool
        Centred on each pixel's light (else starting at it).
    fade : float
        Fall-off of the weights along the segment (0: even).

    Returns
    -------
    (height, width) float64, electrons.
    """
    h, w = img.shape
    pad = int(np.ceil(np.hypot(dx, dy))) + 8
    H, W = h + 2 * pad, w + 2 * pad
    ky = np.fft.fftfreq(H)[:, None]
    kx = np.fft.rfftfreq(W)[None, :]
    b = 2 * np.pi * (kx * dx + ky * dy)
    if fade == 0.0:
        tf = np.sinc(b / (2 * np.pi)).astype(complex)
        if not centred:
            tf = tf * np.exp(-0.5j * b)
    else:
        z = fade + 1j * b
        tf = (1 - np.exp(-z)) / z * (fade / (1 - np.exp(-fade)))
        if centred:
            tf = tf * np.exp(0.5j * b)
    f = np.fft.rfft2(np.pad(img, pad), s=(H, W))
    return np.fft.irfft2(f * tf, s=(H, W))[pad:pad + h, pad:pad + w]


def vignetting_map(shape: tuple[int, int], corner: float) -> np.ndarray:
    """Relative brightness ``1 / (1 + (r / r0)^2)^2`` with ``corner`` at the image corners.

    Parameters
    ----------
    shape : (int, int)
        ``(height, width)``.
    corner : float
        Brightness at the corner pixels' centres, (0, 1].

    Returns
    -------
    (height, width) float64, 1 at the image centre.
    """
    h, w = shape
    yy, xx = np.ogrid[:h, :w]
    r2 = (xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2
    rc2 = ((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2
    if corner >= 1 or rc2 == 0:
        return np.ones(shape)
    r02 = rc2 / (corner ** -0.5 - 1.0)
    return 1.0 / (1.0 + r2 / r02) ** 2


def ramp(shape: tuple[int, int], top_e: float, angle_deg: float) -> np.ndarray:
    """A linear ramp rising from 0 to ``top_e`` across the image along ``angle_deg``.

    Parameters
    ----------
    shape : (int, int)
        ``(height, width)``.
    top_e : float
        Value at the far corner, electrons.
    angle_deg : float
        Direction of the rise, degrees from +x towards +y.

    Returns
    -------
    (height, width) float64, electrons.
    """
    h, w = shape
    a = np.radians(angle_deg)
    yy, xx = np.ogrid[:h, :w]
    s = xx * np.cos(a) + yy * np.sin(a)
    lo, hi = s.min(), s.max()
    return top_e * (s - lo) / (hi - lo) if hi > lo else np.zeros(shape)
