"""Rerun recordings (``.rrd``) of a take, for reviewing it offline in the Rerun viewer.

Entities (rerun-sdk 0.41; the API changes between minor versions, so the
suite pins it):

- ``world``: world axes, right-handed, z up (``ViewCoordinates.RIGHT_HAND_Z_UP``).
- ``world/cams/<name>``: the camera, static: a ``Transform3D`` with
  ``relation=ChildFromParent``, ``translation=t`` and ``mat3x3=R`` (camera-from-world,
  ``X_cam = R X_world + t``, as design.md fixes) and a ``Pinhole`` with RDF camera
  axes. Rerun puts the centre of the top-left pixel at (0.5, 0.5) (rerun-io/rerun#3896)
  where OpenCV and the suite put it at (0, 0): every 2D position, and the pinhole's
  principal point, is logged shifted by +0.5 px so that points sit on their pixels.
  The pinhole has no distortion: 3D points projected into a camera view by the viewer
  land up to a few pixels off the (distorted) image near its corners.
- ``world/cams/<name>/image``: the image of each frame, JPEG or PNG (16-bit images PNG).
- ``world/cams/<name>/detections/<estimator>``: the detections, one colour per estimator.
- ``world/cams/<name>/occlusion/<estimator>/{hypotheses,links,chosen}``: occluded blobs'
  two centres (primary orange, alternative blue), a line between them, and the chosen
  one ringed: the alternative where the table's ``chosen_alt`` column is true, else the
  primary (:func:`chosen_hypotheses` sets ``chosen_alt`` from ``reconstruct``'s output).
- ``world/points`` (3D points coloured by track), ``world/tracks`` (line strips of each
  track's recent positions), ``world/bar`` (the bar's markers joined in order).
- ``metrics/<column>``: one time series per metric column (``/`` in a name nests it).
- ``report``: the run's report, Markdown.

Time lines: ``frame`` (sequence) and ``time`` (seconds since frame 0, ``frame / fps``).
Nothing wall-clock is logged (no ``log_time``, no recording start time) and the
recording and blueprint ids derive from the recording's name, so the same input gives
the same content; the bytes still differ, as the chunk and row ids rerun generates
(TUIDs) are not reproducible.

>>> from datasets.rigs import default_studio
>>> import pandas as pd, tempfile, pathlib
>>> pts = pd.DataFrame({"frame": [0, 1], "point": [0, 0], "x": [0.0, 0.1], "y": 0.0, "z": 1.0})
>>> out = pathlib.Path(tempfile.mkdtemp()) / "take.rrd"
>>> write_recording(out, default_studio(2), fps=120.0, points=pts).name
'take.rrd'
>>> rec = read_recording(out)
>>> sorted(rec)[1:4]
['/world', '/world/cams/cam0', '/world/cams/cam1']
>>> rec["/world/points"].column("Points3D:positions").to_pylist()[1]
[[0.10000000149011612, 0.0, 1.0]]
"""

from __future__ import annotations

import colorsys
import os
import re
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from calib import Rig
from studio.config import RecordingConfig

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = ["APPLICATION_ID", "DEFAULT_METRIC_GROUPS", "PIXEL_OFFSET", "RecordingError", "RecordingWriter",
           "chosen_hypotheses", "read_recording", "recording_blueprint", "write_recording"]

DEFAULT_METRIC_GROUPS = ("bar_length_error_mm", "cross_ratio", "reprojection_rms_px")
"""Metric groups the blueprint plots, one time-series view each (``metrics/<group>``)."""

APPLICATION_ID = "mocap"
"""Rerun application id of every recording of the suite (the viewer keys blueprints by it)."""

PIXEL_OFFSET = 0.5
"""Added to every 2D position: Rerun's pixel centres are at half-integers, ours at integers."""

_PRIMARY, _ALTERNATIVE, _CHOSEN, _LINK = (255, 150, 30), (60, 150, 255), (255, 255, 255), (200, 200, 200)
_PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
            (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]
_NAMESPACE = uuid.UUID("6f1d3a52-8a3e-4d5e-9b57-6d6f63617000")
_SAFE = re.compile(r"[^A-Za-z0-9_.\-/]")


