"""Is a blob a marker partly hidden by a straight edge? A likelihood-ratio test at its own noise.

For each blob tested, two models are fitted to the pixels of its window by
weighted least squares (Levenberg-Marquardt, batched over the windows of a
size group):

- H0, the whole disc: ``mu = b + A P(r)`` with ``P(r) = Phi((R - r) / s) (1 -
  c r^2 / R^2)``, a disc of radius ``R`` blurred by a Gaussian of ``s = sqrt(psf^2
  + 1/12)`` px (lens and pixel), limb-darkened with ``c = limb_exponent / 2``
  (the first term of ``cos(theta) ** limb_exponent``); 5 parameters
  ``(x0, y0, A, b, R)``.
- H1, the same disc cut by a straight blurred edge: ``mu = b + A P(r) E(t)``,
  ``E = Phi(-t / s)``, ``t = (x - x0) cos(theta) + (y - y0) sin(theta) - d``;
  2 parameters more (the edge's direction ``theta`` and offset ``d`` from the
  centre). It is fitted from two starts, the edge on either side of the
  blob's minor axis (the weighted moments' short direction), through the
  centre; the better fit is kept and the other kept as the alternative.

Both are weighted by the same pixel variance, the blob's own: ``var = v_ring
+ max(value - background, 0) / gain``, with ``v_ring`` the robust (MAD)
variance of the window's ring (pixels 3 px or more from the blob and from
other blobs; the pooled variance of all tested windows where a ring has
fewer than 16 pixels) and ``1 / gain`` the shot-noise slope, given or
estimated from the H0 fits' residuals pooled over the tested blobs. Pixels
of other blobs (and 2 px around them), outside the image, or clipped are left
out: clipped are those at the dtype's maximum, and those within ``max(1,
2 sigma)`` of a blob's brightest pixel when at least three pixels lie there
(a saturated core clipped below full scale, as real cameras and video
codecs do). Without that, every saturated marker would look occluded.

The statistic is ``F = (chi2_0 - chi2_1) / max(chi2_1 / (n - 7), 1)``: the
chi-square gain of the two extra parameters, in units of the H1 fit's own
residual variance when that exceeds the model's (compression, fixed-pattern
noise and model misfit inflate both fits alike; dividing by it keeps the
test's size). A blob is occluded when ``F > -2 ln(false_alarm)`` (the
chi-square quantile of 2 degrees of freedom: 13.8 at the default 1e-3 per
blob) and the fitted edge hides at least ``min_hidden_fraction`` of the disc
(0.15 by default: an edge shaving a thin rim absorbs the misfit of a
symmetric profile, not an occlusion). The edge's direction is not defined
under H0 (no edge), so the nominal chi-square tail is optimistic; the
measured false-alarm rates on rendered markers are in docs/benchmarks.md.

Below :data:`MIN_RADIUS_PX` (disc radius) occlusion is not judged. The limit
is where a half-hidden marker stops being told from a whole one at a typical
contrast (peak 200 DN over 3 DN of noise, 8 bit, 0.6 px PSF): the expected
``F`` of a half-hidden disc falls as its radius shrinks towards the blur,
since the half-disc's blurred image then approaches a smaller whole disc
shifted by ``0.42 R``; it is 25-60 at 2 px and falls under the threshold
around 1.2-1.5 px (``tests/detect/test_occlusion_test.py`` measures the hit
rate at 2 and 3 px). The limit is kept at 2 px, where that rate is still
above 90 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from detect.errors import DetectionInputError
from detect.regions import MAX_FIT_AREA_PX, Blobs

__all__ = ["FALSE_ALARM", "MIN_HIDDEN_FRACTION", "MIN_RADIUS_PX", "OcclusionTest",
           "hidden_fraction", "occlusion_test"]

FALSE_ALARM = 1e-3
"""Nominal false-alarm probability of the test, per blob."""
MIN_HIDDEN_FRACTION = 0.15
"""Least share of the disc the fitted edge must hide for a blob to be judged occluded."""
MIN_RADIUS_PX = 2.0
"""Smallest disc radius (px) at which occlusion is judged; smaller blobs are never flagged."""

_MIN_RING_PX = 16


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
    xy, xy_alt : (k, 2) float64
        Disc centre of the better H1 fit and of the other one, px; NaN where
        it failed (``xy_alt`` also where both starts found the same fit).
    sigma : (k,) float64
        Uncertainty per axis of ``xy``, px (the fit's covariance scaled by
        its reduced chi-square when above 1).
    radius_px : (k,) float64
        Disc radius of H0, px.
    normal : (k, 2) float64
        Unit normal of the better H1 fit's edge, pointing to the hidden side.
    """

    index: np.ndarray
    occluded: np.ndarray
    statistic: np.ndarray
    chi2_disc: np.ndarray
    chi2_cut: np.ndarray
    n_used: np.ndarray
    hidden_fraction: np.ndarray
    xy: np.ndarray
    xy_alt: np.ndarray
    sigma: np.ndarray
    radius_px: np.ndarray
    normal: np.ndarray


