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
from detect.circle import _expected, fit_circles
from detect.ellipse import EllipseFit, check_level, fit_ellipses, rim_points
from detect.errors import DetectionInputError
from detect.regions import Blobs

__all__ = ["OCCLUDED_RIM_RATIO", "RIM_RATIO", "ellipse_occlusion_filter", "occlusion_cues",
           "two_hypothesis"]

RIM_RATIO = 0.81
"""Radius of the half-maximum rim over the radius of the marker's image (its silhouette).

For a Lambertian sphere the brightness falls as ``cos(theta) = sqrt(1 - (r/R)^2)``, so
half of the peak lies at ``0.866 R`` before blur; the renderer's 0.6 px Gaussian blur
moves it in to 0.80-0.84 R for radii of 2.7-6.6 px (measured on rendered markers)."""

OCCLUDED_RIM_RATIO = 0.85
"""The same ratio for the visible arc of a half-hidden marker: the blur of the occluding edge
lowers the blob's peak, so the level (half of it) is lower and the rim lies further out,
at 0.85-0.87 R (measured on rendered half-taped markers of 2.7-6.6 px radius)."""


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
    fit = fit_ellipses(rim.x, rim.y, rim.blob, blobs.n, min_points)
    return Centres.simple(fit.x, fit.y, fit.sigma)


