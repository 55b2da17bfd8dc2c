"""Tracks on the real Qualisys walk: identities through occlusions, gaps filled, marker-set labels."""

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.scenes import BAR_OFFSETS_M, THREE_WAND_OFFSETS_M
from datasets.walking import load_c3d_markers, resample, rigid_clusters
from mocap.options import OptionError
from triangulate.gaps import fill_gaps
from triangulate.marker_sets import MarkerSet, label_tracks, track_points
from triangulate.tracks import (
    TrackerConfig,
    TrackingError,
    link_tracks,
    trajectories,
)

WALK = load_c3d_markers()  # (340, 55, 3) m at 200 Hz, no gaps


def points_table(positions, visible, rng, spurious_per_frame=0.0, shuffle=True):
    """Rows of the points table for visible markers (column ``truth`` = marker, -1 spurious)."""
    fr, mk = np.nonzero(visible)
    df = pd.DataFrame({"frame": fr, "truth": mk, "x": positions[fr, mk, 0],
                       "y": positions[fr, mk, 1], "z": positions[fr, mk, 2]})
    if spurious_per_frame:
        n = rng.poisson(spurious_per_frame, len(positions))
        sf = np.repeat(np.arange(len(positions)), n)
        flat = positions.reshape(-1, 3)
        lo, hi = np.nanmin(flat, axis=0) - 0.1, np.nanmax(flat, axis=0) + 0.1
        xyz = rng.uniform(lo, hi, (len(sf), 3))
        df = pd.concat([df, pd.DataFrame({"frame": sf, "truth": -1, "x": xyz[:, 0], "y": xyz[:, 1],
                                          "z": xyz[:, 2]})], ignore_index=True)
    if shuffle:
        df = df.sample(frac=1.0, random_state=int(rng.integers(1 << 30))).reset_index(drop=True)
    df["point"] = np.arange(len(df))
    df["n_cams"] = 3
    df["rms_px"] = 0.1
    return df


def occlude(visible, rng, n_markers, lengths):
    """Hide ``n_markers`` distinct markers for a run of frames each; return the gaps."""
    gaps = []
    for m in rng.choice(visible.shape[1], n_markers, replace=False):
        length = int(rng.integers(*lengths))
        a = int(rng.integers(20, visible.shape[0] - 20 - length))
        visible[a:a + length, m] = False
        gaps.append((int(m), a, length))
    return gaps


def track_of_marker(tracked):
    """Marker -> set of tracks its measured points went to (and the reverse)."""
    real = tracked[(tracked["truth"] >= 0) & ~tracked.get("filled", False)]
    by_marker = real.groupby("truth")["track"].agg(lambda v: set(v.tolist()))
    by_track = real[real["track"] >= 0].groupby("track")["truth"].agg(lambda v: set(v.tolist()))
    return by_marker, by_track


@pytest.fixture(scope="module")
def occluded_walk():
    rng = np.random.default_rng(7)
    visible = np.ones(WALK.positions.shape[:2], dtype=bool)
    gaps = occlude(visible, rng, 15, (2, 8))  # 10 to 35 ms at 200 Hz
    df = points_table(WALK.positions, visible, rng, spurious_per_frame=3.0)
    return df, gaps


def test_identities_kept_through_occlusions_with_spurious_points(occluded_walk):
    df, gaps = occluded_walk
    tracked = link_tracks(df, WALK.rate_hz)
    assert len(tracked) == len(df) and set(tracked["point"]) == set(df["point"])
    by_marker, by_track = track_of_marker(tracked)
    assert len(by_marker) == 55
    assert all(len(s) == 1 and -1 not in s for s in by_marker), "a marker was split or dropped"
    assert all(len(s) == 1 for s in by_track), "a track mixes two markers"
    ghosts = tracked[tracked["truth"] < 0]
    assert len(ghosts) > 500 and (ghosts["track"] == -1).all()
    # Occluded markers kept their one track across the gap.
    for m, a, length in gaps:
        rows = tracked[tracked["truth"] == m]
        assert rows["frame"].min() < a and rows["frame"].max() > a + length - 1
        assert rows["track"].nunique() == 1


