"""Model-fit centre estimators: a spot model fitted to each blob's window.

- ``gaussian``: a pixel-integrated circular Gaussian on a flat background
  (:func:`detect.spot_models.gaussian_spot`);
- ``disc_psf``: the image of a retroreflective sphere, a limb-darkened disc
  blurred by a Gaussian PSF (:func:`detect.spot_models.disc_spot`).

The fit is Levenberg-Marquardt on the batched ``(k, p, p)`` normal equations
of all blobs of a size group at once (``numpy.linalg.solve``), weighted by the
inverse of the model's pixel variance, recomputed at every accepted step
(iteratively reweighted least squares: for Poisson pixels the score equations
of maximum likelihood)::

    var = read^2 + 1/12 + max(mu - black, 0) / gain_e_per_dn        (DN^2)

When the read noise is not given, the background's variance is measured from
the windows' background pixels (a MAD pooled over the image's blobs). When the
gain is not given, the shot-noise slope is estimated from the residuals of a
first fit, pooled over the image's blobs, after removing each ring's mean
residual around the fitted centre (a spot model's misfit is nearly circularly
symmetric, the noise is not); the fit then continues with it. Pixels outside
the image, pixels of other blobs (and the two pixels around them) and
saturated pixels are left out, so a saturated marker is fitted on its
unsaturated flanks. The start is the background-subtracted centroid and
second moments of the blob's pixels.

The reported ``sigma`` is ``sqrt((C_xx + C_yy) / 2)`` with ``C`` the inverse
of the undamped normal matrix at the solution: the model's own uncertainty,
right when the noise model is. Without the sensor's gain and read noise the
noise model is the image's (or the take's) measured pixel noise
(:mod:`detect.pixel_noise`, when measured on at least :data:`MIN_NOISE_BLOBS`
blobs), and ``sigma`` then adds, in quadrature, what :mod:`detect.model_error`
finds: light thrown to one side of the spot (the core-whole test) and a
significant difference from the windowed centroid (the model is not the spot:
a Gaussian on a saturated disc's flanks, a clip below full scale). A fit that fails (non-finite, amplitude not
positive, width or radius at its bounds, not converged, or a centre outside
the blob's bounding box or farther than 1 px plus its equivalent radius
``sqrt(area / pi)`` from the blob's pixel mean) gives a NaN centre.

Which to use: on the simulator's markers (``benchmarks/bench_detect.py``,
8-bit, against the Cramér-Rao bound of the same images, ``eval.crb``) the
disc is at 0.95 to 1.14 x the bound from 5 to 25 px diameter; the Gaussian at
1.04 to 1.95 x (a Gaussian is not a disc: it falls behind as markers grow);
both stay unbiased on saturated markers. The spot models themselves live in
:mod:`detect.spot_models`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable

import numpy as np

from detect.centres import Centres, register
from detect.errors import DetectionInputError
from detect.model_error import window_terms
from detect.pixel_noise import PixelNoise, pixel_noise_of
from detect.regions import MAX_FIT_AREA_PX, Blobs, Patches, dilate_windows
from detect.spot_models import (  # noqa: F401  (_disc_table: re-exported for tests)
    MIN_WIDTH_PX,
    Q_RANGE,
    _disc_table,
    disc_spot,
    gaussian_spot,
)

MIN_NOISE_BLOBS = 8
"""Blobs an image needs for its measured pixel noise to replace the fits' own estimate."""

__all__ = ["MIN_NOISE_BLOBS", "disc_psf", "disc_spot", "gaussian", "gaussian_spot"]



@dataclass(frozen=True, eq=False)
class FitResult:
    """Spot fits of ``k`` windows; falsy when none succeeded.

    Attributes
    ----------
    params : (k, p) float64
        Fitted parameters.
    cov : (k, p, p) float64
        Inverse of the undamped weighted normal matrix at the solution
        (units of the parameters squared); NaN where singular.
    ok : (k,) bool
        The fit converged to a valid spot.
    iterations : (k,) int
        Levenberg-Marquardt iterations taken.
    chi2 : (k,) float64
        Weighted sum of squared residuals.
    n_used : (k,) int
        Pixels that took part.
    """

    params: np.ndarray
    cov: np.ndarray
    ok: np.ndarray
    iterations: np.ndarray
    chi2: np.ndarray
    n_used: np.ndarray

    def __bool__(self) -> bool:
        return bool(self.ok.any())


