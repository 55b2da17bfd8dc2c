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
    par = detect_take(take, "grey_com", frames=[0, 1, 4], workers=2, min_pool_images=0,
                      opener=functools.partial(simulated_take, "study", frames=2, seed=3))
    pd.testing.assert_frame_equal(seq, par)


def test_a_small_take_is_detected_in_this_process(take, caplog):
    import logging

    with caplog.at_level(logging.INFO, logger="detect.batch"):
        small = detect_take(take, "grey_com", frames=[0, 1], workers=2,
                            opener=functools.partial(simulated_take, "study", frames=2, seed=3))
    assert "working in this process" in caplog.text
    pd.testing.assert_frame_equal(small, detect_take(take, "grey_com", frames=[0, 1]))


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


def _disc_videos(folder, n_frames=40, size=(160, 120)):
    """Two cameras' MPEG-4 videos of 3 blurred discs moving 3 px a frame; their true centres."""
    import cv2

    w, h = size
    truth, rng = [], np.random.default_rng(5)
    for cam in range(2):
        writer = cv2.VideoWriter(str(folder / f"cam{cam}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                 50.0, (w, h), isColor=False)
        if not writer.isOpened():
            pytest.skip("cv2.VideoWriter cannot write mp4v .mp4 in this OpenCV build")
        for f in range(n_frames):
            img = np.full((h, w), 10, np.float32)
            for k in range(3):
                x, y = 20 + 3.0 * f + 7 * cam, 25 + 35 * k + 0.37 * f
                cv2.circle(img, (round(x * 16), round(y * 16)), 4 * 16, 230, -1, cv2.LINE_AA, shift=4)
                truth.append((f, f"cam{cam}", x, y))
            img = cv2.GaussianBlur(img, (0, 0), 1.0) + rng.normal(0.0, 2.0, img.shape)  # sensor noise
            writer.write(np.clip(img, 0, 255).astype(np.uint8))
        writer.release()
    return pd.DataFrame(truth, columns=["frame", "camera", "x", "y"])


def test_a_video_take_gives_the_same_table_with_one_or_two_workers_and_by_seeking(tmp_path):
    from datasets.takes import open_take

    truth = _disc_videos(tmp_path)
    take = open_take(tmp_path)
    # fixed threshold and per-image pixel noise: this test is about which frames are read (a
    # subset of frames would otherwise pool its own take noise model for sigma_px)
    kw = {"threshold": 60.0, "pixel_noise_frames": 0}
    one = detect_take(take, "grey_com_bg", **kw)
    two = detect_take(take, "grey_com_bg", workers=2, opener=functools.partial(open_take, tmp_path),
                      min_pool_images=0, **kw)
    pd.testing.assert_frame_equal(one, two)
    assert (one.groupby(["frame", "camera"]).size() == 3).all() and len(one) == 40 * 2 * 3
    # Each frame's centres are that frame's discs (they move 3 px a frame: a frame off fails).
    for (f, cam), g in one.groupby(["frame", "camera"]):
        t = truth[(truth.frame == f) & (truth.camera == cam)]
        d = np.hypot(g.x.to_numpy()[:, None] - t.x.to_numpy()[None],
                     g.y.to_numpy()[:, None] - t.y.to_numpy()[None]).min(axis=1)
        assert np.all(d < 1.0), (f, cam, d)

    class BySeeking:  # the old path: reopen and seek for every image
        cameras, frames = take.cameras, take.frames

        def image(self, camera, frame):
            return take._source.read_by_seeking(camera, frame)

    pd.testing.assert_frame_equal(detect_take(BySeeking(), "grey_com_bg", **kw), one)
    part = detect_take(take, "grey_com_bg", frames=[30, 31, 5], **kw)  # a subset, in the order given
    assert part.frame.unique().tolist() == [30, 31, 5]
    ref = one[one.frame.isin([30, 31, 5])].drop(columns="blob_id")
    ref = pd.concat([ref[ref.frame == f] for f in (30, 31, 5)], ignore_index=True)
    pd.testing.assert_frame_equal(part.drop(columns="blob_id"), ref)


def test_runs_cut_the_frames_in_order():
    from detect.batch import _MAX_RUN, _runs

    frames = list(range(1000, 1250))
    runs = _runs(frames, 2)
    assert sum(runs, []) == frames and max(map(len, runs)) <= _MAX_RUN and len(runs) >= 8
    assert _runs([7], 4) == [[7]] and _runs([], 2) == []


def test_the_take_table_equals_detect_markers_image_by_image(take):
    from detect import detect_markers
    from detect.batch import _sample_blobs, take_illumination, take_pixel_noise, take_psf

    frames = [0, 3, 5]
    # sigma_px uses the camera's pixel noise pooled over the take (detect.batch.take_pixel_noise),
    # two_hypothesis the camera's lens blur pooled over the same frames (take_psf); given the same
    # models, or both measured per image (pixel_noise_frames=0), the tables are identical
    noise = take_pixel_noise(take, take.cameras, frames, {})
    assert set(noise) == set(take.cameras) and all(n.n_blobs > 0 for n in noise.values())
    sample = _sample_blobs(take, take.cameras, frames, {}, 5)
    psf = take_psf(sample, noise)
    assert set(psf) == set(take.cameras)
    light = take_illumination(sample)  # every sigma's vignetting share, fitted once a camera
    for name in ("grey_com", "two_hypothesis"):
        for per_image in (False, True):
            det = detect_take(take, name, frames=frames, pixel_noise_frames=0 if per_image else 5)
            blur = {c: {"psf_sigma_px": psf[c]} if name == "two_hypothesis" else {} for c in take.cameras}
            given = {c: {} if per_image else {"pixel_noise": noise[c], **blur[c],
                                              **({"illumination": light[c]} if c in light else {})}
                     for c in take.cameras}
            ref = pd.concat([detect_markers(take.image(c, f), name, frame=f, camera=c, **given[c])
                             for f in frames for c in take.cameras], ignore_index=True)
            ref["blob_id"] = np.arange(len(ref), dtype=np.int64)
            assert len(det) > 8
            pd.testing.assert_frame_equal(det, ref)
