"""``reconstruct``: unlabelled blobs of 8 views -> 3D points, which blob is which marker.

The detections table is read once (its columns as arrays), every centre is
undistorted in one call, and the blobs of every frame are matched across the
views by :func:`triangulate.matching.match_frames` (one call of the compiled
kernel for all frames: epipolar seeds verified in the other views, each blob
used once, ghosts suppressed). The points of three or more views and every
two-view candidate are then solved together, for all frames at once: the
occlusion hypotheses of every point are resolved by its other views
(:mod:`triangulate.hypotheses`), the point is triangulated robustly and the
2D noise measured from the residuals (:mod:`triangulate.noise`). The
two-view points are chosen among the candidates within ``pair_tol_sigma`` of
that noise (at most ``pair_tol_px``): the mutually best pairs, ranked
jointly by their epipolar distance (only the lone pairs where that band is
narrower than the noise, ``rank_pairs``). Then optionally the sphere's
perspective eccentricity is corrected (:mod:`triangulate.eccentricity`),
ghosts are dropped (:mod:`triangulate.ghosts`: duplicated rows, ambiguous
two-view points (another blob on an epipolar line that no point of 3+ views
or other pair explains), two-view points hidden in more than
``pair_max_hidden`` cameras or without a point near them in a neighbouring
frame, points outside the capture volume, the floor rule and the box), and
the points and observations tables are built one block per dtype.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields, replace

import numpy as np
import pandas as pd

from calib import Rig
from mocap.options import OptionError, option, validate
from triangulate.ghosts import (
    ambiguous_pairs,
    duplicate_rows,
    has_floor,
    in_view,
    outside_volume,
    unsupported_pairs,
)
from triangulate.hypotheses import choose_hypotheses
from triangulate.linear import triangulate_full
from triangulate.matching import _changes, best_candidates, lone_candidates, match_frame, match_frames
from triangulate.noise import (
    FALLBACK_SIGMA_PX,
    NoiseEstimate,
    drop_inconsistent_views,
    first_pass,
    inconsistent_pairs,
)
from triangulate.views import TriangulationInputError, rig_arrays, undistort_rows

__all__ = ["OBSERVATION_COLUMNS", "POINT_COLUMNS", "Reconstruction", "ReconstructOptions", "blob_ids",
           "blob_rows", "match_frame", "observed_pixels", "reconstruct"]

log = logging.getLogger(__name__)

POINT_COLUMNS = ["frame", "point", "x", "y", "z", "n_cams", "rms_px"]
"""The 3D points table (docs/conventions.md): one row per point, metres."""

OBSERVATION_COLUMNS = ["frame", "point", "camera", "blob_id", "used_alt", "x_px", "y_px", "residual_px"]
"""The observations table: one row per view a point used (docs/conventions.md).

``frame``, ``point`` name the point (as in :data:`POINT_COLUMNS`); ``camera`` the
view; ``blob_id`` the detection (the ``blob_id`` column of the detections
table); ``used_alt`` whether its alternative centre (``x_alt``, ``y_alt``) was
the one used; ``x_px``, ``y_px`` the observed pixel used (distorted px);
``residual_px`` the distance of the point's reprojection from it."""

_REQUIRED = ("frame", "camera", "x", "y")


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