def _variance(mu: np.ndarray, b: np.ndarray, v_bg: np.ndarray, inv_gain: float) -> np.ndarray:
    """Model pixel variance, DN^2: background variance + shot noise of the signal above it."""
    return v_bg[:, None, None] + inv_gain * np.maximum(mu - b[:, None, None], 0.0)


def _hold(H: np.ndarray, g: np.ndarray | None, fixed: np.ndarray | None) -> None:
    """Hold parameters: their rows and columns of the normal matrix become the identity's, in place.

    ``H`` (k, q, q), ``g`` (k, q) or None, ``fixed`` (k, q) bool or None. The step of a
    held parameter is then zero and the other parameters' covariance that of the
    problem without it.
    """
    if fixed is None or not fixed.any():
        return
    free = (~fixed).astype(H.dtype)
    H *= free[:, :, None] * free[:, None, :]
    H += fixed[:, :, None] * np.eye(H.shape[1], dtype=H.dtype)
    if g is not None:
        g *= free


def _lm(model: Callable, p: np.ndarray, data: np.ndarray, use: np.ndarray, xs: np.ndarray,
        ys: np.ndarray, v_bg: np.ndarray, inv_gain: float, n_iter: int, lam: np.ndarray,
        lower: np.ndarray, upper: np.ndarray, tol_px: float = 1e-4,
        fixed: np.ndarray | None = None):
    """Levenberg-Marquardt with reweighting, vectorised over windows.

    Returns ``p, lam, done, iterations``. ``done``: converged (the centre's step fell
    below ``tol_px``, or no step lowers the cost); a window whose centre or width is
    held at its bounds three iterations running stops, not done. ``fixed`` (k, q)
    bool: parameters held at their start value.
    """
    k, q = p.shape
    p = p.copy()
    lam = lam.copy()
    done = np.zeros(k, bool)
    iters = np.zeros(k, np.int64)
    pinned = np.zeros(k, np.int64)
    act = np.arange(k)
    mu, J = model(p, xs, ys)
    eye = np.eye(q)
    for _ in range(n_iter):
        if len(act) == 0:
            break
        d, u = data[act], use[act]
        w = np.where(u, 1.0 / _variance(mu, p[act, 3], v_bg[act], inv_gain), 0.0)
        r = np.where(u, d - mu, 0.0)
        Jf = J.reshape(len(act), -1, q)
        JwT = Jf.transpose(0, 2, 1) * w.reshape(len(act), 1, -1)
        H = JwT @ Jf
        g = (JwT @ r.reshape(len(act), -1, 1))[..., 0]
        _hold(H, g, None if fixed is None else fixed[act])
        cost = (w * r * r).sum(axis=(1, 2))
        diag = np.maximum(np.diagonal(H, axis1=1, axis2=2), 1e-12)
        A = H + lam[act, None, None] * diag[:, :, None] * eye
        try:
            delta = np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular system in the batch: solve one by one
            delta = np.stack([np.linalg.lstsq(a, b, rcond=None)[0] for a, b in zip(A, g)])
        raw = p[act] + delta
        pt = np.clip(raw, lower[act], upper[act])
        pinned[act] = np.where(np.any((raw != pt)[:, [0, 1, 4]], axis=1), pinned[act] + 1, 0)
        mu_t, J_t = model(pt, xs[act], ys[act])
        rt = np.where(u, d - mu_t, 0.0)
        cost_t = (w * rt * rt).sum(axis=(1, 2))
        acc = np.isfinite(cost_t) & (cost_t <= cost) & np.all(np.isfinite(pt), axis=1)
        iters[act] += 1
        p[act[acc]] = pt[acc]
        if acc.all():
            mu, J = mu_t, J_t
        else:
            mu[acc], J[acc] = mu_t[acc], J_t[acc]
        lam[act] = np.where(acc, np.maximum(lam[act] / 3.0, 1e-7), np.minimum(lam[act] * 5.0, 1e7))
        step = np.hypot(delta[:, 0], delta[:, 1])
        fin = acc & (step < tol_px)
        fin |= ~acc & (lam[act] >= 1e7)  # no step lowers the cost: at the minimum
        done[act[fin]] = True
        fin |= pinned[act] >= 3  # the centre or width keeps pushing at its bounds: a failed fit
        keep = ~fin
        act = act[keep]
        mu, J = mu[keep], J[keep]
    return p, lam, done, iters


