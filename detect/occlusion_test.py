"""Is a blob a marker partly hidden by a straight edge? A likelihood-ratio test at its own noise.

For each blob tested, two models are fitted to the pixels of its window by
weighted least squares (Levenberg-Marquardt, batched over the windows of a
size group, both models in one batch; the fits, the windows' masks and noise and the
centres' covariance run in the compiled kernel :mod:`detect._cutdisc` where it was built,
the numpy path otherwise, with the same results within the fits' tolerance):

- H0, the whole disc: ``mu = b + A P(r)`` with ``P(r) = sig((R - r) / s) (1 -
  c r^2 / R^2)``, a disc of radius ``R`` blurred by ``s = sqrt(psf^2 + 1/12)``
  px (lens and pixel), limb-darkened with ``c = limb_exponent / 2`` (the first
  term of ``cos(theta) ** limb_exponent``); ``sig(z) = 1 / (1 + exp(-1.702
  z))``, within 0.01 of the normal CDF and cheaper. 5 parameters ``(x0, y0,
  A, b, R)``.
- H1, the same disc cut by a straight blurred edge: ``mu = b + A P(r) E(t)``,
  ``E = sig(-t / s)``, ``t = (x - x0) cos(theta) + (y - y0) sin(theta) - d``;
  2 parameters more (the edge's direction ``theta`` and its offset ``d`` from
  the centre). It starts with the edge through the centre, across the blob's
  minor axis (the weighted moments' short direction), on the side whose start
  fits the pixels better, the centre ``4 R / (3 pi)`` from the blob's centre
  of mass (a half disc's).

Both are weighted by the same pixel variance, the blob's own: ``var = v_ring
+ max(value - background, 0) / gain``, with ``v_ring`` the robust (MAD)
variance of the window's ring (pixels 2 px or more from the blob and from
other blobs; the pooled variance of all tested windows where a ring has
fewer than 16 pixels) and ``1 / gain`` the shot-noise slope: given (by
``two_hypothesis``, the slope of the image's or the take's pixel-noise model,
:mod:`detect.pixel_noise`, measured from the blobs' checkerboard halves so
that no model's misfit passes for noise) or, without one, estimated after one
iteration from the cut discs' residuals, pooled over the tested blobs of a
size group; the fits then go on with those weights. Pixels of other blobs (and
2 px around them), outside the image, or clipped are left out: clipped are
those at the dtype's maximum, and those within ``max(1, 2 sigma, 2 %)`` of a
blob's brightest pixel when at least three pixels lie there (a saturated
core clipped below full scale, as real cameras and video codecs do). Without
that, every saturated marker would look occluded.

The statistic is ``F = (chi2_0 - chi2_1) / max(chi2_1 / (n - 7), 1)``: the
chi-square gain of the two extra parameters, in units of the H1 fit's own
residual variance when that exceeds the model's (compression, fixed-pattern
noise and model misfit inflate both fits alike; dividing by it keeps the
test's size). H1 contains H0 (an edge far away), so ``chi2_1`` is taken as
at most ``chi2_0``. A blob is occluded when all of these hold:

1. ``F > -2 ln(false_alarm)``: the chi-square quantile of 2 degrees of
   freedom, 13.8 at the default nominal false-alarm probability of 1e-3 per
   blob. The edge's direction is not defined under H0, and the models are
   approximate, so the nominal tail is optimistic: at the contrasts of the
   renders, unoccluded markers reach ``F`` of hundreds by letting an edge
   shave their rim. The next two conditions are what keeps the measured
   false-alarm rate under 1 % (docs/benchmarks.md).
2. The edge hides between :data:`MIN_HIDDEN_FRACTION` (15 %) and
   :data:`MAX_HIDDEN_FRACTION` of the disc.
3. The blob is no rounder (rim ellipse's axis ratio) than the visible part of
   the fitted cut disc plus :data:`SHAPE_SLACK` (a round blob is no disc with a
   fifth of it cut off; a small whole blob fitted as the cap of a larger,
   mostly hidden disc fails here).
4. Its whole-disc radius (H0's ``R``; the rim's where that fit collapsed to
   under half of it, as on clipped and compressed cores) is at least
   :data:`MIN_RADIUS_PX`.
5. With ``blur_start`` (``two_hypothesis``'s default), motion blur is in both
   hypotheses. A marker moving during the exposure is a disc smeared along a
   line (the ``motion_blur`` preset: 6.3 px): no whole disc, and a cut disc
   shaving one long side fits it much better, so without this step most
   moving markers are flagged. Every blob passing 1 and 4 is fitted again
   with H0' = the whole disc smeared by a free blur vector ``(lx, ly)`` (the
   mean of up to 8 discs spread evenly along it) with a free lens blur (8
   parameters, started from
   the weighted moments' excess along their major axis, ``sqrt(12 (l1 -
   l2))``) and, where H0' comes within the threshold of the cut disc (or the
   cut's geometry fails), H1' = the smeared cut disc (10 parameters, from the
   two fits and from the best two of a grid of 64 starts scored in closed
   form: the smeared cut disc has many local minima). The statistic becomes
   ``(chi2_0' - min(chi2_1', chi2_1, chi2_0')) / scale`` (H1' contains H0',
   and the unsmeared cut disc is its blur-free case), and 2-3 are judged on
   the better cut. A blob that passes 2-3 and whose light is plainly
   asymmetric about its centre (third moment along the edge's normal above
   :data:`ASYMMETRY_Z` standard deviations) skips H0': a smeared whole disc is
   symmetric and cannot explain it (this only saves the fits' cost).
   The price: small markers blurred well beyond the model's lens blur lose
   power, their half-hidden image being close to a short smeared disc (8 px
   markers under a 1.5 px lens blur, the model's 0.6: about half flagged,
   against all with ``two_hypothesis(..., motion_blur=False)``).

The size limit, 1.5 px of whole-disc radius, is where occlusion stops being
told from noise and from a smaller whole disc (8-bit renders, peak 200 DN over
about 3 DN of noise, 0.6 px PSF; no radius limit applied): half-taped markers
of 1 px radius give a median ``F`` of 36 and are found 36 % of the time, of
1.5 px a median of 160 (90 %), of 2 px 350 (100 %); but a half-hidden disc
of radius ``r`` is a blob of whole-disc radius ``0.8-0.9 r``, and unoccluded
markers of 1-1.5 px reach ``F`` of 10^3 with cut fits (the blurred image of a
half-hidden 2 px disc and of a whole 1.2 px one differ by less than the
model's own misfit). With the limit on the blob's own radius, half-hidden
markers of 2 px radius are flagged about 80 % of the time and of 2.5 px and
more over 95 %; unoccluded ones of every size are not.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import cv2
import numpy as np

from detect import cut_disc as _cut_disc_module
from detect.cut_disc import fit_costs, fit_cut_discs, hidden_fraction, normal_equations, visible_axis_ratio
from detect.errors import DetectionInputError
from detect.motion_blur_test import ASYMMETRY_Z, asymmetry, smeared_test
from detect.regions import MAX_FIT_AREA_PX, MAX_GROUP_WINDOW_PX, Blobs

__all__ = ["ASYMMETRY_Z", "FALSE_ALARM", "MAX_HIDDEN_FRACTION", "MIN_HIDDEN_FRACTION", "MIN_RADIUS_PX",
           "SHAPE_SLACK", "OcclusionTest", "hidden_fraction", "occlusion_test",
           "visible_axis_ratio"]

FALSE_ALARM = 1e-3
"""Nominal false-alarm probability of the test, per blob."""
MIN_HIDDEN_FRACTION = 0.15
"""Least share of the disc the fitted edge must hide for a blob to be judged occluded."""
MIN_RADIUS_PX = 1.5
"""Smallest whole-disc radius (px) of a blob at which occlusion is judged; smaller blobs are
never flagged."""
MAX_HIDDEN_FRACTION = 0.95
"""Most of the disc a flagged blob's edge may hide (the fit's edge stays within 0.9 R of the
centre, on the hidden side)."""
SHAPE_SLACK = 0.15
"""How much rounder (axis ratio) than the fitted cut disc's visible part a flagged blob may be."""