class RecordingError(ValueError):
    """Input to a recording is invalid (the message names the table, column or camera)."""


def _save_with_blueprint(rec, path: Path, blueprint) -> None:
    """``rec.save(path, default_blueprint=blueprint)`` without the wall clock in the blueprint.

    rerun's ``save`` logs the blueprint through a stream of its own with the ``log_time``
    time line on (``RERUN_LOG_TIME`` is read once per process); this is the same code
    (rerun 0.41's ``create_in_memory_blueprint`` and ``sinks.save``) with it off.
    """
    import rerun_bindings as bindings
    from rerun.recording_stream import RecordingStream

    stream = RecordingStream._from_native(bindings.new_blueprint(
        application_id=APPLICATION_ID, make_default=False, make_thread_default=False,
        default_enabled=True))
    stream.set_log_time_enabled(False)
    stream.set_time("blueprint", sequence=0)
    blueprint._log_to_stream(stream)
    bindings.save(path=str(path), default_blueprint=stream.memory_recording().storage,
                  recording=rec.to_native(), write_footer=True)


def _estimator_colour(name: str) -> tuple[int, int, int]:
    """A fixed colour per estimator: its place in ``detect.ESTIMATORS``, else a name hash."""
    from detect import ESTIMATORS

    i = ESTIMATORS.index(name) if name in ESTIMATORS else int(uuid.uuid5(_NAMESPACE, name)) % 97
    return _PALETTE[i % len(_PALETTE)]


def _track_colours(ids: np.ndarray) -> np.ndarray:
    """(N,) int track ids -> (N, 3) uint8 colours, golden-ratio hues; negative ids grey."""
    ids = np.asarray(ids, dtype=np.int64)
    hues = np.mod(np.maximum(ids, 0) * 0.618033988749895, 1.0)
    table = {h: colorsys.hsv_to_rgb(h, 0.75, 1.0) for h in np.unique(hues)}
    rgb = np.array([table[h] for h in hues]).reshape(-1, 3)
    rgb[ids < 0] = 0.6
    return np.round(255 * rgb).astype(np.uint8)


def _require(table: pd.DataFrame, columns: Sequence[str], what: str) -> None:
    if not isinstance(table, pd.DataFrame):
        raise RecordingError(f"{what} must be a DataFrame, got {type(table).__name__}")
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise RecordingError(f"{what} table lacks column(s) {missing} (has {list(table.columns)})")


