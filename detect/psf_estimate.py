"""The lens blur of an image (or a take), measured from its blobs: what ``two_hypothesis`` judges with.

The occlusion test (:mod:`detect.occlusion_test`) compares a whole disc with a
disc cut by a straight edge, both blurred by the lens and the pixel. When
its model's blur is smaller than the image's, neither hypothesis fits a
half-hidden marker and the evidence for the cut drowns in the misfit (8 px
markers half hidden by an edge under a 1.5 px blur, judged with the old
fixed 0.6 px: 23 of 40 found). The blur is a property of the lens, its
focus and the marker's distance, and is measured here from the image
rather than assumed.

The estimate is a profile likelihood. For each of up to :data:`MAX_BLOBS`
of the brightest blobs of fitting size (area :data:`MIN_AREA_PX` to
:data:`detect.regions.MAX_FIT_AREA_PX`), two descriptions of the blob are
fitted (weighted least squares, the pixel variance ``v0 + slope * signal``
of :mod:`detect.pixel_noise`, the clipped core and the pixels near other
blobs left out, as the test does) at each lens blur of :data:`PSF_GRID`:

- the test's own whole and cut discs (:func:`detect.cut_disc.fit_cut_discs`;
  the better of the two, the cut disc's chi-square counted with 2 per
  extra parameter): an occluded blob's straight edge is blurred by the same
  lens, and is a step whatever the limb darkening;
- the exact limb-darkened disc, ``(1 - r^2 / R^2) ** (limb_exponent / 2)``
  blurred by the Gaussian (a radial profile from a table made once by FFT,
  :func:`_limb_table`), about the whole-disc fit's centre, its radius
  searched and its brightness and background solved linearly. The test's
  model keeps only the limb law's first term, whose step at the rim makes a
  whole marker's edge look softer: with it alone an 8 px marker under a
  0.6 px blur measured 0.84 px, the studio's 0.68-0.76; with the exact
  profile 0.60 and 0.61-0.65.

The blob's blur is the minimum of a parabola through the lowest chi-square
on the grid and its two neighbours, on the curve of whichever description
fits the blob better (the exact whole disc for an unoccluded marker, the
cut disc for a hidden one); the image's is the median over its blobs (a
reflection, a smeared or a compressed blob counts for no more than one
vote), the take's the median over the blobs of the frames sampled by
:func:`detect.batch.detect_take`.

Measured (``tests/detect/test_psf_estimate.py``): the simulator's 8 px
markers under 0.6 and 1.5 px: 0.59-0.62 and 1.39-1.51 px whole, 0.60-0.71 and
1.1-1.6 px half hidden by an edge; OpenCV-drawn flat discs (``limb_exponent
0``) under ``cv2.GaussianBlur`` of 0.8 and 1.6 px, within 0.25 px. A blob's
chi-square curve is flat where the blur is small against the pixel (the
model's ``sqrt(psf^2 + 1/12)``): there the estimate is uncertain by about
0.1 px, harmless. The cut disc's centre is sensitive to the blur (the taped
bar's median error 0.086 px at 0.6, 0.10 at 0.7, 0.13 at 0.75): what the
estimate must get right.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from detect.cut_disc import cut_disc, fit_cut_discs
from detect.errors import DetectionInputError
from detect.pixel_noise import PixelNoise, pixel_noise_of
from detect.regions import MAX_FIT_AREA_PX, Blobs

__all__ = ["DEFAULT_PSF_SIGMA_PX", "MAX_BLOBS", "MIN_AREA_PX", "POOL_BLOBS", "PSF_GRID", "PsfEstimate",
           "blob_blur", "estimate_psf", "pool_psf", "resolve_psf_sigma"]

log = logging.getLogger(__name__)

PSF_GRID = (0.3, 0.6, 0.9, 1.2, 1.5, 1.9, 2.4)
"""Lens blurs (Gaussian sigma, px) at which each blob's models are fitted."""
MAX_BLOBS = 5
"""The brightest blobs of fitting size that take part, per image."""
MIN_AREA_PX = 12
"""Smaller blobs do not take part (their edge is a pixel or two: blur and radius trade off)."""
POOL_BLOBS = 15
"""A take's blur: the sampled frames are measured in turn until this many blobs have measured it."""
DEFAULT_PSF_SIGMA_PX = 0.6
"""The blur used where no blob can measure it (the simulator's lens), px."""
_PAD = 6
_CUT_PARAMETERS = 2
_ITERATIONS = 10
_CACHE_ATTR = "_psf_estimate"