@pytest.mark.parametrize("method", ["spline", "linear"])
def test_gaps_filled_close_to_the_truth(occluded_walk, method):
    df, gaps = occluded_walk
    cfg = TrackerConfig(fill=method)
    tracked = fill_gaps(link_tracks(df, WALK.rate_hz, cfg), cfg)
    filled = tracked[tracked["filled"]]
    assert len(filled) == sum(length for _, _, length in gaps)
    marker = tracked[~tracked["filled"] & (tracked["track"] >= 0)].groupby("track")["truth"].first()
    m = marker[filled["track"]].to_numpy()
    truth = WALK.positions[filled["frame"], m]
    err_mm = 1e3 * np.linalg.norm(filled[["x", "y", "z"]].to_numpy() - truth, axis=1)
    # Tolerance: the real recording's own noise (single-frame glitches of a few mm) plus a
    # tenth of how far the marker moved across its gap.
    moved_mm = {g[0]: 1e3 * np.linalg.norm(WALK.positions[g[1] + g[2], g[0]] - WALK.positions[g[1] - 1, g[0]])
                for g in gaps}
    tol_mm = 2.0 + 0.1 * np.array([moved_mm[k] for k in m])
    assert np.all(err_mm < tol_mm), np.c_[err_mm, tol_mm][err_mm >= tol_mm]
    assert np.median(err_mm) < 1.0
    # Filled rows carry the table's columns with "no measurement" values, dtypes kept.
    assert (filled["point"] == -1).all() and (filled["n_cams"] == 0).all()
    assert filled["rms_px"].isna().all()
    assert tracked["point"].dtype == df["point"].dtype and tracked["n_cams"].dtype == df["n_cams"].dtype
    assert not tracked[~tracked["filled"]]["rms_px"].isna().any()


def test_long_gaps_stay_gaps_and_tracks_are_not_extended():
    rng = np.random.default_rng(3)
    pos = WALK.positions[:, :4]
    visible = np.ones(pos.shape[:2], dtype=bool)
    visible[100:106, 0] = False  # 6 frames: filled with max_gap 6
    visible[200:207, 1] = False  # 7 frames: left alone
    visible[:30, 2] = False  # starts late
    visible[300:, 3] = False  # ends early
    cfg = TrackerConfig(max_gap=6)
    tracked = track_points(points_table(pos, visible, rng), WALK.rate_hz, cfg)
    assert (tracked.loc[tracked["filled"], "truth"] == -1).all()  # integer columns: -1 on new rows
    tr = trajectories(tracked)
    assert tr.positions.shape == (340, 4, 3)
    col = {int(tracked[tracked["truth"] == m]["track"].iloc[0]): m for m in range(4)}
    miss = ~np.isfinite(tr.positions[..., 0])
    by_marker = {col[t[0]]: c for c, t in enumerate(tr.tracks)}
    assert not miss[100:106, by_marker[0]].any() and tr.filled[100:106, by_marker[0]].all()
    assert miss[200:207, by_marker[1]].all()
    assert miss[:30, by_marker[2]].all() and miss[300:, by_marker[3]].all()
    assert tr.filled.sum() == 6


def test_a_marker_lost_longer_than_max_missed_gets_a_new_track():
    rng = np.random.default_rng(4)
    pos = WALK.positions[:, :6]
    visible = np.ones(pos.shape[:2], dtype=bool)
    visible[150:154, 0] = False  # 4 frames: same track with max_missed 5
    visible[150:157, 1] = False  # 7 frames: a new track
    tracked = link_tracks(points_table(pos, visible, rng), WALK.rate_hz, TrackerConfig(max_missed=5))
    by_marker, by_track = track_of_marker(tracked)
    assert len(by_marker[0]) == 1 and len(by_marker[1]) == 2
    assert all(len(s) == 1 for s in by_track)


