"""The simulated rigs: the default 8-camera studio and the study's single camera."""

from __future__ import annotations

import numpy as np

from calib import Camera, Rig

__all__ = ["STUDY_CAMERA_HEIGHT_M", "default_studio", "study_rig"]

STUDY_CAMERA_HEIGHT_M = 1.2


def default_studio(n_cameras: int = 8, radius_m: float = 4.5, height_m: float = 2.6,
                   target=(0.0, 0.0, 1.0), size: tuple[int, int] = (1280, 1024),
                   hfov_deg: float = 56.0, seed: int = 0) -> Rig:
    """The default studio: cameras on a circle, all aimed at one point.

    Each camera gets its own small, fixed departures from the nominal lens
    (focal length within 0.5%, principal point within 4 px, k1 about -0.06,
    k2 about 0.02, tiny tangential terms), as real units of one model do; a
    calibration must find them.

    Parameters
    ----------
    n_cameras : int
        Cameras, evenly spaced in azimuth, the first on the +x axis.
    radius_m, height_m : float
        Circle radius and camera height, metres.
    target : (3,) float
        Aim point of every camera, metres (default 1 m above the floor centre).
    size : (int, int)
        Image ``(width, height)``, px.
    hfov_deg : float
        Nominal horizontal field of view, degrees.
    seed : int
        Seed of the per-camera lens departures (fixed by default).

    Returns
    -------
    Rig
        Cameras named ``cam0`` ... ``cam7``.
    """
    rng = np.random.default_rng(seed)
    w, h = size
    f0 = (w / 2) / np.tan(np.radians(hfov_deg) / 2)
    cams = []
    for i in range(n_cameras):
        a = 2 * np.pi * i / n_cameras
        pos = (radius_m * np.cos(a), radius_m * np.sin(a), height_m)
        f = f0 * (1 + rng.uniform(-0.005, 0.005))
        pp = ((w - 1) / 2 + rng.uniform(-4, 4), (h - 1) / 2 + rng.uniform(-4, 4))
        dist = (-0.06 + rng.uniform(-0.01, 0.01), 0.02 + rng.uniform(-0.005, 0.005),
                rng.uniform(-3e-4, 3e-4), rng.uniform(-3e-4, 3e-4), 0.0)
        cams.append(Camera.look_at(f"cam{i}", size, f, pos, target, dist=dist, principal_point=pp))
    return Rig(tuple(cams), metadata={"source": "datasets.rigs.default_studio", "seed": seed})


def study_rig(height_m: float = STUDY_CAMERA_HEIGHT_M) -> Rig:
    """The study's camera: 768 x 576 px, f = 640 px, no distortion.

    It stands at the origin at ``height_m`` and looks along +x (world z up),
    so a bar on a tripod at the camera's height ``d`` metres away is centred
    on the optical axis at ``(d, 0, height_m)``.
    """
    cam = Camera.look_at("study", (768, 576), 640.0, (0.0, 0.0, height_m), (1.0, 0.0, height_m))
    return Rig((cam,), metadata={"source": "datasets.rigs.study_rig"})
