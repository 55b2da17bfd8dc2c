"""Occluded markers: the study's occlusion filter, and the two-hypothesis fit it proposed.

- ``ellipse_occlusion_filter`` (the study's fourth estimator): the ellipse
  fit of :mod:`detect.ellipse` without the crossings whose two pixels differ
  by more than ``max_step`` of the blob's contrast, on the idea that an
  occluding edge is a sudden drop while the marker's own limb falls off
  gradually. It fails, as in the study: an edge that is diagonal to the
  pixel grid, or blurred by the lens, does not show as a sudden drop between
  row or column neighbours, and the limb of a small marker is itself steep.
  Kept to reproduce the study.
- ``two_hypothesis`` (proposed at the end of the study, built here): judge
  whether a blob is partly hidden by a likelihood-ratio test of a disc cut
  by a straight edge against the whole disc, at the blob's own noise
  (:mod:`detect.occlusion_test`); if so, return the cut disc's centre (or,
  without ``refine``, the study's circles fitted to the two halves of the
  rim, both returned: one camera cannot tell which is right, the 3D stage
  decides with the other views).
  Blobs not judged occluded get the ``ellipse`` estimator's centre.
"""

from __future__ import annotations

import numpy as np

from detect.centres import Centres, register
from detect.circle import _expected, fit_circles, in_box
from detect.ellipse import EllipseFit, _fit_ellipses
from detect.errors import DetectionInputError
from detect.occlusion_test import FALSE_ALARM, MIN_HIDDEN_FRACTION, occlusion_test
from detect.pixel_noise import PixelNoise, pixel_noise_of
from detect.psf_estimate import resolve_psf_sigma
from detect.regions import Blobs
from detect.rim import OCCLUDED_RIM_RATIO, RIM_RATIO, RimPoints, check_level, rim_points

__all__ = ["SHIFT_SIGMA_RATIO", "ellipse_occlusion_filter", "occlusion_cues", "two_hypothesis"]

SHIFT_SIGMA_RATIO = 0.5
"""A flagged blob's centre uncertainty per axis gains this share of the distance the cut
disc moved it from the ellipse centre (in quadrature). The fit's covariance knows only the
pixel noise, but the hidden part is extrapolated from the visible one by a model (a
straight edge, a disc) that real occluders only approach: the flagged blobs' RMS error per
axis was 6.6 times their fitted sigma on the taped bar and 9.3 times on the demo's walk
(body and other markers as occluders; median error 0.29 px for a median move of 0.57 px).
With half the move added the ratio is 0.57 on the bar and 1.48 on the walk."""

@register("ellipse_occlusion_filter")
def ellipse_occlusion_filter(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
                             max_step: float = 0.5, min_points: int = 6, **_) -> Centres:
    """Ellipse fit without the crossings across a sudden drop (the study's occlusion filter).

    Parameters
    ----------
    blobs : Blobs
    level, relative_to
        As for the ``ellipse`` estimator.
    max_step : float
        A crossing is dropped when its two pixels differ by more than
        ``max_step * (peak - background)``. The default, 0.5, keeps the
        whole limb of an unoccluded marker down to about 2.7 px radius (its
        steepest steps, measured with the renderer's 0.6 px blur, are 0.34,
        0.42 and 0.51 of the contrast at 6.6, 4 and 2.7 px radius) while the
        blurred edge of tape gives steps of 0.5-0.78: only the steepest of
        the edge's crossings go, which is why the filter fails.
    min_points : int
        Blobs left with fewer crossings get NaN.

    Returns
    -------
    Centres

    Raises
    ------
    DetectionInputError
        For a bad ``level``, ``relative_to`` or ``max_step`` (not positive).
    """
    check_level(level, relative_to)
    if not (np.isscalar(max_step) and max_step > 0):
        raise DetectionInputError(f"max_step must be a positive fraction, got {max_step!r}")
    if blobs.n == 0:
        return Centres.empty()
    rim = rim_points(blobs, level, relative_to)
    rim = rim.select(rim.delta <= max_step * rim.contrast[rim.blob])
    fit = _fit_ellipses(rim.x, rim.y, rim.blob, blobs.n, min_points)
    return Centres.simple(fit.x, fit.y, fit.sigma)


