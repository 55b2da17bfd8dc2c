"""Camera model, rig file, and (later) wand calibration."""

from calib.camera import Camera, distort_normalized, undistort_normalized
from calib.errors import CameraModelError, RigFileError
from calib.rig import Rig

__all__ = [
    "Camera",
    "CameraModelError",
    "Rig",
    "RigFileError",
    "distort_normalized",
    "undistort_normalized",
]
