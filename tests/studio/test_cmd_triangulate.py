"""``mocap triangulate``: detections or a rendered take -> tracked points, observations, C3D and TRC."""

import numpy as np
import pandas as pd
import pytest

from datasets.rigs import default_studio
from datasets.scenes import THREE_WAND_OFFSETS_M
from datasets.simulate import simulate
from mocap.errors import MocapError
from mocap.files import read_table
from studio.cli import EXIT_BAD_INPUT, _Parser, main
from studio.cmd_triangulate import register
from triangulate import OBSERVATION_COLUMNS, read_c3d, read_trc

RATE_HZ = 120.0


def parser():
    p = _Parser(prog="mocap")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    register(sub)
    return p


def run(argv):
    args = parser().parse_args(["triangulate", *argv])
    return args.func(args)


@pytest.fixture(scope="module")
def projected(tmp_path_factory):
    """A wand and 4 free markers moving for 60 frames, projected into the default studio."""
    d = tmp_path_factory.mktemp("projected")
    rig = default_studio()
    rig.save(d / "calibration.toml")
    rng = np.random.default_rng(0)
    t = np.arange(60) / RATE_HZ
    centre = np.array([0.2, -0.1, 1.2]) + 0.3 * np.c_[np.sin(2 * t), np.cos(3 * t), 0.5 * np.sin(t)]
    u = np.c_[np.cos(4 * t), np.sin(4 * t), 0.4 + 0 * t]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    wand = centre[:, None] + np.asarray(THREE_WAND_OFFSETS_M)[None, :, None] * u[:, None]
    free = rng.uniform([-1, -1, 0.3], [1, 1, 1.8], (4, 3)) + 0.5 * t[:, None, None] * np.array([1, 0, 0.2])
    truth = np.concatenate([wand, free], axis=1)  # (60, 7, 3) m
    rows = []
    for f, X in enumerate(truth):
        px = rig.project(X) + rng.normal(0, 0.05, (len(rig), len(X), 2))  # (n_cams, 7, 2)
        for c, name in enumerate(rig.names):
            keep = rng.random(len(X)) > 0.1  # each blob missed 10% of the time
            xy = px[c, keep]
            ghost = rng.uniform([0, 0], [rig[c].width, rig[c].height], (rng.poisson(0.5), 2))
            xy = np.vstack([xy, ghost])
            size = np.array([rig[c].width, rig[c].height])
            inside = np.all((xy >= 0) & (xy < size), axis=1)
            rows.append(pd.DataFrame({"frame": f, "camera": name, "x": xy[inside, 0],
                                      "y": xy[inside, 1], "area": 20.0, "peak": 200.0}))
    det = pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=1)
    det.to_parquet(d / "detections.parquet")
    return d, truth


