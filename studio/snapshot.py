"""A still picture of a recording (``.rrd``), drawn with matplotlib: no viewer, display or GPU.

``mocap view FILE.rrd --screenshot-to OUT.png`` uses it where the Rerun viewer cannot
render (and always with ``--screenshot-with summary``). :func:`read_scene` reads back,
with rerun's own reader (:func:`studio.rrd.read_recording`), what the picture shows:
the cameras (``world/cams/<name>``: centre and optical axis), every frame's 3D points
(``world/points``, in their track colours) and the metric time series (``metrics/...``).
:func:`write_snapshot` draws them in four panels: a perspective view, the view from
above (x, y), the view from the side (x, z), and a text summary (the recording's name,
the counts, each metric's median and maximum).

>>> from datasets.rigs import default_studio
>>> import pandas as pd, tempfile, pathlib
>>> from studio.recording import write_recording
>>> pts = pd.DataFrame({"frame": [0, 1], "point": [0, 0], "x": [0.0, 0.1], "y": 0.0, "z": 1.0})
>>> rrd = write_recording(pathlib.Path(tempfile.mkdtemp()) / "take.rrd", default_studio(2),
...                       fps=120.0, points=pts)
>>> scene = read_scene(rrd)
>>> [c.name for c in scene.cameras], scene.points.shape, scene.frames.tolist()
(['cam0', 'cam1'], (2, 3), [0, 1])
>>> write_snapshot(rrd, rrd.with_suffix(".png")).suffix
'.png'
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocap.errors import MocapError
from mocap.files import atomic_path
from studio.rrd import read_recording

__all__ = ["DEFAULT_SIZE", "MAX_POINTS", "CameraPose", "RecordingScene", "SnapshotError", "read_scene",
           "write_snapshot"]

log = logging.getLogger(__name__)

DEFAULT_SIZE = (1600, 1000)
"""Width and height of the picture, pixels."""

MAX_POINTS = 50_000
"""At most this many 3D points are drawn (evenly spaced through the take; the count says so)."""

_MAX_SIDE = 10_000  # pixels: a larger picture is a typo, not a request
_CAMS = "/world/cams/"
_POINTS = "/world/points"
_METRICS = "/metrics/"
_GREY = np.array([153, 153, 153], np.uint8)
_CHILD_FROM_PARENT = 2  # rerun's TransformRelation: 1 ParentFromChild, 2 ChildFromParent


class SnapshotError(MocapError):
    """A picture of a recording cannot be made as asked (its size or its file name)."""


@dataclass(frozen=True, eq=False)
class CameraPose:
    """Where a camera of a recording is and where it looks.

    Attributes
    ----------
    name : str
        The camera's entity name (``world/cams/<name>``).
    centre : ndarray, shape (3,), float64, m
        The centre in world coordinates.
    axis : ndarray, shape (3,), float64
        Unit optical axis (the camera's +z, RDF axes) in world coordinates.
    """

    name: str
    centre: np.ndarray
    axis: np.ndarray


@dataclass(frozen=True, eq=False)
class RecordingScene:
    """What a picture of a recording shows, as read back from the file.

    Attributes
    ----------
    name : str
        The recording's name (``RecordingInfo:name``; the file's stem where there is none).
    cameras : tuple of CameraPose
        In entity order.
    points : ndarray, shape (N, 3), float64, m
        3D points of every frame (at most ``max_points`` of them, evenly spaced).
    colours : ndarray, shape (N, 3), uint8
        Their RGB colours as recorded (grey where the file has none).
    frames : ndarray, shape (N,), int64
        The frame of each point.
    n_points : int
        3D points in the file (``len(points)`` unless they were thinned out).
    n_frames : int
        Frames with a row of 3D points (an empty row counts).
    metrics : dict of str to ndarray, shape (K, 2), float64
        Metric name (the entity path below ``metrics/``) -> rows of (frame, value).
    """

    name: str
    cameras: tuple[CameraPose, ...]
    points: np.ndarray
    colours: np.ndarray
    frames: np.ndarray
    n_points: int
    n_frames: int
    metrics: dict[str, np.ndarray] = field(default_factory=dict)


def _first(table, column: str):
    """The first non-null value of a list column (a list), or None."""
    if column not in table.column_names:
        return None
    for value in table.column(column).to_pylist():
        if value:
            return value[0]
    return None


def _camera(entity: str, table) -> CameraPose | None:
    """The pose of ``world/cams/<name>`` from its Transform3D, or None where it has none."""
    mat, t = _first(table, "Transform3D:mat3x3"), _first(table, "Transform3D:translation")
    if mat is None and t is None:
        return None
    rot = np.eye(3) if mat is None else np.asarray(mat, np.float64).reshape(3, 3).T  # stored column-major
    t = np.zeros(3) if t is None else np.asarray(t, np.float64)
    relation = _first(table, "Transform3D:relation")
    if relation is None or relation == _CHILD_FROM_PARENT:  # X_cam = R X_world + t
        centre, axis = -rot.T @ t, rot.T @ np.array([0.0, 0.0, 1.0])
    else:  # parent from child: X_world = R X_cam + t
        centre, axis = t, rot @ np.array([0.0, 0.0, 1.0])
    return CameraPose(entity[len(_CAMS):], centre, axis / np.linalg.norm(axis))


def _points(table) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(N, 3) positions, (N, 3) uint8 colours, (N,) frames of the ``world/points`` rows; row count."""
    import pyarrow.compute as pc

    positions = table.column("Points3D:positions").combine_chunks()
    counts = pc.fill_null(pc.list_value_length(positions), 0).to_numpy(zero_copy_only=False)
    flat = pc.list_flatten(positions)
    xyz = np.asarray(pc.list_flatten(flat).to_numpy(zero_copy_only=False), np.float64).reshape(-1, 3)
    frames = (table.column("frame").to_numpy() if "frame" in table.column_names
              else np.zeros(table.num_rows, np.int64))
    frames = np.repeat(np.asarray(frames, np.int64), counts)
    colours = np.tile(_GREY, (len(xyz), 1))
    if "Points3D:colors" in table.column_names:
        packed = pc.list_flatten(table.column("Points3D:colors").combine_chunks())
        packed = np.asarray(packed.to_numpy(zero_copy_only=False), np.uint32)
        if len(packed) == len(xyz):  # one 0xRRGGBBAA per point (else: a single colour for all, or none)
            colours = np.stack([(packed >> s) & 0xFF for s in (24, 16, 8)], axis=1).astype(np.uint8)
    return xyz, colours, frames, table.num_rows


