"""Calibration boards (chessboard, ChArUco) and their corners in one image, refined to sub-pixel.

A board's corners are found (``findChessboardCorners``, or the aruco module's
``CharucoDetector``), then refined by ``cornerSubPix`` with a search window
scaled to the board's squares in that image: the local square side ``s`` (px)
comes from the homography of the coarse corners, and the half-window is
``clip(0.2 * median s, 5, 20)`` px, and at most ``0.4 * min s`` (the window
stays clear of the neighbouring corners); a fixed ``subpix_window`` overrides
it. On rendered 4 x 7 chessboards (squares 45-160 px, blur 2.5 px) 0.2 gave
0.040 px RMS corner error against 0.075 px for 0.1 (0.027 against 0.032 px at
blur 1 px); larger fractions gain nothing and let edge corners wander.
A chessboard's coarse corners are first pulled in by a wider pass
(``clip(0.3 * min s, 5, 30)``: a coarse corner can be 10 px off near the image
edge). A ChArUco board's corners are OpenCV's (``detectBoard`` already refines
them with ``cornerSubPix``, its window bounded by the corners' spacing; a
further pass made rendered corners worse: 0.082 against 0.063 px median
error), unless ``subpix_window`` asks for a pass. An image where the board is not found is tried inverted (a
white-on-black print), and :func:`explain_not_found` says why it was not found.
Intrinsics from these corners: :mod:`calib.board_intrinsics`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mocap.errors import MocapError

__all__ = ["BoardError", "Charuco", "Chessboard", "Corners", "coarse_corners", "explain_not_found",
           "find_corners", "refine_corners", "subpix_windows"]

_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 0.001)
_FINAL_FRACTION, _FINAL_RANGE = 0.2, (5, 20)      # half-window / square side; px
_FINAL_MIN_FRACTION = 0.4                         # half-window / smallest square side
_CAPTURE_FRACTION, _CAPTURE_RANGE = 0.3, (5, 30)
# families tried on an image where a ChArUco board's own dictionary finds nothing
_DICTIONARY_FAMILIES = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000",
                        "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11")


class BoardError(MocapError):
    """The board or the images cannot give a calibration."""


@dataclass(frozen=True)
class Chessboard:
    """A chessboard target.

    Attributes
    ----------
    inner_corners : (int, int)
        Inner corners across and down (OpenCV's ``patternSize``), e.g. ``(9, 6)``.
    square_m : float
        Side of a square, metres (any unit: the extrinsics come out in it).
    subpix_window : int or None
        Half-size of ``cornerSubPix``'s search window, px; None (default):
        scaled to the squares' size in each image (see the module).
    """

    inner_corners: tuple[int, int]
    square_m: float = 1.0
    subpix_window: int | None = None

    def __post_init__(self) -> None:
        if len(self.inner_corners) != 2 or min(self.inner_corners) < 2:
            raise BoardError(f"inner_corners must be two integers >= 2, got {self.inner_corners}")
        if not self.square_m > 0:
            raise BoardError(f"square_m must be positive, got {self.square_m}")
        _check_window(self.subpix_window)

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float32 corner positions on the board, in ``square_m`` units."""
        nx, ny = self.inner_corners
        g = np.zeros((nx * ny, 3), np.float32)
        g[:, :2] = np.indices((nx, ny)).T.reshape(-1, 2)
        return g * self.square_m

    def detect(self, image: np.ndarray, inverted: bool | None = None):
        """Corners of one image: ``(object (n, 3) float32, image (n, 2) float32)`` or None.

        ``inverted``: True inverts the image first, False never, None (default)
        tries the inverted image when the board is not found.
        """
        return _as_pair(self, find_corners(image, self, inverted))


@dataclass(frozen=True)
class Charuco:
    """A ChArUco board (OpenCV's aruco module).

    Attributes
    ----------
    squares : (int, int)
        Squares across and down.
    square_m, marker_m : float
        Side of a chessboard square and of an ArUco marker, metres.
    dictionary : str
        Name of an OpenCV predefined dictionary, e.g. ``"DICT_4X4_50"``.
    min_corners : int
        Images with fewer detected corners are skipped.
    subpix_window : int or None
        Half-size of a further ``cornerSubPix`` pass, px; None or 0
        (default): OpenCV's refined corners (see the module).
    """

    squares: tuple[int, int]
    square_m: float
    marker_m: float
    dictionary: str = "DICT_4X4_50"
    min_corners: int = 6
    subpix_window: int | None = None

    def __post_init__(self) -> None:
        if not 0 < self.marker_m < self.square_m:
            raise BoardError(f"marker_m must be between 0 and square_m, got {self.marker_m}")
        if not hasattr(cv2.aruco, self.dictionary):
            raise BoardError(f"unknown ArUco dictionary {self.dictionary!r}")
        _check_window(self.subpix_window)

    def board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_m, self.marker_m, d)

    def detect(self, image: np.ndarray, inverted: bool | None = None):
        """Corners of one image: ``(object (n, 3) float32, image (n, 2) float32)`` or None.

        ``inverted`` as in :meth:`Chessboard.detect`.
        """
        return _as_pair(self, find_corners(image, self, inverted))