def occlusion_cues(blobs: Blobs, rim, fit: EllipseFit) -> dict[str, np.ndarray]:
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
        ``elongation``: square root of the ratio of the eigenvalues of the
        background-subtracted, intensity-weighted second moments (1 for a
        disc, 1.9 for a half disc);
        ``fill``: the blob's area over that of the ellipse of its binary
        second moments, ``4 pi sqrt(det cov)`` (1 for a full ellipse, 0.95
        for a half disc, less for a bite);
        ``residual``: RMS residual of the rim's ellipse fit over its
        semi-major axis;
        ``rim_radius``: the fit's semi-major axis, px (kept by an occlusion of
        up to half the disc), NaN when it failed;
        ``squash_x, squash_y``: unit vector of the weighted moments' minor
        axis, the direction in which the blob is squashed.
    """
    ev, evec = np.linalg.eigh(np.where(np.isfinite(rim.cov), rim.cov, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = np.sqrt(ev[:, 1] / ev[:, 0])
        fill = blobs.area / (4 * np.pi * np.sqrt(np.linalg.det(blobs.cov)))
        residual = fit.rms_px / fit.semi_major
    return {"elongation": np.where(ev[:, 0] > 0, elong, np.inf), "fill": fill,
            "residual": residual, "rim_radius": fit.semi_major,
            "squash_x": evec[:, 0, 0], "squash_y": evec[:, 1, 0]}


@register("two_hypothesis")
def two_hypothesis(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
                   expected_radius_px: np.ndarray | float | None = None,
                   max_elongation: float = 1.2, min_fill: float = 0.9,
                   max_residual: float = 0.03, min_size_ratio: float = 0.75,
                   neighbour_size_ratio: float = 0.6, rim_ratio: float = RIM_RATIO,
                   occluded_rim_ratio: float = OCCLUDED_RIM_RATIO, prior_weight: float = 0.1,
                   min_points: int = 6, **_) -> Centres:
    """Two centres for each blob judged partly hidden, one for the others.

    1. The rim points (level crossings) and their ellipse fit, as the
       ``ellipse`` estimator, and the blob's background-subtracted,
       intensity-weighted second moments.
    2. Occluded if any cue fires (see :func:`occlusion_cues`): elongation
       above ``max_elongation``; fill below ``min_fill``; ellipse-fit residual
       above ``max_residual`` of the rim radius; the fit's semi-minor axis
       below ``min_size_ratio`` of the expected rim radius
       (``rim_ratio * expected_radius_px``) when that is given, or below
       ``neighbour_size_ratio`` of the median rim radius of the image's
       unoccluded-looking blobs (at least three) otherwise. Thresholds from
       rendered markers of 2.6-7 px radius: unoccluded ones reach an
       elongation of 1.02, a residual of 0.014 and a semi-minor axis of 0.97
       of the rim radius; half-taped ones have 1.46, 0.025 and 0.55.
    3. For an occluded blob: the line through the centre of mass along the
       occluding edge (the moments' major axis) splits the rim points in
       two; a circle is fitted to each half with a soft prior on its radius
       (``prior_weight`` times the half's number of points, towards the
       expected rim radius, else the median of the unoccluded neighbours,
       else the blob's own semi-major axis, which an occlusion of up to half
       the disc keeps).
    4. The primary centre ``(x, y)`` is the half whose circle scores lower,
       ``score = rms / r_ref + |r - r_ref| / r_ref`` (a clean arc with the
       expected radius); the other is ``(x_alt, y_alt)``. A half with fewer
       than three points, or whose fit fails, loses; if both fail the blob
       keeps its ellipse centre and NaN alternatives, still flagged.

    Parameters
    ----------
    blobs : Blobs
    level, relative_to
        As for the ``ellipse`` estimator.
    expected_radius_px : float or (n,) float, optional
        Expected radius of each marker's image (silhouette), px, e.g. from
        the 3D track; NaN where unknown.
    max_elongation, min_fill, max_residual, min_size_ratio, neighbour_size_ratio : float
        The decision thresholds of step 2 (0 or ``inf`` disables a cue).
    rim_ratio : float
        Rim radius over image radius (see :data:`RIM_RATIO`).
    prior_weight : float
        Weight of the radius prior per rim point of the half (0: free radius).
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
        For bad options.
    """
    check_level(level, relative_to)
    if not (rim_ratio > 0 and prior_weight >= 0):
        raise DetectionInputError(f"rim_ratio must be positive and prior_weight non-negative, "
                                  f"got {rim_ratio} and {prior_weight}")
    if blobs.n == 0:
        return Centres.empty()
    n = blobs.n
    r_exp = _expected(expected_radius_px, n)
    rim = rim_points(blobs, level, relative_to, moments=True)
    fit = fit_ellipses(rim.x, rim.y, rim.blob, n, min_points)
    cue = occlusion_cues(blobs, rim, fit)
    round_ = fit.ok & (cue["elongation"] <= max_elongation) & (cue["residual"] <= max_residual)
    neighbours = cue["rim_radius"][round_]
    r_neigh = float(np.median(neighbours)) if len(neighbours) >= 3 else np.nan
    r_given = rim_ratio * r_exp if r_exp is not None else np.full(n, np.nan)
    size_ref = np.where(np.isfinite(r_given), r_given, r_neigh)
    size_lim = np.where(np.isfinite(r_given), min_size_ratio, neighbour_size_ratio)
    with np.errstate(invalid="ignore"):
        small = fit.semi_minor < size_lim * size_ref
        occluded = ((cue["elongation"] > max_elongation) | (cue["fill"] < min_fill)
                    | (cue["residual"] > max_residual) | small)
    occluded &= np.isfinite(rim.com).all(axis=1) & (rim.counts >= min_points)
    x, y, sigma = fit.x.copy(), fit.y.copy(), fit.sigma.copy()
    x_alt, y_alt = np.full(n, np.nan), np.full(n, np.nan)
    occ = np.flatnonzero(occluded)
    if len(occ):
        # Prior radius of the halves' circles: an occluded blob's peak is lowered by the
        # blurred edge, so its rim (cut at half its own peak) lies further out.
        r_prior = np.where(np.isfinite(r_given), occluded_rim_ratio * r_exp if r_exp is not None
                           else np.nan, r_neigh * occluded_rim_ratio / rim_ratio)
        r_ref = np.where(np.isfinite(r_prior), r_prior, cue["rim_radius"])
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
                           prior_weight=prior_weight * n_half, min_points=3)
        with np.errstate(invalid="ignore"):
            score = circ.rms_px / ref + np.abs(circ.radius - ref) / ref
        score = np.where(circ.ok & np.isfinite(score), score, np.inf).reshape(-1, 2)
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
