"""Marker detection: threshold, regions, and the centre estimators of the study and beyond.

>>> from detect import detect_markers, ESTIMATORS
"""

from detect import centroid as _centroid  # noqa: F401  (registers the estimators)
from detect import circle as _circle  # noqa: F401
from detect import ellipse as _ellipse  # noqa: F401
from detect import model_fit as _model_fit  # noqa: F401
from detect import occlusion as _occlusion  # noqa: F401
from detect.centres import ESTIMATORS, Centres, get_estimator, register
from detect.core import DETECTION_COLUMNS, detect_blobs, detect_markers, detections_table
from detect.errors import DetectionInputError
from detect.regions import Blobs, Patches, find_blobs
from detect.threshold import DEFAULT_THRESHOLD, THRESHOLDS, Threshold, compute_threshold

__all__ = [
    "DEFAULT_THRESHOLD",
    "DETECTION_COLUMNS",
    "ESTIMATORS",
    "Blobs",
    "Centres",
    "DetectionInputError",
    "Patches",
    "THRESHOLDS",
    "Threshold",
    "compute_threshold",
    "detect_blobs",
    "detect_markers",
    "detections_table",
    "find_blobs",
    "get_estimator",
    "register",
]