def hidden_fraction(offset: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Share of a uniform disc beyond a straight line at ``offset`` from its centre.

    Parameters
    ----------
    offset : (k,) float
        Signed distance of the line from the centre, px, positive when the
        centre is on the visible side.
    radius : (k,) float
        Disc radius, px.

    Returns
    -------
    (k,) float64 in [0, 1]
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.clip(np.asarray(offset, np.float64) / np.asarray(radius, np.float64), -1.0, 1.0)
    return (np.arccos(u) - u * np.sqrt(1.0 - u * u)) / np.pi


_LOGISTIC = 1.702  # logistic(1.702 z) is within 0.01 of the normal CDF Phi(z) everywhere


def _sigmoid(z: np.ndarray) -> np.ndarray:
    """``1 / (1 + exp(-1.702 z))``: the blurred step (cheaper than the normal CDF)."""
    with np.errstate(over="ignore"):  # exp(large) = inf gives the exact limit 0
        return 1.0 / (1.0 + np.exp(-_LOGISTIC * z))


def _spot_raw(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, s: float, c: float, jacobian: bool):
    """The cut disc (7 parameters) and its Jacobian: (k, S, S) and (k, S, S, 7) float64.

    ``mu = b + A P(r) E(t)`` with ``P = sig((R - r) / s) (1 - c r^2 / R^2)``, ``E =
    sig(-t / s)`` and ``sig`` the logistic stand-in for the normal CDF; an edge offset
    ``d`` of 1e6 px or more (the whole disc) gives ``E = 1`` exactly.
    """
    p = p.astype(xs.dtype, copy=False)
    x0, y0, A, b, R = (p[:, j, None, None] for j in range(5))
    ct, st, d = np.cos(p[:, 5, None, None]), np.sin(p[:, 5, None, None]), p[:, 6, None, None]
    dx = xs[:, None, :] - x0
    dy = ys[:, :, None] - y0
    r2 = dx * dx + dy * dy
    r = np.sqrt(r2)
    F = _sigmoid((R - r) / s)
    R2 = R * R
    L = 1.0 - (c / R2) * r2
    P = F * L
    t = dx * ct + dy * st - d
    E = _sigmoid(-t / s)
    AE = A * E
    mu = b + AE * P
    if not jacobian:
        return mu, None
    k = _LOGISTIC / s
    g = k * F * (1.0 - F)  # d F / d (R - r)
    # d P / d r divided by r (finite at r = 0 where the blur is smooth).
    dPdr_r = -g * L / np.maximum(r, 1e-9) - F * (2.0 * c / R2)
    APd = -k * A * P * E * (1.0 - E)  # d mu / d t
    J = np.empty(mu.shape + (7,), mu.dtype)
    J[..., 0] = -AE * dPdr_r * dx - APd * ct
    J[..., 1] = -AE * dPdr_r * dy - APd * st
    J[..., 2] = E * P
    J[..., 3] = 1.0
    J[..., 4] = AE * (g * L + F * (2.0 * c / (R2 * R)) * r2)
    J[..., 5] = APd * (dy * ct - dx * st)
    J[..., 6] = -APd
    return mu, J


def _spot(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, s: float, c: float, jacobian: bool):
    """:func:`_spot_raw` with overflow (wild trial steps: their cost is not finite) quiet."""
    with np.errstate(over="ignore", invalid="ignore"):
        return _spot_raw(p, xs, ys, s, c, jacobian)


def _clip(p: np.ndarray, lower: np.ndarray, upper: np.ndarray, blur: float,
          cut: np.ndarray) -> np.ndarray:
    """Parameters within their bounds; a cut disc's edge offset within ``[-0.8 R, R + 3 s]``."""
    p = np.clip(p, lower, upper)
    p[cut, 6] = np.clip(p[cut, 6], -0.8 * p[cut, 4], p[cut, 4] + 3.0 * blur)
    return p


def _lm(p, data, sw, xs, ys, lower, upper, blur, c, iterations, free):
    """Levenberg-Marquardt of the weighted residuals ``sw * (data - mu)``, batched over windows.

    ``free`` (k, 7) float: 1 for a fitted parameter, 0 for one held at its start
    (the whole disc holds its edge far away). Windows leave the batch as they
    converge (the cost falls by less than 0.01 + 1e-5 of itself, or no step lowers
    it). Returns the parameters (k, 7) and their weighted residual sums (k,).
    The model is evaluated in single precision, in coordinates relative to each
    window's corner (the normal equations are solved in double precision).
    """
    k, q = p.shape
    cut = free[:, 6] > 0
    origin = np.zeros((k, q))
    origin[:, 0], origin[:, 1] = xs[:, 0], ys[:, 0]
    f32 = np.float32
    xs, ys = (xs - xs[:, :1]).astype(f32), (ys - ys[:, :1]).astype(f32)
    data, sw = (data - 0.0).astype(f32), sw.astype(f32)
    p, lower, upper = p - origin, lower - origin, upper - origin
    p = _clip(p, lower, upper, blur, cut)
    cost = np.full(k, np.inf)
    act = np.arange(k)
    lam = np.full(k, 1e-3)
    mu, J = _spot(p, xs, ys, blur, c, True)
    res = sw * (data - mu)
    Jw = (J * sw[..., None]).reshape(k, -1, q)
    cost = np.einsum("kij,kij->k", res, res).astype(np.float64)
    res = res.reshape(k, -1)
    eye = np.eye(q)
    held = (1.0 - free)[:, :, None] * eye
    for _ in range(iterations):
        if len(act) == 0:
            break
        Ja = Jw
        JT = Ja.transpose(0, 2, 1)
        fa = free[act]
        H = (JT @ Ja).astype(np.float64) * (fa[:, :, None] * fa[:, None, :]) + held[act]
        g = (JT @ res[..., None])[..., 0].astype(np.float64) * fa
        A = H + lam[act, None, None] * np.diagonal(H, axis1=1, axis2=2)[:, :, None] * eye
        try:
            delta = np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            delta = np.stack([np.linalg.lstsq(m, v, rcond=None)[0] for m, v in zip(A, g)])
        pt = _clip(p[act] + delta, lower[act], upper[act], blur, cut[act])
        mu_t, J_t = _spot(pt, xs[act], ys[act], blur, c, True)
        res_t = (sw[act] * (data[act] - mu_t)).reshape(len(act), -1)
        cost_t = np.einsum("ki,ki->k", res_t, res_t).astype(np.float64)
        acc = np.isfinite(cost_t) & (cost_t <= cost[act])
        conv = acc & (cost[act] - cost_t <= 0.01 + 1e-5 * cost_t)
        ia = act[acc]
        p[ia], cost[ia] = pt[acc], cost_t[acc]
        res[acc] = res_t[acc]
        Jw[acc] = (J_t[acc] * sw[ia][..., None]).reshape(len(ia), Jw.shape[1], q)
        lam[act] = np.where(acc, np.maximum(lam[act] / 4.0, 1e-7), lam[act] * 8.0)
        stop = conv | (lam[act] >= 1e6)
        keep = ~stop
        act, Jw, res = act[keep], Jw[keep], res[keep]
    return p + origin, cost


class _Windows:
    """One size group's windows: data, weights' inputs and starts."""

    def __init__(self, blobs: Blobs, idx: np.ndarray, pad: int) -> None:
        p = blobs.patches(pad=pad, index=idx)
        k, s, _ = p.mask.shape
        self.k, self.s = k, s
        finite = np.isfinite(p.values)
        u8 = p.others.astype(np.uint8).reshape(-1, s)
        near_others = cv2.dilate(u8, np.ones((5, 5), np.uint8)).reshape(k, s, s).astype(bool)
        near = cv2.dilate(p.mask.astype(np.uint8).reshape(-1, s),
                          np.ones((7, 7), np.uint8)).reshape(k, s, s).astype(bool)
        self.data = np.where(finite, p.values, 0.0)
        self.ring = finite & ~near & ~near_others & ~p.others
        self.background = p.background
        self.use = finite & ~(near_others & ~p.mask)
        self.xs = (p.x0[:, None] + np.arange(s)).astype(np.float64)
        self.ys = (p.y0[:, None] + np.arange(s)).astype(np.float64)
        self.mask = p.mask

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
                   radius_px: np.ndarray | None = None, pad: int = 3,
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
                               gain_e_per_dn, radius_px, pad, iterations)


