"""Camera model, rig files (also other tools'), wand calibration (gtsam), floor, board intrinsics."""

from calib.board import BoardError, Charuco, Chessboard
from calib.board_bundle import BoardCalibrationOptions, BoardCalibrationReport, calibrate_board
from calib.board_corners import BoardCalibrationError, board_corners
from calib.board_intrinsics import calibrate_intrinsics
from calib.bundle import BundleOptions
from calib.calibrate import (
    CalibrationError,
    CalibrationOptions,
    CalibrationReport,
    calibrate_take,
    calibrate_wand,
)
from calib.camera import Camera, distort_normalized, undistort_normalized
from calib.errors import CameraModelError, RigFileError
from calib.floor import FloorError, LFrame, align_to_floor
from calib.formats import FORMATS, detect_format, read_calibration, write_calibration
from calib.rig import Rig
from calib.wand import Wand, coverage

__all__ = [
    "BoardCalibrationError",
    "BoardCalibrationOptions",
    "BoardCalibrationReport",
    "BoardError",
    "BundleOptions",
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationReport",
    "Camera",
    "CameraModelError",
    "Charuco",
    "Chessboard",
    "FORMATS",
    "FloorError",
    "LFrame",
    "Rig",
    "RigFileError",
    "Wand",
    "align_to_floor",
    "board_corners",
    "calibrate_board",
    "calibrate_intrinsics",
    "calibrate_take",
    "calibrate_wand",
    "coverage",
    "detect_format",
    "distort_normalized",
    "read_calibration",
    "undistort_normalized",
    "write_calibration",
]
