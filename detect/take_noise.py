"""Centre errors no single spot shows, measured across the image: the relative illumination's gradient.

A lens passes less light to the edge of the field than to its middle
(vignetting, ``cos^4`` falloff, a filter's angle dependence). Within one
marker's image the light is then multiplied by a ramp ``1 + g . (x - x0)``,
``g`` the gradient of the log of the relative illumination, px^-1. For a
spot symmetric about ``x0`` every estimator that weighs the light (centroids
and spot fits) moves by ``g * M2``, ``M2`` the spot's second moment per axis
(px^2; for a Gaussian spot the ramped spot *is* the shifted spot, to first
order); a rim estimator's half-level crossings move by about as much (a
blurred disc of radius ``R`` and edge blur ``s``: ``1.25 s R g`` against the
centroid's ``R^2 g / 4``, the same within 30 % for the markers' sizes). No
test on one spot sees it: a shifted spot and a ramped one differ by a
second-order term. The simulator's ``vignetted`` preset moves its markers by
0.01-0.03 px this way, 2-3 times their pixel-noise sigma.

What is measured is ``g``: from the markers' own peaks across the image.
Their log peaks (background subtracted, from
:func:`detect.window_stats.window_stats`; saturated, clipped, small and
border blobs left out) are fitted by the form a lens's relative illumination
has, rotationally symmetric about the image centre: ``c0 + c1 r^2 + c2 r^4``
(``r`` over the half diagonal; robustly: refitted once without the residuals
beyond 3 MADs). The fit is used only when it is significant, its 2
non-constant terms' F statistic beyond the 0.1 % point (markers of unequal
brightness that leave no radial trend give 0: a studio's markers, brighter
or dimmer by their distance, not by their place in the image); ``g`` at a
blob is the fit's gradient there. The blob's
share, ``(g M2)^2 / 2`` per axis (``M2`` from the blob's pixel moments,
``trace(cov) / 2 + 1/12``), is what :func:`with_image_terms` adds to an
estimator's variance.

Every registered estimator's ``sigma`` gets it (:func:`detect.centres.register`).

Measured on the simulator's ``vignetted`` frames: against the true
vignetting map, the errors of ``grey_com_bg``, ``gaussian`` and ``ellipse``
regress on ``g_true M2`` with slopes of 0.83-0.92 (the shift model holds);
the fitted ``g`` follows the true one (correlation 1.0) but is 1.35 times
larger, and the errors regress on ``g M2`` with slopes of 0.61-0.68. On a
second source (OpenCV-drawn equal discs under a known linear gain ramp,
``tests/detect/test_take_noise.py``) the ramp's gradient is found and the
centres move by ``g M2`` (slope 0.6-1.4).

What it cannot tell: ``g`` is not fully observable in one image. The peaks'
trend mixes the lens's relative illumination (which multiplies each pixel
and shifts centres) with the markers' own brightness varying over the field
(farther from the camera towards the edge of the field: it dims the whole
marker and shifts nothing), and the background cannot separate them (it
carries the sensor's black level, here 4 of its 4.3 DN). That is the 1.35:
on the clean frames the distance alone makes the fit significant (0.0003
px^-1) and widens the sigma of light-weighted estimators by up to a fifth
(the measured/reported ratio 0.93-0.99 becomes 0.78-0.79 for ``grey_com_bg``,
``gaussian`` and ``disc_psf``), on the safe side. A camera whose relative
illumination is known (flat-fielded) gives ``g`` directly; that is the way
to remove this error, and to correct the centres rather than widen their
sigma.

It needs at least :data:`MIN_BLOBS` measurable blobs in the image. Over a take the fit is
the camera's (:func:`fit_illumination` over the frames :func:`detect.batch.detect_take` samples
for the pixel noise, :func:`detect.batch.take_illumination`): more markers at more places and
depths than one frame has, and no fit a frame (0.3 ms of a 50-blob frame's detection).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

__all__ = ["F_LEVEL", "MIN_BLOBS", "Illumination", "fit_illumination", "illumination_gradient",
           "illumination_variance", "with_image_terms"]

MIN_BLOBS = 10
"""Fewest usable blobs (not saturated, not at the border, 12 px or more) for a gradient fit."""
F_LEVEL = 1e-3
"""The fit's non-constant terms count only beyond this point of their F distribution."""
_MIN_AREA = 12
_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _radius2(x: np.ndarray, y: np.ndarray, w: int, h: int) -> np.ndarray:
    """Squared distance from the image centre over the squared half diagonal."""
    return ((x - 0.5 * (w - 1)) ** 2 + (y - 0.5 * (h - 1)) ** 2) / (0.25 * (w * w + h * h))


def _design(x: np.ndarray, y: np.ndarray, w: int, h: int) -> np.ndarray:
    r2 = _radius2(x, y, w, h)
    return np.column_stack([np.ones_like(r2), r2, r2 * r2])


