"""Rim points: sub-pixel crossings of a brightness level around each blob.

A marker images as concentric ellipses of falling brightness, so the points
where the image crosses one level (about half of the blob's maximum) lie on
a curve centred on the marker. They are found along every row and every
column of the blob's window by linear interpolation between the two adjacent
pixels that straddle the level (the study's example: level 20, pixel x=6 has
10 and x=7 has 40, so the crossing is at x = 6.33), vectorised over the
blobs of one size group (``numpy.flatnonzero`` on the stacked windows and
their transposes; window by window in the compiled kernel :mod:`detect._ellipse`
where it was built, the same crossings in the same order). The ``ellipse``,
``ellipse_occlusion_filter``, ``circle_ransac`` and ``two_hypothesis`` estimators
all start from :func:`rim_points`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detect.errors import DetectionInputError
from detect.regions import Blobs, Patches

try:
    from detect import _ellipse
except ImportError:  # the kernel did not compile: the numpy path (the same crossings)
    _ellipse = None

__all__ = ["MAX_RADIUS_SPREAD", "OCCLUDED_RIM_RATIO", "RIM_RATIO", "RimPoints", "check_level",
           "crossing_level", "dilate3", "level_crossings", "rim_points"]

RELATIVE_TO = ("background", "zero")
_RIM_PAD = 2  # window margin around the blob's bounding box, px

MAX_RADIUS_SPREAD = 3.0
"""Largest semi-major axis (or radius) of a fit over the RMS distance of its points from their
mean: 1.4 for points all round a circle, about 2 for a 130 degree arc, 2.2 for 90 degrees."""

RIM_RATIO = 0.81
"""Radius of the half-maximum rim over the radius of the marker's image (its silhouette).

