"""The two hypotheses of an occluded blob refined by a disc model fitted to one half.

``two_hypothesis`` splits an occluded blob's rim points by the line through
its centre of mass along the occluding edge and fits a circle to each half.
A circle through the half-maximum crossings of half an arc is a coarse use of
the pixels: here each hypothesis is refined by fitting the blurred,
limb-darkened disc of ``disc_psf`` (:func:`detect.spot_models.disc_spot`) to
the window's pixels on that hypothesis's side of the line only. If the
occluding edge lies on the other side, every pixel used is the marker's own
light, so the fit sees an unoccluded half of the marker and its centre is
that of the whole marker, with the noise efficiency of a model fit; on the
wrong side it fits half a disc cut by the edge and its residual says so.

The pixels used are those of the window (the blob, its surroundings, the
background), outside other blobs, unsaturated, whose signed distance from the
split line is positive on the hypothesis's side (minus ``margin_px``). The
fit is Levenberg-Marquardt weighted by the pixel variance (background
variance from the window's ring, shot noise from the given or a pooled gain),
from the circle's centre and a radius of the circle's over
:data:`detect.rim.OCCLUDED_RIM_RATIO`.

Cost and memory stay bounded on any frame: the windows are stacked by size
groups (:meth:`detect.regions.Blobs.window_groups`, each of at most
:data:`detect.regions.MAX_GROUP_WINDOW_PX` window pixels), never in one stack
sized by the largest blob, and blobs larger than
:data:`detect.regions.MAX_FIT_AREA_PX` are not refined (NaN: their circle's
centre stays). The noise (the background's variance and the shot-noise slope)
is pooled over all groups, as over one: when the groups together hold more
than one group's worth of window pixels, each is prepared twice (once for the
pooled noise, once for the fits) rather than all kept at once.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from detect.model_fit import _disc_bounds, _fit, _gain_sums, _Problem
from detect.regions import MAX_FIT_AREA_PX, MAX_GROUP_WINDOW_PX, Blobs
from detect.rim import OCCLUDED_RIM_RATIO
from detect.spot_models import disc_spot

__all__ = ["refine_halves"]


def refine_halves(blobs: Blobs, index: np.ndarray, com: np.ndarray, normal: np.ndarray,
                  circles: np.ndarray, psf_sigma_px: float = 0.6, limb_exponent: float = 1.0,
                  margin_px: float = 0.0, pad: int = 3, iterations: int = 30,
                  gain_e_per_dn: float | None = None,
                  radius_px: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine the two circle hypotheses of occluded blobs by half-disc model fits.

    Parameters
    ----------
    blobs : Blobs
    index : (k,) int
        The occluded blobs.
    com : (k, 2) float
        A point of each blob's split line (its weighted centre of mass), px.
    normal : (k, 2) float
        Unit normal of each split line; hypothesis 1 uses the pixels on the
        side it points to, hypothesis 0 the others.
    circles : (k, 2, 3) float
        Each hypothesis's circle ``(x, y, radius)`` (rim, px), the start; NaN
        where a half has none.
    psf_sigma_px, limb_exponent
        The disc model's blur and limb darkening (as ``disc_psf``).
    margin_px : float
        Pixels closer than this to the line on the hypothesis's side are left
        out as well.
    pad, iterations : int
        Window margin, px, and Levenberg-Marquardt iterations.
    gain_e_per_dn : float, optional
        Sensor gain for the shot noise of the weights; default: estimated
        from the residuals of first, unweighted fits (pooled over the blobs).
    radius_px : (k,) float, optional
        The marker's image radius (the disc's, px), known from elsewhere (the
        3D point's depth): held fixed in the fits where finite. Half an arc
        fixes a centre poorly along the arc's axis when the radius is free
        too (the two trade off); with the radius known it fixes it well.

    Returns
    -------
    xy : (k, 2, 2) float
        Refined centres, px; NaN where a fit failed or had no start.
    sigma : (k, 2) float
        Their uncertainty per axis, px.
    chi2_per_px : (k, 2) float
        Weighted residual per pixel used (about 1 for a good fit).
    """
    index = np.asarray(index, np.int64)
    k = len(index)
    xy = np.full((k, 2, 2), np.nan)
    sigma = np.full((k, 2), np.nan)
    chi2 = np.full((k, 2), np.nan)
    if k == 0:
        return xy, sigma, chi2
    com, normal = np.asarray(com, np.float64), np.asarray(normal, np.float64)
    circles = np.asarray(circles, np.float64)
    r_known = np.full(k, np.nan) if radius_px is None else np.broadcast_to(
        np.asarray(radius_px, np.float64), (k,))
    # Size groups of the blobs that are fitted (huge regions are not markers), as
    # positions in ``index``.
    fitted = np.flatnonzero(blobs.area[index] <= MAX_FIT_AREA_PX)
    order = fitted[np.argsort(index[fitted], kind="stable")]
    groups = [order[np.searchsorted(index[order], g)]
              for g in blobs.window_groups(pad=pad, index=index[fitted])]
    if not groups:
        return xy, sigma, chi2
    setup = partial(_prepare, blobs, index, com, normal, circles, r_known, psf_sigma_px,
                    limb_exponent, margin_px, pad)
    window_px = sum(len(g) * (int((blobs.bbox[index[g], 2:] - blobs.bbox[index[g], :2]).max())
                              + 1 + 2 * pad) ** 2 for g in groups)
    keep = window_px <= MAX_GROUP_WINDOW_PX       # small enough to prepare each group once
    kept = {}
    # The background variance, pooled over every group's ring pixels.
    dev = []
    for j, g in enumerate(groups):
        prep = setup(g)
        dev.append(_ring_deviations(prep.base))
        if keep:
            kept[j] = prep
    v_pooled = _robust_variance(np.concatenate(dev))
    # First fits with the background variance alone; the shot-noise slope from their
    # residuals, pooled over both halves and every group (as model_fit does); then the
    # weighted fits.
    first = {}
    inv_gain = 0.0
    if gain_e_per_dn is not None:
        inv_gain = 1.0 / gain_e_per_dn
    else:
        num = den = 0.0
        for j, g in enumerate(groups):
            prep = kept[j] if keep else setup(g)
            v_bg = np.full(len(g), v_pooled)
            for h, item in enumerate(prep.problems):
                if item is None:
                    continue
                pr, have = item
                res, r, mu = _fit(prep.model, pr, prep.starts[h], v_bg, 0.0, min(10, iterations),
                                  prep.lower, prep.upper, prep.fixed)
                n_, d_ = _gain_sums(pr, res.params, r, mu - res.params[:, 3, None, None],
                                    pr.use & res.ok[:, None, None], v_bg)
                num, den = num + n_, den + d_
                first[j, h] = np.where((res.ok & have)[:, None], res.params, prep.starts[h])
        inv_gain = max(num / den, 0.0) if den > 0 else 0.0
    for j, g in enumerate(groups):
        prep = kept.pop(j) if keep else setup(g)
        v_bg = np.full(len(g), v_pooled)
        for h, item in enumerate(prep.problems):
            if item is None:
                continue
            pr, have = item
            res, _, _ = _fit(prep.model, pr, first.get((j, h), prep.starts[h]), v_bg, inv_gain,
                             iterations, prep.lower, prep.upper, prep.fixed)
            ok = res.ok & have
            at = g[ok]
            xy[at, h] = res.params[ok, :2]
            with np.errstate(invalid="ignore"):
                sigma[at, h] = np.sqrt(0.5 * (res.cov[ok, 0, 0] + res.cov[ok, 1, 1]))
                chi2[at, h] = res.chi2[ok] / np.maximum(res.n_used[ok] - 5, 1)
    return xy, sigma, chi2


