"""``mocap triangulate --marker-set FILE``: tracks named after a marker-set file, in the C3D and TRC too."""

import numpy as np
import pandas as pd
import pytest

from datasets.rigs import default_studio
from datasets.scenes import THREE_WAND_OFFSETS_M
from mocap.files import read_table
from studio.cli import _Parser
from studio.cmd_triangulate import register
from triangulate import MarkerSet, MarkerSetFileError, read_c3d, read_trc, write_marker_set

RATE_HZ = 120.0
CLUSTER = np.array([[0.0, 0.0, 0.0], [0.09, 0.0, 0.0], [0.0, 0.13, 0.0], [0.02, 0.05, 0.07]])  # m
NAMES = ("LASI", "RASI", "LPSI", "SACR")


def run(argv):
    p = _Parser(prog="mocap")
    register(p.add_subparsers(dest="command", parser_class=_Parser))
    args = p.parse_args(["triangulate", *argv])
    return args.func(args)


@pytest.fixture(scope="module")
def projected(tmp_path_factory):
    """A wand and a rigid 4-marker cluster moving for 60 frames, projected into the default studio."""
    d = tmp_path_factory.mktemp("markerset")
    rig = default_studio()
    rig.save(d / "calibration.toml")
    rng = np.random.default_rng(4)
    t = np.arange(60) / RATE_HZ
    centre = np.array([0.2, -0.1, 1.2]) + 0.3 * np.c_[np.sin(2 * t), np.cos(3 * t), 0.5 * np.sin(t)]
    u = np.c_[np.cos(4 * t), np.sin(4 * t), 0.4 + 0 * t]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    wand = centre[:, None] + np.asarray(THREE_WAND_OFFSETS_M)[None, :, None] * u[:, None]
    a = 1.5 * t
    rot = np.stack([np.c_[np.cos(a), -np.sin(a), 0 * a], np.c_[np.sin(a), np.cos(a), 0 * a],
                    np.c_[0 * a, 0 * a, 1 + 0 * a]], axis=1)  # (60, 3, 3) about z
    cluster = np.einsum("fij,mj->fmi", rot, CLUSTER) + np.array([-0.4, 0.5, 0.9]) + 0.2 * t[:, None, None]
    truth = np.concatenate([wand, cluster], axis=1)  # (60, 7, 3) m
    rows = []
    for f, X in enumerate(truth):
        px = rig.project(X) + rng.normal(0, 0.05, (len(rig), len(X), 2))
        for c, name in enumerate(rig.names):
            xy = px[c, rng.random(len(X)) > 0.05]
            inside = np.all((xy >= 0) & (xy < [rig[c].width, rig[c].height]), axis=1)
            rows.append(pd.DataFrame({"frame": f, "camera": name, "x": xy[inside, 0], "y": xy[inside, 1],
                                      "area": 20.0, "peak": 200.0}))
    pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=1).to_parquet(d / "detections.parquet")
    write_marker_set(MarkerSet.from_positions("pelvis", NAMES, CLUSTER, tolerance_m=0.003), d / "pelvis.toml")
    return d, truth


def test_marker_set_file_names_the_tracks_in_the_table_c3d_and_trc(projected, capsys):
    d, truth = projected
    out = d / "out"
    assert run([str(d / "detections.parquet"), "--calibration", str(d / "calibration.toml"),
                "--out", str(out / "points.parquet"), "--c3d", str(out / "take.c3d"),
                "--trc", str(out / "take.trc"), "--fps", str(RATE_HZ), "--label", "wand",
                "--marker-set", str(d / "pelvis.toml"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "labelled: LASI, LPSI, RASI, SACR, wand0, wand1, wand2" in printed
    pts = read_table(out / "points.parquet")
    assert set(pts.loc[pts["label"] == "SACR", "marker_set"]) == {"pelvis"}
    c3d = read_c3d(out / "take.c3d")
    assert c3d.labels == ("wand0", "wand1", "wand2", *NAMES)  # the sets' order: --label, then files
    err = np.linalg.norm(c3d.positions - truth, axis=2)  # each name on its own marker
    assert np.nanmax(err) < 3e-3 and np.isfinite(err).mean() > 0.9
    assert read_trc(out / "take.trc").labels == c3d.labels


def test_a_bad_marker_set_file_is_refused_before_any_work(projected, tmp_path):
    d, _ = projected
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[markers]]\nname = "a"\n[[markers]]\nname = "a"\n')
    with pytest.raises(MarkerSetFileError, match=r"markers\[1\].name 'a' names a marker twice"):
        run([str(d / "detections.parquet"), "--calibration", str(d / "calibration.toml"),
             "--out", str(tmp_path / "p.parquet"), "--fps", str(RATE_HZ), "--marker-set", str(bad)])
    assert not (tmp_path / "p.parquet").exists()
