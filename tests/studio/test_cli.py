"""The mocap command line: every scene simulates; bad input gives one line and status 2."""

import subprocess
import sys

import numpy as np
import pytest

from datasets.takes import open_take
from studio.cli import main


def run_cli(*args):
    """Run mocap in a subprocess, as a user would (so tracebacks would show)."""
    return subprocess.run([sys.executable, "-m", "studio", *args], capture_output=True, text=True,
                          timeout=300)


def test_help_lists_the_subcommands():
    r = run_cli("--help")
    assert r.returncode == 0
    for cmd in ("demo", "simulate", "info"):
        assert cmd in r.stdout


@pytest.mark.parametrize("scene,frames,n_frames,n_cams", [
    ("study", 1, 4, 1), ("bar", 1, 2, 8), ("calibration", 2, 12, 8), ("walk", 2, 2, 8)])
def test_simulate_each_scene(tmp_path, capsys, scene, frames, n_frames, n_cams):
    out = tmp_path / scene
    assert main(["simulate", scene, "--out", str(out), "--frames", str(frames), "--quiet",
                 "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert f"scene {scene}" in printed and "| camera |" in printed
    take = open_take(out)
    assert len(take) == n_frames and len(take.cameras) == n_cams
    assert take.truth2d is not None and len(take.truth3d) > 0
    img = take.image(take.cameras[0], take.frames[0])
    assert img.dtype == np.uint8 and img.shape == (take.rig[0].height, take.rig[0].width)


def test_info_describes_a_take(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["simulate", "study", "--out", str(out), "--frames", "1", "--quiet", "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "1 cameras, 4 frames" in text and "768x576 px, f 640.0 px" in text


@pytest.mark.parametrize("args,needle", [
    (["simulate", "nope", "--out", "x"], "invalid choice"),
    (["simulate", "study", "--out", "x", "--frames", "0"], "positive integer"),
    (["info", "/nonexistent/take"], "not found"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_gives_one_line_and_status_2(args, needle):
    r = run_cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert needle in r.stderr
    assert "Traceback" not in r.stderr
    assert len([ln for ln in lines if ln.startswith("mocap")]) == 1


def test_existing_take_is_not_overwritten_without_the_flag(tmp_path):
    out = tmp_path / "t"
    assert main(["simulate", "study", "--out", str(out), "--frames", "1", "--quiet", "--workers", "1"]) == 0
    r = run_cli("simulate", "study", "--out", str(out), "--frames", "1", "--quiet", "--workers", "1")
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr
    assert main(["simulate", "study", "--out", str(out), "--frames", "1", "--quiet", "--workers", "1",
                 "--overwrite"]) == 0


def test_corrupt_rig_file_is_named(tmp_path):
    out = tmp_path / "t"
    assert main(["simulate", "study", "--out", str(out), "--frames", "1", "--quiet", "--workers", "1"]) == 0
    (out / "rig.toml").write_text("[cam_0]\nname = 'study'\nsize = [768, 0]\n")
    r = run_cli("info", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "rig.toml" in r.stderr and "missing field" in r.stderr


def test_demo_options_are_checked(capsys):
    # The run itself is tested end to end in tests/studio/test_session.py.
    with pytest.raises(SystemExit) as e:
        main(["demo", "--calibration-frames", "0"])
    assert e.value.code == 2
    assert "positive integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["demo", "--frames", "x"])


def test_detect_writes_a_detections_table(tmp_path, capsys):
    import pandas as pd

    from detect import DETECTION_COLUMNS

    take = tmp_path / "t"
    assert main(["simulate", "study", "--out", str(take), "--frames", "1", "--quiet",
                 "--workers", "1"]) == 0
    out = tmp_path / "det" / "detections.parquet"
    assert main(["detect", str(take), "--out", str(out), "--quiet", "--workers", "1",
                 "--estimator", "ellipse"]) == 0
    assert "wrote" in capsys.readouterr().out
    det = pd.read_parquet(out)
    assert list(det.columns) == DETECTION_COLUMNS
    assert sorted(det.frame.unique()) == [0, 1, 2, 3] and len(det) >= 14
    r = run_cli("detect", str(take), "--out", str(out), "--threshold", "lots", "--workers", "1")
    assert r.returncode == 2 and "threshold" in r.stderr and "Traceback" not in r.stderr