def test_triangulate_detections_to_tracks_c3d_and_trc(projected, capsys):
    d, truth = projected
    out = d / "out"
    assert run([str(d / "detections.parquet"), "--calibration", str(d / "calibration.toml"),
                "--out", str(out / "points.parquet"), "--c3d", str(out / "take.c3d"),
                "--trc", str(out / "take.trc"), "--fps", str(RATE_HZ), "--label", "wand",
                "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "wrote" in printed and "60 frames at 120 Hz" in printed
    assert "labelled: wand0, wand1, wand2" in printed
    pts = read_table(out / "points.parquet", columns=["frame", "point", "x", "y", "z", "n_cams", "rms_px",
                                                      "track", "filled", "label"])
    measured = pts[~pts["filled"] & (pts["track"] >= 0)]
    # Every point near a true marker; every true marker found in nearly every frame.
    xyz = measured[["x", "y", "z"]].to_numpy()
    dist = np.linalg.norm(xyz[:, None] - truth[measured["frame"].to_numpy()], axis=2)
    nearest = dist.argmin(axis=1)
    assert np.median(dist.min(axis=1)) < 0.5e-3 and dist.min(axis=1).max() < 3e-3
    assert len(measured) >= 0.95 * truth.shape[0] * truth.shape[1]
    # One track per marker: each track's points are one marker.
    per_track = pd.Series(nearest).groupby(measured["track"].to_numpy()).nunique()
    assert (per_track == 1).all() and measured["track"].nunique() == 7
    # The wand's labels are its markers, in the C3D and TRC files too.
    c3d = read_c3d(out / "take.c3d")
    assert c3d.labels[:3] == ("wand0", "wand1", "wand2") and len(c3d.labels) == 7
    assert c3d.rate_hz == RATE_HZ and np.array_equal(c3d.frames, np.arange(60))
    err = np.linalg.norm(c3d.positions[:, :3] - truth[:, :3], axis=2)
    assert np.nanmax(err) < 3e-3 and np.isfinite(err).mean() > 0.95
    trc = read_trc(out / "take.trc")
    assert trc.labels == c3d.labels
    np.testing.assert_allclose(trc.positions, c3d.positions, atol=1e-6, equal_nan=True)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    d = tmp_path_factory.mktemp("rendered")
    take = simulate("calibration", d / "take", frames=4, wand="three", n_lframe_frames=0, seed=2,
                    progress=False, workers=1)
    return take


def test_triangulate_a_rendered_take(rendered, tmp_path, capsys):
    out = tmp_path / "points.parquet"
    # No --calibration: the take's own rig.toml.
    assert run([str(rendered.path), "--out", str(out), "--detections", str(tmp_path / "det.parquet"),
                "--observations", str(tmp_path / "obs.parquet"), "--estimator", "grey_com",
                "--workers", "1", "--quiet"]) == 0
    assert "4 frames at 120 Hz" in capsys.readouterr().out
    pts = read_table(out)
    det = read_table(tmp_path / "det.parquet")
    obs = read_table(tmp_path / "obs.parquet")
    truth = rendered.truth3d
    tracked = pts[~pts["filled"] & (pts["track"] >= 0)]
    for f, g in tracked.groupby("frame"):
        t = truth[truth["frame"] == f][["x", "y", "z"]].to_numpy()
        dist = np.linalg.norm(g[["x", "y", "z"]].to_numpy()[:, None] - t[None], axis=2)
        assert len(g) == 3 and dist.min(axis=1).max() < 2e-3  # the wand's three markers
    # Untracked points are few (the noise threshold sees the simulator's faint reflections: a
    # two-view point of them in one frame here, which no track takes).
    assert (pts["track"] < 0).sum() <= 2
    # The observations name the blobs of the detections written beside, by blob_id.
    assert list(obs.columns) == OBSERVATION_COLUMNS and det["blob_id"].is_unique
    used = det.set_index("blob_id").loc[obs["blob_id"]]
    assert (used["camera"].to_numpy() == obs["camera"].to_numpy()).all()
    assert (used["frame"].to_numpy() == obs["frame"].to_numpy()).all()
    np.testing.assert_array_equal(used["x"].to_numpy(), obs["x_px"].to_numpy())  # grey_com: no alternative
    # ... and each point's views are its n_cams.
    n_views = obs.groupby(["frame", "point"]).size()
    measured = pts[~pts["filled"]].set_index(["frame", "point"])["n_cams"]
    assert n_views.sort_index().tolist() == measured.sort_index().tolist()


def test_bad_input_gives_one_line_and_status_2(projected, tmp_path, capsys):
    d, _ = projected
    det = str(d / "detections.parquet")
    out = str(tmp_path / "p.parquet")
    status = main(["triangulate", det, "--out", out, "--fps", "120"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == EXIT_BAD_INPUT and len(err) == 1 and "--calibration" in err[0]
    with pytest.raises(MocapError, match="--calibration"):
        run([det, "--out", out, "--fps", "120"])
    with pytest.raises(MocapError, match="--fps"):
        run([det, "--calibration", str(d / "calibration.toml"), "--out", out])
    with pytest.raises(FileNotFoundError):
        run([str(tmp_path / "none.parquet"), "--calibration", str(d / "calibration.toml"), "--out", out])
    wrong = default_studio()
    from calib import Rig

    Rig(list(wrong)[:7]).save(tmp_path / "seven.toml")  # detections name a camera it lacks
    with pytest.raises(MocapError, match=r"camera\(s\) \['cam7'\]"):
        run([det, "--calibration", str(tmp_path / "seven.toml"), "--out", out, "--fps", "120"])
    with pytest.raises(SystemExit):
        parser().parse_args(["triangulate", det, "--out", out, "--label", "nope"])
    assert not (tmp_path / "p.parquet").exists()


def test_progress_is_logged_off_a_terminal(projected, tmp_path, capsys, caplog):
    from studio.config import RunConfig
    from studio.runs import run_triangulate

    d, _ = projected
    config = RunConfig.from_dict({"run": {"fps": RATE_HZ}})
    with caplog.at_level("INFO", logger="mocap.progress"):
        s = run_triangulate(d / "detections.parquet", tmp_path / "p.parquet", config,
                            calibration=d / "calibration.toml", progress=True)
    lines = [r.getMessage() for r in caplog.records if r.name == "mocap.progress"]
    assert any(line.startswith("reconstruct: 100%") and "60/60" in line for line in lines), lines
    assert capsys.readouterr().out == ""  # progress is not output
    assert s.points["frame"].nunique() == 60 and s.points.loc[s.points.track >= 0, "track"].nunique() == 7
    assert (tmp_path / "p.parquet").is_file() and s.files == {"points": tmp_path / "p.parquet"}


def test_taped_markers_are_located_by_the_sphere_fit(tmp_path, capsys):
    take = simulate("bar", tmp_path / "bar", frames=2, seed=4, progress=False, workers=1)
    t3 = take.truth3d
    taped = t3[t3.taped.astype(bool)]
    errors = {}
    for flag in ([], ["--taped"]):
        out = tmp_path / f"points{len(flag)}.parquet"
        assert run([str(take.path), "--out", str(out), "--marker-radius-mm", "12.5", "--workers", "1",
                    "--quiet", *flag]) == 0
        pts = read_table(out)
        pts = pts[~pts["filled"]]
        e = []
        for _, row in taped.iterrows():
            g = pts[pts["frame"] == row.frame][["x", "y", "z"]].to_numpy()
            e.append(np.linalg.norm(g - row[["x", "y", "z"]].to_numpy(float), axis=1).min())
        errors[bool(flag)] = np.sqrt(np.mean(np.square(e)))
    assert "taped-sphere fit: " in capsys.readouterr().out
    assert errors[True] < 1e-4 and errors[True] < 0.3 * errors[False]  # m


def test_taped_needs_the_images(projected, tmp_path, capsys):
    # (The marker radius now defaults to the take's, else the run config's [wand].)
    d, _ = projected
    base = ["triangulate", str(d / "detections.parquet"), "--calibration", str(d / "calibration.toml"),
            "--out", str(tmp_path / "p.parquet"), "--taped", "--fps", "120"]
    assert main([*base, "--marker-radius-mm", "12.5"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--taped needs the take's images" in err[0]
    assert not (tmp_path / "p.parquet").exists()
