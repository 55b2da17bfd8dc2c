"""Footage that is not a take folder: plain image folders and videos, read as takes.

Each opener returns the pieces of a :class:`datasets.takes.Take` (path, rig,
cameras, frames, manifest, fps, source); a source reads one camera's frame on
demand (``read``) or all cameras' frames in order (``iterate``), and says what
its images are (``describe``: an :class:`ImageFormat`). Videos are always
decoded in order: a reader stays open per camera and seeks only to go back or
to jump ahead (then once, checking where it landed), so reading frame after
frame never seeks per frame.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from calib.rig import Rig
from mocap.errors import MocapError

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "ImageFiles", "ImageFormat", "TakeError", "Videos",
           "open_plain_folder", "open_videos", "read_image"]

IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp"})
VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".webm"})
_BIT_DEPTH = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}
_MAX_GRAB = 32  # frames a reader decodes to skip ahead before it seeks instead
_GREY_TOLERANCE = 4  # DN between colour channels still called grey (chroma rounding)
_EXPECTED = (
    "expected a take folder (with manifest.json), a folder of images or of per-camera "
    f"image subfolders ({', '.join(sorted(IMAGE_EXTENSIONS))}), or video files "
    f"({', '.join(sorted(VIDEO_EXTENSIONS))})"
)
log = logging.getLogger(__name__)


class TakeError(MocapError):
    """A take, image folder or video is invalid (the message names the input)."""


# ---------------------------------------------------------------------- image sources
def _to_grey(img: np.ndarray) -> np.ndarray:
    """(H, W[, C]) BGR/BGRA/grey+alpha -> (H, W), same dtype."""
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return img[:, :, 0] if img.ndim == 3 else img


def read_image(path: Path, convert_colour: bool) -> np.ndarray:
    """Read one image file as a (height, width) uint8 or uint16 array.

    Colour images are converted to grey when ``convert_colour``, else rejected.
    """
    try:
        data = np.fromfile(path, dtype=np.uint8)  # + imdecode: non-ASCII paths work too
    except FileNotFoundError:
        raise FileNotFoundError(f"image file not found: {path}") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise TakeError(f"{path}: not a readable image")
    if img.ndim != 2:
        if not convert_colour:
            raise TakeError(f"{path}: expected a single-channel image, got shape {img.shape}")
        img = _to_grey(img)
    if img.dtype not in _BIT_DEPTH:
        raise TakeError(f"{path}: image dtype must be uint8 or uint16, got {img.dtype}")
    return img


@dataclass(frozen=True)
class ImageFiles:
    """One image file per camera per frame."""

    path_of: Callable[[str, int], Path]
    convert_colour: bool

    def read(self, camera: str, frame: int) -> np.ndarray:
        """One camera's image of one frame."""
        return read_image(self.path_of(camera, frame), self.convert_colour)

    def iterate(self, cameras: list[str], frames: list[int]) -> Iterator[tuple[int, dict]]:
        """Yield ``(frame, {camera: image})`` in the given frame order."""
        for f in frames:
            yield f, {c: self.read(c, f) for c in cameras}

    def describe(self, camera: str, frame: int) -> ImageFormat:
        """Size, depth and colour of one camera's images, from frame ``frame``'s file."""
        path = self.path_of(camera, frame)
        data = np.fromfile(path, dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if img is None:
            raise TakeError(f"{path}: not a readable image")
        colour = img.ndim == 3 and img.shape[2] >= 3
        depth = _BIT_DEPTH.get(img.dtype)
        if depth is None:
            raise TakeError(f"{path}: image dtype must be uint8 or uint16, got {img.dtype}")
        return ImageFormat(img.shape[1], img.shape[0], depth, colour)

    def close(self) -> None:
        """Nothing is held open."""


def _open_capture(file: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(file))
    if not cap.isOpened():
        cap.release()
        raise TakeError(f"{file}: OpenCV cannot open this file as a video; {_EXPECTED}")
    return cap


def _decode(cap: cv2.VideoCapture, file: Path, frame: int) -> np.ndarray:
    ok, img = cap.read()
    if not ok or img is None:
        raise TakeError(f"{file}: cannot decode frame {frame} (shorter than its header says?)")
    img = _to_grey(img)
    return img if img.dtype == np.uint8 else cv2.convertScaleAbs(img)


def _is_colour(img: np.ndarray) -> bool:
    """Whether a decoded (H, W, 3|4) frame's colour channels differ (chroma rounding aside)."""
    if img.ndim != 3 or img.shape[2] < 3:
        return False
    b, g, r = (img[:, :, k].astype(np.int32) for k in range(3))
    return int(max(np.abs(b - g).max(), np.abs(b - r).max())) > _GREY_TOLERANCE


@dataclass(frozen=True)
class ImageFormat:
    """What one camera's images are, as stored and as read.

    Attributes
    ----------
    width, height : int
        Image size, px.
    bit_depth : int
        Bits per pixel of the images as read (8 or 16).
    colour : bool
        The stored images carry colour; they are read as grey.
    """

    width: int
    height: int
    bit_depth: int
    colour: bool

    def __str__(self) -> str:
        kind = "colour (read as grey)" if self.colour else "grey"
        return f"{self.width} x {self.height} px, {self.bit_depth}-bit {kind}"


class _VideoReader:
    """One video kept open and read forward; it seeks only to go back or to skip far ahead.

    ``frame(f)`` returns frame ``f``: the next frame is decoded as it comes; a
    few skipped frames are grabbed; an earlier or distant frame is reached by
    ``CAP_PROP_POS_FRAMES``, and the position OpenCV reports after the seek is
    checked (a mismatch re-reads from the start, which is always exact).
    Not thread-safe: one reader per thread or process.
    """

    def __init__(self, file: Path) -> None:
        self.file = file
        self._cap: cv2.VideoCapture | None = None
        self._next = 0  # the frame the next cap.read() returns

    def _rewind(self) -> cv2.VideoCapture:
        self.close()
        self._cap, self._next = _open_capture(self.file), 0
        return self._cap

    def _seek(self, cap: cv2.VideoCapture, frame: int) -> cv2.VideoCapture:
        cap.set(cv2.CAP_PROP_POS_FRAMES, frame)
        landed = cap.get(cv2.CAP_PROP_POS_FRAMES)
        if landed == frame:
            self._next = frame
            return cap
        log.warning("%s: seeking to frame %d landed on %s; reading from the start instead",
                    self.file, frame, landed)
        return self._rewind()

    def frame(self, frame: int) -> np.ndarray:
        """Decode frame ``frame`` (0-based) as a (height, width) uint8 grey image."""
        cap = self._cap if self._cap is not None else self._rewind()
        if frame < self._next or frame - self._next > _MAX_GRAB:
            cap = self._seek(cap, frame)
        while self._next < frame:
            if not cap.grab():
                raise TakeError(f"{self.file}: cannot decode frame {self._next} "
                                "(shorter than its header says?)")
            self._next += 1
        img = _decode(cap, self.file, frame)
        self._next = frame + 1
        return img

    def close(self) -> None:
        """Release the file."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None


@dataclass(frozen=True)
class Videos:
    """One video per camera; frames are 0, 1, ... .

    Every read goes through a reader kept open per camera, so frames asked for
    in order are decoded in order (no seek per frame); :meth:`iterate` uses
    readers of its own.
    """

    files: dict[str, Path]
    _readers: dict[str, _VideoReader] = field(default_factory=dict, repr=False, compare=False)

    def __getstate__(self) -> dict:
        return {"files": self.files}  # open readers stay in their process

    def __setstate__(self, state: dict) -> None:
        object.__setattr__(self, "files", state["files"])
        object.__setattr__(self, "_readers", {})

    def read(self, camera: str, frame: int) -> np.ndarray:
        """One camera's image of one frame: in order it decodes on, else it seeks once."""
        if camera not in self._readers:
            self._readers[camera] = _VideoReader(self.files[camera])
        return self._readers[camera].frame(frame)

    def read_by_seeking(self, camera: str, frame: int) -> np.ndarray:
        """One frame by reopening the video and seeking to it (slow; a reference for tests)."""
        cap = _open_capture(self.files[camera])
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frame)
            return _decode(cap, self.files[camera], frame)
        finally:
            cap.release()

    def iterate(self, cameras: list[str], frames: list[int]) -> Iterator[tuple[int, dict]]:
        """Yield ``(frame, {camera: image})`` in the given order, each video decoded in order."""
        readers = {c: _VideoReader(self.files[c]) for c in cameras}
        try:
            for f in frames:
                yield f, {c: r.frame(f) for c, r in readers.items()}
        finally:
            for r in readers.values():
                r.close()

    def describe(self, camera: str, frame: int) -> ImageFormat:
        """Size, depth and colour of one camera's video, from frame ``frame``."""
        cap = _open_capture(self.files[camera])
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frame)
            ok, img = cap.read()
        finally:
            cap.release()
        if not ok or img is None:
            raise TakeError(f"{self.files[camera]}: cannot decode frame {frame}")
        return ImageFormat(img.shape[1], img.shape[0], 8, _is_colour(img))

    def close(self) -> None:
        """Release the videos held open by :meth:`read`."""
        for r in self._readers.values():
            r.close()
        self._readers.clear()


