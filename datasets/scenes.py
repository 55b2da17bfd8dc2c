"""Scenes of the simulated studio, deterministic from a seed.

1. ``study``: the study's cross-ratio protocol, four sets of images of a 1 m
   bar with four equally spaced markers, one camera.
2. ``bar``: the same bar at many poses in the default 8-camera studio.
3. ``calibration``: a wand waved through the volume at 120 Hz, then an
   L-frame laid on the floor.
4. ``walk``: a walking figure driven by a real C3D recording, body segments
   hiding markers, plus rigid marker clusters (see :mod:`datasets.walking`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from calib import Rig
from datasets.errors import SceneError
from datasets.geometry import SceneFrame
from datasets.render import Extras, Optics
from datasets.rigs import STUDY_CAMERA_HEIGHT_M, default_studio, study_rig
from datasets.sensor import Sensor
from mocap.markers import BAR_OFFSETS_M, L_FRAME_BASE_M, L_FRAME_M, THREE_WAND_OFFSETS_M

__all__ = [
    "BAR_OFFSETS_M",
    "L_FRAME_BASE_M",
    "L_FRAME_M",
    "SCENES",
    "THREE_WAND_OFFSETS_M",
    "SceneTake",
    "bar_scene",
    "calibration_scene",
    "make_scene",
    "study_scene",
    "walk_scene",
]

# The marker objects' geometry is the base layer's (mocap.markers); the names stay importable
# from here for the simulator's users.


@dataclass(frozen=True, eq=False)
class SceneTake:
    """A scene ready to render: rig, per-frame content, and rendering settings.

    Attributes
    ----------
    name : str
        Scene name (``study``, ``bar``, ``calibration``, ``walk``).
    rig : Rig
    frames : tuple of SceneFrame
    fps : float
        Frame rate, Hz.
    labels : tuple of str
        Label of each marker id.
    segments : dict of str to (int, int)
        Named frame ranges ``[start, stop)`` (study sets, wand / L-frame, ...).
    params : dict
        JSON-serialisable description of how the scene was made.
    optics, sensor, extras
        Rendering settings for this scene.
    """

    name: str
    rig: Rig
    frames: tuple[SceneFrame, ...]
    fps: float
    labels: tuple[str, ...]
    segments: dict[str, tuple[int, int]]
    params: dict = field(default_factory=dict)
    optics: Optics = Optics()
    sensor: Sensor = Sensor()
    extras: Extras | None = None

    def truth3d(self) -> pd.DataFrame:
        """3D ground truth: one row per present marker per frame.

        Columns: ``frame``, ``marker``, ``label``, ``x``, ``y``, ``z`` (m),
        ``radius_m``, ``taped``, ``segment``.
        """
        counts = [fr.n_markers for fr in self.frames]
        pos = np.concatenate([fr.positions for fr in self.frames])
        frame = np.repeat(np.arange(len(self.frames), dtype=np.int64), counts)
        ids = np.concatenate([fr.marker_ids for fr in self.frames])
        seg = np.full(len(self.frames), "", dtype=object)
        for name, (a, b) in self.segments.items():
            seg[a:b] = name
        ok = np.all(np.isfinite(pos), axis=1)
        labels = np.asarray(self.labels, dtype=object)
        return pd.DataFrame({
            "frame": frame[ok], "marker": ids[ok], "label": labels[ids[ok]],
            "x": pos[ok, 0], "y": pos[ok, 1], "z": pos[ok, 2],
            "radius_m": np.concatenate([fr.radius_m for fr in self.frames])[ok],
            "taped": np.concatenate([fr.taped for fr in self.frames])[ok],
            "segment": seg[frame[ok]],
        })


# ---------------------------------------------------------------------- helpers
def _random_unit(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    v = rng.standard_normal((n or 1, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v if n is not None else v[0]


def _bar_frame(center: np.ndarray, direction: np.ndarray, offsets, radius_m: float,
               tape_inner: bool, ids=None) -> SceneFrame:
    """Markers along a bar; optionally tape the inner halves of the two centre markers."""
    off = np.asarray(offsets) - 0.5 * (offsets[0] + offsets[-1])
    pos = center + off[:, None] * direction
    axis = np.zeros_like(pos)
    if tape_inner:
        axis[1] = direction  # marker 1 lies before the centre: its inner side faces +direction
        axis[2] = -direction
    return SceneFrame(positions=pos, radius_m=radius_m, tape_axis=axis, tape_cos=0.0,
                      marker_ids=ids)


def _wand_tour(rng: np.random.Generator, n_frames: int, fps: float, speed_mps: float,
               radius_m: float = 1.4, z_range=(0.35, 2.0)):
    """A wand's path: a smooth tour through random waypoints of the capture volume.

    The centre visits waypoints drawn uniformly in a cylinder at about
    ``speed_mps``; the wand's direction turns smoothly between random
    directions at about 90 degrees a second. Returns centres (n, 3) m and
    unit directions (n, 3).
    """
    from scipy.interpolate import CubicSpline

    duration = n_frames / fps
    n_way = int(np.ceil(duration * speed_mps / 1.0)) + 4
    rho = radius_m * np.sqrt(rng.uniform(0, 1, n_way))
    phi = rng.uniform(0, 2 * np.pi, n_way)
    way = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(*z_range, n_way)])
    t_way = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(way, axis=0), axis=1))])
    t_way /= speed_mps
    t = np.arange(n_frames) / fps
    centre = CubicSpline(t_way, way, bc_type="natural")(t)
    # Keep the spline's overshoot inside the volume.
    r = np.hypot(centre[:, 0], centre[:, 1])
    scale = np.minimum(1.0, (radius_m + 0.1) / np.maximum(r, 1e-9))
    centre[:, :2] *= scale[:, None]
    centre[:, 2] = np.clip(centre[:, 2], z_range[0] - 0.05, z_range[1] + 0.1)
    n_dir = int(np.ceil(duration / 1.0)) + 2
    dirs = _random_unit(rng, n_dir)
    for k in range(1, n_dir):  # consecutive key directions within 90 degrees
        if dirs[k] @ dirs[k - 1] < 0:
            dirs[k] = -dirs[k]
    direc = CubicSpline(np.arange(n_dir) * 1.0, dirs)(t)
    direc /= np.linalg.norm(direc, axis=1, keepdims=True)
    return centre, direc


# ---------------------------------------------------------------------- scenes
def study_scene(n_images: int = 60, seed: int = 0, marker_diameter_m: float = 0.025,
                distances_m=(3.0, 6.0), min_angle_to_axis_deg: float = 40.0) -> SceneTake:
    """The study's protocol: 4 sets (3 m, 6 m; bare, taped) of ``n_images`` images.

    The bar's centre sits on the optical axis at the camera's height; each
    image turns the bar to a random direction at least
    ``min_angle_to_axis_deg`` away from the line of sight (so the four markers
    stay apart). In the taped sets the two centre markers are taped over the
    hemisphere facing the bar's centre. The study does not say which half it
    taped; this is the natural way to wrap a marker on a bar, and it moves
    both visible centres outward.

    The sensor saturates a head-on marker's centre at 3 m (the study saw
    saturation at 3 m) but not at 6 m.
    """
    rng = np.random.default_rng(seed)
    rig = study_rig()
    r = marker_diameter_m / 2
    frames, segments = [], {}
    cos_max = np.cos(np.radians(min_angle_to_axis_deg))
    for d in distances_m:
        for taped in (False, True):
            name = f"{d:g}m" + ("_taped" if taped else "")
            start = len(frames)
            for _ in range(n_images):
                while True:
                    u = _random_unit(rng)
                    if abs(u[0]) <= cos_max:
                        break
                frames.append(_bar_frame(np.array([d, 0.0, STUDY_CAMERA_HEIGHT_M]), u,
                                         BAR_OFFSETS_M, r, taped))
            segments[name] = (start, len(frames))
    # A 1999 CCD camera digitised by a frame grabber: noisier than a modern sensor.
    sensor = Sensor(bit_depth=8, read_noise_e=40.0, background_e=50.0,
                    marker_peak_e=13_000.0, reference_distance_m=3.0)
    return SceneTake(
        name="study", rig=rig, frames=tuple(frames), fps=1.0,
        labels=("bar0", "bar1", "bar2", "bar3"), segments=segments,
        params={"n_images": n_images, "seed": seed, "marker_diameter_m": marker_diameter_m,
                "distances_m": list(distances_m), "min_angle_to_axis_deg": min_angle_to_axis_deg,
                "tape": "hemisphere of markers 1 and 2 facing the bar centre"},
        optics=Optics(psf_sigma_px=0.6), sensor=sensor)


def bar_scene(n_frames: int = 100, seed: int = 0, marker_diameter_m: float = 0.025) -> SceneTake:
    """The bar at random poses in the default studio: ``n_frames`` bare, then ``n_frames`` taped.

    The bar's centre is uniform within 1 m of the vertical axis, 0.6 to 1.8 m
    high, its direction uniform on the sphere. Segments ``bare`` and
    ``taped`` (the two centre markers taped over the hemisphere facing the
    bar's centre, as in :func:`study_scene`).
    """
    rng = np.random.default_rng(seed)
    frames = []
    for taped in (False, True):
        for _ in range(n_frames):
            rho, phi = np.sqrt(rng.uniform(0, 1)), rng.uniform(0, 2 * np.pi)
            c = np.array([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.6, 1.8)])
            frames.append(_bar_frame(c, _random_unit(rng), BAR_OFFSETS_M,
                                     marker_diameter_m / 2, taped))
    return SceneTake(
        name="bar", rig=default_studio(), frames=tuple(frames), fps=120.0,
        labels=("bar0", "bar1", "bar2", "bar3"),
        segments={"bare": (0, n_frames), "taped": (n_frames, 2 * n_frames)},
        params={"n_frames": n_frames, "seed": seed, "marker_diameter_m": marker_diameter_m},
        extras=Extras(spurious_per_view=0.5, clutter_patches=3, seed=seed))


def calibration_scene(n_frames: int = 2000, seed: int = 0, wand: str = "bar",
                      n_lframe_frames: int = 10, fps: float = 120.0,
                      marker_diameter_m: float = 0.025, speed_mps: float = 1.2) -> SceneTake:
    """A calibration take: wand waved through the volume, then the L-frame on the floor.

    Parameters
    ----------
    n_frames : int
        Wand frames.
    wand : {"bar", "three"}
        The 4-marker bar (offsets :data:`BAR_OFFSETS_M`) or the 3-marker wand
        (:data:`THREE_WAND_OFFSETS_M`).
    speed_mps : float
        Mean speed of the wand's centre, m/s.
    n_lframe_frames : int
        Static frames of the L-frame (:data:`L_FRAME_M`) after the wand, which
        has left the volume by then.
    """
    if wand not in ("bar", "three"):
        raise SceneError(f"wand must be 'bar' or 'three', got {wand!r}")
    if n_frames < 1:
        raise SceneError(f"n_frames must be positive, got {n_frames}")
    rng = np.random.default_rng(seed)
    offsets = BAR_OFFSETS_M if wand == "bar" else THREE_WAND_OFFSETS_M
    n_w = len(offsets)
    n_l = len(L_FRAME_M)
    centre, direc = _wand_tour(rng, n_frames, fps, speed_mps)
    r = marker_diameter_m / 2
    l_pos = np.array([[x, y, L_FRAME_BASE_M + r] for x, y in L_FRAME_M])
    frames = []
    nan_l = np.full((n_l, 3), np.nan)
    for k in range(n_frames):
        wf = _bar_frame(centre[k], direc[k], offsets, r, False)
        frames.append(SceneFrame(positions=np.vstack([wf.positions, nan_l]), radius_m=r))
    nan_w = np.full((n_w, 3), np.nan)
    for _ in range(n_lframe_frames):
        frames.append(SceneFrame(positions=np.vstack([nan_w, l_pos]), radius_m=r))
    labels = tuple(f"wand{i}" for i in range(n_w)) + tuple(f"lframe{i}" for i in range(n_l))
    return SceneTake(
        name="calibration", rig=default_studio(), frames=tuple(frames), fps=fps, labels=labels,
        segments={"wand": (0, n_frames), "lframe": (n_frames, n_frames + n_lframe_frames)},
        params={"n_frames": n_frames, "seed": seed, "wand": wand, "wand_offsets_m": list(offsets),
                "lframe_xy_m": [list(p) for p in L_FRAME_M], "lframe_base_m": L_FRAME_BASE_M,
                "marker_diameter_m": marker_diameter_m, "fps": fps, "speed_mps": speed_mps},
        extras=Extras(spurious_per_view=0.3, clutter_patches=3, seed=seed))


def walk_scene(n_frames: int | None = None, seed: int = 0, fps: float = 120.0) -> SceneTake:
    """A walking figure from a real C3D recording plus rigid clusters, in the studio."""
    from datasets.walking import walking_scene

    ws = walking_scene(n_frames=n_frames, rate_hz=fps, seed=seed)
    return SceneTake(
        name="walk", rig=default_studio(), frames=ws.frames, fps=ws.rate_hz, labels=ws.labels,
        segments={"walk": (0, len(ws.frames))}, params=dict(ws.params, seed=seed),
        extras=Extras(spurious_per_view=0.3, clutter_patches=3, seed=seed))


SCENES = {"study": study_scene, "bar": bar_scene, "calibration": calibration_scene,
          "walk": walk_scene}


def make_scene(name: str, **kwargs) -> SceneTake:
    """Build a scene by name (see :data:`SCENES`) with its keyword arguments."""
    if name not in SCENES:
        raise SceneError(f"unknown scene {name!r}; choose one of {sorted(SCENES)}")
    return SCENES[name](**kwargs)
