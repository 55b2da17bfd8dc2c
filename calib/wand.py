"""The calibration wand: its geometry, its observations in a take, and their coverage.

The wand is a rigid bar with markers at known offsets along it: the study's
4-marker bar (0, 1/3, 2/3, 1 of its length, symmetric, so one image does not
tell its direction) or a 3-marker wand with unequal spacing (orders itself).
Finding it in each image is :mod:`detect.pattern`'s job; this module turns a
take's detections into the ``(n_cams, n_frames, n_markers, 2)`` observations
the calibration takes, and says how well they cover each camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from mocap.errors import MocapError

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["Coverage", "Wand", "WandError", "coverage", "wand_observations"]


class WandError(MocapError):
    """The wand's geometry or observations are invalid."""


@dataclass(frozen=True)
class Wand:
    """A calibration wand: markers at fixed offsets along a straight bar.

    Parameters
    ----------
    offsets_m : (n_markers,) float
        Marker positions along the wand, metres, strictly increasing.
    name : str
        For reports.

    Raises
    ------
    WandError
        For fewer than 3 markers, non-finite or non-increasing offsets.

    Examples
    --------
    >>> Wand((0.0, 0.15, 0.5)).symmetric
    False
    >>> Wand((0.0, 1 / 3, 2 / 3, 1.0)).length_m
    1.0
    """

    offsets_m: tuple[float, ...]
    name: str = "wand"

    def __post_init__(self) -> None:
        try:
            off = np.asarray(self.offsets_m, dtype=np.float64)
        except (TypeError, ValueError):
            raise WandError(f"wand offsets must be numbers, got {self.offsets_m!r}") from None
        if off.ndim != 1 or len(off) < 3:
            raise WandError(f"a wand needs at least 3 markers (offsets), got {self.offsets_m!r}")
        if not np.all(np.isfinite(off)) or not np.all(np.diff(off) > 0):
            raise WandError(f"wand offsets must be finite and strictly increasing, got {off.tolist()}")
        object.__setattr__(self, "offsets_m", tuple(float(v) for v in off))

    @classmethod
    def of(cls, wand: "Wand | Sequence[float] | np.ndarray") -> "Wand":
        """A :class:`Wand` from itself or from its offsets."""
        return wand if isinstance(wand, Wand) else cls(tuple(np.asarray(wand, dtype=float).ravel()))

    @property
    def offsets(self) -> np.ndarray:
        """(n_markers,) float, metres."""
        return np.asarray(self.offsets_m)

    @property
    def n_markers(self) -> int:
        """Markers on the wand."""
        return len(self.offsets_m)

    @property
    def length_m(self) -> float:
        """Distance between the end markers, metres."""
        return self.offsets_m[-1] - self.offsets_m[0]

    @property
    def symmetric(self) -> bool:
        """Whether the wand looks the same from both ends (one image cannot order it)."""
        from calib.initialise import is_symmetric

        return is_symmetric(self.offsets)


def wand_observations(detections: pd.DataFrame, wand: Wand, cameras: Sequence[str] | None = None,
                      frames: Sequence[int] | None = None, **options):
    """The wand's markers in every image of a detections table.

    Parameters
    ----------
    detections : pandas.DataFrame
        Detections (columns ``frame``, ``camera``, ``x``, ``y``, px).
    wand : Wand
    cameras, frames : sequence, optional
        Order and subset of the result's axes (default: as in the table).
    **options
        Tolerances of :func:`detect.pattern.bar_candidates`.

    Returns
    -------
    observations : (n_cams, n_frames, n_markers, 2) float
        Marker centres, px, in offset order (for a symmetric wand the order
        of each view is canonical, not known); NaN where the wand was not
        found or the image was ambiguous.
    counts : pandas.DataFrame
        Per camera: images ``found``, ``ambiguous`` (dropped), ``none``.
    frames : (n_frames,) int
        Frame numbers of the second axis.
    """
    from detect.pattern_batch import find_bar_in_detections

    found = find_bar_in_detections(detections, wand.offsets, cameras=cameras, frames=frames,
                                   **options)
    return found.xy, found.counts, np.asarray(found.frames)


