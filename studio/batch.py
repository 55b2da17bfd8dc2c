"""A lab's session as one run: every take of a session folder, restartable, one summary table.

:func:`run_batch` (``mocap batch``) finds the takes of a session folder (each
subfolder :func:`datasets.takes.open_take` opens: a take folder, an image
folder or a folder of videos; hidden folders and the output folder are left
out), runs :func:`studio.runs.run_take` on each into ``OUT/<take name>/`` and
writes ``OUT/summary.md`` and ``OUT/summary.csv``: one row a take.

Restartable. A take's *input key* is the SHA-256 of

- every file of the take folder: its path in the folder, its size and its
  modification time (ns); and the content of every file but the images
  (files up to 2 MiB whole, larger ones their first and last MiB: a video's
  header and end). An image folder's frames are not read: checking a
  finished take of a million images costs a million ``stat`` calls, not a
  read of the take;
- the run config (every key, defaults included), the calibration file's
  whole content, the marker sets, and the suite's version.

A take that finishes writes its key and its summary row to
``OUT/<take>/.done`` after its outputs are in place (``run_take`` moves them
in all together). A later run skips a take whose ``.done`` holds the same key;
a killed run leaves no ``.done`` for the take it was in (nor half of its
outputs), so it runs again. Touching a file (its mtime), editing the config
or recalibrating reruns the takes concerned, and only those.

A take that fails (a corrupt image, a camera missing from the calibration)
is listed with the one line of its error; the others run on. Takes run one
after another (``workers=1``), on a pool of local processes (several at
once, each detecting in one process) or as tasks of a Dask cluster
(``scheduler``, :mod:`studio.executors`); each take's outputs are the same
bytes whichever.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

import pandas as pd

from mocap.errors import MocapError
from mocap.files import write_atomic
from studio.config import RunConfig

__all__ = ["DONE_FILE", "SUMMARY_COLUMNS", "BatchResult", "SessionError", "TakeTask", "find_takes",
           "input_key", "run_batch", "take_fingerprint"]

log = logging.getLogger(__name__)

DONE_FILE = ".done"
"""The file of a finished take's output folder: its input key and summary row (JSON)."""

SUMMARY_COLUMNS = ("take", "status", "frames", "cameras", "blobs_per_image", "points_per_frame",
                   "markers_per_frame", "tracks", "recall", "ghosts", "reprojection_rms_px", "cpu_s",
                   "wall_s", "reason")
"""Columns of ``summary.csv``: ``recall`` and ``ghosts`` (fractions) and ``markers_per_frame``
only for takes with the simulator's truth; ``cpu_s`` and ``wall_s`` are the take's
run when it ran (the recorded ones when ``status`` is ``skipped``)."""

_MIB = 1 << 20
_KEY_VERSION = "mocap-batch 1"

Say = Callable[[str], None]


class SessionError(MocapError):
    """A session folder that cannot be processed (missing, not a folder, no take in it)."""