def test_ghosts_shorter_than_min_length_get_no_track():
    rng = np.random.default_rng(5)
    pos = WALK.positions[:50, :3]
    df = points_table(pos, np.ones(pos.shape[:2], dtype=bool), rng, shuffle=False)
    ghost = pd.DataFrame({"frame": [10, 11, 30], "truth": -1, "x": [2.0, 2.001, 3.0], "y": 1.0,
                          "z": 1.0, "point": -5, "n_cams": 2, "rms_px": 0.2})
    df = pd.concat([df, ghost], ignore_index=True)
    tracked = link_tracks(df, WALK.rate_hz, TrackerConfig(min_length=3))
    assert (tracked[tracked["truth"] < 0]["track"] == -1).all()
    assert sorted(tracked["track"].unique()) == [-1, 0, 1, 2]
    kept = link_tracks(df, WALK.rate_hz, TrackerConfig(min_length=1, start_views=0))
    assert kept[kept["truth"] < 0]["track"].nunique() == 2  # the two-frame ghost, the lone one


def test_tracks_of_two_view_points_only_are_dropped():
    rng = np.random.default_rng(6)
    pos = WALK.positions[:60, :3]
    df = points_table(pos, np.ones(pos.shape[:2], dtype=bool), rng, shuffle=False)
    df["n_cams"] = 2
    df.loc[(df["truth"] == 0) & (df["frame"] == 40), "n_cams"] = 3  # marker 0 seen by 3 cameras once
    ghost = pd.DataFrame({"frame": np.arange(10, 30), "truth": -1, "x": 2.0 + 0.001 * np.arange(20),
                          "y": 1.0, "z": 1.0, "point": -5, "n_cams": 2, "rms_px": 0.2})
    df = pd.concat([df, ghost], ignore_index=True)
    tracked = link_tracks(df, WALK.rate_hz)
    kept = tracked[tracked["track"] >= 0]
    assert set(kept["truth"]) == {0}  # the whole track of marker 0, its two-view points included
    assert (kept["n_cams"] == 2).sum() == (df["truth"] == 0).sum() - 1
    loose = link_tracks(df, WALK.rate_hz, TrackerConfig(start_views=2))
    assert set(loose.loc[loose["track"] >= 0, "truth"]) == {-1, 0, 1, 2}
    no_column = link_tracks(df.drop(columns="n_cams"), WALK.rate_hz)  # no views known: not applied
    assert set(no_column.loc[no_column["track"] >= 0, "truth"]) == {-1, 0, 1, 2}


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift=st.tuples(*[st.floats(-5, 5)] * 3))
def test_tracks_do_not_depend_on_row_order_or_where_the_walk_is(seed, shift):
    rng = np.random.default_rng(seed)
    pos = WALK.positions[:80, ::3]
    visible = rng.random(pos.shape[:2]) > 0.03
    base = points_table(pos, visible, np.random.default_rng(0), shuffle=False)
    moved = base.sample(frac=1.0, random_state=seed % 1000).reset_index(drop=True)
    moved[["x", "y", "z"]] += np.asarray(shift)
    a, b = link_tracks(base, 200.0), link_tracks(moved, 200.0)
    pa = a.groupby("point")["track"].first()
    pb = b.groupby("point")["track"].first()
    pairs = pd.DataFrame({"a": pa, "b": pb.loc[pa.index]})
    assert pairs.groupby("a")["b"].nunique().max() == 1 and pairs.groupby("b")["a"].nunique().max() == 1


# ---------------------------------------------------------------------- identities
def identity_switches(tracked, truth):
    """Identity switches of a tracked table against true positions (F, M, 3) m.

    A switch is a track whose nearest true marker changes: over the measured
    rows of each track (``track >= 0``, not filled) in frame order, the number
    of consecutive rows whose nearest true marker in their frame differs.
    """
    rows = tracked[tracked["track"] >= 0]
    if "filled" in rows.columns:
        rows = rows[~rows["filled"].to_numpy(bool)]
    fr, xyz = rows["frame"].to_numpy(), rows[["x", "y", "z"]].to_numpy()
    d = np.linalg.norm(truth[fr] - xyz[:, None], axis=2)
    nearest = np.argmin(np.where(np.isfinite(d), d, np.inf), axis=1)
    order = np.lexsort((fr, rows["track"].to_numpy()))
    t, n = rows["track"].to_numpy()[order], nearest[order]
    return int(np.sum((t[1:] == t[:-1]) & (n[1:] != n[:-1])))


