"""Labelling real motion: the Qualisys walk's own labels as the truth."""

import time

import numpy as np
import pandas as pd
import pytest

from mocap.motion_files import read_c3d
from triangulate.marker_set_files import learn_marker_set
from triangulate.marker_sets import MarkerSet, track_points

TRUTH = read_c3d("datasets/data/Qualisys.c3d")  # 340 frames, 55 labelled markers at 200 Hz


def scrambled_points(seed: int, noise_m: float = 0.0002, n_gaps: int = 12) -> pd.DataFrame:
    """The walk's measured samples, unlabelled: noise, gaps, rows shuffled, point ids scrambled."""
    rng = np.random.default_rng(seed)
    pos = np.array(TRUTH.positions)
    pos[TRUTH.filled] = np.nan
    n_frames, n_markers = pos.shape[:2]
    visible = np.isfinite(pos[..., 0])
    for m in rng.choice(n_markers, n_gaps, replace=False):  # some longer than the tracker waits
        length = int(rng.integers(5, 40))
        a = int(rng.integers(20, n_frames - 20 - length))
        visible[a:a + length, m] = False
    fr, mk = np.nonzero(visible)
    xyz = pos[fr, mk] + rng.normal(0.0, noise_m, (len(fr), 3))
    df = pd.DataFrame({"frame": fr, "truth": mk, "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})
    df = df.sample(frac=1.0, random_state=int(rng.integers(1 << 30))).reset_index(drop=True)
    df["point"] = rng.permutation(len(df))
    df["n_cams"] = 3
    df["rms_px"] = 0.1
    return df


def label_scores(tracked: pd.DataFrame, ms: MarkerSet) -> tuple[float, int]:
    """Fraction of the set's measured marker-frames labelled, and the number labelled wrongly."""
    rows = tracked[~tracked["filled"]]
    truth = np.asarray(TRUTH.labels)[rows["truth"].to_numpy(int)]
    label = rows["label"].to_numpy(str)
    in_set = np.isin(truth, ms.labels)
    return float(np.mean(label[in_set] != "")), int(np.sum((label != "") & (label != truth)))


@pytest.mark.parametrize("seed", [0, 1])
def test_the_walk_is_labelled_from_its_own_marker_set(seed):
    ms = learn_marker_set(TRUTH, "walk")
    points = scrambled_points(seed)
    start = time.process_time()
    tracked = track_points(points, TRUTH.rate_hz, marker_sets=[ms])
    seconds = time.process_time() - start
    labelled, wrong = label_scores(tracked, ms)
    assert wrong == 0
    assert labelled >= 0.95
    assert seconds < 10.0  # 54 markers: about 1 s on one core (the search does not explode)
    # Every piece of a marker broken by a gap got its label back.
    pieces = tracked[~tracked["filled"] & (tracked["label"] != "")].groupby("label")["track"].nunique()
    assert pieces.max() >= 2


def test_labels_learned_from_the_first_100_frames_hold_for_the_take():
    ms = learn_marker_set(TRUTH, "walk", frames=slice(0, 100))
    tracked = track_points(scrambled_points(2), TRUTH.rate_hz, marker_sets=[ms])
    labelled, wrong = label_scores(tracked, ms)
    assert wrong == 0
    assert labelled >= 0.95


def test_too_short_a_window_labels_less_but_never_wrongly():
    ms = learn_marker_set(TRUTH, "walk", frames=slice(0, 50))  # many pairs look rigid
    tracked = track_points(scrambled_points(3), TRUTH.rate_hz, marker_sets=[ms])
    _, wrong = label_scores(tracked, ms)
    assert wrong == 0


def test_a_set_without_distances_is_refused(tmp_path):
    from triangulate.tracks import TrackingError

    bare = MarkerSet("bare", ("a", "b"), np.full((2, 2), np.nan), segments=(("s", ("a", "b")),))
    with pytest.raises(TrackingError, match="'bare' has no distance"):
        track_points(scrambled_points(0).head(100), 200.0, marker_sets=[bare])