def _counts(frame_col: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Rows of each of ``frames`` in a sorted frame column."""
    return np.searchsorted(frame_col, frames, side="right") - np.searchsorted(frame_col, frames, side="left")


def _entity(name: str) -> str:
    return _SAFE.sub("_", str(name)).strip("/") or "_"


def recording_blueprint(cameras: Sequence[str], metric_groups: Sequence[str] = DEFAULT_METRIC_GROUPS,
                        name: str = "take"):
    """The layout the viewer opens with: the camera views in a grid beside the 3D view and plots.

    Parameters
    ----------
    cameras : sequence of str
        Camera names (one 2D view each, origin ``world/cams/<name>``).
    metric_groups : sequence of str
        One time-series view per group, origin ``metrics/<group>``.
    name : str
        The recording's name: view ids derive from it, so the blueprint is reproducible.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    cams = [rrb.Spatial2DView(origin=f"world/cams/{_entity(c)}", name=str(c)) for c in cameras]
    grid = rrb.Grid(*cams, grid_columns=max(1, int(np.ceil(np.sqrt(len(cams))))), name="cameras")
    view3d = rrb.Spatial3DView(origin="world", name="3D")
    report = rrb.TextDocumentView(origin="report", name="report")
    plots = [rrb.TimeSeriesView(origin=f"metrics/{_entity(g)}", name=str(g)) for g in metric_groups]
    right = rrb.Vertical(rrb.Tabs(view3d, report, name="3D / report"), *plots,
                         row_shares=[3] + [1] * len(plots))
    root = rrb.Horizontal(grid, right, column_shares=[3, 2])
    parts, k = [root], 0
    while k < len(parts):  # every view and container, breadth first: ids from the name
        parts[k].id = uuid.uuid5(_NAMESPACE, f"{name}/blueprint/{k}")
        if isinstance(parts[k], rrb.Container):
            parts.extend(parts[k].contents)
        k += 1
    return rrb.Blueprint(root, collapse_panels=True)


class RecordingWriter:
    """Write a take to a Rerun ``.rrd`` file, part by part; the file appears on :meth:`close`.

    The data go to a temporary file beside ``path``, renamed to ``path`` by
    :meth:`close` (or at the end of a ``with`` block without error), so a failed run
    never leaves a half-written recording.

    Parameters
    ----------
    path : path
        The ``.rrd`` file to write.
    rig : Rig
        The cameras (logged at once, static).
    fps : float
        Frame rate, Hz: the ``time`` time line is ``frame / fps`` seconds.
    name : str
        Recording name (shown by the viewer; the ids derive from it).
    options : RecordingConfig, optional
        Image format, track history, drawing sizes (default :class:`RecordingConfig`).
    metric_groups : sequence of str
        Metric groups the blueprint plots.
    marker_radius_m : float
        Radius of the drawn 3D points, metres.

    Raises
    ------
    RecordingError
        For a bad ``fps`` or ``rig``.
    """

    def __init__(self, path: str | os.PathLike, rig: Rig, *, fps: float, name: str = "take",
                 options: RecordingConfig | None = None,
                 metric_groups: Sequence[str] = DEFAULT_METRIC_GROUPS,
                 marker_radius_m: float = 0.0125) -> None:
        import rerun as rr

        if not isinstance(rig, Rig):
            raise RecordingError(f"rig must be a calib.Rig, got {type(rig).__name__}")
        if not (np.isscalar(fps) and np.isfinite(fps) and fps > 0):
            raise RecordingError(f"fps must be a positive number of Hz, got {fps!r}")
        self.path = Path(path)
        self.rig, self.fps, self.name = rig, float(fps), str(name)
        self.options = options if options is not None else RecordingConfig()
        self.marker_radius_m = float(marker_radius_m)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._rr = rr
        # No time-driven flushing: chunk boundaries depend on the data only.
        batcher = rr.ChunkBatcherConfig(flush_tick=1e9, flush_num_bytes=8 << 20, flush_num_rows=1 << 20)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid5(_NAMESPACE, name)),
                                      send_properties=False, batcher_config=batcher)
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        self._closed = False
        try:
            _save_with_blueprint(self.rec, self._tmp, recording_blueprint(rig.names, metric_groups, name))
            self.rec.send_recording_name(self.name)
            self._log_rig()
        except BaseException:
            self.close(keep=False)
            raise

    # ------------------------------------------------------------------ parts
    def _times(self, frames: np.ndarray) -> list:
        rr = self._rr
        frames = np.asarray(frames, dtype=np.int64)
        return [rr.TimeColumn("frame", sequence=frames),
                rr.TimeColumn("time", duration=frames / self.fps)]

    def _set_time(self, frame: int) -> None:
        self.rec.set_time("frame", sequence=int(frame))
        self.rec.set_time("time", duration=int(frame) / self.fps)

    def _log_rig(self) -> None:
        rr = self._rr
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, strict=True)
        for cam in self.rig:
            path = f"world/cams/{_entity(cam.name)}"
            K = cam.K.copy()
            K[:2, 2] += PIXEL_OFFSET
            self.rec.log(path, rr.Transform3D(translation=cam.t, mat3x3=cam.R,
                                              relation=rr.TransformRelation.ChildFromParent),
                         static=True, strict=True)
            self.rec.log(path, rr.Pinhole(image_from_camera=K, resolution=list(cam.size),
                                          camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3),
                         static=True, strict=True)

    def log_image(self, frame: int, camera: str, image: np.ndarray) -> None:
        """Log one camera's image of one frame, compressed.

        Parameters
        ----------
        frame : int
        camera : str
            A rig camera.
        image : (height, width) uint8 or uint16
            As the camera's ``size``; 8-bit images follow ``options.image_format``,
            16-bit ones are always PNG.

        Raises
        ------
        RecordingError
            For an unknown camera or an image of the wrong shape or dtype.
        """
        import cv2

        if camera not in self.rig:
            raise RecordingError(f"frame {frame}: no camera {camera!r} in the rig ({self.rig.names})")
        w, h = self.rig[camera].size
        if not isinstance(image, np.ndarray) or image.shape != (h, w) or image.dtype not in (
                np.uint8, np.uint16):
            raise RecordingError(
                f"frame {frame}, camera {camera!r}: image must be ({h}, {w}) uint8 or uint16, got "
                f"{getattr(image, 'shape', None)} {getattr(image, 'dtype', type(image).__name__)}")
        if self.options.image_format == "jpeg" and image.dtype == np.uint8:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.options.jpeg_quality])
            media = "image/jpeg"
        else:
            ok, buf = cv2.imencode(".png", image)
            media = "image/png"
        if not ok:  # pragma: no cover - OpenCV encodes any 2-D uint8/uint16 array
            raise RecordingError(f"frame {frame}, camera {camera!r}: image could not be encoded")
        self._set_time(frame)
        self.rec.log(f"world/cams/{_entity(camera)}/image",
                     self._rr.EncodedImage(contents=buf.tobytes(), media_type=media), strict=True)

    def log_images(self, frames: Iterable[tuple[int, Mapping[str, np.ndarray]]]) -> int:
        """Log ``(frame, {camera: image})`` pairs, as ``take.iter_frames()`` yields; returns the count."""
        n = 0
        for frame, images in frames:
            for camera, image in images.items():
                self.log_image(frame, camera, image)
                n += 1
        return n

    def _send(self, path: str, frames: np.ndarray, columns) -> None:
        """Send one batch of ``columns`` per frame of ``frames`` (already partitioned)."""
        self._rr.send_columns(path, indexes=self._times(frames), columns=columns, recording=self.rec,
                              strict=True)

    def log_detections(self, detections: pd.DataFrame, estimator: str | None = None) -> None:
        """Log a detections table: 2D points per camera, and occluded blobs' two hypotheses.

        Parameters
        ----------
        detections : DataFrame
            Columns ``frame``, ``camera``, ``x``, ``y`` (px, the suite's pixel convention;
            rows with NaN are not drawn) and
            optionally ``occluded``, ``x_alt``, ``y_alt`` (two_hypothesis),
            ``chosen_alt`` (bool: the 3D stage chose the alternative) and ``estimator``
            (several estimators in one table; otherwise ``estimator`` names them).
        estimator : str, optional
            Name of the estimator when the table has no ``estimator`` column
            (default ``"detections"``).

        Raises
        ------
        RecordingError
            For missing columns or an unknown camera.
        """
        _require(detections, ["frame", "camera", "x", "y"], "detections")
        if "estimator" in detections.columns:
            groups = list(detections.groupby("estimator", sort=True))
        else:
            groups = [(estimator or "detections", detections)]
        unknown = sorted(set(detections["camera"].astype(str)) - set(self.rig.names))
        if unknown:
            raise RecordingError(f"detections table has camera(s) {unknown} not in the rig {self.rig.names}")
        rr, radius = self._rr, self.options.detection_radius_px
        for est, table in groups:
            frames_all = np.unique(table["frame"].to_numpy(np.int64))
            colour = _estimator_colour(str(est))
            for cam, t in table.groupby("camera", sort=False):
                t = t[np.isfinite(t["x"].to_numpy(np.float64)) & np.isfinite(t["y"].to_numpy(np.float64))]
                t = t.sort_values("frame", kind="stable")  # blobs without a centre (NaN) dropped
                base = f"world/cams/{_entity(cam)}"
                fr = t["frame"].to_numpy(np.int64)
                xy = t[["x", "y"]].to_numpy(np.float64) + PIXEL_OFFSET
                self._send(f"{base}/detections/{_entity(est)}", frames_all, rr.Points2D.columns(
                    positions=xy, colors=np.tile(colour, (len(xy), 1)),
                    radii=np.full(len(xy), radius)).partition(_counts(fr, frames_all)))
                if "occluded" in t.columns and "x_alt" in t.columns:
                    self._log_occlusion(f"{base}/occlusion/{_entity(est)}", frames_all, t, radius)

    def _log_occlusion(self, path: str, frames_all: np.ndarray, t: pd.DataFrame, radius: float) -> None:
        rr = self._rr
        occ = t["occluded"].to_numpy(bool) & np.isfinite(t["x_alt"].to_numpy(np.float64))
        if not occ.any():
            return
        t = t[occ]
        fr = t["frame"].to_numpy(np.int64)
        prim = t[["x", "y"]].to_numpy(np.float64) + PIXEL_OFFSET
        alt = t[["x_alt", "y_alt"]].to_numpy(np.float64) + PIXEL_OFFSET
        chose_alt = (t["chosen_alt"].fillna(False).to_numpy(bool) if "chosen_alt" in t.columns
                     else np.zeros(len(t), bool))
        n = len(t)
        both = np.stack([prim, alt], axis=1).reshape(-1, 2)  # per blob: primary, alternative
        colours = np.tile(np.array([_PRIMARY, _ALTERNATIVE], np.uint8), (n, 1))
        labels = np.tile(["primary", "alternative"], n)
        counts = _counts(fr, frames_all)
        self._send(f"{path}/hypotheses", frames_all, rr.Points2D.columns(
            positions=both, colors=colours, labels=labels,
            radii=np.full(2 * n, radius)).partition(2 * counts))
        self._send(f"{path}/links", frames_all, rr.LineStrips2D.columns(
            strips=list(np.stack([prim, alt], axis=1)), colors=np.tile(_LINK, (n, 1))).partition(counts))
        chosen = np.where(chose_alt[:, None], alt, prim)
        self._send(f"{path}/chosen", frames_all, rr.Points2D.columns(
            positions=chosen, colors=np.tile(_CHOSEN, (n, 1)),
            radii=np.full(n, 2.5 * radius)).partition(counts))

    def log_points(self, points: pd.DataFrame) -> None:
        """Log 3D points (coloured by track) and each track's recent positions as a line strip.

        Parameters
        ----------
        points : DataFrame
            Columns ``frame``, ``point``, ``x``, ``y``, ``z`` (m; rows with NaN are not
            drawn), optionally ``track`` (int; negative or NaN = no track). Without
            ``track`` no line strips are drawn (``point`` numbers points within a frame
            only).

        Raises
        ------
        RecordingError
            For missing columns.

        Notes
        -----
        Give the whole table in one call: a track's line strip is drawn from the rows of
        this call only.
        """
        _require(points, ["frame", "point", "x", "y", "z"], "points")
        rr = self._rr
        finite = np.isfinite(points[["x", "y", "z"]].to_numpy(np.float64)).all(axis=1)
        frames_all = np.unique(points["frame"].to_numpy(np.int64))  # frames of NaN-only points too
        p = points[finite].sort_values(["frame", "point"], kind="stable")
        fr = p["frame"].to_numpy(np.int64)
        xyz = p[["x", "y", "z"]].to_numpy(np.float64)
        track = p["track"].to_numpy(np.float64) if "track" in p.columns else np.full(len(p), -1.0)
        track = np.where(np.isfinite(track), track, -1).astype(np.int64)
        labels = np.where(track >= 0, np.char.add("track ", track.astype(str)), "untracked")
        self._send("world/points", frames_all, rr.Points3D.columns(
            positions=xyz, colors=_track_colours(track), radii=np.full(len(xyz), self.marker_radius_m),
            labels=labels, show_labels=np.zeros(len(xyz), bool)).partition(_counts(fr, frames_all)))
        tracked = track >= 0
        if not tracked.any():
            return
        ids, tk = np.unique(track[tracked], return_inverse=True)
        fk = np.searchsorted(frames_all, fr[tracked])
        grid = np.full((len(frames_all), len(ids), 3), np.nan)
        grid[fk, tk] = xyz[tracked]
        h = self.options.track_history_frames
        strips, colours, counts = [], [], []
        track_rgb = _track_colours(ids)
        for i in range(len(frames_all)):
            window = grid[max(0, i - h + 1):i + 1]
            seen = np.isfinite(window[..., 0])
            keep = np.flatnonzero(seen.sum(axis=0) >= 2)
            strips.extend(window[seen[:, k], k] for k in keep)
            colours.append(track_rgb[keep])
            counts.append(len(keep))
        if sum(counts):
            self._send("world/tracks", frames_all, rr.LineStrips3D.columns(
                strips=strips, colors=np.concatenate(colours)).partition(counts))

    def log_bar(self, bar: pd.DataFrame) -> None:
        """Log the bar as a line strip through its markers, per frame.

        Parameters
        ----------
        bar : DataFrame
            Columns ``frame``, ``x``, ``y``, ``z`` (m): the bar's markers of each frame,
            in order along the bar (rows of a frame keep their order; NaN rows are
            skipped). From a points table: ``points[points.track.isin(bar_tracks)]``.
        """
        _require(bar, ["frame", "x", "y", "z"], "bar")
        b = bar[np.isfinite(bar[["x", "y", "z"]].to_numpy(np.float64)).all(axis=1)]  # unseen markers
        b = b.sort_values("frame", kind="stable")
        fr = b["frame"].to_numpy(np.int64)
        frames_all, start = np.unique(fr, return_index=True)
        strips = np.split(b[["x", "y", "z"]].to_numpy(np.float64), start[1:])
        self._send("world/bar", frames_all, self._rr.LineStrips3D.columns(
            strips=strips, colors=np.tile((255, 255, 0), (len(strips), 1))))

    def log_metrics(self, metrics: pd.DataFrame) -> list[str]:
        """Log per-frame metrics as time series ``metrics/<column>``.

        Parameters
        ----------
        metrics : DataFrame
            Column ``frame`` and one numeric column per metric, e.g.
            ``bar_length_error_mm``, ``cross_ratio``, ``reprojection_rms_px/cam0``; NaN = no
            value that frame.

        Returns
        -------
        list of str
            The entity paths written.
        """
        _require(metrics, ["frame"], "metrics")
        rr, written = self._rr, []
        fr = metrics["frame"].to_numpy(np.int64)
        for col in metrics.columns.drop("frame"):
            v = pd.to_numeric(metrics[col], errors="coerce").to_numpy(np.float64)
            ok = np.isfinite(v)
            if not ok.any():
                continue
            path = f"metrics/{_entity(col)}"
            self._send(path, fr[ok], rr.Scalars.columns(scalars=v[ok]))
            written.append(path)
        return written

    def log_report(self, markdown: str) -> None:
        """Log the run's report (Markdown text) at ``report``."""
        if not isinstance(markdown, str):
            raise RecordingError(f"report must be Markdown text, got {type(markdown).__name__}")
        self.rec.log("report", self._rr.TextDocument(markdown, media_type=self._rr.MediaType.MARKDOWN),
                     static=True, strict=True)

    # ------------------------------------------------------------------ finishing
    def close(self, keep: bool = True) -> Path:
        """Flush and close the file; move it into place (``keep``) or delete it."""
        if not self._closed:
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()
            if keep:
                os.replace(self._tmp, self.path)
            else:
                self._tmp.unlink(missing_ok=True)
        return self.path

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(keep=exc_type is None)