_MIN_RING_PX = 16
_GROUP_OVERHEAD_PX = 200_000.0  # a size group's fixed cost, in window pixels (window_groups)


@dataclass(frozen=True, eq=False)
class OcclusionTest:
    """The likelihood-ratio test of ``k`` blobs (see :func:`occlusion_test`).

    Attributes
    ----------
    index : (k,) int
        The blobs tested (positions in their :class:`~detect.regions.Blobs`).
    occluded : (k,) bool
        The test is significant and the edge hides enough of the disc.
    statistic : (k,) float64
        ``F`` (see the module), dimensionless; NaN where a fit failed.
    chi2_disc, chi2_cut : (k,) float64
        Weighted residual sums of H0 and of the better H1 fit.
    n_used : (k,) int64
        Pixels in the fits.
    hidden_fraction : (k,) float64
        Share of the disc beyond the better H1 fit's edge.
    xy : (k, 2) float64
        Disc centre of the cut disc's fit, px; NaN where it failed.
    sigma : (k,) float64
        Uncertainty per axis of ``xy``, px (the fit's covariance scaled by
        its reduced chi-square when above 1); for the occluded blobs only, NaN
        for the others.
    radius_px : (k,) float64
        Disc radius of the whole disc's fit, px (compared with ``min_radius_px``).
    normal : (k, 2) float64
        Unit normal of the better H1 fit's edge, pointing to the hidden side.
    blur : (k, 2) float64
        Motion blur vector of the cut disc where the smeared cut disc fitted
        better, px; zero elsewhere.
    """

    index: np.ndarray
    occluded: np.ndarray
    statistic: np.ndarray
    chi2_disc: np.ndarray
    chi2_cut: np.ndarray
    n_used: np.ndarray
    hidden_fraction: np.ndarray
    xy: np.ndarray
    sigma: np.ndarray
    radius_px: np.ndarray
    normal: np.ndarray
    blur: np.ndarray