_DEFAULT_OPTIONS = ReconstructOptions()  # validated once: a frame's call should not pay for it


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """What :func:`reconstruct` found.

    Attributes
    ----------
    points : DataFrame
        One row per point, columns :data:`POINT_COLUMNS`, sorted by frame.
    observations : DataFrame
        One row per view a point used, columns :data:`OBSERVATION_COLUMNS`,
        sorted by frame, point, then camera in rig order.
    frames : (F,) int ndarray
        Every frame of the input, with or without points.
    unused_blobs : int
        Blobs with a finite centre that no point used.
    noise : NoiseEstimate or None
        The 2D noise measured from the residuals and used to judge the views
        (None when no point was triangulated).
    """

    points: pd.DataFrame
    observations: pd.DataFrame
    frames: np.ndarray
    unused_blobs: int
    noise: NoiseEstimate | None = None

    def __len__(self) -> int:
        return len(self.points)

    def view_matrix(self, cameras: list[str] | tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The views of every point as matrices, point by point in ``points`` order.

        Parameters
        ----------
        cameras : sequence of str
            The columns' cameras (the rig's names).

        Returns
        -------
        blob_id : (n_points, n_cams) int64 ndarray
            The blob each point used in each camera, -1 none.
        used_alt : (n_points, n_cams) bool ndarray
            Whether the blob's alternative centre was used.
        """
        n = len(self.points)
        ids = np.full((n, len(cameras)), -1, np.int64)
        alt = np.zeros((n, len(cameras)), bool)
        obs = self.observations
        if not len(obs):
            return ids, alt
        key = pd.MultiIndex.from_arrays([self.points["frame"].to_numpy(np.int64),
                                         self.points["point"].to_numpy(np.int64)])
        p = key.get_indexer(pd.MultiIndex.from_arrays([obs["frame"].to_numpy(np.int64),
                                                       obs["point"].to_numpy(np.int64)]))
        c = pd.Index(list(cameras)).get_indexer(obs["camera"].to_numpy(object))
        ok = (p >= 0) & (c >= 0)
        ids[p[ok], c[ok]] = obs["blob_id"].to_numpy(np.int64)[ok]
        alt[p[ok], c[ok]] = obs["used_alt"].to_numpy(bool)[ok]
        return ids, alt


def blob_ids(detections: pd.DataFrame) -> np.ndarray:
    """The ``blob_id`` of each row of a detections table, (n,) int64.

    A table without the column (one made by hand) takes its row positions
    as ids.

    Raises
    ------
    TriangulationInputError
        If the ids are not integers or not unique.
    """
    if "blob_id" not in detections.columns:
        return np.arange(len(detections), dtype=np.int64)
    ids = detections["blob_id"].to_numpy()
    if ids.dtype.kind not in "iu":
        raise TriangulationInputError(f"detections' blob_id column must be integers, got {ids.dtype}")
    ids = ids.astype(np.int64, copy=False)
    if len(ids) > 1:
        srt = np.sort(ids)
        dup = srt[1:][srt[1:] == srt[:-1]]
        if len(dup):
            raise TriangulationInputError(
                f"detections' blob_id must be unique, but {len(dup)} are repeated (e.g. {int(dup[0])}): "
                "a table concatenated from several takes? give each take its own ids")
    return ids


def blob_rows(ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row positions of blob ids ``wanted`` (any shape, int) among ``ids`` ((n,) int, unique).

    Raises
    ------
    TriangulationInputError
        If an id of ``wanted`` is not in ``ids``.
    """
    wanted = np.asarray(wanted, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    pos = np.minimum(np.searchsorted(ids[order], wanted), max(len(ids) - 1, 0))
    if wanted.size and (not len(ids) or not np.array_equal(ids[order][pos], wanted)):
        raise TriangulationInputError("observations name blob_id(s) that the detections table does not have")
    return order[pos]


def observed_pixels(detections: pd.DataFrame, blob_id: np.ndarray, used_alt: np.ndarray) -> np.ndarray:
    """The pixel a view observed: its blob's centre, or its alternative centre where chosen.

    Parameters
    ----------
    detections : DataFrame
        ``x``, ``y`` (px), optionally ``x_alt``, ``y_alt``, and ``blob_id``
        (else row positions are the ids, as :func:`blob_ids`).
    blob_id : (n,) int
        The blobs of the views (ids in ``detections``).
    used_alt : (n,) bool
        Whether each view used the alternative centre.

    Returns
    -------
    (n, 2) float64 ndarray
        The observed pixels, distorted px.

    Raises
    ------
    TriangulationInputError
        If a ``blob_id`` is not in ``detections``.
    """
    rows = blob_rows(blob_ids(detections), blob_id)
    xy = detections[["x", "y"]].to_numpy(np.float64)[rows]
    if "x_alt" in detections.columns and np.any(used_alt):
        alt = detections[["x_alt", "y_alt"]].to_numpy(np.float64)[rows]
        xy = np.where(np.asarray(used_alt, bool)[:, None], alt, xy)
    return xy


# ---------------------------------------------------------------------- whole table
def _column(df: pd.DataFrame, name: str, dtype) -> tuple[np.ndarray, bool]:
    """A column as a numpy array of ``dtype``, and whether it was stored so.

    Without building a Series where the column already is such an array
    (a Series costs tens of microseconds, a frame's whole search a few hundred).
    """
    try:
        arr = df._get_column_array(df.columns.get_loc(name))
    except (AttributeError, TypeError, KeyError, ValueError):  # a pandas without it, duplicate names
        arr = None
    if isinstance(arr, np.ndarray) and arr.dtype == dtype and arr.ndim == 1:
        return arr, True
    return df[name].to_numpy(dtype), False


def _camera_index(rig: Rig, detections: pd.DataFrame) -> tuple[np.ndarray, np.ndarray | None]:
    """Rig index of each row's camera, (n,) int, -1 for a name the rig does not have; the names.

    By the table's distinct names (a dictionary look-up each), not a pandas index per row.
    The columns read are the table's own arrays: never written to. The names (an object
    array) are returned only where some camera is unknown (for the message), else None.
    """
    try:
        raw = detections._get_column_array(detections.columns.get_loc("camera"))
    except (AttributeError, TypeError, KeyError, ValueError):
        raw = detections["camera"].to_numpy()
    lut = {n: i for i, n in enumerate(rig.names)}
    if len(raw) <= 4096:  # a frame's table: a look-up per row costs less than a factorisation
        values = raw.tolist() if hasattr(raw, "tolist") else list(raw)
        cam = np.fromiter((lut.get(v, -1) if isinstance(v, str) else -1 for v in values), np.int64,
                          len(values))
    else:
        if isinstance(raw, pd.api.extensions.ExtensionArray):
            codes, uniq = raw.factorize()  # a string column: its own (compiled) factorisation
        else:
            codes, uniq = pd.factorize(np.asarray(raw, dtype=object))  # NaN / None: code -1
        index = np.array([lut.get(u, -1) if isinstance(u, str) else -1 for u in uniq] + [-1], dtype=np.int64)
        cam = index[codes]
    return cam, (np.asarray(raw, dtype=object) if (cam < 0).any() else None)


def _check_detections(rig: Rig, detections: pd.DataFrame):
    """Validate the detections table; returns the camera index (n,) int and the columns used."""
    if not isinstance(detections, pd.DataFrame):
        raise TriangulationInputError(
            f"detections must be a pandas DataFrame, got {type(detections).__name__}")
    names = detections.columns
    missing = [c for c in _REQUIRED if c not in names]
    if missing:
        raise TriangulationInputError(f"detections lack column(s) {missing} (need {list(_REQUIRED)})")
    cam, values = _camera_index(rig, detections)
    if values is not None:
        unknown = sorted(set(map(str, values[cam < 0])))
        raise TriangulationInputError(
            f"detections name camera(s) {unknown} that the rig does not have (rig: {rig.names})")
    try:
        frame, exact = _column(detections, "frame", np.dtype(np.int64))
    except (TypeError, ValueError):
        raise TriangulationInputError("detections' frame column must be integers") from None
    if len(frame) and not exact and not np.array_equal(frame, detections["frame"].to_numpy()):
        raise TriangulationInputError("detections' frame column must be integers")
    cols = {"frame": frame}
    f8 = np.dtype(np.float64)
    for c in ("x", "y", "x_alt", "y_alt", "sigma_px"):
        if c in names:
            cols[c] = _column(detections, c, f8)[0]
            if c != "sigma_px" and np.isinf(cols[c]).any():
                raise TriangulationInputError(f"detections' column {c!r} has infinite values")
    if "occluded" in names:
        occ, exact = _column(detections, "occluded", np.dtype(bool))
        cols["occluded"] = occ if exact else detections["occluded"].to_numpy().astype(bool)
    return cam, cols


def _empty_points() -> pd.DataFrame:
    return pd.DataFrame({"frame": np.zeros(0, np.int64), "point": np.zeros(0, np.int64),
                         "x": np.zeros(0), "y": np.zeros(0), "z": np.zeros(0),
                         "n_cams": np.zeros(0, np.int64), "rms_px": np.zeros(0)})


def _empty_observations() -> pd.DataFrame:
    return pd.DataFrame({"frame": np.zeros(0, np.int64), "point": np.zeros(0, np.int64),
                         "camera": np.zeros(0, object), "blob_id": np.zeros(0, np.int64),
                         "used_alt": np.zeros(0, bool), "x_px": np.zeros(0), "y_px": np.zeros(0),
                         "residual_px": np.zeros(0)})


def reconstruct(rig: Rig, detections: pd.DataFrame, options: ReconstructOptions | None = None,
                **overrides) -> Reconstruction:
    """Reconstruct 3D points from unlabelled detections of one or many frames.

    Parameters
    ----------
    rig : Rig
    detections : DataFrame
        One row per blob: ``frame`` (int), ``camera`` (a rig camera's name),
        ``x``, ``y`` (distorted px), and optionally ``occluded`` (bool) with
        ``x_alt``, ``y_alt`` (the second centre of a blob judged occluded, NaN
        otherwise) and ``sigma_px`` (the centre's standard deviation, px, which
        weights the views), and ``blob_id`` (unique ids, else the row positions
        are the ids): the table of :func:`detect.detect_markers`. Rows with NaN
        ``x`` or ``y`` are not used; the row order does not matter.
    options : ReconstructOptions, optional
    **overrides
        Fields of :class:`ReconstructOptions` (``tol_px=1.5``, ``marker_radius_m=0.007``...).

    Returns
    -------
    Reconstruction
        ``points``: one row per point, ``frame``, ``point`` (0.. within a
        frame), ``x``, ``y``, ``z`` (m), ``n_cams``, ``rms_px``, sorted by
        frame (a frame without points has no rows); ``observations``: one row
        per view a point used (:data:`OBSERVATION_COLUMNS`: its camera,
        ``blob_id``, the centre used and its residual); ``frames``: every frame
        of the input; ``unused_blobs``: the blobs no point used.

    Raises
    ------
    TriangulationInputError
        For a table without the needed columns, a camera name the rig does not
        have, non-integer frames, infinite coordinates, or bad options.

    Examples
    --------
    >>> from datasets.rigs import default_studio
    >>> rig = default_studio()
    >>> X = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.4], [-0.4, 0.1, 0.6]])
    >>> px = rig.project(X)
    >>> det = pd.DataFrame({"frame": 0, "camera": np.repeat(rig.names, 3),
    ...                     "x": px[..., 0].ravel(), "y": px[..., 1].ravel()})
    >>> rec = reconstruct(rig, det.sample(frac=1.0, random_state=1))
    >>> len(rec.points), rec.points["n_cams"].tolist(), len(rec.observations)
    (3, [8, 8, 8], 24)
    """
    opts = options if options is not None else _DEFAULT_OPTIONS
    if overrides:
        names = {f.name for f in fields(ReconstructOptions)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise TriangulationInputError(f"unknown option(s) {bad}; options are {sorted(names)}")
        opts = replace(opts, **overrides)
    if opts.min_views > len(rig):
        raise TriangulationInputError(f"min_views is {opts.min_views} but the rig has {len(rig)} cameras")
    if opts.noise_scale is not None and len(opts.noise_scale) != len(rig):
        raise TriangulationInputError(f"noise_scale has {len(opts.noise_scale)} values but the rig has "
                                      f"{len(rig)} cameras")
    cam, col = _check_detections(rig, detections)
    ids = blob_ids(detections)
    cams = rig_arrays(rig)
    frame = col["frame"]
    frames_all = np.unique(frame)
    det = detections
    x, y = col["x"], col["y"]
    has_alt = "x_alt" in col and "y_alt" in col
    xa = col["x_alt"] if has_alt else np.full(len(det), np.nan)
    ya = col["y_alt"] if has_alt else np.full(len(det), np.nan)
    if "occluded" in col:
        occ = col["occluded"]
        xa = np.where(occ, xa, np.nan)
        ya = np.where(occ, ya, np.nan)
    n_det = len(det)
    nan2 = np.full((1, 2), np.nan)
    px1 = np.concatenate([np.column_stack([x, y]), nan2])  # each row's two centres, px; index -1: NaN
    px2 = np.concatenate([np.column_stack([xa, ya]), nan2])
    ok = np.isfinite(x) & np.isfinite(y)
    dup = duplicate_rows(frame, cam, x, y, ok)
    if dup.any():
        log.warning("reconstruct: %d detection rows repeat another row's frame, camera and centre; "
                    "each is used once", int(dup.sum()))
        ok &= ~dup
    alt = ok & np.isfinite(xa) & np.isfinite(ya)
    r_ok, r_alt = np.flatnonzero(ok), np.flatnonzero(alt)
    # Observations: every usable blob's centre, then the alternative centres.
    o_row = np.concatenate([r_ok, r_alt])
    o_cam, o_frame = cam[o_row], frame[o_row]
    o_nrm = undistort_rows(cams, o_cam, np.concatenate([np.take(px1, r_ok, axis=0),
                                                        np.take(px2, r_alt, axis=0)]))
    n1 = np.full((n_det + 1, 2), np.nan)  # normalised coordinates of each row's two centres
    n2 = np.full((n_det + 1, 2), np.nan)
    n1[r_ok] = o_nrm[:len(r_ok)]
    n2[r_alt] = o_nrm[len(r_ok):]
    fine = np.isfinite(o_nrm[:, 0]) & np.isfinite(o_nrm[:, 1])
    order = np.flatnonzero(fine)
    order = order[np.lexsort((o_cam[order], o_frame[order]))]
    o_row, o_cam, o_frame, o_nrm = o_row[order], o_cam[order], o_frame[order], np.take(o_nrm, order, axis=0)
    bounds = np.append(np.flatnonzero(_changes(o_frame)), len(o_frame)) if len(o_row) else np.zeros(1, int)
    local_blob = _blob_in_frame(o_row, o_frame)
    # Two-view points in the measured noise: the search's points (of 3+ views, which the noise is
    # measured on) and every two-view candidate are solved together; then the lone pairs within
    # the tolerance the noise gives are chosen among the candidates.
    deferred = opts.min_views == 2 and opts.pair_tol_sigma > 0
    if deferred:
        S, pf, cand, cand_e = match_frames(cams, o_cam, o_nrm, local_blob, opts, bounds, min_views=3,
                                           candidates=True)
        n_search = len(S)
        C2 = np.full((len(cand), len(cams.names)), -1, dtype=np.int64)
        rows_c = np.arange(len(cand))
        C2[rows_c, o_cam[cand[:, 0]]] = cand[:, 0]
        C2[rows_c, o_cam[cand[:, 1]]] = cand[:, 1]
        f_cand = np.searchsorted(bounds, cand[:, 0], side="right") - 1
        S, pf = np.concatenate([S, C2]), np.concatenate([pf, f_cand])
        order = np.argsort(pf, kind="stable")
        S, pf = S[order], pf[order]
        is_cand = order >= n_search
    else:
        S, pf = match_frames(cams, o_cam, o_nrm, local_blob, opts, bounds)
    pf = o_frame[bounds[pf]]
    amb_key = (o_frame, o_cam, o_row, o_nrm)
    if opts.unambiguous_pairs and not deferred:
        S, pf = _unambiguous(cams, S, pf, amb_key, opts.pair_tol_px, n_det)
    if not len(S):
        return Reconstruction(_empty_points(), _empty_observations(), frames_all, int(ok.sum()))
    views = (o_row, px1, px2, n1, n2, _detection_sigma(col, n_det, opts))
    part = _solve_rows(rig, cams, S, views, opts, opts.noise_scale)
    if deferred:
        pair_tol, pair_sigma = _pair_tolerance(part, opts, ~is_cand)
        ci = np.flatnonzero(is_cand)  # the candidates' columns, in candidate order
        cand_sorted = cand[order[ci] - n_search]
        cand_es = cand_e[order[ci] - n_search]
        if _rank_pairs(opts, pair_tol, pair_sigma):
            pick = best_candidates(cand_sorted, cand_es, o_row, pair_tol)
        else:
            pick = lone_candidates(cand_sorted, cand_es, o_row, pair_tol)
        low = np.minimum(o_row[cand_sorted[pick, 0]], o_row[cand_sorted[pick, 1]])
        pick = pick[np.lexsort((low, pf[ci[pick]]))]  # as the search orders them: by the lower blob
        cols = np.sort(ci[pick])
        if opts.unambiguous_pairs and len(cols):
            srt = np.sort(S[cols], axis=1)[:, -2:]
            tri0 = part["tri"]
            verified = ~is_cand & tri0.ok & (tri0.n_views >= 3)
            rows_x = np.concatenate([part["blob_rows"][tri0.used & verified[None, :]],
                                     part["blob_rows"][:, cols].ravel()])
            cols = cols[~ambiguous_pairs(cams, *amb_key, srt[:, 0], srt[:, 1], pair_tol,
                                         _explained(o_row, n_det, rows_x))]
        keep_cols = np.flatnonzero(~is_cand)
        if len(cols):
            # each frame's search points, then its pairs by their lower blob
            keep_cols = np.concatenate([keep_cols, ci[pick][np.isin(ci[pick], cols)]])
            keep_cols = keep_cols[np.argsort(pf[keep_cols], kind="stable")]
        log.debug("reconstruct: two-view pairs within %.3g px: %d of %d candidates", pair_tol, len(cols),
                  len(ci))
        part, pf = _take(part, keep_cols), pf[keep_cols]
        if not len(pf):
            return Reconstruction(_empty_points(), _empty_observations(), frames_all, int(ok.sum()))
    blob_rows, use_alt, chosen, tri, sig, noise = (part[k] for k in ("blob_rows", "use_alt", "chosen", "tri",
                                                                      "sigma", "noise"))
    observed = chosen
    if opts.marker_radius_m is not None:
        from triangulate.eccentricity import correct_eccentricity

        corrected = correct_eccentricity(rig, chosen, tri.points, opts.marker_radius_m, _cams=cams)
        chosen = np.where(tri.used[..., None], corrected, np.nan)
        tri = triangulate_full(rig, chosen, refine=opts.refine, sigma_px=sig, _cams=cams, _covariance=False)
    if opts.robust_sigma > 0:
        tri = drop_inconsistent_views(rig, cams, tri, chosen, sig, opts.robust_sigma, opts.refine)
    keep = np.flatnonzero(tri.ok & (tri.n_views >= opts.min_views))
    if opts.robust_sigma > 0 and len(keep):
        keep = keep[~inconsistent_pairs(tri, sig, opts.robust_sigma, keep)]
    if opts.volume and len(keep):
        floor = opts.floor == "on" or (opts.floor == "auto" and has_floor(rig.metadata))
        box = None if opts.box_min_m is None else (np.asarray(opts.box_min_m, np.float64),
                                                   np.asarray(opts.box_max_m, np.float64))
        sizes = np.array([c.size for c in rig.cameras], dtype=np.float64)
        out = outside_volume(cams, sizes, np.take(tri.points, keep, axis=0),
                             floor_margin_m=opts.floor_margin_m if floor else None, box=box,
                             n_views=tri.n_views[keep])
        keep = keep[~out]
    if opts.pair_max_hidden < len(rig) - 2 and len(keep):
        two = keep[tri.n_views[keep] == 2]
        if len(two):
            sizes = np.array([c.size for c in rig.cameras], dtype=np.float64)
            hidden = in_view(cams, sizes, np.take(tri.points, two, axis=0)).sum(axis=0) - 2
            keep = np.setdiff1d(keep, two[hidden > opts.pair_max_hidden])
    if opts.pair_support_m > 0 and len(keep):
        keep = keep[~unsupported_pairs(pf[keep], np.take(tri.points, keep, axis=0), tri.n_views[keep],
                                       opts.pair_support_m)]
    used = tri.used[:, keep]
    pf, X = pf[keep], np.take(tri.points, keep, axis=0)
    point = np.arange(len(pf)) - np.searchsorted(pf, pf)
    # The views used, point by point, cameras in rig order.
    p_used, c_used = np.nonzero(used.T)
    rows = blob_rows[:, keep][c_used, p_used]
    res = tri.residuals_px[:, keep][c_used, p_used]
    xy_used = observed[:, keep][c_used, p_used]
    obs = _observation_table(cams, pf[p_used], point[p_used], c_used, ids[rows],
                             use_alt[:, keep][c_used, p_used], xy_used, np.hypot(res[:, 0], res[:, 1]))
    unused = int(ok.sum()) - len(p_used)
    out = _table(pf, point, X, tri.n_views[keep], tri.rms_px[keep])
    log.info("reconstruct: %d points in %d frames, %d of %d blobs unused", len(out), len(frames_all),
             unused, int(ok.sum()))
    return Reconstruction(out, obs, frames_all, unused, noise)


def _explained(o_row, n_det, rows) -> np.ndarray:
    """Which observations are of the detection rows ``rows`` (any shape, -1 ignored): (M,) bool."""
    taken = np.zeros(n_det + 1, dtype=bool)
    rows = np.asarray(rows).ravel()
    taken[rows[rows >= 0]] = True
    return taken[o_row]


def _rank_pairs(opts, tol_px: float, sigma_px: float | None) -> bool:
    """Whether the two-view candidates are ranked jointly (:func:`best_candidates`) or lone ones kept.

    ``auto``: ranked where the tolerance is at least one sigma of a pair's
    epipolar distance (``sigma_px``; None: not measured). In a narrower band
    a true pair's distance is about as likely anywhere in it as a chance
    pair's: the ranking would pick at random (measured on hand clusters at
    0.5 px of noise, the band capped at 0.5 px: ghosts 0.38-0.58 % lone,
    0.53-0.67 % ranked).
    """
    if opts.rank_pairs != "auto":
        return opts.rank_pairs == "on"
    return sigma_px is None or tol_px >= sigma_px


def _unambiguous(cams, S, pf, key, tol_px, n_det):
    """The rows of S (and their frames) but the two-view ones another candidate makes ambiguous.

    A blob of a point of three or more views, or of another two-view point,
    does not compete (:func:`ambiguous_pairs`' ``explained``).
    """
    nv = (S >= 0).sum(axis=1)
    two = np.flatnonzero(nv == 2)
    if not len(two):
        return S, pf
    srt = np.sort(S[two], axis=1)[:, -2:]  # the two views, -1s first
    o_row = key[2]
    amb = ambiguous_pairs(cams, *key, srt[:, 0], srt[:, 1], tol_px,
                          _explained(o_row, n_det, np.append(o_row, -1)[S]))
    if not amb.any():
        return S, pf
    keep = np.ones(len(S), dtype=bool)
    keep[two[amb]] = False
    return S[keep], pf[keep]


def _detection_sigma(col, n_det, opts):
    """Each detection row's sigma (floor included), (n_det + 1,) px (last: a pad), or None."""
    if not (opts.weight_by_sigma and "sigma_px" in col):
        return None
    s_det = col["sigma_px"]
    sigma = np.full(n_det + 1, np.nan)
    good = np.flatnonzero(np.isfinite(s_det) & (s_det >= 0))
    sigma[good] = np.hypot(s_det[good], opts.sigma_floor_px)
    sigma[~(sigma > 0)] = np.nan
    return sigma


def _solve_rows(rig, cams, S, views, opts, scale) -> dict:
    """Hypotheses and the first (robust) triangulation of the rows S, with the noise measured or ``scale``."""
    o_row, px1, px2, n1, n2, sig_det = views
    blob_rows = np.append(o_row, -1)[S.T]  # (n_cams, n_points), -1 where unseen
    p1, p2, q1, q2 = (np.take(a, blob_rows, axis=0) for a in (px1, px2, n1, n2))  # (n_cams, n, 2)
    use_alt = choose_hypotheses(cams, p1, p2, normalized=(q1, q2))
    chosen = np.where(use_alt[..., None], p2, p1)
    reported = None
    if sig_det is not None:
        reported = sig_det[blob_rows]
        if np.isnan(reported[blob_rows >= 0]).any():  # some rows without a sigma: the median of the others
            med = np.nanmedian(reported) if np.isfinite(reported).any() else FALLBACK_SIGMA_PX
            reported = np.where(np.isfinite(reported), reported, med)
        reported = np.where(blob_rows >= 0, reported, 1.0)
    first = first_pass(rig, cams, chosen, np.where(use_alt[..., None], q2, q1), reported,
                       threshold_px=opts.robust_px or opts.tol_px, sigma_px=opts.sigma_px,
                       measure=opts.measure_noise, refine=opts.refine, scale=scale)
    return {"blob_rows": blob_rows, "use_alt": use_alt, "chosen": chosen, "tri": first.tri,
            "sigma": first.sigma, "noise": first.estimate}


def _pair_tolerance(part: dict, opts, search: np.ndarray) -> float:
    """The two-view pairs' epipolar tolerance: ``pair_tol_sigma`` sigmas of a pair's epipolar distance.

    The sigma is the median of the views' measured sigma over the search's
    points (``search`` (n,) bool) of 3+ views (sqrt 2 of it for the distance
    of one view from the other's line); ``pair_tol_px`` when nothing was
    measured, and at most that: a wider band than 0.5 px makes the pairs of
    markers 5-10 px apart in the images ambiguous (measured on hand
    clusters: the recall falls at 0.2 and 0.5 px of noise), a narrower one at
    low noise keeps fewer chance candidates (98.3 % -> 99.0 % of the
    clusters' markers at 0.05 px). Also returns that sigma of a pair's
    distance, px (None where nothing was measured).
    """
    tri, est = part["tri"], part["noise"]
    use = tri.used & (search & tri.ok & (tri.n_views >= 3))[None, :]
    if (est.source in ("fixed", "fallback") and opts.sigma_px <= 0) or not use.any():
        return float(opts.pair_tol_px), None
    sigma = np.sqrt(2.0) * float(np.median(part["sigma"][use]))
    return float(min(max(opts.pair_tol_sigma * sigma, 0.02), opts.pair_tol_px, opts.tol_px)), sigma


def _take(part: dict, idx: np.ndarray) -> dict:
    """The solved rows ``idx`` of ``part`` (its point axis indexed)."""
    out = dict(part)
    for k in ("blob_rows", "use_alt", "chosen", "sigma"):
        out[k] = part[k][:, idx]
    t = part["tri"]
    out["tri"] = replace(t, points=t.points[idx], rms_px=t.rms_px[idx], n_views=t.n_views[idx],
                         used=t.used[:, idx], residuals_px=t.residuals_px[:, idx],
                         cov_m2=None if t.cov_m2 is None else t.cov_m2[idx], status=t.status[idx])
    return out


def _blob_in_frame(row: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Blob index within its frame of each observation: the rank of its row among the frame's rows.

    ``row``, ``frame`` : (M,) int, observations sorted by frame (the two centres
    of a blob share its row). Returns (M,) int, ``0 ..`` in each frame.
    """
    if not len(row):
        return np.zeros(0, dtype=np.int64)
    srt = np.lexsort((row, frame))
    r, f = row[srt], frame[srt]
    dense = np.cumsum(_changes(r)) - 1
    start = np.flatnonzero(_changes(f))
    first = np.repeat(dense[start], np.diff(np.append(start, len(r))))
    out = np.empty(len(row), dtype=np.int64)
    out[srt] = dense - first
    return out


_POINT_INDEX = pd.Index(POINT_COLUMNS)
_POINT_PLACEMENT = (np.array([0, 1, 5]), np.array([2, 3, 4, 6]))


_OBS_INDEX = pd.Index(OBSERVATION_COLUMNS)
_OBS_PLACEMENT = (np.array([0, 1, 3]), np.array([2]), np.array([4]), np.array([5, 6, 7]))
def _observation_table(cams, frame, point, cam, blob_id, used_alt, xy, residual) -> pd.DataFrame:
    """The observations table from its arrays, one block per dtype (as :func:`_table`).

    ``frame, point, cam, blob_id`` (n,) int (``cam``: rig index); ``used_alt``
    (n,) bool; ``xy`` (n, 2) px; ``residual`` (n,) px.
    """
    try:
        from pandas.api.internals import create_dataframe_from_blocks

        camera = cams.name_strings.take(cam)
        ints = np.stack([frame, point, blob_id]).astype(np.int64)
        floats = np.ascontiguousarray(np.column_stack([xy, residual]).T)
        blocks = (ints, camera, np.asarray(used_alt, bool)[None], floats)
        return create_dataframe_from_blocks(list(zip(blocks, _OBS_PLACEMENT)),
                                            index=pd.RangeIndex(len(frame)), columns=_OBS_INDEX)
    except (ImportError, AttributeError, TypeError, ValueError):  # a pandas before 3.0
        names = np.asarray(cams.names, dtype=object)
        return pd.DataFrame({"frame": frame, "point": point, "camera": names[cam], "blob_id": blob_id,
                             "used_alt": used_alt,
                             "x_px": xy[:, 0], "y_px": xy[:, 1], "residual_px": residual})


def _table(frame, point, X, n_cams, rms) -> pd.DataFrame:
    """The points table from its arrays (one block per dtype: a tenth of pandas' per-column cost).

    ``frame, point, n_cams`` (n,) int; ``X`` (n, 3) m; ``rms`` (n,) px.
    """
    ints = np.stack([frame, point, n_cams]).astype(np.int64)
    floats = np.ascontiguousarray(np.column_stack([X, rms]).T)
    index = pd.RangeIndex(len(frame))
    try:
        from pandas.api.internals import create_dataframe_from_blocks

        return create_dataframe_from_blocks(list(zip((ints, floats), _POINT_PLACEMENT)),
                                            index=index, columns=_POINT_INDEX)
    except (ImportError, AttributeError, TypeError, ValueError):  # a pandas before 3.0
        arrays = [ints[0], ints[1], floats[0], floats[1], floats[2], ints[2], floats[3]]
        return pd.DataFrame(dict(zip(POINT_COLUMNS, arrays)), index=index, copy=False)