def noisy_table(positions, rng, noise_m=0.0, dropout=0.0, spurious_per_frame=0.0):
    """Points of every marker seen (a fraction ``dropout`` hidden), 3D noise of ``noise_m`` RMS."""
    visible = rng.random(positions.shape[:2]) >= dropout
    df = points_table(positions, visible, rng, spurious_per_frame)
    df[["x", "y", "z"]] += rng.normal(0.0, noise_m / np.sqrt(3), (len(df), 3))
    return df


def test_identity_switches_counts_a_swap():
    pos = np.zeros((4, 2, 3))
    pos[:, 1, 0] = 0.1
    df = pd.DataFrame({"frame": [0, 0, 1, 1, 2, 2, 3, 3], "track": [0, 1, 0, 1, 1, 0, 1, 0],
                       "x": [0.0, 0.1] * 4, "y": 0.0, "z": 0.0})
    assert identity_switches(df, pos) == 2  # both tracks change marker once, at frame 2
    assert identity_switches(df.assign(track=[0, 1] * 4), pos) == 0


@pytest.mark.parametrize("rate", [30.0, 100.0, 200.0])
def test_a_vanishing_marker_does_not_hand_its_track_to_a_neighbour(rate):
    """Three static markers 20 mm apart: A seen, then gone while C appears; B keeps its track."""
    rng = np.random.default_rng(21)
    n = 40
    pos = np.zeros((n, 3, 3))
    pos[:, :, 0] = [0.0, 0.02, 0.04]
    pos[:, :, 2] = 1.0
    visible = np.ones((n, 3), dtype=bool)
    visible[20:, 0] = False  # A vanishes ...
    visible[:20, 2] = False  # ... as C appears
    df = points_table(pos, visible, rng)
    df[["x", "y", "z"]] += rng.normal(0.0, 0.0002, (len(df), 3))
    tracked = link_tracks(df, rate)
    by_marker, by_track = track_of_marker(tracked)
    assert len(by_marker[1]) == 1, "B changed track"
    assert by_marker[0].isdisjoint(by_marker[1] | by_marker[2]) and by_marker[1].isdisjoint(by_marker[2])
    assert all(len(s) == 1 for s in by_track)
    assert identity_switches(tracked, pos) == 0


@pytest.mark.parametrize("rate", [30.0, 100.0, 200.0])
def test_close_and_passing_markers_keep_their_tracks(rate):
    """Two markers passing 15 mm apart at 1.5 m/s each, and a pair 20 mm apart on a whirling hand."""
    rng = np.random.default_rng(22)
    t = np.arange(int(rate)) / rate  # one second
    pos = np.zeros((len(t), 4, 3))
    pos[:, 0] = np.c_[-0.75 + 1.5 * t, 0 * t, 1.0 + 0 * t]
    pos[:, 1] = np.c_[0.75 - 1.5 * t, 0.015 + 0 * t, 1.0 + 0 * t]
    ang = 2 * np.pi * 1.0 * t  # 1 turn a second on a 0.1 m radius: 4 m/s^2
    hand = np.c_[0.1 * np.cos(ang), 0.5 + 0.1 * np.sin(ang), 1.2 + 0 * t]
    pos[:, 2], pos[:, 3] = hand, hand + [0.0, 0.0, 0.02]
    df = noisy_table(pos, rng, noise_m=0.0005)
    tracked = link_tracks(df, rate)
    by_marker, by_track = track_of_marker(tracked)
    assert all(len(by_marker[m]) == 1 for m in range(4)), by_marker
    assert all(len(s) == 1 for s in by_track)
    assert identity_switches(tracked, pos) == 0


