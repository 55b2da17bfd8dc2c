"""What the pixel noise does not explain: a blob's light that is not symmetric about its centre.

The pixel noise (:mod:`detect.pixel_noise`) gives a centre's scatter when the
spot is what the estimator assumes: symmetric about the marker's centre. A
real camera's spot often is not: a flare tail or a halo thrown to one side,
compression's smear along a block, the tail of a neighbour, a hot pixel in
the window. All of them add light far from the centre, in the spot's faint
outskirts, and pull every light-weighted centre (centroids, spot fits)
towards it, by as much as tenths of a pixel (the simulator's ``haloed``
preset: 0.16-0.22 px, 10-100 times the pixel noise).

The test: the background-subtracted centroid of the whole window (the
blob's pixels and those within 1 px) against the centroid of its **core**,
the same weights less :data:`CORE_LEVEL` of the blob's peak (so only the
pixels above a fifth of the peak count, and those less). For a symmetric
spot both estimate the same centre, and their difference ``d`` is noise of
variance ``var_core - var_whole`` (the whole window's centroid is the more
efficient of two estimators of one centre, so the variance of their
difference is the difference of their variances, to first order); both
variances follow from the pixel-noise model. Light added in the outskirts
moves the whole centroid and hardly the core's. A difference larger than
:data:`GATE_SIGMA` times its noise is taken for such light, and its excess
``d^2 - var(d)`` (per axis) is added to the variance of the light-weighted
estimators; a smaller one counts for nothing (on a symmetric spot, a 4-sigma
difference has a chance of 3e-4 per blob, so the clean frames' ``sigma`` is
unchanged).

:meth:`WindowTerms.disagreement` applies the same test to a spot fit against
the windowed centroid (the fit being the more efficient of the two), for a
fit whose model is not the spot.

What it does not see: a smooth gradient of the light across the whole spot
(vignetting) moves core and whole alike; a symmetric misfit moves neither.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detect.reduce import nan_to_zero
from detect.window_stats import CORE_LEVEL, GATE_SIGMA, MIN_CORE_PX, window_stats

__all__ = ["CORE_LEVEL", "GATE_SIGMA", "MIN_CORE_PX", "WindowTerms", "core_excess", "window_terms"]




def _centroid(w: np.ndarray, xx: np.ndarray, yy: np.ndarray, v: np.ndarray):
    with np.errstate(invalid="ignore", divide="ignore"):
        sw = w.sum(axis=(1, 2))
        x = (w * xx).sum(axis=(1, 2)) / sw
        y = (w * yy).sum(axis=(1, 2)) / sw
        d2 = 0.5 * ((xx - x[:, None, None]) ** 2 + (yy - y[:, None, None]) ** 2)
        var = (d2 * np.where(w > 0, v, 0.0)).sum(axis=(1, 2)) / sw**2
    return x, y, var


def core_excess(w: np.ndarray, xx: np.ndarray, yy: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Per window, the variance the core-whole test adds (see the module), px^2 per axis.

    Parameters
    ----------
    w : (k, s, s) float64
        The whole centroid's weights (background-subtracted, >= 0; 0 outside the window), DN.
    xx, yy : (k, s, s) float64
        Pixel coordinates, px.
    v : (k, s, s) float64
        The pixels' noise variance, DN^2.

    Returns
    -------
    (k,) float64
        ``d^2 - var(d)`` where the difference is significant, else 0 (0 where undefined).
    """
    k = len(w)
    if k == 0:
        return np.zeros(0)
    flat = w.reshape(k, -1)
    at = np.argmax(flat, axis=1) if w.size else np.zeros(0, np.int64)
    peak = flat[np.arange(k), at]
    core = np.maximum(w - CORE_LEVEL * peak[:, None, None], 0.0)
    x, y, var = _centroid(w, xx, yy, v)
    xc, yc, var_c = _centroid(core, xx, yy, v)
    with np.errstate(invalid="ignore", divide="ignore"):
        # the core's level moves with the peak pixel's noise: d(core centre)/d(level)
        inside = core > 0
        sc = core.sum(axis=(1, 2))
        gx = -np.where(inside, xx - xc[:, None, None], 0.0).sum(axis=(1, 2)) / sc
        gy = -np.where(inside, yy - yc[:, None, None], 0.0).sum(axis=(1, 2)) / sc
        v_peak = v.reshape(k, -1)[np.arange(k), at]
        d2 = 0.5 * ((x - xc) ** 2 + (y - yc) ** 2)
        vd = np.maximum(var_c - var, 0.0) + CORE_LEVEL**2 * v_peak * 0.5 * (gx**2 + gy**2)
        big = inside.sum(axis=(1, 2)) >= MIN_CORE_PX
        out = np.where(big & (d2 > GATE_SIGMA**2 * vd), d2 - vd, 0.0)
    return nan_to_zero(out)


@dataclass(frozen=True, eq=False)
class WindowTerms:
    """Per blob: the whole window's centroid (px) and the core-whole excess variance (px^2).

    Attributes
    ----------
    x, y : (n,) float64
        The background-subtracted centroid over the blob and its 1-px surroundings, px
        (what ``grey_com_bg`` computes with the ``noise`` threshold).
    var : (n,) float64
        Its pixel-noise variance per axis, px^2.
    big : (n,) bool
        The core has at least :data:`MIN_CORE_PX` pixels (smaller spots are not tested:
        the centroid's own pixel locking would be taken for the other's misfit).
    excess : (n,) float64
        :func:`core_excess` of each blob, px^2 per axis.
    """

    x: np.ndarray
    y: np.ndarray
    var: np.ndarray
    excess: np.ndarray
    big: np.ndarray

    def disagreement(self, x: np.ndarray, y: np.ndarray, var: np.ndarray) -> np.ndarray:
        """What another estimator owes its difference from the windowed centroid, px^2 per axis.

        ``x, y`` (n,) px are its centres and ``var`` (n,) px^2 their variance; the
        result is 0 where the difference is not significant. For an estimator more
        efficient than the centroid (a spot fit) both estimate the same centre when
        its model holds, and their difference has the variance ``var_centroid - var``
        (to first order); a difference beyond :data:`GATE_SIGMA` of that is the
        model's misfit (a Gaussian on a saturated disc's flanks, a clip the model does
        not know), and its excess is added as in the core-whole test.
        """
        with np.errstate(invalid="ignore"):
            d2 = 0.5 * ((x - self.x) ** 2 + (y - self.y) ** 2)
            vd = np.maximum(self.var - var, 0.0)
            out = np.where(self.big & (d2 > GATE_SIGMA**2 * vd), d2 - vd, 0.0)
        return nan_to_zero(out)


def window_terms(blobs, noise) -> WindowTerms:
    """:class:`WindowTerms` of an image's blobs under the pixel-noise model ``noise``.

    From :func:`detect.window_stats.window_stats` (one pass over the windows per blobs).
    """
    st = window_stats(blobs)
    return WindowTerms(st.x, st.y, st.var(noise), st.excess(noise), st.big)
