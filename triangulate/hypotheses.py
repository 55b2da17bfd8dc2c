"""Occluded markers' two centres, decided by the other cameras.

``detect``'s ``two_hypothesis`` estimator gives a blob it judges partly hidden
two candidate centres: ``(x, y)`` and ``(x_alt, y_alt)``. One camera cannot
tell which is right; the other views can. For every point, each view with an
alternative is a binary choice, and the choice is the combination of
centres whose triangulation has the smallest reprojection RMS (the maximum
likelihood one under equal Gaussian noise). All ``2^k`` combinations of the
``k`` ambiguous views of a point are solved in one batch (points grouped by
``k``); points with more than ``max_enumerate`` ambiguous views are decided
view by view against the point triangulated from their unambiguous views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib import Rig
from triangulate.linear import (
    RigArrays,
    Triangulation,
    TriangulationInputError,
    check_points2d,
    linear_points,
    project_views,
    rig_arrays,
    triangulate_full,
    undistort_views,
)

try:
    from triangulate import _solve  # the compiled kernel (triangulate/_solve.c): the same choice
except ImportError:  # not built: numpy
    _solve = None

__all__ = ["HypothesisChoice", "choose_hypotheses", "resolve_hypotheses"]


@dataclass(frozen=True, eq=False)
class HypothesisChoice:
    """Which centre each view of each point uses.

    Attributes
    ----------
    points2d : (n_cams, N, 2) float, px
        The chosen centres (NaN = unseen).
    use_alt : (n_cams, N) bool
        True where the alternative centre was chosen.
    ambiguous : (n_cams, N) bool
        True where the view offered two centres.
    triangulation : Triangulation or None
        The points triangulated from the chosen centres (``resolve_hypotheses``).
    """

    points2d: np.ndarray
    use_alt: np.ndarray
    ambiguous: np.ndarray
    triangulation: Triangulation | None = None


def _rms_px(cams: RigArrays, points2d: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Reprojection RMS of linear solutions, (N,) px; inf where not solved."""
    err = ((points2d - project_views(cams, X)) ** 2).sum(axis=2)
    seen = np.isfinite(points2d[..., 0])
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.where(seen, err, 0.0).sum(axis=0) / seen.sum(axis=0))
    return np.where(np.isfinite(rms), rms, np.inf)


def choose_hypotheses(cams: RigArrays, points2d: np.ndarray, points2d_alt: np.ndarray,
                      max_enumerate: int = 6, normalized: tuple | None = None) -> np.ndarray:
    """Pick primary or alternative centre per view (arrays already validated).

    Parameters
    ----------
    cams : RigArrays
    points2d, points2d_alt : (n_cams, N, 2) float, px
        Primary and alternative centres; the alternative NaN where there is none.
    max_enumerate : int
        Points with more ambiguous views than this are decided view by view.
    normalized : (ndarray, ndarray), optional
        Both arrays already undistorted to normalised coordinates.

    Returns
    -------
    (n_cams, N) bool
        True where the alternative is chosen.
    """
    amb = np.isfinite(points2d_alt[..., 0]) & np.isfinite(points2d[..., 0])
    use_alt = np.zeros(amb.shape, dtype=bool)
    if not amb.any():
        return use_alt
    if normalized is None:
        nrm, nrm_alt = undistort_views(cams, points2d), undistort_views(cams, points2d_alt)
    else:
        nrm, nrm_alt = normalized
    compiled = _solve is not None and hasattr(_solve, "hypotheses")  # (a kernel built before it: numpy)
    if compiled and 0 <= max_enumerate <= 20 and amb.shape[0] <= 62:
        # the same choice point by point in C (a frame's few points: numpy's per-call cost)
        f8 = np.float64
        _solve.hypotheses(cams.kernel_params, np.ascontiguousarray(points2d, f8),
                          np.ascontiguousarray(points2d_alt, f8), np.ascontiguousarray(nrm, f8),
                          np.ascontiguousarray(nrm_alt, f8), int(max_enumerate), use_alt.view(np.uint8))
        return use_alt
    return _choose_numpy(cams, points2d, points2d_alt, nrm, nrm_alt, amb, use_alt, max_enumerate)


