"""``ReconstructOptions``: the settings of :func:`triangulate.reconstruct`, each validated.

Each field carries its help text and valid range (:func:`mocap.options.option`);
a value out of range raises :class:`mocap.options.OptionError` naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap.options import OptionError, option, validate

__all__ = ["DEFAULT_OPTIONS", "ReconstructOptions"]

@dataclass(frozen=True)
class ReconstructOptions:
    """Settings of :func:`reconstruct` (each field's help and valid range in its metadata).

    Raises
    ------
    mocap.options.OptionError
        For a value out of range (naming the field).
    """

    tol_px: float = option(2.0, "epipolar and reprojection tolerance of the search, pixels", gt=0.0)
    min_views: int = option(2, "fewest views of a point (2 adds the lone epipolar pairs)", ge=2)
    min_support: int = option(3, "fewest views of a point found by the verified search", ge=2)
    pair_tol_px: float = option(0.5, "epipolar tolerance of a two-view point, pixels (chance pairs are "
                                "common): the most, and the tolerance where the noise is not measured",
                                gt=0.0)
    pair_tol_sigma: float = option(3.0, "epipolar tolerance of a two-view point in the measured noise: "
                                   "this many sigmas of a pair's epipolar distance, at most pair_tol_px "
                                   "(a wider one makes pairs of close markers ambiguous; 0: pair_tol_px "
                                   "always)", ge=0.0)
    min_angle_deg: float = option(2.0, "smallest angle between a seed pair's rays, degrees", gt=0.0, lt=90.0)
    robust_px: float = option(0.0, "the first triangulation drops views off by more, pixels (0: tol_px; "
                              "the views are then judged in the measured noise)", ge=0.0)
    robust_sigma: float = option(3.5, "views off by more than this many of their sigma (the measured "
                                 "noise) are dropped, the worst first, down to 2 views (0: off)", ge=0.0)
    refine: bool = option(True, "Gauss-Newton refinement of the final points")
    sigma_px: float = option(0.0, "2D noise per coordinate of detections without sigma_px, pixels (0: "
                             "measured from the take's residuals)", ge=0.0)
    measure_noise: bool = option(True, "measure the detections' sigma_px against the residuals' scatter "
                                 "and judge the views in the measured noise")
    noise_scale: tuple[float, ...] | None = option(None, "the 2D noise scale of each rig camera (a "
                                                   "NoiseEstimate's scale, measured on a sample of the "
                                                   "take) used instead of measuring it per call",
                                                   config=False)
    sigma_floor_px: float = option(0.02, "added in quadrature to the detections' own sigma_px (model "
                                   "and calibration errors), pixels", ge=0.0)
    weight_by_sigma: bool = option(True, "weight the views by the detections' sigma_px column")
    marker_radius_m: float | None = option(None, "correct the sphere image's eccentricity for markers "
                                           "of this radius, metres (None: no correction)", gt=0.0,
                                           config=False)
    max_rounds: int = option(20, "rounds of the greedy choice per frame", ge=1)
    unambiguous_pairs: bool = option(True, "keep a two-view point only if neither view has another blob "
                                     "within pair_tol_px of the other view's epipolar line (a blob "
                                     "another point explains does not count)")
    rank_pairs: str = option("auto", "two-view candidates competing for a blob: the mutually best pairs "
                             "are kept (on), or only pairs without a rival (off); auto: on where "
                             "the pairs' tolerance is at least one sigma of their epipolar distance",
                             choices=("auto", "on", "off"))
    pair_max_hidden: int = option(99, "a point of two views is dropped when more cameras than this have "
                                  "it in their image but saw no blob of it (chance pairs of stray blobs; "
                                  "off by default: it drops markers the body hides from the others)", ge=0)
    pair_support_m: float = option(0.25, "a point of two views is dropped when the frame before or after "
                                   "has points but none within this distance, metres (a chance pair of "
                                   "stray blobs lasts one frame, a marker does not; 0: off)", ge=0.0)
    volume: bool = option(True, "drop points outside the capture volume: seen in the image of fewer "
                          "than 2 cameras, below the floor (floor rule), outside the box")
    floor: str = option("auto", "floor rule of the volume: drop points more than floor_margin_m below "
                        "z = 0 (auto: when the rig's metadata has a floor calibration)",
                        choices=("auto", "on", "off"))
    floor_margin_m: float = option(0.1, "how far below the floor a point may lie, metres", ge=0.0)
    box_min_m: tuple[float, ...] | None = option(None, "lowest corner (x, y, z) of a box points must lie "
                                                 "in, world metres (None: no box)", config=False)
    box_max_m: tuple[float, ...] | None = option(None, "highest corner (x, y, z) of that box, world "
                                                 "metres", config=False)

    def __post_init__(self) -> None:
        validate(self)
        if self.min_support < self.min_views:
            raise OptionError("min_support", f"must be at least min_views ({self.min_views}), "
                              f"got {self.min_support}")
        _check_box(self.box_min_m, self.box_max_m)
        if self.noise_scale is not None and not all(np.isfinite(v) and v > 0 for v in self.noise_scale):
            raise OptionError("noise_scale", f"must be positive finite numbers, got {self.noise_scale}")


def _check_box(lo, hi) -> None:
    """Refuse a box given by one corner only, without 3 finite numbers a corner, or with min > max."""
    if (lo is None) != (hi is None):
        key = "box_max_m" if hi is None else "box_min_m"
        raise OptionError(key, f"must be given with {'box_min_m' if hi is None else 'box_max_m'} "
                          f"(a box needs both corners), got None")
    if lo is None:
        return
    for key, v in (("box_min_m", lo), ("box_max_m", hi)):
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.shape != (3,) or not np.isfinite(arr).all():
            raise OptionError(key, f"must be 3 finite numbers (x, y, z), metres, got {v!r}")
    bad = [ax for ax, a, b in zip("xyz", lo, hi) if not float(a) < float(b)]
    if bad:
        raise OptionError("box_min_m", f"must be below box_max_m on every axis, but on {', '.join(bad)} "
                          f"box_min_m {tuple(lo)} >= box_max_m {tuple(hi)}")


DEFAULT_OPTIONS = ReconstructOptions()
"""The default options, validated once (a frame's call should not pay for it)."""
