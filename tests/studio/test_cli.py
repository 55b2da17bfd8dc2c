"""The mocap command line: every scene simulates; bad input gives one line and status 2; a bug a traceback.

Most commands run in this process (``mocap`` fixture of conftest.py): ``main``
returns the status and prints what the console script prints. One test runs
the real interpreter (``mocap_process``) to see exactly what a user sees.
"""

import numpy as np
import pandas as pd
import pytest

from datasets.takes import open_take
from mocap import __version__
from studio.cli import EXIT_BAD_INPUT, main


def _one_error_line(err: str) -> str:
    """The only line of stderr, which must be ``mocap: error: ...`` (argparse's ``mocap ...: error:``)."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("mocap") and "error: " in lines[0] and "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A 1-image-per-set study take (4 frames, one camera) on disk."""
    from datasets.simulate import simulate

    return simulate("study", tmp_path_factory.mktemp("study") / "s", frames=1, workers=1, progress=False)


def test_help_and_version(mocap):
    status, out, _ = mocap("--help")
    assert status == 0
    for cmd in ("demo", "simulate", "info", "detect", "calibrate", "triangulate", "run", "config", "view"):
        assert cmd in out
    status, out, _ = mocap("--version")
    assert status == 0 and out.strip() == f"mocap-suite {__version__}"
    assert mocap()[0] == EXIT_BAD_INPUT  # no command: the help, and status 2


