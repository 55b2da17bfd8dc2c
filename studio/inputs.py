"""The inputs of a run, opened and checked before any stage starts.

Every command reads its inputs through these functions, so a missing file, an
empty take, a calibration without one of the take's cameras, images of another
size than the calibrated cameras', or a detections table that does not fit
the take is refused with one clear error before any work (and before any
output is written).

- :func:`open_input`: a take folder, image folder or video set;
- :func:`load_calibration` / :func:`rig_for_take`: a calibration for a take's cameras;
- :func:`check_image_sizes`: the take's images against the calibrated sizes;
- :func:`check_detections` / :func:`read_detections`: a detections table for a take;
- :func:`take_config`: the run config completed from the take (frame rate, marker size);
- :func:`initial_cameras`: the intrinsic guesses a calibration starts from;
- :func:`calibration_plan`: the wand, the L-frame and their frames, from the take or given.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pandas as pd

from calib import Camera, Rig
from mocap.errors import MocapError
from mocap.files import read_table
from studio.config import RunConfig

__all__ = ["CalibrationPlan", "RunInputError", "calibration_plan", "check_detections", "check_image_sizes",
           "initial_cameras", "iter_detections", "load_calibration", "open_input", "read_detections",
           "open_take_with_rig", "rig_for_take", "table_cameras", "table_frames", "take_config", "take_rig",
           "UnsortedTableError"]


class RunInputError(MocapError):
    """An input of a run is unusable (the message names it and what is wrong)."""


def open_input(path: str | os.PathLike, what: str = "take"):
    """Open a take folder, image folder or video set; refuse a missing or empty one.

    Returns
    -------
    datasets.takes.Take

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    RunInputError
        If it has no frames or no cameras.
    """
    from datasets.takes import open_take

    path = Path(path)
    if not os.path.lexists(path):
        raise FileNotFoundError(f"{what} not found: {path}")
    take = open_take(path)
    if len(take) == 0 or not take.cameras:
        raise RunInputError(f"{what} {path} is empty: no frames or no cameras")
    return take


def rig_for_take(rig: Rig, cameras: Sequence[str], what: str, take_path: Any = "the take") -> Rig:
    """The rig's cameras of a take, in the take's order.

    Raises
    ------
    RunInputError
        If a camera of the take is not in the rig.
    """
    missing = [c for c in cameras if c not in rig]
    if missing:
        raise RunInputError(f"{what} has no camera(s) {missing} of {take_path} (it has {rig.names})")
    return Rig(tuple(rig[c] for c in cameras), metadata=rig.metadata)


def load_calibration(path: str | os.PathLike, cameras: Sequence[str] | None = None,
                     take_path: Any = "the take") -> Rig:
    """Read a calibration file (any format :func:`calib.read_calibration` knows), restricted to ``cameras``.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    calib.RigFileError
        If it does not load (the message names the file and the field).
    RunInputError
        If a camera of the take is not in it.
    """
    from calib import read_calibration

    rig = read_calibration(path)
    if cameras is None:
        return rig
    return rig_for_take(rig, cameras, f"calibration {path}", take_path)


def check_image_sizes(take, rig: Rig, what: str) -> None:
    """Refuse a take whose images are not the calibrated cameras' size (camera and both sizes named).

    A take folder's manifest gives the sizes; otherwise one image of each
    camera is read.

    Raises
    ------
    RunInputError
    """
    sizes = take.manifest.get("image_size") or {}
    for cam in rig:
        size = sizes.get(cam.name)
        if size is None:
            h, w = take.image(cam.name, take.frames[0]).shape[:2]
            size = [w, h]
        if list(size) != [cam.width, cam.height]:
            raise RunInputError(f"camera {cam.name!r}: the images of {take.path} are {size[0]} x "
                                f"{size[1]} px but {what} has {cam.width} x {cam.height}")


def take_rig(take, calibration: str | os.PathLike | None, source: str | os.PathLike):
    """The rig of a take: its calibration file, else the take's own ``rig.toml``.

    A calibration file is checked against the take's cameras and image sizes
    (:func:`load_calibration`, :func:`check_image_sizes`).

    Raises
    ------
    RunInputError
        No calibration given and the take has no ``rig.toml``; or a camera or
        image size that does not match.
    """
    if calibration is not None:
        rig = load_calibration(calibration, list(take.cameras), take.path)
        check_image_sizes(take, rig, f"calibration {calibration}")
        return rig
    if take.rig is not None:
        return rig_for_take(take.rig, list(take.cameras), f"{take.path}/rig.toml", take.path)
    raise RunInputError(f"{source} has no rig.toml: pass --calibration")


def check_detections(det: pd.DataFrame, cameras: Sequence[str], frames: Sequence[int] | None,
                     what: str) -> pd.DataFrame:
    """Check a detections table against a take; return it sorted by frame, with ``blob_id``.

    Parameters
    ----------
    det : DataFrame
        ``frame``, ``camera``, ``x``, ``y`` (px) at least; ``blob_id`` (unique)
        if it has one, else the row positions become the ids.
    cameras : sequence of str
        The take's (or calibration's) cameras.
    frames : sequence of int or None
        The take's frames (None: any).

    Raises
    ------
    RunInputError
        A missing column, a camera or frame not in the take, repeated blob ids,
        or no blob at all.
    """
    from triangulate import TriangulationInputError, blob_ids

    missing = [c for c in ("frame", "camera", "x", "y") if c not in det.columns]
    if missing:
        raise RunInputError(f"{what}: missing column(s) {missing}")
    if not len(det):
        n_frames = f"the {len(frames)}" if frames is not None else "any of the"
        raise RunInputError(f"{what}: no blobs detected in {n_frames} frames x {len(cameras)} cameras "
                            "(an empty take: check the threshold and exposure)")
    unknown = sorted(set(map(str, pd.unique(det["camera"]))) - set(cameras))
    if unknown:
        raise RunInputError(f"{what}: camera(s) {unknown} are not in the take (cameras {list(cameras)})")
    if frames is not None:
        extra = np.setdiff1d(det["frame"].to_numpy(np.int64), np.asarray(frames, np.int64))
        if len(extra):
            raise RunInputError(f"{what}: frame(s) {extra[:5].tolist()} are not in the take")
    try:
        ids = blob_ids(det)
    except TriangulationInputError as e:
        raise RunInputError(f"{what}: {e}") from None
    return det.assign(blob_id=ids).sort_values("frame", kind="stable").reset_index(drop=True)


def read_detections(path: str | os.PathLike, cameras: Sequence[str], frames: Sequence[int] | None,
                    what: str = "detections") -> pd.DataFrame:
    """Read a detections table (Parquet) and :func:`check_detections` it.

    Raises
    ------
    FileNotFoundError, mocap.files.TableError, RunInputError
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    return check_detections(read_table(path), cameras, frames, f"{what} {path}")


