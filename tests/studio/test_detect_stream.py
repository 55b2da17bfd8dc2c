"""Streamed detection (studio.detect_stream): the whole-take table's bytes, the summary as counts."""

import numpy as np
import pandas as pd
import pytest

from mocap.files import write_table
from studio.config import RunConfig
from studio.detect_stream import DetectionCounts, iter_detect_stage, stream_detections
from studio.inputs import RunInputError
from studio.pipeline import detect_stage


def _summary(det: pd.DataFrame, n_frames: int) -> pd.DataFrame:
    """``mocap detect``'s per-camera summary as it was computed: a groupby of the whole table."""
    return det.groupby("camera", sort=False).agg(
        blobs_per_image=("x", lambda v: len(v) / n_frames),
        occluded_pct=("occluded", lambda v: 100 * v.mean()),
        border_pct=("border", lambda v: 100 * v.mean()),
        threshold_dn=("threshold", "median"))


@pytest.mark.parametrize("chunk_frames", [1, 3])
def test_streamed_table_has_the_whole_tables_bytes_and_summary(sim, tmp_path, chunk_frames):
    _, take, _ = sim
    config = RunConfig()
    whole = detect_stage(take, config, workers=1, progress=False)[config.detect.estimator]
    write_table(tmp_path / "whole.parquet", whole)
    done = stream_detections(take, config, tmp_path / "streamed.parquet", workers=1, progress=False,
                             chunk_frames=chunk_frames)
    assert done.rows == len(whole) == done.counts.blobs
    assert (tmp_path / "streamed.parquet").read_bytes() == (tmp_path / "whole.parquet").read_bytes()
    got = done.counts.table(len(take))
    want = _summary(whole, len(take))
    pd.testing.assert_frame_equal(got, want, check_names=False, rtol=1e-12)


def test_weighted_median_is_pandas_median():
    rng = np.random.default_rng(3)
    counts = DetectionCounts()
    parts = []
    for _ in range(5):  # chunks of images with a threshold each, repeated for their blobs
        n = int(rng.integers(1, 40))
        thr = np.repeat(rng.integers(20, 30, 6).astype(float), rng.integers(0, 5, 6))[:n]
        d = pd.DataFrame({"camera": ["a"] * len(thr), "occluded": False, "border": False, "threshold": thr,
                          "x": 0.0})
        parts.append(d)
        counts.add(d)
    whole = pd.concat(parts, ignore_index=True)
    assert counts.table(5)["threshold_dn"].iloc[0] == whole["threshold"].median()
    assert counts.table(5)["blobs_per_image"].iloc[0] == len(whole) / 5


class _DarkTake:
    """The take's cameras and frames, every image black."""

    scene = None  # in-memory: no opener

    def __init__(self, take):
        self.cameras, self.frames, self.path = take.cameras, take.frames, take.path
        self._shape = take.image(take.cameras[0], take.frames[0]).shape

    def __len__(self):
        return len(self.frames)

    def image(self, camera, frame):
        return np.zeros(self._shape, np.uint8)


def test_a_take_without_blobs_is_refused_after_its_last_chunk(sim):
    _, take, _ = sim
    with pytest.raises(RunInputError, match="no blobs detected in the 4 frames"):
        list(iter_detect_stage(_DarkTake(take), RunConfig(), workers=1, progress=False, chunk_frames=2))
