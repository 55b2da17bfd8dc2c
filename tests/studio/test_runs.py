"""``mocap run`` (:mod:`studio.runs`) on a small simulated take on disk: outputs, report, reuse, bad input.

The take (``sim``) is the session fixture of conftest.py.
"""

import numpy as np
import pandas as pd
import pytest

from calib import Rig
from calib.errors import RigFileError
from mocap.errors import MocapError
from studio import cmd_run
from studio.config import RunConfig
from studio.inputs import RunInputError
from studio.pipeline import reprojection_summary
from studio.report import SECTIONS
from studio.runs import run_take


def _parser():
    from studio.cli import _Parser

    p = _Parser(prog="mocap")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    cmd_run.register(sub)
    return p


def _cli(*argv):
    args = _parser().parse_args(["run", *map(str, argv), "--quiet", "--workers", "1"])
    return args.func(args)


@pytest.fixture(scope="module")
def run(sim):
    """``mocap run`` with two_hypothesis: the blobs its likelihood-ratio test judges partly hidden."""
    root, _, cal = sim
    config = RunConfig.from_dict({"detect": {"estimator": "two_hypothesis"}})
    return run_take(root / "walk", root / "out", config, calibration=cal, workers=1, progress=False)


def test_outputs_are_written_and_agree(run, sim):
    from triangulate import read_c3d

    out = run.out
    for name in ("detections.parquet", "points.parquet", "observations.parquet", "take.c3d", "recording.rrd",
                 "report.md"):
        assert (out / name).is_file(), name
    assert not (out / "calibration.toml").exists()          # not calibrated here
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left
    assert sorted(run.files) == ["detections", "observations", "points", "recording", "report", "take"]
    pts = pd.read_parquet(out / "points.parquet")
    assert len(pts) == len(run.points)
    det = pd.read_parquet(out / "detections.parquet")
    assert len(det) == len(run.detections[run.estimator])
    c3d = read_c3d(out / "take.c3d")
    tracks = sorted(run.points.loc[run.points.track >= 0, "track"].unique())
    assert c3d.positions.shape[1] == len(tracks)
    # every C3D position is a reconstructed point of that frame (metres as read back)
    f0 = int(run.points.frame.min())
    xyz = run.points[run.points.frame == f0][["x", "y", "z"]].to_numpy()
    p0 = c3d.positions[0][np.isfinite(c3d.positions[0]).all(axis=1)]
    assert c3d.rate_hz == run.fps and c3d.frames[0] == f0
    assert len(p0) and np.linalg.norm(p0[:, None] - xyz[None], axis=2).min(axis=1).max() < 1e-3


def test_observations_name_the_detections_blobs_and_their_pixels(run):
    """Each view of observations.parquet is a blob of detections.parquet, at the centre it used."""
    from triangulate import OBSERVATION_COLUMNS

    obs = pd.read_parquet(run.out / "observations.parquet")
    det = pd.read_parquet(run.out / "detections.parquet")
    assert list(obs.columns) == OBSERVATION_COLUMNS and len(obs) == run.measured["n_cams"].sum()
    assert det["blob_id"].is_unique and obs["blob_id"].isin(det["blob_id"]).all()
    used = det.set_index("blob_id").loc[obs["blob_id"]]
    assert (used["camera"].to_numpy() == obs["camera"].to_numpy()).all()
    assert (used["frame"].to_numpy() == obs["frame"].to_numpy()).all()
    alt = obs["used_alt"].to_numpy(bool)
    want_x = np.where(alt, used["x_alt"], used["x"])
    want_y = np.where(alt, used["y_alt"], used["y"])
    np.testing.assert_array_equal(obs["x_px"].to_numpy(), want_x)
    np.testing.assert_array_equal(obs["y_px"].to_numpy(), want_y)
    assert not np.isnan(want_x).any()
    assert (used["x_alt"].to_numpy()[alt] != used["x"].to_numpy()[alt]).all()
    # two_hypothesis flags partly hidden blobs by its likelihood-ratio test; the points use them
    assert used["occluded"].to_numpy(bool).any()
    # one view per camera per point, and each point's views are its n_cams
    assert not obs.duplicated(["frame", "point", "camera"]).any()
    n = obs.groupby(["frame", "point"]).size().sort_index()
    pts = run.measured.set_index(["frame", "point"])["n_cams"].sort_index()
    assert n.tolist() == pts.tolist()


