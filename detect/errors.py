"""Errors raised by marker detection."""

from __future__ import annotations

from mocap.errors import MocapError

__all__ = ["DetectionInputError"]


class DetectionInputError(MocapError):
    """An image or an option given to the detector is invalid (the message says which)."""
