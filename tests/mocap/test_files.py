"""Outputs all or nothing: atomic files, output sets, stale temporaries of killed runs."""

import os
import subprocess
import sys

import pandas as pd
import pytest

from mocap.files import (
    OutputError,
    OutputSet,
    TableError,
    atomic_path,
    read_table,
    sweep_stale,
    write_atomic,
    write_table,
)


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_set_is_moved_in_together_and_only_on_success(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "sub" / "b.txt"
    a.write_text("old a")
    with OutputSet([a, b]) as out:
        out.path(a).write_text("new a")
        out.path(b).write_text("new b")
        assert a.read_text() == "old a" and not b.exists()  # nothing in place before the end
    assert a.read_text() == "new a" and b.read_text() == "new b"
    assert _names(tmp_path) == ["a.txt", "sub"] and _names(tmp_path / "sub") == ["b.txt"]
    # A failure half way leaves the previous set and no temporary.
    with pytest.raises(RuntimeError):
        with OutputSet([a, b]) as out:
            out.path(a).write_text("newer a")
            raise RuntimeError("stage failed")
    assert a.read_text() == "new a" and _names(tmp_path) == ["a.txt", "sub"]
    # Ctrl-C too.
    with pytest.raises(KeyboardInterrupt):
        with OutputSet([a]) as out:
            out.path(a).write_text("x")
            raise KeyboardInterrupt
    assert a.read_text() == "new a" and _names(tmp_path) == ["a.txt", "sub"]


def test_files_of_an_earlier_set_not_written_again_are_removed(tmp_path):
    c3d, pts = tmp_path / "take.c3d", tmp_path / "points.parquet"
    c3d.write_text("an older take's tracks")
    with OutputSet([pts, c3d], remove=[c3d]) as out:
        out.path(pts).write_text("points")
    assert pts.exists() and not c3d.exists()


def test_destinations_are_checked_before_any_work(tmp_path):
    (tmp_path / "folder").mkdir()
    with pytest.raises(OutputError, match="is a folder"):
        OutputSet([tmp_path / "folder"])
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputError, match="it is a file, not a folder"):
        OutputSet([tmp_path / "file" / "x.txt"])
    with pytest.raises(OutputError, match="named twice"):
        OutputSet([tmp_path / "x", tmp_path / "x"])
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(PermissionError):
                OutputSet([ro / "x.txt"])
        finally:
            ro.chmod(0o700)
    assert _names(tmp_path) == ["file", "folder"] + (["ro"] if os.geteuid() != 0 else [])


def test_a_killed_run_leaves_temporaries_that_the_next_set_removes(tmp_path):
    code = ("import os, sys; from mocap.files import OutputSet; from pathlib import Path\n"
            f"o = OutputSet([Path({str(tmp_path)!r}) / 'a.txt'])\n"
            "o.path(Path(" + repr(str(tmp_path)) + ") / 'a.txt').write_text('half')\n"
            "os._exit(9)\n")
    subprocess.run([sys.executable, "-c", code], check=False)
    left = [p for p in tmp_path.iterdir() if p.name.startswith(".mocap-tmp-")]
    assert len(left) == 1  # what a kill leaves
    with OutputSet([tmp_path / "a.txt"]) as out:
        out.path(tmp_path / "a.txt").write_text("done")
    assert _names(tmp_path) == ["a.txt"]
    assert sweep_stale(tmp_path) == 0


def test_atomic_file_and_tables(tmp_path):
    p = write_atomic(tmp_path / "x.md", "text")
    assert p.read_text() == "text"
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "x.md") as tmp:
            tmp.write_text("half")
            raise RuntimeError
    assert p.read_text() == "text" and _names(tmp_path) == ["x.md"]
    df = pd.DataFrame({"frame": [0, 1], "x": [0.5, 1.5]})
    write_table(tmp_path / "t.parquet", df)
    pd.testing.assert_frame_equal(read_table(tmp_path / "t.parquet", ["frame"]), df)
    with pytest.raises(TableError, match="missing column"):
        read_table(tmp_path / "t.parquet", ["nope"])
    with pytest.raises(TableError, match="not a readable Parquet"):
        read_table(tmp_path / "x.md")
    with pytest.raises(FileNotFoundError):
        read_table(tmp_path / "none.parquet")


@pytest.mark.parametrize("cuts", [[0, 2500], [0, 1, 999, 1000, 1001, 2500],
                                  list(range(0, 2500, 333)) + [2500]])
def test_table_writer_writes_write_tables_bytes_whatever_the_pieces(tmp_path, cuts):
    import numpy as np

    from mocap.files import TableWriter, write_table

    rng = np.random.default_rng(1)
    n = 2500
    df = pd.DataFrame({"frame": np.sort(rng.integers(0, 90, n)), "camera": rng.choice(["c1", "c2"], n),
                       "x": rng.random(n), "occluded": rng.random(n) < 0.1})
    write_table(tmp_path / "whole.parquet", df, row_group_rows=1000)
    with TableWriter(tmp_path / "pieces.parquet", row_group_rows=1000) as w:
        for a, b in zip(cuts[:-1], cuts[1:]):
            w.write(df.iloc[a:b])
    assert w.rows == n
    assert (tmp_path / "pieces.parquet").read_bytes() == (tmp_path / "whole.parquet").read_bytes()
    import pyarrow.parquet as pq

    assert [pq.ParquetFile(tmp_path / "pieces.parquet").metadata.row_group(g).num_rows for g in range(3)] == \
        [1000, 1000, 500]
