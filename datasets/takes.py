"""Takes on disk: a rig, per-camera frames, optional ground truth, and a manifest.

A take written by :func:`write_take` is a folder holding ``rig.toml``
(:meth:`calib.Rig.save`), ``frames/<camera>/<frame:06d>.png`` (single-channel
uint8 or uint16), optional ``truth.parquet`` (3D) and ``truth2d.parquet`` (2D),
and ``manifest.json``. :func:`open_take` also reads plain image folders and
videos, so real footage and simulated takes share the :class:`Take` interface.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
from bisect import bisect_left
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Sequence

import cv2
import numpy as np

from calib.camera import Camera
from calib.limits import camera_name_problem
from calib.rig import Rig
from datasets.sources import (
    _BIT_DEPTH,
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    ImageFiles,
    ImageFormat,
    TakeError,
    Videos,
    open_plain_folder,
    open_videos,
)
from mocap import __version__
from mocap.errors import MocapKeyError
from mocap.progress import Progress

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "EncodedPNG", "ImageFormat", "Take", "TakeError",
           "open_take", "write_take"]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
_TRUTH_FILES = {"truth3d": "truth.parquet", "truth2d": "truth2d.parquet"}

# ---------------------------------------------------------------------- the Take
@dataclass(frozen=True, eq=False)
class Take:
    """A take: cameras, numbered frames read on demand, optional ground truth.

    Made by :func:`open_take` and :func:`write_take`, not directly.

    Attributes
    ----------
    path : Path
        The take folder, image folder or video file.
    rig : Rig or None
        The calibration (``rig.toml``); None for footage without one.
    cameras : list of str
        Camera names, in rig order where there is a rig.
    frames : list of int
        Frame numbers, ascending.
    manifest : dict
        ``manifest.json`` of a take; a short description of other sources.
    fps : float or None
        Frame rate, Hz; None when unknown.
    """

    path: Path
    rig: Rig | None
    cameras: list[str]
    frames: list[int]
    manifest: dict[str, Any]
    fps: float | None
    _source: ImageFiles | Videos = field(repr=False)
    _truth_files: dict[str, Path] = field(default_factory=dict, repr=False)
    _truth_cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def has_truth(self) -> bool:
        """Whether the take carries 3D or 2D ground truth."""
        return bool(self._truth_files)

    @property
    def truth3d(self) -> pd.DataFrame | None:
        """3D truth, one row per marker per frame (read once, shared: copy to modify)."""
        return self._truth("truth3d")

    @property
    def truth2d(self) -> pd.DataFrame | None:
        """2D truth, one row per marker per camera per frame (read once, shared)."""
        return self._truth("truth2d")

    def _truth(self, key: str) -> pd.DataFrame | None:
        if key in self._truth_files and key not in self._truth_cache:
            import pandas as pd

            file = self._truth_files[key]
            if not file.is_file():
                raise FileNotFoundError(f"{key} file named in the manifest not found: {file}")
            self._truth_cache[key] = pd.read_parquet(file)
        return self._truth_cache.get(key)

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"Take({str(self.path)!r}, cameras={self.cameras}, n_frames={len(self)})"

    def _check_camera(self, camera: str) -> None:
        if camera not in self.cameras:
            raise MocapKeyError(f"no camera {camera!r} in take {self.path} (cameras: {self.cameras})")

    def _check_frame(self, frame: int) -> int:
        i = bisect_left(self.frames, frame)
        if i == len(self.frames) or self.frames[i] != frame:
            raise MocapKeyError(f"no frame {frame!r} in take {self.path} ({len(self)} frames, "
                                f"{self.frames[0]}..{self.frames[-1]})")
        return int(frame)

    def image(self, camera: str, frame: int) -> np.ndarray:
        """Read one image.

        Returns
        -------
        (height, width) uint8 or uint16
            The image; colour footage is converted to grey. A video stays
            open per camera: frames asked for in order are decoded in order,
            an earlier or distant one is reached by one checked seek.

        Raises
        ------
        KeyError
            If the camera or frame is not in the take.
        TakeError
            If the file cannot be decoded, or a take's PNG is not single-channel.
        FileNotFoundError
            If the image file is missing.
        """
        self._check_camera(camera)
        return self._source.read(camera, self._check_frame(frame))

    def image_format(self, camera: str) -> ImageFormat:
        """Size, bit depth and colour of one camera's images (from its first frame).

        Raises
        ------
        KeyError
            If the camera is not in the take.
        """
        self._check_camera(camera)
        return self._source.describe(camera, self.frames[0])

    def iter_frames(self, cameras: Iterable[str] | None = None, frames: Iterable[int] | None = None,
                    ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """Yield ``(frame, {camera: (height, width) image})`` in frame order.

        Images are read as the iterator advances; videos are decoded in order
        (at most one checked seek to the first frame asked for, none between
        consecutive frames). ``cameras`` selects cameras (default all),
        ``frames`` frames of the take, yielded in the order given (default
        all); an unknown name or frame raises KeyError at the call.
        """
        names = list(self.cameras) if cameras is None else list(cameras)
        for c in names:
            self._check_camera(c)
        wanted = list(self.frames) if frames is None else [self._check_frame(f) for f in frames]
        return self._source.iterate(names, wanted)

    def iter_camera(self, camera: str, frames: Iterable[int] | None = None,
                    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame, image)`` of one camera in frame order (``frames`` as :meth:`iter_frames`)."""
        return ((f, images[camera]) for f, images in self.iter_frames([camera], frames))

    def close(self) -> None:
        """Release the files :meth:`image` keeps open (videos); reading again reopens them."""
        self._source.close()