class _Windows:
    """One size group's windows: data, weights' inputs and starts."""

    def __init__(self, blobs: Blobs, idx: np.ndarray, pad: int) -> None:
        p = blobs.patches(pad=pad, index=idx)
        k, s, _ = p.mask.shape
        self.k, self.s = k, s
        self.background = p.background
        self.xs = (p.x0[:, None] + np.arange(s)).astype(np.float64)
        self.ys = (p.y0[:, None] + np.arange(s)).astype(np.float64)
        self.mask = p.mask
        kernel = _cut_disc_module._cutdisc
        if kernel is not None:  # the same masks in one pass
            self.data = np.empty((k, s, s))
            ring, use = np.empty((k, s, s), np.uint8), np.empty((k, s, s), np.uint8)
            kernel.windows(np.ascontiguousarray(p.values, np.float64),
                           np.ascontiguousarray(p.mask, np.uint8),
                           np.ascontiguousarray(p.others, np.uint8), self.data, ring, use, k, s)
            self.ring, self.use = ring.view(bool), use.view(bool)
            return
        finite = np.isfinite(p.values)
        u8 = p.others.astype(np.uint8).reshape(-1, s)
        near_others = cv2.dilate(u8, np.ones((5, 5), np.uint8)).reshape(k, s, s).astype(bool)
        near = cv2.dilate(p.mask.astype(np.uint8).reshape(-1, s),
                          np.ones((5, 5), np.uint8)).reshape(k, s, s).astype(bool)
        self.data = np.where(finite, p.values, 0.0)
        self.ring = finite & ~near & ~near_others & ~p.others
        self.use = finite & ~(near_others & ~p.mask)

    def ring_variance(self) -> tuple[np.ndarray, np.ndarray]:
        """MAD variance of each window's ring (NaN with too few pixels), and the deviations."""
        dev = np.where(self.ring, self.data - self.background[:, None, None], np.inf)
        flat = np.sort(dev.reshape(self.k, -1), axis=1)
        n = self.ring.reshape(self.k, -1).sum(axis=1)
        rows = np.arange(self.k)
        half = np.maximum(n - 1, 0) // 2
        med = flat[rows, half]
        with np.errstate(invalid="ignore"):
            ad = np.sort(np.where(np.isfinite(flat), np.abs(flat - med[:, None]), np.inf), axis=1)
        mad = ad[rows, half]
        v = np.where(n >= _MIN_RING_PX, np.maximum((1.4826 * mad) ** 2, 1.0 / 12.0), np.nan)
        return v, dev[self.ring]


