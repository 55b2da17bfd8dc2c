"""Initial camera poses and wand poses of a wand calibration, with no prior extrinsics.

1. Every observation is undistorted with the initial intrinsics (a focal
   guess, principal point at the image centre).
2. The best-connected camera pair (most frames where both see the whole
   wand) gets its relative pose from the essential matrix (OpenCV's robust
   estimator, least median of squares: with no distortion in the guessed
   intrinsics the residuals reach 10-20 px at the image edges, and RANSAC
   with a threshold that loose accepted wrong poses, 0.6 rad off on a
   300-frame take); the wand's known length fixes the scale.
3. Further cameras are added by PnP against the wand markers triangulated
   so far (candidates: OpenCV's SQPnP over every match, EPnP in RANSAC, and
   for the symmetric bar the essential matrix with the best-shared camera
   added; each refined on every marker, the best kept: EPnP's minimal
   samples alone went 90-170 degrees wrong with focal guesses 2% off),
   best-connected first; after each, the frames it newly makes visible to
   two cameras are triangulated.

A wand whose offsets are symmetric (the 4-marker bar at 0, 1/3, 2/3, 1) does
not tell its end-to-end direction in one image, so an observation's marker
order may be reversed. The relative pose and PnP use the image of the wand's
centre, which does not depend on the order; each view's order is then chosen
by epipolar (pair) or reprojection (PnP) consistency, and the observations
are returned reordered consistently with the wand's direction in 3D.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from calib.camera import Camera
from mocap.errors import MocapError

__all__ = ["InitialisationError", "Initialisation", "fit_wand_poses", "initialise",
           "is_symmetric", "normalise_observations", "orient_by_reprojection",
           "triangulate_normalised", "wand_centre_images"]

log = logging.getLogger(__name__)


class InitialisationError(MocapError):
    """No initial calibration can be found from the observations given."""


@dataclass(frozen=True, eq=False)
class Initialisation:
    """Result of :func:`initialise`.

    Attributes
    ----------
    cameras : tuple of Camera or None
        Initial cameras (the input intrinsics, the found cam_from_world pose),
        None for a camera that could not be added; the world frame is the
        first added camera's in input order (whichever pair seeded), metres.
    world_from_wand : (n_frames, 4, 4) float
        Wand poses (markers at ``offset - mean offset`` along x); NaN where
        fewer than two added cameras saw the whole wand.
    observations : (n_cams, n_frames, n_markers, 2) float
        The input observations, each view's marker order made consistent
        with the wand's direction in ``world_from_wand``.
    order : tuple of int
        Camera indices in the order they were added (seed pair first).
    unregistered : tuple of int
        Cameras that could not be added (too few shared frames).
    notes : list of str
    """

    cameras: tuple[Camera | None, ...]
    world_from_wand: np.ndarray
    observations: np.ndarray
    order: tuple[int, ...]
    unregistered: tuple[int, ...]
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------- helpers
def is_symmetric(offsets_m: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether the wand looks the same from both ends (so one image cannot order it)."""
    off = np.asarray(offsets_m, dtype=np.float64)
    return bool(np.allclose(off - off[0], (off[-1] - off)[::-1], atol=tol * max(1.0, np.ptp(off))))


def normalise_observations(observations: np.ndarray, cameras: Sequence[Camera]) -> np.ndarray:
    """Undistorted normalised coordinates of every observation.

    Parameters
    ----------
    observations : (n_cams, n_frames, n_markers, 2) float, px, NaN = unseen.
    cameras : sequence of Camera (intrinsics used).

    Returns
    -------
    (n_cams, n_frames, n_markers, 2) float, ``(X/Z, Y/Z)``; NaN = unseen.
    """
    n_c, n_f, n_m, _ = observations.shape
    out = np.full(observations.shape, np.nan)
    for i, cam in enumerate(cameras):
        o = observations[i].reshape(-1, 2)
        ok = np.all(np.isfinite(o), axis=1)
        if ok.any():
            flat = out[i].reshape(-1, 2)
            flat[ok] = cam.pixels_to_normalized(o[ok])
            out[i] = flat.reshape(n_f, n_m, 2)
    return out


