"""Writing outputs safely: atomic files, all-or-nothing output sets, Parquet tables.

Every output of the suite is written so that a failure or a kill leaves the
previous file (or set of files) intact and no temporaries behind:

- :func:`atomic_path` / :func:`write_atomic`: one file, written under a
  temporary name beside the target and renamed onto it;
- :class:`OutputSet`: a command's whole set of outputs, written into a
  temporary folder beside each destination and moved into place together
  when the command succeeds (and only then). It also checks, before any
  work, that every destination can be written;
- :func:`write_table` / :func:`read_table`: Parquet tables.

Temporary names carry the process id and a random part, so two runs never
collide; a temporary left by a killed process (whose id is no longer alive)
is removed by the next output set made in the same folder.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Iterable, Iterator

import pandas as pd

from mocap.errors import MocapError

__all__ = ["ROW_GROUP_ROWS", "OutputError", "OutputSet", "TableError", "TableWriter", "atomic_path",
           "read_table", "sweep_stale", "write_atomic", "write_table"]

log = logging.getLogger(__name__)

_TMP_PREFIX = ".mocap-tmp-"


class OutputError(MocapError):
    """An output cannot be written where asked (a folder in the way, a file where a folder is needed)."""


def _tmp_name(name: str, suffix: str = "") -> str:
    return f"{_TMP_PREFIX}{os.getpid()}-{uuid.uuid4().hex[:8]}-{name}{suffix}"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def sweep_stale(folder: str | os.PathLike) -> int:
    """Remove the temporaries that killed processes left in ``folder``; return how many.

    Only names this module makes (``.mocap-tmp-<pid>-...``) whose process is
    no longer alive are touched.
    """
    folder = Path(folder)
    n = 0
    try:
        entries = list(folder.iterdir())
    except OSError:
        return 0
    for p in entries:
        if not p.name.startswith(_TMP_PREFIX):
            continue
        try:
            pid = int(p.name[len(_TMP_PREFIX):].split("-", 1)[0])
        except ValueError:
            continue
        if _pid_alive(pid):
            continue
        with contextlib.suppress(OSError):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
            n += 1
    if n:
        log.info("removed %d temporaries left by killed runs in %s", n, folder)
    return n


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (ending in ``suffix``); rename it onto ``path``.

    The writer creates the temporary file itself (so it gets the usual
    permissions); it is renamed onto ``path`` when the block ends without an
    error and removed in every case. The parent folder is created if needed.

    Raises
    ------
    OutputError
        If ``path`` is an existing folder.
    OSError
        If the folder cannot be written.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it is a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(_tmp_name(path.name, suffix))
    try:
        yield tmp
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def write_atomic(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write ``data`` (bytes, or text as UTF-8) to ``path`` atomically; return the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
    return path


class OutputSet:
    """A command's outputs, written aside and moved into place together on success.

    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp())
    >>> with OutputSet([out / "a.txt", out / "b.txt"]) as outputs:
    ...     _ = outputs.path(out / "a.txt").write_text("new a")
    ...     _ = outputs.path(out / "b.txt").write_text("new b")
    >>> sorted(p.name for p in out.iterdir())
    ['a.txt', 'b.txt']

    Parameters
    ----------
    destinations : iterable of path-like
        Every file the command may write. Each is checked before any work:
        its folder is created (or must be writable) and it must not be a
        folder. A temporary folder is made beside each destination's folder.
    remove : iterable of path-like, optional
        Files of an earlier set that this one replaces without writing them
        again (e.g. a C3D when there is no track this time): removed at the
        commit, so the set on disk stays consistent.

    Notes
    -----
    Each destination is written by the command into :meth:`path` (a file in
    the temporary folder). When the ``with`` block ends without an error the
    files are renamed onto their destinations, one rename each (the moves
    take microseconds; a kill can fall between two of them only in that
    window); on an error, or ``KeyboardInterrupt``, the temporary folders are
    removed and the destinations are as they were. A destination the command
    did not write is left as it was (or removed, if named in ``remove``).
    """

    def __init__(self, destinations: Iterable[str | os.PathLike],
                 remove: Iterable[str | os.PathLike] = ()) -> None:
        self.destinations = [Path(p) for p in destinations]
        self.remove = [Path(p) for p in remove]
        seen: set[Path] = set()
        for p in self.destinations:
            key = p.resolve()
            if key in seen:
                raise OutputError(f"output {p} is named twice")
            seen.add(key)
            if p.is_dir():
                raise OutputError(f"cannot write {p}: it is a folder")
        self._tmp: dict[Path, Path] = {}
        self._written: dict[Path, Path] = {}
        self._made: list[Path] = []  # folders made here: removed again if left empty
        self._open = True
        try:
            for folder in dict.fromkeys(p.parent for p in self.destinations):
                if folder.exists() and not folder.is_dir():
                    raise OutputError(f"cannot write into {folder}: it is a file, not a folder")
                missing = [f for f in (folder, *folder.parents) if not f.exists()]
                folder.mkdir(parents=True, exist_ok=True)
                self._made.extend(missing)
                sweep_stale(folder)
                tmp = folder / _tmp_name("outputs")
                try:
                    tmp.mkdir()  # fails here, before any work, on a read-only folder
                except PermissionError as e:
                    raise OutputError(f"cannot write into {folder}: {e.strerror}") from None
                self._tmp[folder] = tmp
        except BaseException:
            self.discard()
            raise

    def path(self, destination: str | os.PathLike) -> Path:
        """The temporary file to write for ``destination`` (one of the set's destinations)."""
        dest = Path(destination)
        if dest not in self.destinations:
            raise OutputError(f"{dest} is not an output of this set ({[str(p) for p in self.destinations]})")
        if not self._open:
            raise OutputError("the output set is closed")
        tmp = self._tmp[dest.parent] / dest.name
        self._written[dest] = tmp
        return tmp

    def commit(self) -> list[Path]:
        """Move every written file onto its destination; return the destinations written."""
        done = []
        for dest, tmp in self._written.items():
            if tmp.exists():
                tmp.replace(dest)
                done.append(dest)
        for p in self.remove:
            if p not in self._written:
                p.unlink(missing_ok=True)
        self.discard()
        return done

    def discard(self) -> None:
        """Remove the temporary folders (and whatever was written into them).

        The output folders this set made are removed too if nothing was
        moved into them: a failed run leaves no empty folder behind.
        """
        for tmp in self._tmp.values():
            shutil.rmtree(tmp, ignore_errors=True)
        self._tmp = {}
        for folder in sorted(self._made, key=lambda f: len(f.parts), reverse=True):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty
        self._made = []
        self._open = False

    def __enter__(self) -> "OutputSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.written = self.commit()
        else:
            self.discard()


# ---------------------------------------------------------------------- Parquet
ROW_GROUP_ROWS = 262_144
"""Rows of a Parquet row group the suite writes: a reader streams a table a group at a time."""


def write_table(path: str | os.PathLike, table: pd.DataFrame, row_group_rows: int = ROW_GROUP_ROWS) -> Path:
    """Write a table (detections, 3D points, observations) to Parquet atomically.

    Parameters
    ----------
    path : path-like
    table : DataFrame
    row_group_rows : int
        Rows per row group (bounded, so that the table can be read in pieces).

    Raises
    ------
    OutputError
        If ``table`` is not a DataFrame or pyarrow cannot store a column.
    """
    if not isinstance(table, pd.DataFrame):
        raise OutputError(f"table must be a pandas DataFrame, got {type(table).__name__}")
    with atomic_path(path, ".parquet") as tmp:
        try:
            table.to_parquet(tmp, index=False, row_group_size=int(row_group_rows))
        except (TypeError, ValueError) as e:  # pyarrow's errors subclass these
            raise OutputError(f"cannot store the table as Parquet: {e}") from e
    return Path(path)


class TableWriter:
    """A Parquet table written a piece at a time, in row groups of ``row_group_rows`` rows.

    The first piece fixes the columns and their types; later pieces are cast
    to them. The pieces are gathered until a row group is full, so the row
    groups (and the file's bytes) are those of :func:`write_table` on the
    pieces put together, whatever the pieces: memory holds at most one row
    group. Write into a temporary file (:meth:`OutputSet.path`): the
    destination appears only at the commit.

    Parameters
    ----------
    path : path-like
        The file to write (created at the first row group).
    row_group_rows : int
        Rows of a row group (the last may have fewer).
    """

    def __init__(self, path: str | os.PathLike, row_group_rows: int = ROW_GROUP_ROWS) -> None:
        self.path = Path(path)
        self.row_group_rows = int(row_group_rows)
        self.rows = 0
        self._writer = None
        self._schema = None
        self._pending: list = []  # arrow tables not written yet (less than a row group)
        self._pending_rows = 0

    def write(self, table: pd.DataFrame) -> None:
        """Append the rows of ``table`` (the first piece's columns).

        Raises
        ------
        OutputError
            A piece pyarrow cannot store, or whose columns differ from the first's.
        """
        import pyarrow as pa

        try:
            t = pa.Table.from_pandas(table, preserve_index=False)
            if self._schema is None:
                self._schema = t.schema
            elif t.schema.names != self._schema.names:
                raise OutputError(f"{self.path}: a piece with columns {t.schema.names}, not the first "
                                  f"piece's {self._schema.names}")
            elif t.schema != self._schema:
                t = t.cast(self._schema)
        except (TypeError, ValueError, pa.ArrowException) as e:
            if isinstance(e, OutputError):
                raise
            raise OutputError(f"cannot store the table as Parquet: {e}") from e
        self.rows += len(table)
        if len(t):
            self._pending.append(t)
            self._pending_rows += len(t)
        if self._pending_rows >= self.row_group_rows:
            self._flush(whole_groups_only=True)

    def _flush(self, whole_groups_only: bool = False) -> None:
        """Write the gathered rows as row groups of ``row_group_rows`` (the rest kept, or written too)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._pending:
            return
        t = pa.concat_tables(self._pending) if len(self._pending) > 1 else self._pending[0]
        n = (len(t) // self.row_group_rows) * self.row_group_rows if whole_groups_only else len(t)
        rest = t.slice(n)
        try:
            if self._writer is None:
                self._writer = pq.ParquetWriter(self.path, self._schema)
            for lo in range(0, n, self.row_group_rows):
                # one contiguous chunk a column: the pages are those of write_table's
                group = t.slice(lo, min(self.row_group_rows, n - lo)).combine_chunks()
                self._writer.write_table(group, row_group_size=self.row_group_rows)
        except (TypeError, ValueError, pa.ArrowException) as e:
            raise OutputError(f"cannot store the table as Parquet: {e}") from e
        self._pending = [rest] if len(rest) else []
        self._pending_rows = len(rest)

    def close(self, empty: pd.DataFrame | None = None) -> Path:
        """Finish the file; with no row written, write ``empty`` (a table without rows) if given."""
        self._flush()
        if self._writer is None and self._schema is not None:  # pieces, all without rows
            import pyarrow.parquet as pq

            self._writer = pq.ParquetWriter(self.path, self._schema)
        if self._writer is None and empty is not None:
            empty.iloc[:0].to_parquet(self.path, index=False)
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        return self.path

    def __enter__(self) -> "TableWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TableError(MocapError):
    """A table file cannot be used: not Parquet, or a column missing."""


def read_table(path: str | os.PathLike, columns: list[str] | None = None) -> pd.DataFrame:
    """Read a Parquet table, checking that ``columns`` (if given) are present.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    TableError
        If it is not a readable Parquet file, or a required column is missing.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"table not found: {path}")
    try:
        df = pd.read_parquet(path)
    except (OSError, ValueError) as e:
        raise TableError(f"{path} is not a readable Parquet table ({e})") from None
    missing = [c for c in (columns or []) if c not in df.columns]
    if missing:
        raise TableError(f"{path}: missing column(s) {missing}")
    return df
