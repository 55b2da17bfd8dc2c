"""Errors raised by the camera model and the rig file reader."""

from __future__ import annotations

from mocap.errors import MocapError

__all__ = ["CameraModelError", "RigFileError"]


class CameraModelError(MocapError):
    """A camera's parameters are invalid (the message names the camera and field)."""


class RigFileError(CameraModelError):
    """A calibration (rig) file is missing, unreadable, or has an invalid field."""
