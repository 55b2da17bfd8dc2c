"""Detecting whole takes: in this process and in a pool, same table."""

import functools

import numpy as np
import pandas as pd
import pytest

from datasets.simulate import simulated_take
from detect import DETECTION_COLUMNS, DetectionInputError
from detect.batch import detect_take


@pytest.fixture(scope="module")
def take():
    return simulated_take("study", frames=2, seed=3)


def test_detect_take_finds_the_bar_in_every_image(take):
    det = detect_take(take, "grey_com_bg")
    assert list(det.columns) == DETECTION_COLUMNS
    counts = det.groupby("frame").size()
    assert (counts.reindex([0, 1], fill_value=0) == 4).all()  # 3 m, bare: four bright markers
    assert (counts >= 3).all()  # a taped marker turned away from the camera can be too dim
    # Each detection is near a true marker.
    t2 = take.truth2d
    for f, g in det.groupby("frame"):
        tr = t2[t2.frame == f]
        d = np.hypot(g.x.to_numpy()[:, None] - tr.x_ellipse.to_numpy()[None],
                     g.y.to_numpy()[:, None] - tr.y_ellipse.to_numpy()[None]).min(axis=1)
        bare = f in (0, 1, 4, 5)  # taped markers' centroids are pulled by ~0.4 radii
        assert np.all(d < (0.3 if bare else 2.0))


def test_pool_gives_the_same_table(take):
    seq = detect_take(take, "grey_com", frames=[0, 1, 4])
    par = detect_take(take, "grey_com", frames=[0, 1, 4], workers=2,
                      opener=functools.partial(simulated_take, "study", frames=2, seed=3))
    pd.testing.assert_frame_equal(seq, par)


def test_bad_requests_are_named(take):
    with pytest.raises(DetectionInputError, match="camera"):
        detect_take(take, cameras=["nope"])
    with pytest.raises(DetectionInputError, match="frame"):
        detect_take(take, frames=[99])
    with pytest.raises(DetectionInputError, match="estimator"):
        detect_take(take, "nope", frames=[0])


def test_no_frames_gives_an_empty_table_with_the_columns(take):
    det = detect_take(take, frames=[])
    assert len(det) == 0 and list(det.columns) == DETECTION_COLUMNS


def test_several_estimators_in_one_pass_equal_one_at_a_time(take):
    from detect.batch import detect_take_estimators

    names = ["grey_com", "ellipse", "two_hypothesis"]
    many = detect_take_estimators(take, names, frames=[0, 3])
    assert list(many) == names
    for name in names:
        one = detect_take(take, name, frames=[0, 3])
        pd.testing.assert_frame_equal(many[name], one)
    with pytest.raises(DetectionInputError, match="estimator"):
        detect_take_estimators(take, ["nope"])
    with pytest.raises(DetectionInputError, match="no estimator"):
        detect_take_estimators(take, [])


def test_the_table_by_blocks_equals_the_table_by_columns(take):
    from detect.centres import get_estimator
    from detect.core import DETECTION_COLUMNS, _table_by_blocks, detect_blobs

    blobs = detect_blobs(take.image(take.cameras[0], 0))
    c = get_estimator("two_hypothesis")(blobs)
    fast = _table_by_blocks(blobs, c, 7, "camX")
    ref = pd.DataFrame({"frame": 7, "camera": "camX", "x": c.x, "y": c.y, "area": blobs.area,
                        "peak": blobs.peak, "occluded": c.occluded, "x_alt": c.x_alt,
                        "y_alt": c.y_alt, "sigma_px": c.sigma, "border": blobs.border,
                        "merged": blobs.merged, "threshold": blobs.threshold.value,
                        "blob_id": np.arange(blobs.n)})
    ref = ref.astype({"frame": "int64", "area": "int64", "camera": object})[DETECTION_COLUMNS]
    pd.testing.assert_frame_equal(fast, ref)


def test_a_frame_past_max_blobs_is_named_in_the_warning(take, caplog):
    import logging

    with caplog.at_level(logging.WARNING, logger="detect.regions"):
        det = detect_take(take, "grey_com", frames=[0], max_blobs=1)
    assert len(det) == 0
    cam = take.cameras[0]
    assert f"frame 0, camera {cam!r}" in caplog.text and "max_blobs=1" in caplog.text