WALK_RATES = {r: (WALK.positions if r == 200.0 else resample(WALK, r).positions)
              for r in (30.0, 100.0, 200.0)}


@pytest.mark.parametrize("rate", [30.0, 100.0, 200.0])
def test_true_positions_of_the_walk_make_no_switch(rate):
    pos = WALK_RATES[rate]
    tracked = link_tracks(noisy_table(pos, np.random.default_rng(23)), rate)
    assert identity_switches(tracked, pos) == 0
    _, by_track = track_of_marker(tracked)
    assert all(len(s) == 1 for s in by_track)


@pytest.mark.parametrize("rate", [30.0, 100.0, 200.0])
def test_noisy_walk_with_dropouts_and_spurious_points_switches_at_most_once_in_10000(rate):
    """1 mm RMS 3D noise (0.2 px-equivalent), 5 % dropouts, 3 spurious points a frame."""
    pos = WALK_RATES[rate]
    rng = np.random.default_rng(24)
    tracked = fill_gaps(link_tracks(noisy_table(pos, rng, 0.001, 0.05, 3.0), rate))
    marker_frames = pos.shape[0] * pos.shape[1]
    assert identity_switches(tracked, pos) <= marker_frames / 10_000


def test_gap_filling_never_joins_two_markers():
    """A track handed from one marker to another across a gap is left with its gap."""
    n = 60
    t = np.arange(n) / 100.0
    a = np.c_[0.5 * t, 0 * t, 1.0 + 0 * t]
    b = a + [0.0, 0.025, 0.0]  # 25 mm to the side, same motion
    rows = [pd.DataFrame({"frame": np.arange(0, 30), "track": 0, "x": a[:30, 0], "y": a[:30, 1],
                          "z": a[:30, 2]}),
            pd.DataFrame({"frame": np.arange(34, n), "track": 0, "x": b[34:, 0], "y": b[34:, 1],
                          "z": b[34:, 2]}),  # the same track continued on the other marker
            pd.DataFrame({"frame": np.r_[0:30, 34:n], "track": 1, "x": b[np.r_[0:30, 34:n], 0],
                          "y": b[np.r_[0:30, 34:n], 1], "z": b[np.r_[0:30, 34:n], 2]})]
    for method in ("spline", "linear"):
        filled = fill_gaps(pd.concat(rows, ignore_index=True), TrackerConfig(fill=method))
        got = filled[filled["filled"]]
        assert (got["track"] == 1).all() and len(got) == 4  # one marker's gap filled, not the join
        assert np.allclose(got[["x", "y", "z"]].to_numpy(), b[30:34], atol=1e-6)


def test_filled_gaps_of_the_noisy_walk_join_one_marker():
    pos = WALK_RATES[100.0]
    rng = np.random.default_rng(25)
    tracked = fill_gaps(link_tracks(noisy_table(pos, rng, 0.001, 0.05, 3.0), 100.0))
    filled = tracked[tracked["filled"]]
    assert len(filled) > 100
    d = np.linalg.norm(pos[filled["frame"].to_numpy()] - filled[["x", "y", "z"]].to_numpy()[:, None],
                       axis=2)
    real = tracked[~tracked["filled"] & (tracked["track"] >= 0) & (tracked["truth"] >= 0)]
    marker = real.groupby("track")["truth"].agg(lambda v: v.mode().iloc[0])
    # every filled row is nearest to its track's marker, within the bound and the noise
    assert (d.argmin(axis=1) == marker[filled["track"]].to_numpy()).all()
    assert np.max(d.min(axis=1)) < 2 * TrackerConfig().max_fill_error_m