def _choose_numpy(cams, points2d, points2d_alt, nrm, nrm_alt, amb, use_alt, max_enumerate):
    """:func:`choose_hypotheses` by numpy, points grouped by their number of ambiguous views."""
    k = amb.sum(axis=0)
    for kk in np.unique(k[(k > 0) & (k <= max_enumerate)]):
        idx = np.flatnonzero(k == kk)
        n_combo = 1 << int(kk)
        rank = np.cumsum(amb[:, idx], axis=0) - 1  # rank of each ambiguous view within its point
        bits = (np.arange(n_combo)[:, None, None] >> np.maximum(rank, 0)[None]) & 1
        alt = (bits.astype(bool) & amb[None, :, idx]).transpose(1, 0, 2)  # (n_cams, n_combo, n)
        n = np.where(alt[..., None], nrm_alt[:, None, idx], nrm[:, None, idx]).reshape(
            len(amb), -1, 2)
        p = np.where(alt[..., None], points2d_alt[:, None, idx], points2d[:, None, idx]).reshape(
            len(amb), -1, 2)
        X, _ = linear_points(cams, n)
        rms = _rms_px(cams, p, X).reshape(n_combo, len(idx))
        best = np.argmin(rms, axis=0)  # combination 0 (all primary) wins ties
        use_alt[:, idx] = alt[:, best, np.arange(len(idx))]
    many = np.flatnonzero(k > max_enumerate)
    if len(many):
        base = np.where(amb[:, many, None], np.nan, nrm[:, many])
        X, _ = linear_points(cams, base)
        pred = project_views(cams, X)
        d0 = np.linalg.norm(points2d[:, many] - pred, axis=2)
        d1 = np.linalg.norm(points2d_alt[:, many] - pred, axis=2)
        use_alt[:, many] = amb[:, many] & (d1 < d0)
    return use_alt


def resolve_hypotheses(rig: Rig, points2d: np.ndarray, points2d_alt: np.ndarray, *,
                       max_enumerate: int = 6, **options) -> HypothesisChoice:
    """Triangulate labelled points whose views may offer two candidate centres.

    Parameters
    ----------
    rig : Rig
    points2d : (n_cams, N, 2) float, px
        Primary centres (``x, y`` of the detections), NaN = unseen.
    points2d_alt : (n_cams, N, 2) float, px
        Alternative centres (``x_alt, y_alt``), NaN where a view has none.
    max_enumerate : int
        Points with up to this many ambiguous views try every combination
        (``2^k`` linear solves); beyond it each view is decided against the
        point of the unambiguous views.
    **options
        Passed to :func:`triangulate.triangulate_full` for the final solution.

    Returns
    -------
    HypothesisChoice

    Raises
    ------
    TriangulationInputError
        For arrays whose shapes differ or do not match the rig.

    Examples
    --------
    >>> from datasets.rigs import default_studio
    >>> rig = default_studio()
    >>> X = np.array([[0.2, 0.1, 1.2]])
    >>> p = rig.project(X)
    >>> alt = np.full_like(p, np.nan)
    >>> alt[3] = p[3]              # camera 3: the right centre is the alternative,
    >>> p[3] += (2.0, -1.0)        # the primary one is 2.2 px off
    >>> resolve_hypotheses(rig, p, alt).use_alt[:, 0].tolist()
    [False, False, False, True, False, False, False, False]
    """
    cams = rig_arrays(rig)
    p = check_points2d(rig, points2d)
    a = check_points2d(rig, points2d_alt, "points2d_alt")
    if a.shape != p.shape:
        raise TriangulationInputError(
            f"points2d_alt must have the shape of points2d {p.shape}, got {a.shape}")
    if not (isinstance(max_enumerate, (int, np.integer)) and 0 <= max_enumerate <= 10):
        raise TriangulationInputError(f"max_enumerate must be an integer in 0..10, got {max_enumerate!r}")
    use_alt = choose_hypotheses(cams, p, a, max_enumerate)
    chosen = np.where(use_alt[..., None], a, p)
    tri = triangulate_full(rig, chosen, _cams=cams, **options)
    amb = np.isfinite(a[..., 0]) & np.isfinite(p[..., 0])
    return HypothesisChoice(points2d=chosen, use_alt=use_alt, ambiguous=amb, triangulation=tri)