def test_reconstruction_matches_the_truth(run, sim):
    s = run.summary
    assert s is not None and s.markers > 100
    assert s.reconstructed > 0.95 and s.ghosts < 0.02
    assert s.median_mm < 0.5
    # with the true rig, each camera's residual is sub-pixel and the views add up to the points' n_cams
    rep = reprojection_summary(run.rig, run.measured, run.observations)
    assert rep["views"].sum() == run.measured["n_cams"].sum()
    assert (rep["rms_px"] < 0.5).all()
    np.testing.assert_allclose(run.calibration_errors["centre_mm"], 0.0, atol=1e-9)


def test_report_has_every_section(run):
    text = (run.out / "report.md").read_text()
    at = [text.index(s) for s in SECTIONS]
    assert at == sorted(at)
    assert "From the calibration file" in text and "123 wand frames" in text
    assert "| cam7 | 0.080 | - |" in text                    # its [metadata] rms_px, no sigma
    for est in run.detections:  # the config's compare estimators, against the 2D truth
        assert f"| {est} |" in text
    assert f"{100 * run.summary.reconstructed:.2f}% were reconstructed" in text
    assert f"| 3D points per frame (mean) | {len(run.measured) / len(run.take):.1f} |" in text
    for cam in run.rig.names:
        assert f"| {cam} |" in text
    n = run.detections[run.estimator].groupby("camera").size()
    assert f"| cam0 | {n['cam0']} |" in text                # blobs per camera, as integers


def test_recording_holds_cameras_points_and_metrics(run):
    from studio.recording import read_recording

    rec = read_recording(run.out / "recording.rrd")
    for cam in run.rig.names:
        assert f"/world/cams/{cam}" in rec
    assert "/world/points" in rec and "/report" in rec
    metrics = [k for k in rec if k.startswith("/metrics/reprojection_rms_px")]
    assert len(metrics) == len(run.rig)


def test_detections_are_reused_from_a_saved_table(run, sim, tmp_path):
    root, _, cal = sim
    out = tmp_path / "again"
    assert _cli(root / "walk", "--calibration", cal, "--detections", run.out / "detections.parquet",
                "--config", root / "norec.toml", "--out-dir", out) == 0
    again = pd.read_parquet(out / "points.parquet")
    cols = ["frame", "x", "y", "z", "n_cams", "track"]
    pd.testing.assert_frame_equal(again[cols], run.points[cols].reset_index(drop=True))
    assert not (out / "recording.rrd").exists()
    assert "| detect |" not in (out / "report.md").read_text()


@pytest.fixture
def fake_calibration(sim, monkeypatch):
    """Replace the calibration stage by one returning the true rig (the solver itself is calib's).

    Returns the dict where each call records its take, detections, guesses and plan;
    ``fail`` set in it makes the stage raise a CalibrationError.
    """
    import studio.runs
    from calib.calibrate import CalibrationError, CalibrationReport
    from calib.wand import coverage

    _, take, _ = sim
    seen = {}

    def fake_stage(cal_take, detections, cameras, config, plan, require_floor=True, say=None):
        seen.update(take=cal_take, n=len(detections), cameras=cameras, plan=plan)
        if seen.get("fail"):
            raise CalibrationError("the wand was never seen whole by two cameras")
        obs = np.full((len(take.rig), 1, 4, 2), 100.0)
        cov = coverage(obs, [c.size for c in take.rig], take.rig.names)
        rep = CalibrationReport(cameras=take.rig.names, excluded={}, coverage=cov,
                                rms_px={c: 0.0421 for c in take.rig.names},
                                wand_length_mm=(0.01, 0.2, 1), frames_used=1)
        return studio.runs.CalibrationRun(rig=take.rig, report=rep, detections=detections)

    monkeypatch.setattr(studio.runs, "calibrate_stage", fake_stage)
    return seen


def test_calibration_take_calibrates_first(run, sim, tmp_path, fake_calibration):
    """The calibration-take path: its detections, guesses and outputs."""
    root, take, _ = sim
    seen = fake_calibration
    out = tmp_path / "calibrated"
    det = run.out / "detections.parquet"
    assert _cli(root / "walk", "--calibration-take", root / "walk", "--calibration-detections", det,
                "--detections", det, "--config", root / "norec.toml", "--out-dir", out) == 0
    assert seen["n"] == len(run.detections[run.estimator])
    for guess, true in zip(seen["cameras"], take.rig, strict=True):  # focal only, not the truth
        assert guess.K[0, 0] == true.K[0, 0]
        np.testing.assert_allclose(guess.K[:2, 2], [(true.width - 1) / 2, (true.height - 1) / 2])
        assert not np.any(guess.dist) and np.allclose(guess.t, 0)
    rig = Rig.load(out / "calibration.toml")
    np.testing.assert_allclose(rig["cam3"].t, take.rig["cam3"].t)
    for name in ("calibration_report.md", "calibration_report_coverage.png", "calibration_detections.parquet",
                 "points.parquet"):
        assert (out / name).is_file(), name
    text = (out / "report.md").read_text()
    assert "Calibrated by this run" in text and "0.042" in text


