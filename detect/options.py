"""The settings of a detection run, as one option dataclass.

:class:`DetectOptions` holds what :func:`detect.detect_markers` and
:func:`detect.batch.detect_take` take besides the image: the estimator, the
threshold and the region rules. The run config's ``[detect]`` table is
generated from it.

>>> opts = DetectOptions(estimator="gaussian", threshold=40.0)
>>> opts.kwargs()["threshold"], opts.kwargs()["max_area"], DetectOptions().threshold
(40.0, None, 'noise')
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from detect.regions import DEFAULT_MAX_BLOBS, DEFAULT_MIN_AREA_PX
from detect.threshold import DEFAULT_THRESHOLD
from mocap.options import OptionError, option, validate

__all__ = ["DetectOptions"]


@dataclass(frozen=True)
class DetectOptions:
    """Settings of :func:`detect.detect_markers` (each field's help and range in its metadata).

    Raises
    ------
    mocap.options.OptionError
        For an unknown estimator or threshold method, or a value out of range.
    """

    estimator: str = option("grey_com_bg", "centre estimator (one of detect.ESTIMATORS)")
    threshold: str | float = option(DEFAULT_THRESHOLD, "threshold: 'noise' (background + k noise per "
                                    "tile), 'iterative' (the study's), 'otsu', or a fixed value in DN")
    connectivity: int = option(8, "pixel neighbourhood of a region: 4, 6 or 8", choices=(4, 6, 8))
    min_area_px: int = option(DEFAULT_MIN_AREA_PX, "smallest blob kept, pixels (1 keeps "
                              "single-pixel blobs: hot pixels)", ge=1)
    max_area_px: int = option(0, "largest blob kept, pixels; 0 = no limit", ge=0)
    max_blobs: int = option(DEFAULT_MAX_BLOBS, "blobs an image may have; past it the image gives none "
                            "and a warning (a flooded or dark frame)", ge=1)

    def __post_init__(self) -> None:
        validate(self)
        from detect.centres import ESTIMATORS
        from detect.threshold import THRESHOLDS

        if self.estimator not in ESTIMATORS:
            raise OptionError("estimator", f"must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        methods = [t for t in THRESHOLDS if t != "fixed"]
        if isinstance(self.threshold, str) and self.threshold not in methods:
            raise OptionError("threshold", f"must be one of {', '.join(methods)} or a number of DN, "
                              f"got {self.threshold!r}")
        if not isinstance(self.threshold, str) and not 0 <= self.threshold <= 65535:
            raise OptionError("threshold", f"must be a number of DN in [0, 65535], got {self.threshold!r} "
                              "(an image's own range is checked when it is detected)")

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`detect.detect_markers` and :func:`detect.batch.detect_take`."""
        return {"estimator": self.estimator, "threshold": self.threshold,
                "connectivity": self.connectivity, "min_area": self.min_area_px,
                "max_area": self.max_area_px or None, "max_blobs": self.max_blobs}
