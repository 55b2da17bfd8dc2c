"""The one trajectory type: built from arrays or a tracked points table, validated, read-only."""

import numpy as np
import pandas as pd
import pytest

from mocap.errors import MocapError
from mocap.trajectories import MarkerDataError, Trajectories, check_points_table, check_rate


def test_defaults_and_read_only_copies():
    pos = np.arange(24, dtype=float).reshape(4, 2, 3)
    tr = Trajectories(["a", "b"], pos, 100)
    assert tr.labels == ("a", "b") and tr.rate_hz == 100.0 and isinstance(tr.rate_hz, float)
    assert np.array_equal(tr.frames, np.arange(4)) and tr.frames.dtype == np.int64
    assert tr.filled.shape == (4, 2) and not tr.filled.any()
    assert tr.residual_mm is None and tr.tracks is None and (tr.n_frames, tr.n_markers) == (4, 2)
    np.testing.assert_array_equal(tr.marker("b"), pos[:, 1])
    pos[0, 0, 0] = -1.0  # the caller's array is copied
    assert tr.positions[0, 0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        tr.positions[0, 0, 0] = 5.0
    with pytest.raises(MarkerDataError, match="no marker labelled 'c'"):
        tr.marker("c")


@pytest.mark.parametrize("kwargs, match", [
    ({"positions": np.zeros((3, 2, 3))}, "positions"),
    ({"frames": np.arange(4)}, "frames"),
    ({"frames": np.arange(3) + 0.5}, "frames"),
    ({"filled": np.zeros((3, 2), bool)}, "filled"),
    ({"residual_mm": np.zeros((2, 1))}, "residual_mm"),
    ({"tracks": ((0,), (1,))}, "tracks"),
    ({"rate_hz": 0.0}, "rate_hz"),
    ({"rate_hz": "fast"}, "rate_hz"),
])
def test_inconsistent_parts_are_refused(kwargs, match):
    args = {"labels": ("a",), "positions": np.zeros((3, 1, 3)), **kwargs}
    with pytest.raises(MarkerDataError, match=match):
        Trajectories(**args)
    assert issubclass(MarkerDataError, MocapError)


def test_from_table_places_each_point_and_merges_a_labels_tracks():
    df = pd.DataFrame({"frame": [3, 3, 4, 6, 6, 5], "track": [0, 1, 0, 2, 1, -1],
                       "x": [1.0, 2.0, 1.1, 1.3, 2.2, 9.0], "y": 0.0, "z": 0.5,
                       "label": ["w0", "", "w0", "w0", "", "w0"],
                       "filled": [False, False, True, False, False, False]})
    tr = Trajectories.from_table(df, rate_hz=50.0)
    assert tr.labels == ("w0", "track1") and tr.tracks == ((0, 2), (1,)) and tr.rate_hz == 50.0
    assert np.array_equal(tr.frames, [3, 4, 5, 6])
    np.testing.assert_array_equal(tr.positions[:, 0, 0], [1.0, 1.1, np.nan, 1.3])  # track -1 left out
    np.testing.assert_array_equal(tr.positions[:, 1, 0], [2.0, np.nan, np.nan, 2.2])
    assert tr.filled.tolist() == [[False, False], [True, False], [False, False], [False, False]]
    by_track = Trajectories.from_table(df, by="track")
    assert by_track.labels == ("track0", "track1", "track2") and by_track.rate_hz is None
    with pytest.raises(MarkerDataError, match="same frame"):
        Trajectories.from_table(df.assign(label="same"))
    with pytest.raises(MarkerDataError, match="lacks column"):
        Trajectories.from_table(df.drop(columns="track"))


def test_checks_name_the_fault_with_the_callers_error():
    class MyError(ValueError):
        pass

    assert check_rate("120", MyError) == 120.0
    with pytest.raises(MyError, match="fps must be positive"):
        check_rate(-1, MyError, "fps")
    with pytest.raises(MyError, match="non-finite"):
        check_points_table(pd.DataFrame({"frame": [0], "x": [np.nan], "y": 0.0, "z": 0.0}), error=MyError)
    with pytest.raises(MyError, match="integers"):
        check_points_table(pd.DataFrame({"frame": [0.5], "x": [0.0], "y": 0.0, "z": 0.0}), error=MyError)
    with pytest.raises(MarkerDataError, match="DataFrame"):
        check_points_table(np.zeros((2, 4)))
