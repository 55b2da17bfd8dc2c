"""Ellipse fitting to sub-pixel level crossings: the study's third estimator.

A marker images as concentric ellipses of falling brightness, so the points
where the image crosses one level (about half of the blob's maximum) lie on
an ellipse with the marker's centre. They are found along every row and
every column of the blob's window by linear interpolation between the two
adjacent pixels that straddle the level (the study's example: level 20,
pixel x=6 has 10 and x=7 has 40, so the crossing is at x = 6.33), and an
ellipse is fitted to them by direct least squares (Fitzgibbon, Pilu and
Fisher 1999) in the numerically stable form of Halir and Flusser (1998).

Everything is vectorised over blobs: the crossings of all blobs of one size
group at once (``numpy.flatnonzero`` on the stacked windows and their
transposes), the per-blob scatter matrices by segment sums
(``numpy.add.reduceat``) and the 3x3 generalised eigen problems batched (a
closed-form cubic over ``(n, 3, 3)``, checked against ``numpy.linalg.eig``).

- :func:`level_crossings`: the crossings of a stack of windows;
- :func:`rim_points`: the crossings of all blobs of an image (shared by the
  ``ellipse``, ``ellipse_occlusion_filter``, ``circle_ransac`` and
  ``two_hypothesis`` estimators);
- :func:`fit_ellipses`: batched direct ellipse fit;
- the ``ellipse`` estimator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detect.centres import Centres, register
from detect.errors import DetectionInputError
from detect.regions import Blobs, Patches

__all__ = ["MAX_RADIUS_SPREAD", "OCCLUDED_RIM_RATIO", "RIM_RATIO", "EllipseFit", "RimPoints",
           "ellipse", "fit_ellipses", "level_crossings", "rim_points", "window_groups"]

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
                    level_dn: np.ndarray | None = None,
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
    # Rows and columns at once: stack each window with its transpose, (k, 2, s, s),
    # so that every pair is two neighbours along the last axis.
    both = np.stack([v, v.swapaxes(1, 2)], axis=1)
    near = dilate3(patches.mask)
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


def _weighted_moments(p: Patches) -> tuple[np.ndarray, np.ndarray]:
    """Background-subtracted weighted centre (k, 2) and second moments (k, 2, 2) of windows."""
    use = dilate3(p.mask) & ~p.others & np.isfinite(p.values)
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
        sxy = np.einsum("kij,ki,kj->k", w, dy, dx) / sw
    com = np.stack([p.x0 + cx, p.y0 + cy], axis=1)
    cov = np.stack([np.stack([sxx, sxy], -1), np.stack([sxy, syy], -1)], -2)
    return com, cov


def window_groups(blobs: Blobs, pad: int = _RIM_PAD,
                  overhead_px: float = 20_000.0) -> list[np.ndarray]:
    """Blobs grouped for stacked windows, trading wasted window pixels against calls.

    Each group costs a fixed overhead (one :meth:`~detect.regions.Blobs.patches`
    call and the vectorised passes over it, about as long as processing
    ``overhead_px`` window pixels), and each blob a window as large as the
    largest of its group. Starting from one group of all blobs sorted by
    size, the largest blobs are split off while that saves more than the
    overhead; the loop runs once per group (a handful at most).

    Parameters
    ----------
    blobs : Blobs
    pad : int
        Window margin, px.
    overhead_px : float
        Fixed cost of a group, in window pixels.

    Returns
    -------
    list of (k,) int
        Blob indices of each group, smallest blobs first.
    """
    if blobs.n == 0:
        return []
    ext = (blobs.bbox[:, 2:] - blobs.bbox[:, :2] + 1).max(axis=1)
    order = np.argsort(ext, kind="stable")
    side2 = (ext[order] + 2 * pad).astype(np.float64) ** 2
    groups = []
    end = len(order)
    while end > 1:
        i = np.arange(1, end)  # split [0, i) | [i, end)
        split = i * side2[i - 1] + (end - i) * side2[end - 1] + overhead_px
        best = int(np.argmin(split))
        if split[best] >= end * side2[end - 1]:
            break
        groups.append(order[i[best]:end])
        end = int(i[best])
    groups.append(order[:end])
    return [np.sort(g) for g in groups[::-1]]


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
    for idx in window_groups(blobs):
        p = blobs.patches(_RIM_PAD, idx)
        bg[idx] = p.background
        lv[idx] = crossing_level(blobs.peak[idx], p.background, level, relative_to)
        x, y, g, d = level_crossings(p, level_dn=lv[idx])
        parts.append((x, y, idx[g], d))
        if moments:
            com[idx], cov[idx] = _weighted_moments(p)
    if parts:
        x, y, b, d = (np.concatenate(c) for c in zip(*parts))
        order = np.argsort(b, kind="stable")
        x, y, b, d = x[order], y[order], b[order], d[order]
    else:
        x = y = d = np.zeros(0)
        b = np.zeros(0, np.int64)
    return RimPoints(x=x, y=y, blob=b.astype(np.int64), delta=d, background=bg,
                     contrast=blobs.peak - bg, level_dn=lv, com=com, cov=cov)


# ---------------------------------------------------------------------- ellipse fit
@dataclass(frozen=True, eq=False)
class EllipseFit:
    """Ellipses fitted to ``n`` groups of points (see :func:`fit_ellipses`).

    Attributes
    ----------
    x, y : (n,) float64
        Centre, px; NaN where the fit failed.
    semi_major, semi_minor : (n,) float64
        Semi-axes, px.
    angle_rad : (n,) float64
        Direction of the major axis, radians from +x towards +y (image rows
        point down), in (-pi/2, pi/2].
    rms_px : (n,) float64
        RMS first-order geometric (Sampson) distance of the points from the
        ellipse, px.
    n_points : (n,) int64
        Points of each group.
    ok : (n,) bool
        The fit succeeded (at least ``min_points`` points, not degenerate,
        an ellipse and not another conic).
    """

    x: np.ndarray
    y: np.ndarray
    semi_major: np.ndarray
    semi_minor: np.ndarray
    angle_rad: np.ndarray
    rms_px: np.ndarray
    n_points: np.ndarray
    ok: np.ndarray

    @property
    def sigma(self) -> np.ndarray:
        """(n,) float64: 1-sigma uncertainty of each centre coordinate, px.

        ``rms_px * sqrt(2 / (n_points - 5))``: a circle's centre fitted to
        ``n`` points spread around it with independent radial errors of RMS
        ``rms`` has ``var(x) = var(y) = 2 rms^2 / n``; five of the ``n``
        degrees of freedom go to the fit. Crossings of one row and one
        column share pixels, so this is a lower estimate.
        """
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.ok, self.rms_px * np.sqrt(2.0 / np.maximum(self.n_points - 5, 1)),
                            np.nan)


def _check_points(x, y, group, n_groups) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Validate points and their groups at a public entry."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    group = np.asarray(group)
    if x.ndim != 1 or y.shape != x.shape or group.shape != x.shape:
        raise DetectionInputError(f"x, y and group must be 1-D of one length, got shapes "
                                  f"{x.shape}, {y.shape}, {group.shape}")
    if group.size and not np.issubdtype(group.dtype, np.integer):
        raise DetectionInputError(f"group must be integers, got dtype {group.dtype}")
    n_groups = int(n_groups)
    if n_groups < 0 or (group.size and (group.min() < 0 or group.max() >= n_groups)):
        raise DetectionInputError(f"group must lie in 0 .. n_groups-1 = {n_groups - 1}, "
                                  f"got {group.min()} .. {group.max()}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise DetectionInputError("x and y must be finite")
    return x, y, group.astype(np.int64), n_groups


def centred_points(x, y, group, n_groups):
    """Centre and scale each group's points for conditioning.

    Returns ``u, v`` (m,) (unit RMS radius per group), the counts (n,), the
    group means ``mx, my`` (n,) and scales ``s`` (n,), with ``x = mx + s u``.
    """
    cnt = np.bincount(group, minlength=n_groups)
    c = np.maximum(cnt, 1)
    mx = np.bincount(group, x, n_groups) / c
    my = np.bincount(group, y, n_groups) / c
    u = x - mx[group]
    v = y - my[group]
    s = np.sqrt(np.bincount(group, u * u + v * v, n_groups) / c)
    s[~(s > 0)] = 1.0
    sg = s[group]
    return u / sg, v / sg, cnt, mx, my, s


def segment_sums(group: np.ndarray, columns: np.ndarray, n_groups: int) -> np.ndarray:
    """Per-group sums of the columns of an (m, c) array: (n_groups, c).

    ``numpy.add.reduceat`` when ``group`` is sorted (the rim points are), one
    ``numpy.bincount`` otherwise.
    """
    m, c = columns.shape
    if m and (group[1:] >= group[:-1]).all():
        cnt = np.bincount(group, minlength=n_groups)
        starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        out = np.add.reduceat(columns, np.minimum(starts, m - 1), axis=0)
        out[cnt == 0] = 0.0
        return out
    key = (group[:, None] * c + np.arange(c)[None, :]).ravel()
    return np.bincount(key, columns.ravel(), n_groups * c).reshape(n_groups, c)


# Columns of the monomials (uuuu uuuv uuvv uvvv vvvv uuu uuv uvv vvv uu uv vv u v 1), and
# the monomial of each entry of D'D, D = [uu, uv, vv, u, v, 1].
_SCATTER = np.array([[0, 1, 2, 5, 6, 9], [1, 2, 3, 6, 7, 10], [2, 3, 4, 7, 8, 11],
                     [5, 6, 7, 9, 10, 12], [6, 7, 8, 10, 11, 13], [9, 10, 11, 12, 13, 14]])
_C1_INV_ROWS = np.array([2, 1, 0])
_C1_INV_SCALE = np.array([0.5, -1.0, 0.5])[None, :, None]
_PAIR_A, _PAIR_B = np.array([0, 0, 1]), np.array([1, 2, 2])
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


def _positive_eigenvector(M: np.ndarray) -> np.ndarray:
    """Eigenvector of the largest eigenvalue of each of (n, 3, 3) matrices with real eigenvalues.

    ``M = C1^-1 (S1 - S2 S3^-1 S2')`` has real eigenvalues, exactly one of
    them non-negative, whose eigenvector is the ellipse (Fitzgibbon et al.):
    the largest root of the characteristic cubic (trigonometric solution,
    polished by two Newton steps), its eigenvector the longest cross product
    of two rows of ``M - lambda I``. Elementwise over the batch, a few times
    faster than ``numpy.linalg.eig`` on (50, 3, 3), and equal to it (1e-9).
    """
    b = -np.trace(M, axis1=1, axis2=2)  # lambda^3 + b lambda^2 + c lambda + d = 0
    c = 0.5 * (b * b - np.trace(M @ M, axis1=1, axis2=2))
    d = -np.linalg.det(M)
    p = c - b * b / 3
    q = (2 * b * b / 27 - c / 3) * b + d
    rp = np.sqrt(np.maximum(-p / 3, 0.0))
    with np.errstate(all="ignore"):
        arg = np.clip(-q / (2 * rp**3), -1.0, 1.0)
        lam = 2 * rp * np.cos(np.arccos(np.where(rp > 0, arg, 0.0)) / 3) - b / 3
        for _ in range(2):
            df = (3 * lam + 2 * b) * lam + c
            step = (((lam + b) * lam + c) * lam + d) / df
            lam = lam - np.where(np.isfinite(step), step, 0.0)
        N = M - lam[:, None, None] * np.eye(3)
        A, B = N[:, _PAIR_A], N[:, _PAIR_B]  # (n, 3 pairs, 3)
        cands = A[..., _NEXT] * B[..., _PREV] - A[..., _PREV] * B[..., _NEXT]
        norm2 = np.einsum("npi,npi->np", cands, cands)
        best = np.argmax(norm2, axis=1)
        k = np.arange(len(M))
        return cands[k, best] / np.sqrt(norm2[k, best])[:, None]


def fit_ellipses(x: np.ndarray, y: np.ndarray, group: np.ndarray, n_groups: int,
                 min_points: int = 6) -> EllipseFit:
    """Direct least-squares ellipse fits to many groups of points at once.

    Halir and Flusser's (1998) numerically stable form of the direct fit of
    Fitzgibbon, Pilu and Fisher (1999): the conic ``a = (A, B, C, D, E, F)``
    minimising ``sum (A u^2 + B uv + C v^2 + D u + E v + F)^2`` subject to
    ``4AC - B^2 = 1``, with the linear part eliminated so that only a 3x3
    eigen problem remains. Each group's points are first centred on their
    mean and scaled to unit RMS radius (the fit is not translation
    invariant otherwise, and the fourth powers lose precision). The scatter
    matrix ``D'D`` of every group, ``D = [u^2, uv, v^2, u, v, 1]``, is a
    segment sum over the points; the eigen problems are solved batched, in
    closed form (see :func:`_positive_eigenvector`; ``numpy.linalg.eig`` on
    the (n, 3, 3) stack gives the same vectors, slower); the eigenvector
    with ``4AC - B^2 > 0`` is the ellipse.

    Parameters
    ----------
    x, y : (m,) float
        Points, px.
    group : (m,) int
        Group of each point, in ``0 .. n_groups - 1`` (any order; sorted is faster).
    n_groups : int
        Number of groups ``n``.
    min_points : int
        Groups with fewer points (at least 5 are needed) fail.

    Returns
    -------
    EllipseFit
        NaN for failed groups: too few points, collinear points, a conic
        that is not an ellipse, or an ellipse whose semi-major axis exceeds
        :data:`MAX_RADIUS_SPREAD` times the RMS distance of its points from
        their mean (an arc of less than about 70 degrees, or noise).

    Raises
    ------
    DetectionInputError
        For shapes that differ, groups out of range or non-finite points.

    Examples
    --------
    >>> t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    >>> f = fit_ellipses(3 + 2 * np.cos(t), -1 + np.sin(t), np.zeros(20, int), 1)
    >>> np.round([f.x[0], f.y[0], f.semi_major[0], f.semi_minor[0]], 9).tolist()
    [3.0, -1.0, 2.0, 1.0]
    """
    x, y, group, n = _check_points(x, y, group, n_groups)
    return _fit_ellipses(x, y, group, n, min_points)


def _fit_ellipses(x: np.ndarray, y: np.ndarray, group: np.ndarray, n: int,
                  min_points: int = 6) -> EllipseFit:
    """:func:`fit_ellipses` without the input checks (for the estimators' hot path)."""
    u, v, cnt, mx, my, s = centred_points(x, y, group, n)
    if n == 0:
        e = np.zeros(0)
        return EllipseFit(e, e, e, e, e, e, cnt, np.zeros(0, bool))
    D = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=1)  # (m, 6)
    # The 15 distinct monomials of D'D (degree <= 4), then the (n, 6, 6) matrices.
    mono = np.concatenate([D[:, :1] * D[:, :3], D[:, 2:3] * D[:, 1:3], D[:, 3:4] * D[:, :3],
                           D[:, 4:5] * D[:, 2:3], D], axis=1)
    S = segment_sums(group, mono, n)[:, _SCATTER]
    S1, S2, S3 = S[:, :3, :3], S[:, :3, 3:], S[:, 3:, 3:]
    # Collinear or too few points make S3 singular: keep them out of the solve.
    good = (cnt >= max(int(min_points), 5)) & (np.linalg.det(S3) > 1e-10 * np.maximum(cnt, 1) ** 3)
    S3 = np.where(good[:, None, None], S3, np.eye(3))
    T = -np.linalg.solve(S3, np.swapaxes(S2, 1, 2))  # (n, 3, 3): linear part = T @ quadratic part
    M = (S1 + S2 @ T)[:, _C1_INV_ROWS] * _C1_INV_SCALE  # C1^-1 M
    M = np.where(good[:, None, None], M, np.eye(3))
    with np.errstate(all="ignore"):
        a1 = _positive_eigenvector(M)  # (n, 3): A, B, C
        a2 = np.einsum("nij,nj->ni", T, a1)  # D, E, F
        conic = np.concatenate([a1, a2], axis=1)
        conic *= np.where(a1[:, 0] + a1[:, 2] < 0, -1.0, 1.0)[:, None]  # quadratic part > 0
        A, B, C, Dl, E, F = conic.T
        den = 4 * A * C - B * B
        u0 = (B * E - 2 * C * Dl) / den
        v0 = (B * Dl - 2 * A * E) / den
        F0 = F + 0.5 * (Dl * u0 + E * v0)  # the conic's value at its centre
        half = np.hypot(A - C, B) / 2
        lam_small = (A + C) / 2 - half
        semi_major = s * np.sqrt(-F0 / lam_small)
        semi_minor = s * np.sqrt(-F0 / (lam_small + 2 * half))
        angle = 0.5 * np.arctan2(B, A - C) + np.pi / 2  # the larger eigenvalue's axis + 90 deg
        angle = np.where(angle > np.pi / 2, angle - np.pi, angle)
        # Sampson distance of each point: |Q(p)| / |grad Q(p)|.
        cg = conic[group]
        q = np.einsum("mi,mi->m", D, cg)
        gx = 2 * cg[:, 0] * u + cg[:, 1] * v + cg[:, 3]
        gy = cg[:, 1] * u + 2 * cg[:, 2] * v + cg[:, 4]
        rms = s * np.sqrt(np.bincount(group, q * q / (gx * gx + gy * gy), n) / np.maximum(cnt, 1))
        cx = mx + s * u0
        cy = my + s * v0
        good &= (den > 0) & (F0 < 0) & (lam_small > 0) & np.isfinite(cx + cy + rms)
        # An ellipse much larger than its points' spread rests on a short arc or on noise.
        good &= semi_major <= MAX_RADIUS_SPREAD * s
    out = [np.where(good, a, np.nan) for a in (cx, cy, semi_major, semi_minor, angle, rms)]
    return EllipseFit(*out, n_points=cnt, ok=good)


@register("ellipse")
def ellipse(blobs: Blobs, level: float = 0.5, relative_to: str = "background",
            min_points: int = 6, **_) -> Centres:
    """Centre of the ellipse fitted to the blob's level crossings (the study's estimator).

    Parameters
    ----------
    blobs : Blobs
    level : float
        Fraction in (0, 1) of the blob's contrast at which to cut (0.5: half
        of the maximum above the background).
    relative_to : {"background", "zero"}
        Level ``bg + level * (peak - bg)`` with the local background (default)
        or ``level * peak`` (the study's plain half maximum; biased by the
        background).
    min_points : int
        Blobs with fewer crossings get NaN.

    Returns
    -------
    Centres
        ``sigma`` is :attr:`EllipseFit.sigma`.

    Raises
    ------
    DetectionInputError
        For a bad ``level`` or ``relative_to``.
    """
    check_level(level, relative_to)
    if blobs.n == 0:
        return Centres.empty()
    rim = rim_points(blobs, level, relative_to)
    fit = _fit_ellipses(rim.x, rim.y, rim.blob, blobs.n, min_points)
    return Centres.simple(fit.x, fit.y, fit.sigma)