def wand_centre_images(xn: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
    """Image of the wand point at the mean offset, from the 1D projective map of its markers.

    For a symmetric wand the result does not depend on the order the
    markers were given in.

    Parameters
    ----------
    xn : (..., n_markers, 2) float
        Marker images (normalised or px), NaN = unseen.
    offsets_m : (n_markers,) float

    Returns
    -------
    (..., 2) float; NaN where a marker is missing.
    """
    off = np.asarray(offsets_m, dtype=np.float64)
    s = (off - off[0]) / (off[-1] - off[0])
    sc = s.mean()
    lead = xn.shape[:-2]
    x = xn.reshape(-1, len(off), 2)
    mean = x.mean(axis=1, keepdims=True)
    d = x[:, -1] - x[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):  # a wand seen end-on: NaN
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
    u = np.einsum("nmk,nk->nm", x - mean, d)  # position along the image line
    # u = (a s + b) / (c s + 1)  ->  a s + b - c s u = u
    A = np.stack([np.broadcast_to(s, u.shape), np.ones_like(u), -s * u], axis=-1)
    AtA = np.einsum("nmi,nmj->nij", A, A)
    Atu = np.einsum("nmi,nm->ni", A, u)
    ok = np.all(np.isfinite(u), axis=1) & (np.abs(np.linalg.det(np.where(
        np.isfinite(AtA), AtA, 0.0))) > 1e-300)
    coef = np.full((len(u), 3), np.nan)
    if ok.any():
        coef[ok] = np.linalg.solve(AtA[ok], Atu[ok][..., None])[..., 0]
    uc = (coef[:, 0] * sc + coef[:, 1]) / (coef[:, 2] * sc + 1.0)
    return (mean[:, 0] + uc[:, None] * d).reshape(*lead, 2)


def triangulate_normalised(R: np.ndarray, t: np.ndarray, xn: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation from normalised coordinates, vectorised over points.

    Parameters
    ----------
    R : (n_cams, 3, 3) float, cam_from_world rotations.
    t : (n_cams, 3) float, cam_from_world translations, m.
    xn : (n_cams, N, 2) float, normalised coordinates, NaN = unseen.

    Returns
    -------
    (N, 3) float, metres; NaN where fewer than two cameras see the point.
    """
    P = np.concatenate([R, t[:, :, None]], axis=2)  # (c, 3, 4)
    ok = np.all(np.isfinite(xn), axis=-1)  # (c, N)
    x = np.where(ok[..., None], xn, 0.0)
    rows_x = x[..., 0, None] * P[:, None, 2] - P[:, None, 0]  # (c, N, 4)
    rows_y = x[..., 1, None] * P[:, None, 2] - P[:, None, 1]
    A = np.stack([rows_x, rows_y], axis=1) * ok[:, None, :, None]  # (c, 2, N, 4)
    A = np.transpose(A, (2, 0, 1, 3)).reshape(xn.shape[1], -1, 4)
    out = np.full((xn.shape[1], 3), np.nan)
    good = ok.sum(axis=0) >= 2
    if good.any():
        _, _, vt = np.linalg.svd(A[good])
        h = vt[:, -1]
        with np.errstate(divide="ignore", invalid="ignore"):
            out[good] = h[:, :3] / h[:, 3:]
    return out


def fit_wand_poses(X: np.ndarray, offsets_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fit the rigid wand (a line with markers at the offsets) to triangulated markers.

    Parameters
    ----------
    X : (n_frames, n_markers, 3) float, metres, NaN = missing.
    offsets_m : (n_markers,) float.

    Returns
    -------
    world_from_wand : (n_frames, 4, 4) float
        Markers at ``offset - mean offset`` along the wand's x axis; NaN where
        a marker is missing.
    scale : (n_frames,) float
        Fitted length per unit offset (1 when ``X`` is metric and exact).
    """
    off = np.asarray(offsets_m, dtype=np.float64)
    s = off - off.mean()
    Xbar = X.mean(axis=1)
    d = np.einsum("m,fmk->fk", s, X - Xbar[:, None]) / np.sum(s * s)
    scale = np.linalg.norm(d, axis=1)
    u = d / scale[:, None]
    helper = np.where(np.abs(u[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    v = np.cross(helper, u)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    w = np.cross(u, v)
    T = np.zeros((len(X), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = u, v, w, Xbar
    T[:, 3, 3] = 1.0
    T[~np.all(np.isfinite(T), axis=(1, 2))] = np.nan
    return T, scale


def _essential_from(R_a, t_a, R_b, t_b) -> np.ndarray:
    """Essential matrix with x_b^T E x_a = 0 for cameras a and b (cam_from_world)."""
    R = R_b @ R_a.T
    t = t_b - R @ t_a
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


def _epipolar_cost(E: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Sum over markers of the distance of ``xb`` to the epipolar lines of ``xa``: (N, M) -> (N,)."""
    ha = np.concatenate([xa, np.ones(xa.shape[:-1] + (1,))], axis=-1)
    hb = np.concatenate([xb, np.ones(xb.shape[:-1] + (1,))], axis=-1)
    lines = ha @ E.T
    num = np.abs(np.sum(lines * hb, axis=-1))
    return np.sum(num / np.hypot(lines[..., 0], lines[..., 1]), axis=-1)


def _relative_pose(pa: np.ndarray, pb: np.ndarray, name_a: str, name_b: str):
    """Relative pose ``x_b = R x_a + t`` (unit ``t``) from normalised matches, by least median."""
    cands = _relative_pose_candidates(pa, pb, (), name_a, name_b)
    return cands[0]


def _relative_pose_candidates(pa: np.ndarray, pb: np.ndarray, thresholds: Sequence[float],
                              name_a: str, name_b: str, lmeds: bool = True) -> list:
    """Candidate relative poses ``x_b = R x_a + t`` (unit ``t``) from normalised matches.

    Least median of squares first (unless ``lmeds`` is False: it costs
    about 70 ms on 400 matches, RANSAC 1 ms), then RANSAC at each of
    ``thresholds`` (normalised units). Returns ``[(R, t, n_inliers), ...]``; raises when no
    candidate is supported by 30% of the matches.
    """
    out = []
    for method, thr in [(cv2.LMEDS, 1.0)] * lmeds + [(cv2.RANSAC, float(t)) for t in thresholds]:
        E, mask = cv2.findEssentialMat(pa, pb, np.eye(3), method=method, prob=0.9999, threshold=thr)
        if E is None or E.shape[0] < 3:
            continue
        for k in range(0, E.shape[0] - 2, 3):  # the solver may return several essential matrices
            n_in, R, t, _ = cv2.recoverPose(E[k:k + 3], pa, pb, np.eye(3), mask=mask.copy())
            if n_in >= max(8, 0.3 * len(pa)):
                out.append((R, t.ravel(), int(n_in)))
    if not out:
        raise InitialisationError(
            f"no relative pose of cameras {name_a!r} and {name_b!r} is supported by 30% of their "
            f"{len(pa)} matches (is the wand motion degenerate: along one line or in one plane?)")
    return out


def _rigidity(xa: np.ndarray, xb: np.ndarray, R: np.ndarray, t: np.ndarray,
              offsets: np.ndarray) -> float:
    """How badly the wand triangulated by a candidate pair pose departs from a rigid wand.

    ``xa``, ``xb`` (n, m, 2) normalised, oriented views of the same frames.
    The median relative deviation of each frame's wand length from their
    median plus the median distance of the markers from their fitted places
    (relative to the wand's length); about the noise for the true pose, far
    more for a wrong one (which bends and stretches the wand from frame to
    frame). Infinite when fewer than 6 frames triangulate in front of both.
    """
    n, m, _ = xa.shape
    X = triangulate_normalised(np.stack([np.eye(3), R]), np.stack([np.zeros(3), t]),
                               np.stack([xa, xb]).reshape(2, n * m, 2)).reshape(n, m, 3)
    za = X[..., 2]
    zb = (X @ R.T + t)[..., 2]
    front = np.all((za > 0) & (zb > 0), axis=1)
    T, scale = fit_wand_poses(X, offsets)
    ok = front & np.isfinite(scale) & (scale > 0)
    if ok.sum() < 6:
        return np.inf
    med = np.median(scale[ok])
    s = offsets - offsets.mean()
    pred = T[ok, None, :3, 3] + (scale[ok, None, None] * s[None, :, None]) * T[ok, None, :3, 0]
    resid = np.linalg.norm(X[ok] - pred, axis=-1).mean(axis=1) / (med * np.ptp(offsets))
    return float(np.median(np.abs(scale[ok] / med - 1.0)) + np.median(resid)
                 + (1.0 - ok.mean()))


def _seed_pose(state: "_State", a: int, b: int, frames: np.ndarray, off: np.ndarray,
               symmetric: bool, thr: float, names: tuple[str, str], lmeds: bool = True):
    """The seed pair's relative pose: the candidate under which the wand is most rigid.

    A short take's wand markers fill a small, nearly flat part of the
    images, where least median of squares alone returned poses 5-18 degrees
    off (two thirds of the matches for the true pose's bent rays); the
    rigid wand's length tells the true pose from the wrong ones. For a
    symmetric wand each candidate from the order-free wand centres orders
    the views by epipolar consistency before the poses from every marker.
    Returns ``(R, t, n_inliers, n_matches, reversed_views_of_b)``.
    """
    thresholds = (thr, 2 * thr, 4 * thr)
    xa_all, xb_all = state.xn[a, frames], state.xn[b, frames]
    orders = [np.zeros(len(frames), bool)]
    if symmetric:
        orders = []
        pa, pb = wand_centre_images(xa_all, off), wand_centre_images(xb_all, off)
        for R, t, _ in _relative_pose_candidates(pa, pb, thresholds, *names, lmeds=lmeds):
            E = _essential_from(np.eye(3), np.zeros(3), R, t)
            rev = _epipolar_cost(E, xa_all, xb_all[:, ::-1]) < _epipolar_cost(E, xa_all, xb_all)
            if not any(np.array_equal(rev, o) for o in orders):
                orders.append(rev)
    best, best_score = None, np.inf
    for rev in orders:
        xb = np.where(rev[:, None, None], xb_all[:, ::-1], xb_all)
        try:
            cands = _relative_pose_candidates(xa_all.reshape(-1, 2), xb.reshape(-1, 2), thresholds,
                                              *names, lmeds=lmeds)
        except InitialisationError:
            continue
        for R, t, n_in in cands:
            score = _rigidity(xa_all, xb, R, t, off)
            if score < best_score:
                best, best_score = (R, t, n_in, xa_all.size // 2, rev), score
    if best is None:
        raise InitialisationError(
            f"no relative pose of cameras {names[0]!r} and {names[1]!r} is supported by 30% of "
            "their matches (is the wand motion degenerate: along one line or in one plane?)")
    log.debug("seed pose %s-%s: rigidity %.3g", names[0], names[1], best_score)
    return best


# ---------------------------------------------------------------------- the procedure
@dataclass
class _State:
    xn: np.ndarray  # (c, f, m, 2) normalised, reordered in place as flips are decided
    full: np.ndarray  # (c, f) whole wand seen
    R: dict
    t: dict
    known: np.ndarray  # (f,) wand triangulated
    oriented: np.ndarray  # (c, f) this view's order decided
    flips: np.ndarray  # (c, f) reversed relative to the input
    order: list


def _flip(state: _State, c: int, frames: np.ndarray) -> None:
    state.xn[c, frames] = state.xn[c, frames, ::-1]
    state.flips[c, frames] ^= True


def _orient_and_triangulate(state: _State, offsets: np.ndarray, symmetric: bool) -> np.ndarray:
    """Orient the views of not-yet-known frames seen whole by two added cameras; triangulate them."""
    cams = state.order
    F = state.full[cams]  # (k, f)
    new = (F.sum(axis=0) >= 2) & ~state.known
    frames = np.flatnonzero(new)
    if frames.size == 0:
        return frames
    if symmetric:
        ref = np.argmax(F[:, frames], axis=0)  # the first added camera seeing each frame
        for a_pos, a in enumerate(cams):
            fa = frames[ref == a_pos]
            if fa.size == 0:
                continue
            state.oriented[a, fa] = True
            for b in cams:
                if b == a:
                    continue
                fb = fa[state.full[b, fa] & ~state.oriented[b, fa]]
                if fb.size == 0:
                    continue
                E = _essential_from(state.R[a], state.t[a], state.R[b], state.t[b])
                xa, xb = state.xn[a, fb], state.xn[b, fb]
                rev = _epipolar_cost(E, xa, xb[:, ::-1]) < _epipolar_cost(E, xa, xb)
                _flip(state, b, fb[rev])
                state.oriented[b, fb] = True
    R = np.stack([state.R[c] for c in cams])
    t = np.stack([state.t[c] for c in cams])
    x = state.xn[cams][:, frames]  # (k, n, m, 2)
    x = np.where(state.full[cams][:, frames, None, None], x, np.nan)
    k, n, m, _ = x.shape
    X = triangulate_normalised(R, t, x.reshape(k, n * m, 2)).reshape(n, m, 3)
    T, _ = fit_wand_poses(X, offsets)
    good = np.all(np.isfinite(T), axis=(1, 2))
    state.known[frames[good]] = True
    return frames[good]


def _pnp(state: _State, c: int, offsets: np.ndarray, T: np.ndarray, symmetric: bool,
         thr: float) -> bool:
    """Add camera ``c``: its pose against the wand markers triangulated so far.

    Candidate poses come from :func:`_pnp_candidates` (on the wand centres
    for a symmetric wand, whose views are not yet ordered) and, for a
    symmetric wand, from the epipolar geometry with the best-shared camera
    already added (:func:`_epipolar_candidate`: the centres of a short tour
    lie near a curve, where PnP on them alone is degenerate). Each candidate
    orders the views by reprojection, is refined by Levenberg-Marquardt on
    every marker of its inlier frames, and is scored by its inliers (then its
    median error); the best is kept.
    """
    frames = np.flatnonzero(state.full[c] & state.known)
    X = _markers(offsets, T[frames])  # (n, m, 3)
    x = state.xn[c, frames]
    if symmetric:
        obj, img = X.mean(axis=1), wand_centre_images(x, offsets)
    else:
        obj, img = X.reshape(-1, 3), x.reshape(-1, 2)
    cands = _pnp_candidates(obj.astype(np.float64), img.astype(np.float64), thr)
    if symmetric:
        cands += _epipolar_candidate(state, c, frames, offsets, X)
    best, best_key = None, None
    for R, t in cands:
        for _ in range(2):  # order the views, refine on every marker; again with the refined pose
            rev = _reproj(R, t, X, x[:, ::-1]) < _reproj(R, t, X, x) if symmetric else np.zeros(len(x), bool)
            xo = np.where(rev[:, None, None], x[:, ::-1], x)
            err = _reproj(R, t, X, xo) / X.shape[1]
            fin = np.isfinite(err)
            if fin.sum() < 6:
                break
            inl = err < max(3 * thr, 3 * float(np.median(err[fin])))
            if inl.sum() < 6:
                break
            ok, rvec, tvec = cv2.solvePnP(X[inl].reshape(-1, 3), xo[inl].reshape(-1, 2), np.eye(3), None,
                                          cv2.Rodrigues(R)[0], t.reshape(3, 1).copy(),
                                          useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
            R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
        rev = _reproj(R, t, X, x[:, ::-1]) < _reproj(R, t, X, x) if symmetric else np.zeros(len(x), bool)
        err = _reproj(R, t, X, np.where(rev[:, None, None], x[:, ::-1], x)) / X.shape[1]
        fin = np.isfinite(err)
        if fin.sum() < 6:
            continue
        key = (int(np.sum(err < 3 * thr)), -float(np.median(err[fin])))
        log.debug("PnP candidate for camera %d: %d inliers, median %.3g", c, key[0], -key[1])
        if best_key is None or key > best_key:
            best, best_key = (R, t, rev), key
    if best is None or best_key[0] < 6:
        return False
    R, t, rev = best
    _flip(state, c, frames[rev])
    state.oriented[c, frames] = True
    state.R[c], state.t[c] = R, t
    return True


def _epipolar_candidate(state: _State, c: int, frames: np.ndarray, offsets: np.ndarray,
                        X: np.ndarray) -> list:
    """Pose of camera ``c`` from its essential matrix with the added camera sharing most frames.

    As for the seed pair: the relative pose from the wand centres, the views
    of ``c`` ordered by epipolar consistency, the relative pose again from
    every marker; the baseline's length from the triangulated markers ``X``
    (n, m, 3) of ``frames`` by linear least squares. Returns ``[(R, t)]`` or
    ``[]``.
    """
    shared = [(int(np.sum(state.full[a, frames])), a) for a in state.order]
    n_sh, a = max(shared)
    if n_sh < 8:
        return []
    fr = frames[state.full[a, frames]]
    xa, xc = state.xn[a, fr], state.xn[c, fr]
    try:
        R, t, _ = _relative_pose(wand_centre_images(xa, offsets), wand_centre_images(xc, offsets),
                                 "a", "c")
        E = _essential_from(np.eye(3), np.zeros(3), R, t)
        rev = _epipolar_cost(E, xa, xc[:, ::-1]) < _epipolar_cost(E, xa, xc)
        xc = np.where(rev[:, None, None], xc[:, ::-1], xc)
        R, t, _ = _relative_pose(xa.reshape(-1, 2), xc.reshape(-1, 2), "a", "c")
    except InitialisationError:
        return []
    R_c = R @ state.R[a]
    base = R @ state.t[a]  # t_c = base + s * t
    Xs = X[np.isin(frames, fr)].reshape(-1, 3)
    h = np.concatenate([xc.reshape(-1, 2), np.ones((len(Xs), 1))], axis=1)
    p = Xs @ R_c.T + base
    hq = np.cross(h, t)
    hp = np.cross(h, p)
    den = np.sum(hq * hq)
    if not den > 0:
        return []
    s = -np.sum(hq * hp) / den
    return [(R_c, base + s * t)]


def _pnp_candidates(obj: np.ndarray, img: np.ndarray, thr: float) -> list:
    """Candidate camera poses from 3D-2D matches (normalised image coordinates).

    The global minimum of SQPnP over every match (no minimal sample, so a
    focal guess a few percent off, which bends every residual, does not
    mislead it) and EPnP in RANSAC (robust to a few gross outliers). EPnP's
    minimal samples alone gave poses 90-120 degrees off on a rendered take
    with the focal guess 2% off.

    Parameters
    ----------
    obj : (n, 3) float, metres.
    img : (n, 2) float, normalised coordinates.
    thr : float
        RANSAC inlier threshold, normalised units.

    Returns
    -------
    list of (R (3, 3), t (3,)), cam_from_world; empty with fewer than 6 matches.
    """
    if len(obj) < 6:
        return []
    out = []
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    if ok:
        out.append((cv2.Rodrigues(rvec)[0], tvec.ravel()))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.eye(3), None, reprojectionError=thr,
                                             iterationsCount=200, confidence=0.999,
                                             flags=cv2.SOLVEPNP_EPNP)
    if ok and inl is not None and len(inl) >= 6:
        out.append((cv2.Rodrigues(rvec)[0], tvec.ravel()))
    return out


def _markers(offsets: np.ndarray, T: np.ndarray) -> np.ndarray:
    p = np.zeros((len(offsets), 3))
    p[:, 0] = offsets - offsets.mean()
    return np.einsum("fij,mj->fmi", T[:, :3, :3], p) + T[:, None, :3, 3]


def _reproj(R, t, X, x) -> np.ndarray:
    """Sum over markers of normalised reprojection error: X (n, m, 3), x (n, m, 2) -> (n,)."""
    Xc = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        pr = Xc[..., :2] / Xc[..., 2:]
    e = np.linalg.norm(pr - x, axis=-1)
    e = np.where(np.isfinite(e) & (Xc[..., 2] > 0), e, np.inf)
    return e.sum(axis=-1)


def _retriangulate(state: _State, offsets: np.ndarray) -> np.ndarray:
    cams = state.order
    R = np.stack([state.R[c] for c in cams])
    t = np.stack([state.t[c] for c in cams])
    x = np.where(state.full[cams][..., None, None], state.xn[cams], np.nan)
    k, n, m, _ = x.shape
    X = triangulate_normalised(R, t, x.reshape(k, n * m, 2)).reshape(n, m, 3)
    T, _ = fit_wand_poses(X, offsets)
    T[~state.known] = np.nan
    return T


def _seed_pair(state: "_State", pair: np.ndarray, min_frames: int, off: np.ndarray,
               symmetric: bool, threshold_px: float, cameras: Sequence[Camera],
               max_frames: int = 100) -> tuple[int, int, str]:
    """The seed pair: of the pairs sharing nearly the most frames, the one whose wand is most rigid.

    Pairs sharing at least 80% of the best pair's frames (and ``min_frames``)
    are tried on up to ``max_frames`` of their frames (evenly spread): a
    narrow baseline or a pair seeing the wand foreshortened triangulates a
    bent, stretching wand (on a 150-frame take the best-shared pair's pose
    was right but PnP then added a camera 160 degrees wrong from its
    triangulation). Returns ``(a, b, note)``.
    """
    best_n = pair.max()
    cand = [(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(pair >= max(min_frames, 0.8 * best_n), 1)))]
    if len(cand) == 1:
        return cand[0][0], cand[0][1], ""
    scores = []
    for i, j in cand:
        fr = np.flatnonzero(state.full[i] & state.full[j])
        fr = fr[np.linspace(0, len(fr) - 1, min(len(fr), max_frames)).astype(int)]
        focal = np.mean([cameras[i].K[0, 0], cameras[j].K[0, 0]])
        sub = _State(xn=state.xn, full=state.full, R={}, t={}, known=state.known.copy(),
                     oriented=state.oriented.copy(), flips=state.flips.copy(), order=[])
        try:
            R, t, _, _, rev = _seed_pose(sub, i, j, fr, off, symmetric, threshold_px / focal,
                                         (cameras[i].name, cameras[j].name), lmeds=False)
        except InitialisationError:
            scores.append(np.inf)
            continue
        xb = state.xn[j, fr]
        xb = np.where(rev[:, None, None], xb[:, ::-1], xb)
        scores.append(_rigidity(state.xn[i, fr], xb, R, t, off))
    k = int(np.argmin(scores))
    if not np.isfinite(scores[k]):
        k = int(np.argmax([pair[i, j] for i, j in cand]))
    a, b = cand[k]
    return a, b, (f" (the most rigid wand of {len(cand)} candidate pairs: "
                  f"{scores[k]:.2g} against a median {np.median(scores):.2g})")


def _old_seed_pose(state: _State, a: int, b: int, frames: np.ndarray, off: np.ndarray,
                   symmetric: bool, names: tuple[str, str]):
    """The seed pair's relative pose by least median of squares alone (on the wand centres first).

    The procedure before the rigidity-scored candidates; kept as a candidate
    of its own. Returns ``(R, t, n_inliers, n_matches, reversed_views_of_b)``.
    """
    xa, xb = state.xn[a, frames], state.xn[b, frames]
    rev = np.zeros(len(frames), bool)
    if symmetric:
        R, t, _ = _relative_pose(wand_centre_images(xa, off), wand_centre_images(xb, off), *names)
        E = _essential_from(np.eye(3), np.zeros(3), R, t)
        rev = _epipolar_cost(E, xa, xb[:, ::-1]) < _epipolar_cost(E, xa, xb)
        xb = np.where(rev[:, None, None], xb[:, ::-1], xb)
    R, t, n_in = _relative_pose(xa.reshape(-1, 2), xb.reshape(-1, 2), *names)
    return R, t, n_in, xa.size // 2, rev


def _grow(xn: np.ndarray, full: np.ndarray, seed: tuple, off: np.ndarray, symmetric: bool,
          cameras: Sequence[Camera], pair: np.ndarray, min_frames: int, thr: float):
    """Every camera's pose from one seed pair and its pose: ``(state, notes, unregistered)``."""
    a, b, (R, t, n_in, n_pairs, rev), how = seed
    n_c, n_f = full.shape
    state = _State(xn=xn.copy(), full=full, R={}, t={}, known=np.zeros(n_f, bool),
                   oriented=np.zeros((n_c, n_f), bool), flips=np.zeros((n_c, n_f), bool), order=[])
    frames = np.flatnonzero(full[a] & full[b])
    if symmetric:
        _flip(state, b, frames[rev])
        state.oriented[a, frames] = state.oriented[b, frames] = True
    state.R[a], state.t[a] = np.eye(3), np.zeros(3)
    state.R[b], state.t[b] = R, t
    state.order = [int(a), int(b)]
    _orient_and_triangulate(state, off, symmetric)
    x = state.xn[[a, b]]
    Xr = triangulate_normalised(np.stack([state.R[a], state.R[b]]),
                                np.stack([state.t[a], state.t[b]]),
                                np.where(full[[a, b]][..., None, None], x, np.nan).reshape(2, -1, 2))
    _, scale = fit_wand_poses(Xr.reshape(n_f, len(off), 3), off)
    scale = scale[state.known]
    if scale.size < min_frames or not np.isfinite(np.median(scale)):
        raise InitialisationError("the wand's scale could not be found from the seed pair")
    state.t[b] = state.t[b] * (1.0 / np.median(scale))
    notes = [f"seed pair {cameras[a].name}, {cameras[b].name} ({how}): {pair[a, b]} frames, "
             f"{n_in}/{n_pairs} essential-matrix inliers"]
    state.known[:] = False
    _orient_and_triangulate(state, off, symmetric)
    unregistered = []
    remaining = [c for c in range(n_c) if c not in state.order]
    while remaining:
        T = _retriangulate(state, off)
        counts = np.array([(full[c] & state.known).sum() for c in remaining])
        added = None
        for k in np.argsort(-counts, kind="stable"):  # best-connected first; skip a failed PnP
            if counts[k] < min_frames:
                break
            if _pnp(state, remaining[k], off, T, symmetric, thr):
                added = remaining[k]
                break
            notes.append(f"PnP failed for {cameras[remaining[k]].name} on {counts[k]} frames")
        if added is None:
            unregistered.extend(remaining)
            notes.append(f"not added (fewer than {min_frames} usable shared frames or PnP failed): "
                         + ", ".join(cameras[i].name for i in remaining))
            break
        state.order.append(added)
        notes.append(f"added {cameras[added].name} by PnP on {counts[remaining.index(added)]} frames")
        remaining.remove(added)
        _orient_and_triangulate(state, off, symmetric)
    return state, notes, unregistered


def _consistency(state: _State, off: np.ndarray, cameras: Sequence[Camera]) -> float:
    """How badly the rigid wand fitted to every added camera reprojects: the worst camera's median, px.

    The markers triangulated by all the added cameras, the exact wand
    (its known offsets) fitted to them, reprojected into each camera: a
    camera whose pose came from a bent triangulation (a wrong seed pose, a
    narrow seed baseline) disagrees with the others by tens of px, a good
    initialisation by the guessed lens's distortion (a few px).
    """
    T = _retriangulate(state, off)
    X = _markers(off, T)
    worst = 0.0
    for c in state.order:
        fr = np.flatnonzero(state.full[c] & state.known)
        if fr.size == 0:
            continue
        Xc = X[fr] @ state.R[c].T + state.t[c]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(Xc[..., :2] / Xc[..., 2:] - state.xn[c, fr], axis=-1)
        e = np.where(np.isfinite(e) & (Xc[..., 2] > 0), e, np.inf)
        worst = max(worst, float(np.median(e)) * cameras[c].K[0, 0])
    return worst


def initialise(observations: np.ndarray, offsets_m: np.ndarray, cameras: Sequence[Camera],
               min_frames: int = 20, threshold_px: float = 8.0) -> Initialisation:
    """Initial poses of every camera and of the wand in every frame.

    Two seeds are grown into a whole initialisation: the best-shared camera
    pair with its relative pose by least median of squares, and the pair
    and pose under which the wand triangulates most rigidly (a short take's
    markers fill a small, nearly flat part of the images, where least
    median of squares alone went 5-18 degrees wrong; the most rigid pair,
    in turn, was once a narrow baseline whose depth errors set the next
    cameras 5-27 degrees off). The one with the most cameras added, then
    the smallest reprojection disagreement of the rigid wand over all of
    them (:func:`_consistency`), is kept.

    Parameters
    ----------
    observations : (n_cams, n_frames, n_markers, 2) float
        Wand marker images, px, NaN = unseen; for a symmetric wand a view's
        marker order may be reversed.
    offsets_m : (n_markers,) float
        Marker positions along the wand, metres.
    cameras : sequence of Camera
        Intrinsic guesses (extrinsics ignored).
    min_frames : int
        Frames a camera must share (whole wand seen) with cameras already
        added before it can be added itself.
    threshold_px : float
        RANSAC threshold, px (generous: the guessed intrinsics have no
        distortion yet).

    Returns
    -------
    Initialisation

    Raises
    ------
    InitialisationError
        If no camera pair shares ``min_frames`` whole-wand frames, or the
        essential matrix or the scale cannot be found.
    """
    obs = np.asarray(observations, dtype=np.float64)
    off = np.asarray(offsets_m, dtype=np.float64)
    n_c, n_f, n_m, _ = obs.shape
    symmetric = is_symmetric(off)
    xn = normalise_observations(obs, cameras)
    full = np.all(np.isfinite(xn), axis=(2, 3))
    pair = full.astype(np.int64) @ full.T.astype(np.int64)
    np.fill_diagonal(pair, -1)
    a, b = (int(v) for v in np.unravel_index(np.argmax(pair), pair.shape))
    if pair[a, b] < min_frames:
        raise InitialisationError(
            f"no camera pair sees the whole wand in {min_frames} common frames "
            f"(best: cameras {cameras[a].name!r} and {cameras[b].name!r}, {max(pair[a, b], 0)})")
    state = _State(xn=xn.copy(), full=full, R={}, t={}, known=np.zeros(n_f, bool),
                   oriented=np.zeros((n_c, n_f), bool), flips=np.zeros((n_c, n_f), bool), order=[])

    def thr_of(i, j):
        return threshold_px / np.mean([cameras[i].K[0, 0], cameras[j].K[0, 0]])

    seeds, errors = [], []
    names = (cameras[a].name, cameras[b].name)
    frames = np.flatnonzero(full[a] & full[b])
    try:
        seeds.append((a, b, _old_seed_pose(state, a, b, frames, off, symmetric, names),
                      "best-shared, least median"))
    except InitialisationError as e:
        errors.append(str(e))
    ra, rb, pair_note = _seed_pair(state, pair, min_frames, off, symmetric, threshold_px, cameras)
    frames = np.flatnonzero(full[ra] & full[rb])
    try:
        seeds.append((ra, rb, _seed_pose(state, ra, rb, frames, off, symmetric, thr_of(ra, rb),
                                         (cameras[ra].name, cameras[rb].name)),
                      pair_note.strip()[1:-1] if pair_note else "the most rigid wand"))
    except InitialisationError as e:
        errors.append(str(e))
    if not seeds:
        raise InitialisationError(errors[0])
    grown = []
    for seed in seeds:
        if grown and seed[:2] == seeds[0][:2] and _same_pose(seed[2], seeds[0][2]):
            continue  # the same seed twice
        try:
            st, notes, unreg = _grow(xn, full, seed, off, symmetric, cameras, pair, min_frames,
                                     thr_of(seed[0], seed[1]))
        except InitialisationError as e:
            errors.append(str(e))
            continue
        grown.append((len(st.order), -_consistency(st, off, cameras), st, notes, unreg))
    if not grown:
        raise InitialisationError(errors[0])
    for g in grown:
        log.debug("seed %s: %d cameras, worst median reprojection %.3g px", g[3][0], g[0], -g[1])
    best = max(range(len(grown)), key=lambda k: grown[k][:2])
    _, score, state, notes, unregistered = grown[best]
    if len(grown) > 1:
        notes.append("the seed of %d whole initialisations whose rigid wand reprojects best: worst "
                     "camera's median %.3g px (other: %s)" % (
                         len(grown), -score,
                         ", ".join(f"{-g[1]:.3g} px" for k, g in enumerate(grown) if k != best)))
    ref = min(state.R)  # the world: the first registered camera's frame, whichever pair seeded
    R0, t0 = state.R[ref], state.t[ref]
    for c in list(state.R):
        state.R[c] = state.R[c] @ R0.T
        state.t[c] = state.t[c] - state.R[c] @ t0
    T = _retriangulate(state, off)
    out_cams = tuple(cam.replace(R=state.R[i], t=state.t[i]) if i in state.R else None
                     for i, cam in enumerate(cameras))
    xo = np.where(state.flips[..., None, None], obs[:, :, ::-1], obs)
    return Initialisation(cameras=out_cams, world_from_wand=T, observations=xo,
                          order=tuple(state.order), unregistered=tuple(unregistered), notes=notes)


def _same_pose(p: tuple, q: tuple) -> bool:
    """Whether two seed poses ``(R, t, ...)`` are the same (within 1e-6)."""
    return bool(np.allclose(p[0], q[0], atol=1e-6) and np.allclose(p[1], q[1], atol=1e-6)
                and np.array_equal(p[4], q[4]))


def orient_by_reprojection(observations: np.ndarray, offsets_m: np.ndarray,
                           cameras: Sequence[Camera], world_from_wand: np.ndarray) -> np.ndarray:
    """Reorder each view of a symmetric wand to match the wand poses (by reprojection error).

    Works on partial views too (the missing markers move with the order).

    Parameters
    ----------
    observations : (n_cams, n_frames, n_markers, 2) float, px, NaN = unseen.
    offsets_m : (n_markers,) float.
    cameras : sequence of Camera.
    world_from_wand : (n_frames, 4, 4) float, NaN = unknown frame.

    Returns
    -------
    (n_cams, n_frames, n_markers, 2) float, the observations reordered.
    """
    off = np.asarray(offsets_m, dtype=np.float64)
    X = _markers(off, world_from_wand)
    n_f, n_m, _ = X.shape
    out = observations.copy()
    for i, cam in enumerate(cameras):
        pred = cam.project(X.reshape(-1, 3)).reshape(n_f, n_m, 2)
        keep = np.nansum(np.linalg.norm(observations[i] - pred, axis=-1), axis=-1)
        rev = np.nansum(np.linalg.norm(observations[i, :, ::-1] - pred, axis=-1), axis=-1)
        flip = rev < keep
        out[i, flip] = observations[i, flip, ::-1]
    return out