def _normal_matrix(model: Callable, p, data, use, xs, ys, v_bg, inv_gain, fixed=None):
    """Undamped weighted normal matrix (held parameters: identity), chi^2 and residuals at ``p``."""
    mu, J = model(p, xs, ys)
    w = np.where(use, 1.0 / _variance(mu, p[:, 3], v_bg, inv_gain), 0.0)
    r = np.where(use, data - mu, 0.0)
    k, q = p.shape
    Jf = J.reshape(k, -1, q)
    H = (Jf.transpose(0, 2, 1) * w.reshape(k, 1, -1)) @ Jf
    _hold(H, None, fixed)
    return H, (w * r * r).sum(axis=(1, 2)), r, mu


def _start(p: Patches) -> np.ndarray:
    """Start ``(x0, y0, flux, b, width)``: background-subtracted centroid and moments of the blob."""
    near = dilate_windows(p.mask, 1)
    near &= np.isfinite(p.values) & ~p.others
    w = np.where(near, np.maximum(p.values - p.background[:, None, None], 0.0), 0.0)
    xx, yy = p.grids()
    sw = w.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        x = (w * xx).sum(axis=(1, 2)) / sw
        y = (w * yy).sum(axis=(1, 2)) / sw
        m2 = (w * ((xx - x[:, None, None]) ** 2 + (yy - y[:, None, None]) ** 2)).sum(axis=(1, 2)) / sw
    width = np.sqrt(np.maximum(0.5 * m2 - 1.0 / 12.0, 0.25))
    return np.stack([x, y, sw, p.background, width], axis=1)


class _Problem:
    """One size group's windows prepared for fitting."""

    def __init__(self, blobs: Blobs, index: np.ndarray, p: Patches, saturation_dn: float) -> None:
        s = p.mask.shape[-1]
        self.index, self.patches, self.size = index, p, s
        finite = np.isfinite(p.values)
        near_others = dilate_windows(p.others, 2)
        self.use = finite & ~(near_others & ~p.mask) & (p.values < saturation_dn)
        self.data = np.where(finite, p.values, 0.0)
        self.xs = (p.x0[:, None] + np.arange(s)).astype(np.float64)
        self.ys = (p.y0[:, None] + np.arange(s)).astype(np.float64)
        start = _start(p)
        self.bad = ~np.all(np.isfinite(start), axis=1) | (self.use.sum(axis=(1, 2)) < 8)
        start[self.bad] = np.nan_to_num(start[self.bad])
        start[self.bad, 4] = 1.0
        self.start = start
        self.ring = finite & ~p.others & ~dilate_windows(p.mask, 3)
        # Where a centre may be: the blob's pixel squares' bounding box, and within 1 px
        # of its equivalent radius from its pixel mean.
        self.bbox = blobs.bbox[index].astype(np.float64) + [-0.5, -0.5, 0.5, 0.5]
        area = blobs.area[index].astype(np.float64)
        self.mean_xy = np.stack([blobs.sums(blobs.px)[index], blobs.sums(blobs.py)[index]], 1) \
            / area[:, None]
        self.reach_px = 1.0 + np.sqrt(area / np.pi)


