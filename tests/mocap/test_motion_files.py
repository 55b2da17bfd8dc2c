"""C3D, TRC and Parquet: written, read back, equal to what went in; never half-written."""

import struct

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.walking import load_c3d_markers
from mocap.files import OutputError, TableError, read_table, write_table
from mocap.motion_files import ExportError, read_c3d, read_c3d_cameras, read_trc, write_c3d, write_trc
from mocap.trajectories import Trajectories
from triangulate.gaps import fill_gaps
from triangulate.tracks import TrackerConfig, link_tracks, trajectories

WALK = load_c3d_markers()


def walk_table(n_frames=60, n_markers=8, first=5, hide=((2, 10, 14), (5, 30, 45))):
    """A tracked points table of real walking markers, some hidden for a few frames."""
    pos = WALK.positions[:n_frames, :n_markers].copy()
    for m, a, b in hide:
        pos[a:b, m] = np.nan
    fr, mk = np.nonzero(np.isfinite(pos[..., 0]))
    df = pd.DataFrame({"frame": fr + first, "point": np.arange(len(fr)), "x": pos[fr, mk, 0],
                       "y": pos[fr, mk, 1], "z": pos[fr, mk, 2], "n_cams": 4, "rms_px": 0.12})
    cfg = TrackerConfig(max_gap=5)
    tracked = fill_gaps(link_tracks(df.assign(marker=mk), WALK.rate_hz, cfg), cfg)
    marker_of_track = tracked[tracked["marker"] >= 0].groupby("track")["marker"].first()
    tracked["label"] = np.asarray(WALK.labels)[marker_of_track[tracked["track"]].to_numpy()]
    return tracked.drop(columns="marker"), pos


def only_files(folder):
    return sorted(p.name for p in folder.iterdir())


