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
  from the blob's shape whether it is partly hidden; if so, split its rim
  points by the line through its centre of mass along the occluding edge,
  fit a circle to each half and return both centres. One camera cannot tell
  which is right; the 3D stage decides with the other views.
"""

from __future__ import annotations

import numpy as np

from detect.centres import Centres, register
from detect.circle import _expected, fit_circles, in_box
from detect.ellipse import EllipseFit, _fit_ellipses
from detect.errors import DetectionInputError
from detect.regions import Blobs
from detect.rim import OCCLUDED_RIM_RATIO, RIM_RATIO, RimPoints, check_level, rim_points

__all__ = ["ellipse_occlusion_filter", "occlusion_cues", "two_hypothesis"]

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
        axis, the direction in which the blob is squashed.
    """
    cov = np.where(np.isfinite(rim.cov), rim.cov, 0.0)
    ev, evec = np.linalg.eigh(cov)
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = np.where(ev[:, 0] > 0, np.sqrt(ev[:, 1] / ev[:, 0]), np.inf)
        fill = blobs.area / (4 * np.pi * np.sqrt(np.linalg.det(blobs.cov)))
        return {"axis_ratio": fit.semi_minor / fit.semi_major, "elongation": elong,
                "fill": fill, "residual": fit.rms_px / fit.semi_major,
                "rim_radius": fit.semi_major, "squash_x": evec[:, 0, 0], "squash_y": evec[:, 1, 0]}