def chosen_hypotheses(detections: pd.DataFrame, points: pd.DataFrame) -> pd.DataFrame:
    """The detections with ``chosen_alt``: whether the 3D stage used a blob's alternative centre.

    Parameters
    ----------
    detections : DataFrame
        The detections table given to ``triangulate.reconstruct``.
    points : DataFrame
        Its output, with ``blob_<camera>`` (row position in ``detections``, -1 none) and
        ``alt_<camera>`` (bool) for each camera.

    Returns
    -------
    DataFrame
        A copy of ``detections`` with the bool column ``chosen_alt`` (False for blobs no
        point used).

    Raises
    ------
    RecordingError
        If ``points`` has no ``blob_<camera>`` column or a row position is out of range.
    """
    blob_cols = [c for c in points.columns if c.startswith("blob_")]
    if not blob_cols:
        raise RecordingError("points table has no blob_<camera> columns (not from triangulate.reconstruct)")
    chosen = np.zeros(len(detections), bool)
    for col in blob_cols:
        rows = points[col].to_numpy(np.int64)
        alt = points.get("alt_" + col[5:], pd.Series(False, index=points.index)).to_numpy(bool)
        used = rows >= 0
        if used.any() and rows[used].max() >= len(detections):
            raise RecordingError(f"points column {col} refers to row {rows[used].max()} of a "
                                 f"{len(detections)}-row detections table")
        chosen[rows[used]] = alt[used]
    return detections.assign(chosen_alt=chosen)


