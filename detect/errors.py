"""Errors raised by marker detection."""

from __future__ import annotations

__all__ = ["DetectionInputError"]


class DetectionInputError(ValueError):
    """An image or an option given to the detector is invalid (the message says which)."""