def _reweight(data: np.ndarray, v: np.ndarray, contrast: np.ndarray, use: np.ndarray,
              p: np.ndarray, rows: np.ndarray, resid: np.ndarray) -> np.ndarray:
    """Weights with shot noise: its slope from the cut discs' residuals, pooled over the windows.

    ``data, contrast, use`` (k, S, S) and ``v`` (k,) of the ``k`` windows; ``p`` (2k, 7)
    the whole and the cut discs' parameters, ``resid`` (m, S, S) the residuals of the
    problems ``rows`` still fitting. The cut disc fits whole and cut markers alike:
    ``1 / gain`` is its excess squared residual per DN of contrast over the pixels
    brighter than a quarter of the disc. Returns ``sw`` (2k, S, S).
    """
    k = len(v)
    cut = rows >= k
    inv_gain = 0.0
    if cut.any():
        w = rows[cut] - k
        pc = p[rows[cut]]
        mu = data[w] - resid[cut]
        bright = use[w] & (mu - pc[:, 3, None, None] > 0.25 * pc[:, 2, None, None])
        num = float(np.sum(np.where(bright, resid[cut] ** 2 - v[w, None, None], 0.0)))
        den = float(np.sum(np.where(bright, contrast[w], 0.0)))
        inv_gain = max(num / den, 0.0) if den > 0 else 0.0
    sw = np.where(use, 1.0 / np.sqrt(v[:, None, None] + inv_gain * contrast), 0.0)
    return np.concatenate([sw, sw])



def _centre_sigma(p, xs, ys, sw, scale, blur, c, n_samples) -> np.ndarray:
    """Per-axis uncertainty of the centre of the fitted models ``p`` (m, q), px."""
    m, q = p.shape
    kernel = _cut_disc_module._cutdisc
    if kernel is not None:
        out = np.empty(m)
        f64 = np.float64
        kernel.centre_sigma(*(np.ascontiguousarray(a, f64) for a in (p, xs, ys, sw, scale)), out,
                            m, q, xs.shape[1], float(blur), float(c), int(n_samples))
        return out
    H, _, _ = normal_equations(p, xs, ys, np.zeros_like(sw), sw, blur, c, n_samples)
    inv_ok = np.isfinite(H).all(axis=(1, 2)) & (np.linalg.det(H) > 0)
    cov = np.full((m, q, q), np.nan)
    if inv_ok.any():
        cov[inv_ok] = np.linalg.inv(H[inv_ok])
    return np.sqrt(0.5 * scale * (cov[:, 0, 0] + cov[:, 1, 1]))


def _geometry_ok(frac, p_cut, axis_ratio, rows, blur, min_hidden_fraction) -> np.ndarray:
    """The cut's share of the disc in range, and the blob no rounder than the cut's visible part."""
    ok = (frac >= min_hidden_fraction) & (frac <= MAX_HIDDEN_FRACTION)
    if axis_ratio is not None:
        vis = visible_axis_ratio(p_cut[:, 6], p_cut[:, 4], blur, p_cut[:, 5], p_cut[:, 7:9])
        ok &= axis_ratio[rows] <= vis + SHAPE_SLACK
    return ok




def _size_groups(blobs: Blobs, index: np.ndarray, fitted: np.ndarray, pad: int) -> list[np.ndarray]:
    """Size groups of the blobs ``index[fitted]``, as positions in ``index``.

    Each group's fit costs tens of array passes, so groups are split off only for much
    wasted window area (or memory): :meth:`~detect.regions.Blobs.window_groups`. When no
    split could save its overhead (the windows' areas differ by less than it in all), the
    one group it would give, without the search.
    """
    sel = index[fitted]
    ext = (blobs.bbox[sel, 2:] - blobs.bbox[sel, :2] + 1).max(axis=1) + 2 * pad
    side2 = ext.astype(np.float64) ** 2
    if (len(sel) * (side2.max() - side2.min()) <= _GROUP_OVERHEAD_PX
            and len(sel) * side2.max() <= MAX_GROUP_WINDOW_PX):
        return [fitted[np.argsort(sel, kind="stable")]]
    order = np.argsort(index, kind="stable")
    return [order[np.searchsorted(index[order], g)]
            for g in blobs.window_groups(pad=pad, index=sel, overhead_px=_GROUP_OVERHEAD_PX)]