# ---------------------------------------------------------------------- the inputs' key
def _file_digest(h: "hashlib._Hash", path: Path, name: str) -> None:
    from datasets.sources import IMAGE_EXTENSIONS

    st = path.stat()
    h.update(f"{name}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        return
    with open(path, "rb") as f:
        if st.st_size <= 2 * _MIB:
            h.update(f.read())
        else:
            h.update(f.read(_MIB))
            f.seek(-_MIB, os.SEEK_END)
            h.update(f.read(_MIB))


def take_fingerprint(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a take's files: path, size, mtime (ns); content but for images (<= 2 MiB, else ends).

    ``path`` may be a folder (every file under it, hidden ones left out) or one file.
    """
    path = Path(path)
    h = hashlib.sha256()
    if path.is_file():
        _file_digest(h, path, path.name)
        return h.hexdigest()
    files = []
    for root, dirs, names in os.walk(path):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        files += [Path(root) / n for n in names if not n.startswith(".")]
    for f in sorted(files, key=lambda p: p.relative_to(path).as_posix()):
        _file_digest(h, f, f.relative_to(path).as_posix())
    return h.hexdigest()


def input_key(take_path: str | os.PathLike, config: RunConfig, calibration: str | os.PathLike,
              marker_sets: Sequence[str] = (), marker_set_files: Sequence[str | os.PathLike] = ()) -> str:
    """The input key of a take's run: its files, the config, the calibration, the marker sets (hex)."""
    from mocap import __version__

    doc = {"version": _KEY_VERSION, "suite": __version__, "take": take_fingerprint(take_path),
           "config": config.to_dict(),
           "calibration": hashlib.sha256(Path(calibration).read_bytes()).hexdigest(),
           "marker_sets": list(marker_sets),
           "marker_set_files": [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in marker_set_files]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


# ---------------------------------------------------------------------- the session's takes
def find_takes(session: str | os.PathLike, exclude: Sequence[str | os.PathLike] = ()
               ) -> tuple[list[Path], dict[str, str]]:
    """The takes of a session folder, and the subfolders that are not takes with the reason.

    Parameters
    ----------
    session : path-like
    exclude : sequence of path-like
        Folders to leave out (the output folder, when it is inside the session).

    Returns
    -------
    takes : list of Path
        Subfolders :func:`studio.inputs.open_input` opens, by name.
    others : dict of str to str
        The other subfolders' names and the one line of why they do not open.

    Raises
    ------
    SessionError
        A missing session folder, or a file.
    """
    from studio.inputs import open_input

    session = Path(session)
    if not session.exists():
        raise SessionError(f"session folder not found: {session}")
    if not session.is_dir():
        raise SessionError(f"session {session} is not a folder (expected a folder of takes)")
    skip = {Path(p).resolve() for p in exclude}
    takes, others = [], {}
    for sub in sorted(p for p in session.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if sub.resolve() in skip:
            continue
        try:
            open_input(sub)
        except (MocapError, OSError) as e:
            others[sub.name] = _one_line(e)
            continue
        takes.append(sub)
    return takes, others


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


# ---------------------------------------------------------------------- one take (a task)
@dataclass(frozen=True)
class TakeTask:
    """One take's run, sent to a worker (picklable: paths as absolute strings).

    Attributes
    ----------
    take, out, calibration : str
        The take folder, its output folder, the calibration file.
    config : RunConfig
    key : str
        The input key (:func:`input_key`) written to ``.done`` when it finishes.
    workers : int
        Detection processes of this take.
    marker_sets : tuple of str
    marker_set_files : tuple of str
    """

    take: str
    out: str
    calibration: str
    config: RunConfig
    key: str
    workers: int = 1
    marker_sets: tuple[str, ...] = ()
    marker_set_files: tuple[str, ...] = ()


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _row(run) -> dict[str, Any]:
    fig = run.figures  # the report's numbers: a streamed run holds no table
    n_frames = max(len(run.take.frames), 1)
    summary = run.summary
    return {"frames": len(run.take.frames), "cameras": len(run.rig),
            "blobs_per_image": fig.blobs / (n_frames * max(len(run.rig), 1)),
            "points_per_frame": fig.measured / n_frames,
            "markers_per_frame": summary.markers / n_frames if summary is not None else math.nan,
            "tracks": int(fig.tracks["tracks"]),
            "recall": float(summary.reconstructed) if summary is not None else math.nan,
            "ghosts": float(summary.ghosts) if summary is not None else math.nan,
            "reprojection_rms_px": fig.point_rms_px}


def run_take_task(task: TakeTask) -> dict[str, Any]:
    """Run one take (:func:`studio.runs.run_take`) and write its ``.done``; its summary row.

    Any error of the take is caught and becomes the row's ``reason`` (status
    ``failed``); the previous outputs then stay as they were, without ``.done``.
    """
    from studio.runs import run_take

    name = Path(task.take).name
    t0, c0 = time.perf_counter(), _cpu_s()
    done = Path(task.out) / DONE_FILE
    try:
        done.unlink(missing_ok=True)  # the folder's outputs are not these inputs' any more
        run = run_take(task.take, task.out, task.config, calibration=task.calibration,
                       workers=task.workers, marker_sets=task.marker_sets,
                       marker_set_files=task.marker_set_files, progress=False)
        row = {"take": name, "status": "done", **_row(run)}
    except Exception as e:  # a take's failure is its row's, never the session's
        log.info("take %s failed", name, exc_info=True)
        return {"take": name, "status": "failed", "cpu_s": _cpu_s() - c0,
                "wall_s": time.perf_counter() - t0, "reason": _one_line(e)}
    row.update(cpu_s=_cpu_s() - c0, wall_s=time.perf_counter() - t0, reason="")
    record = {"key": task.key, "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "row": row}
    write_atomic(done, json.dumps(record, indent=1, allow_nan=True))
    return row


def _recorded(out: Path, key: str) -> dict[str, Any] | None:
    """The row recorded in ``out/.done`` when its key is ``key``, else None."""
    try:
        record = json.loads((out / DONE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("key") != key or not isinstance(record.get("row"), dict):
        return None
    return dict(record["row"], status="skipped", reason=f"unchanged since {record.get('finished', '?')}")


# ---------------------------------------------------------------------- the session
@dataclass
class BatchResult:
    """A session's run.

    Attributes
    ----------
    summary : DataFrame
        One row a take (and a subfolder that is not a take), :data:`SUMMARY_COLUMNS`, by name.
    files : dict of str to Path
        ``summary_md`` and ``summary_csv``.
    """

    summary: pd.DataFrame
    files: dict[str, Path]

    @property
    def failed(self) -> int:
        """Takes that failed."""
        return int((self.summary["status"] == "failed").sum())


def run_batch(session: str | os.PathLike, calibration: str | os.PathLike, out_dir: str | os.PathLike,
              config: RunConfig | None = None, *, workers: int | None = None, scheduler: str | None = None,
              marker_sets: Sequence[str] = (), marker_set_files: Sequence[str | os.PathLike] = (),
              say: Say = lambda s: None) -> BatchResult:
    """Run every take of a session folder into ``out_dir/<take>/``; skip the finished ones; summarise.

    Parameters
    ----------
    session : path-like
        Folder of takes (:func:`find_takes`).
    calibration : path-like
        One calibration for every take.
    out_dir : path-like
        Gets a folder a take, ``summary.md`` and ``summary.csv``.
    config : RunConfig, optional
    workers : int or None
        Without a scheduler: takes run at once in local processes (None: one
        per core; 1: one after another in this process). A single take to run
        gets them for its detection instead.
    scheduler : str, optional
        ``local:N`` or ``tcp://HOST:PORT``: the takes are tasks of that Dask
        cluster (whose workers must see the session, the calibration and
        ``out_dir`` at the same paths).
    marker_sets, marker_set_files
        As :func:`studio.runs.run_take`.
    say : callable
        Called with a line as each take starts and ends.

    Returns
    -------
    BatchResult

    Raises
    ------
    SessionError
        A missing session folder or one without takes.
    FileNotFoundError, calib.RigFileError, studio.inputs.RunInputError
        The calibration or a marker set does not load.
    studio.executors.SchedulerError
        A scheduler that does not answer. Nothing is written on any of these.
    """
    from studio.executors import make_executor
    from studio.inputs import load_calibration
    from studio.runs import marker_set, read_marker_set_files

    config = config or RunConfig()
    out_dir = Path(out_dir).absolute()
    load_calibration(calibration)  # a bad calibration stops the session before any work
    for name in marker_sets:
        marker_set(name)
    read_marker_set_files(marker_set_files)
    takes, others = find_takes(session, exclude=[out_dir])
    if not takes:
        why = "; ".join(f"{k}: {v}" for k, v in others.items()) or "no subfolder"
        raise SessionError(f"session {session} has no take ({why})")
    calibration = os.path.abspath(calibration)
    files = tuple(os.path.abspath(p) for p in marker_set_files)
    executor: Executor | None = None
    if scheduler is not None and not scheduler.startswith("local:"):
        executor = make_executor(scheduler=scheduler)  # an address that does not answer stops here
    try:
        rows, todo = _plan(takes, out_dir, config, calibration, tuple(marker_sets), files, say)
        say(f"{len(takes)} takes in {session}: {len(takes) - len(todo)} done before, {len(todo)} to run")
        if executor is None and todo:
            if scheduler is not None:
                executor = make_executor(scheduler=scheduler)
            elif min(len(todo), workers or os.cpu_count() or 1) > 1:
                executor = make_executor(min(len(todo), workers or os.cpu_count() or 1))
            elif workers != 1:  # one take: its detection gets the processes
                todo = [dataclasses.replace(t, workers=workers or os.cpu_count() or 1) for t in todo]
        out_dir.mkdir(parents=True, exist_ok=True)
        if executor is None:
            for task in todo:
                say(f"{Path(task.take).name}: running")
                rows[Path(task.take).name] = _said(run_take_task(task), say)
        else:
            rows.update(_on_executor(executor, todo, say))
    except BaseException:  # Ctrl-C: the takes not started are cancelled, the running ones end whole
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)
        raise
    if executor is not None:
        executor.shutdown(wait=True)
    for name, reason in others.items():
        rows[name] = {"take": name, "status": "not a take", "reason": reason}
    summary = pd.DataFrame([rows[k] for k in sorted(rows)], columns=list(SUMMARY_COLUMNS))
    summary = summary.astype({c: "Int64" for c in ("frames", "cameras", "tracks")})
    return BatchResult(summary, _write_summary(summary, out_dir, session))


def _plan(takes: list[Path], out_dir: Path, config: RunConfig, calibration: str, marker_sets: tuple[str, ...],
          files: tuple[str, ...], say: Say) -> tuple[dict[str, dict[str, Any]], list[TakeTask]]:
    """The rows of the takes finished before (same input key), and the tasks of the others."""
    rows: dict[str, dict[str, Any]] = {}
    todo: list[TakeTask] = []
    for take in takes:
        key = input_key(take, config, calibration, marker_sets, files)
        recorded = _recorded(out_dir / take.name, key)
        if recorded is not None:
            rows[take.name] = recorded
            say(f"{take.name}: unchanged, skipped")
        else:
            todo.append(TakeTask(str(take.absolute()), str(out_dir / take.name), calibration, config, key,
                                 1, marker_sets, files))
    return rows, todo


def _said(row: dict[str, Any], say: Say) -> dict[str, Any]:
    if row["status"] == "failed":
        say(f"{row['take']}: failed: {row['reason']}")
    else:
        say(f"{row['take']}: done in {row['wall_s']:.1f} s, {row['points_per_frame']:.1f} points a frame")
    return row


def _on_executor(executor: Executor, todo: list[TakeTask], say: Say) -> dict[str, dict[str, Any]]:
    """The tasks' rows; a task whose worker died (the pool broken, Dask's KilledWorker) fails its take."""
    rows = {}
    futures = {executor.submit(run_take_task, t): Path(t.take).name for t in todo}
    for name in futures.values():
        say(f"{name}: submitted")
    for fut in as_completed(futures):
        name = futures[fut]
        try:
            row = fut.result()
        except Exception as e:
            row = {"take": name, "status": "failed", "reason": f"its worker failed: {_one_line(e)}"}
        rows[name] = _said(row, say) if "wall_s" in row else row
    return rows


def _write_summary(summary: pd.DataFrame, out_dir: Path, session: Any) -> dict[str, Path]:
    from studio.tables import markdown_table

    csv_path, md_path = out_dir / "summary.csv", out_dir / "summary.md"
    write_atomic(csv_path, summary.to_csv(index=False))
    shown = summary.set_index("take")
    for c in ("frames", "cameras", "tracks"):  # markdown_table writes integers with int(): NA as a dash
        shown[c] = [str(int(v)) if pd.notna(v) else "-" for v in shown[c]]
    shown["reason"] = shown["reason"].fillna("")
    counts = shown["status"].value_counts()
    head = ", ".join(f"{n} {s}" for s, n in counts.items())
    text = (f"# Session {Path(session).name}\n\n{len(summary)} folders: {head}.\n\n"
            "Recall and ghosts are fractions of the true markers and of the points (simulated takes only); "
            "the reprojection RMS is over the measured points, px; CPU and wall times in s.\n\n"
            f"{markdown_table(shown, '{:.3f}')}\n")
    write_atomic(md_path, text)
    return {"summary_md": md_path, "summary_csv": csv_path}