def _metric(table) -> np.ndarray:
    """(K, 2) rows of (frame, value) of a ``metrics/...`` entity (rows without a value dropped)."""
    frames = table.column("frame").to_pylist() if "frame" in table.column_names else [0] * table.num_rows
    values = table.column("Scalars:scalars").to_pylist()
    rows = [(f, v[0]) for f, v in zip(frames, values) if f is not None and v]
    return np.array(rows, np.float64).reshape(-1, 2)


def read_scene(path: str | os.PathLike, max_points: int = MAX_POINTS) -> RecordingScene:
    """Read back the cameras, 3D points and metrics of a recording.

    Parameters
    ----------
    path : path
        The ``.rrd`` file.
    max_points : int
        Keep at most this many 3D points, evenly spaced through the take.

    Returns
    -------
    RecordingScene

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    studio.rrd.RecordingError
        If it holds no recording.
    SnapshotError
        If ``max_points`` is not a positive integer.
    """
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 1:
        raise SnapshotError(f"max_points must be a positive integer, got {max_points!r}")
    path = Path(path)
    tables = read_recording(path)
    info = tables.get("/__properties")
    name = (_first(info, "RecordingInfo:name") if info is not None else None) or path.stem
    cameras = tuple(cam for entity, table in tables.items()
                    if entity.startswith(_CAMS) and "/" not in entity[len(_CAMS):]
                    and (cam := _camera(entity, table)) is not None)
    xyz, colours, frames, n_frames = np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64), 0
    if _POINTS in tables and "Points3D:positions" in tables[_POINTS].column_names:
        xyz, colours, frames, n_frames = _points(tables[_POINTS])
    n_points = len(xyz)
    if n_points > max_points:
        keep = np.linspace(0, n_points - 1, max_points).round().astype(np.int64)
        xyz, colours, frames = xyz[keep], colours[keep], frames[keep]
    metrics = {entity[len(_METRICS):]: _metric(table) for entity, table in tables.items()
               if entity.startswith(_METRICS) and "Scalars:scalars" in table.column_names}
    return RecordingScene(str(name), cameras, xyz, colours, frames, n_points, n_frames, metrics)


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
        ok = all(float(v) == int(v) for v in size) and 100 <= min(w, h) and max(w, h) <= _MAX_SIDE
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise SnapshotError(f"picture size must be two whole numbers of pixels from 100 to {_MAX_SIDE} "
                            f"(width, height), got {size!r}")
    return w, h


def _bounds(scene: RecordingScene) -> tuple[np.ndarray, np.ndarray]:
    """Corners (3,) of the box around the points and cameras, m: sides >= 1 m and 0.3 of the longest."""
    parts = [scene.points] + [np.array([c.centre for c in scene.cameras]).reshape(-1, 3)]
    every = np.concatenate(parts) if sum(len(p) for p in parts) else np.zeros((1, 3))
    lo, hi = every.min(axis=0), every.max(axis=0)
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 0.5)
    half = np.maximum(half, 0.3 * half.max()) * 1.08  # no axis a sliver of the others
    return mid - half, mid + half