def _pooled_background_variance(problems: list[_Problem]) -> float:
    """Robust (MAD) variance of the windows' background pixels, pooled over groups, DN^2."""
    dev = np.concatenate([(pr.patches.values - pr.patches.background[:, None, None])[pr.ring]
                          for pr in problems])
    if len(dev) < 8:
        return float("nan")
    mad = np.median(np.abs(dev - np.median(dev)))
    return max(float((1.4826 * mad) ** 2), 1.0 / 12.0)  # rounding's floor


def _gain_sums(pr: _Problem, params: np.ndarray, resid: np.ndarray, signal: np.ndarray,
               use: np.ndarray, v_bg: np.ndarray, ring_px: float = 0.25) -> tuple[float, float]:
    """Sums for the shot-noise slope ``1 / gain`` from a fit's residuals.

    A spot model's misfit is nearly circularly symmetric, the noise is not:
    the residuals are grouped in rings of ``ring_px`` around each fitted
    centre and each ring's mean is removed, which takes out the misfit. Then
    ``sum(excess variance) / sum(signal)``, with the rings' lost degree of
    freedom accounted for, estimates ``1 / gain`` (DN^2 per DN).

    Returns
    -------
    (num, den) : float
        ``1 / gain = num / den``, summed over the windows (pool several groups by adding).
    """
    k, S, _ = use.shape
    n_rings = int(np.ceil(S * 0.75 / ring_px)) + 1
    rr = np.hypot(pr.xs[:, None, :] - params[:, 0, None, None], pr.ys[:, :, None] - params[:, 1, None, None])
    ring = np.minimum(np.nan_to_num(rr / ring_px, nan=0.0).astype(np.int64), n_rings - 1)
    ring += (np.arange(k) * n_rings)[:, None, None]
    lab, u = ring[use], use.astype(np.float64)
    m = np.bincount(lab, minlength=k * n_rings).astype(np.float64)
    sr = np.bincount(lab, resid[use], k * n_rings)
    srr = np.bincount(lab, resid[use] ** 2, k * n_rings)
    ss = np.bincount(lab, np.maximum(signal[use], 0.0), k * n_rings)
    vb = np.bincount(lab, np.broadcast_to(v_bg[:, None, None], u.shape)[use], k * n_rings)
    ok = m >= 2
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(ok, (m - 1) / np.maximum(m, 1), 0.0)
        scatter = np.where(ok, srr - sr * sr / np.maximum(m, 1), 0.0)
    return float((scatter - c * vb)[ok].sum()), float((c * ss)[ok].sum())


def _fit(model: Callable, pr: _Problem, p0: np.ndarray, v_bg: np.ndarray, inv_gain: float,
         iterations: int, lower: np.ndarray, upper: np.ndarray, fixed: np.ndarray | None = None):
    """LM fit of one group, then the covariance and validity of each fit.

    ``fixed`` (k, q) bool: parameters held at ``p0`` (their covariance rows are the identity's).
    """
    pf, _, done, iters = _lm(model, p0, pr.data, pr.use, pr.xs, pr.ys, v_bg, inv_gain, iterations,
                             np.full(len(p0), 1e-3), lower, upper, fixed=fixed)
    H, chi2, r, mu = _normal_matrix(model, pf, pr.data, pr.use, pr.xs, pr.ys, v_bg, inv_gain, fixed)
    cov = np.full_like(H, np.nan)
    with np.errstate(all="ignore"):
        inv_ok = np.all(np.isfinite(H), axis=(1, 2)) & (np.linalg.det(H) > 0)
        if inv_ok.any():
            cov[inv_ok] = np.linalg.inv(H[inv_ok])
    ok = (done & inv_ok & ~pr.bad & np.all(np.isfinite(pf), axis=1)
          & (pf[:, 0] > pr.bbox[:, 0]) & (pf[:, 0] < pr.bbox[:, 2])
          & (pf[:, 1] > pr.bbox[:, 1]) & (pf[:, 1] < pr.bbox[:, 3])
          & (np.hypot(pf[:, 0] - pr.mean_xy[:, 0], pf[:, 1] - pr.mean_xy[:, 1]) <= pr.reach_px)
          & np.all(pf[:, 2:] > lower[:, 2:] + 1e-9, axis=1)
          & np.all(pf[:, 2:] < upper[:, 2:] * 0.999, axis=1))
    return FitResult(params=pf, cov=cov, ok=ok, iterations=iters, chi2=chi2,
                     n_used=pr.use.sum(axis=(1, 2))), r, mu