class _Prepared:
    """One size group's two half problems, their starts and bounds (see :func:`_prepare`)."""

    __slots__ = ("base", "problems", "starts", "lower", "upper", "fixed", "model")


def _ring_deviations(pr: _Problem, most: int = 20_000) -> np.ndarray:
    """Up to ``most`` of a group's ring pixels' deviations from their window's background, DN."""
    dev = (pr.patches.values - pr.patches.background[:, None, None])[pr.ring]
    step = max(len(dev) // most, 1)
    return dev[::step]


def _robust_variance(dev: np.ndarray) -> float:
    """The MAD variance of background deviations (as model_fit pools it), DN^2; 1 with too few."""
    if len(dev) < 8:
        return 1.0
    mad = np.median(np.abs(dev - np.median(dev)))
    return max(float((1.4826 * mad) ** 2), 1.0 / 12.0)  # rounding's floor


def _prepare(blobs: Blobs, index: np.ndarray, com: np.ndarray, normal: np.ndarray,
             circles: np.ndarray, r_known: np.ndarray, psf_sigma_px: float, limb_exponent: float,
             margin_px: float, pad: int, pos: np.ndarray) -> _Prepared:
    """The half problems of the blobs at positions ``pos`` of ``index`` (one size group)."""
    idx = index[pos]
    com, normal, circles, r_known = com[pos], normal[pos], circles[pos], r_known[pos]
    k = len(idx)
    sat = float(np.iinfo(blobs.image.dtype).max)
    p = blobs.patches(pad=pad, index=idx)
    base = _Problem(blobs, idx, p, sat)
    s = base.size
    dx = base.xs[:, None, :] - com[:, 0, None, None]          # (k, 1, s)
    dy = base.ys[:, :, None] - com[:, 1, None, None]          # (k, s, 1)
    dist = dx * normal[:, 0, None, None] + dy * normal[:, 1, None, None]   # (k, s, s)
    blur = float(np.sqrt(psf_sigma_px**2 + 1.0 / 12.0))
    model = partial(disc_spot, blur_px=blur, limb_exponent=float(limb_exponent))
    lower, upper = _disc_bounds(base, blur)
    # The centre of a half-hidden marker can lie outside its visible blob: allow the window.
    lower[:, 0], upper[:, 0] = base.xs[:, 0] - 0.5, base.xs[:, -1] + 0.5
    lower[:, 1], upper[:, 1] = base.ys[:, 0] - 0.5, base.ys[:, -1] + 0.5
    fixed = None
    if np.isfinite(r_known).any():
        fixed = np.zeros((k, 5), bool)
        fixed[:, 4] = np.isfinite(r_known)
        # A known radius may lie outside the free fit's bounds (a blob much smaller than the disc).
        lower[:, 4] = np.fmin(lower[:, 4], r_known * 0.5)
        upper[:, 4] = np.fmax(upper[:, 4], r_known * 2.0)
    problems, starts = [], []
    for h, sign in ((0, -1.0), (1, 1.0)):
        start = circles[:, h]
        have = np.all(np.isfinite(start), axis=1)
        if not have.any():
            problems.append(None)
            starts.append(None)
            continue
        pr = _Problem.__new__(_Problem)
        pr.__dict__.update(base.__dict__)
        pr.use = base.use & (sign * dist > margin_px)
        pr.bad = base.bad | ~have | (pr.use.sum(axis=(1, 2)) < 8)
        # Anywhere in the window: the centre may sit on the hidden side of the blob.
        pr.bbox = np.column_stack([lower[:, 0], lower[:, 1], upper[:, 0], upper[:, 1]])
        pr.reach_px = np.full(k, float(s))
        radius = np.where(have, start[:, 2], 1.0) / OCCLUDED_RIM_RATIO
        radius = np.where(np.isfinite(r_known), r_known, radius)
        amp = np.maximum(blobs.peak[idx] - p.background, 1.0)  # the disc's central brightness
        p0 = np.column_stack([np.where(have, start[:, 0], base.start[:, 0]),
                              np.where(have, start[:, 1], base.start[:, 1]),
                              amp, p.background,
                              np.where(np.isfinite(r_known), r_known,
                                       np.clip(radius, lower[:, 4] * 1.01, upper[:, 4] * 0.99))])
        problems.append((pr, have))
        starts.append(p0)
    out = _Prepared()
    out.base, out.problems, out.starts = base, problems, starts
    out.lower, out.upper, out.fixed, out.model = lower, upper, fixed, model
    return out