def test_calibrate_names_the_report_after_the_calibration(run, sim, tmp_path, fake_calibration, mocap):
    root, take, _ = sim
    det = run.out / "detections.parquet"
    base = ["calibrate", root / "walk", "--detections", det, "--quiet", "--workers", "1",
            "--wand-offsets", "0,0.15,0.5"]
    status, out, _ = mocap(*base, "--out", tmp_path / "cal.toml")
    assert status == 0
    assert f"wrote {tmp_path / 'cal.toml'} and {tmp_path / 'cal_report.md'}: 8 cameras" in out
    assert fake_calibration["plan"].offsets_m == (0.0, 0.15, 0.5)  # the command line's wand
    np.testing.assert_allclose(Rig.load(tmp_path / "cal.toml")["cam5"].R, take.rig["cam5"].R)
    assert "cal_report_coverage.png" in (tmp_path / "cal_report.md").read_text()  # the figure beside it
    assert mocap(*base, "--out", tmp_path / "calibration.toml")[0] == 0
    figures = [f"_report_{k}.png" for k in ("coverage", "residuals", "wand_length", "volume")]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["cal.toml", "cal_report.md", "calibration.toml", "calibration_report.md"]
        + [s + f for s in ("cal", "calibration") for f in figures])  # two calibrations keep both reports
    assert "## Certificate" in (tmp_path / "cal_report.md").read_text()
    # a calibration that fails writes nothing and leaves the earlier one
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    fake_calibration["fail"] = True
    status, _, err = mocap(*base, "--out", tmp_path / "cal.toml")
    assert status == 2 and err.strip() == "mocap: error: the wand was never seen whole by two cameras"
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_certificate_tolerances_come_from_the_run_config(run, sim, tmp_path, fake_calibration, mocap):
    root, _, _ = sim
    strict = tmp_path / "strict.toml"
    strict.write_text("[certificate]\nmax_rms_px = 0.03\nmax_wand_length_std_mm = 0.25\n")
    base = ["calibrate", root / "walk", "--detections", run.out / "detections.parquet", "--quiet",
            "--workers", "1", "--out", tmp_path / "cal.toml", "--config"]
    assert mocap(*base, strict)[0] == 0
    text = (tmp_path / "cal_report.md").read_text()
    assert "**FAIL** against the stated tolerances" in text
    assert "- FAIL reprojection RMS cam0: 0.042 px > 0.030 px" in text  # the fake calibration's 0.0421
    assert "- PASS wand length std wand: 0.200 mm <= 0.250 mm" in text
    assert "- NOT MEASURED camera centre std cam0 (tolerance 2.000 mm)" in text  # no marginals
    bad = tmp_path / "bad.toml"
    bad.write_text("[certificate]\nmax_rms_px = -1\n")
    status, _, err = mocap(*base, bad)
    assert status == 2 and "certificate.max_rms_px must be" in err


