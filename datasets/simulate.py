"""Render a scene into a take on disk, and summarise a simulated take."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from datasets.camera_effects import CameraEffects
from datasets.errors import SceneError
from datasets.render import TRUTH2D_COLUMNS, render_view
from datasets.scenes import SceneTake, make_scene
from datasets.takes import Take, write_take
from mocap.errors import MocapKeyError

__all__ = ["FRAME_ARGUMENT", "SimulatedTake", "build_scene", "default_workers", "frame_rng",
           "render_frames", "simulate", "simulated_take", "summarise_truth"]

log = logging.getLogger(__name__)

FRAME_ARGUMENT = {"study": "n_images", "bar": "n_frames", "calibration": "n_frames",
                  "walk": "n_frames"}
"""Which keyword of each scene's builder the command line's ``--frames`` sets."""


def frame_rng(seed: int, frame: int, camera_index: int) -> np.random.Generator:
    """The random generator of one image: independent of the order images are made in."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(frame), int(camera_index)]))


def build_scene(scene_name: str, frames: int | None, seed: int, **scene_kwargs) -> SceneTake:
    """Build a scene by name, with ``frames`` going to its frame-count argument.

    Raises
    ------
    ValueError
        For an unknown scene or fewer than one frame.
    """
    if scene_name not in FRAME_ARGUMENT:
        raise SceneError(f"unknown scene {scene_name!r}; choose one of {sorted(FRAME_ARGUMENT)}")
    if frames is not None:
        if frames < 1:
            raise SceneError(f"frames must be at least 1, got {frames}")
        scene_kwargs[FRAME_ARGUMENT[scene_name]] = frames
    return make_scene(scene_name, seed=seed, **scene_kwargs)


def render_frames(scene: SceneTake, seed: int, truth_rows: list | None = None,
                  frames: range | None = None,
                  effects: CameraEffects | None = None) -> Iterator[tuple[int, list[np.ndarray]]]:
    """Render every camera's image of each frame of a scene.

    Parameters
    ----------
    scene : SceneTake
    seed : int
        Noise seed; image ``(frame, camera)`` uses :func:`frame_rng`.
    truth_rows : list, optional
        If given, each image's 2D truth (a DataFrame with ``frame`` and
        ``camera`` columns) is appended to it.
    frames : range, optional
        Frame numbers to render (default all).
    effects : CameraEffects, optional
        Real-camera conditions (:mod:`datasets.camera_effects`); None: none.

    Yields
    ------
    (int, list of ndarray)
        Frame number and one (height, width) image per rig camera.
    """
    for f in frames if frames is not None else range(len(scene.frames)):
        images = []
        for ci, cam in enumerate(scene.rig):
            img, truth = render_view(cam, scene.frames[f], frame_rng(seed, f, ci),
                                     scene.optics, scene.sensor, scene.extras, effects)
            images.append(img)
            if truth_rows is not None:
                truth.insert(0, "camera", cam.name)
                truth.insert(0, "frame", f)
                truth_rows.append(truth)
        yield f, images


def _concat_truth(rows: list) -> pd.DataFrame:
    if not rows:
        return pd.DataFrame({c: [] for c in TRUTH2D_COLUMNS})
    df = pd.concat(rows, ignore_index=True)
    return df[TRUTH2D_COLUMNS]


_WORKER: dict = {}


def _init_worker(scene: SceneTake, seed: int, effects: CameraEffects | None = None) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER.update(scene=scene, seed=seed, effects=effects)


def _render_encoded(frame: int):
    """Worker: render one frame's images, PNG-encoded, with their truth."""
    from datasets.takes import EncodedPNG

    truths: list = []
    (f, images), = render_frames(_WORKER["scene"], _WORKER["seed"], truths, range(frame, frame + 1),
                                 _WORKER.get("effects"))
    return f, [EncodedPNG.encode(img) for img in images], truths


def _truth_of_frame(frame: int) -> pd.DataFrame:
    """Worker: the noise-free 2D truth of one frame's views (as :attr:`SimulatedTake.truth2d`)."""
    from datasets.render import render_signal

    s, seed = _WORKER["scene"], _WORKER["seed"]
    rows = []
    for ci, cam in enumerate(s.rig):
        t = render_signal(cam, s.frames[frame], s.optics, s.sensor, s.extras,
                          frame_rng(seed, frame, ci)).truth
        t.insert(0, "camera", cam.name)
        t.insert(0, "frame", frame)
        rows.append(t)
    return _concat_truth(rows)