def _number_frames(files: list[Path]) -> dict[int, Path]:
    """Frame numbers: the last integer in each name if all have a distinct one, else 0, 1, ..."""
    numbers = [re.findall(r"\d+", f.stem) for f in files]
    if all(numbers) and len({int(n[-1]) for n in numbers}) == len(files):
        return dict(sorted((int(n[-1]), f) for n, f in zip(numbers, files, strict=True)))
    return dict(enumerate(sorted(files, key=lambda f: f.name)))


def _by_camera(found: dict[str, Any], rig: Rig | None, where: Path) -> dict[str, Any]:
    """Rename and order sources by the rig: names must be in it (one camera: its name)."""
    if rig is None:
        return found
    if len(found) == 1 and len(rig) == 1:
        return {rig.names[0]: next(iter(found.values()))}
    unknown = [n for n in found if n not in rig]
    if unknown:
        raise TakeError(f"{where}: camera(s) {unknown} not in rig.toml (cameras: {rig.names})")
    return {n: found[n] for n in sorted(found, key=rig.index)}


def _common_frames(frames: dict[str, list[int]], where: Path) -> list[int]:
    (first, ref), *rest = frames.items()
    for cam, other in rest:
        if other != ref:
            raise TakeError(f"{where}: cameras disagree on frames ({first!r}: {len(ref)} frames, "
                            f"{cam!r}: {len(other)}; every camera needs the same frame numbers)")
    return ref


