"""Videos read in order and frame-exact; lengths that disagree; what ``mocap info`` says of them."""

import cv2
import numpy as np
import pytest

from datasets.sources import Videos, _VideoReader
from datasets.takes import TakeError, open_take

W, H, N = 160, 120, 60


def disc_frame(i: int, cam: int = 0) -> np.ndarray:
    """A (H, W) uint8 frame: blurred discs that move with ``i``, and ``i`` in a bar code."""
    img = np.full((H, W), 10, np.float32)
    for k in range(4):
        x = 25 + 35 * k + 8 * np.sin(0.2 * i + k + cam)
        y = 60 + 30 * np.cos(0.13 * i + 0.7 * k)
        cv2.circle(img, (int(x * 16), int(y * 16)), 4 * 16, 230, -1, cv2.LINE_AA, shift=4)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    for b in range(7):  # the frame number, 8 px per bit, along the bottom
        img[H - 6:, 8 * b:8 * b + 8] = 200 if (i >> b) & 1 else 0
    return img.astype(np.uint8)


def write_video(path, n: int = N, fourcc: str = "mp4v", cam: int = 0, colour: bool = False):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 50.0, (W, H),
                             isColor=colour)
    if not writer.isOpened():
        pytest.skip(f"cv2.VideoWriter cannot write {fourcc} {path.suffix} in this OpenCV build")
    for i in range(n):
        img = disc_frame(i, cam)
        if colour:
            img = np.dstack([img, img // 2, np.full_like(img, 90)])
        writer.write(img)
    writer.release()
    return path


def frame_number(img: np.ndarray) -> int:
    """The number coded in the bottom bar of a decoded frame."""
    bits = img[H - 4:, :56].reshape(4, 7, 8).mean(axis=(0, 2)) > 100
    return int(sum(1 << b for b, on in enumerate(bits) if on))


@pytest.fixture(scope="module", params=[("MJPG", ".avi"), ("mp4v", ".mp4"), ("XVID", ".avi")])
def clip(request, tmp_path_factory):
    fourcc, ext = request.param
    return write_video(tmp_path_factory.mktemp(fourcc) / f"cam0{ext}", fourcc=fourcc)


def count_seeks(monkeypatch) -> list:
    seeks: list = []
    original = _VideoReader._seek

    def seek(self, cap, frame):
        seeks.append(frame)
        return original(self, cap, frame)

    monkeypatch.setattr(_VideoReader, "_seek", seek)
    return seeks


def test_random_access_gives_the_frames_of_a_sequential_read(clip):
    take = open_take(clip)
    assert take.frames == list(range(N)) and take.fps == pytest.approx(50.0)
    seq = [img for _, img in take.iter_camera("cam0")]
    assert [frame_number(img) for img in seq] == list(range(N))  # the order is the true one
    order = np.random.default_rng(1).permutation(N)
    for f in order[:25]:
        np.testing.assert_array_equal(take.image("cam0", int(f)), seq[f])
        np.testing.assert_array_equal(Videos({"cam0": clip}).read_by_seeking("cam0", int(f)), seq[f])
    subset = [41, 42, 43, 7, 8, 59, 0]  # runs, a jump back, the last and the first frame
    got = list(take.iter_frames(frames=subset))
    assert [f for f, _ in got] == subset
    for f, images in got:
        np.testing.assert_array_equal(images["cam0"], seq[f])
    take.close()


def test_reading_in_order_never_seeks(clip, monkeypatch):
    seeks = count_seeks(monkeypatch)
    take = open_take(clip)
    for f in take.frames:  # image() frame after frame: decoded in order
        take.image("cam0", f)
    assert seeks == []
    list(take.iter_frames(frames=range(40, 50)))  # one seek to the start of the run
    assert seeks == [40]
    list(take.iter_frames(frames=range(20, 25)))  # near the start: decoded through, no seek
    assert seeks == [40]
    take.image("cam0", 30)  # back from the end: one seek, then in order again
    take.image("cam0", 31)
    take.image("cam0", 35)  # a short skip is decoded through
    assert seeks == [40, 30]
    take.close()


def test_a_video_shorter_than_its_header_is_a_named_error(tmp_path, monkeypatch):
    path = write_video(tmp_path / "cam0.avi", n=5, fourcc="MJPG")
    take = open_take(path)
    object.__setattr__(take, "frames", list(range(8)))  # as if the header said 8
    with pytest.raises(TakeError, match=r"cam0.avi: cannot decode frame 5"):
        list(take.iter_camera("cam0"))


def test_videos_of_different_lengths_are_refused_naming_both(tmp_path):
    write_video(tmp_path / "cam0.mp4", n=30)
    write_video(tmp_path / "cam1.mp4", n=27, cam=1)
    with pytest.raises(TakeError, match=r"differ in length \(cam0.mp4 30 frames, cam1.mp4 27 "
                                        r"frames\).*trim"):
        open_take(tmp_path)


def test_image_format_says_grey_or_colour_read_as_grey(tmp_path):
    grey = open_take(write_video(tmp_path / "grey.mp4", n=3))
    colour = open_take(write_video(tmp_path / "colour.mp4", n=3, colour=True))
    assert str(grey.image_format("grey")) == f"{W} x {H} px, 8-bit grey"
    assert str(colour.image_format("colour")) == f"{W} x {H} px, 8-bit colour (read as grey)"
    assert colour.image("colour", 0).shape == (H, W)
    folder = tmp_path / "pngs"
    folder.mkdir()
    cv2.imwrite(str(folder / "0001.png"), np.zeros((H, W, 3), np.uint8))
    cv2.imwrite(str(folder / "0002.png"), np.zeros((H, W, 3), np.uint8))
    fmt = open_take(folder).image_format("pngs")
    assert (fmt.width, fmt.height, fmt.bit_depth, fmt.colour) == (W, H, 8, True)


def test_mocap_info_on_a_video_folder(tmp_path, capsys):
    from studio.cli import main

    write_video(tmp_path / "cam0.mp4", n=1)
    write_video(tmp_path / "cam1.mp4", n=1, cam=1, colour=True)
    assert main(["info", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert f"{tmp_path}: 2 cameras, 1 frame, scene (not simulated), fps 50" in text
    assert f"  cam0: {W} x {H} px, 8-bit grey\n" in text
    assert f"  cam1: {W} x {H} px, 8-bit colour (read as grey)\n" in text
    write_video(tmp_path / "cam0.mp4", n=2)
    write_video(tmp_path / "cam1.mp4", n=2, cam=1)
    assert main(["info", str(tmp_path / "cam0.mp4")]) == 0
    assert "1 camera, 2 frames" in capsys.readouterr().out


def test_a_seek_that_lands_elsewhere_falls_back_to_reading_from_the_start(clip, monkeypatch, caplog):
    import logging

    import datasets.sources as sources

    seq = [img for _, img in open_take(clip).iter_camera("cam0")]
    real_open = sources._open_capture

    class Drifting:  # a capture whose seeks land one frame early, as some codecs' do
        def __init__(self, cap):
            self.cap = cap

        def set(self, prop, value):
            return self.cap.set(prop, max(value - 1, 0))

        def __getattr__(self, name):
            return getattr(self.cap, name)

    monkeypatch.setattr(sources, "_open_capture", lambda file: Drifting(real_open(file)))
    take = open_take(clip)
    with caplog.at_level(logging.WARNING, logger="datasets.sources"):
        got = dict(take.iter_frames(frames=[45, 46, 10]))
    for f, images in got.items():
        np.testing.assert_array_equal(images["cam0"], seq[f])
    assert "seeking to frame 45 landed on 44.0" in caplog.text


def test_a_take_of_videos_pickles_without_its_open_readers(clip):
    import pickle

    take = open_take(clip)
    first = take.image("cam0", 5)
    again = pickle.loads(pickle.dumps(take))
    np.testing.assert_array_equal(again.image("cam0", 5), first)
