"""What the motion-file readers and writers share: the C3D sample words and the export error.

:mod:`mocap.motion_files` (whole takes, readers) and :mod:`mocap.motion_writers` (chunk by
chunk) both need them; they live here so that neither imports the other's internals.
"""

from __future__ import annotations

import logging

import numpy as np

from mocap.trajectories import MarkerDataError

__all__ = ["C3D_SCALE", "ExportError"]

log = logging.getLogger("mocap.motion_files")

C3D_SCALE = -0.01
"""POINT:SCALE of the C3D files written: negative = float format; |SCALE| is the residual step, mm."""
_MIN_RESIDUAL_MM = abs(C3D_SCALE)


class ExportError(MarkerDataError):
    """Data that cannot be written to a motion file, or a motion file that cannot be read back."""


def _check_labels(names: tuple[str, ...], what: str) -> None:
    bad = [n for n in names if not n or any(c in n for c in "\t\n\r")]
    if bad:
        raise ExportError(f"{what}: labels must be non-empty without tabs or newlines, got {bad[:5]}")
    if len(set(names)) != len(names):
        raise ExportError(f"{what}: labels repeat: {sorted(n for n in set(names) if names.count(n) > 1)}")


_C3D_CAMERA_BITS = 7  # bits 8-14 of the fourth word: cameras 1-7


def _point_words(res_mm: np.ndarray, filled: np.ndarray, missing: np.ndarray,
                 camera_mask: np.ndarray | None) -> np.ndarray:
    """The C3D fourth word of every sample, (n_frames, n_markers) int32.

    ``res_mm`` (F, M) float residuals of the measured samples, mm (clipped
    to one step .. 255 steps); ``filled``, ``missing`` (F, M) bool;
    ``camera_mask`` (F, M, n_cams) bool or None (no camera bits).
    """
    steps = np.clip(np.round(res_mm / _MIN_RESIDUAL_MM), 1, 255).astype(np.int32)
    if camera_mask is not None:
        k = min(camera_mask.shape[2], _C3D_CAMERA_BITS)
        bits = (camera_mask[..., :k].astype(np.int32) << np.arange(k, dtype=np.int32)).sum(axis=2)
        steps |= bits.astype(np.int32) << 8
    words = np.where(filled, 0, steps).astype(np.int32)
    words[missing] = -1
    return words


def _check_camera_mask(camera_mask, n_frames: int, n_markers: int) -> np.ndarray | None:
    if camera_mask is None:
        return None
    mask = np.asarray(camera_mask)
    if mask.ndim != 3 or mask.shape[:2] != (n_frames, n_markers) or mask.dtype.kind != "b":
        raise ExportError(f"camera_mask must be a ({n_frames}, {n_markers}, n_cams) bool array, "
                          f"got {mask.shape} {mask.dtype}")
    if mask.shape[2] > _C3D_CAMERA_BITS and mask[..., _C3D_CAMERA_BITS:].any():
        log.warning("C3D: the camera mask has bits for %d cameras only; cameras %d.. of %d are not recorded",
                    _C3D_CAMERA_BITS, _C3D_CAMERA_BITS + 1, mask.shape[2])
    return mask