@register("two_hypothesis")
def two_hypothesis(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
                   expected_radius_px: np.ndarray | float | None = None,
                   min_axis_ratio: float = 0.85, max_elongation: float = 1.35,
                   min_fill: float = 0.75, max_residual: float = 0.03,
                   min_size_ratio: float = 0.75, neighbour_size_ratio: float = 0.6,
                   rim_ratio: float = RIM_RATIO, occluded_rim_ratio: float = OCCLUDED_RIM_RATIO,
                   prior_weight: float = 0.1, min_radius_px: float = 1.5, min_points: int = 6,
                   refine: bool = True, psf_sigma_px: float = 0.6, **_) -> Centres:
    """Two centres for each blob judged partly hidden, one for the others.

    1. The rim points (level crossings) and their ellipse fit, as the
       ``ellipse`` estimator, and the blob's background-subtracted,
       intensity-weighted second moments.
    2. Occluded if any cue of :func:`occlusion_cues` fires: axis ratio below
       ``min_axis_ratio``, elongation above ``max_elongation``, fill below
       ``min_fill``, residual above ``max_residual``, or a semi-minor axis
       below ``min_size_ratio`` of the expected rim radius
       (``rim_ratio * expected_radius_px``) when that is given, else below
       ``neighbour_size_ratio`` of the median rim radius of the image's
       round-looking blobs (at least three; a loose limit, since markers at
       different depths differ in size). Blobs with a rim radius below
       ``min_radius_px`` or fewer than ``min_points`` crossings are not
       judged. The defaults sit between what was measured on rendered markers
       of 2.5-7 px radius (8- and 12-bit, with and without saturation):
       unoccluded ones reach an axis ratio of 0.95, an elongation of 1.19, a
       fill of 0.80 and a residual of 0.020; half-taped ones reach 0.68,
       1.11, 0.98 and 0.019 (the axis ratio alone separates them).
    3. For an occluded blob: the line through the centre of mass along the
       occluding edge (the weighted moments' major axis) splits the rim
       points in two; a circle is fitted to each half (Kasa, then
       Gauss-Newton on the geometric distance), with a soft prior on its
       radius where ``expected_radius_px`` is given (``prior_weight`` times
       the half's number of points, towards ``occluded_rim_ratio *
       expected_radius_px``), else with a free radius: the neighbours'
       median is no prior for one marker, their depths differ.
    4. With ``refine`` (default), each half's centre is refined by a disc model
       fitted to the pixels on its side of the line (see ``refine``).
    5. The primary centre ``(x, y)`` is the half whose circle scores lower,
       ``score = rms / r_ref + |r - r_ref| / r_ref``: a clean arc of the
       expected radius. ``r_ref`` is the prior radius, else the round
       neighbours' median rim radius scaled by ``occluded_rim_ratio /
       rim_ratio``, else the blob's own semi-major axis (an occlusion of up
       to half the disc keeps it). The other half's centre is ``(x_alt,
       y_alt)``. A half loses if it has fewer than four points, its fit
       fails, its radius is off ``r_ref`` by more than half of it, or its
       centre lies further outside the blob's bounding box than its radius;
       then ``x_alt, y_alt`` are NaN. If both halves lose the blob keeps its
       ellipse centre, still flagged.

    Parameters
    ----------
    blobs : Blobs
    level, relative_to
        As for the ``ellipse`` estimator.
    expected_radius_px : float or (n,) float, optional
        Expected radius of each marker's image (silhouette), px, e.g. from
        the 3D track; NaN where unknown.
    min_axis_ratio, max_elongation, min_fill, max_residual : float
        Shape thresholds of step 2 (0 or ``inf`` disables a cue).
    min_size_ratio, neighbour_size_ratio : float
        Size thresholds of step 2 (0 disables).
    rim_ratio : float
        Rim radius over image radius of an unoccluded marker (see :data:`RIM_RATIO`).
    occluded_rim_ratio : float
        The same for a half-hidden marker (see :data:`OCCLUDED_RIM_RATIO`).
    prior_weight : float
        Weight of the radius prior per rim point of the half (0: free radius).
    refine : bool
        Refine each half's circle centre by fitting the blurred disc model of
        ``disc_psf`` to the window's pixels on that half's side of the line
        (:func:`detect.half_fit.refine_halves`); the circle's centre stays
        where the fit fails. On rendered half-taped 8 px markers it halves the
        better hypothesis's error (0.045 to 0.023 px RMS per axis).
    psf_sigma_px : float
        The lens blur of that disc model, px.
    min_radius_px : float
        Blobs whose rim is smaller (semi-major axis, px) are not judged: a few
        pixels are elongated by the pixel grid alone.
    min_points : int
        Fewest crossings for the ellipse fit of step 1.

    Returns
    -------
    Centres
        ``occluded`` set for the blobs judged hidden; ``sigma`` from the
        chosen circle's covariance (occluded) or the ellipse fit.

    Raises
    ------
    DetectionInputError
        For bad options (``level``, ``relative_to``, ``rim_ratio``,
        ``prior_weight``, the shape of ``expected_radius_px``).
    """
    check_level(level, relative_to)
    if not (rim_ratio > 0 and occluded_rim_ratio > 0 and prior_weight >= 0):
        raise DetectionInputError(
            f"rim_ratio and occluded_rim_ratio must be positive and prior_weight non-negative, "
            f"got {rim_ratio}, {occluded_rim_ratio} and {prior_weight}")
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
        # Too small to judge from the shape: a blob of a few pixels is elongated by the grid.
        judged = (fit.ok & (rim.counts >= min_points) & (cue["rim_radius"] >= min_radius_px)
                  & np.isfinite(rim.com).all(axis=1))
    occluded = judged & (shape | small)
    # Radius of the halves' circles: an occluded blob's peak is lowered by the blurred
    # edge, so its rim (cut at half its own peak) lies further out than a round blob's.
    # Only a per-blob expected radius is a prior of the fit; the neighbours (at other
    # depths) are only a reference for choosing between the halves.
    r_prior = occluded_rim_ratio * r_given
    r_ref = np.where(given, r_prior, r_neigh * occluded_rim_ratio / rim_ratio)
    r_ref = np.where(np.isfinite(r_ref), r_ref, cue["rim_radius"])
    x, y, sigma = fit.x.copy(), fit.y.copy(), fit.sigma.copy()
    x_alt, y_alt = np.full(n, np.nan), np.full(n, np.nan)
    occ = np.flatnonzero(occluded)
    if len(occ):
        # Rim points of the occluded blobs, split by the side of the line.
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
        cx, cy, cs = circ.x.copy(), circ.y.copy(), circ.sigma.copy()
        if refine:
            from detect.half_fit import refine_halves

            start = np.stack([circ.x, circ.y, circ.radius], axis=1).reshape(-1, 2, 3)
            start[~np.isfinite(score)] = np.nan
            normal = np.stack([cue["squash_x"][occ], cue["squash_y"][occ]], axis=1)
            rxy, rsig, _ = refine_halves(blobs, occ, rim.com[occ], normal, start,
                                         psf_sigma_px=psf_sigma_px, radius_px=r_given[occ])
            good = np.isfinite(rxy[..., 0]).reshape(-1)
            cx[good], cy[good], cs[good] = rxy[..., 0].reshape(-1)[good], \
                rxy[..., 1].reshape(-1)[good], rsig.reshape(-1)[good]
        take = occ[has]
        x[take], y[take], sigma[take] = cx[gp[has]], cy[gp[has]], cs[gp[has]]
        both = has & alt_ok
        x_alt[occ[both]], y_alt[occ[both]] = cx[ga[both]], cy[ga[both]]
    return Centres(x=x, y=y, sigma=sigma, occluded=occluded, x_alt=x_alt, y_alt=y_alt)
