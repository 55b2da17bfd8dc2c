"""``Reconstruction``: what :func:`triangulate.reconstruct` returns, its points and observations tables.

The tables are built from arrays one block per dtype (a tenth of pandas'
per-column cost). The observations table, which a streamed run mostly does
not read, is built on first access from the arrays it is made of
(:class:`ObservationArrays`): the same table, paid for only when read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from triangulate.noise import NoiseEstimate

__all__ = ["OBSERVATION_COLUMNS", "POINT_COLUMNS", "ObservationArrays", "Reconstruction",
           "empty_observations", "empty_points", "observation_table", "points_table"]

POINT_COLUMNS = ["frame", "point", "x", "y", "z", "n_cams", "rms_px"]
"""The 3D points table (docs/conventions.md): one row per point, metres."""

OBSERVATION_COLUMNS = ["frame", "point", "camera", "blob_id", "used_alt", "x_px", "y_px", "residual_px"]
"""The observations table: one row per view a point used (docs/conventions.md).

``frame``, ``point`` name the point (as in :data:`POINT_COLUMNS`); ``camera`` the
view; ``blob_id`` the detection (the ``blob_id`` column of the detections
table); ``used_alt`` whether its alternative centre (``x_alt``, ``y_alt``) was
the one used; ``x_px``, ``y_px`` the observed pixel used (distorted px);
``residual_px`` the distance of the point's reprojection from it."""


@dataclass(frozen=True, eq=False, init=False)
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
    frames: np.ndarray
    unused_blobs: int
    noise: NoiseEstimate | None = None

    def __init__(self, points: pd.DataFrame, observations: "pd.DataFrame | ObservationArrays",
                 frames: np.ndarray, unused_blobs: int, noise: NoiseEstimate | None = None) -> None:
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "_observations", observations)
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "unused_blobs", unused_blobs)
        object.__setattr__(self, "noise", noise)

    @property
    def observations(self) -> pd.DataFrame:
        """One row per view a point used, columns :data:`OBSERVATION_COLUMNS` (built on first access)."""
        obs = self.__dict__["_observations"]
        if isinstance(obs, ObservationArrays):
            obs = obs.table()
            object.__setattr__(self, "_observations", obs)
        return obs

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


@dataclass(frozen=True, eq=False)
class ObservationArrays:
    """The observations table's makings: the solved views of every point kept.

    Attributes
    ----------
    names : ExtensionArray of str
        The rig's camera names (:attr:`triangulate.views.RigArrays.name_strings`).
    frame, point : (n,) int64
        Each kept point's frame and number in it.
    used : (n_cams, n) bool
        The views each kept point used.
    keep : (n,) int64
        Each kept point's column in the solved arrays below.
    blob_rows : (n_cams, N) int64
        Detection row of each solved point's view (-1 none).
    use_alt : (n_cams, N) bool
        Whether the view used the blob's alternative centre.
    observed : (n_cams, N, 2) float64
        The observed pixel of each view, distorted px.
    residuals : (n_cams, N, 2) float64
        Reprojection residual of each view, px.
    ids : (n_det,) int64
        ``blob_id`` of each detection row.
    """

    names: object
    frame: np.ndarray
    point: np.ndarray
    used: np.ndarray
    keep: np.ndarray
    blob_rows: np.ndarray
    use_alt: np.ndarray
    observed: np.ndarray
    residuals: np.ndarray
    ids: np.ndarray

    def table(self) -> pd.DataFrame:
        """The observations table: the views used, point by point, cameras in rig order."""
        p_used, c_used = np.nonzero(self.used.T)
        k = self.keep[p_used]
        res = self.residuals[c_used, k]
        return observation_table(self.names, self.frame[p_used], self.point[p_used], c_used,
                                 self.ids[self.blob_rows[c_used, k]], self.use_alt[c_used, k],
                                 self.observed[c_used, k], np.hypot(res[:, 0], res[:, 1]))


def empty_points() -> pd.DataFrame:
    """A points table without rows (:data:`POINT_COLUMNS`, their dtypes)."""
    return pd.DataFrame({"frame": np.zeros(0, np.int64), "point": np.zeros(0, np.int64),
                         "x": np.zeros(0), "y": np.zeros(0), "z": np.zeros(0),
                         "n_cams": np.zeros(0, np.int64), "rms_px": np.zeros(0)})


def empty_observations() -> pd.DataFrame:
    """An observations table without rows (:data:`OBSERVATION_COLUMNS`, their dtypes)."""
    return pd.DataFrame({"frame": np.zeros(0, np.int64), "point": np.zeros(0, np.int64),
                         "camera": np.zeros(0, object), "blob_id": np.zeros(0, np.int64),
                         "used_alt": np.zeros(0, bool), "x_px": np.zeros(0), "y_px": np.zeros(0),
                         "residual_px": np.zeros(0)})




_POINT_INDEX = pd.Index(POINT_COLUMNS)
_POINT_PLACEMENT = (np.array([0, 1, 5]), np.array([2, 3, 4, 6]))


_OBS_INDEX = pd.Index(OBSERVATION_COLUMNS)
_OBS_PLACEMENT = (np.array([0, 1, 3]), np.array([2]), np.array([4]), np.array([5, 6, 7]))


def observation_table(names, frame, point, cam, blob_id, used_alt, xy, residual) -> pd.DataFrame:
    """The observations table from its arrays, one block per dtype (as :func:`points_table`).

    ``names`` the rig's camera names (a string array);
    ``frame, point, cam, blob_id`` (n,) int (``cam``: rig index); ``used_alt``
    (n,) bool; ``xy`` (n, 2) px; ``residual`` (n,) px.
    """
    try:
        from pandas.api.internals import create_dataframe_from_blocks

        camera = names.take(cam)
        ints = np.stack([frame, point, blob_id]).astype(np.int64)
        floats = np.ascontiguousarray(np.column_stack([xy, residual]).T)
        blocks = (ints, camera, np.asarray(used_alt, bool)[None], floats)
        return create_dataframe_from_blocks(list(zip(blocks, _OBS_PLACEMENT)),
                                            index=pd.RangeIndex(len(frame)), columns=_OBS_INDEX)
    except (ImportError, AttributeError, TypeError, ValueError):  # a pandas before 3.0
        camera = np.asarray(names, dtype=object)[cam]
        return pd.DataFrame({"frame": frame, "point": point, "camera": camera, "blob_id": blob_id,
                             "used_alt": used_alt,
                             "x_px": xy[:, 0], "y_px": xy[:, 1], "residual_px": residual})


def points_table(frame, point, X, n_cams, rms) -> pd.DataFrame:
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