@dataclass(frozen=True)
class PsfEstimate:
    """An image's or a take's lens blur (see the module).

    Attributes
    ----------
    sigma_px : float
        Gaussian sigma of the lens blur, px (:data:`DEFAULT_PSF_SIGMA_PX` when no blob measured it).
    n_blobs : int
        Blobs it was measured on (0: the default).
    """

    sigma_px: float
    n_blobs: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.sigma_px) and self.sigma_px >= 0):
            raise DetectionInputError(f"PsfEstimate needs a finite sigma_px >= 0, got {self.sigma_px!r}")


def _pick(blobs: Blobs) -> np.ndarray:
    """Up to :data:`MAX_BLOBS` blobs of fitting size, the brightest (by peak) first."""
    area = np.asarray(blobs.area)
    ok = np.flatnonzero((area >= MIN_AREA_PX) & (area <= MAX_FIT_AREA_PX))
    if len(ok) <= MAX_BLOBS:
        return ok
    peak = np.asarray(blobs.peak, np.float64)[ok] if hasattr(blobs, "peak") else area[ok].astype(float)
    return np.sort(ok[np.argsort(-peak, kind="stable")[:MAX_BLOBS]])


def _parabola_min(x: np.ndarray, y: np.ndarray) -> float:
    """Minimum of the parabola through the grid's lowest ``y`` and its neighbours (clamped to the grid)."""
    ok = np.isfinite(y)
    if ok.sum() < 1:
        return np.nan
    i = int(np.nanargmin(np.where(ok, y, np.inf)))
    if i == 0 or i == len(x) - 1 or not (ok[i - 1] and ok[i + 1]):
        return float(x[i])
    x0, x1, x2 = x[i - 1:i + 2]
    y0, y1, y2 = y[i - 1:i + 2]
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2**2 * (y0 - y1) + x1**2 * (y2 - y0) + x0**2 * (y1 - y2)) / den
    if not a > 0:
        return float(x1)
    return float(np.clip(-b / (2 * a), x0, x2))


