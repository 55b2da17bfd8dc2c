"""Footage that is not a take folder: plain image folders and videos, read as takes.

Each opener returns the pieces of a :class:`datasets.takes.Take` (path, rig,
cameras, frames, manifest, fps, source); a source reads one camera's frame on
demand (``read``) or all cameras' frames in order (``iterate``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from calib.rig import Rig
from mocap.errors import MocapError

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "ImageFiles", "TakeError", "Videos",
           "open_plain_folder", "open_videos", "read_image"]

IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp"})
VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".webm"})
_BIT_DEPTH = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}
_EXPECTED = (
    "expected a take folder (with manifest.json), a folder of images or of per-camera "
    f"image subfolders ({', '.join(sorted(IMAGE_EXTENSIONS))}), or video files "
    f"({', '.join(sorted(VIDEO_EXTENSIONS))})"
)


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


@dataclass(frozen=True)
class Videos:
    """One video per camera; frames are 0, 1, ... ."""

    files: dict[str, Path]

    def read(self, camera: str, frame: int) -> np.ndarray:
        """One camera's image of one frame (seeks; slow for random access)."""
        cap = _open_capture(self.files[camera])
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frame)
            return _decode(cap, self.files[camera], frame)
        finally:
            cap.release()

    def iterate(self, cameras: list[str], frames: list[int]) -> Iterator[tuple[int, dict]]:
        """Yield ``(frame, {camera: image})``, decoding every video in order."""
        caps: dict[str, cv2.VideoCapture] = {}
        try:
            for c in cameras:
                caps[c] = _open_capture(self.files[c])
            for f in frames:  # sequential decoding, no seeking
                yield f, {c: _decode(caps[c], self.files[c], f) for c in cameras}
        finally:
            for cap in caps.values():
                cap.release()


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


def open_videos(path: Path, files: dict[str, Path], rig: Rig | None):
    """Open one video per camera (frames 0, 1, ...), checking they agree on the frame count."""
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
        counts[cam], rate = list(range(n)), float(rate) if rate > 0 else None
        rates.add(rate)
    frames = _common_frames(counts, path)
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
