"""``detect_markers``: threshold, regions, centres; one image in, a detections table out."""

from __future__ import annotations

import numpy as np
import pandas as pd

from detect.centres import Centres, get_estimator
from detect.regions import DEFAULT_MAX_BLOBS, DEFAULT_MIN_AREA_PX, Blobs, find_blobs
from detect.threshold import DEFAULT_THRESHOLD, Threshold, check_image, compute_threshold

__all__ = ["DEFAULT_THRESHOLD", "DETECTION_COLUMNS", "detect_blobs", "detect_markers",
           "detections_table", "empty_detections"]

DETECTION_COLUMNS = ["frame", "camera", "x", "y", "area", "peak", "occluded", "x_alt", "y_alt",
                     "sigma_px", "border", "merged", "threshold", "blob_id"]
"""Columns of a detections table (docs/conventions.md): ``frame``, ``camera``, the centre
``x``, ``y`` (px), ``area`` (px), ``peak`` (DN), ``occluded`` with the alternative centre
``x_alt``, ``y_alt`` (px, NaN unless occluded), ``sigma_px`` (the estimator's own
uncertainty, px), ``border`` (the blob touches the image edge), ``merged`` (looks like two
markers), ``threshold`` (DN) and ``blob_id`` (the blob's id: unique in a take's table, the
blob's index in its image for one image's table)."""

_COLUMN_INDEX = pd.Index(DETECTION_COLUMNS)  # built once: an Index costs more than the table

_DTYPES = {"frame": "int64", "camera": "object", "x": "float64", "y": "float64", "area": "int64",
           "peak": "float64", "occluded": "bool", "x_alt": "float64", "y_alt": "float64",
           "sigma_px": "float64", "border": "bool", "merged": "bool", "threshold": "float64",
           "blob_id": "int64"}


def detect_blobs(image: np.ndarray, threshold: str | float | Threshold = DEFAULT_THRESHOLD,
                 connectivity: int = 8, min_area: int = DEFAULT_MIN_AREA_PX,
                 max_area: int | None = None,
                 labeller: str = "sparse", max_blobs: int | None = DEFAULT_MAX_BLOBS,
                 where: str = "") -> Blobs:
    """Threshold an image and group its bright pixels into blobs (see :func:`detect_markers`).

    ``where`` names the image (frame, camera) in the warning of ``max_blobs``.
    """
    check_image(image)
    thr = threshold if isinstance(threshold, Threshold) else compute_threshold(image, threshold)
    return find_blobs(image, thr, connectivity, min_area, max_area, labeller, max_blobs, where)


# Positions in DETECTION_COLUMNS of each dtype's columns, for building the table by blocks.
_FLOAT_AT = np.array([2, 3, 5, 7, 8, 9, 12])   # x, y, peak, x_alt, y_alt, sigma_px, threshold
_INT_AT = np.array([0, 4, 13])                  # frame, area, blob_id
_BOOL_AT = np.array([6, 10, 11])                # occluded, border, merged
_OBJECT_AT = np.array([1])                      # camera


def _table_by_blocks(blobs: Blobs, centres: Centres, frame: int, camera: str) -> pd.DataFrame:
    """The table built from one 2-D block per dtype (pandas >= 3: half the cost of arrays)."""
    from pandas.api.internals import create_dataframe_from_blocks

    n = blobs.n
    floats = np.empty((7, n))
    floats[0], floats[1], floats[2] = centres.x, centres.y, blobs.peak
    floats[3], floats[4], floats[5] = centres.x_alt, centres.y_alt, centres.sigma
    floats[6] = blobs.level
    ints = np.empty((3, n), np.int64)
    ints[0], ints[1], ints[2] = frame, blobs.area, np.arange(n)
    bools = np.empty((3, n), bool)
    bools[0], bools[1], bools[2] = centres.occluded, blobs.border, blobs.merged
    objects = np.full((1, n), camera, dtype=object)
    return create_dataframe_from_blocks(
        [(floats, _FLOAT_AT), (ints, _INT_AT), (bools, _BOOL_AT), (objects, _OBJECT_AT)],
        index=pd.RangeIndex(n), columns=_COLUMN_INDEX)