For a Lambertian sphere the brightness falls as ``cos(theta) = sqrt(1 - (r/R)^2)``, so
half of the peak lies at ``0.866 R`` before blur; the renderer's 0.6 px Gaussian blur
moves it in to 0.80-0.84 R for radii of 2.7-6.6 px (measured on rendered markers)."""

OCCLUDED_RIM_RATIO = 0.85
"""The same ratio for the visible arc of a half-hidden marker: the blur of the occluding edge
lowers the blob's peak, so the level (half of it) is lower and the rim lies further out,
at 0.85-0.87 R (measured on rendered half-taped markers of 2.7-6.6 px radius)."""


def dilate3(mask: np.ndarray) -> np.ndarray:
    """Dilate a stack of masks by one pixel (3x3 square): (k, s, s) bool -> (k, s, s) bool."""
    d = mask.copy()
    d[:, :, 1:] |= mask[:, :, :-1]
    d[:, :, :-1] |= mask[:, :, 1:]
    e = d.copy()
    e[:, 1:, :] |= d[:, :-1, :]
    e[:, :-1, :] |= d[:, 1:, :]
    return e


def check_level(level: float, relative_to: str) -> None:
    """Validate the level options shared by the rim-point estimators.

    Raises
    ------
    DetectionInputError
        If ``level`` is not in (0, 1) or ``relative_to`` is unknown.
    """
    if not (np.isscalar(level) and 0.0 < float(level) < 1.0):
        raise DetectionInputError(f"level must be a fraction in (0, 1), got {level!r}")
    if relative_to not in RELATIVE_TO:
        raise DetectionInputError(f"relative_to must be one of {RELATIVE_TO}, got {relative_to!r}")


def crossing_level(peak: np.ndarray, background: np.ndarray, level: float = 0.5,
                   relative_to: str = "background") -> np.ndarray:
    """The level of each blob, DN: ``bg + level * (peak - bg)`` or ``level * peak``.

    Parameters
    ----------
    peak, background : (k,) float, DN
        Brightest pixel and local background of each blob.
    level : float
        Fraction in (0, 1).
    relative_to : {"background", "zero"}
        ``"zero"`` is the study's plain fraction of the maximum.
    """
    check_level(level, relative_to)
    peak = np.asarray(peak, np.float64)
    if relative_to == "zero":
        return level * peak
    bg = np.asarray(background, np.float64)
    return bg + level * (peak - bg)


def level_crossings(patches: Patches, level: float = 0.5, relative_to: str = "background", *,
                    level_dn: np.ndarray | None = None, near: np.ndarray | None = None,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel crossings of a level along every row and column of each window.

    A crossing lies between two horizontally or vertically adjacent pixels,
    one at or above the level ``L`` and the other below it; its position is
    the linear interpolation ``p1 + (L - v1) / (v2 - v1)`` between the two
    pixel centres. Only pairs next to the blob count: at least one of the two
    pixels in the blob's mask dilated by one pixel (3x3), neither in another
    blob nor outside the image.

    Parameters
    ----------
    patches : Patches
        ``k`` windows (see :meth:`detect.regions.Blobs.patches`).
    level : float
        Fraction in (0, 1) of the window's peak (the brightest pixel of the
        blob's mask) at which to cut.
    relative_to : {"background", "zero"}
        ``"background"``: ``L = bg + level * (peak - bg)`` with the window's
        local background; ``"zero"``: ``L = level * peak`` (the study's).
    level_dn : (k,) float, optional
        Levels in DN, one per window, used instead of ``level``.
    near : (k, s, s) bool, optional
        ``dilate3(patches.mask)`` when the caller has it already.

    Returns
    -------
    x, y : (m,) float64
        Crossings, image px, ``x`` = column, ``y`` = row.
    group : (m,) int64
        Window of each crossing (0 .. k-1), non-decreasing; within a window
        the crossings along rows come first (row by row), then those along
        columns (column by column).
    delta : (m,) float64
        ``|v2 - v1|``, the difference of the two pixel values, DN.

    Raises
    ------
    DetectionInputError
        For a bad ``level``, ``relative_to`` or ``level_dn`` shape, or
        windows that are not square.

    Examples
    --------
    The study's example: level 20 between 10 (x=6) and 40 (x=7).

    >>> v = np.zeros((1, 4, 4)); v[0, 1] = [10, 40, 40, 40]  # image columns 6..9
    >>> p = Patches(index=np.array([0]), x0=np.array([6]), y0=np.array([0]), values=v,
    ...             mask=v > 15, others=np.zeros(v.shape, bool), background=np.zeros(1))
    >>> x, y, g, d = level_crossings(p, level_dn=np.array([20.0]))
    >>> round(float(x[0]), 2), float(y[0]), float(d[0])
    (6.33, 1.0, 30.0)
    """
    v = patches.values
    if v.ndim != 3 or v.shape[1] != v.shape[2]:
        raise DetectionInputError(f"patches.values must be (k, s, s), got shape {v.shape}")
    k = v.shape[0]
    if level_dn is None:
        peak = np.where(patches.mask, v, -np.inf).max(axis=(1, 2), initial=-np.inf)
        lv = crossing_level(peak, patches.background, level, relative_to)
    else:
        lv = np.asarray(level_dn, np.float64)
        if lv.shape != (k,):
            raise DetectionInputError(f"level_dn must have shape ({k},), got {lv.shape}")
    near = dilate3(patches.mask) if near is None else near
    if _ellipse is not None:
        s = v.shape[1]
        # every crossing has a pixel near the blob, each pixel is in at most 4 pairs
        cap = max(min(2 * k * s * (s - 1), 4 * int(np.count_nonzero(near))), 1)
        x, y, d = np.empty(cap), np.empty(cap), np.empty(cap)
        g = np.empty(cap, np.int64)
        m = _ellipse.crossings(np.ascontiguousarray(v, np.float64),
                               np.ascontiguousarray(~patches.others, np.uint8),
                               np.ascontiguousarray(near, np.uint8), np.ascontiguousarray(lv),
                               np.ascontiguousarray(patches.x0, np.int64),
                               np.ascontiguousarray(patches.y0, np.int64), x, y, g, d, k, s)
        return x[:m].copy(), y[:m].copy(), g[:m].copy(), d[:m].copy()
    # Rows and columns at once: stack each window with its transpose, (k, 2, s, s),
    # so that every pair is two neighbours along the last axis.
    both = np.stack([v, v.swapaxes(1, 2)], axis=1)
    ok = ~patches.others
    ok = np.stack([ok, ok.swapaxes(1, 2)], axis=1)
    near = np.stack([near, near.swapaxes(1, 2)], axis=1)
    above = both >= lv[:, None, None, None]
    ok &= np.isfinite(both)  # NaN (outside the image) is never "above": exclude it
    cross = ((above[..., :-1] != above[..., 1:]) & ok[..., :-1] & ok[..., 1:]
             & (near[..., :-1] | near[..., 1:]))
    s1 = v.shape[1] - 1
    flat = np.flatnonzero(cross)  # sorted by window, then rows before columns
    gd, ij = np.divmod(flat, v.shape[1] * s1)
    g, d = np.divmod(gd, 2)
    i, j = np.divmod(ij, s1)
    flat_v = flat + gd * v.shape[1] + i  # the same pair in ``both`` (last axis one longer)
    bf = both.reshape(-1)
    v1 = bf[flat_v]
    v2 = bf[flat_v + 1]
    along = j + (lv[g] - v1) / (v2 - v1)
    row = d == 0
    x = patches.x0[g] + np.where(row, along, i)
    y = patches.y0[g] + np.where(row, i, along)
    return x, y, g.astype(np.int64), np.abs(v2 - v1)