def test_the_real_entry_point_prints_one_line(mocap_process, tmp_path):
    r = mocap_process("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"mocap-suite {__version__}"
    r = mocap_process("info", tmp_path / "nowhere")
    assert r.returncode == EXIT_BAD_INPUT and r.stdout == ""
    assert _one_error_line(r.stderr) == f"mocap: error: take not found: {tmp_path / 'nowhere'}"


@pytest.mark.parametrize("scene,frames,n_frames,n_cams", [
    ("study", 1, 4, 1), ("bar", 1, 2, 8), ("calibration", 2, 12, 8), ("walk", 2, 2, 8)])
def test_simulate_each_scene(tmp_path, mocap, scene, frames, n_frames, n_cams):
    out = tmp_path / scene
    status, printed, _ = mocap("simulate", scene, "--out-dir", out, "--frames", frames, "--quiet",
                               "--workers", "1")
    assert status == 0
    assert f"scene {scene}" in printed and "| camera |" in printed
    take = open_take(out)
    assert len(take) == n_frames and len(take.cameras) == n_cams
    assert take.truth2d is not None and len(take.truth3d) > 0
    img = take.image(take.cameras[0], take.frames[0])
    assert img.dtype == np.uint8 and img.shape == (take.rig[0].height, take.rig[0].width)


def test_info_describes_a_take(study, mocap):
    status, text, _ = mocap("info", study.path)
    assert status == 0
    assert "1 camera, 4 frames" in text and "768 x 576 px, 8-bit grey, f 640.0 px" in text


@pytest.mark.parametrize("args,needle", [
    (["simulate", "nope", "--out-dir", "x"], "invalid choice"),
    (["simulate", "study", "--out-dir", "x", "--frames", "0"], "positive integer"),
    (["info", "/nonexistent/take"], "not found"),
    (["frobnicate"], "invalid choice"),
    (["calibrate", "t", "--out", "c.toml", "--estimator", "bogus"], "argument --estimator: invalid choice"),
    (["run", "t", "--calibration", "c.toml", "--workers", "0"], "positive integer"),
    (["detect", "t"], "the following arguments are required: --out"),
])
def test_bad_input_gives_one_line_and_status_2(mocap, args, needle):
    status, out, err = mocap(*args)
    assert status == EXIT_BAD_INPUT
    assert needle in _one_error_line(err)


def test_existing_take_is_not_overwritten_without_the_flag(study, mocap):
    before = sorted(p.stat().st_mtime_ns for p in study.path.rglob("*") if p.is_file())
    status, _, err = mocap("simulate", "study", "--out-dir", study.path, "--frames", "1", "--quiet",
                           "--workers", "1")
    assert status == EXIT_BAD_INPUT and "exists" in _one_error_line(err)
    assert sorted(p.stat().st_mtime_ns for p in study.path.rglob("*") if p.is_file()) == before


def test_overwrite_replaces_a_take(tmp_path, mocap):
    out = tmp_path / "t"
    (out / "frames").mkdir(parents=True)
    (out / "old.txt").write_text("an earlier take")
    assert mocap("simulate", "study", "--out-dir", out, "--frames", "1", "--quiet", "--workers", "1",
                 "--overwrite")[0] == 0
    assert not (out / "old.txt").exists() and len(open_take(out)) == 4


def test_corrupt_rig_file_is_named(study, tmp_path, mocap):
    import shutil

    take = tmp_path / "t"
    shutil.copytree(study.path, take)
    (take / "rig.toml").write_text("[cam_0]\nname = 'study'\nsize = [768, 0]\n")
    status, _, err = mocap("info", take)
    line = _one_error_line(err)
    assert status == EXIT_BAD_INPUT and "rig.toml" in line and "missing field" in line


def test_demo_options_are_checked(mocap):
    # The run itself is tested end to end in tests/studio/test_demo.py.
    status, _, err = mocap("demo", "--calibration-frames", "0")
    assert status == EXIT_BAD_INPUT and "positive integer" in _one_error_line(err)
    assert mocap("demo", "--frames", "x")[0] == EXIT_BAD_INPUT


def test_detect_writes_a_detections_table(study, tmp_path, mocap):
    from detect import DETECTION_COLUMNS

    out = tmp_path / "det" / "detections.parquet"
    status, printed, _ = mocap("detect", study.path, "--out", out, "--quiet", "--workers", "1",
                               "--estimator", "ellipse")
    assert status == 0 and f"wrote {out}" in printed
    det = pd.read_parquet(out)
    assert list(det.columns)[:len(DETECTION_COLUMNS)] == DETECTION_COLUMNS and "blob_id" in det
    assert det["blob_id"].is_unique
    assert sorted(det.frame.unique()) == [0, 1, 2, 3] and len(det) >= 14
    before = out.read_bytes()
    status, _, err = mocap("detect", study.path, "--out", out, "--threshold", "lots", "--workers", "1")
    assert status == EXIT_BAD_INPUT and "threshold" in _one_error_line(err)
    assert out.read_bytes() == before  # refused before any work: the table is as it was


# ---------------------------------------------------------------------- input errors, bugs
def test_a_frame_that_is_a_folder_is_one_line(study, tmp_path, mocap):
    import shutil

    take = tmp_path / "t"
    shutil.copytree(study.path, take)
    frame = next((take / "frames" / "study").glob("000002.*"))
    frame.unlink()
    frame.mkdir()
    status, _, err = mocap("detect", take, "--out", tmp_path / "d.parquet", "--workers", "1", "--quiet")
    assert status == EXIT_BAD_INPUT
    assert _one_error_line(err) == f"mocap: error: {frame}: Is a directory"
    assert not (tmp_path / "d.parquet").exists()


def test_a_run_config_nested_too_deep_is_one_line(sim, tmp_path, mocap):
    root, _, cal = sim
    deep = tmp_path / "deep.toml"
    deep.write_text("[run]\nseed = " + "[" * 5000 + "]" * 5000 + "\n")
    for argv in (["config", deep], ["run", root / "walk", "--calibration", cal, "--config", deep,
                                    "--out-dir", tmp_path / "o", "--quiet", "--workers", "1"]):
        status, out, err = mocap(*argv)
        assert status == EXIT_BAD_INPUT and out == ""
        assert _one_error_line(err) == f"mocap: error: {deep}: nested too deeply to be a run config"
    assert not (tmp_path / "o").exists()


@pytest.fixture
def no_stage(monkeypatch):
    """Make every stage of ``mocap run`` fail the test if it is called."""
    import studio.runs

    def called(*a, **k):
        raise AssertionError("a stage ran")

    for name in ("detect_stage", "calibrate_stage", "reconstruct_stage", "track_stage"):
        monkeypatch.setattr(studio.runs, name, called)


@pytest.mark.parametrize("text,needle", [
    ("[triangulate]\nmin_angle_deg = 0\n", "triangulate.min_angle_deg must be greater than 0.0, got 0.0"),
    ("[triangulate]\nmin_views = 9\nmin_support = 9\n",
     "triangulate.min_views is 9 but the calibration has only 8 cameras"),
])
def test_a_bad_run_config_is_refused_before_any_stage(sim, tmp_path, mocap, no_stage, text, needle):
    root, _, cal = sim
    path = tmp_path / "run.toml"
    path.write_text(text)
    status, out, err = mocap("run", root / "walk", "--calibration", cal, "--config", path,
                             "--out-dir", tmp_path / "o", "--quiet", "--workers", "1")
    assert status == EXIT_BAD_INPUT and out == ""
    assert needle in _one_error_line(err)
    assert not (tmp_path / "o").exists()


def test_min_views_beyond_the_rig_is_refused_by_triangulate_too(sim, tmp_path, mocap, monkeypatch):
    import studio.runs

    monkeypatch.setattr(studio.runs, "detect_stage", lambda *a, **k: pytest.fail("detected"))
    root, _, _ = sim
    status, _, err = mocap("triangulate", root / "walk", "--out", tmp_path / "p.parquet", "--min-views", "9",
                           "--quiet", "--workers", "1")
    assert status == EXIT_BAD_INPUT
    assert "triangulate.min_views is 9 but the calibration has only 8 cameras" in _one_error_line(err)
    assert list(tmp_path.iterdir()) == []


def test_a_bug_shows_its_traceback(sim, tmp_path, monkeypatch):
    """Not an input error: the exception leaves main (the console script prints its traceback)."""
    import studio.streaming

    def broken(*a, **k):
        return 1 / 0

    monkeypatch.setattr(studio.streaming, "stream_points", broken)  # mocap run's triangulation
    root, _, cal = sim
    det = tmp_path / "det.parquet"
    assert main(["detect", str(root / "walk"), "--out", str(det), "--quiet", "--workers", "1"]) == 0
    with pytest.raises(ZeroDivisionError):
        main(["run", str(root / "walk"), "--calibration", str(cal), "--detections", str(det),
              "--out-dir", str(tmp_path / "o"), "--quiet", "--workers", "1"])
    assert not (tmp_path / "o").exists()  # and nothing written


def test_a_closed_pipe_ends_quietly(monkeypatch, capsys):
    """``mocap ... | head``: when the reader goes away, no error line and status 141 (as SIGPIPE)."""
    from studio import cli, cmd_config

    def broken(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(cmd_config, "cmd_config", broken)
    assert cli.main(["config", "--default"]) == 141
    assert capsys.readouterr().err == ""