@dataclass(frozen=True, eq=False)
class Coverage:
    """How well the wand observations cover the cameras.

    Attributes
    ----------
    cameras : tuple of str
    frames_whole : (n_cams,) int
        Frames where the camera sees every marker of the wand.
    frames_partial : (n_cams,) int
        Frames where it sees some but not all.
    pairs : (n_cams, n_cams) int
        Frames where both cameras see the whole wand (diagonal: the camera's own).
    area_fraction : (n_cams,) float
        Fraction of the cells of a ``grid`` over the image that hold at least
        one observed marker.
    grid : (int, int)
        Cells across and down.
    occupancy : (n_cams, grid_rows, grid_cols) int
        Observed markers per cell.
    sizes : tuple of (int, int)
        Image ``(width, height)`` of each camera, px.
    """

    cameras: tuple[str, ...]
    frames_whole: np.ndarray
    frames_partial: np.ndarray
    pairs: np.ndarray
    area_fraction: np.ndarray
    grid: tuple[int, int]
    occupancy: np.ndarray
    sizes: tuple[tuple[int, int], ...] = ()

    def table(self) -> pd.DataFrame:
        """Per-camera summary: whole and partial frames, best partner, area covered (%)."""
        import pandas as pd

        p = self.pairs.copy()
        np.fill_diagonal(p, -1)
        best = p.argmax(axis=1) if len(self.cameras) > 1 else np.zeros(len(self.cameras), int)
        return pd.DataFrame({
            "whole_frames": self.frames_whole, "partial_frames": self.frames_partial,
            "best_pair": [f"{self.cameras[j]} ({p[i, j]})" for i, j in enumerate(best)],
            "area_covered_pct": 100 * self.area_fraction,
        }, index=pd.Index(self.cameras, name="camera"))


def coverage(observations: np.ndarray, sizes: Sequence[tuple[int, int]], cameras: Sequence[str],
             grid: tuple[int, int] = (8, 8)) -> Coverage:
    """Usable frames per camera and per pair, and the image area the wand covered.

    Parameters
    ----------
    observations : (n_cams, n_frames, n_markers, 2) float, px, NaN = unseen.
    sizes : sequence of (width, height), px, one per camera.
    cameras : sequence of str, camera names.
    grid : (int, int)
        Cells across and down the image.

    Returns
    -------
    Coverage
    """
    obs = np.asarray(observations, dtype=np.float64)
    if obs.ndim != 4 or obs.shape[-1] != 2 or len(sizes) != obs.shape[0] or len(cameras) != len(sizes):
        raise WandError(f"coverage: observations must be (n_cams, n_frames, n_markers, 2) with one "
                        f"size and name per camera, got {obs.shape}, {len(sizes)} sizes, "
                        f"{len(cameras)} names")
    seen = np.all(np.isfinite(obs), axis=-1)
    whole = seen.all(axis=2)
    partial = seen.any(axis=2) & ~whole
    wi = whole.astype(np.int64)
    gx, gy = grid
    occ = np.zeros((obs.shape[0], gy, gx), dtype=np.int64)
    for i, (w, h) in enumerate(sizes):
        p = obs[i][seen[i]]
        cx = np.clip((p[:, 0] + 0.5) / w * gx, 0, gx - 1).astype(np.int64)
        cy = np.clip((p[:, 1] + 0.5) / h * gy, 0, gy - 1).astype(np.int64)
        np.add.at(occ[i], (cy, cx), 1)
    return Coverage(cameras=tuple(cameras), frames_whole=whole.sum(axis=1),
                    frames_partial=partial.sum(axis=1), pairs=wi @ wi.T,
                    area_fraction=(occ > 0).mean(axis=(1, 2)), grid=(gx, gy), occupancy=occ,
                    sizes=tuple((int(w), int(h)) for w, h in sizes))