@dataclass(frozen=True, eq=False)
class RimPoints:
    """Level crossings of every blob of an image (see :func:`rim_points`).

    Attributes
    ----------
    x, y : (m,) float64
        Crossings, image px.
    blob : (m,) int64
        Blob of each crossing (position in :class:`~detect.regions.Blobs`), non-decreasing.
    delta : (m,) float64
        Difference of the two pixel values of each crossing, DN.
    background : (n,) float64
        Local background of each blob, DN.
    contrast : (n,) float64
        ``peak - background`` of each blob, DN.
    level_dn : (n,) float64
        The level that was crossed, DN.
    com : (n, 2) float64 or None
        Background-subtracted, intensity-weighted centre of mass ``(x, y)``
        over the blob's mask dilated by one pixel, px (with ``moments=True``).
    cov : (n, 2, 2) float64 or None
        The matching weighted second central moments, px^2.
    """

    x: np.ndarray
    y: np.ndarray
    blob: np.ndarray
    delta: np.ndarray
    background: np.ndarray
    contrast: np.ndarray
    level_dn: np.ndarray
    com: np.ndarray | None = None
    cov: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of blobs."""
        return len(self.background)

    @property
    def counts(self) -> np.ndarray:
        """(n,) int: crossings per blob."""
        return np.bincount(self.blob, minlength=self.n)

    def select(self, keep: np.ndarray) -> "RimPoints":
        """The same blobs with only the crossings where ``keep`` ((m,) bool) is true."""
        return RimPoints(x=self.x[keep], y=self.y[keep], blob=self.blob[keep],
                         delta=self.delta[keep], background=self.background,
                         contrast=self.contrast, level_dn=self.level_dn, com=self.com,
                         cov=self.cov)


def _weighted_moments(p: Patches, near: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Background-subtracted weighted centre (k, 2) and second moments (k, 2, 2) of windows.

    ``near`` is ``dilate3(p.mask)`` when the caller has it already.
    """
    near = dilate3(p.mask) if near is None else near
    use = near & ~p.others & np.isfinite(p.values)
    w = np.where(use, np.maximum(p.values - p.background[:, None, None], 0.0), 0.0)
    k, s, _ = w.shape
    r = np.arange(s, dtype=np.float64)
    wx = w.sum(axis=1)  # (k, s): column sums
    wy = w.sum(axis=2)  # (k, s): row sums
    sw = wx.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = wx @ r / sw
        cy = wy @ r / sw
        dx = r[None, :] - cx[:, None]
        dy = r[None, :] - cy[:, None]
        sxx = (wx * dx**2).sum(axis=1) / sw
        syy = (wy * dy**2).sum(axis=1) / sw
        sxy = ((w @ dx[:, :, None])[:, :, 0] * dy).sum(axis=1) / sw  # sum_ij w_ij dy_i dx_j
    com = np.stack([p.x0 + cx, p.y0 + cy], axis=1)
    cov = np.stack([np.stack([sxx, sxy], -1), np.stack([sxy, syy], -1)], -2)
    return com, cov


def rim_points(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
               moments: bool = False) -> RimPoints:
    """Level crossings of every blob of an image, by size groups of windows.

    Parameters
    ----------
    blobs : Blobs
    level : float
        Fraction in (0, 1) of ``peak - background`` (or of ``peak`` with
        ``relative_to="zero"``) at which to cut; see :func:`level_crossings`.
    relative_to : {"background", "zero"}
    moments : bool
        Also compute each blob's background-subtracted weighted moments.

    Returns
    -------
    RimPoints

    Raises
    ------
    DetectionInputError
        For a bad ``level`` or ``relative_to``.
    """
    check_level(level, relative_to)
    n = blobs.n
    bg = np.full(n, np.nan)
    lv = np.full(n, np.nan)
    com = np.full((n, 2), np.nan) if moments else None
    cov = np.full((n, 2, 2), np.nan) if moments else None
    parts = []
    for idx in blobs.window_groups(pad=_RIM_PAD):
        p = blobs.patches(_RIM_PAD, idx)
        bg[idx] = p.background
        lv[idx] = crossing_level(blobs.peak[idx], p.background, level, relative_to)
        near = dilate3(p.mask) if p.near3 is None else p.near3
        x, y, g, d = level_crossings(p, level_dn=lv[idx], near=near)
        parts.append((x, y, idx[g], d))
        if moments and p.moments is not None:  # the compiled kernel made them with the windows
            m = p.moments
            com[idx] = np.stack([p.x0 + m[:, 0], p.y0 + m[:, 1]], axis=1)
            cov[idx, 0, 0], cov[idx, 1, 1] = m[:, 2], m[:, 3]
            cov[idx, 0, 1] = cov[idx, 1, 0] = m[:, 4]
        elif moments:
            com[idx], cov[idx] = _weighted_moments(p, near)
    if parts:
        x, y, b, d = (np.concatenate(c) for c in zip(*parts))
        order = np.argsort(b, kind="stable")
        x, y, b, d = x[order], y[order], b[order], d[order]
    else:
        x = y = d = np.zeros(0)
        b = np.zeros(0, np.int64)
    return RimPoints(x=x, y=y, blob=b.astype(np.int64), delta=d, background=bg,
                     contrast=blobs.peak - bg, level_dn=lv, com=com, cov=cov)