# ---------------------------------------------------------------------- marker sets
def moving_line(offsets, n_frames, phase=0.0, centre=(0.0, 1.0, 1.2)):
    """(n_frames, len(offsets), 3) m: markers along a line that moves and turns smoothly."""
    s = np.linspace(0, 1, n_frames)[:, None] + phase
    c = np.asarray(centre) + 0.3 * np.sin(2 * np.pi * np.c_[0.7 * s, 0.5 * s, 0.9 * s])
    u = np.c_[np.cos(3 * s), np.sin(3 * s), 0.3 + 0 * s]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return c[:, None] + np.asarray(offsets)[None, :, None] * u[:, None]


@pytest.fixture(scope="module")
def studio_with_sets():
    """The walk, three rigid clusters, a 3-marker wand and the study's bar; their marker sets."""
    n = WALK.n_frames
    clusters = rigid_clusters(n, WALK.rate_hz, seed=3)
    wand = moving_line(THREE_WAND_OFFSETS_M, n)
    bar = moving_line(BAR_OFFSETS_M, n, phase=0.4, centre=(0.0, -1.0, 1.0))
    pos = np.concatenate([WALK.positions, clusters.positions, wand, bar], axis=1)
    names = WALK.labels + clusters.labels + ("w0", "w1", "w2", "bar0", "bar1", "bar2", "bar3")
    head = ("L_HDF", "L_HDB", "R_HDB", "R_HDF")
    sets = [MarkerSet.from_positions("head", head, WALK.positions[0, [WALK.labels.index(h)
                                                                      for h in head]])]
    sets += [MarkerSet.from_positions(f"C{i}", clusters.labels[4 * i:4 * i + 4],
                                      clusters.positions[0, 4 * i:4 * i + 4]) for i in range(3)]
    sets += [MarkerSet.from_offsets("wand", ("w0", "w1", "w2"), THREE_WAND_OFFSETS_M),
             MarkerSet.from_offsets("bar", ("bar0", "bar1", "bar2", "bar3"), BAR_OFFSETS_M)]
    return pos, names, sets


def labelled_truth(tracked, names):
    rows = tracked[(tracked["label"] != "") & (tracked["truth"] >= 0)]
    return {lab: sorted({names[int(m)] for m in g}) for lab, g in rows.groupby("label")["truth"]}


def test_marker_sets_label_their_tracks(studio_with_sets):
    pos, names, sets = studio_with_sets
    rng = np.random.default_rng(11)
    visible = np.ones(pos.shape[:2], dtype=bool)
    occlude(visible, rng, 10, (2, 6))
    tracked = track_points(points_table(pos, visible, rng, spurious_per_frame=2.0), WALK.rate_hz,
                           marker_sets=sets)
    got = labelled_truth(tracked, names)
    wanted = {lab for s in sets for lab in s.labels}
    assert set(got) == wanted
    for lab, truth in got.items():
        if lab.startswith("bar"):  # equally spaced: labelled up to reversal
            mirror = f"bar{3 - int(lab[3])}"
            assert truth in ([lab], [mirror])
        else:
            assert truth == [lab]
    bar_map = {lab: got[lab][0] for lab in ("bar0", "bar3")}
    assert bar_map in ({"bar0": "bar0", "bar3": "bar3"}, {"bar0": "bar3", "bar3": "bar0"})
    # Walker markers outside the head set and ghosts stay unlabelled; sets named.
    other = tracked[(tracked["truth"] >= 0) & ~tracked["truth"].isin(
        [names.index(n) for n in wanted])]
    assert (other["label"] == "").all()
    assert (tracked[tracked["label"] == "w1"]["marker_set"] == "wand").all()
    ghosts = tracked[(tracked["truth"] < 0) & ~tracked["filled"]]
    assert len(ghosts) > 300 and (ghosts["label"] == "").all()
    # Trajectories by label: one column per label first, in the table's frames.
    tr = trajectories(tracked)
    assert set(tr.labels[:len(wanted)]) == wanted


