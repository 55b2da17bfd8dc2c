"""One camera's intrinsics from images of a planar board, with their uncertainties and checks.

Each image's board corners come from :func:`calib.board.find_corners`; then
``cv2.calibrateCameraExtended`` fits the pinhole and the distortion
``k1 k2 p1 p2 k3``:

- ``k3`` is held at 0 unless a likelihood-ratio test supports it: twice the
  drop in the sum of squared residuals when it is freed, over the residual
  variance, against the chi-square of one parameter (p < 0.001);
- an image whose reprojection RMS exceeds ``reject_factor`` times the median
  image's (and ``reject_floor_px``) does not fit the model (a bent board,
  motion blur, a corner found on the wrong feature): the worst such image is
  left out and the fit redone, until none is left (or ``min_images`` remain);
- every parameter gets its standard deviation (OpenCV's, from the Jacobian at
  the residual noise), and the corners' coverage of the image is measured
  (their convex hull's share of the image, the empty cells of a 3 x 3 grid).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from calib.board import BoardError, Charuco, Chessboard, Corners, explain_not_found, find_corners
from calib.camera import Camera

__all__ = ["INTRINSIC_KEYS", "BoardReport", "calibrate_from_corners", "calibrate_intrinsics", "coverage"]

log = logging.getLogger(__name__)

INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_K3_P_VALUE = 0.001
_MIN_HULL_FRACTION = 0.3


@dataclass(frozen=True, eq=False)
class BoardReport:
    """What :func:`calibrate_intrinsics` found.

    Attributes
    ----------
    rms_px : float
        Reprojection RMS over all corners of the images kept, px.
    per_image_rms_px : (n_used,) float
        Reprojection RMS of each image kept, px (order of ``used``).
    used : list of int
        Indices of the images kept in the fit.
    skipped : list of int
        Images where the board was not found.
    rvecs, tvecs : list of (3,) float
        Board pose in each used image (camera-from-board; ``tvecs`` in the
        board's unit).
    std : dict of str to float
        Standard deviation of each of :data:`INTRINSIC_KEYS` (px for
        ``fx fy cx cy``; 0 for a parameter held fixed).
    rejected : dict of int to float
        Images found but left out of the fit -> their RMS when they were
        rejected, px.
    k3_free : bool
        ``k3`` was adjusted.
    k3_test : (float, float)
        The likelihood-ratio statistic of freeing ``k3`` and its p-value
        (nan, nan when not tested).
    hull_fraction : float
        Convex hull of all corners kept / image area.
    empty_cells : int
        Cells of a 3 x 3 grid over the image without any corner.
    reasons : dict of int to str
        Why the board was not found, for up to three skipped images.
    inverted : list of int
        Images where the board was found inverted (white on black).
    window_px : list of int
        Final ``cornerSubPix`` half-window of each used image, px.
    warnings : list of str
    """

    rms_px: float
    per_image_rms_px: np.ndarray
    used: list[int]
    skipped: list[int]
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)
    std: dict[str, float] = field(default_factory=dict)
    rejected: dict[int, float] = field(default_factory=dict)
    k3_free: bool = False
    k3_test: tuple[float, float] = (float("nan"), float("nan"))
    hull_fraction: float = float("nan")
    empty_cells: int = 0
    reasons: dict[int, str] = field(default_factory=dict)
    inverted: list[int] = field(default_factory=list)
    window_px: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def coverage(points: np.ndarray, size: tuple[int, int]) -> tuple[float, int]:
    """How much of the image the corners cover.

    Parameters
    ----------
    points : (n, 2) float
        Corner pixels, px.
    size : (int, int)
        Image (width, height), px.

    Returns
    -------
    hull_fraction : float
        Area of the points' convex hull / image area.
    empty_cells : int
        Cells of a 3 x 3 grid over the image holding no point.
    """
    w, h = size
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(pts) < 3:
        return 0.0, 9
    hull = cv2.convexHull(pts.astype(np.float32))
    frac = float(cv2.contourArea(hull)) / (w * h)
    cx = np.clip((pts[:, 0] * 3 // w).astype(int), 0, 2)
    cy = np.clip((pts[:, 1] * 3 // h).astype(int), 0, 2)
    return frac, 9 - len(set(zip(cx.tolist(), cy.tolist())))


def _fit(obj, img, size, flags):
    rms, K, dist, rvecs, tvecs, std, _, per = cv2.calibrateCameraExtended(
        obj, img, size, None, None, flags=flags, criteria=(cv2.TERM_CRITERIA_COUNT +
                                                           cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    n = sum(len(o) for o in obj)
    return dict(rms=float(rms), K=K, dist=np.asarray(dist, np.float64).ravel(), rvecs=rvecs,
                tvecs=tvecs, std=np.asarray(std, np.float64).ravel(), per=np.asarray(per).ravel(),
                ssr=float(rms) ** 2 * n * 2, n_res=2 * n)


def _detect_all(images, board, inverted):
    shape = None
    found, skipped, reasons = {}, [], {}
    for k, img in enumerate(images):
        img = np.asarray(img)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise BoardError(f"image {k}: expected a 2-D uint8 grey image, got {img.dtype} "
                             f"{img.shape}")
        if shape is None:
            shape = img.shape
        elif img.shape != shape:
            raise BoardError(f"image {k} is {img.shape[::-1]} px, image 0 is {shape[::-1]} px")
        c = find_corners(img, board, inverted)
        if c is None:
            skipped.append(k)
        else:
            found[k] = c
    return shape, found, skipped, reasons


def calibrate_intrinsics(images: Sequence[np.ndarray], board: Chessboard | Charuco,
                         name: str = "cam0", flags: int = 0, min_images: int = 3, *,
                         k3: str = "auto", inverted: bool | None = None,
                         reject_factor: float = 3.0, reject_floor_px: float = 0.3,
                         ) -> tuple[Camera, BoardReport]:
    """Calibrate one camera's intrinsics from board images.

    Parameters
    ----------
    images : sequence of (height, width) uint8 arrays
        Grey-level images of the board, all the same size.
    board : Chessboard or Charuco
    name : str
        Name of the returned camera.
    flags : int
        Further ``cv2.calibrateCamera`` flags (``CALIB_FIX_K3`` among them
        holds ``k3`` whatever ``k3`` says).
    min_images : int
        Images with the board found (and kept) needed.
    k3 : {"auto", "fixed", "free"}
        "auto": freed when the likelihood-ratio test supports it (module).
    inverted : bool or None
        As in :func:`calib.board.find_corners` (None: tried when not found).
    reject_factor, reject_floor_px : float
        An image is rejected when its RMS exceeds both ``reject_factor`` x the
        median image RMS and ``reject_floor_px`` (px); ``inf`` keeps all.

    Returns
    -------
    camera : Camera
        Intrinsics and distortion; pose at the origin.
    report : BoardReport

    Raises
    ------
    BoardError
        For images of different sizes or of the wrong type, or too few with
        the board found (with the reason it was not found).
    """
    if k3 not in ("auto", "fixed", "free"):
        raise BoardError(f"k3 must be 'auto', 'fixed' or 'free', got {k3!r}")
    if not len(images):
        raise BoardError("no images given")
    shape, found, skipped, reasons = _detect_all(images, board, inverted)
    for k in skipped[:3 if len(found) < min_images else 1]:  # each costs about a detection
        reasons[k] = explain_not_found(np.asarray(images[k]), board)
    h, w = shape
    corners = [found.get(k) for k in range(len(images))]
    return calibrate_from_corners(corners, (w, h), board, name, flags, min_images, k3=k3,
                                  reject_factor=reject_factor, reject_floor_px=reject_floor_px,
                                  reasons=reasons)


def calibrate_from_corners(corners: Sequence[Corners | None], size: tuple[int, int],
                           board: Chessboard | Charuco, name: str = "cam0", flags: int = 0,
                           min_images: int = 3, *, k3: str = "auto", reject_factor: float = 3.0,
                           reject_floor_px: float = 0.3, reasons: dict[int, str] | None = None,
                           ) -> tuple[Camera, BoardReport]:
    """:func:`calibrate_intrinsics` from corners already found.

    Parameters
    ----------
    corners : sequence of Corners or None
        Each image's corners (:func:`calib.board.find_corners`); None where
        the board was not found.
    size : (int, int)
        Image (width, height), px.
    board, name, flags, min_images, k3, reject_factor, reject_floor_px
        As in :func:`calibrate_intrinsics`.
    reasons : dict of int to str, optional
        Why the board was not found in some images (into the report and the
        error).

    Raises
    ------
    BoardError
        Too few images with the board, or a bad ``k3``.
    """
    if k3 not in ("auto", "fixed", "free"):
        raise BoardError(f"k3 must be 'auto', 'fixed' or 'free', got {k3!r}")
    reasons = dict(reasons or {})
    found = {k: c for k, c in enumerate(corners) if c is not None}
    skipped = [k for k, c in enumerate(corners) if c is None]
    if len(found) < min_images:
        why = Counter(reasons.values()).most_common(1)
        raise BoardError(f"the board was found in {len(found)} of {len(corners)} images (needs "
                         f"{min_images})" + (f": {why[0][0]}" if why else ""))
    size = (int(size[0]), int(size[1]))
    obj_all = {k: _obj(board, c) for k, c in found.items()}
    used = sorted(found)
    rejected: dict[int, float] = {}
    fixed = flags | cv2.CALIB_FIX_K3

    def fit(keys, fl):
        return _fit([obj_all[k] for k in keys],
                    [found[k].uv.astype(np.float32).reshape(-1, 1, 2) for k in keys], size, fl)

    res = fit(used, fixed)
    while len(used) > min_images:
        med = float(np.median(res["per"]))
        worst = int(np.argmax(res["per"]))
        if not res["per"][worst] > max(reject_factor * med, reject_floor_px):
            break
        rejected[used[worst]] = float(res["per"][worst])
        log.info("image %d rejected: RMS %.3f px, median %.3f px", used[worst], res["per"][worst], med)
        used = used[:worst] + used[worst + 1:]
        res = fit(used, fixed)
    k3_free, test = False, (float("nan"), float("nan"))
    if not flags & cv2.CALIB_FIX_K3 and k3 != "fixed":
        free = fit(used, flags)
        n_par = 9 + 6 * len(used)
        var = free["ssr"] / max(free["n_res"] - n_par, 1)
        stat = max(res["ssr"] - free["ssr"], 0.0) / max(var, 1e-300)
        from scipy.stats import chi2

        p = float(chi2.sf(stat, 1))
        test = (float(stat), p)
        if k3 == "free" or p < _K3_P_VALUE:
            res, k3_free = free, True
    K = np.asarray(res["K"], np.float64)
    K[0, 1] = 0.0
    dist = np.pad(res["dist"][:5], (0, max(0, 5 - len(res["dist"]))))
    std = dict(zip(INTRINSIC_KEYS, res["std"][:9].tolist()))
    pts = np.concatenate([found[k].uv for k in used])
    hull, empty = coverage(pts, size)
    warnings = []
    if rejected:
        warnings.append("image(s) rejected as not fitting (RMS px): "
                        + ", ".join(f"{k} ({v:.2f})" for k, v in rejected.items()))
    if hull < _MIN_HULL_FRACTION or empty:
        warnings.append(f"the corners cover {100 * hull:.0f} % of the image (convex hull) and leave "
                        f"{empty} of 9 cells of a 3 x 3 grid empty: the distortion is extrapolated "
                        "there; add images with the board near the image's edges and corners")
    for wmsg in warnings:
        log.warning("%s: %s", name, wmsg)
    cam = Camera(name=name, size=size, K=K, dist=dist)
    return cam, BoardReport(
        rms_px=res["rms"], per_image_rms_px=res["per"].astype(np.float64), used=used,
        skipped=skipped, rvecs=[r.ravel() for r in res["rvecs"]],
        tvecs=[t.ravel() for t in res["tvecs"]], std=std, rejected=rejected, k3_free=k3_free,
        k3_test=test, hull_fraction=hull, empty_cells=empty, reasons=reasons,
        inverted=[k for k in used if found[k].inverted],
        window_px=[found[k].window_px for k in used], warnings=warnings)


def _obj(board, c) -> np.ndarray:
    """(n, 3) float32 object points of the corners ``c`` (board's unit)."""
    if isinstance(board, Charuco):
        allp = np.asarray(board.board().getChessboardCorners(), np.float32).reshape(-1, 3)
    else:
        allp = board.object_points()
    return allp[c.ids].astype(np.float32)
