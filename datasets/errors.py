"""The simulator's input errors."""

from __future__ import annotations

from mocap.errors import MocapError

__all__ = ["SceneError"]


class SceneError(MocapError):
    """A scene, optics, sensor or simulation parameter is invalid (the message names it)."""
