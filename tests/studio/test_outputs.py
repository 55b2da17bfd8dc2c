"""All or nothing: a command's files appear together at the end, and a failure leaves the last set as it was.

:class:`studio.outputs.Outputs` on its own, then the commands that write with it
(``mocap triangulate``, ``mocap run``, ``mocap detect``) failing at each point:
a refusal before any work, an error in the middle, Ctrl-C, a folder that
cannot be written.
"""

import os
import stat

import numpy as np
import pandas as pd
import pytest

from mocap.files import OutputError
from studio.cli import EXIT_BAD_INPUT
from studio.outputs import Outputs, calibration_files

TMP = ".mocap-tmp-"


def _snapshot(folder):
    """Every file under ``folder``: relative path -> bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _temporaries(*folders):
    return [p for f in folders if f.exists() for p in f.rglob("*") if p.name.startswith(TMP)]


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mocap: error: "), lines
    return lines[0]


# ---------------------------------------------------------------------- Outputs
def test_files_appear_together_at_the_end(tmp_path):
    dest = {"points": tmp_path / "a" / "points.parquet", "report": tmp_path / "b" / "report.md"}
    with Outputs(dest) as o:
        o.table("points", pd.DataFrame({"frame": [0, 1]}))
        o.text("report", "# report")
        assert not dest["points"].exists() and not dest["report"].exists()  # aside until the end
        assert len(_temporaries(tmp_path)) == 2  # one temporary folder beside each destination folder
    assert pd.read_parquet(dest["points"])["frame"].tolist() == [0, 1]
    assert dest["report"].read_text() == "# report"
    assert o.files == dest and not _temporaries(tmp_path)


def test_a_failure_leaves_the_earlier_files_and_no_folder_it_made(tmp_path):
    old = tmp_path / "report.md"
    old.write_text("the earlier report")
    with pytest.raises(ZeroDivisionError), Outputs({"report": old, "fig": tmp_path / "new" / "f.png"}) as o:
        o.text("report", "a new report")
        o.bytes("fig", b"png")
        raise ZeroDivisionError
    assert old.read_text() == "the earlier report"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.md"]  # not even the folder 'new'


def test_an_earlier_file_this_run_does_not_write_is_removed_only_on_success(tmp_path):
    c3d, points = tmp_path / "take.c3d", tmp_path / "points.parquet"
    c3d.write_bytes(b"an earlier C3D")
    with pytest.raises(KeyboardInterrupt), Outputs({"points": points, "take": c3d}, remove=("take",)) as o:
        o.text("points", "x")
        raise KeyboardInterrupt
    assert c3d.read_bytes() == b"an earlier C3D" and not points.exists()
    with Outputs({"points": points, "take": c3d}, remove=("take",)) as o:
        o.text("points", "x")  # no track this time: no C3D
    assert not c3d.exists() and points.read_text() == "x"  # the set on disk is this run's


def test_impossible_destinations_are_refused_before_any_work(tmp_path):
    (tmp_path / "dir.parquet").mkdir()
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputError, match="it is a folder"):
        Outputs({"points": tmp_path / "dir.parquet"})
    with pytest.raises(OutputError, match="named twice"):
        Outputs({"a": tmp_path / "x.md", "b": tmp_path / "sub" / ".." / "x.md"})
    with pytest.raises(OutputError, match="it is a file, not a folder"):
        Outputs({"a": tmp_path / "file" / "x.md"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.parquet", "file"]


def test_calibration_files_are_named_after_the_calibration():
    files = calibration_files("out/cal.toml")
    assert {k: str(v) for k, v in files.items()} == {
        "calibration": "out/cal.toml", "calibration_report": "out/cal_report.md",
        "calibration_figure": "out/cal_report_coverage.png",
        "calibration_figure_residuals": "out/cal_report_residuals.png",
        "calibration_figure_wand_length": "out/cal_report_wand_length.png",
        "calibration_figure_volume": "out/cal_report_volume.png"}
    assert calibration_files("calibration.toml")["calibration_report"].name == "calibration_report.md"


# ---------------------------------------------------------------------- the commands
@pytest.fixture(scope="module")
def walk_detections(sim, tmp_path_factory):
    """The simulated walk's detections table (mocap detect), to triangulate without detecting again."""
    from studio.config import RunConfig
    from studio.runs import run_detect

    root, _, _ = sim
    out = tmp_path_factory.mktemp("det") / "detections.parquet"
    run_detect(root / "walk", out, RunConfig(), workers=1, progress=False)
    return out


@pytest.fixture
def no_tracks(tmp_path_factory):
    """A run config under which no track is long enough to keep (the walk has 4 frames)."""
    path = tmp_path_factory.mktemp("cfg") / "no_tracks.toml"
    path.write_text("[tracking]\nmin_length = 5\n")
    return path


def test_triangulate_without_tracked_points_writes_nothing(sim, tmp_path, mocap, no_tracks):
    root, _, _ = sim
    out = tmp_path / "out"
    status, stdout, err = mocap("triangulate", root / "walk", "--out", out / "p.parquet",
                                "--c3d", out / "t.c3d", "--config", no_tracks, "--workers", "1", "--quiet")
    assert status == EXIT_BAD_INPUT and stdout == ""
    assert "no tracked points" in _one_error_line(err)
    assert not out.exists()  # no p.parquet, no temporary, not even the folder