def _frames_in_parallel(scene: SceneTake, seed: int, workers: int, rows: list,
                        effects: CameraEffects | None = None):
    """Yield ``(frame, encoded images)`` rendered by a pool of processes, in frame order."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # no fork: OpenCV's thread pool does not survive one
    with ctx.Pool(workers, initializer=_init_worker, initargs=(scene, seed, effects)) as pool:
        for f, images, truths in pool.imap(_render_encoded, range(len(scene.frames))):
            rows.extend(truths)
            yield f, images


def default_workers() -> int:
    """Processes to render with: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def simulate(scene_name: str, out: str | os.PathLike, *, frames: int | None = None,
             seed: int = 0, overwrite: bool = False, progress: bool | None = None,
             workers: int | None = None, effects: CameraEffects | None = None,
             **scene_kwargs) -> Take:
    """Simulate a scene of the studio and write it as a take folder.

    Parameters
    ----------
    scene_name : {"study", "bar", "calibration", "walk"}
    out : path
        Take folder to write (written atomically).
    frames : int, optional
        Number of frames (for ``study``: images per set; ``bar``: frames per
        set); default the scene's own.
    seed : int
        Seed of the scene and of the noise.
    overwrite : bool
        Replace an existing take at ``out``.
    progress : bool or None
        Progress bar on stderr (None: only on a terminal).
    workers : int, optional
        Processes that render and encode frames (default: one per core; 1
        renders in this process). The images do not depend on it.
    effects : CameraEffects, optional
        Real-camera conditions applied to every image (:mod:`datasets.camera_effects`;
        recorded in the take's parameters); the 2D truth written is the renders' own
        (reflections added, ``dark`` views without rows).
    **scene_kwargs
        Further arguments of the scene builder (see :mod:`datasets.scenes`).

    Returns
    -------
    Take
        The take as written.
    """
    scene = build_scene(scene_name, frames, seed, **scene_kwargs)
    rows: list = []
    params = dict(scene.params, segments={k: list(v) for k, v in scene.segments.items()},
                  optics=vars(scene.optics), sensor=scene.sensor.to_dict(),
                  extras=None if scene.extras is None else vars(scene.extras),
                  labels=list(scene.labels))
    if effects is not None:
        params["camera_effects"] = effects.to_dict()
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise SceneError(f"workers must be at least 1, got {workers}")
    n = len(scene.frames)
    if workers > 1 and n > 1:
        frames_iter = _frames_in_parallel(scene, seed, min(workers, n), rows, effects)
    else:
        frames_iter = render_frames(scene, seed, rows, effects=effects)
    take = write_take(Path(out), scene.rig, _Sized(frames_iter, n),
                      truth3d=scene.truth3d(), truth2d=lambda: _concat_truth(rows),
                      scene=scene.name, params=params, seed=seed, fps=scene.fps,
                      overwrite=overwrite, progress=progress)
    return take