# ---------------------------------------------------------------------- bad input
def test_a_missing_take(sim, tmp_path):
    root, _, cal = sim
    with pytest.raises(FileNotFoundError, match="take not found"):
        _cli(tmp_path / "nowhere", "--calibration", cal, "--out-dir", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_a_calibration_that_does_not_load(sim, tmp_path):
    root, _, _ = sim
    bad = tmp_path / "bad.toml"
    bad.write_text("[cam_0]\nname = 'cam0'\nsize = [10, 10]\n")
    with pytest.raises(RigFileError, match="bad.toml"):
        _cli(root / "walk", "--calibration", bad, "--out-dir", tmp_path / "o")
    with pytest.raises(FileNotFoundError, match="calibration file not found"):
        _cli(root / "walk", "--calibration", tmp_path / "none.toml", "--out-dir", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_cameras_absent_from_the_calibration(sim, tmp_path):
    root, take, _ = sim
    partial = Rig(tuple(c for c in take.rig if c.name != "cam5")).save(tmp_path / "seven.toml")
    with pytest.raises(RunInputError, match=r"no camera\(s\) \['cam5'\]"):
        _cli(root / "walk", "--calibration", partial, "--out-dir", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_a_calibration_of_other_image_sizes(sim, tmp_path):
    root, take, _ = sim
    cams = tuple(c.replace(size=(640, 512)) if c.name == "cam2" else c for c in take.rig)
    other = Rig(cams).save(tmp_path / "small.toml")
    with pytest.raises(RunInputError, match=r"'cam2'.* 1280 x 1024 px .* 640 x 512"):
        _cli(root / "walk", "--calibration", other, "--out-dir", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_an_empty_take(sim, tmp_path):
    from datasets.takes import write_take

    root, take, cal = sim
    blank = [np.zeros((c.height, c.width), np.uint8) for c in take.rig]
    write_take(tmp_path / "dark", take.rig, [(0, blank)], fps=120.0)
    with pytest.raises(RunInputError, match="no blobs detected"):
        _cli(tmp_path / "dark", "--calibration", cal, "--out-dir", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_one_calibration_is_required(sim, tmp_path):
    root, _, cal = sim
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["run", str(root / "walk")])
    assert e.value.code == 2
    with pytest.raises(RunInputError, match="exactly one"):
        run_take(root / "walk", tmp_path / "o", calibration=cal, calibration_take=root / "walk")


def test_a_bad_detections_table(sim, tmp_path):
    root, _, cal = sim
    table = tmp_path / "det.parquet"
    pd.DataFrame({"frame": [0], "camera": ["cam9"], "x": [1.0], "y": [2.0]}).to_parquet(table)
    with pytest.raises(RunInputError, match="cam9"):
        _cli(root / "walk", "--calibration", cal, "--detections", table, "--out-dir", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_cli_prints_a_summary(sim, run, tmp_path, capsys):
    root, _, cal = sim
    assert _cli(root / "walk", "--calibration", cal, "--detections", run.out / "detections.parquet",
                "--config", root / "norec.toml", "--out-dir", tmp_path / "p") == 0
    out = capsys.readouterr().out
    assert f"-> {len(run.measured)} points" in out and "report:" in out



# ---------------------------------------------------------------------- report helpers
def test_track_statistics_counts_lengths_and_gaps():
    from studio.tables import track_statistics

    # track 0: frames 0-5 with frames 1 and 3-4 filled (two gaps); track 1: frames 2-3; one stray point
    pts = pd.DataFrame({"frame": [0, 1, 2, 3, 4, 5, 2, 3, 0],
                        "track": [0, 0, 0, 0, 0, 0, 1, 1, -1],
                        "filled": [False, True, False, True, True, False, False, False, False]})
    s = track_statistics(pts.sample(frac=1.0, random_state=1))  # any row order
    assert (s["tracks"], s["length_min"], s["length_max"]) == (2, 2, 6)
    assert (s["untracked"], s["filled"], s["gaps"]) == (1, 3, 2)
    assert s["measured_median"] == 2.5


def test_detection_statistics_per_camera():
    from studio.tables import detection_statistics

    det = pd.DataFrame({"frame": [0, 0, 1, 1, 1], "camera": ["a", "a", "a", "b", "b"],
                        "occluded": [False, True, False, False, False]})
    s = detection_statistics(det, ["a", "b", "c"], n_frames=2)
    assert s.loc["a", "blobs"] == 3 and s.loc["a", "blobs_per_image"] == 1.5
    assert (s.loc["b", "min_per_image"], s.loc["b", "max_per_image"]) == (0, 2)
    assert s.loc["c", "blobs"] == 0
    np.testing.assert_allclose(s.loc["a", "occluded_pct"], 100 / 3)
    judged = det.assign(occluded=[True, True, False, False, True])
    s2 = detection_statistics(det, ["a", "b"], 2, judged)
    np.testing.assert_allclose(s2["occluded_pct"], [200 / 3, 50.0])


def test_run_refuses_a_bad_marker_set_file_before_any_work(sim, tmp_path):
    root, _, cal = sim
    bad = tmp_path / "body.toml"
    bad.write_text('name = "body"\n[[markers]]\nname = "A"\n[[markers]]\nname = "A"\n')
    out = tmp_path / "out"
    with pytest.raises(MocapError) as e:
        _cli(root / "walk", "--calibration", cal, "--out-dir", out, "--marker-set", bad)
    assert "body.toml" in str(e.value) and "A" in str(e.value)
    assert not out.exists()


def test_run_labels_with_a_marker_set_file(sim, tmp_path):
    from triangulate import MarkerSet, write_marker_set

    root, take, cal = sim
    tri = MarkerSet.from_positions("tri", ("p", "q", "r"), [[0, 0, 0], [0.1, 0, 0], [0, 0.12, 0]])
    path = write_marker_set(tri, tmp_path / "tri.toml")
    run = run_take(root / "walk", tmp_path / "out", RunConfig(), calibration=cal, workers=1, progress=False,
                   marker_set_files=[path])
    assert {"label", "marker_set"} <= set(run.points.columns)