def _check_window(w) -> None:
    if w is not None and (isinstance(w, bool) or not isinstance(w, (int, np.integer)) or w < 0):
        raise BoardError(f"subpix_window must be None or an integer >= 0 (px), got {w!r}")


@dataclass(frozen=True, eq=False)
class Corners:
    """A board found in one image.

    Attributes
    ----------
    ids : (n,) int64
        Corner ids (rows of the board's object points: the chessboard's inner
        corners row by row, or OpenCV's ChArUco corner ids).
    uv : (n, 2) float64
        Refined corner pixels (distorted image), px.
    inverted : bool
        Found in the inverted image (a white-on-black print).
    square_px : float
        Median side of a square around the corners, px.
    window_px : int
        Half-window of the final ``cornerSubPix`` pass, px (0: none).
    """

    ids: np.ndarray
    uv: np.ndarray
    inverted: bool
    square_px: float
    window_px: int


def _as_pair(board, c: Corners | None):
    if c is None:
        return None
    obj = _object_points(board)[c.ids].astype(np.float32)
    return obj, c.uv.astype(np.float32)


def _object_points(board) -> np.ndarray:
    if isinstance(board, Charuco):
        return np.asarray(board.board().getChessboardCorners(), np.float64).reshape(-1, 3)
    return board.object_points().astype(np.float64)


def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise BoardError(f"expected a 2-D uint8 grey image, got {img.dtype} {img.shape}")
    return img