class UnsortedTableError(RunInputError):
    """A detections table whose rows are not in frame order (it cannot be streamed)."""


def iter_detections(path: str | os.PathLike, cameras: Sequence[str], chunk_frames: int,
                    what: str = "detections", batch_rows: int = 65_536) -> Iterator[pd.DataFrame]:
    """A detections table (Parquet) read a batch of rows at a time, as chunks of whole frames.

    The rows of a frame may straddle two batches: they are carried to the
    next chunk. Each chunk is :func:`check_detections`-ed.

    Parameters
    ----------
    path : path-like
        A table sorted by frame (as ``mocap detect`` writes it).
    cameras : sequence of str
        The calibration's cameras.
    chunk_frames : int
        Frames per chunk (>= 1; the last may have fewer).
    batch_rows : int
        Rows read at a time.

    Yields
    ------
    DataFrame
        ``chunk_frames`` consecutive frames of the table, sorted by frame.

    Raises
    ------
    FileNotFoundError
    mocap.files.TableError
        Not a readable Parquet file (a corrupt one, at the open or mid-file).
    RunInputError
        A chunk size below 1, a missing column, an unknown camera, a table
        not sorted by frame (:class:`UnsortedTableError`).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mocap.files import TableError
    from triangulate.stream import StreamError, check_chunk_frames

    try:
        n = check_chunk_frames(chunk_frames, "--chunk-frames")
    except StreamError as e:
        raise RunInputError(str(e)) from None
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowException) as e:
        raise TableError(f"{path} is not a readable Parquet table ({e})") from None
    missing = [c for c in ("frame", "camera", "x", "y") if c not in pf.schema_arrow.names]
    if missing:
        raise RunInputError(f"{what} {path}: missing column(s) {missing}")
    carry = None
    last = None
    any_rows = False

    def batches() -> Iterator[pd.DataFrame]:
        # a reader a row group: one reader over the whole file kept Arrow memory as it went
        # (pyarrow 26: +32 MB every 1.3 M rows, ~25 B a row read): memory grew with the take
        try:
            for g in range(pf.num_row_groups):
                for b in pf.iter_batches(batch_size=batch_rows, row_groups=[g]):
                    yield b.to_pandas()
        except (OSError, pa.ArrowException) as e:
            raise TableError(f"{path} is not a readable Parquet table ({e})") from None

    for df in batches():
        if not len(df):
            continue
        f = df["frame"].to_numpy(np.int64)
        back = np.flatnonzero(np.diff(f) < 0)
        if len(back) or (last is not None and f[0] < last):
            at, before = (int(f[back[0] + 1]), int(f[back[0]])) if len(back) else (int(f[0]), last)
            raise UnsortedTableError(f"{what} {path}: rows not sorted by frame (frame {at} after {before}); "
                                     "streaming needs the frame order mocap detect writes (sort it)")
        last = int(f[-1])
        df = pd.concat([carry, df], ignore_index=True) if carry is not None else df
        f = df["frame"].to_numpy(np.int64)
        starts = np.flatnonzero(np.r_[True, f[1:] != f[:-1]])
        while len(starts) > n:  # whole chunks; the last frame may go on in the next batch
            cut = int(starts[n])
            any_rows = True
            yield check_detections(df.iloc[:cut], cameras, None, f"{what} {path}")
            df, f = df.iloc[cut:].reset_index(drop=True), f[cut:]
            starts = starts[n:] - cut
        carry = df
    if carry is not None and len(carry):
        any_rows = True
        yield check_detections(carry, cameras, None, f"{what} {path}")
    if not any_rows:
        raise RunInputError(f"{what} {path}: no blobs (an empty table)")


def table_cameras(path: str | os.PathLike) -> set[str]:
    """The cameras a detections table names, read a row group at a time (its ``camera`` column only).

    Raises
    ------
    mocap.files.TableError
        Not a readable Parquet file.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mocap.files import TableError

    out: set[str] = set()
    try:
        pf = pq.ParquetFile(path)
        for g in range(pf.num_row_groups):
            col = pf.read_row_group(g, columns=["camera"]).column(0)
            out |= {str(c) for c in col.unique().to_pylist() if c is not None}
    except (OSError, pa.ArrowException) as e:
        raise TableError(f"{path} is not a readable Parquet table ({e})") from None
    return out