def _draw_plane(ax, scene: RecordingScene, i: int, j: int, reach: float, names: bool = True) -> None:
    """Points and cameras projected on world axes ``i`` (across) and ``j`` (up), equal scale."""
    if len(scene.points):
        ax.scatter(scene.points[:, i], scene.points[:, j], s=9, c=scene.colours / 255.0,
                   edgecolors="none", zorder=2)
    for cam in scene.cameras:
        c, a = cam.centre, cam.axis * reach
        ax.plot(c[i], c[j], marker="s", color="black", markersize=6, zorder=3)
        ax.annotate("", xy=(c[i] + a[i], c[j] + a[j]), xytext=(c[i], c[j]),
                    arrowprops={"arrowstyle": "->", "color": "0.3"}, zorder=3)
        if names:
            ax.annotate(cam.name, (c[i], c[j]), textcoords="offset points", xytext=(5, 5), fontsize=8)
    axes = "xyz"
    ax.set_xlabel(f"{axes[i]} (m)")
    ax.set_ylabel(f"{axes[j]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, color="0.9")


def _draw_3d(ax, scene: RecordingScene, lo: np.ndarray, hi: np.ndarray, reach: float) -> None:
    if len(scene.points):
        p = scene.points
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=4, c=scene.colours / 255.0, edgecolors="none",
                   depthshade=False)
    for cam in scene.cameras:
        c, a = cam.centre, cam.axis * reach
        ax.scatter(*c, marker="s", color="black", s=20, depthshade=False)
        ax.plot(*np.stack([c, c + a]).T, color="0.3")
        ax.text(*c, " " + cam.name, fontsize=8)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=25, azim=-60)


def _summary(scene: RecordingScene, path: Path) -> str:
    lines = [f"file: {path.name}", f"recording: {scene.name}", f"cameras: {len(scene.cameras)}",
             f"frames with 3D points: {scene.n_frames}",
             f"3D points: {scene.n_points}" + (f" ({len(scene.points)} drawn)"
                                                if len(scene.points) < scene.n_points else "")]
    if len(scene.frames):
        lines.append(f"frames: {scene.frames.min()} to {scene.frames.max()}")
    if scene.metrics:
        lines += ["", "metric: median / max over frames"]
        for name, rows in list(scene.metrics.items())[:14]:
            v = rows[:, 1][np.isfinite(rows[:, 1])]
            lines.append(f"  {name}: " + (f"{np.median(v):.4g} / {v.max():.4g}" if len(v) else "no values"))
        if len(scene.metrics) > 14:
            lines.append(f"  ... and {len(scene.metrics) - 14} more")
    return "\n".join(lines)


def write_snapshot(path: str | os.PathLike, out: str | os.PathLike, size: tuple[int, int] = DEFAULT_SIZE,
                   max_points: int = MAX_POINTS) -> Path:
    """Draw a recording's 3D points and cameras into a PNG (written atomically).

    Parameters
    ----------
    path : path
        The ``.rrd`` file.
    out : path
        The picture to write; it must end in ``.png``.
    size : (int, int)
        Width and height of the picture, pixels (100 to 10000 each).
    max_points : int
        Draw at most this many 3D points (see :func:`read_scene`).

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    SnapshotError
        If ``out`` does not end in ``.png`` or ``size`` is out of range.
    FileNotFoundError, studio.rrd.RecordingError
        If the recording cannot be read.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise SnapshotError(f"the picture must be a .png file, got {out}")
    w, h = _check_size(size)
    path = Path(path)
    scene = read_scene(path, max_points)
    lo, hi = _bounds(scene)
    reach = 0.12 * float(np.max(hi - lo))  # length of the drawn optical axes, m

    dpi = 100
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2)
    _draw_3d(fig.add_subplot(grid[0, 0], projection="3d"), scene, lo, hi, reach)
    top = fig.add_subplot(grid[0, 1])
    _draw_plane(top, scene, 0, 1, reach)
    top.set_title("from above")
    side = fig.add_subplot(grid[1, 0])
    _draw_plane(side, scene, 0, 2, reach, names=False)  # the ring's names overlap here
    side.set_title("from the side (looking along +y)")
    text = fig.add_subplot(grid[1, 1])
    text.axis("off")
    text.text(0.0, 1.0, _summary(scene, path), va="top", ha="left", family="monospace", fontsize=10,
              transform=text.transAxes)
    if not len(scene.points):
        text.text(0.0, 0.05, "no 3D points in this recording", color="firebrick", transform=text.transAxes)
    fig.suptitle(f"{path.name}: every frame's 3D points (track colours) and the cameras (squares, "
                 f"optical axes)", fontsize=12)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    log.info("wrote %s: %d cameras, %d of %d 3D points", out, len(scene.cameras), len(scene.points),
             scene.n_points)
    return out