def _gaussian_bounds(pr: _Problem) -> tuple[np.ndarray, np.ndarray]:
    k = len(pr.index)
    lower = np.column_stack([pr.bbox[:, 0], pr.bbox[:, 1], np.full(k, 1e-9),
                             np.full(k, -np.inf), np.full(k, MIN_WIDTH_PX)])
    upper = np.column_stack([pr.bbox[:, 2], pr.bbox[:, 3], np.full(k, np.inf),
                             np.full(k, np.inf), np.full(k, float(pr.size))])
    return lower, upper


def _disc_bounds(pr: _Problem, blur_px: float) -> tuple[np.ndarray, np.ndarray]:
    lower, upper = _gaussian_bounds(pr)
    lower[:, 4] = max(blur_px / Q_RANGE[1], MIN_WIDTH_PX)
    upper[:, 4] = min(blur_px / Q_RANGE[0], float(pr.size))
    return lower, upper


def _disc_start(start: np.ndarray, psf_sigma_px: float, limb_exponent: float) -> np.ndarray:
    """Disc parameters from the centroid start: radius from the second moments, brightness from the flux."""
    p = start.copy()
    e = limb_exponent
    radius = np.sqrt(np.maximum(start[:, 4] ** 2 - psf_sigma_px**2, 0.1) * (e + 4.0))
    p[:, 4] = radius
    p[:, 2] = np.maximum(start[:, 2], 1e-6) / (2 * np.pi * radius**2 / (e + 2.0))
    return p


def _fit_blobs(blobs: Blobs, model: Callable, bounds: Callable, to_params: Callable,
               gain_e_per_dn: float | None, read_noise_dn: float | None, black_level_dn: float,
               saturation_dn: float | None, pad: int, iterations: int,
               pixel_noise: PixelNoise | None = None) -> Centres:
    """Fit every size group of an image's blobs, sharing the noise estimates across groups."""
    if blobs.n == 0:
        return Centres.empty()
    sat = float(np.iinfo(blobs.image.dtype).max) if saturation_dn is None else float(saturation_dn)
    groups = [g[blobs.area[g] <= MAX_FIT_AREA_PX] for g in blobs.window_groups(pad=pad)]
    groups = [g for g in groups if len(g)]  # huge regions are not markers: NaN
    if not groups:
        return Centres.simple(np.full(blobs.n, np.nan), np.full(blobs.n, np.nan))
    problems = [_Problem(blobs, g, blobs.patches(pad=pad, index=g), sat) for g in groups]
    starts = [to_params(pr.start) for pr in problems]
    bnds = [bounds(pr) for pr in problems]
    measured = _measured_noise(blobs, gain_e_per_dn, read_noise_dn, pixel_noise)
    if measured is not None:  # the image's (or the take's) pixel noise: detect.pixel_noise
        v_pooled, gain_e_per_dn = measured.v0, measured.gain_e_per_dn or np.inf
    else:
        v_pooled = _pooled_background_variance(problems) if read_noise_dn is None else np.nan
    if not np.isfinite(v_pooled):
        v_pooled = 1.0

    def background_variance(pr: _Problem, b: np.ndarray, inv_gain: float) -> np.ndarray:
        if read_noise_dn is None:
            return np.full(len(pr.index), v_pooled)
        return read_noise_dn**2 + 1.0 / 12.0 + inv_gain * np.maximum(b - black_level_dn, 0.0)

    if gain_e_per_dn is not None:
        inv_gain = 1.0 / gain_e_per_dn
    else:
        # First fits with the background variance alone; then the shot-noise slope, pooled.
        num = den = 0.0
        for j, pr in enumerate(problems):
            v = background_variance(pr, starts[j][:, 3], 0.0)
            res, r, mu = _fit(model, pr, starts[j], v, 0.0, min(8, iterations), *bnds[j])
            good = ~pr.bad
            starts[j] = np.where(np.all(np.isfinite(res.params), axis=1)[:, None] & good[:, None],
                                 res.params, starts[j])
            n_, d_ = _gain_sums(pr, res.params, r, mu - res.params[:, 3, None, None],
                                pr.use & res.ok[:, None, None], v)
            num, den = num + n_, den + d_
        inv_gain = max(num / den, 0.0) if den > 0 else 0.0
    x = np.full(blobs.n, np.nan)
    y = np.full(blobs.n, np.nan)
    sigma = np.full(blobs.n, np.nan)
    # light thrown to one side of the spot pulls the fit as it pulls a centroid, and a fit
    # whose model is not the spot strays from the centroid: detect.model_error
    win = window_terms(blobs, measured) if measured is not None else None
    for j, pr in enumerate(problems):
        v = background_variance(pr, starts[j][:, 3], inv_gain)
        res, _, _ = _fit(model, pr, starts[j], v, inv_gain, iterations, *bnds[j])
        g = pr.index
        x[g] = np.where(res.ok, res.params[:, 0], np.nan)
        y[g] = np.where(res.ok, res.params[:, 1], np.nan)
        with np.errstate(invalid="ignore"):
            sigma[g] = np.where(res.ok, np.sqrt(0.5 * (res.cov[:, 0, 0] + res.cov[:, 1, 1])), np.nan)
    if win is not None:
        sigma = np.sqrt(sigma**2 + win.excess + win.disagreement(x, y, sigma**2))
    return Centres.simple(x, y, sigma)


