"""The ``.rrd`` side of a recording: what it holds, its blueprint, and reading it back.

:mod:`studio.recording` writes a take; this module holds what the writer and its
readers share: the layout below, the colours, the blueprint the viewer opens with
(and saving it into the file), :func:`chosen_hypotheses` (which of an occluded blob's
two centres the 3D stage used, the mark drawn on it), and :func:`read_recording`,
which reads a file back with rerun's own reader so that tests and users can check
what a recording holds. ``studio.recording`` re-exports the public names.

Entities (rerun-sdk 0.41; the API changes between minor versions, so the
suite pins it):

- ``world``: world axes, right-handed, z up (``ViewCoordinates.RIGHT_HAND_Z_UP``).
- ``world/cams/<name>``: the camera, static: a ``Transform3D`` with
  ``relation=ChildFromParent``, ``translation=t`` and ``mat3x3=R`` (camera-from-world,
  ``X_cam = R X_world + t``, as docs/conventions.md fixes) and a ``Pinhole`` with RDF camera
  axes. Rerun puts the centre of the top-left pixel at (0.5, 0.5) (rerun-io/rerun#3896)
  where OpenCV and the suite put it at (0, 0): every 2D position, and the pinhole's
  principal point, is logged shifted by +0.5 px so that points sit on their pixels.
  The pinhole has no distortion: where the viewer maps between 3D and a camera's
  image (3D points added to a camera view; the image drawn on the camera's frustum)
  it is off by the lens distortion, up to about 20 px at the corners of the default
  studio's images and about 1 px within 300 px of the centre. The logged 2D positions
  themselves are exact (distorted pixels, as detected).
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

The per-frame entities (detections, occlusion, points, tracks, bar) have one row for
every frame of the take, an empty one where there is nothing that frame: the viewer
shows an entity's latest row at or before the current time, so without it the points
of an earlier frame would stay on screen. Every rig camera gets its detection rows,
empty where it sees nothing; occlusion entities exist from a camera's first occluded
blob.

Time lines: ``frame`` (sequence) and ``time`` (seconds since frame 0, ``frame / fps``).
Nothing wall-clock is logged (no ``log_time``, no recording start time) and the
recording and blueprint ids derive from the recording's name, so the same input gives
the same content; the bytes still differ, as the chunk and row ids rerun generates
(TUIDs) are not reproducible.

>>> from datasets.rigs import default_studio
>>> import pandas as pd, tempfile, pathlib
>>> from studio.recording import write_recording
>>> pts = pd.DataFrame({"frame": [0, 1], "point": [0, 0], "x": [0.0, 0.1], "y": 0.0, "z": 1.0})
>>> out = write_recording(pathlib.Path(tempfile.mkdtemp()) / "take.rrd", default_studio(2),
...                       fps=120.0, points=pts)
>>> rec = read_recording(out)
>>> rec["/world/points"].column("frame").to_pylist()
[0, 1]
"""

from __future__ import annotations

import colorsys
import os
import re
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import pandas as pd

from mocap.errors import MocapError

if TYPE_CHECKING:
    import pyarrow as pa
    import rerun.blueprint

__all__ = ["ALTERNATIVE", "APPLICATION_ID", "CHOSEN", "DEFAULT_METRIC_GROUPS", "LINK", "NAMESPACE",
           "PIXEL_OFFSET", "PRIMARY", "RecordingError", "chosen_hypotheses", "entity_name",
           "estimator_colour", "read_recording", "recording_blueprint", "save_with_blueprint",
           "track_colours"]

DEFAULT_METRIC_GROUPS = ("bar_length_error_mm", "cross_ratio", "reprojection_rms_px")
"""Metric groups the blueprint plots, one time-series view each (``metrics/<group>``)."""

APPLICATION_ID = "mocap"
"""Rerun application id of every recording of the suite (the viewer keys blueprints by it)."""

PIXEL_OFFSET = 0.5
"""Added to every 2D position: Rerun's pixel centres are at half-integers, ours at integers."""

NAMESPACE = uuid.UUID("6f1d3a52-8a3e-4d5e-9b57-6d6f63617000")
"""UUID namespace of the recording, blueprint and view ids (``uuid5`` of the recording's name)."""

_SAFE = re.compile(r"[^A-Za-z0-9_.\-/]")

PRIMARY, ALTERNATIVE, CHOSEN, LINK = (255, 150, 30), (60, 150, 255), (255, 255, 255), (200, 200, 200)
_PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
            (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]
"""Colours (RGB): an occluded blob's primary and alternative centres, the chosen one, the link."""


class RecordingError(MocapError):
    """Input to a recording is invalid (the message names the table, column or camera)."""