def _occlusion_test(blobs, index, centre, radius, com, normal, false_alarm, min_hidden_fraction,
                    min_radius_px, psf_sigma_px, limb_exponent, gain_e_per_dn, radius_px, pad,
                    iterations) -> OcclusionTest:
    index = np.asarray(index, np.int64)
    k = len(index)
    out = {name: np.full(k, np.nan) for name in
           ("statistic", "chi2_disc", "chi2_cut", "hidden_fraction", "sigma", "radius_px")}
    out["xy"], out["xy_alt"], out["normal"] = (np.full((k, 2), np.nan) for _ in range(3))
    out["n_used"] = np.zeros(k, np.int64)
    occluded = np.zeros(k, bool)
    fitted = np.flatnonzero(blobs.area[index] <= MAX_FIT_AREA_PX)
    if len(fitted) == 0:
        return OcclusionTest(index=index, occluded=occluded, **out)
    blur = float(np.sqrt(psf_sigma_px**2 + 1.0 / 12.0))
    c = 0.5 * float(limb_exponent)
    centre, com = np.asarray(centre, np.float64), np.asarray(com, np.float64)
    normal, radius = np.asarray(normal, np.float64), np.asarray(radius, np.float64)
    r_known = np.full(k, np.nan) if radius_px is None else np.broadcast_to(
        np.asarray(radius_px, np.float64), (k,))
    pos_of = {int(b): i for i, b in enumerate(index)}
    groups = [np.array([pos_of[int(b)] for b in g])
              for g in blobs.window_groups(pad=pad, index=index[fitted])]
    wins = [_Windows(blobs, index[g], pad) for g in groups]
    ring = [w.ring_variance() for w in wins]
    dev = np.concatenate([d for _, d in ring])
    if len(dev) >= 8:
        mad = np.median(np.abs(dev - np.median(dev)))
        v_pool = max(float((1.4826 * mad) ** 2), 1.0 / 12.0)
    else:
        v_pool = 1.0
    sat = float(np.iinfo(blobs.image.dtype).max) if blobs.image.dtype.kind in "ui" else np.inf
    thr = -2.0 * np.log(false_alarm)
    far = 1e6  # the whole disc: its edge this far away
    fits = []
    for g, w, (v_ring, _) in zip(groups, wins, ring):
        kk = len(g)
        v = np.where(np.isfinite(v_ring), v_ring, v_pool)
        contrast = np.maximum(w.data - w.background[:, None, None], 0.0)
        top = np.max(np.where(w.mask, w.data, -np.inf), axis=(1, 2))
        # Clipped cores: the dtype's maximum, or a plateau at the blob's top below it.
        tol = np.maximum.reduce([np.ones(kk), 2.0 * np.sqrt(v),
                                 0.02 * np.maximum(top - w.background, 0.0)])
        plateau = (w.mask & (w.data >= (top - tol)[:, None, None])).sum(axis=(1, 2)) >= 3
        clip = np.minimum(np.where(plateau, top - tol, sat), sat)
        use = w.use & (w.data < clip[:, None, None])
        lower = np.column_stack([w.xs[:, 0] - 0.5, w.ys[:, 0] - 0.5, np.full(kk, 1e-6),
                                 np.full(kk, -np.inf), np.full(kk, 0.5),
                                 np.full((kk, 2), -np.inf)])
        upper = np.column_stack([w.xs[:, -1] + 0.5, w.ys[:, -1] + 0.5, np.full(kk, np.inf),
                                 np.full(kk, np.inf), np.full(kk, float(w.s)),
                                 np.full((kk, 2), np.inf)])
        amp = np.maximum(top - w.background, 1.0)
        r0 = np.clip(np.nan_to_num(radius[g], nan=2.0), 0.6, 0.9 * w.s)
        xy0 = np.where(np.isfinite(centre[g]), centre[g], com[g])
        # Two problems per window: the whole disc (its edge held far away) from the rim's
        # ellipse, and the cut disc with its edge through the centre, on the blob's minor
        # axis, on the side the blob's profile along it is skewed away from (a half disc's
        # light piles up at its straight edge and tails off towards its arc); the centre
        # lies 4 R / (3 pi) from the visible half's centre of mass.
        tn = ((w.xs[:, None, :] - com[g, 0, None, None]) * normal[g, 0, None, None]
              + (w.ys[:, :, None] - com[g, 1, None, None]) * normal[g, 1, None, None])
        m3 = np.sum(np.where(w.mask & use, contrast, 0.0) * tn**3, axis=(1, 2))
        n_ = np.where(m3 > 0, -1.0, 1.0)[:, None] * normal[g]  # towards the hidden side
        r1 = np.where(np.isfinite(r_known[g]), r_known[g], r0)
        xy = com[g] + (4.0 / (3.0 * np.pi)) * r1[:, None] * n_
        starts = [np.column_stack([xy0, amp, w.background, r0, np.zeros(kk), np.full(kk, far)]),
                  np.column_stack([xy, amp, w.background, r1, np.arctan2(n_[:, 1], n_[:, 0]),
                                   np.zeros(kk)])]
        free = np.ones((2 * kk, 7))
        free[:kk, 5:] = 0.0
        fits.append((g, w, v, contrast, use, np.concatenate(starts), np.tile(lower, (2, 1)),
                     np.tile(upper, (2, 1)), free))
    # The fits weighted by the ring variance alone; then the shot-noise slope from the
    # better cut disc's residuals (it fits whole and cut discs alike), pooled over the
    # tested blobs: excess squared residual per DN of contrast; then both models' chi2
    # with the full weights at those solutions (a reweighting moves the minima by
    # second-order amounts only).
    num = den = 0.0
    solved = []
    for g, w, v, contrast, use, p0, lower, upper, free in fits:
        kk = len(g)
        rep = np.tile(np.arange(kk), 2)
        sw = np.where(use, 1.0 / np.sqrt(v)[:, None, None], 0.0)
        p, cost = _lm(p0, w.data[rep], sw[rep], w.xs[rep], w.ys[rep], lower, upper, blur, c,
                      iterations, free)
        cost = np.where(np.isfinite(cost), cost, np.inf).reshape(2, kk)
        pb = np.where((cost[1] <= cost[0])[:, None], p[kk:], p[:kk])
        mu, _ = _spot(pb, w.xs, w.ys, blur, c, False)
        bright = use & (mu - pb[:, 3, None, None] > 0.25 * pb[:, 2, None, None])
        num += float(np.sum(np.where(bright, (w.data - mu) ** 2 - v[:, None, None], 0.0)))
        den += float(np.sum(np.where(bright, contrast, 0.0)))
        solved.append(p)
    inv_gain = (1.0 / gain_e_per_dn if gain_e_per_dn is not None
                else (max(num / den, 0.0) if den > 0 else 0.0))
    for (g, w, v, contrast, use, _, _, _, free), p in zip(fits, solved):
        kk = len(g)
        sw = np.where(use, 1.0 / np.sqrt(v[:, None, None] + inv_gain * contrast), 0.0)
        pd_, pb = p[:kk], p[kk:]
        mu0, _ = _spot(pd_, w.xs, w.ys, blur, c, False)
        mu1, J = _spot(pb, w.xs, w.ys, blur, c, True)
        e0, e1 = sw * (w.data - mu0), sw * (w.data - mu1)
        chi0 = np.sum(e0 * e0, axis=(1, 2))
        chi1 = np.sum(e1 * e1, axis=(1, 2))
        chi0, chi1 = (np.where(np.isfinite(x), x, np.inf) for x in (chi0, chi1))
        # The whole disc is the cut disc with its edge far away: H1's minimum is at most H0's.
        chi_best = np.fmin(chi1, chi0)
        n_used = use.sum(axis=(1, 2))
        scale = np.maximum(chi_best / np.maximum(n_used - 7, 1), 1.0)
        fb = free[kk:]
        Jw = (J * sw[..., None]).reshape(kk, -1, 7)
        H = (Jw.transpose(0, 2, 1) @ Jw) * (fb[:, :, None] * fb[:, None, :]) \
            + (1.0 - fb)[:, :, None] * np.eye(7)
        with np.errstate(invalid="ignore", divide="ignore"):
            stat = (chi0 - chi_best) / scale
            cov = np.full((kk, 7, 7), np.nan)
            inv_ok = np.isfinite(H).all(axis=(1, 2)) & (np.linalg.det(H) > 0)
            if inv_ok.any():
                cov[inv_ok] = np.linalg.inv(H[inv_ok])
        frac = hidden_fraction(pb[:, 6], pb[:, 4])  # the share beyond the edge, t > 0
        good = (np.isfinite(stat) & np.isfinite(pb).all(axis=1) & (n_used >= 12)
                & (pd_[:, 2] > 0) & (pb[:, 2] > 0))
        occ = (good & (stat > thr) & (frac >= min_hidden_fraction)
               & (pb[:, 4] >= min_radius_px))
        out["statistic"][g] = np.where(good, stat, np.nan)
        out["chi2_disc"][g], out["chi2_cut"][g] = chi0, chi_best
        out["n_used"][g] = n_used
        out["hidden_fraction"][g] = frac
        out["xy"][g] = np.where(good[:, None], pb[:, :2], np.nan)
        with np.errstate(invalid="ignore"):
            out["sigma"][g] = np.sqrt(0.5 * scale * (cov[:, 0, 0] + cov[:, 1, 1]))
        out["radius_px"][g] = pb[:, 4]
        out["normal"][g] = np.column_stack([np.cos(pb[:, 5]), np.sin(pb[:, 5])])
        occluded[g] = occ
    return OcclusionTest(index=index, occluded=occluded, **out)
