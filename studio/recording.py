"""Writing a take to a Rerun recording (``.rrd``), for reviewing it offline in the viewer.

:class:`RecordingWriter` logs a take part by part (the rig, images, detections, 3D
points and tracks, the bar, metrics, the report) into a file that appears whole on
:meth:`~RecordingWriter.close`; :func:`write_recording` does it in one call. What the
file holds (entities, time lines, colours, the blueprint) is set out in
:mod:`studio.rrd`, which also reads a file back; this module re-exports its public
names, so ``from studio.recording import read_recording, recording_blueprint,
chosen_hypotheses, PIXEL_OFFSET, RecordingError`` works. The user's guide is
docs/recording.md.

>>> from datasets.rigs import default_studio
>>> import pandas as pd, tempfile, pathlib
>>> pts = pd.DataFrame({"frame": [0, 1], "point": [0, 0], "x": [0.0, 0.1], "y": 0.0, "z": 1.0})
>>> out = pathlib.Path(tempfile.mkdtemp()) / "take.rrd"
>>> write_recording(out, default_studio(2), fps=120.0, points=pts).name
'take.rrd'
>>> sorted(read_recording(out))[1:4]
['/world', '/world/cams/cam0', '/world/cams/cam1']
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from calib import Rig
from studio import rrd
from studio.recording_options import RecordingOptions, _counts, _frame_numbers, _require  # re-exported
from studio.rrd import (  # re-exported: callers import them from here
    APPLICATION_ID,
    DEFAULT_METRIC_GROUPS,
    PIXEL_OFFSET,
    RecordingError,
    chosen_hypotheses,
    read_recording,
    recording_blueprint,
)

__all__ = ["APPLICATION_ID", "DEFAULT_METRIC_GROUPS", "FLUSH_FRAMES", "PIXEL_OFFSET", "RecordingError",
           "RecordingOptions",
           "RecordingWriter",
           "chosen_hypotheses", "read_recording", "recording_blueprint", "write_recording"]

FLUSH_FRAMES = 50
"""Frames of images logged between two flushes of the stream (memory flat with the take)."""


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
    options : RecordingOptions, optional
        Image format, track history, drawing sizes (default :class:`RecordingOptions`).
    metric_groups : sequence of str
        Metric groups the blueprint plots.
    marker_radius_m : float
        Radius of the drawn 3D points, metres.
    frames : (n,) int, optional
        The take's frames. Each part (detections, points, bar) logs one row for every
        frame of the take, empty where it has nothing that frame, so that the viewer,
        which shows an entity's latest row, does not keep showing an earlier frame's
        points. Default: the frames of the images logged so far, and each table's own.

    Raises
    ------
    RecordingError
        For a bad ``fps``, ``rig`` or ``frames``.
    """

    def __init__(self, path: str | os.PathLike, rig: Rig, *, fps: float, name: str = "take",
                 options: RecordingOptions | None = None,
                 metric_groups: Sequence[str] = DEFAULT_METRIC_GROUPS,
                 marker_radius_m: float = 0.0125, frames: Sequence[int] | None = None) -> None:
        import rerun as rr

        if not isinstance(rig, Rig):
            raise RecordingError(f"rig must be a calib.Rig, got {type(rig).__name__}")
        if not (np.isscalar(fps) and np.isfinite(fps) and fps > 0):
            raise RecordingError(f"fps must be a positive number of Hz, got {fps!r}")
        self.path = Path(path)
        self.rig, self.fps, self.name = rig, float(fps), str(name)
        self.options = options if options is not None else RecordingOptions()
        self.marker_radius_m = float(marker_radius_m)
        self._frames = set() if frames is None else set(_frame_numbers(frames, "frames").tolist())
        self._occlusion_paths: set[str] = set()  # written once: then cleared where a frame has none
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._rr = rr
        # No time-driven flushing: chunk boundaries depend on the data only.
        batcher = rr.ChunkBatcherConfig(flush_tick=1e9, flush_num_bytes=8 << 20, flush_num_rows=1 << 20)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid5(rrd.NAMESPACE, name)),
                                      send_properties=False, batcher_config=batcher)
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        self._closed = False
        try:
            rrd.save_with_blueprint(self.rec, self._tmp, recording_blueprint(rig.names, metric_groups, name))
            self.rec.send_recording_name(self.name)
            self._log_rig()
        except BaseException:
            self.close(keep=False)
            raise

    # ------------------------------------------------------------------ parts
    def _covered(self, table_frames: np.ndarray, frames: Sequence[int] | None) -> np.ndarray:
        """The frames a part logs a row for: ``frames`` (default the take's known ones) and the table's."""
        known = (np.fromiter(self._frames, np.int64, len(self._frames)) if frames is None
                 else _frame_numbers(frames, "frames"))
        return np.union1d(known, np.asarray(table_frames, np.int64))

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
            path = f"world/cams/{rrd.entity_name(cam.name)}"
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
        self._frames.add(int(frame))
        self.rec.log(f"world/cams/{rrd.entity_name(camera)}/image",
                     self._rr.EncodedImage(contents=buf.tobytes(), media_type=media), strict=True)

    def log_images(self, frames: Iterable[tuple[int, Mapping[str, np.ndarray]]]) -> int:
        """Log ``(frame, {camera: image})`` pairs, as ``take.iter_frames()`` yields; returns the count.

        The stream is flushed every :data:`FLUSH_FRAMES` frames: rerun's
        stream otherwise holds what the file has not taken yet, and its memory
        grew with the take (0.3 MB a frame of 8 JPEG images at 640 x 512 px).
        """
        n = 0
        for k, (frame, images) in enumerate(frames):
            for camera, image in images.items():
                self.log_image(frame, camera, image)
                n += 1
            if k % FLUSH_FRAMES == FLUSH_FRAMES - 1:
                self.flush()
        return n

    def flush(self) -> None:
        """Write what is logged so far to the file (its chunks end here: the count of frames decides)."""
        self.rec.flush()

    def _send(self, path: str, frames: np.ndarray, columns) -> None:
        """Send one batch of ``columns`` per frame of ``frames`` (already partitioned)."""
        self._rr.send_columns(path, indexes=self._times(frames), columns=columns, recording=self.rec,
                              strict=True)

    def log_detections(self, detections: pd.DataFrame, estimator: str | None = None,
                       frames: Sequence[int] | None = None) -> None:
        """Log a detections table: 2D points per camera, and occluded blobs' two hypotheses.

        Every camera of the rig gets one row per frame, empty where it has no detection
        that frame (and its occlusion entities one where it has no occluded blob, once
        it has had one), so the viewer never shows an earlier frame's points.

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
        frames : (n,) int, optional
            The frames the table covers (default: the writer's ``frames`` and those of the
            images logged so far), besides its own. When logging a take in pieces, give
            each piece's frames, or a piece would clear the frames of another.

        Raises
        ------
        RecordingError
            For missing columns, an unknown camera or bad ``frames``.
        """
        _require(detections, ["frame", "camera", "x", "y"], "detections")
        if "estimator" in detections.columns:
            groups = list(detections.groupby("estimator", sort=True))
        else:
            groups = [(estimator or "detections", detections)]
        unknown = sorted(set(map(str, pd.unique(detections["camera"]))) - set(self.rig.names))
        if unknown:
            raise RecordingError(f"detections table has camera(s) {unknown} not in the rig {self.rig.names}")
        rr, radius = self._rr, self.options.detection_radius_px
        for est, table in groups:
            frames_all = self._covered(table["frame"].to_numpy(np.int64), frames)
            colour = rrd.estimator_colour(str(est))
            seen = np.isfinite(table["x"].to_numpy(np.float64)) & np.isfinite(table["y"].to_numpy(np.float64))
            table = table[seen].sort_values("frame", kind="stable")  # blobs without a centre dropped
            by_camera = dict(list(table.groupby(table["camera"].astype(str), sort=False)))
            for cam in self.rig.names:  # cameras without a detection too: their rows are empty
                t = by_camera.get(cam, table.iloc[:0])
                base = f"world/cams/{rrd.entity_name(cam)}"
                fr = t["frame"].to_numpy(np.int64)
                xy = t[["x", "y"]].to_numpy(np.float64) + PIXEL_OFFSET
                self._send(f"{base}/detections/{rrd.entity_name(est)}", frames_all, rr.Points2D.columns(
                    positions=xy, colors=np.tile(colour, (len(xy), 1)),
                    radii=np.full(len(xy), radius)).partition(_counts(fr, frames_all)))
                if "occluded" in t.columns and "x_alt" in t.columns:
                    self._log_occlusion(f"{base}/occlusion/{rrd.entity_name(est)}", frames_all, t, radius)

    def _log_occlusion(self, path: str, frames_all: np.ndarray, t: pd.DataFrame, radius: float) -> None:
        rr = self._rr
        occ = t["occluded"].to_numpy(bool) & np.isfinite(t["x_alt"].to_numpy(np.float64))
        if not occ.any() and path not in self._occlusion_paths:
            return  # never an occluded blob here: no entity
        self._occlusion_paths.add(path)
        t = t[occ]
        fr = t["frame"].to_numpy(np.int64)
        prim = t[["x", "y"]].to_numpy(np.float64) + PIXEL_OFFSET
        alt = t[["x_alt", "y_alt"]].to_numpy(np.float64) + PIXEL_OFFSET
        chose_alt = (t["chosen_alt"].fillna(False).to_numpy(bool) if "chosen_alt" in t.columns
                     else np.zeros(len(t), bool))
        n = len(t)
        both = np.stack([prim, alt], axis=1).reshape(-1, 2)  # per blob: primary, alternative
        colours = np.tile(np.array([rrd.PRIMARY, rrd.ALTERNATIVE], np.uint8), (n, 1))
        labels = np.tile(["primary", "alternative"], n)
        counts = _counts(fr, frames_all)
        self._send(f"{path}/hypotheses", frames_all, rr.Points2D.columns(
            positions=both, colors=colours, labels=labels,
            radii=np.full(2 * n, radius)).partition(2 * counts))
        self._send(f"{path}/links", frames_all, rr.LineStrips2D.columns(
            strips=list(np.stack([prim, alt], axis=1)), colors=np.tile(rrd.LINK, (n, 1))).partition(counts))
        chosen = np.where(chose_alt[:, None], alt, prim)
        self._send(f"{path}/chosen", frames_all, rr.Points2D.columns(
            positions=chosen, colors=np.tile(rrd.CHOSEN, (n, 1)),
            radii=np.full(n, 2.5 * radius)).partition(counts))

    def expect_occlusions(self, estimator: str, cameras: Sequence[str]) -> None:
        """Say which cameras have an occluded blob of two hypotheses somewhere in the take.

        When a take is logged in pieces (:meth:`log_detections` a block of
        frames at a time), their occlusion entities then get their empty rows
        from the first piece on, as when the whole table is logged at once.
        """
        for cam in cameras:
            self._occlusion_paths.add(f"world/cams/{rrd.entity_name(cam)}/occlusion/{rrd.entity_name(estimator)}")

    def log_points(self, points: pd.DataFrame, frames: Sequence[int] | None = None,
                   before: tuple[Sequence[int], pd.DataFrame] | None = None) -> None:
        """Log 3D points (coloured by track) and each track's recent positions as a line strip.

        Parameters
        ----------
        points : DataFrame
            Columns ``frame``, ``point``, ``x``, ``y``, ``z`` (m; rows with NaN are not
            drawn), optionally ``track`` (int; negative or NaN = no track). Without
            ``track`` no line strips are drawn (``point`` numbers points within a frame
            only).
        frames : (n,) int, optional
            The take's frames (default as :meth:`log_detections`): a frame without a
            point gets an empty row, which clears the points of the frame before.

        Raises
        ------
        RecordingError
            For missing columns or bad ``frames``.

        Notes
        -----
        A track's line strip is drawn from the rows of this call only, and
        ``before``: ``(frames, points)``, the take's frames just before this
        call's (at least ``track_history_frames - 1`` of them) and their points,
        so that a take logged in blocks of frames draws the strips of one call
        (give it, empty at first, only for a take with tracks: each block then
        logs its frames' rows of ``world/tracks``, empty or not).
        """
        _require(points, ["frame", "point", "x", "y", "z"], "points")
        rr = self._rr
        finite = np.isfinite(points[["x", "y", "z"]].to_numpy(np.float64)).all(axis=1)
        frames_all = self._covered(points["frame"].to_numpy(np.int64), frames)  # NaN-only frames too
        p = points[finite].sort_values(["frame", "point"], kind="stable")
        fr = p["frame"].to_numpy(np.int64)
        xyz = p[["x", "y", "z"]].to_numpy(np.float64)
        track = p["track"].to_numpy(np.float64) if "track" in p.columns else np.full(len(p), -1.0)
        track = np.where(np.isfinite(track), track, -1).astype(np.int64)
        labels = np.where(track >= 0, np.char.add("track ", track.astype(str)), "untracked")
        self._send("world/points", frames_all, rr.Points3D.columns(
            positions=xyz, colors=rrd.track_colours(track), radii=np.full(len(xyz), self.marker_radius_m),
            labels=labels, show_labels=np.zeros(len(xyz), bool)).partition(_counts(fr, frames_all)))
        tracked = track >= 0
        if not tracked.any() and before is None:
            return
        grid_frames, first, fr_t, xyz_t, track_t = frames_all, 0, fr[tracked], xyz[tracked], track[tracked]
        if before is not None:
            bf = _frame_numbers(before[0], "before frames")
            bp = before[1]
            if len(bp):
                bxyz = bp[["x", "y", "z"]].to_numpy(np.float64)
                btr = bp["track"].to_numpy(np.float64) if "track" in bp.columns else np.full(len(bp), -1.0)
                ok = np.isfinite(bxyz).all(axis=1) & np.isfinite(btr) & (btr >= 0)
                fr_t = np.concatenate([bp["frame"].to_numpy(np.int64)[ok], fr_t])
                xyz_t = np.concatenate([bxyz[ok], xyz_t])
                track_t = np.concatenate([btr[ok].astype(np.int64), track_t])
            grid_frames, first = np.concatenate([bf, frames_all]), len(bf)
        ids, tk = np.unique(track_t, return_inverse=True)
        fk = np.searchsorted(grid_frames, fr_t) if before is None else \
            pd.Index(grid_frames).get_indexer(fr_t)
        grid = np.full((len(grid_frames), len(ids), 3), np.nan)
        grid[fk, tk] = xyz_t
        h = self.options.track_history_frames
        strips, colours, counts = [], [], []
        track_rgb = rrd.track_colours(ids)
        for i in range(first, len(grid_frames)):
            window = grid[max(0, i - h + 1):i + 1]
            seen = np.isfinite(window[..., 0])
            keep = np.flatnonzero(seen.sum(axis=0) >= 2)
            strips.extend(window[seen[:, k], k] for k in keep)
            colours.append(track_rgb[keep])
            counts.append(len(keep))
        if sum(counts) or (before is not None and len(frames_all)):  # a block: its frames' empty rows too
            self._send("world/tracks", frames_all, rr.LineStrips3D.columns(
                strips=strips, colors=np.concatenate(colours)).partition(counts))

    def log_bar(self, bar: pd.DataFrame, frames: Sequence[int] | None = None) -> None:
        """Log the bar as a line strip through its markers, per frame.

        Parameters
        ----------
        bar : DataFrame
            Columns ``frame``, ``x``, ``y``, ``z`` (m): the bar's markers of each frame,
            in order along the bar (rows of a frame keep their order; NaN rows are
            skipped). From a points table: ``points[points.track.isin(bar_tracks)]``.
        frames : (n,) int, optional
            The take's frames (default as :meth:`log_detections`): no strip where the bar
            is not seen.
        """
        _require(bar, ["frame", "x", "y", "z"], "bar")
        frames_all = self._covered(bar["frame"].to_numpy(np.int64), frames)
        b = bar[np.isfinite(bar[["x", "y", "z"]].to_numpy(np.float64)).all(axis=1)]  # unseen markers
        b = b.sort_values("frame", kind="stable")
        seen, start = np.unique(b["frame"].to_numpy(np.int64), return_index=True)
        strips = np.split(b[["x", "y", "z"]].to_numpy(np.float64), start[1:]) if len(b) else []
        self._send("world/bar", frames_all, self._rr.LineStrips3D.columns(
            strips=strips, colors=np.tile((255, 255, 0), (len(strips), 1))).partition(
            np.isin(frames_all, seen).astype(np.int64)))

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
            path = f"metrics/{rrd.entity_name(col)}"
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


def write_recording(path: str | os.PathLike, rig: Rig, *, fps: float,
                    images: Iterable[tuple[int, Mapping[str, np.ndarray]]] | None = None,
                    detections: pd.DataFrame | Mapping[str, pd.DataFrame] | None = None,
                    points: pd.DataFrame | None = None, bar: pd.DataFrame | None = None,
                    metrics: pd.DataFrame | None = None, report: str | None = None,
                    name: str = "take", options: RecordingOptions | None = None,
                    marker_radius_m: float = 0.0125, frames: Sequence[int] | None = None) -> Path:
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
    name, options, marker_radius_m, frames
        As :class:`RecordingWriter` (frames default to those of the images and tables).

    Returns
    -------
    Path
        The file written.
    """
    groups = list(DEFAULT_METRIC_GROUPS)
    if metrics is not None:
        _require(metrics, ["frame"], "metrics")
        for col in metrics.columns.drop("frame"):
            g = rrd.entity_name(col).split("/")[0]
            if g not in groups:
                groups.append(g)
    with RecordingWriter(path, rig, fps=fps, name=name, options=options, metric_groups=groups,
                         marker_radius_m=marker_radius_m, frames=frames) as w:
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