def table_frames(path: str | os.PathLike) -> int | None:
    """Frames a detections table spans (last - first + 1), from its row groups' statistics (None: unknown)."""
    import pyarrow.parquet as pq

    try:
        md = pq.ParquetFile(path).metadata
        col = md.schema.names.index("frame")
        lo = min(md.row_group(g).column(col).statistics.min for g in range(md.num_row_groups))
        hi = max(md.row_group(g).column(col).statistics.max for g in range(md.num_row_groups))
    except (OSError, ValueError, AttributeError, TypeError):
        return None
    return int(hi) - int(lo) + 1


def take_config(take, config: RunConfig) -> RunConfig:
    """The config with the frame rate resolved and, for a simulated take, its markers' size.

    Raises
    ------
    RunInputError
        If neither the config nor the take gives a frame rate.
    """
    fps = config.run.fps or take.fps
    if not fps:
        raise RunInputError(f"the frame rate of {take.path} is unknown: set [run] fps in the run config "
                            "(or --fps)")
    params = take.manifest.get("params") or {}
    wand = config.wand
    radius = params.get("marker_radius_m")
    if radius:  # a simulated take says how large its markers are
        wand = dataclasses.replace(wand, marker_diameter_m=2.0 * float(radius))
    elif params.get("marker_diameter_m"):
        wand = dataclasses.replace(wand, marker_diameter_m=float(params["marker_diameter_m"]))
    return dataclasses.replace(config, run=dataclasses.replace(config.run, fps=float(fps)), wand=wand)