def _check(false_alarm, min_hidden_fraction, psf_sigma_px, limb_exponent, gain_e_per_dn):
    if not (np.isscalar(false_alarm) and 0 < false_alarm < 1):
        raise DetectionInputError(f"false_alarm must be a probability in (0, 1), got {false_alarm!r}")
    if not (np.isscalar(min_hidden_fraction) and 0 <= min_hidden_fraction < 1):
        raise DetectionInputError(
            f"min_hidden_fraction must be in [0, 1), got {min_hidden_fraction!r}")
    if not (np.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        raise DetectionInputError(f"psf_sigma_px must be >= 0, got {psf_sigma_px!r}")
    if not (np.isfinite(limb_exponent) and limb_exponent >= 0):
        raise DetectionInputError(f"limb_exponent must be >= 0, got {limb_exponent!r}")
    if gain_e_per_dn is not None and not (np.isfinite(gain_e_per_dn) and gain_e_per_dn > 0):
        raise DetectionInputError(f"gain_e_per_dn must be a positive number, got {gain_e_per_dn!r}")


def occlusion_test(blobs: Blobs, index: np.ndarray, centre: np.ndarray, radius: np.ndarray,
                   com: np.ndarray, normal: np.ndarray, false_alarm: float = FALSE_ALARM,
                   min_hidden_fraction: float = MIN_HIDDEN_FRACTION,
                   min_radius_px: float = MIN_RADIUS_PX, psf_sigma_px: float = 0.6,
                   limb_exponent: float = 1.0, gain_e_per_dn: float | None = None,
                   radius_px: np.ndarray | None = None, axis_ratio: np.ndarray | None = None,
                   blur_start: np.ndarray | None = None, pad: int = 2,
                   iterations: int = 12) -> OcclusionTest:
    """Test blobs for a hidden part: whole disc against a disc cut by a straight edge.

    Parameters
    ----------
    blobs : Blobs
    index : (k,) int
        The blobs to test.
    centre : (k, 2) float
        Start of the whole disc's centre (e.g. the rim's ellipse centre), px.
    radius : (k,) float
        Start of the disc radius, px.
    com : (k, 2) float
        The blobs' weighted centres of mass, px.
    normal : (k, 2) float
        Unit vector of each blob's minor axis (where an edge would cut it).
    false_alarm : float
        Nominal false-alarm probability per blob.
    min_hidden_fraction : float
        Least share of the disc the edge must hide.
    min_radius_px : float
        Blobs whose whole-disc radius is smaller are not flagged.
    psf_sigma_px, limb_exponent : float
        The disc's blur (lens) and limb darkening, as ``disc_psf``.
    gain_e_per_dn : float, optional
        Electrons per DN for the shot noise; estimated when not given.
    radius_px : (k,) float, optional
        The marker's image radius known from elsewhere (the 3D point's depth),
        px: where finite, the cut disc's fit starts from it (it is not held:
        the model's radius is that of its own profile, within a few percent
        of the silhouette's, and a held radius a few percent off moves a
        half disc's centre along the edge's normal).
    axis_ratio : (k,) float, optional
        The blobs' measured axis ratios (semi-minor over semi-major axis of the
        rim's ellipse): where given, a blob is flagged only if it is at most
        :data:`SHAPE_SLACK` rounder than the visible part of the fitted cut
        disc (a round blob is no disc with a fifth of it cut off).
    pad, iterations : int
        Window margin, px, and most Levenberg-Marquardt iterations of each fit.

    Returns
    -------
    OcclusionTest

    Raises
    ------
    DetectionInputError
        For an option out of range.
    """
    _check(false_alarm, min_hidden_fraction, psf_sigma_px, limb_exponent, gain_e_per_dn)
    # Wild trial steps on odd blobs overflow; their costs are not finite and are refused,
    # and a fit that ends non-finite is not judged.
    with np.errstate(all="ignore"):
        return _occlusion_test(blobs, index, centre, radius, com, normal, false_alarm,
                               min_hidden_fraction, min_radius_px, psf_sigma_px, limb_exponent,
                               gain_e_per_dn, radius_px, axis_ratio, blur_start, pad, iterations)


def _occlusion_test(blobs, index, centre, radius, com, normal, false_alarm, min_hidden_fraction,
                    min_radius_px, psf_sigma_px, limb_exponent, gain_e_per_dn, radius_px,
                    axis_ratio, blur_start, pad, iterations) -> OcclusionTest:
    index = np.asarray(index, np.int64)
    k = len(index)
    out = {name: np.full(k, np.nan) for name in
           ("statistic", "chi2_disc", "chi2_cut", "hidden_fraction", "sigma", "radius_px")}
    out["xy"], out["normal"] = np.full((k, 2), np.nan), np.full((k, 2), np.nan)
    out["blur"] = np.zeros((k, 2))
    out["n_used"] = np.zeros(k, np.int64)
    occluded = np.zeros(k, bool)
    fitted = np.flatnonzero(blobs.area[index] <= MAX_FIT_AREA_PX)
    if len(fitted) == 0:
        return OcclusionTest(index=index, occluded=occluded, **out)
    blur = float(np.sqrt(psf_sigma_px**2 + 1.0 / 12.0))
    c = 0.5 * float(limb_exponent)
    centre, com = np.asarray(centre, np.float64), np.asarray(com, np.float64)
    normal, radius = np.asarray(normal, np.float64), np.asarray(radius, np.float64)
    if axis_ratio is not None:
        axis_ratio = np.broadcast_to(np.asarray(axis_ratio, np.float64), (k,))
    if blur_start is not None:
        blur_start = np.broadcast_to(np.asarray(blur_start, np.float64), (k, 2))
    r_known = np.full(k, np.nan) if radius_px is None else np.broadcast_to(
        np.asarray(radius_px, np.float64), (k,))
    # Size groups (as positions in ``index``): each group's fit costs tens of array
    # passes, so groups are split off only for much wasted window area (or memory).
    groups = _size_groups(blobs, index, fitted, pad)
    wins = [_Windows(blobs, index[g], pad) for g in groups]
    kernel = _cut_disc_module._cutdisc
    small_ring = any((w.ring.sum(axis=(1, 2)) < _MIN_RING_PX).any() for w in wins)
    # the rings' variances in numpy only without the kernel or to pool the small rings'
    ring = ([w.ring_variance() for w in wins] if kernel is None or small_ring
            else [(None, None)] * len(wins))
    v_pool = 1.0
    if small_ring:
        dev = np.concatenate([d for _, d in ring])
        if len(dev) >= 8:
            mad = np.median(np.abs(dev - np.median(dev)))
            v_pool = max(float((1.4826 * mad) ** 2), 1.0 / 12.0)
    sat = float(np.iinfo(blobs.image.dtype).max) if blobs.image.dtype.kind in "ui" else np.inf
    thr = -2.0 * np.log(false_alarm)
    far = 1e6  # the whole disc: its edge this far away
    fits = []
    for g, w, (v_ring, _) in zip(groups, wins, ring):
        kk = len(g)
        if kernel is not None:  # the same in one pass a window
            v, top = np.empty(kk), np.empty(kk)
            contrast, use = np.empty(w.data.shape), w.use.astype(np.uint8)
            kernel.prepare(np.ascontiguousarray(w.data), w.ring.astype(np.uint8),
                           w.mask.astype(np.uint8), use, np.ascontiguousarray(w.background),
                           float(v_pool), sat, v, top, contrast, kk, w.s)
            use = use.view(bool)
        else:
            v = np.where(np.isfinite(v_ring), v_ring, v_pool)
            contrast = np.maximum(w.data - w.background[:, None, None], 0.0)
            top = np.max(np.where(w.mask, w.data, -np.inf), axis=(1, 2))
            # Clipped cores: the dtype's maximum, or a plateau at the blob's top below it.
            tol = np.maximum.reduce([np.ones(kk), 2.0 * np.sqrt(v),
                                     0.02 * np.maximum(top - w.background, 0.0)])
            plateau = (w.mask & (w.data >= (top - tol)[:, None, None])).sum(axis=(1, 2)) >= 3
            clip = np.minimum(np.where(plateau, top - tol, sat), sat)
            use = w.use & (w.data < clip[:, None, None])
        # bounds of both problems of each window (rows: the whole discs, then the cut ones)
        lower = np.empty((2, kk, 7))
        lower[..., 0], lower[..., 1] = w.xs[:, 0] - 0.5, w.ys[:, 0] - 0.5
        lower[..., 2:] = (1e-6, -np.inf, 0.5, -np.inf, -np.inf)
        upper = np.empty((2, kk, 7))
        upper[..., 0], upper[..., 1] = w.xs[:, -1] + 0.5, w.ys[:, -1] + 0.5
        upper[..., 2:] = (np.inf, np.inf, float(w.s), np.inf, np.inf)
        amp = np.maximum(top - w.background, 1.0)
        r0 = np.clip(np.where(np.isfinite(radius[g]), radius[g], 2.0), 0.6, 0.9 * w.s)
        xy0 = np.where(np.isfinite(centre[g]), centre[g], com[g])
        # Two problems per window: the whole disc (its edge held far away) from the rim's
        # ellipse, and the cut disc with its edge through the centre, across the blob's
        # minor axis, on the side whose start fits the pixels better; the centre lies
        # 4 R / (3 pi) from the visible half's centre of mass.
        r1 = np.where(np.isfinite(r_known[g]), r_known[g], r0)
        sides = []
        for sign in (1.0, -1.0):
            n_ = sign * normal[g]  # towards the hidden side
            xy = com[g] + (4.0 / (3.0 * np.pi)) * r1[:, None] * n_
            sides.append(np.column_stack([xy, amp, w.background, r1,
                                          np.arctan2(n_[:, 1], n_[:, 0]), np.zeros(kk)]))
        two = np.concatenate([np.arange(kk), np.arange(kk)])
        cost = fit_costs(np.concatenate(sides), w.xs[two], w.ys[two], w.data[two],
                         use[two].astype(np.float64), blur, c).reshape(2, kk)
        cut0 = np.where((cost[1] < cost[0])[:, None], sides[1], sides[0])
        starts = [np.column_stack([xy0, amp, w.background, r0, np.zeros(kk), np.full(kk, far)]),
                  cut0]
        free = np.ones((2 * kk, 7))
        free[:kk, 5:] = 0.0
        fits.append((g, w, v, contrast, use, np.concatenate(starts), lower.reshape(2 * kk, 7),
                     upper.reshape(2 * kk, 7), free))
    # Both models fitted at once, weighted by the ring variance and, after one
    # iteration, by the shot noise estimated from the cut discs' residuals (unless the
    # gain is given).
    solved = []
    for g, w, v, contrast, use, p0, lower, upper, free in fits:
        kk = len(g)
        rep = np.concatenate([np.arange(kk), np.arange(kk)])
        if gain_e_per_dn is not None:
            sw = np.where(use, 1.0 / np.sqrt(v[:, None, None] + contrast / gain_e_per_dn), 0.0)
            p, cost, sw = fit_cut_discs(p0, w.data[rep], sw[rep], w.xs[rep], w.ys[rep], lower, upper, blur,
                              c, iterations, free)
        else:
            sw = np.where(use, 1.0 / np.sqrt(v)[:, None, None], 0.0)
            p, cost, sw = fit_cut_discs(p0, w.data[rep], sw[rep], w.xs[rep], w.ys[rep], lower, upper, blur,
                              c, iterations, free, partial(_reweight, w.data, v, contrast, use))
        solved.append((p, cost, sw))
    for (g, w, _v, _c, use, _, _, _, _), (p, cost, sw) in zip(fits, solved):
        kk = len(g)
        sw = sw[kk:].astype(np.float64)
        pd_, pb = p[:kk], p[kk:]
        chi0, chi1 = (np.where(np.isfinite(x), x, np.inf) for x in (cost[:kk], cost[kk:]))
        # The whole disc is the cut disc with its edge far away: H1's minimum is at most H0's.
        chi_best = np.fmin(chi1, chi0)
        n_used = use.sum(axis=(1, 2))
        scale = np.maximum(chi_best / np.maximum(n_used - 7, 1), 1.0)
        stat = (chi0 - chi_best) / scale
        frac = hidden_fraction(pb[:, 6], pb[:, 4])  # the share beyond the edge, t > 0
        good = (np.isfinite(stat) & np.isfinite(pb).all(axis=1) & (n_used >= 12)
                & (pd_[:, 2] > 0) & (pb[:, 2] > 0))
        # The blob's whole-disc radius; where that fit collapsed (a clipped core left out,
        # compression's ringing: a radius under half the rim's) the rim's.
        r_rim = np.where(np.isfinite(radius[g]), radius[g], pd_[:, 4])
        r_whole = np.where(pd_[:, 4] < 0.5 * r_rim, r_rim, pd_[:, 4])
        sig = good & (stat > thr) & (r_whole >= min_radius_px)
        pb = np.column_stack([pb, np.zeros((kk, 2)), np.full(kk, blur)])
        ns = 1
        if blur_start is not None:
            # Motion blur: the significant blobs against the whole disc smeared by a free
            # blur, and (where that is not plainly worse) the smeared cut disc.
            f = np.flatnonzero(sig)
            geo = _geometry_ok(frac[f], pb[f], axis_ratio, g[f], blur, min_hidden_fraction)
            geo_all = np.zeros(kk, bool)
            geo_all[f] = geo
            if len(f):  # plainly asymmetric cuts are no smeared whole disc (cost only)
                z = asymmetry(w.data[f], sw[f], w.mask[f], w.background[f], pb[f, 5], w.xs[f],
                               w.ys[f])
                rest = ~(geo & (np.abs(z) / np.sqrt(scale[f]) > ASYMMETRY_Z))
                f, geo = f[rest], geo[rest]
            if len(f):
                geo_all = None  # the smeared cuts change some blobs' geometry
                ns, keep, pbl, frac_b, stat_b = smeared_test(
                    w, f, sw, pd_[f], pb[f], chi_best[f], n_used[f], blur_start[g[f]], geo, blur,
                    c, thr, iterations)
                stat[f] = stat_b
                better = np.isfinite(pbl).all(axis=1)
                frac[f[better]] = frac_b[better]
                pb[f[better]] = pbl[better]
                sig[f] = keep
        if blur_start is not None and geo_all is not None:
            occ = sig & geo_all  # the unsmeared cuts' geometry, judged above
        else:
            f = np.flatnonzero(sig)
            occ = sig.copy()
            occ[f] = _geometry_ok(frac[f], pb[f], axis_ratio, g[f], blur, min_hidden_fraction)
        # The centre's uncertainty, for the flagged blobs only.
        sigma = np.full(kk, np.nan)
        f = np.flatnonzero(occ)
        if len(f):
            smeared = np.any(pb[f, 7:9] != 0, axis=1)
            for sel, q, n_s in ((~smeared, 7, 1), (smeared, 10, ns)):
                if sel.any():
                    fs = f[sel]
                    sigma[fs] = _centre_sigma(pb[fs, :q], w.xs[fs], w.ys[fs], sw[fs], scale[fs],
                                              blur, c, n_s)
        out["statistic"][g] = np.where(good, stat, np.nan)
        out["chi2_disc"][g], out["chi2_cut"][g] = chi0, chi_best
        out["n_used"][g] = n_used
        out["hidden_fraction"][g] = frac
        out["xy"][g] = np.where(good[:, None], pb[:, :2], np.nan)
        out["sigma"][g] = sigma
        out["radius_px"][g] = r_whole
        out["normal"][g] = np.column_stack([np.cos(pb[:, 5]), np.sin(pb[:, 5])])
        out["blur"][g] = pb[:, 7:9]
        occluded[g] = occ
    return OcclusionTest(index=index, occluded=occluded, **out)
