"""Matching detections to the simulator's truth."""

import numpy as np
import pandas as pd

from datasets.simulate import simulated_take
from detect.batch import detect_take
from eval.matching import match_detections, summarise_errors


def test_matching_pairs_each_blob_with_its_marker():
    take = simulated_take("bar", frames=2, seed=1)
    det = detect_take(take, "grey_com_bg", frames=[0, 1])
    t2 = take.truth2d[take.truth2d.frame.isin([0, 1])]
    m = match_detections(det, t2)
    on = m[m.kind == "marker"]
    # Bare bar frames: every visible marker found once, within a small error.
    assert on.duplicated(["frame", "camera", "marker"]).sum() == 0
    assert np.nanmedian(np.hypot(on.dx, on.dy)) < 0.05
    s = summarise_errors(m, t2)
    assert s["found"] + s["missed"] == s["n_markers"]
    assert s["found"] >= 0.9 * s["n_markers"]
    assert s["spurious"] == int((m.kind != "marker").sum())


def test_far_detections_stay_unmatched():
    t2 = pd.DataFrame({"frame": [0], "camera": ["c"], "marker": [3], "kind": ["marker"],
                       "x_ellipse": [10.0], "y_ellipse": [10.0], "x_proj": [10.0],
                       "y_proj": [10.0], "visible_fraction": [1.0], "occluded": [False],
                       "saturated": [False], "semi_minor_px": [2.0]})
    det = pd.DataFrame({"frame": [0, 0], "camera": ["c", "c"], "x": [10.2, 30.0],
                        "y": [10.1, 30.0]})
    m = match_detections(det, t2)
    assert m.marker.tolist()[0] == 3 and np.isnan(m.marker.iloc[1])
    np.testing.assert_allclose([m.dx.iloc[0], m.dy.iloc[0]], [0.2, 0.1])
    s = summarise_errors(m, t2)
    assert (s["found"], s["missed"], s["spurious"]) == (1, 0, 1)