def occlusion_cues(blobs: Blobs, rim: RimPoints, fit: EllipseFit) -> dict[str, np.ndarray]:
    """The shape cues of occlusion for every blob.

    Parameters
    ----------
    blobs : Blobs
    rim : RimPoints
        With moments (``rim_points(..., moments=True)``).
    fit : EllipseFit
        The ellipse fitted to ``rim``.

    Returns
    -------
    dict of (n,) float64
        ``axis_ratio``: semi-minor over semi-major axis of the rim's ellipse
        fit (1 for a disc, about 0.55 for a half disc);
        ``elongation``: square root of the ratio of the eigenvalues of the
        background-subtracted, intensity-weighted second moments (1 for a
        disc, about 1.6 for a half disc);
        ``fill``: the blob's area over that of the ellipse of its binary
        second moments, ``4 pi sqrt(det cov)`` (1 for a full ellipse, 0.95
        for a half disc, less for a bite);
        ``residual``: RMS residual of the rim's ellipse fit over its
        semi-major axis (a half disc's straight edge and arc fit no ellipse);
        ``rim_radius``: the fit's semi-major axis, px (kept by an occlusion of
        up to half the disc), NaN when it failed;
        ``squash_x, squash_y``: unit vector of the weighted moments' minor
        axis, the direction in which the blob is squashed;
        ``stretch_x, stretch_y``: the motion blur that would stretch a disc
        to the weighted moments, px: ``sqrt(12 (l1 - l2))`` (``l1 >= l2`` the
        moments' eigenvalues, px^2; a smear of length ``L`` adds ``L^2 / 12``)
        along the major axis.
    """
    cov = np.where(np.isfinite(rim.cov), rim.cov, 0.0)
    ev, evec = np.linalg.eigh(cov)
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = np.where(ev[:, 0] > 0, np.sqrt(ev[:, 1] / ev[:, 0]), np.inf)
        fill = blobs.area / (4 * np.pi * np.sqrt(np.linalg.det(blobs.cov)))
        return {"axis_ratio": fit.semi_minor / fit.semi_major, "elongation": elong,
                "fill": fill, "residual": fit.rms_px / fit.semi_major,
                "rim_radius": fit.semi_major, "squash_x": evec[:, 0, 0], "squash_y": evec[:, 1, 0],
                "stretch_x": np.sqrt(12.0 * np.maximum(ev[:, 1] - ev[:, 0], 0.0)) * evec[:, 0, 1],
                "stretch_y": np.sqrt(12.0 * np.maximum(ev[:, 1] - ev[:, 0], 0.0)) * evec[:, 1, 1]}