def entity_name(name: object) -> str:
    """A camera, estimator or metric name as an entity path part (other characters become ``_``).

    >>> entity_name("cam 0"), entity_name("reprojection_rms_px/cam0"), entity_name("")
    ('cam_0', 'reprojection_rms_px/cam0', '_')
    """
    return _SAFE.sub("_", str(name)).strip("/") or "_"


def estimator_colour(name: str) -> tuple[int, int, int]:
    """A fixed colour per estimator: its place in ``detect.ESTIMATORS``, else a name hash."""
    from detect import ESTIMATORS

    i = ESTIMATORS.index(name) if name in ESTIMATORS else int(uuid.uuid5(NAMESPACE, name)) % 97
    return _PALETTE[i % len(_PALETTE)]


def track_colours(ids: np.ndarray) -> np.ndarray:
    """(N,) int track ids -> (N, 3) uint8 colours, golden-ratio hues; negative ids grey."""
    ids = np.asarray(ids, dtype=np.int64)
    hues = np.mod(np.maximum(ids, 0) * 0.618033988749895, 1.0)
    table = {h: colorsys.hsv_to_rgb(h, 0.75, 1.0) for h in np.unique(hues)}
    rgb = np.array([table[h] for h in hues]).reshape(-1, 3)
    rgb[ids < 0] = 0.6
    return np.round(255 * rgb).astype(np.uint8)


def save_with_blueprint(rec, path: Path, blueprint) -> None:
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


def recording_blueprint(cameras: Sequence[str], metric_groups: Sequence[str] = DEFAULT_METRIC_GROUPS,
                        name: str = "take") -> rerun.blueprint.Blueprint:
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
        A grid of the camera views (about square: 3 x 3 for 8 cameras) on the left;
        on the right a tab of the 3D view and the report above one plot per group.
    """
    import rerun.blueprint as rrb

    cams = [rrb.Spatial2DView(origin=f"world/cams/{entity_name(c)}", name=str(c)) for c in cameras]
    grid = rrb.Grid(*cams, grid_columns=max(1, int(np.ceil(np.sqrt(len(cams))))), name="cameras")
    view3d = rrb.Spatial3DView(origin="world", name="3D")
    report = rrb.TextDocumentView(origin="report", name="report")
    plots = [rrb.TimeSeriesView(origin=f"metrics/{entity_name(g)}", name=str(g)) for g in metric_groups]
    right = rrb.Vertical(rrb.Tabs(view3d, report, name="3D / report"), *plots,
                         row_shares=[3] + [1] * len(plots))
    root = rrb.Horizontal(grid, right, column_shares=[3, 2])
    parts, k = [root], 0
    while k < len(parts):  # every view and container, breadth first: ids from the name
        parts[k].id = uuid.uuid5(NAMESPACE, f"{name}/blueprint/{k}")
        if isinstance(parts[k], rrb.Container):
            parts.extend(parts[k].contents)
        k += 1
    return rrb.Blueprint(root, collapse_panels=True)


def chosen_hypotheses(detections: pd.DataFrame, observations: pd.DataFrame) -> pd.DataFrame:
    """The detections with ``chosen_alt``: whether the 3D stage used a blob's alternative centre.

    Parameters
    ----------
    detections : DataFrame
        The detections table given to ``triangulate.reconstruct`` (``blob_id``,
        else row positions as ids).
    observations : DataFrame
        The views its points used (``blob_id``, ``used_alt``): the
        reconstruction's observations table.

    Returns
    -------
    DataFrame
        A copy of ``detections`` with the bool column ``chosen_alt`` (False for blobs no
        point used).

    Raises
    ------
    RecordingError
        If ``observations`` lacks its columns or names a blob the detections do not have.
    """
    from triangulate import TriangulationInputError, blob_ids, blob_rows

    missing = [c for c in ("blob_id", "used_alt") if c not in observations.columns]
    if missing:
        raise RecordingError(f"observations lack column(s) {missing} (not a reconstruction's observations)")
    chosen = np.zeros(len(detections), bool)
    try:
        rows = blob_rows(blob_ids(detections), observations["blob_id"].to_numpy(np.int64))
    except TriangulationInputError as e:
        raise RecordingError(f"observations do not belong to these detections: {e}") from None
    chosen[rows] = observations["used_alt"].to_numpy(bool)
    return detections.assign(chosen_alt=chosen)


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
        so equal content gives equal tables. A component column holds one list per row
        (an empty list where the writer cleared the entity for that frame).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    RecordingError
        If ``store`` is neither kind, or the file holds no store of that kind.
    """
    import pyarrow as pa
    from rerun.chunk import RrdReader

    if store not in ("recording", "blueprint"):
        raise RecordingError(f"store must be 'recording' or 'blueprint', got {store!r}")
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