def _plural_frames(n: int) -> str:
    return f"{n} frame" + ("" if n == 1 else "s")


def open_videos(path: Path, files: dict[str, Path], rig: Rig | None):
    """Open one video per camera (frames 0, 1, ...), checking they agree on the frame count.

    Videos of different lengths are refused (a TakeError naming every file and
    its length) rather than cut to the common frames: which end holds the extra
    frames cannot be told, and a wrong guess desynchronises the cameras.
    """
    files = _by_camera(files, rig, path)
    counts, rates = {}, set()
    for cam, file in files.items():
        cap = _open_capture(file)
        try:
            n, rate = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), cap.get(cv2.CAP_PROP_FPS)
            if n <= 0:  # the container does not say: count by decoding
                n = 0
                while cap.grab():
                    n += 1
        finally:
            cap.release()
        if n == 0:
            raise TakeError(f"{file}: the video has no frames")
        counts[cam], rate = n, float(rate) if rate > 0 else None
        rates.add(rate)
    if len(set(counts.values())) > 1:  # frames are matched by index: no guess at which to drop
        lengths = ", ".join(f"{files[c].name} {_plural_frames(n)}" for c, n in counts.items())
        raise TakeError(f"{path}: the videos differ in length ({lengths}); their frames are "
                        "matched by index, so every camera's video must start on the same "
                        "frame and have as many frames: trim them to the common part")
    frames = list(range(next(iter(counts.values()))))
    fps = rates.pop() if len(rates) == 1 else None
    manifest = {"kind": "video", "cameras": list(files), "n_frames": len(frames), "fps": fps,
                "files": {c: f.name for c, f in files.items()}}
    return path, rig, list(files), frames, manifest, fps, Videos(files)


def _files_in(folder: Path, exts: frozenset[str]) -> list[Path]:
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in exts)


def open_plain_folder(path: Path):
    """Open a folder of images or per-camera image subfolders, or of videos (see ``open_take``)."""
    images, videos = _files_in(path, IMAGE_EXTENSIONS), _files_in(path, VIDEO_EXTENSIONS)
    subdirs = {d.name: files for d in sorted(path.iterdir())
               if d.is_dir() and not d.name.startswith(".")
               and (files := _files_in(d, IMAGE_EXTENSIONS))}
    kinds = [k for k, v in [("images", images), ("camera subfolders of images", subdirs),
                            ("videos", videos)] if v]
    if not kinds:
        raise TakeError(f"{path}: nothing to read; {_EXPECTED}")
    if len(kinds) > 1:
        raise TakeError(f"{path}: ambiguous folder, it holds both {kinds[0]} and {kinds[1]}")
    rig = Rig.load(path / "rig.toml") if (path / "rig.toml").is_file() else None
    if videos:
        stems = [v.stem for v in videos]
        if len(set(stems)) != len(stems):
            raise TakeError(f"{path}: two videos share a file stem (camera name): {stems}")
        return open_videos(path, dict(zip(stems, videos, strict=True)), rig)
    found = subdirs or {path.resolve().name or "cam0": images}
    tables = {c: _number_frames(files) for c, files in _by_camera(found, rig, path).items()}
    frames = _common_frames({c: list(t) for c, t in tables.items()}, path)
    manifest = {"kind": "images", "cameras": list(tables), "n_frames": len(frames), "fps": None}
    return (path, rig, list(tables), frames, manifest, None,
            ImageFiles(lambda c, f: tables[c][f], convert_colour=True))
