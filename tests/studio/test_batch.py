"""mocap batch: a session's takes run into one folder each, skipped when unchanged, failures listed."""

import os
import shutil

import pandas as pd
import pytest

from studio.batch import DONE_FILE, SessionError, input_key, run_batch, take_fingerprint
from studio.config import RunConfig
from studio.distributed import ChunkError, chunk_frames

FAST = "[recording]\nenabled = false\n[detect]\ncompare = [\"grey_com_bg\"]\n"


@pytest.fixture(scope="module")
def session(sim, tmp_path_factory):
    """Three copies of the 4-frame simulated walk (a, b, c), a folder that is no take, a fast config."""
    root, take, cal = sim
    base = tmp_path_factory.mktemp("session")
    sess = base / "session"
    for name in "abc":
        shutil.copytree(take.path, sess / name)
    (sess / "notes").mkdir()
    (sess / "notes" / "readme.txt").write_text("not a take")
    config = RunConfig.from_toml(FAST)
    return base, sess, cal, config


@pytest.fixture(scope="module")
def first_run(session):
    base, sess, cal, config = session
    out = base / "out"
    return out, run_batch(sess, cal, out, config, workers=1)


def _mtimes(out):
    return {t: (out / t / "points.parquet").stat().st_mtime_ns for t in "abc"}


def test_every_take_runs_into_its_folder_with_one_summary(first_run, sim):
    out, result = first_run
    s = result.summary.set_index("take")
    assert list(s.index) == ["a", "b", "c", "notes"]
    assert list(s["status"]) == ["done", "done", "done", "not a take"]
    assert "nothing to read" in s.loc["notes", "reason"]
    assert (s.loc[list("abc"), "frames"] == 4).all() and (s.loc[list("abc"), "cameras"] == 8).all()
    assert (s.loc[list("abc"), "recall"] > 0.95).all() and (s.loc[list("abc"), "ghosts"] < 0.02).all()
    assert (s.loc[list("abc"), "tracks"] > 0).all()
    assert (s.loc[list("abc"), "reprojection_rms_px"] < 0.5).all()
    for t in "abc":
        assert (out / t / "points.parquet").is_file() and (out / t / DONE_FILE).is_file()
    csv = pd.read_csv(out / "summary.csv")
    assert list(csv["take"]) == ["a", "b", "c", "notes"]
    assert "| a | done | 4 | 8 |" in (out / "summary.md").read_text()
    # the same takes give the same points (a copy of one take)
    a = pd.read_parquet(out / "a" / "points.parquet")
    pd.testing.assert_frame_equal(a, pd.read_parquet(out / "c" / "points.parquet"))


def test_a_rerun_skips_every_finished_take(session, first_run):
    base, sess, cal, config = session
    out, _ = first_run
    before = _mtimes(out)
    again = run_batch(sess, cal, out, config, workers=1).summary.set_index("take")
    assert list(again.loc[list("abc"), "status"]) == ["skipped"] * 3
    assert (again.loc[list("abc"), "frames"] == 4).all()  # the recorded rows
    assert _mtimes(out) == before


def test_touching_a_take_reruns_only_it_and_a_killed_take_resumes(session, first_run):
    base, sess, cal, config = session
    out, _ = first_run
    png = next((sess / "b" / "frames").rglob("*.png"))
    st = png.stat()
    os.utime(png, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    (out / "c" / DONE_FILE).unlink()  # as a run killed after c's outputs, before its record
    before = _mtimes(out)
    s = run_batch(sess, cal, out, config, workers=1).summary.set_index("take")
    assert list(s.loc[list("abc"), "status"]) == ["skipped", "done", "done"]
    after = _mtimes(out)
    assert after["a"] == before["a"] and after["b"] != before["b"] and after["c"] != before["c"]


def test_a_failing_take_is_listed_with_its_reason_and_the_others_finish(session, tmp_path, mocap):
    base, sess, cal, _ = session
    bad_sess = tmp_path / "bad_session"
    shutil.copytree(sess / "a", bad_sess / "a")
    shutil.copytree(sess / "a", bad_sess / "broken")
    png = sorted((bad_sess / "broken" / "frames").rglob("*.png"))[1]
    png.write_bytes(b"not a png")
    (tmp_path / "fast.toml").write_text(FAST)
    status, out, err = mocap("batch", bad_sess, "--calibration", cal, "--config", tmp_path / "fast.toml",
                             "--out-dir", tmp_path / "o", "--workers", "1")
    assert status == 1
    assert "broken: failed: TakeError:" in out and "not a readable image" in out
    s = pd.read_csv(tmp_path / "o" / "summary.csv").set_index("take")
    assert s.loc["a", "status"] == "done" and s.loc["broken", "status"] == "failed"
    assert png.name in s.loc["broken", "reason"]
    assert not (tmp_path / "o" / "broken" / DONE_FILE).exists()
    assert (tmp_path / "o" / "a" / "points.parquet").is_file()


def test_the_input_key_follows_the_files_the_config_and_the_calibration(session, tmp_path):
    base, sess, cal, config = session
    take = sess / "a"
    key = input_key(take, config, cal)
    assert input_key(take, config, cal) == key
    assert input_key(take, RunConfig(), cal) != key
    other_cal = tmp_path / "cal.toml"
    other_cal.write_text(cal.read_text() + "\n")
    assert input_key(take, config, other_cal) != key
    copy = tmp_path / "copy"
    shutil.copytree(take, copy)  # the same files with other mtimes
    f = copy / "manifest.json"
    os.utime(f, ns=(f.stat().st_atime_ns, (take / "manifest.json").stat().st_mtime_ns))
    fp = take_fingerprint(copy)
    f.write_bytes(f.read_bytes().replace(b"{", b"{ ", 1))
    assert take_fingerprint(copy) != fp


def test_bad_sessions_are_refused_before_any_work(session, tmp_path, mocap):
    base, sess, cal, config = session
    with pytest.raises(SessionError, match="not found"):
        run_batch(tmp_path / "missing", cal, tmp_path / "o", config)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SessionError, match="has no take"):
        run_batch(tmp_path / "empty", cal, tmp_path / "o", config)
    with pytest.raises(FileNotFoundError):
        run_batch(sess, tmp_path / "nocal.toml", tmp_path / "o", config)
    assert not (tmp_path / "o").exists()
    status, _, err = mocap("batch", sess, "--calibration", cal, "--scheduler", "somewhere")
    assert status == 2 and "expected local:N" in err
    status, _, err = mocap("batch", sess, "--calibration", cal, "--scheduler", "local:0")
    assert status == 2 and "at least 1 worker" in err


def test_chunks_cut_the_frames_in_order_and_refuse_a_size_of_0():
    assert chunk_frames(list(range(7)), 1, 3) == [[0, 1, 2], [3, 4, 5], [6]]
    assert sum(chunk_frames(list(range(1000)), 2), []) == list(range(1000))
    with pytest.raises(ChunkError, match="at least 1 frame, got 0"):
        chunk_frames(list(range(7)), 1, 0)