def _solve(A: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Least squares of ``A c = z`` by the normal equations, the SVD where they are singular.

    Three columns with ``r`` scaled to the half diagonal: well conditioned.
    """
    try:
        return np.linalg.solve(A.T @ A, A.T @ z)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, z, rcond=None)[0]


@dataclass(frozen=True)
class Illumination:
    """A camera's fitted relative illumination, ``ln V = c0 + c1 r^2 + c2 r^4``.

    Attributes
    ----------
    coef : (3,) float64
        ``c0, c1, c2`` (``r`` over the half diagonal of a ``width x height`` image).
    width, height : int
        The image size the fit belongs to, px.
    n_blobs : int
        Blobs the fit used.
    significant : bool
        Whether the F test kept the fit; when False the gradient is 0 everywhere.
    """

    coef: tuple[float, float, float]
    width: int
    height: int
    n_blobs: int
    significant: bool

    def gradient(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``d ln(V) / dx, d ln(V) / dy`` at ``x, y`` (n,) px: (n, 2) px^-1 (zeros if not significant)."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        out = np.zeros((len(x), 2))
        if not self.significant:
            return out
        w, h = self.width, self.height
        xs, ys = np.where(np.isfinite(x), x, 0.5 * w), np.where(np.isfinite(y), y, 0.5 * h)
        r2 = _radius2(xs, ys, w, h)
        # d(c1 r2 + c2 r2^2)/dx = (c1 + 2 c2 r2) * 2 (x - xc) / (half diagonal)^2
        k = (self.coef[1] + 2.0 * self.coef[2] * r2) * 2.0 / (0.25 * (w * w + h * h))
        out[:, 0], out[:, 1] = k * (xs - 0.5 * (w - 1)), k * (ys - 0.5 * (h - 1))
        return out


def _peaks(blobs):
    """The usable blobs' centroids and log peaks: (x, y) (n,) px of all blobs, z (m,), ok (n,) bool."""
    from detect.window_stats import window_stats

    st = window_stats(blobs)
    top = float(np.iinfo(blobs.image.dtype).max) if blobs.image.dtype.kind in "ui" else np.inf
    x, y, sp = np.asarray(st.x), np.asarray(st.y), np.asarray(st.s_peak)
    # a clipped core (a plateau at the top) says nothing of the light: several pixels at the peak
    area = np.asarray(blobs.area)
    ok = (np.isfinite(x) & np.isfinite(y) & (sp > 0) & (np.asarray(blobs.peak) < top - 0.5)
          & (area >= _MIN_AREA) & ~np.asarray(blobs.border, bool) & ~_plateau(blobs))
    return x, y, np.log(sp[ok]), ok


def fit_illumination(many) -> Illumination | None:
    """The relative illumination fitted to the usable blobs of one or more images of one camera.

    Parameters
    ----------
    many : sequence of Blobs
        Images of the same size (one camera's frames of a take, or one image).

    Returns
    -------
    Illumination or None
        None with fewer than :data:`MIN_BLOBS` usable blobs in all (nothing measured);
        ``significant=False`` when the F test does not keep the fit.
    """
    many = [b for b in many if b.n]
    if not many:
        return None
    h, w = many[0].image.shape[:2]
    if any(b.image.shape[:2] != (h, w) for b in many):
        raise ValueError("fit_illumination: the images differ in size")
    A_parts, z_parts = [], []
    for b in many:
        if b.n < MIN_BLOBS and len(many) == 1:
            return None
        x, y, z, ok = _peaks(b)
        A_parts.append(_design(x[ok], y[ok], w, h))
        z_parts.append(z)
    A, z = np.concatenate(A_parts), np.concatenate(z_parts)
    if len(z) < MIN_BLOBS:
        return None
    keep = np.ones(len(z), bool)
    for _ in range(2):
        coef = _solve(A[keep], z[keep])
        res = z - A @ coef
        mad = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep])))
        new = np.abs(res) <= 3.0 * max(mad, 1e-6)
        if new.sum() < MIN_BLOBS or (new == keep).all():
            break
        keep = new
    m = int(keep.sum())
    flat = Illumination((0.0, 0.0, 0.0), int(w), int(h), m, False)
    if m <= A.shape[1] + 2:
        return flat
    coef = _solve(A[keep], z[keep])
    rss1 = float(np.sum((z[keep] - A[keep] @ coef) ** 2))
    rss0 = float(np.sum((z[keep] - z[keep].mean()) ** 2))
    dof = m - A.shape[1]
    if rss1 <= 0:
        return flat
    stat = ((rss0 - rss1) / (A.shape[1] - 1)) / (rss1 / dof)
    if _f_survival(stat, A.shape[1] - 1, dof) >= F_LEVEL:
        return flat
    return Illumination(tuple(float(v) for v in coef), int(w), int(h), m, True)