def test_c3d_round_trip_values_labels_rate_and_gaps(tmp_path):
    tracked, pos = walk_table()
    tr = trajectories(tracked, order=WALK.labels)
    out = write_c3d(tmp_path / "take.c3d", tr, WALK.rate_hz)
    assert only_files(tmp_path) == ["take.c3d"]
    back = read_c3d(out)
    assert back.labels == tr.labels == WALK.labels[:8]
    assert back.rate_hz == WALK.rate_hz
    assert np.array_equal(back.frames, np.arange(5, 65))
    # float32 storage in mm: about 1e-7 relative
    np.testing.assert_allclose(back.positions, tr.positions, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(back.positions[:, :8][np.isfinite(pos)].reshape(-1),
                               pos[np.isfinite(pos)].reshape(-1), atol=1e-6)
    # Gap of 4 frames filled (residual 0), gap of 15 frames missing (residual -1, NaN).
    col2, col5 = 2, 5
    assert (back.residual_mm[10:14, col2] == 0).all() and np.isfinite(back.positions[10:14, col2]).all()
    assert (back.residual_mm[30:45, col5] == -1).all() and np.isnan(back.positions[30:45, col5]).all()
    assert (back.residual_mm[~tr.filled & np.isfinite(tr.positions[..., 0])] > 0).all()
    # The simulator's loader (the same reader, the default file aside) agrees.
    theirs = load_c3d_markers(out)
    assert theirs.labels == back.labels and theirs.rate_hz == back.rate_hz
    np.testing.assert_allclose(theirs.positions, back.positions, equal_nan=True)


def test_c3d_bytes_follow_the_c3d_format(tmp_path):
    """Header words and float point records read straight from the file, without ezc3d."""
    tracked, pos = walk_table()
    tr = trajectories(tracked, order=WALK.labels)
    mask = np.zeros((60, 8, 8), bool)
    mask[:, :, [0, 3, 6]] = True
    res = np.full((60, 8), 0.37)
    raw = write_c3d(tmp_path / "take.c3d", tr, WALK.rate_hz, residual_mm=res, camera_mask=mask).read_bytes()
    param_block, key, n_points, n_analog, first, last = struct.unpack_from("<BBHHHH", raw, 0)
    scale, data_block, _, rate = struct.unpack_from("<fHHf", raw, 12)
    assert key == 0x50 and raw[(param_block - 1) * 512 + 3] == 84  # C3D key; Intel processor
    assert (n_points, n_analog, first, last) == (8, 0, 6, 65)  # 1-based frames 6..65 = ours 5..64
    assert scale == np.float32(-0.01) and rate == WALK.rate_hz  # negative scale: float data
    rec = np.frombuffer(raw, "<f4", count=60 * 8 * 4, offset=(data_block - 1) * 512).reshape(60, 8, 4)
    missing = ~np.isfinite(tr.positions[..., 0])
    np.testing.assert_allclose(rec[..., :3][~missing], 1e3 * tr.positions[~missing], rtol=1e-6)
    assert (rec[missing] == [0, 0, 0, -1]).all()  # a gap: zeros, word -1
    assert (rec[..., 3][tr.filled] == 0).all()  # filled: residual 0, no camera
    measured = ~missing & ~tr.filled
    # measured: residual 37 steps of 0.01 mm in bits 0-7, cameras 1, 4, 7 in bits 8, 11, 14
    assert (rec[..., 3][measured] == 37 + (1 << 8) + (1 << 11) + (1 << 14)).all()


def test_c3d_read_by_the_strict_c3d_package_and_by_ezc3d(tmp_path):
    """The ``c3d`` package checks the header against the parameters and decodes the words by the spec."""
    c3d = pytest.importorskip("c3d")
    import ezc3d

    tracked, _ = walk_table()
    tr = trajectories(tracked, order=WALK.labels)
    rng = np.random.default_rng(3)
    res = rng.uniform(0.05, 2.0, (60, 8))
    mask = rng.random((60, 8, 7)) < 0.5
    path = write_c3d(tmp_path / "take.c3d", tr, WALK.rate_hz, residual_mm=res, camera_mask=mask)
    missing = ~np.isfinite(tr.positions[..., 0])
    with open(path, "rb") as fh, pytest.warns(UserWarning, match="No analog"):
        reader = c3d.Reader(fh)  # asserts header scale == POINT:SCALE, rate, point count
        assert [s.strip() for s in reader.point_labels] == list(WALK.labels[:8])
        assert reader.point_rate == WALK.rate_hz and reader.first_frame == 6 and reader.last_frame == 65
        frames = list(reader.read_frames())
    assert [f[0] for f in frames] == list(range(6, 66))
    pts = np.stack([f[1] for f in frames])  # (60, 8, 5): x, y, z mm, residual mm, camera byte
    np.testing.assert_allclose(pts[..., :3][~missing], 1e3 * tr.positions[~missing], rtol=1e-6)
    assert (pts[..., 3][missing] == -1).all() and (pts[..., 3][tr.filled] == 0).all()
    measured = ~missing & ~tr.filled
    assert measured.sum() > 400 and tr.filled.sum() == 4
    np.testing.assert_allclose(pts[..., 3][measured], np.round(res[measured] / 0.01) * 0.01, atol=1e-6)
    cam_byte = (mask * (1 << np.arange(7))).sum(axis=2)
    assert (pts[..., 4][measured] == cam_byte[measured]).all() and (pts[..., 4][tr.filled] == 0).all()
    # Ours reads the same words back; ezc3d reads positions, labels and gaps (its float-file
    # residual and camera bytes are swapped, so they are not compared).
    back = read_c3d(path)
    np.testing.assert_allclose(back.residual_mm[measured], pts[..., 3][measured], atol=1e-6)
    assert (back.residual_mm[missing] == -1).all() and np.array_equal(back.filled, tr.filled)
    cams = read_c3d_cameras(path)
    assert np.array_equal(cams[measured], mask[measured]) and not cams[missing | tr.filled].any()
    e = ezc3d.c3d(str(path))
    assert list(e["parameters"]["POINT"]["LABELS"]["value"]) == list(WALK.labels[:8])
    xyz = np.asarray(e["data"]["points"])[:3].transpose(2, 1, 0)
    np.testing.assert_allclose(xyz[~missing], 1e3 * tr.positions[~missing], rtol=1e-6)
    assert np.isnan(xyz[missing]).all()
    assert (np.asarray(e["data"]["meta_points"]["residuals"])[0].T[missing] == -1).all()


def test_c3d_camera_mask_checked(tmp_path, caplog):
    tr = Trajectories(("a", "b"), np.ones((3, 2, 3)), 100.0)
    with pytest.raises(ExportError, match=r"camera_mask must be a \(3, 2, n_cams\) bool"):
        write_c3d(tmp_path / "a.c3d", tr, camera_mask=np.zeros((3, 2)))
    with pytest.raises(ExportError, match="camera_mask"):
        write_c3d(tmp_path / "a.c3d", tr, camera_mask=np.zeros((3, 2, 8), int))
    assert not (tmp_path / "a.c3d").exists()
    mask = np.zeros((3, 2, 8), bool)
    mask[:, :, 7] = True  # the eighth camera has no bit
    write_c3d(tmp_path / "a.c3d", tr, camera_mask=mask)
    assert "7 cameras only" in caplog.text
    assert not read_c3d_cameras(tmp_path / "a.c3d").any()


def test_the_bundled_recording_has_measured_residuals():
    """Qualisys' words: residuals in bits 0-7 (mostly measured, none read as filled but a computed marker)."""
    res = WALK.residual_mm
    assert (res > 0).mean() > 0.9 and res.max() <= 255 * 0.0763


def test_c3d_of_the_real_recording_survives_a_round_trip(tmp_path):
    tr = Trajectories(WALK.labels, WALK.positions)
    res = np.random.default_rng(0).uniform(0.1, 2.0, WALK.positions.shape[:2])
    back = read_c3d(write_c3d(tmp_path / "walk.c3d", tr, WALK.rate_hz, residual_mm=res))
    assert back.labels == WALK.labels and back.positions.shape == (340, 55, 3)
    np.testing.assert_allclose(back.positions, WALK.positions, atol=1e-6)
    np.testing.assert_allclose(back.residual_mm, res, atol=0.0051)  # 0.01 mm steps



def test_a_file_read_back_writes_again_with_its_rate_residuals_and_gaps(tmp_path):
    tracked, _ = walk_table()
    first = read_c3d(write_c3d(tmp_path / "a.c3d", tracked, WALK.rate_hz,
                               residual_mm=np.full((60, 8), 0.37)))
    assert first.source == str(tmp_path / "a.c3d") and first.filled.sum() == 4  # the gap of 4 filled
    again = read_c3d(write_c3d(tmp_path / "b.c3d", first))  # no rate, no residuals: the file's own
    assert again.rate_hz == WALK.rate_hz and np.array_equal(again.frames, first.frames)
    np.testing.assert_array_equal(again.residual_mm, first.residual_mm)
    np.testing.assert_array_equal(again.filled, first.filled)
    res = again.residual_mm
    assert set(np.unique(res[res <= 0])) == {-1.0, 0.0}
    np.testing.assert_allclose(res[res > 0], 0.37, atol=1e-6)  # in 0.01 mm steps, stable
    np.testing.assert_allclose(again.positions, first.positions, atol=1e-9, equal_nan=True)
    trc = read_trc(write_trc(tmp_path / "a.trc", first))
    assert trc.rate_hz == WALK.rate_hz and trc.residual_mm is None and not trc.filled.any()
    with pytest.raises(ExportError, match="differs"):
        write_c3d(tmp_path / "c.c3d", first, 100.0)
    with pytest.raises(ExportError, match="no rate"):
        write_trc(tmp_path / "c.trc", tracked)
    gappy = Trajectories(first.labels, first.positions[:3], 100.0, frames=[0, 1, 5])
    with pytest.raises(ExportError, match="consecutive"):
        write_c3d(tmp_path / "c.c3d", gappy)
    assert not (tmp_path / "c.c3d").exists() and not (tmp_path / "c.trc").exists()

def test_trc_parsed_back(tmp_path):
    tracked, pos = walk_table()
    tr = trajectories(tracked)
    assert tr.labels == tuple(sorted(WALK.labels[:8]))  # same first frame: by name
    tr = trajectories(tracked, order=WALK.labels)
    out = write_trc(tmp_path / "take.trc", tr, WALK.rate_hz)
    lines = out.read_text().splitlines()
    assert lines[0].split("\t")[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    head = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
    assert head["NumFrames"] == "60" and head["NumMarkers"] == "8" and head["Units"] == "mm"
    assert float(head["DataRate"]) == WALK.rate_hz and head["OrigDataStartFrame"] == "6"
    assert lines[3].split("\t")[:3] == ["Frame#", "Time", WALK.labels[0]]
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"] and lines[5] == ""
    first = lines[6].split("\t")
    assert first[0] == "6" and float(first[1]) == pytest.approx(5 / WALK.rate_hz)
    assert float(first[2]) == pytest.approx(1e3 * tr.positions[0, 0, 0], abs=1e-4)
    row_missing = lines[6 + 35].split("\t")  # frame index 35: marker 6 (column 5) hidden
    assert row_missing[2 + 15:2 + 18] == ["NaN", "NaN", "NaN"]
    back = read_trc(out)
    assert back.labels == tr.labels and back.rate_hz == WALK.rate_hz
    assert np.array_equal(back.frames, tr.frames)
    np.testing.assert_allclose(back.positions, tr.positions, atol=0.51e-7, equal_nan=True)
    # Motion Analysis' own files leave a missing marker's fields empty: read as NaN too.
    out.write_text(out.read_text().replace("NaN", ""))
    np.testing.assert_allclose(read_trc(out).positions, tr.positions, atol=0.51e-7, equal_nan=True)


def test_trc_read_by_opensim(tmp_path):
    """OpenSim's own TRC reader (where its wheel installs) takes the file, y-up, gaps as NaN."""
    osim = pytest.importorskip("opensim")
    tracked, _ = walk_table(n_frames=20, n_markers=8, hide=((7, 3, 12), (2, 5, 15)))
    tr = trajectories(tracked, order=WALK.labels)
    assert np.isnan(tr.positions[:, -1]).any()  # the last column has a gap: the line's last fields
    table = osim.TimeSeriesTableVec3(str(write_trc(tmp_path / "y.trc", tr, WALK.rate_hz, axes="y-up")))
    assert table.getNumRows() == 20 and list(table.getColumnLabels()) == list(WALK.labels[:8])
    assert table.getTableMetaDataAsString("Units") == "mm"
    np.testing.assert_allclose(list(table.getIndependentColumn()), tr.frames / WALK.rate_hz, atol=1e-9)
    got = np.array([[[table.getRowAtIndex(i)[j][k] for k in range(3)] for j in range(8)] for i in range(20)])
    x, y, z = np.moveaxis(1e3 * tr.positions, 2, 0)
    np.testing.assert_allclose(got, np.stack([x, z, -y], axis=2), atol=1e-4, equal_nan=True)


def test_trc_y_up_turns_the_axes_for_opensim(tmp_path):
    tracked, _ = walk_table(n_frames=10, n_markers=3, hide=())
    tr = trajectories(tracked)
    back = read_trc(write_trc(tmp_path / "y.trc", tracked, WALK.rate_hz, axes="y-up"))
    x, y, z = np.moveaxis(tr.positions, 2, 0)
    np.testing.assert_allclose(back.positions, np.stack([x, z, -y], axis=2), atol=1e-7)
    assert np.allclose(back.positions[..., 1], z, atol=1e-7)  # height is OpenSim's y


def test_parquet_round_trip(tmp_path):
    tracked, _ = walk_table()
    out = write_table(tmp_path / "points.parquet", tracked)
    back = read_table(out, columns=["frame", "point", "x", "y", "z", "n_cams", "rms_px", "track"])
    pd.testing.assert_frame_equal(back, tracked.reset_index(drop=True))
    with pytest.raises(TableError, match="missing column"):
        read_table(out, columns=["nope"])


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_frames=st.integers(1, 12), n_markers=st.integers(1, 6),
       rate=st.sampled_from([50.0, 100.0, 119.88, 120.0, 200.0]))
def test_files_round_trip_any_trajectories(tmp_path_factory, seed, n_frames, n_markers, rate):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-3, 3, (n_frames, n_markers, 3))
    pos[rng.random((n_frames, n_markers)) < 0.3] = np.nan
    filled = (rng.random((n_frames, n_markers)) < 0.2) & np.isfinite(pos[..., 0])
    first = int(rng.integers(0, 1000))
    tr = Trajectories(tuple(f"M{i}" for i in range(n_markers)), pos,
                      frames=np.arange(first, first + n_frames), filled=filled)
    d = tmp_path_factory.mktemp("rt")
    c3d = read_c3d(write_c3d(d / "a.c3d", tr, rate))
    trc = read_trc(write_trc(d / "a.trc", tr, rate))
    for back in (c3d, trc):
        assert back.labels == tr.labels and np.array_equal(back.frames, tr.frames)
        assert back.rate_hz == pytest.approx(rate)
        np.testing.assert_allclose(back.positions, pos, atol=1e-6, equal_nan=True)
    assert np.array_equal(c3d.residual_mm == 0, filled)


