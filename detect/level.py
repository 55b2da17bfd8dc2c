"""A threshold's value and how it was found; the check every image passes first.

:class:`Threshold` is what every threshold method returns (one level, or a level
per tile); :func:`check_image` refuses what is not a camera image. Both are used
by :mod:`detect.threshold` (the global methods), :mod:`detect.noise_threshold`
(the level per tile) and the region stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from detect.errors import DetectionInputError

__all__ = ["Threshold", "check_image"]


@dataclass(frozen=True)
class Threshold:
    """A threshold and how it was chosen.

    Attributes
    ----------
    value : float
        Pixels strictly above ``value`` (DN) are marker pixels; for a
        threshold per tile (``levels``), the median of the tiles' levels.
    method : str
        ``fixed``, ``iterative``, ``otsu`` or ``noise``.
    iterations : int
        Iterations of the iterative method (0 otherwise).
    restarted : bool
        The iterative method first settled in the background noise and was
        started again from above (see the module's notes).
    bright : tuple or None
        Pixels above some level found on the way, ``(x, y, level)`` (x, y:
        (P,) int64), for the region stage to reuse when ``level <= value``.
    levels : (nty, ntx) int64 or None
        A level per tile of ``tile_px`` x ``tile_px`` pixels (the last row and
        column of tiles take the remainder of the image), DN: pixels strictly
        above their tile's level are marker pixels. None for one level.
    tile_px : int
        The tiles' side, px (0 without ``levels``).
    background, noise : (nty, ntx) float64 or None
        The tiles' background and noise, DN (``noise`` method).
    """

    value: float
    method: str
    iterations: int = 0
    restarted: bool = False
    bright: tuple | None = field(default=None, repr=False, compare=False)
    levels: np.ndarray | None = field(default=None, repr=False, compare=False)
    tile_px: int = 0
    background: np.ndarray | None = field(default=None, repr=False, compare=False)
    noise: np.ndarray | None = field(default=None, repr=False, compare=False)

    def level_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The level that applies at pixels ``(x, y)`` ((n,) int columns and rows), DN: (n,) float64."""
        x = np.asarray(x)
        if self.levels is None:
            return np.full(x.shape, float(self.value))
        nty, ntx = self.levels.shape
        tx = _clip_index(np.asarray(x, np.int64) // self.tile_px, ntx)
        ty = _clip_index(np.asarray(y, np.int64) // self.tile_px, nty)
        return self.levels[ty, tx].astype(np.float64)

    def background_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray | None:
        """The tiles' background at pixels ``(x, y)``, DN: (n,) float64; None without one."""
        if self.background is None:
            return None
        nty, ntx = self.background.shape
        tx = _clip_index(np.asarray(x, np.int64) // self.tile_px, ntx)
        ty = _clip_index(np.asarray(y, np.int64) // self.tile_px, nty)
        return self.background[ty, tx].astype(np.float64)

    def pixel_levels(self, shape: tuple[int, int]) -> np.ndarray:
        """The level of every pixel of an image of ``shape`` (H, W): (H, W) int64 (or float64), DN."""
        h, w = shape
        if self.levels is None:
            return np.full(shape, float(self.value))
        nty, ntx = self.levels.shape
        ty = np.minimum(np.arange(h) // self.tile_px, nty - 1)
        tx = np.minimum(np.arange(w) // self.tile_px, ntx - 1)
        return self.levels[ty[:, None], tx[None, :]]


def _clip_index(i: np.ndarray, n: int) -> np.ndarray:
    """``np.clip(i, 0, n - 1)`` of an int array (the same, without np.clip's overhead)."""
    return np.minimum(np.maximum(i, 0), n - 1)


def check_image(image: np.ndarray) -> np.ndarray:
    """Validate a camera image: 2-D ``uint8`` or ``uint16``, non-empty.

    Raises
    ------
    DetectionInputError
        Naming what is wrong: not an array, wrong number of dimensions (a
        colour image), wrong dtype (float, bool, signed), or no pixels.
    """
    if not isinstance(image, np.ndarray):
        raise DetectionInputError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 2:
        hint = " (a colour image? convert it to grey first)" if image.ndim == 3 else ""
        raise DetectionInputError(
            f"image must be 2-D (rows, columns), got shape {image.shape}{hint}")
    if image.dtype not in (np.uint8, np.uint16):
        raise DetectionInputError(
            f"image dtype must be uint8 or uint16, got {image.dtype}")
    if image.size == 0:
        raise DetectionInputError(f"image is empty (shape {image.shape})")
    return image