def _local_squares(board, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(n,) side of a square at each corner, px: the shortest of its 4 neighbour steps."""
    plane = _object_points(board)[ids, :2] / board.square_m
    H = None
    if len(ids) >= 4:
        H, _ = cv2.findHomography(plane, uv, 0)
    if H is None:  # degenerate (collinear corners): nearest-neighbour distances
        d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
        d[np.diag_indices(len(uv))] = np.inf
        return d.min(axis=1) if len(uv) > 1 else np.array([10.0])
    steps = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], np.float64)
    nb = cv2.perspectiveTransform((plane[:, None, :] + steps[None]).reshape(-1, 1, 2), H)
    here = cv2.perspectiveTransform(plane.reshape(-1, 1, 2), H).reshape(-1, 1, 2)
    return np.linalg.norm(nb.reshape(-1, 4, 2) - here, axis=2).min(axis=1)


def subpix_windows(board, ids: np.ndarray, uv: np.ndarray) -> tuple[int, int, float]:
    """The automatic ``cornerSubPix`` half-windows for coarse corners of one image.

    Parameters
    ----------
    board : Chessboard or Charuco
    ids : (n,) int
        Corner ids.
    uv : (n, 2) float
        Coarse corner pixels.

    Returns
    -------
    capture : int
        Half-window of the first pass, px (0: none).
    final : int
        Half-window of the final pass, px (0: none: ChArUco).
    square_px : float
        Median local square side, px.
    """
    s = _local_squares(board, np.asarray(ids), np.asarray(uv, np.float64))
    med, low = float(np.median(s)), float(np.min(s))
    final = int(round(np.clip(min(_FINAL_FRACTION * med, _FINAL_MIN_FRACTION * low), *_FINAL_RANGE)))
    if isinstance(board, Charuco):  # detectBoard refined them (see the module)
        return 0, 0, med
    capture = int(round(np.clip(_CAPTURE_FRACTION * low, *_CAPTURE_RANGE)))
    return capture, final, med


def refine_corners(image: np.ndarray, board: Chessboard | Charuco, ids: np.ndarray, uv: np.ndarray,
                   inverted: bool = False) -> Corners:
    """Coarse corners of one image refined by ``cornerSubPix`` (windows: see the module).

    Parameters
    ----------
    image : (height, width) uint8
        The image the corners were found in (already inverted if they were
        found inverted).
    board : Chessboard or Charuco
    ids : (n,) int
        Corner ids.
    uv : (n, 2) float
        Coarse corner pixels, px.
    inverted : bool
        Recorded in the result.
    """
    img = _check_image(image)
    ids = np.asarray(ids, np.int64).ravel()
    pts = np.asarray(uv, np.float32).reshape(-1, 1, 2)
    capture, final, sq = subpix_windows(board, ids, pts.reshape(-1, 2))
    if board.subpix_window is not None:
        capture, final = 0, board.subpix_window
    if capture:
        pts = cv2.cornerSubPix(img, pts, (capture, capture), (-1, -1), _CRITERIA)
    if final:
        pts = cv2.cornerSubPix(img, pts, (final, final), (-1, -1), _CRITERIA)
    return Corners(ids, pts.reshape(-1, 2).astype(np.float64), bool(inverted), sq, int(final))


def coarse_corners(img: np.ndarray, board: Chessboard | Charuco, fast: bool = False):
    """``(ids (n,) int64, uv (n, 2) float64 px)`` of the board before refinement, or None.

    ``fast``: a chessboard is looked for with ``CALIB_CB_FAST_CHECK``.
    """
    if isinstance(board, Charuco):
        ch, ids, _, _ = cv2.aruco.CharucoDetector(board.board()).detectBoard(img)
        if ids is None or len(ids) < board.min_corners:
            return None
        return ids.ravel().astype(np.int64), ch.reshape(-1, 2).astype(np.float64)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
    if fast:
        flags += cv2.CALIB_CB_FAST_CHECK
    ok, c = cv2.findChessboardCorners(img, tuple(board.inner_corners), flags=flags)
    if not ok:
        return None
    return np.arange(len(c), dtype=np.int64), c.reshape(-1, 2).astype(np.float64)


def find_corners(image: np.ndarray, board: Chessboard | Charuco,
                 inverted: bool | None = None) -> Corners | None:
    """The board's corners in one image, refined (see the module), or None.

    Parameters
    ----------
    image : (height, width) uint8
        Grey image.
    board : Chessboard or Charuco
    inverted : bool or None
        True: the print is white on black (the image is inverted first);
        False: never inverted; None (default): the inverted image is tried
        when the board is not found in the image.

    Raises
    ------
    BoardError
        If the image is not a 2-D uint8 array.
    """
    img = _check_image(image)
    tries = [True] if inverted else [False] if inverted is False else [False, True]
    for k, inv in enumerate(tries):
        im = 255 - img if inv else img
        found = coarse_corners(im, board, fast=k > 0)  # the inverted retry: a quick check first
        if found is not None:
            return refine_corners(im, board, *found, inverted=inv)
    return None


def _downscaled(img: np.ndarray, longest: int = 1000) -> np.ndarray:
    f = longest / max(img.shape)
    return img if f >= 1 else cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)


def _markers(img: np.ndarray, dictionary: str) -> np.ndarray:
    """Ids of the ArUco markers of ``dictionary`` seen in ``img`` or its inverse."""
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)))
    for im in (img, 255 - img):
        _, ids, _ = det.detectMarkers(im)
        if ids is not None and len(ids):
            return ids.ravel()
    return np.zeros(0, np.int64)


def explain_not_found(image: np.ndarray, board: Chessboard | Charuco) -> str:
    """Why :func:`find_corners` finds no board in ``image``: one sentence.

    Chessboard: a board whose inner corners are off by one either way (squares
    counted instead of inner corners) is looked for. ChArUco: the markers of
    the board's dictionary are looked for; none: those of other common
    dictionaries; some: the board with its size transposed, and the legacy
    (OpenCV < 4.6) layout. A chessboard of transposed size is found as it is.

    Parameters
    ----------
    image : (height, width) uint8
    board : Chessboard or Charuco

    Returns
    -------
    str
        E.g. ``"markers of DICT_5X5_1000 seen (12), none of DICT_4X4_50: wrong dictionary?"``.
    """
    img = _check_image(image)
    if isinstance(board, Chessboard):
        nx, ny = board.inner_corners
        small = _downscaled(img)
        for d in (1, -1):
            size = (nx + d, ny + d)
            if min(size) < 2:
                continue
            for im in (small, 255 - small):
                if coarse_corners(im, Chessboard(size), fast=True) is not None:
                    return (f"a chessboard of {size[0]} x {size[1]} inner corners is seen, not "
                            f"{nx} x {ny}: the size is off by one (squares counted instead of "
                            "inner corners?)")
        return (f"no chessboard of {nx} x {ny} inner corners found (also inverted, and "
                f"{nx + 1} x {ny + 1}, {nx - 1} x {ny - 1}): is the whole board in view, flat and sharp?")
    own = _markers(img, board.dictionary)
    if not len(own):
        for fam in _DICTIONARY_FAMILIES:
            seen = _markers(img, fam)
            if len(seen) >= 2:
                return (f"no {board.dictionary} markers seen, but {len(seen)} markers of {fam}: "
                        "wrong dictionary?")
        return f"no ArUco markers seen (dictionary {board.dictionary}, also inverted)"
    n_markers = len(board.board().getIds())
    on_board = own[own < n_markers]
    if len(on_board) < 2:
        return (f"{len(own)} {board.dictionary} marker(s) seen, ids {sorted(own.tolist())[:8]}, but "
                f"this board's ids are 0-{n_markers - 1}: another board of the same dictionary?")
    c, r = board.squares
    alt = [(f"the size looks transposed: found as {r} x {c} squares, not {c} x {r}",
            Charuco((r, c), board.square_m, board.marker_m, board.dictionary, board.min_corners))]
    legacy = Charuco(board.squares, board.square_m, board.marker_m, board.dictionary, board.min_corners)
    alt.append(("found with the legacy layout (boards made with OpenCV before 4.6)", legacy))
    for why, b in alt:
        cb = b.board()
        if b is legacy:
            cb.setLegacyPattern(True)
        for im in (img, 255 - img):
            ch, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(im)
            if ids is not None and len(ids) >= board.min_corners:
                return why
    return (f"{len(on_board)} markers of the board seen, too few to give {board.min_corners} "
            "corners (board partly out of view, blurred or too oblique?)")