def test_a_failed_run_leaves_the_previous_files_byte_identical(sim, walk_detections, tmp_path, mocap,
                                                               no_tracks, monkeypatch):
    import studio.runs
    from triangulate.stream import ChunkTracker

    root, _, cal = sim
    out = tmp_path / "out"
    argv = ["triangulate", walk_detections, "--calibration", cal, "--fps", "120", "--out", out / "p.parquet",
            "--c3d", out / "t.c3d", "--trc", out / "t.trc", "--observations", out / "obs.parquet", "--quiet"]
    status, stdout, _ = mocap(*argv)
    assert status == 0
    first = _snapshot(out)
    assert sorted(first) == ["obs.parquet", "p.parquet", "t.c3d", "t.trc"]
    assert all(f"wrote {out / name}" in stdout for name in first)
    # refused at the end (nothing tracked), an error in the middle, Ctrl-C: the first run's files stay
    status, _, err = mocap(*argv, "--config", no_tracks)
    assert status == EXIT_BAD_INPUT and "no tracked points" in _one_error_line(err)
    assert _snapshot(out) == first and not _temporaries(out)
    with monkeypatch.context() as m:
        m.setattr(studio.runs, "track_stage", lambda *a, **k: 1 / 0)
        m.setattr(ChunkTracker, "results", lambda *a, **k: 1 / 0)  # the streamed run's tracking
        with pytest.raises(ZeroDivisionError):
            mocap(*argv)
    assert _snapshot(out) == first and not _temporaries(out)
    with monkeypatch.context() as m:
        def interrupted(*a, **k):
            raise KeyboardInterrupt

        m.setattr(studio.runs, "track_stage", interrupted)
        m.setattr(ChunkTracker, "results", interrupted)
        status, _, err = mocap(*argv)
    assert status == 130 and "nothing was written" in err
    assert _snapshot(out) == first and not _temporaries(out)


def test_run_with_a_calibration_of_another_image_size_writes_nothing(sim, walk_detections, tmp_path, mocap):
    from calib import Rig

    root, take, cal = sim
    out = tmp_path / "out"
    base = ["run", root / "walk", "--detections", walk_detections, "--config", root / "norec.toml",
            "--out-dir", out, "--quiet", "--workers", "1"]
    assert mocap(*base, "--calibration", cal)[0] == 0
    first = _snapshot(out)
    assert set(first) == {"detections.parquet", "points.parquet", "observations.parquet", "take.c3d",
                          "report.md"}
    cams = tuple(c.replace(size=(640, 512)) if c.name == "cam2" else c for c in take.rig)
    other = Rig(cams).save(tmp_path / "small.toml")
    for folder in (out, tmp_path / "fresh"):
        status, stdout, err = mocap(*base[:-5], "--out-dir", folder, "--quiet", "--calibration", other)
        assert status == EXIT_BAD_INPUT and stdout == ""
        assert "'cam2'" in _one_error_line(err) and "1280 x 1024 px" in err and "640 x 512" in err
    assert _snapshot(out) == first and not _temporaries(out)
    assert not (tmp_path / "fresh").exists()


def _unwritable_folder(tmp_path):
    """A folder path that cannot be written: read-only, or (as root, who may write anyway) under a file."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)  # 0o500
    if not os.access(ro, os.W_OK):
        return ro, ro
    ro.chmod(0o700)
    (tmp_path / "a_file").write_text("not a folder")
    return tmp_path / "a_file" / "out", None


@pytest.mark.parametrize("command", ["run", "detect", "triangulate"])
def test_an_unwritable_output_folder_fails_before_detection(sim, tmp_path, mocap, monkeypatch, command):
    import studio.runs

    def detect(*a, **k):
        raise AssertionError("detection ran before the outputs were checked")

    monkeypatch.setattr(studio.runs, "detect_stage", detect)
    root, _, cal = sim
    folder, ro = _unwritable_folder(tmp_path)
    argv = {"run": ["run", root / "walk", "--calibration", cal, "--out-dir", folder],
            "detect": ["detect", root / "walk", "--out", folder / "det.parquet"],
            "triangulate": ["triangulate", root / "walk", "--out", folder / "p.parquet",
                            "--c3d", tmp_path / "elsewhere" / "t.c3d"]}[command]
    try:
        status, stdout, err = mocap(*argv, "--quiet", "--workers", "1")
    finally:
        if ro is not None:
            ro.chmod(0o700)
    assert status == EXIT_BAD_INPUT and stdout == ""
    line = _one_error_line(err)
    assert str(folder) in line and ("Permission denied" in line or "Not a directory" in line), line
    assert not _temporaries(tmp_path) and not (tmp_path / "elsewhere").exists()
    if ro is not None:
        assert list(ro.iterdir()) == []


def test_no_temporary_is_left_after_success(sim, walk_detections, tmp_path, mocap):
    root, _, cal = sim
    out = tmp_path / "out"
    status, _, _ = mocap("run", root / "walk", "--calibration", cal, "--detections", walk_detections,
                         "--out-dir", out, "--quiet", "--workers", "1")
    assert status == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["detections.parquet", "observations.parquet", "points.parquet", "recording.rrd",
                     "report.md", "take.c3d"]
    assert not _temporaries(tmp_path)
    np.testing.assert_array_equal(pd.read_parquet(out / "detections.parquet")["blob_id"],
                                  pd.read_parquet(walk_detections)["blob_id"])