def _measured_noise(blobs: Blobs, gain_e_per_dn, read_noise_dn, pixel_noise) -> PixelNoise | None:
    """The pixel noise of :mod:`detect.pixel_noise` when the sensor's is not given and it is known.

    Given (a take's), or measured on at least :data:`MIN_NOISE_BLOBS` of the
    image's blobs; None otherwise (the fit's own residuals then estimate it).
    """
    if gain_e_per_dn is not None or read_noise_dn is not None:
        return None
    if pixel_noise is not None:
        return pixel_noise_of(blobs, pixel_noise)
    est = pixel_noise_of(blobs)
    return est if est.n_blobs >= MIN_NOISE_BLOBS else None


def _check_options(saturation_dn, gain_e_per_dn, read_noise_dn, pad, iterations) -> None:
    if gain_e_per_dn is not None and not (np.isfinite(gain_e_per_dn) and gain_e_per_dn > 0):
        raise DetectionInputError(f"gain_e_per_dn must be a positive finite number, got {gain_e_per_dn}")
    if read_noise_dn is not None and not (np.isfinite(read_noise_dn) and read_noise_dn >= 0):
        raise DetectionInputError(f"read_noise_dn must be a finite number >= 0, got {read_noise_dn}")
    if saturation_dn is not None and not np.isfinite(saturation_dn):
        raise DetectionInputError(f"saturation_dn must be finite, got {saturation_dn}")
    if int(pad) != pad or pad < 1:
        raise DetectionInputError(f"pad must be a positive integer, got {pad}")
    if int(iterations) != iterations or iterations < 1:
        raise DetectionInputError(f"iterations must be a positive integer, got {iterations}")


