"""Reconstruction and tracking in chunks of frames give the one-pass tables exactly."""

from __future__ import annotations

import concurrent.futures

import numpy as np
import pandas as pd
import pytest

from datasets.projected import ProjectionNoise, project_detections
from datasets.rigs import default_studio
from triangulate import MarkerSet, ReconstructOptions, TrackerConfig, reconstruct, track_points
from triangulate.stream import ChunkTracker, StreamError, frame_chunks, reconstruct_chunks


def moving_markers(n_frames: int, n_markers: int, seed: int = 0) -> np.ndarray:
    """(n_frames, n_markers, 3) m: a grid of markers 0.12 m apart swaying, each wobbling, some hidden."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n_markers)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n_markers] * 0.12
    base = np.column_stack([g - g.mean(axis=0), np.full(n_markers, 1.0)])
    t = np.arange(n_frames)[:, None, None] / 100.0
    sway = np.concatenate([0.4 * np.sin(0.7 * t), 0.3 * np.cos(0.5 * t), 0.1 * np.sin(1.3 * t)], axis=2)
    phase = rng.uniform(0, 2 * np.pi, (1, n_markers, 1))
    pos = base[None] + sway + 0.01 * np.sin(3.0 * t + phase)
    hide = rng.random((n_frames, n_markers)) < 0.02  # brief occlusions: gaps to fill
    pos[hide] = np.nan
    return pos


@pytest.fixture(scope="module")
def take():
    rig = default_studio()
    det = project_detections(rig, moving_markers(160, 12), ProjectionNoise(spurious_per_camera=0.5, seed=3))
    return rig, det.detections


@pytest.fixture(scope="module")
def points(take):
    rig, det = take
    recs = list(reconstruct_chunks(rig, frame_chunks(det, 1000), ReconstructOptions()))
    return pd.concat([r.points for r in recs], ignore_index=True)


@pytest.mark.parametrize("chunk", [7, 64])
def test_reconstruction_does_not_depend_on_the_chunk_size(take, points, chunk):
    rig, det = take
    recs = reconstruct_chunks(rig, frame_chunks(det, chunk), ReconstructOptions())
    got = pd.concat([r.points for r in recs], ignore_index=True)
    pd.testing.assert_frame_equal(got, points)
    assert len(points) > 0.9 * 160 * 12  # the markers are found


def test_reconstruction_in_a_pool_equals_the_serial_one(take, points):
    rig, det = take
    with concurrent.futures.ProcessPoolExecutor(2) as ex:
        recs = reconstruct_chunks(rig, frame_chunks(det, 40), ReconstructOptions(), executor=ex)
        got = pd.concat([r.points for r in recs], ignore_index=True)
    pd.testing.assert_frame_equal(got, points)


def test_the_noise_is_measured_once_and_given_to_every_chunk(take):
    rig, det = take
    whole = reconstruct(rig, det)  # measures its own noise
    assert whole.noise.source == "measured"
    first = next(reconstruct_chunks(rig, frame_chunks(det, 5), ReconstructOptions()))
    assert first.noise.source == "given"


@pytest.mark.parametrize("chunk,marker_sets,spool", [(9, False, 1), (50, True, 20), (50, False, 1000)])
def test_tracks_in_chunks_are_the_one_pass_tracks(points, chunk, marker_sets, spool, tmp_path):
    cfg = TrackerConfig(max_gap=4, max_missed=3)
    sets = []
    if marker_sets:
        sets = [MarkerSet.from_offsets("row", ["a", "b", "c", "d"], [0.0, 0.12, 0.24, 0.36],
                                       tolerance_m=0.03)]
    whole = track_points(points, 100.0, cfg, sets)
    with ChunkTracker(100.0, cfg, sets, spool_dir=tmp_path, spool_frames=spool) as tracker:
        for block in frame_chunks(points, chunk):
            tracker.add(block)
        got = pd.concat(list(tracker.results()), ignore_index=True)
    pd.testing.assert_frame_equal(got, whole, check_exact=True)
    assert whole["filled"].sum() > 0
    if marker_sets:
        assert (whole["label"] != "").any()
    assert not list(tmp_path.iterdir())  # the spool is removed


def test_a_chunk_size_of_zero_is_refused(take):
    with pytest.raises(StreamError, match="chunk_frames.*0"):
        list(frame_chunks(take[1], 0))


@pytest.mark.parametrize("marker_sets", [False, True])
def test_the_layout_arranges_the_blocks_as_the_whole_takes_trajectories(points, marker_sets, tmp_path):
    """Columns (labels by first frame, a marker set's order first, then tracks), rows and fills."""
    from triangulate.tracks import trajectories

    cfg = TrackerConfig(max_gap=4, max_missed=3)
    sets = [MarkerSet.from_offsets("row", ["d", "c", "b", "a"], [0.0, 0.12, 0.24, 0.36], tolerance_m=0.03)
            ] if marker_sets else []
    whole = track_points(points, 100.0, cfg, sets)
    want = trajectories(whole[whole["track"] >= 0], order=["d", "c", "b", "a"] if sets else ())
    with ChunkTracker(100.0, cfg, sets, spool_dir=tmp_path, spool_frames=30) as tracker:
        for block in frame_chunks(points, 25):
            tracker.add(block)
        layout = tracker.layout(["d", "c", "b", "a"] if sets else ())
        assert layout.labels == want.labels and layout.n_frames == want.n_frames
        assert layout.first_frame == int(want.frames[0])
        pos, filled, row = [], [], 0
        for block in tracker.results():
            tracked = block["frame"].to_numpy()[block["track"].to_numpy() >= 0]
            stop = int(tracked.max()) - layout.first_frame + 1 if len(tracked) else row
            p, f = layout.arrange(block, row, stop)
            pos.append(p)
            filled.append(f)
            row = stop
    np.testing.assert_array_equal(np.concatenate(pos), want.positions)
    np.testing.assert_array_equal(np.concatenate(filled), want.filled)
    if marker_sets:
        assert {"a", "b", "c", "d"} <= set(layout.labels) and layout.labels[:4] == ("d", "c", "b", "a")