def write_recording(path: str | os.PathLike, rig: Rig, *, fps: float,
                    images: Iterable[tuple[int, Mapping[str, np.ndarray]]] | None = None,
                    detections: pd.DataFrame | Mapping[str, pd.DataFrame] | None = None,
                    points: pd.DataFrame | None = None, bar: pd.DataFrame | None = None,
                    metrics: pd.DataFrame | None = None, report: str | None = None,
                    name: str = "take", options: RecordingConfig | None = None,
                    marker_radius_m: float = 0.0125) -> Path:
    """Write a whole take to a ``.rrd`` file in one call (see :class:`RecordingWriter`).

    Parameters
    ----------
    path : path
    rig : Rig
    fps : float
        Hz.
    images : iterable of (int, {camera: (H, W) uint8/uint16}), optional
        As ``take.iter_frames()``; consumed lazily.
    detections : DataFrame or {estimator: DataFrame}, optional
        See :meth:`RecordingWriter.log_detections`.
    points, bar, metrics : DataFrame, optional
        See :meth:`~RecordingWriter.log_points`, :meth:`~RecordingWriter.log_bar`,
        :meth:`~RecordingWriter.log_metrics`.
    report : str, optional
        Markdown.
    name, options, marker_radius_m
        As :class:`RecordingWriter`.

    Returns
    -------
    Path
        The file written.
    """
    groups = list(DEFAULT_METRIC_GROUPS)
    if metrics is not None:
        _require(metrics, ["frame"], "metrics")
        for col in metrics.columns.drop("frame"):
            g = _entity(col).split("/")[0]
            if g not in groups:
                groups.append(g)
    with RecordingWriter(path, rig, fps=fps, name=name, options=options, metric_groups=groups,
                         marker_radius_m=marker_radius_m) as w:
        if images is not None and w.options.images:
            w.log_images(images)
        if isinstance(detections, Mapping):
            for est, table in detections.items():
                w.log_detections(table, est)
        elif detections is not None:
            w.log_detections(detections)
        if points is not None:
            w.log_points(points)
        if bar is not None:
            w.log_bar(bar)
        if metrics is not None:
            w.log_metrics(metrics)
        if report is not None:
            w.log_report(report)
    return Path(path)