@register("gaussian")
def gaussian(blobs: Blobs, gain_e_per_dn: float | None = None, read_noise_dn: float | None = None,
             black_level_dn: float = 0.0, saturation_dn: float | None = None, pad: int = 3,
             iterations: int = 50, pixel_noise: PixelNoise | None = None, **_) -> Centres:
    """Centre of a pixel-integrated Gaussian fitted to each blob's window.

    Parameters
    ----------
    blobs : Blobs
    gain_e_per_dn : float, optional
        Electrons per DN (for the shot noise); estimated from the data when
        not given.
    read_noise_dn : float, optional
        Read noise, DN RMS; the background's noise is measured from the
        image when not given.
    black_level_dn : float
        Read-out offset, DN (its DN carry no shot noise).
    saturation_dn : float, optional
        Pixels at or above it are left out of the fit; default
        ``2**bits - 1`` of the image dtype (255 or 65535: give 4095 for a
        12-bit camera stored as uint16).
    pad : int
        Window margin around each blob's bounding box, px.
    iterations : int
        Maximum Levenberg-Marquardt iterations.
    pixel_noise : PixelNoise, optional
        The pixel-noise model (:mod:`detect.pixel_noise`, a take's); without
        it and without ``gain_e_per_dn`` and ``read_noise_dn`` the image's own
        is measured and used when it has at least :data:`MIN_NOISE_BLOBS` blobs.

    Returns
    -------
    Centres
        ``x, y`` px (NaN where the fit failed), ``sigma`` px.

    Raises
    ------
    DetectionInputError
        For an option out of range.
    """
    _check_options(saturation_dn, gain_e_per_dn, read_noise_dn, pad, iterations)
    return _fit_blobs(blobs, gaussian_spot, _gaussian_bounds, lambda s: s, gain_e_per_dn,
                      read_noise_dn, black_level_dn, saturation_dn, int(pad), int(iterations),
                      pixel_noise)


@register("disc_psf")
def disc_psf(blobs: Blobs, psf_sigma_px: float = 0.6, limb_exponent: float = 1.0,
             gain_e_per_dn: float | None = None, read_noise_dn: float | None = None,
             black_level_dn: float = 0.0, saturation_dn: float | None = None, pad: int = 3,
             iterations: int = 50, pixel_noise: PixelNoise | None = None, **_) -> Centres:
    """Centre of a blurred, limb-darkened disc fitted to each blob's window.

    The model is the image of a retroreflective sphere lit from the lens: a
    disc of radius ``R`` whose brightness falls as ``cos(theta) **
    limb_exponent`` towards its rim, blurred by a Gaussian point-spread
    function of ``psf_sigma_px`` and by the pixel's extent (a Gaussian of
    variance 1/12 px^2 stands for the pixel's square). Parameters: centre,
    central brightness, background and radius; the blur is fixed. Radii from
    ``blur / 4`` to ``100 blur`` px are covered (``blur = sqrt(psf^2 + 1/12)``:
    0.17 to 66 px for the default PSF); a fit outside gives NaN.

    Parameters
    ----------
    blobs : Blobs
    psf_sigma_px : float
        Standard deviation of the lens's point-spread function, px.
    limb_exponent : float
        Limb darkening of the marker (1: Lambertian, 0: a uniform disc).
    gain_e_per_dn, read_noise_dn, black_level_dn, saturation_dn, pad, iterations
        As :func:`gaussian`.

    Returns
    -------
    Centres
        ``x, y`` px (NaN where the fit failed), ``sigma`` px.

    Raises
    ------
    DetectionInputError
        For an option out of range.
    """
    _check_options(saturation_dn, gain_e_per_dn, read_noise_dn, pad, iterations)
    if not (np.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        raise DetectionInputError(f"psf_sigma_px must be >= 0, got {psf_sigma_px}")
    if not (np.isfinite(limb_exponent) and limb_exponent >= 0):
        raise DetectionInputError(f"limb_exponent must be >= 0, got {limb_exponent}")
    blur = float(np.sqrt(psf_sigma_px**2 + 1.0 / 12.0))
    model = partial(disc_spot, blur_px=blur, limb_exponent=float(limb_exponent))
    return _fit_blobs(blobs, model, partial(_disc_bounds, blur_px=blur),
                      partial(_disc_start, psf_sigma_px=float(psf_sigma_px),
                              limb_exponent=float(limb_exponent)),
                      gain_e_per_dn, read_noise_dn, black_level_dn, saturation_dn, int(pad),
                      int(iterations), pixel_noise)
