"""Intrinsics from images of a planar board (chessboard or ChArUco), with OpenCV.

For visible-light cameras (or IR cameras that see a printed board): each
image's board corners are found (``findChessboardCorners`` + ``cornerSubPix``,
or the aruco module's ``CharucoDetector``), then ``calibrateCamera`` fits the
pinhole and the 5 distortion terms.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from calib.camera import Camera
from mocap.errors import MocapError

__all__ = ["BoardError", "BoardReport", "Chessboard", "Charuco", "calibrate_intrinsics"]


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
    subpix_window : int
        Half-size of ``cornerSubPix``'s search window, px (OpenCV's sample: 5).
    """

    inner_corners: tuple[int, int]
    square_m: float = 1.0
    subpix_window: int = 5

    def __post_init__(self) -> None:
        if len(self.inner_corners) != 2 or min(self.inner_corners) < 2:
            raise BoardError(f"inner_corners must be two integers >= 2, got {self.inner_corners}")
        if not self.square_m > 0:
            raise BoardError(f"square_m must be positive, got {self.square_m}")

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float32 corner positions on the board, in ``square_m`` units."""
        nx, ny = self.inner_corners
        g = np.zeros((nx * ny, 3), np.float32)
        g[:, :2] = np.indices((nx, ny)).T.reshape(-1, 2)
        return g * self.square_m

    def detect(self, image: np.ndarray):
        """Corners of one image: ``(object (n, 3) float32, image (n, 2) float32)`` or None."""
        ok, corners = cv2.findChessboardCorners(image, tuple(self.inner_corners))
        if not ok:
            return None
        w = self.subpix_window
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)
        corners = cv2.cornerSubPix(image, corners, (w, w), (-1, -1), crit)
        return self.object_points(), corners.reshape(-1, 2)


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
    """

    squares: tuple[int, int]
    square_m: float
    marker_m: float
    dictionary: str = "DICT_4X4_50"
    min_corners: int = 6

    def __post_init__(self) -> None:
        if not 0 < self.marker_m < self.square_m:
            raise BoardError(f"marker_m must be between 0 and square_m, got {self.marker_m}")
        if not hasattr(cv2.aruco, self.dictionary):
            raise BoardError(f"unknown ArUco dictionary {self.dictionary!r}")

    def board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_m, self.marker_m, d)

    def detect(self, image: np.ndarray):
        """Corners of one image: ``(object (n, 3) float32, image (n, 2) float32)`` or None."""
        board = self.board()
        corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(image)
        if ids is None or len(ids) < self.min_corners:
            return None
        obj = board.getChessboardCorners()[ids.ravel()].astype(np.float32)
        return obj, corners.reshape(-1, 2).astype(np.float32)


@dataclass(frozen=True, eq=False)
class BoardReport:
    """What :func:`calibrate_intrinsics` found.

    Attributes
    ----------
    rms_px : float
        OpenCV's reprojection RMS over all corners, px.
    per_image_rms_px : (n_used,) float
    used : list of int
        Indices of the images where the board was found.
    skipped : list of int
        Images where it was not.
    rvecs, tvecs : list of (3,) float
        Board pose in each used image (camera-from-board).
    """

    rms_px: float
    per_image_rms_px: np.ndarray
    used: list[int]
    skipped: list[int]
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)


def calibrate_intrinsics(images: Sequence[np.ndarray], board: Chessboard | Charuco,
                         name: str = "cam0", flags: int = 0,
                         min_images: int = 3) -> tuple[Camera, BoardReport]:
    """Calibrate one camera's intrinsics from board images.

    Parameters
    ----------
    images : sequence of (height, width) uint8 arrays
        Grey-level images of the board, all the same size.
    board : Chessboard or Charuco
    name : str
        Name of the returned camera.
    flags : int
        ``cv2.calibrateCamera`` flags (default none: all 5 distortion terms).
    min_images : int
        Images with the board found needed.

    Returns
    -------
    camera : Camera
        Intrinsics and distortion; pose at the origin.
    report : BoardReport

    Raises
    ------
    BoardError
        For images of different sizes or of the wrong type, or too few with
        the board found.
    """
    if not len(images):
        raise BoardError("no images given")
    shape = None
    obj_pts, img_pts, used, skipped = [], [], [], []
    for k, img in enumerate(images):
        img = np.asarray(img)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise BoardError(f"image {k}: expected a 2-D uint8 grey image, got {img.dtype} "
                             f"{img.shape}")
        if shape is None:
            shape = img.shape
        elif img.shape != shape:
            raise BoardError(f"image {k} is {img.shape[::-1]} px, image 0 is {shape[::-1]} px")
        found = board.detect(img)
        if found is None:
            skipped.append(k)
            continue
        obj_pts.append(found[0])
        img_pts.append(found[1].reshape(-1, 1, 2))
        used.append(k)
    if len(used) < min_images:
        raise BoardError(f"the board was found in {len(used)} of {len(images)} images "
                         f"(needs {min_images})")
    h, w = shape
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, (w, h), None, None,
                                                     flags=flags)
    dist = np.asarray(dist, dtype=np.float64).ravel()[:5]
    per = []
    for o, p, r, t in zip(obj_pts, img_pts, rvecs, tvecs):
        q, _ = cv2.projectPoints(o, r, t, K, dist)
        per.append(np.sqrt(np.mean(np.sum((q.reshape(-1, 2) - p.reshape(-1, 2)) ** 2, axis=1))))
    K = np.asarray(K, dtype=np.float64)
    K[0, 1] = 0.0
    cam = Camera(name=name, size=(w, h), K=K, dist=np.pad(dist, (0, 5 - len(dist))))
    return cam, BoardReport(rms_px=float(rms), per_image_rms_px=np.array(per), used=used,
                            skipped=skipped, rvecs=[r.ravel() for r in rvecs],
                            tvecs=[t.ravel() for t in tvecs])