class SimulatedTake:
    """A simulated take rendered on demand, in memory: the interface of a take on disk.

    Image ``(frame, camera)`` is the same as :func:`simulate` writes for the
    same scene and seed, so stages can run on a simulated studio without
    writing PNG files (a 2,000-frame calibration take is about 3 GB on disk).

    Parameters
    ----------
    scene : SceneTake
    seed : int
        Noise seed (see :func:`frame_rng`).
    """

    path = None
    has_truth = True

    def __init__(self, scene: SceneTake, seed: int = 0) -> None:
        self.scene = scene
        self.seed = int(seed)
        self.rig = scene.rig
        self.cameras = scene.rig.names
        self.frames = list(range(len(scene.frames)))
        self.fps = scene.fps
        self.manifest = {"scene": scene.name, "params": scene.params, "seed": self.seed,
                         "fps": scene.fps, "cameras": self.cameras, "n_frames": len(self.frames),
                         "bit_depth": scene.sensor.bit_depth, "in_memory": True}
        self._truth2d: pd.DataFrame | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return (f"SimulatedTake({self.scene.name!r}, cameras={len(self.cameras)}, "
                f"n_frames={len(self)}, seed={self.seed})")

    def _check(self, camera: str, frame: int) -> int:
        if camera not in self.rig:
            raise MocapKeyError(f"no camera {camera!r} in the take (cameras: {self.cameras})")
        if not (isinstance(frame, (int, np.integer)) and 0 <= frame < len(self.frames)):
            raise MocapKeyError(f"no frame {frame!r} in the take (frames 0..{len(self.frames) - 1})")
        return self.rig.index(camera)

    def image(self, camera: str, frame: int) -> np.ndarray:
        """Render one image: (height, width) uint8 or uint16."""
        ci = self._check(camera, frame)
        s = self.scene
        img, _ = render_view(self.rig[ci], s.frames[frame], frame_rng(self.seed, frame, ci),
                             s.optics, s.sensor, s.extras)
        return img

    def iter_frames(self, cameras=None) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """Yield ``(frame, {camera: image})`` in frame order."""
        names = list(self.cameras if cameras is None else cameras)
        for f in self.frames:
            yield f, {c: self.image(c, f) for c in names}

    def iter_camera(self, camera: str) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame, image)`` of one camera in frame order."""
        for f in self.frames:
            yield f, self.image(camera, f)

    @property
    def truth3d(self) -> pd.DataFrame:
        """3D truth (see :meth:`SceneTake.truth3d`)."""
        return self.scene.truth3d()

    def compute_truth(self, workers: int | None = None) -> pd.DataFrame:
        """Compute :attr:`truth2d` in a pool of ``workers`` processes (default: one per core).

        The same table as the property computes in this process (each view's truth
        comes from its own noise-free render), only sooner on several cores.
        """
        if self._truth2d is None:
            import multiprocessing as mp

            workers = default_workers() if workers is None else int(workers)
            if workers <= 1 or len(self.frames) < 2:
                return self.truth2d
            ctx = mp.get_context("spawn")  # no fork: OpenCV's thread pool does not survive one
            with ctx.Pool(min(workers, len(self.frames)), initializer=_init_worker,
                          initargs=(self.scene, self.seed)) as pool:
                parts = pool.map(_truth_of_frame, self.frames,
                                 chunksize=max(1, len(self.frames) // (4 * workers)))
            self._truth2d = _concat_truth(parts)
        return self._truth2d

    @property
    def truth2d(self) -> pd.DataFrame:
        """2D truth of every view (noise-free renders; computed once, then cached)."""
        if self._truth2d is None:
            from datasets.render import render_signal

            rows = []
            s = self.scene
            for f in self.frames:
                for ci, cam in enumerate(self.rig):
                    t = render_signal(cam, s.frames[f], s.optics, s.sensor, s.extras,
                                      frame_rng(self.seed, f, ci)).truth
                    t.insert(0, "camera", cam.name)
                    t.insert(0, "frame", f)
                    rows.append(t)
            self._truth2d = _concat_truth(rows)
        return self._truth2d


def simulated_take(scene_name: str, *, frames: int | None = None, seed: int = 0,
                   **scene_kwargs) -> SimulatedTake:
    """A scene as an in-memory take (arguments as :func:`simulate`, without the folder)."""
    return SimulatedTake(build_scene(scene_name, frames, seed, **scene_kwargs), seed)


class _Sized:
    """An iterator that knows its length (for the progress bar)."""

    def __init__(self, it, n: int) -> None:
        self._it, self._n = it, n

    def __iter__(self):
        return iter(self._it)

    def __len__(self) -> int:
        return self._n


def summarise_truth(truth2d: pd.DataFrame, n_frames: int) -> pd.DataFrame:
    """Per-camera summary of a simulated take's 2D truth.

    Parameters
    ----------
    truth2d : DataFrame
        The take's ``truth2d`` table (columns :data:`~datasets.render.TRUTH2D_COLUMNS`).
    n_frames : int
        Frames in the take.

    Returns
    -------
    DataFrame
        Index ``camera``; columns ``markers_per_image`` (at least partly
        visible), ``radius_px`` (median semi-minor axis), ``peak_dn`` (median),
        ``saturated_pct``, ``occluded_pct`` (partly hidden), ``hidden_pct``
        (wholly hidden), ``spurious_per_image``; percentages of the markers
        whose silhouette reaches into the image.
    """
    mk = truth2d[truth2d["kind"] == "marker"]
    sp = truth2d[truth2d["kind"] == "spurious"]
    g = mk.groupby("camera", sort=False)
    out = pd.DataFrame({
        "markers_per_image": g["visible_fraction"].apply(lambda v: (v > 0).sum()) / n_frames,
        "radius_px": g["semi_minor_px"].median(),
        "peak_dn": g["peak_dn"].median(),
        "saturated_pct": 100 * g["saturated"].mean(),
        "occluded_pct": 100 * g["occluded"].mean(),
        "hidden_pct": 100 * g["visible_fraction"].apply(lambda v: (v == 0).mean()),
    })
    out["spurious_per_image"] = sp.groupby("camera").size().reindex(out.index).fillna(0) / n_frames
    return out