def read_recording(path: str | os.PathLike, store: str = "recording") -> dict[str, pa.Table]:
    """Read an ``.rrd`` back with rerun's own reader: one Arrow table per entity.

    Parameters
    ----------
    path : path
    store : {"recording", "blueprint"}

    Returns
    -------
    dict of str to pyarrow.Table
        Entity path (``/world/points``, ...) -> its rows (static rows and every time line's),
        rerun's row-id column dropped and the rows sorted by ``frame`` where there is one,
        so equal content gives equal tables.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    RecordingError
        If it holds no store of that kind.
    """
    import pyarrow as pa
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    reader = RrdReader(path)
    entries = reader.recordings() if store == "recording" else reader.blueprints()
    if not entries:
        raise RecordingError(f"{path}: no {store} store in the file")
    parts: dict[str, list] = {}
    for chunk in reader.stream(store=entries[0]):
        rb = chunk.to_record_batch()
        keep = [i for i, f in enumerate(rb.schema) if not f.name.startswith("rerun.controls")]
        table = pa.Table.from_batches([rb.select(keep)]).replace_schema_metadata(None)
        table = pa.Table.from_arrays(table.columns, names=table.column_names)  # drop field metadata
        parts.setdefault(chunk.entity_path, []).append(table)
    out = {}
    for entity, tables in sorted(parts.items()):
        tables.sort(key=lambda t: t.column_names)  # chunk order is not reproducible
        t = pa.concat_tables(tables, promote_options="permissive")
        sort = [c for c in ("frame", "blueprint") if c in t.column_names]
        out[entity] = t.sort_by([(c, "ascending") for c in sort]) if sort else t
    return out