def illumination_gradient(blobs, illumination: Illumination | None = None) -> np.ndarray:
    """The gradient of the log relative illumination at each blob, (n, 2) px^-1 (0: not significant).

    Parameters
    ----------
    blobs : Blobs
        The blobs of one image.
    illumination : Illumination, optional
        The camera's fit (e.g. pooled over a take by :func:`detect.batch.take_illumination`);
        fitted to this image's blobs when not given.

    Returns
    -------
    (n, 2) float64
        ``d ln(V) / dx, d ln(V) / dy`` at each blob's centroid; zeros where the fit has too
        few blobs or is not significant (see the module).
    """
    n = blobs.n
    if illumination is None:
        if n < MIN_BLOBS:
            return np.zeros((n, 2))
        illumination = fit_illumination([blobs])
        if illumination is None:
            return np.zeros((n, 2))
    if not illumination.significant:
        return np.zeros((n, 2))
    from detect.window_stats import window_stats

    st = window_stats(blobs)
    return illumination.gradient(np.asarray(st.x), np.asarray(st.y))


def _f_survival(x: float, d1: int, d2: int) -> float:
    """``P(F > x)`` for an F distribution of ``d1, d2`` degrees of freedom.

    Closed form for ``d1 = 2`` (the fit's two non-constant terms): ``(1 + 2 x / d2) ** (-d2 / 2)``;
    otherwise the Beta tail integrated numerically.
    """
    if not x > 0:
        return 1.0
    if d1 == 2:
        return float(math.exp(-0.5 * d2 * math.log1p(2.0 * x / d2)))
    t0 = d1 * x / (d1 * x + d2)
    a, b = 0.5 * d1, 0.5 * d2
    log_beta = math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)
    n = 4000
    t = t0 + (1.0 - t0) * (np.arange(n) + 0.5) / n  # midpoints of [t0, 1]
    dens = np.exp((a - 1) * np.log(t) + (b - 1) * np.log1p(-t) - log_beta)
    return float(min(dens.sum() * (1.0 - t0) / n, 1.0))


def _plateau(blobs) -> np.ndarray:
    """Blobs with at least three pixels within 2 DN of their peak and at 240 DN (8-bit scale) or more."""
    vals = np.asarray(blobs.value)
    starts = np.asarray(blobs.starts)
    peak = np.repeat(np.asarray(blobs.peak, np.float64), np.diff(starts))
    near = np.add.reduceat((vals >= peak - 2.0).astype(np.int64), starts[:-1]) if len(vals) else np.zeros(0)
    top = float(np.iinfo(blobs.image.dtype).max) if blobs.image.dtype.kind in "ui" else np.inf
    return (near >= 3) & (np.asarray(blobs.peak) >= 240.0 / 255.0 * top)


def illumination_variance(blobs, illumination: Illumination | None = None) -> np.ndarray:
    """Per blob, the variance the illumination's gradient adds to any centre, px^2 per axis, (n,).

    ``(|g| M2)^2 / 2`` with ``g`` of :func:`illumination_gradient` and ``M2 = trace(cov) / 2
    + 1/12`` px^2 (the blob's pixel moments and the pixel's own). Computed once per
    :class:`~detect.regions.Blobs`.
    """
    key = None if illumination is None else illumination
    hit = _CACHE.get(blobs)
    if hit is not None and hit[0] is key:
        return hit[1]
    g = illumination_gradient(blobs, illumination)
    if not g.any():
        out = np.zeros(blobs.n)
    else:
        cov = np.asarray(blobs.cov, np.float64)
        m2 = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1]) + 1.0 / 12.0
        out = 0.5 * (g[:, 0] ** 2 + g[:, 1] ** 2) * m2**2
    try:
        _CACHE[blobs] = (key, out)
    except TypeError:  # pragma: no cover - an object without weak references
        pass
    return out


def with_image_terms(centres, blobs, illumination: Illumination | None = None):
    """``centres`` with :func:`illumination_variance` added to ``sigma`` in quadrature (a new Centres).

    Estimators that report no sigma (all NaN) and images where the term is 0 are returned as they
    are. ``illumination``: the camera's fit (a take's, :func:`detect.batch.take_illumination`);
    by default fitted to this image alone.
    """
    from dataclasses import replace

    sig = np.asarray(centres.sigma, np.float64)
    if (len(sig) == 0 or len(sig) != blobs.n or not np.isfinite(sig).any()
            or (illumination is None and blobs.n < MIN_BLOBS)):
        return centres
    extra = illumination_variance(blobs, illumination)
    if not extra.any():
        return centres
    return replace(centres, sigma=np.sqrt(sig**2 + extra))