def open_take_with_rig(source: str | os.PathLike, config: RunConfig,
                       calibration: str | os.PathLike | None = None):
    """A take opened, the run config completed from it and its rig: what a run on images starts with.

    :func:`open_input`, :func:`take_config` and :func:`take_rig` in turn.

    Returns
    -------
    take : Take
    config : RunConfig
    rig : Rig

    Raises
    ------
    FileNotFoundError, RunInputError, calib.RigFileError
    """
    take = open_input(source)
    config = take_config(take, config)
    return take, config, take_rig(take, calibration, source)


def initial_cameras(take=None, *, nominal: Rig | None = None, focal_px: float | None = None,
                    focal_error: float = 0.0) -> list[Camera]:
    """Intrinsic guesses as an operator has them: the lens's focal length, nothing else.

    Parameters
    ----------
    take : Take, optional
        Its ``rig.toml`` (the focal lengths and sizes of its cameras), else one
        image of each camera for the size.
    nominal : Rig, optional
        Cameras standing for the lens data (default the take's rig).
    focal_px : float, optional
        One focal length for every camera, px (overrides the rig's).
    focal_error : float
        Relative error applied to the focal length (``fx * (1 + focal_error)``;
        the demo's guess).

    Returns
    -------
    list of Camera
        Principal point at the image centre, no distortion, identity pose.

    Raises
    ------
    RunInputError
        If no focal length is known.
    """
    nominal = nominal if nominal is not None else getattr(take, "rig", None)
    names = list(take.cameras) if take is not None else list(nominal.names)
    if nominal is None and focal_px is None:
        raise RunInputError("no focal-length guess: give --focal-px or --initial (the take has no rig file)")
    cams = []
    for name in names:
        if nominal is not None and name in nominal:
            size = nominal[name].size
            f = float(nominal[name].K[0, 0])
        else:
            h, w = take.image(name, take.frames[0]).shape[:2]
            size, f = (w, h), float(focal_px)
        if focal_px is not None:
            f = float(focal_px)
        f *= 1.0 + focal_error
        w, h = size
        K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
        cams.append(Camera(name, size, K=K))
    return cams


@dataclass(frozen=True)
class CalibrationPlan:
    """What a calibration take holds: the wand, its frames, the L-frame and its frames.

    Attributes
    ----------
    offsets_m : tuple of float
        The wand's marker positions along it, m.
    wand_frames : list of int or None
        Frames of the waved wand (None: every frame not the L-frame's).
    lframe : calib.floor.LFrame or None
    lframe_frames : list of int or None
    """

    offsets_m: tuple[float, ...]
    wand_frames: list[int] | None
    lframe: Any
    lframe_frames: list[int] | None


def calibration_plan(take, config: RunConfig, *, offsets_m: Sequence[float] | None = None,
                     wand_frames: Sequence[int] | None = None, lframe_frames: Sequence[int] | None = None,
                     lframe_xy_m: Sequence[Sequence[float]] | None = None,
                     lframe_height_m: float | None = None) -> CalibrationPlan:
    """The calibration plan of a take: what is given, else the take's manifest, else the config.

    A simulated calibration take's manifest says everything (``params``:
    ``wand_offsets_m``, ``segments``, ``lframe_xy_m``, ...); a real take's
    wand comes from ``[wand]`` and its L-frame from the arguments.

    Raises
    ------
    RunInputError
        L-frame positions without their height.
    """
    from calib.floor import LFrame

    params = take.manifest.get("params") or {}
    segments = getattr(getattr(take, "scene", None), "segments", {}) or params.get("segments") or {}
    offsets = tuple(offsets_m or params.get("wand_offsets_m") or config.wand.offsets_m)
    wf = list(wand_frames) if wand_frames else (list(range(*segments["wand"])) if "wand" in segments
                                                 else None)
    lf = list(lframe_frames) if lframe_frames else (list(range(*segments["lframe"])) if "lframe" in segments
                                                     else None)
    lframe = None
    xy = lframe_xy_m or params.get("lframe_xy_m")
    if xy:
        h = lframe_height_m
        if h is None and lframe_xy_m:
            raise RunInputError("--lframe-xy needs --lframe-height (marker centres above the floor, m)")
        if h is None:
            h = params.get("lframe_base_m", 0.0) + params.get("marker_diameter_m", 0.0) / 2
        lframe = LFrame.from_xy(xy, h)
    return CalibrationPlan(offsets, wf, lframe, lf)