def detections_table(blobs: Blobs, centres: Centres, frame: int = 0,
                     camera: str = "") -> pd.DataFrame:
    """The detections table of one image from its blobs and their centres."""
    try:
        return _table_by_blocks(blobs, centres, frame, camera)
    except (ImportError, AttributeError, TypeError):  # a pandas before 3.0: by arrays
        pass
    n = blobs.n
    cols = {
        "frame": np.full(n, frame, np.int64), "camera": np.full(n, camera, dtype=object),
        "x": centres.x, "y": centres.y, "area": blobs.area,
        "peak": blobs.peak, "occluded": centres.occluded,
        "x_alt": centres.x_alt, "y_alt": centres.y_alt, "sigma_px": centres.sigma,
        "border": blobs.border, "merged": blobs.merged,
        "threshold": blobs.level, "blob_id": np.arange(n),
    }
    arrays = [np.asarray(v, dtype=_DTYPES[k]) for k, v in cols.items()]
    # Typed arrays straight in (DataFrame.astype would cost ten times more); pandas'
    # _from_arrays skips the dict constructor's checks, which take half the time.
    try:
        return pd.DataFrame._from_arrays(arrays, columns=_COLUMN_INDEX,
                                         index=pd.RangeIndex(n), verify_integrity=False)
    except (AttributeError, TypeError):  # a pandas without it
        return pd.DataFrame(dict(zip(DETECTION_COLUMNS, arrays)), copy=False)


def empty_detections() -> pd.DataFrame:
    """A detections table with no rows, the columns and dtypes of :data:`DETECTION_COLUMNS`."""
    return pd.DataFrame({c: np.zeros(0, dtype=_DTYPES[c]) for c in DETECTION_COLUMNS})


def detect_markers(image: np.ndarray, estimator: str = "grey_com",
                   threshold: str | float | Threshold = DEFAULT_THRESHOLD, *, connectivity: int = 8,
                   min_area: int = DEFAULT_MIN_AREA_PX, max_area: int | None = None,
                   labeller: str = "sparse",
                   max_blobs: int | None = DEFAULT_MAX_BLOBS, frame: int = 0, camera: str = "",
                   **options) -> pd.DataFrame:
    """Find every marker in an infrared camera image and locate its centre.

    Parameters
    ----------
    image : (H, W) uint8 or uint16
        One camera image, ``image[row, column]``.
    estimator : str
        A name in ``detect.ESTIMATORS``.
    threshold : {"noise", "iterative", "otsu"}, float or Threshold
        How to choose the threshold (see :mod:`detect.threshold`; default
        ``"noise"``, a level per tile from the background and its noise), a fixed
        value in DN (``0 <= value <`` the dtype's largest; pixels strictly
        above it are marker pixels), or a :class:`Threshold` computed before
        (e.g. ``compute_threshold(image, "noise", false_alarms=0.1)``). The
        level that applied to each blob is in the ``threshold`` column.
    connectivity : {4, 6, 8}
        Pixel neighbourhood of the regions (6: the study's left-skewed one).
    min_area, max_area : int
        Blobs of fewer or more pixels are dropped (default ``min_area``: 2,
        :data:`detect.regions.DEFAULT_MIN_AREA_PX`: one pixel is no marker).
    labeller : {"sparse", "opencv", "scipy"}
        Region labelling implementation (same result).
    max_blobs : int or None
        With more blobs than this (after ``min_area`` and ``max_area``) the
        frame gives an empty table and a logged warning naming the frame,
        the camera and the count (see :func:`detect.regions.find_blobs`).
        None: no limit.
    frame : int
        Written to the ``frame`` column.
    camera : str
        Written to the ``camera`` column.
    **options
        Passed to the estimator (for example ``expected_radius_px``).

    Returns
    -------
    pandas.DataFrame
        One row per blob, columns :data:`DETECTION_COLUMNS`, ``x`` = column
        and ``y`` = row in px with (0, 0) the centre of the top-left pixel. A
        frame with no blob gives an empty table with these columns.

    Raises
    ------
    DetectionInputError
        For an image that is not 2-D uint8/uint16 (a colour, float or bool
        image), an unknown estimator or threshold method, a fixed threshold
        out of range, or bad options.

    Examples
    --------
    >>> img = np.zeros((40, 40), np.uint8)
    >>> img[10:13, 20:23] = 200
    >>> detect_markers(img)[["x", "y", "area"]].to_numpy().tolist()
    [[21.0, 11.0, 9.0]]
    """
    fn = get_estimator(estimator)
    blobs = detect_blobs(image, threshold, connectivity, min_area, max_area, labeller, max_blobs,
                         where=f"frame {frame}, camera {camera!r}" if camera else f"frame {frame}")
    centres = fn(blobs, **options) if blobs.n else Centres.empty()
    return detections_table(blobs, centres, frame, camera)