# ---------------------------------------------------------------------- writing
def _json_plain(value: Any, where: str) -> Any:
    """Numpy values to JSON types; reject what JSON cannot hold exactly."""
    if isinstance(value, dict):
        return {str(k): _json_plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_json_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    value = value.item() if isinstance(value, np.generic) else value
    if isinstance(value, float) and not math.isfinite(value):
        raise TakeError(f"{where}: non-finite value {value} cannot be stored in JSON")
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TakeError(f"{where}: a {type(value).__name__} cannot be stored in JSON")


@dataclass(frozen=True, eq=False)
class EncodedPNG:
    """An image already encoded as PNG (by a worker process), with its shape and dtype.

    ``write_take`` accepts these in place of arrays and writes the bytes as they are.
    """

    data: bytes
    shape: tuple[int, int]
    dtype: np.dtype

    @classmethod
    def encode(cls, image: np.ndarray) -> "EncodedPNG":
        """Encode a (height, width) uint8 or uint16 image."""
        ok, png = cv2.imencode(".png", image)
        if not ok:
            raise TakeError("PNG encoding failed")
        return cls(png.tobytes(), image.shape, image.dtype)


def _check_image(image: Any, cam: Camera, frame: int, dtype: np.dtype | None) -> np.dtype:
    where = f"frame {frame}, camera {cam.name!r}"
    if isinstance(image, EncodedPNG):
        image = np.broadcast_to(np.zeros((), image.dtype), image.shape)  # checked like an array
    if not isinstance(image, np.ndarray):
        raise TakeError(f"{where}: image must be a numpy array, got {type(image).__name__}")
    if image.dtype not in _BIT_DEPTH:
        raise TakeError(f"{where}: image dtype must be uint8 or uint16, got {image.dtype}")
    if dtype is not None and image.dtype != dtype:
        raise TakeError(f"{where}: image dtype {image.dtype} differs from the take's {dtype} "
                        "(all images of a take share one dtype)")
    if image.shape != (cam.height, cam.width):
        raise TakeError(f"{where}: expected a single-channel image of shape (height, width) = "
                        f"({cam.height}, {cam.width}), got shape {image.shape}")
    return image.dtype


def _write_frames(folder: Path, rig: Rig, frames: Iterable, bar: Progress) -> tuple[list, int]:
    """Validate and write every frame; return (sorted frame numbers, bit depth)."""
    for name in rig.names:
        (folder / name).mkdir(parents=True)
    seen: set[int] = set()
    dtype = None
    for item in frames:
        try:
            frame, images = item
        except (TypeError, ValueError):
            raise TakeError(f"frames: items must be (frame, images), got {item!r:.60}") from None
        if isinstance(frame, (bool, np.bool_)) or not isinstance(frame, (int, np.integer)):
            raise TakeError(f"frames: frame number must be an int, got {frame!r}")
        if frame < 0 or frame in seen:
            raise TakeError(f"frames: frame number {frame} is negative or given twice")
        n = len(images) if hasattr(images, "__len__") else type(images).__name__
        if n != len(rig):
            raise TakeError(f"frame {frame}: expected {len(rig)} images, one per camera of "
                            f"{rig.names} in rig order, got {n}")
        for cam, image in zip(rig, images, strict=True):
            dtype = _check_image(image, cam, frame, dtype)
        for cam, image in zip(rig.names, images, strict=True):
            target = folder / cam / f"{int(frame):06d}.png"
            if isinstance(image, EncodedPNG):
                target.write_bytes(image.data)
                continue
            ok, png = cv2.imencode(".png", image)
            if not ok:
                raise TakeError(f"frame {frame}, camera {cam!r}: PNG encoding failed")
            png.tofile(target)
        seen.add(int(frame))
        bar.update()
    if not seen:
        raise TakeError("frames: the iterable yielded no frames")
    return sorted(seen), _BIT_DEPTH[dtype]


def _move_into_place(tmp: Path, path: Path) -> None:
    """Rename ``tmp`` to ``path``; an existing ``path`` is removed only after."""
    if not os.path.lexists(path):
        os.replace(tmp, path)
        return
    aside = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
    os.replace(path, aside / "old")
    try:
        os.replace(tmp, path)
    except BaseException:
        os.replace(aside / "old", path)
        raise
    finally:
        shutil.rmtree(aside, ignore_errors=True)


def write_take(
    path: str | os.PathLike,
    rig: Rig,
    frames: Iterable[tuple[int, Sequence[np.ndarray]]],
    *,
    truth3d: pd.DataFrame | None = None,
    truth2d: pd.DataFrame | None = None,
    scene: str = "",
    params: dict[str, Any] | None = None,
    seed: int | None = None,
    fps: float | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
) -> Take:
    """Write a take folder atomically, then open it.

    Everything goes into a hidden temporary folder beside ``path``, renamed to
    ``path`` at the end; on any error it is removed, so no half-written take
    ever appears.

    Parameters
    ----------
    path : path-like
        The take folder to create.
    rig : Rig
        The cameras, written as ``rig.toml``.
    frames : iterable of (int, sequence of ndarray)
        ``(frame_number, images)``, one ``(height, width)`` uint8 or uint16
        image per rig camera in rig order (``Camera.size`` is
        ``(width, height)``), or an :class:`EncodedPNG` of one. Consumed
        once, frame by frame: a generator of
        a long take is fine. Frame numbers are unique and non-negative; all
        images share one dtype.
    truth3d, truth2d : DataFrame or callable, optional
        Ground-truth tables, stored as Parquet (index and dtypes kept). A
        zero-argument callable is called after the last frame is written, so
        the generator of ``frames`` can fill the table as it renders.
    scene : str
        Scene name.
    params : dict, optional
        Scene parameters, JSON-serialisable (numpy values are converted;
        NaN and infinity are rejected).
    seed : int, optional
        Random seed the take was made with.
    fps : float, optional
        Frame rate, Hz.
    overwrite : bool
        Replace a non-empty ``path``, once the new take is complete.
    progress : bool or None
        Progress line on stderr; None shows it only when stderr is a terminal.

    Returns
    -------
    Take
        The take, opened from disk.

    Raises
    ------
    FileExistsError
        If ``path`` exists, is not an empty folder, and ``overwrite`` is False.
    TakeError
        For an image of the wrong dtype or shape, or a wrong number of images
        (naming the camera and frame), or invalid metadata.

    Examples
    --------
    >>> take = write_take(folder, rig, ((f, render(f)) for f in range(100)),
    ...                   scene="wand", seed=1, fps=100.0)  # doctest: +SKIP
    """
    path = Path(path)
    if not isinstance(rig, Rig):
        raise TakeError(f"rig must be a calib.Rig, got {type(rig).__name__}")
    # Camera names are safe folder names: calib.Camera refuses any other (calib.limits).
    if os.path.lexists(path) and not overwrite and not (path.is_dir() and not any(path.iterdir())):
        raise FileExistsError(f"{path} exists and is not empty (pass overwrite=True to replace it)")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise TakeError(f"seed must be an int or None, got {seed!r}")
    if fps is not None and not (isinstance(fps, (int, float, np.number)) and 0 < fps < math.inf):
        raise TakeError(f"fps must be a positive number (Hz) or None, got {fps!r}")
    truths = {"truth3d": truth3d, "truth2d": truth2d}
    for key, table in truths.items():
        if table is not None and not callable(table) and not hasattr(table, "to_parquet"):
            raise TakeError(f"{key} must be a pandas DataFrame, got {type(table).__name__}")
    manifest = {
        "kind": "take",
        "format_version": FORMAT_VERSION,
        "scene": str(scene),
        "params": _json_plain(dict(params or {}), "params"),
        "seed": None if seed is None else int(seed),
        "fps": None if fps is None else float(fps),
        "suite_version": __version__,
        "cameras": rig.names,
        "image_size": {c.name: [c.width, c.height] for c in rig},
    }
    manifest.update({k: None if t is None else _TRUTH_FILES[k] for k, t in truths.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    bar = Progress(f"writing {path.name}", len(frames) if hasattr(frames, "__len__") else None,
                    progress)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        rig.save(tmp / "rig.toml")
        numbers, bit_depth = _write_frames(tmp / "frames", rig, frames, bar)
        for key, table in truths.items():
            if callable(table):  # filled while the frames were generated
                table = table()
            if table is not None:
                try:
                    table.to_parquet(tmp / _TRUTH_FILES[key])
                except (TypeError, ValueError) as e:
                    raise TakeError(f"{key}: cannot be stored as Parquet ({e})") from e
        manifest.update(frames=numbers, n_frames=len(numbers), bit_depth=bit_depth)
        text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
        (tmp / "manifest.json").write_text(text, encoding="utf-8")
        _move_into_place(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        bar.close()
    log.info("wrote take %s: %d cameras, %d frames", path, len(rig), len(numbers))
    return open_take(path)


# ---------------------------------------------------------------------- opening
def _open_take_folder(path: Path) -> Take:
    file = path / "manifest.json"
    try:
        m = json.loads(file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TakeError(f"{file}: not valid JSON ({e})") from None
    except RecursionError:
        raise TakeError(f"{file}: nested too deeply to be a take's manifest") from None
    if not isinstance(m, dict):
        raise TakeError(f"{file}: must hold a JSON object")
    missing = [k for k in ("cameras", "frames", "image_size") if k not in m]
    if missing:
        raise TakeError(f"{file}: missing field(s) {', '.join(missing)}")
    cameras = m["cameras"]
    if not isinstance(cameras, list) or not cameras:
        raise TakeError(f"{file}: 'cameras' must be a non-empty list of names, got {cameras!r}")
    for name in cameras:  # each names a folder frames/<name>: none may lead out of the take
        problem = camera_name_problem(name)
        if problem is not None:
            raise TakeError(f"{file}: 'cameras' holds {name!r}, which cannot be a camera name: "
                            f"it {problem}; camera names are folder names inside the take")
    if m.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
        raise TakeError(f"{file}: unsupported format_version {m['format_version']!r}")
    frames, fps = m["frames"], m.get("fps")
    if (not isinstance(frames, list) or not all(type(f) is int and f >= 0 for f in frames)
            or any(a >= b for a, b in zip(frames, frames[1:], strict=False))):
        raise TakeError(f"{file}: 'frames' must be a list of increasing non-negative integers")
    if fps is not None and not (type(fps) in (int, float) and 0 < fps < math.inf):
        raise TakeError(f"{file}: 'fps' must be a positive number or null, got {fps!r}")
    for key in _TRUTH_FILES:
        name = m.get(key)
        if name is not None and (not isinstance(name, str) or Path(name).name != name):
            raise TakeError(f"{file}: {key!r} must be a file name or null, got {name!r}")
    rig = Rig.load(path / "rig.toml")
    if m["cameras"] != rig.names:
        raise TakeError(f"{file}: cameras {m['cameras']!r} differ from rig.toml's {rig.names}")
    sizes = m["image_size"]
    for cam in rig:
        if not isinstance(sizes, dict) or sizes.get(cam.name) != [cam.width, cam.height]:
            raise TakeError(f"{file}: image_size of camera {cam.name!r} is not "
                            f"{[cam.width, cam.height]} as in rig.toml")
        if not (path / "frames" / cam.name).is_dir():
            raise TakeError(f"{path}: folder frames/{cam.name} is missing")
    source = ImageFiles(lambda c, f: path / "frames" / c / f"{f:06d}.png", convert_colour=False)
    return Take(path, rig, rig.names, frames, m, None if fps is None else float(fps), source,
                {k: path / m[k] for k in _TRUTH_FILES if m.get(k)})


def open_take(path: str | os.PathLike) -> Take:
    """Open a take folder, an image folder, a video, or a folder of videos.

    Parameters
    ----------
    path : path-like
        One of

        - a take written by :func:`write_take` (it has ``manifest.json``);
        - a folder of per-camera image subfolders, or a flat folder of images
          (one camera, named after the folder). A file's frame number is the
          last integer in its name if every name has a distinct one, else its
          position in name order. Colour images are read as grey;
        - a video file (one camera named after the file stem) or a folder of
          videos (one camera per file); frames 0, 1, ... decoded to grey uint8.

        In a folder, a ``rig.toml`` is loaded: its camera names must include
        the folder's (with one camera each, the rig names it). Every camera
        must have the same frames. Hidden files are ignored.

    Returns
    -------
    Take

    Raises
    ------
    FileNotFoundError
        If ``path``, or a take's ``rig.toml``, does not exist.
    TakeError
        For an invalid manifest (naming the file), a folder with nothing to
        read or a mix of kinds, a file OpenCV cannot open, or cameras whose
        frames differ.
    """
    path = Path(path)
    if not os.path.lexists(path):
        raise FileNotFoundError(f"take not found: {path}")
    if path.is_file():
        if path.suffix.lower() in IMAGE_EXTENSIONS:
            raise TakeError(f"{path}: a single image is not a take; pass the folder holding it")
        return Take(*open_videos(path, {path.stem: path}, rig=None))
    if (path / "manifest.json").is_file():
        return _open_take_folder(path)
    return Take(*open_plain_folder(path))