# ---------------------------------------------------------------------- failures
def test_bad_data_raises_before_anything_is_written(tmp_path):
    tracked, _ = walk_table(n_frames=10, n_markers=3, hide=())
    twice = tracked.assign(label="same")
    with pytest.raises(ExportError, match="same frame"):
        write_c3d(tmp_path / "a.c3d", twice, 100.0)
    bad = tracked.assign(label=tracked["label"].where(tracked["track"] != 1, "tab\tbed"))
    with pytest.raises(ExportError, match="tabs"):
        write_trc(tmp_path / "a.trc", bad, 100.0)
    with pytest.raises(ExportError, match="rate_hz"):
        write_c3d(tmp_path / "a.c3d", tracked, -1.0)
    with pytest.raises(ExportError, match="axes"):
        write_trc(tmp_path / "a.trc", tracked, 100.0, axes="x-up")
    with pytest.raises(ExportError, match="residual_mm"):
        write_c3d(tmp_path / "a.c3d", tracked, 100.0, residual_mm=np.zeros((2, 2)))
    with pytest.raises(ExportError, match="Trajectories"):
        write_c3d(tmp_path / "a.c3d", np.zeros((3, 3)), 100.0)
    with pytest.raises(ExportError, match="rate_hz"):
        write_trc(tmp_path / "a.trc", tracked, "fast")
    with pytest.raises(ValueError, match="positions"):
        Trajectories(("a",), np.zeros((3, 2, 3)), frames=np.arange(3), filled=np.zeros((3, 2), bool))
    with pytest.raises(ExportError, match="nothing to write"):
        write_c3d(tmp_path / "a.c3d", tracked[tracked["frame"] < 0], 100.0)
    assert only_files(tmp_path) == []


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "points.parquet"
    good = pd.DataFrame({"frame": [0, 1], "x": [0.1, 0.2]})
    write_table(target, good)
    unstorable = pd.DataFrame({"frame": [0, 1], "x": [object(), 1.0]})
    with pytest.raises(OutputError, match="Parquet"):
        write_table(target, unstorable)
    assert only_files(tmp_path) == ["points.parquet"]
    pd.testing.assert_frame_equal(read_table(target), good)
    write_table(target, good.assign(x=[0.3, 0.4]))  # an overwrite replaces it
    assert read_table(target)["x"].tolist() == [0.3, 0.4]


def test_reading_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_c3d(tmp_path / "none.c3d")
    with pytest.raises(FileNotFoundError):
        read_trc(tmp_path / "none.trc")
    junk = tmp_path / "junk.c3d"
    junk.write_bytes(b"not a c3d file at all" * 30)
    with pytest.raises(ExportError, match="cannot read"):
        read_c3d(junk)
    txt = tmp_path / "junk.trc"
    txt.write_text("hello\nworld\n")
    with pytest.raises(ExportError, match="not a TRC"):
        read_trc(txt)