def test_a_marker_tracked_in_pieces_gets_its_label_on_every_piece(studio_with_sets):
    pos, names, sets = studio_with_sets
    wand = [names.index(w) for w in ("w0", "w1", "w2")]
    rng = np.random.default_rng(12)
    visible = np.zeros(pos.shape[:2], dtype=bool)
    visible[:, wand] = True
    visible[170:190, wand[1]] = False  # longer than max_missed: two tracks
    tracked = track_points(points_table(pos, visible, rng), WALK.rate_hz, marker_sets=sets[4:5])
    w1 = tracked[(tracked["truth"] == wand[1])]
    assert w1["track"].nunique() == 2 and (w1["label"] == "w1").all()
    tr = trajectories(tracked)
    assert tr.labels == ("w0", "w1", "w2") and len(tr.tracks[1]) == 2
    assert np.isnan(tr.positions[175, 1]).all() and np.isfinite(tr.positions[[169, 190], 1]).all()


def test_a_set_that_is_not_there_labels_nothing(studio_with_sets):
    pos, names, _ = studio_with_sets
    rng = np.random.default_rng(13)
    tracked = track_points(points_table(pos[:, :55], np.ones((340, 55), bool), rng), WALK.rate_hz)
    odd = MarkerSet.from_offsets("odd", ("a", "b", "c"), (0.0, 0.071, 0.413), tolerance_m=0.002)
    assert (label_tracks(tracked, [odd])["label"] == "").all()


# ---------------------------------------------------------------------- bad input
def test_bad_input_is_named():
    df = pd.DataFrame({"frame": [0, 1], "x": [0.0, np.nan], "y": 0.0, "z": 0.0})
    with pytest.raises(TrackingError, match="non-finite"):
        link_tracks(df, 100.0)
    with pytest.raises(TrackingError, match="lacks column"):
        link_tracks(df.drop(columns="z"), 100.0)
    with pytest.raises(TrackingError, match="integers"):
        link_tracks(df.dropna().assign(frame=[0.5]), 100.0)
    with pytest.raises(TrackingError, match="rate_hz"):
        link_tracks(df.dropna(), 0.0)
    with pytest.raises(TrackingError, match="track"):
        fill_gaps(df.dropna())
    with pytest.raises(TrackingError, match="same frame"):
        trajectories(pd.DataFrame({"frame": [0, 0], "track": [0, 0], "x": 0.0, "y": 0.0, "z": 0.0}))
    with pytest.raises(OptionError, match="gate_m"):
        TrackerConfig(gate_m=-1.0)
    with pytest.raises(OptionError, match="fill"):
        TrackerConfig(fill="cubic")
    with pytest.raises(OptionError, match="spacing_fraction"):
        TrackerConfig(spacing_fraction=1.5)
    with pytest.raises(OptionError, match="max_fill_error_m"):
        TrackerConfig(max_fill_error_m=0.0)
    with pytest.raises(TrackingError, match="accel_min_mps2.*accel_max_mps2"):
        TrackerConfig(accel_min_mps2=50.0, accel_max_mps2=40.0)
    with pytest.raises(TrackingError, match="unique"):
        MarkerSet.from_offsets("w", ("a", "a"), (0.0, 1.0))
    with pytest.raises(TrackingError, match="symmetric"):
        MarkerSet("w", ("a", "b"), np.array([[0.0, 1.0], [2.0, 0.0]]))
    with pytest.raises(TrackingError, match=r"\(2, 2\)"):
        MarkerSet("w", ("a", "b"), np.zeros((3, 3)))
    tracked = link_tracks(df.dropna(), 100.0)
    ms = MarkerSet.from_offsets("w", ("a", "b"), (0.0, 1.0))
    with pytest.raises(TrackingError, match="repeat"):
        label_tracks(tracked, [ms, ms])


def test_empty_table_gives_empty_tracks():
    df = pd.DataFrame({"frame": np.zeros(0, np.int64), "x": np.zeros(0), "y": np.zeros(0),
                       "z": np.zeros(0)})
    out = track_points(df, 100.0, marker_sets=[MarkerSet.from_offsets("w", ("a", "b"), (0.0, 1.0))])
    assert len(out) == 0 and {"track", "filled", "label"} <= set(out.columns)
    assert trajectories(out).positions.shape == (0, 0, 3)