@lru_cache(maxsize=4)
def _limb_table(limb_exponent: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radial profiles of the unit disc ``(1 - r^2) ** (limb_exponent / 2)`` blurred by a Gaussian.

    Returns ``(sigmas, rho, table)``: blur sigmas (in disc radii, geometric from 0.03 to 1.2),
    radii (in disc radii, 0 to 5.5) and the profile ``table[sigma, rho]`` (1 at the centre of
    the unblurred disc), from a 2-D FFT of the disc sampled 16 per radius (4 x 4 within each
    sample at the rim).
    """
    n, half = 192, 6.0
    h = 2 * half / n
    x = (np.arange(n) - n // 2) * h
    acc = np.zeros((n, n))
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    for dx in sub * h:
        for dy in sub * h:
            rr = (x[None, :] + dx) ** 2 + (x[:, None] + dy) ** 2
            acc += np.where(rr < 1.0, np.maximum(1.0 - rr, 0.0) ** (0.5 * limb_exponent), 0.0)
    f = np.fft.rfft2(np.fft.ifftshift(acc / 16.0))
    k2 = np.fft.fftfreq(n, h)[:, None] ** 2 + np.fft.rfftfreq(n, h)[None, :] ** 2
    sigmas = np.geomspace(0.03, 1.2, 28)
    rho = x[n // 2:]
    keep = rho <= 5.5
    rows = [np.fft.fftshift(np.fft.irfft2(f * np.exp(-2 * np.pi**2 * sg**2 * k2), s=(n, n)))[n // 2, n // 2:]
            for sg in sigmas]
    rows = [r[keep] for r in rows]
    return sigmas, rho[keep], np.array(rows)


def _radial_chi2(data: np.ndarray, sw: np.ndarray, xs: np.ndarray, ys: np.ndarray, centre: np.ndarray,
                 radius: np.ndarray, blur: float, limb_exponent: float) -> np.ndarray:
    """Weighted chi-square of the exact limb-darkened disc (radius searched, A and b linear), (k,).

    ``data, sw`` (k, S, S), ``xs, ys`` (k, S), ``centre`` (k, 2) px held, ``radius`` (k,) px the
    search's middle (9 radii from 0.88 to 1.12 of it), ``blur`` the total Gaussian sigma px.
    """
    sigmas, rho, table = _limb_table(float(limb_exponent))
    k = len(data)
    scale = np.linspace(0.88, 1.12, 9)
    R = np.maximum(radius[:, None] * scale[None, :], 0.5)                      # (k, m)
    ls = np.clip(np.log(blur / R), np.log(sigmas[0]), np.log(sigmas[-1]))
    at = np.interp(ls, np.log(sigmas), np.arange(len(sigmas)))
    i0 = np.minimum(at.astype(np.int64), len(sigmas) - 2)
    wt = (at - i0)[..., None]
    prof = (1 - wt) * table[i0] + wt * table[i0 + 1]                          # (k, m, nr)
    d = np.hypot(xs[:, None, :] - centre[:, 0, None, None], ys[:, :, None] - centre[:, 1, None, None])
    r = d[:, None] / R[:, :, None, None] / (rho[1] - rho[0])                 # (k, m, S, S) in steps
    j = np.minimum(r.astype(np.int64), len(rho) - 2)
    f = np.clip(r - j, 0.0, 1.0)
    flat = prof.reshape(k * len(scale), -1)
    base = (np.arange(k * len(scale)) * len(rho)).reshape(k, len(scale), 1, 1)
    t = (1 - f) * flat.reshape(-1)[base + j] + f * flat.reshape(-1)[base + j + 1]
    t = np.where(r >= len(rho) - 1, 0.0, t)
    w2 = (sw**2)[:, None]
    v = data[:, None]
    s0, s1, s2 = w2.sum(axis=(2, 3)), (w2 * t).sum(axis=(2, 3)), (w2 * t * t).sum(axis=(2, 3))
    y0, y1 = (w2 * v).sum(axis=(2, 3)), (w2 * v * t).sum(axis=(2, 3))
    det = s0 * s2 - s1 * s1
    with np.errstate(invalid="ignore", divide="ignore"):
        amp = (s0 * y1 - s1 * y0) / det
        b = (y0 - amp * s1) / s0
        chi = (w2 * (v - b[..., None, None] - amp[..., None, None] * t) ** 2).sum(axis=(2, 3))
    chi = np.where(np.isfinite(chi) & (amp > 0), chi, np.inf)
    return chi.min(axis=1)


def _group_blur(blobs: Blobs, idx: np.ndarray, noise: PixelNoise, grid: np.ndarray,
                limb_exponent: float) -> np.ndarray:
    """Each blob's blur (px) of one size group ``idx`` (see the module)."""
    import cv2

    p = blobs.patches(pad=_PAD, index=idx)
    k, s, _ = p.mask.shape
    finite = np.isfinite(p.values)
    near_others = cv2.dilate(p.others.astype(np.uint8).reshape(-1, s),
                             np.ones((5, 5), np.uint8)).reshape(k, s, s).astype(bool)
    data = np.where(finite, p.values, 0.0)
    bg = p.background
    contrast = np.maximum(data - bg[:, None, None], 0.0)
    top = np.max(np.where(p.mask, data, -np.inf), axis=(1, 2))
    sd0 = np.sqrt(noise.v0)
    sat = float(np.iinfo(blobs.image.dtype).max) if blobs.image.dtype.kind in "ui" else np.inf
    tol = np.maximum.reduce([np.ones(k), np.full(k, 2.0 * sd0), 0.02 * np.maximum(top - bg, 0.0)])
    plateau = (p.mask & (data >= (top - tol)[:, None, None])).sum(axis=(1, 2)) >= 3
    clip = np.minimum(np.where(plateau, top - tol, sat), sat)
    use = finite & ~(near_others & ~p.mask) & (data < clip[:, None, None])
    sw = np.where(use, 1.0 / np.sqrt(noise.variance(contrast)), 0.0)
    xs = (p.x0[:, None] + np.arange(s)).astype(np.float64)
    ys = (p.y0[:, None] + np.arange(s)).astype(np.float64)
    # Starts: the weighted centre and moments of the blob's pixels and their surroundings.
    w = np.where(use & (contrast > 0), contrast, 0.0)
    sw_ = np.maximum(w.sum(axis=(1, 2)), 1e-12)
    gx, gy = xs[:, None, :], ys[:, :, None]
    cx = (w * gx).sum(axis=(1, 2)) / sw_
    cy = (w * gy).sum(axis=(1, 2)) / sw_
    dx, dy = gx - cx[:, None, None], gy - cy[:, None, None]
    sxx = (w * dx * dx).sum(axis=(1, 2)) / sw_
    syy = (w * dy * dy).sum(axis=(1, 2)) / sw_
    sxy = (w * dx * dy).sum(axis=(1, 2)) / sw_
    minor = 0.5 * np.arctan2(2 * sxy, sxx - syy) + 0.5 * np.pi  # the short axis' direction
    r0 = np.clip(np.sqrt(np.asarray(blobs.area, np.float64)[idx] / np.pi) + 0.5, 1.0, 0.45 * s)
    amp = np.maximum(top - bg, 1.0)
    c = 0.5 * float(limb_exponent)
    far = 1e6
    whole = np.column_stack([cx, cy, amp, bg, r0, np.zeros(k), np.full(k, far)])
    sides = []
    for sign in (1.0, -1.0):
        th = minor + (0.0 if sign > 0 else np.pi)
        n_ = np.column_stack([np.cos(th), np.sin(th)])
        xy = np.column_stack([cx, cy]) + (4.0 / (3.0 * np.pi)) * r0[:, None] * n_
        sides.append(np.column_stack([xy, amp, bg, r0, th, np.zeros(k)]))
    blur0 = float(np.sqrt(grid[len(grid) // 2] ** 2 + 1.0 / 12.0))
    mu, _ = cut_disc(np.concatenate(sides), np.tile(xs, (2, 1)), np.tile(ys, (2, 1)), blur0, c, False)
    e = np.where(np.tile(use, (2, 1, 1)), np.tile(data, (2, 1, 1)) - mu, 0.0)
    cost = np.sum(e * e, axis=(1, 2)).reshape(2, k)
    cut = np.where((cost[1] < cost[0])[:, None], sides[1], sides[0])
    lower = np.column_stack([xs[:, 0] - 0.5, ys[:, 0] - 0.5, np.full(k, 1e-6), np.full(k, -np.inf),
                             np.full(k, 0.5), np.full((k, 2), -np.inf)])
    upper = np.column_stack([xs[:, -1] + 0.5, ys[:, -1] + 0.5, np.full(k, np.inf), np.full(k, np.inf),
                             np.full(k, float(s)), np.full((k, 2), np.inf)])
    free = np.ones((2 * k, 7))
    free[:k, 5:] = 0.0
    rep = np.tile(np.arange(k), 2)
    p0 = np.concatenate([whole, cut])
    chi = np.full((len(grid), k), np.nan)
    chi_r = np.full((len(grid), k), np.nan)
    with np.errstate(all="ignore"):
        for j, psf in enumerate(grid):
            blur = float(np.sqrt(psf**2 + 1.0 / 12.0))
            par, cst, _ = fit_cut_discs(p0, data[rep], sw[rep], xs[rep], ys[rep], np.tile(lower, (2, 1)),
                                        np.tile(upper, (2, 1)), blur, c, _ITERATIONS, free)
            cst = np.where(np.isfinite(cst), cst, np.inf)
            # The cut disc has two parameters more than the whole ones: a likelihood's fair share.
            chi[j] = np.fmin(cst[:k], cst[k:]) + 2.0 * _CUT_PARAMETERS
            good = np.isfinite(par).all(axis=1) & np.isfinite(cst)
            p0 = np.where(good[:, None], par, p0)  # the next blur starts from these
            chi_r[j] = _radial_chi2(data, sw, xs, ys, p0[:k, :2], p0[:k, 4], blur, limb_exponent)
    chi[~np.isfinite(chi)] = np.nan
    chi_r[~np.isfinite(chi_r)] = np.nan
    n_used = use.sum(axis=(1, 2))
    out = np.full(k, np.nan)
    for i in range(k):
        if n_used[i] < 12 or not (np.isfinite(chi[:, i]).any() or np.isfinite(chi_r[:, i]).any()):
            continue
        # The better-fitting description of the blob measures its blur: the exact whole disc
        # for an unoccluded marker, the cut disc for a hidden one.
        radial = np.nanmin(np.append(chi_r[:, i], np.inf)) <= np.nanmin(np.append(chi[:, i], np.inf))
        out[i] = _parabola_min(grid, chi_r[:, i] if radial else chi[:, i])
    return out


def blob_blur(blobs: Blobs, index: np.ndarray | None = None, noise: PixelNoise | None = None,
              limb_exponent: float = 1.0) -> np.ndarray:
    """The lens blur measured on each blob of ``index`` (default: :func:`_pick`'s), px.

    Parameters
    ----------
    blobs : Blobs
        The blobs of one image.
    index : (k,) int, optional
        Which blobs (positions in ``blobs``).
    noise : PixelNoise, optional
        The pixel noise (default: measured on ``blobs``, :func:`detect.pixel_noise.pixel_noise_of`).
    limb_exponent : float
        The disc model's limb darkening (as the occlusion test's).

    Returns
    -------
    (k,) float64
        Gaussian sigma of the blur per blob, px, within :data:`PSF_GRID`'s range; NaN where
        the fits failed or too few pixels were usable.
    """
    idx = _pick(blobs) if index is None else np.asarray(index, np.int64)
    if len(idx) == 0:
        return np.zeros(0)
    noise = pixel_noise_of(blobs, noise)
    grid = np.asarray(PSF_GRID, np.float64)
    out = np.full(len(idx), np.nan)
    pos = {int(b): i for i, b in enumerate(idx)}
    for g in blobs.window_groups(pad=_PAD, index=idx):
        at = np.array([pos[int(b)] for b in g], np.int64)
        out[at] = _group_blur(blobs, np.asarray(g, np.int64), noise, grid, limb_exponent)
    return out


def pool_psf(many: list, noise: PixelNoise | None = None, limb_exponent: float = 1.0) -> PsfEstimate:
    """One blur from the blobs of several images of one camera (a take's): the median over their blobs.

    The images are measured in turn until :data:`POOL_BLOBS` blobs have measured the blur.
    """
    vals, got = [], 0
    for b in many:  # the frames in turn, until POOL_BLOBS blobs have measured it
        if got >= POOL_BLOBS:
            break
        if b.n:
            vals.append(blob_blur(b, noise=noise, limb_exponent=limb_exponent))
            got += int(np.isfinite(vals[-1]).sum())
    v = np.concatenate(vals) if vals else np.zeros(0)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return PsfEstimate(DEFAULT_PSF_SIGMA_PX, 0)
    return PsfEstimate(float(np.median(v)), len(v))


def estimate_psf(blobs: Blobs, noise: PixelNoise | None = None, limb_exponent: float = 1.0) -> PsfEstimate:
    """The lens blur of one image's blobs (see the module); kept on ``blobs`` once measured."""
    hit = getattr(blobs, "__dict__", {}).get(_CACHE_ATTR)
    if hit is not None and hit[0] == (noise, limb_exponent):
        return hit[1]
    est = pool_psf([blobs], noise, limb_exponent)
    try:
        object.__setattr__(blobs, _CACHE_ATTR, ((noise, limb_exponent), est))
    except (AttributeError, TypeError):  # pragma: no cover - slots
        pass
    return est


def resolve_psf_sigma(psf_sigma_px, blobs: Blobs, noise: PixelNoise | None = None,
                      limb_exponent: float = 1.0) -> float:
    """``psf_sigma_px`` as a number: a number or a :class:`PsfEstimate` as given, ``"auto"``/None measured.

    Raises
    ------
    DetectionInputError
        For a string other than ``"auto"`` or a negative or non-finite number.
    """
    if psf_sigma_px is None or (isinstance(psf_sigma_px, str) and psf_sigma_px == "auto"):
        est = estimate_psf(blobs, noise, limb_exponent)
        log.debug("lens blur %.2f px measured on %d blobs", est.sigma_px, est.n_blobs)
        return est.sigma_px
    if isinstance(psf_sigma_px, PsfEstimate):
        return psf_sigma_px.sigma_px
    if isinstance(psf_sigma_px, str):
        raise DetectionInputError(f"psf_sigma_px must be a number of px >= 0 or 'auto', got {psf_sigma_px!r}")
    try:
        v = float(psf_sigma_px)
    except (TypeError, ValueError):
        raise DetectionInputError(f"psf_sigma_px must be a number of px >= 0 or 'auto', "
                                  f"got {psf_sigma_px!r}") from None
    if not (np.isfinite(v) and v >= 0):
        raise DetectionInputError(f"psf_sigma_px must be a number of px >= 0 or 'auto', got {psf_sigma_px!r}")
    return v