@register("two_hypothesis")
def two_hypothesis(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
                   expected_radius_px: np.ndarray | float | None = None,
                   min_axis_ratio: float = 0.92, max_elongation: float = 1.3,
                   min_fill: float = 0.8, max_residual: float = 0.03,
                   min_size_ratio: float = 0.75, neighbour_size_ratio: float = 0.6,
                   rim_ratio: float = RIM_RATIO, occluded_rim_ratio: float = OCCLUDED_RIM_RATIO,
                   prior_weight: float = 0.1, min_radius_px: float = 1.5, min_points: int = 6,
                   refine: bool = True, psf_sigma_px: float | str | None = "auto", limb_exponent: float = 1.0,
                   false_alarm: float = FALSE_ALARM,
                   min_hidden_fraction: float = MIN_HIDDEN_FRACTION,
                   gain_e_per_dn: float | None = None, motion_blur: bool = True,
                   pixel_noise: PixelNoise | None = None,
                   shift_sigma_ratio: float = SHIFT_SIGMA_RATIO, **_) -> Centres:
    """Two centres for each blob judged partly hidden, one for the others.

    1. The rim points (level crossings) and their ellipse fit, exactly as
       the ``ellipse`` estimator, and the blob's background-subtracted,
       intensity-weighted second moments. A blob not judged occluded keeps
       the ellipse centre and sigma unchanged: ``x, y`` are the ``ellipse``
       estimator's.
    2. A cheap pre-screen (it only limits the cost): blobs whose shape cues
       of :func:`occlusion_cues` fire (axis ratio below ``min_axis_ratio``,
       elongation above ``max_elongation``, fill below ``min_fill``, residual
       above ``max_residual``, or a semi-minor axis below ``min_size_ratio``
       of the expected rim radius ``rim_ratio * expected_radius_px`` when
       given, else below ``neighbour_size_ratio`` of the median rim radius of
       the image's round-looking blobs) are candidates. Blobs with a rim
       radius below ``min_radius_px`` or fewer than ``min_points`` crossings
       are not candidates. The defaults are loose: half-hidden markers reach
       an axis ratio of at most 0.7, unoccluded ones of 2.5-7 px radius at
       least 0.95 (but real, small, compressed blobs fire the cues often).
    3. Each candidate is judged by the likelihood-ratio test of
       :func:`detect.occlusion_test.occlusion_test`: the whole disc against a
       disc cut by a straight blurred edge, at the blob's own measured noise,
       at a false-alarm probability ``false_alarm`` per blob, the edge hiding
       at least ``min_hidden_fraction`` of the disc, with motion blur in both
       hypotheses (``motion_blur``): a moving marker's smeared disc is not
       taken for a cut one. Blobs whose disc radius is below
       :data:`detect.occlusion_test.MIN_RADIUS_PX` (1.5 px) are never
       flagged: there a half-hidden marker is not told from a smaller whole
       one at a typical contrast.
    4. With ``refine`` (default), an occluded blob's ``(x, y)`` is the disc
       centre of the cut-disc fit (started from ``expected_radius_px`` where
       that is given), ``sigma`` the fit's with ``shift_sigma_ratio`` of the
       distance from the ellipse centre added in quadrature (the hidden
       part is a model's extrapolation); ``(x_alt, y_alt)`` NaN: the cut
       disc itself tells on which side the edge is, which the rim halves
       could not. (With the ellipse centre offered as the alternative, one
       taped marker of the demo's bar came out 1.5 mm RMS off after the
       taped-sphere fit, against 0.06 mm without; on the demo's walk the
       alternative changes nothing, 0.0890 against 0.0886 mm.)
    5. Without ``refine``, the study's construction: the line through the
       centre of mass along the occluding edge (the weighted moments' major
       axis) splits the rim points in two; a circle is fitted to each half
       (Kasa, then Gauss-Newton on the geometric distance), with a soft prior
       on its radius where ``expected_radius_px`` is given (``prior_weight``
       times the half's number of points, towards ``occluded_rim_ratio *
       expected_radius_px``). The primary centre is the half whose circle
       scores lower, ``score = rms / r_ref + |r - r_ref| / r_ref`` (``r_ref``:
       the prior radius, else the round neighbours' median rim radius scaled
       by ``occluded_rim_ratio / rim_ratio``, else the blob's semi-major
       axis); a half loses if it has fewer than four points, its fit fails,
       its radius is off ``r_ref`` by more than half of it, or its centre
       lies further outside the blob's bounding box than its radius. If both
       halves lose the blob keeps its ellipse centre, still flagged.

    Parameters
    ----------
    blobs : Blobs
    level, relative_to
        As for the ``ellipse`` estimator.
    expected_radius_px : float or (n,) float, optional
        Expected radius of each marker's image (silhouette), px, e.g. from
        the 3D track; NaN where unknown.
    min_axis_ratio, max_elongation, min_fill, max_residual : float
        Pre-screen thresholds of step 2 (0 or ``inf`` disables a cue).
    min_size_ratio, neighbour_size_ratio : float
        Size pre-screen of step 2 (0 disables).
    rim_ratio : float
        Rim radius over image radius of an unoccluded marker (see :data:`RIM_RATIO`).
    occluded_rim_ratio : float
        The same for a half-hidden marker (see :data:`OCCLUDED_RIM_RATIO`).
    prior_weight : float
        Weight of the radius prior per rim point of the half (0: free radius), step 5.
    min_radius_px : float
        Blobs whose rim is smaller (semi-major axis, px) are not candidates.
    min_points : int
        Fewest crossings for the ellipse fit of step 1.
    refine : bool
        Centres of occluded blobs from the cut-disc fit (step 4) rather than
        from the rim's halves (step 5).
    psf_sigma_px : float or "auto"
        Lens blur (px) of the test's disc model; "auto" (or None, default): measured
        on the image's blobs (:mod:`detect.psf_estimate`; ``detect_take`` pools it per camera).
    limb_exponent : float
        Limb darkening of the test's disc model.
    false_alarm : float
        Nominal false-alarm probability of the test per blob.
    min_hidden_fraction : float
        Least share of the disc the fitted edge must hide.
    gain_e_per_dn : float, optional
        Electrons per DN for the test's shot noise. When not given, ``1 /
        slope`` of the image's (or the take's) pixel-noise model
        (:mod:`detect.pixel_noise`: measured from the blobs' checkerboard
        halves, so a misfit of the test's models does not pass for noise);
        where that has no slope, estimated from the cut discs' residuals.
    pixel_noise : PixelNoise, optional
        The take's pixel-noise model (as the other estimators take it).
    shift_sigma_ratio : float
        Added in quadrature to a flagged blob's fitted sigma: this share of the
        distance from the ellipse centre to the cut disc's (see
        :data:`SHIFT_SIGMA_RATIO`; 0: the fit's sigma alone).
    motion_blur : bool
        Motion blur in both of the test's hypotheses (the blobs significant
        without it are judged again with a whole and a cut disc smeared by a
        free blur; see :mod:`detect.occlusion_test`). False: discs without
        motion blur only (more power on small, much blurred markers, where no
        marker moves within the exposure).

    Returns
    -------
    Centres
        ``occluded`` set for the blobs judged hidden; ``sigma`` px.

    Raises
    ------
    DetectionInputError
        For bad options (``level``, ``relative_to``, ``rim_ratio``,
        ``prior_weight``, the test's options, the shape of ``expected_radius_px``).
    """
    check_level(level, relative_to)
    if not (rim_ratio > 0 and occluded_rim_ratio > 0 and prior_weight >= 0):
        raise DetectionInputError(
            f"rim_ratio and occluded_rim_ratio must be positive and prior_weight non-negative, "
            f"got {rim_ratio}, {occluded_rim_ratio} and {prior_weight}")
    if not (np.isscalar(shift_sigma_ratio) and np.isfinite(shift_sigma_ratio) and shift_sigma_ratio >= 0):
        raise DetectionInputError(
            f"shift_sigma_ratio must be a finite number >= 0, got {shift_sigma_ratio!r}")
    if blobs.n == 0:
        return Centres.empty()
    n = blobs.n
    r_exp = _expected(expected_radius_px, n)
    rim = rim_points(blobs, level, relative_to, moments=True)
    fit = _fit_ellipses(rim.x, rim.y, rim.blob, n, min_points)
    cue = occlusion_cues(blobs, rim, fit)
    with np.errstate(invalid="ignore"):
        shape = ((cue["axis_ratio"] < min_axis_ratio) | (cue["elongation"] > max_elongation)
                 | (cue["fill"] < min_fill) | (cue["residual"] > max_residual))
        neighbours = cue["rim_radius"][fit.ok & ~shape]
        r_neigh = float(np.median(neighbours)) if len(neighbours) >= 3 else np.nan
        r_given = np.full(n, np.nan) if r_exp is None else r_exp
        given = np.isfinite(r_given)
        size_ref = np.where(given, rim_ratio * r_given, r_neigh)
        small = fit.semi_minor < np.where(given, min_size_ratio, neighbour_size_ratio) * size_ref
        judged = (fit.ok & (rim.counts >= min_points) & (cue["rim_radius"] >= min_radius_px)
                  & np.isfinite(rim.com).all(axis=1))
    x, y, sigma = fit.x.copy(), fit.y.copy(), fit.sigma.copy()
    x_alt, y_alt = np.full(n, np.nan), np.full(n, np.nan)
    occluded = np.zeros(n, bool)
    cand = np.flatnonzero(judged & (shape | small))
    if len(cand) == 0:
        return Centres(x=x, y=y, sigma=sigma, occluded=occluded, x_alt=x_alt, y_alt=y_alt)
    normal = np.stack([cue["squash_x"][cand], cue["squash_y"][cand]], axis=1)
    if gain_e_per_dn is None:
        gain_e_per_dn = pixel_noise_of(blobs, pixel_noise).gain_e_per_dn
    psf_sigma_px = resolve_psf_sigma(psf_sigma_px, blobs, pixel_noise, limb_exponent)
    test = occlusion_test(blobs, cand, np.column_stack([fit.x[cand], fit.y[cand]]),
                          cue["rim_radius"][cand] / rim_ratio, rim.com[cand], normal,
                          false_alarm=false_alarm, min_hidden_fraction=min_hidden_fraction,
                          psf_sigma_px=psf_sigma_px, limb_exponent=limb_exponent,
                          gain_e_per_dn=gain_e_per_dn, radius_px=r_given[cand],
                          axis_ratio=cue["axis_ratio"][cand],
                          blur_start=(np.column_stack([cue["stretch_x"][cand], cue["stretch_y"][cand]])
                                      if motion_blur else None))
    occ = cand[test.occluded]
    occluded[occ] = True
    if len(occ) == 0:
        return Centres(x=x, y=y, sigma=sigma, occluded=occluded, x_alt=x_alt, y_alt=y_alt)
    if refine:
        t = test.occluded
        have = np.isfinite(test.xy[t, 0])
        o = occ[have]
        x[o], y[o] = test.xy[t, 0][have], test.xy[t, 1][have]
        # The hidden part is extrapolated: the centre's error grows with the distance it moves.
        shift = np.hypot(x[o] - fit.x[o], y[o] - fit.y[o])
        sigma[o] = np.hypot(test.sigma[t][have], shift_sigma_ratio * shift)
        return Centres(x=x, y=y, sigma=sigma, occluded=occluded, x_alt=x_alt, y_alt=y_alt)
    # The study's construction from the rim's halves (step 5).
    r_prior = occluded_rim_ratio * r_given
    r_ref = np.where(given, r_prior, r_neigh * occluded_rim_ratio / rim_ratio)
    r_ref = np.where(np.isfinite(r_ref), r_ref, cue["rim_radius"])
    slot = np.full(n, -1)
    slot[occ] = np.arange(len(occ))
    sel = slot[rim.blob] >= 0
    b = rim.blob[sel]
    side = ((rim.x[sel] - rim.com[b, 0]) * cue["squash_x"][b]
            + (rim.y[sel] - rim.com[b, 1]) * cue["squash_y"][b]) > 0
    g = 2 * slot[b] + side
    n_half = np.bincount(g, minlength=2 * len(occ)).astype(np.float64)
    prior = np.repeat(r_prior[occ], 2)
    ref = np.repeat(r_ref[occ], 2)
    circ = fit_circles(rim.x[sel], rim.y[sel], g, 2 * len(occ), radius_prior=prior,
                       prior_weight=prior_weight * n_half, min_points=4)
    with np.errstate(invalid="ignore"):
        dev = np.abs(circ.radius - ref) / ref
        score = circ.rms_px / ref + dev
    # Implausible halves: a radius off the reference by more than half of it, or a
    # centre further outside the blob than the radius.
    two = np.repeat(occ, 2)
    plausible = (circ.ok & (dev <= 0.5)
                 & in_box(circ.x, circ.y, blobs.bbox[two], np.nan_to_num(circ.radius)))
    score = np.where(plausible & np.isfinite(score), score, np.inf).reshape(-1, 2)
    first = np.argmin(score, axis=1)  # the primary half of each occluded blob
    k = np.arange(len(occ))
    gp, ga = 2 * k + first, 2 * k + 1 - first
    has = np.isfinite(score[k, first])
    alt_ok = np.isfinite(score[k, 1 - first])
    take = occ[has]
    x[take], y[take], sigma[take] = circ.x[gp[has]], circ.y[gp[has]], circ.sigma[gp[has]]
    both = has & alt_ok
    x_alt[occ[both]], y_alt[occ[both]] = circ.x[ga[both]], circ.y[ga[both]]
    return Centres(x=x, y=y, sigma=sigma, occluded=occluded, x_alt=x_alt, y_alt=y_alt)
