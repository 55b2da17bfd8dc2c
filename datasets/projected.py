"""Marker trajectories projected into a rig as unlabelled detections: a second, simpler image model.

The renderer (:mod:`datasets.render`) makes images; this module skips them.
It projects known 3D marker positions (a real recording, e.g. the bundled
Qualisys walk) through each camera's full model, drops what a real system
loses (points outside the image, pairs of blobs closer than a merge distance,
random dropouts), adds Gaussian centre noise and stray blobs, and shuffles
the rows: a detections table as :func:`triangulate.reconstruct` takes it, with
the truth kept beside it.

Because no image is rendered, it tests reconstruction and tracking on motion
and marker layouts the renderer never produced, at any noise level, in
milliseconds a frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from calib import Camera, Rig
from datasets.errors import SceneError

__all__ = ["ProjectedTake", "ProjectionNoise", "project_detections", "uneven_studio"]


@dataclass(frozen=True)
class ProjectionNoise:
    """What is lost and added between the markers and the detections.

    Parameters
    ----------
    noise_px : float
        Standard deviation of the centre noise per coordinate, px.
    dropout : float
        Fraction of the visible blobs dropped at random (0-1).
    spurious_per_camera : float
        Mean stray blobs per camera and frame (Poisson), uniform in the image.
    merge_px : float
        Two blobs of one camera closer than this are both dropped (a real
        detector sees one merged blob of neither centre), px; 0: never.
    border_px : float
        Blobs nearer the image border than this are dropped, px.
    seed : int
        Seed of all the randomness.
    """

    noise_px: float = 0.05
    dropout: float = 0.05
    spurious_per_camera: float = 3.0
    merge_px: float = 4.0
    border_px: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("noise_px", "spurious_per_camera", "merge_px", "border_px"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise SceneError(f"ProjectionNoise.{name} must be finite and >= 0, got {v!r}")
        if not 0 <= self.dropout < 1:
            raise SceneError(f"ProjectionNoise.dropout must be in [0, 1), got {self.dropout!r}")


@dataclass(frozen=True, eq=False)
class ProjectedTake:
    """Detections of projected markers, with their truth.

    Attributes
    ----------
    detections : pandas.DataFrame
        ``frame`` (int64), ``camera`` (str), ``x``, ``y`` (float64, distorted
        px), ``blob_id`` (int64, unique), rows in random order.
    marker : (n_rows,) int64
        True marker of each detection row (index into the positions' second
        axis); -1 for a stray blob.
    positions_m : (n_frames, n_markers, 3) float64, m
        The true positions (NaN where a marker is missing).
    observed_px : (n_cams, n_frames * n_markers, 2) float64, px
        The noisy centre of each marker in each camera, NaN where it has no
        blob: the true correspondences (the oracle's input), marker ``m`` of
        frame ``f`` at index ``f * n_markers + m``.
    """

    detections: pd.DataFrame
    marker: np.ndarray
    positions_m: np.ndarray
    observed_px: np.ndarray

    @property
    def n_frames(self) -> int:
        """Frames of the take."""
        return int(self.positions_m.shape[0])

    @property
    def n_markers(self) -> int:
        """Markers of the positions (blobs of a marker share its index)."""
        return int(self.positions_m.shape[1])


def _merged(frame: np.ndarray, px: np.ndarray, merge_px: float) -> np.ndarray:
    """(n,) bool: blobs of one camera with another within ``merge_px`` in the same frame."""
    from scipy.spatial import cKDTree

    if merge_px <= 0 or len(px) < 2:
        return np.zeros(len(px), dtype=bool)
    # Frames far apart in a third coordinate: one tree for all frames.
    key = np.column_stack([px, frame * (10.0 * merge_px + 1e5)])
    pairs = cKDTree(key).query_pairs(merge_px, output_type="ndarray")
    out = np.zeros(len(px), dtype=bool)
    out[pairs.ravel()] = True
    return out


def project_detections(rig: Rig, positions_m: np.ndarray, noise: ProjectionNoise = ProjectionNoise()
                       ) -> ProjectedTake:
    """Project marker positions into every camera as an unlabelled detections table.

    Parameters
    ----------
    rig : Rig
    positions_m : (n_frames, n_markers, 3) float, m
        World positions; NaN rows are missing markers.
    noise : ProjectionNoise

    Returns
    -------
    ProjectedTake

    Raises
    ------
    SceneError
        If ``positions_m`` is not (n_frames, n_markers, 3).

    Examples
    --------
    >>> from datasets.rigs import default_studio
    >>> X = np.array([[[0.0, 0.0, 1.0], [0.3, 0.2, 1.2]]])
    >>> take = project_detections(default_studio(), X, ProjectionNoise(spurious_per_camera=0, dropout=0))
    >>> len(take.detections), int((take.marker >= 0).sum())
    (16, 16)
    """
    P = np.asarray(positions_m, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise SceneError(f"positions_m must be (n_frames, n_markers, 3), got shape {P.shape}")
    F, M = P.shape[:2]
    rng = np.random.default_rng(noise.seed)
    flat = P.reshape(-1, 3)
    n_cams = len(rig)
    observed = np.full((n_cams, F * M, 2), np.nan)
    frames, cams, xs, ys, markers = [], [], [], [], []
    frame_of = np.repeat(np.arange(F), M)
    marker_of = np.tile(np.arange(M), F)
    for ci, cam in enumerate(rig.cameras):
        w, h = cam.size
        px = np.full((F * M, 2), np.nan)
        fin = np.isfinite(flat).all(axis=1)
        if fin.any():
            Xc = flat[fin] @ cam.R.T + cam.t
            ahead = Xc[:, 2] > 0.05
            q = np.full((int(fin.sum()), 2), np.nan)
            q[ahead] = cam.project(flat[fin][ahead])
            px[fin] = q
        b = noise.border_px
        vis = np.isfinite(px).all(axis=1)
        vis[vis] &= (px[vis, 0] >= b - 0.5) & (px[vis, 0] <= w - 0.5 - b) \
            & (px[vis, 1] >= b - 0.5) & (px[vis, 1] <= h - 0.5 - b)
        idx = np.flatnonzero(vis)
        idx = idx[~_merged(frame_of[idx], px[idx], noise.merge_px)]
        idx = idx[rng.random(len(idx)) >= noise.dropout]
        obs = px[idx] + rng.normal(0.0, noise.noise_px, (len(idx), 2)) if noise.noise_px > 0 else px[idx]
        observed[ci, idx] = obs
        n_sp = rng.poisson(noise.spurious_per_camera, F) if noise.spurious_per_camera > 0 \
            else np.zeros(F, dtype=np.int64)
        sp_frame = np.repeat(np.arange(F), n_sp)
        sp = rng.uniform([b, b], [w - 1 - b, h - 1 - b], (len(sp_frame), 2))
        frames += [frame_of[idx], sp_frame]
        cams += [np.full(len(idx) + len(sp_frame), ci)]
        xs += [obs[:, 0], sp[:, 0]]
        ys += [obs[:, 1], sp[:, 1]]
        markers += [marker_of[idx], np.full(len(sp_frame), -1)]
    frame = np.concatenate(frames).astype(np.int64)
    cam_i = np.concatenate(cams)
    x, y, marker = np.concatenate(xs), np.concatenate(ys), np.concatenate(markers).astype(np.int64)
    order = rng.permutation(len(frame))
    det = pd.DataFrame({"frame": frame[order],
                        "camera": np.asarray(rig.names, dtype=object)[cam_i[order]],
                        "x": x[order], "y": y[order],
                        "blob_id": np.arange(len(frame), dtype=np.int64)})
    return ProjectedTake(det, marker[order], P, observed)


def uneven_studio(seed: int = 1) -> Rig:
    """A studio unlike the default: uneven spacing and heights, two image sizes, strong distortion.

    Eight cameras at irregular azimuths around the origin, 3.6-5.4 m away and
    1.9-3.3 m high, aimed at points scattered about 0.9 m above the floor;
    1920 x 1200 and 2048 x 1088 px sensors, horizontal fields of view of
    48-68 degrees, radial distortion k1 from -0.22 to -0.08.

    Parameters
    ----------
    seed : int
        Seed of the layout.

    Returns
    -------
    Rig
        Cameras named ``u0`` ... ``u7``.
    """
    rng = np.random.default_rng(seed)
    az = np.sort(2 * np.pi * (np.arange(8) + rng.uniform(-0.3, 0.3, 8)) / 8)
    cams = []
    for i, a in enumerate(az):
        r, hgt = rng.uniform(3.6, 5.4), rng.uniform(1.9, 3.3)
        size = (1920, 1200) if i % 2 == 0 else (2048, 1088)
        f = (size[0] / 2) / np.tan(np.radians(rng.uniform(48.0, 68.0)) / 2)
        target = (rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(0.7, 1.1))
        pp = ((size[0] - 1) / 2 + rng.uniform(-15, 15), (size[1] - 1) / 2 + rng.uniform(-15, 15))
        dist = (rng.uniform(-0.22, -0.08), rng.uniform(0.02, 0.12), rng.uniform(-1e-3, 1e-3),
                rng.uniform(-1e-3, 1e-3), 0.0)
        cams.append(Camera.look_at(f"u{i}", size, f, (r * np.cos(a), r * np.sin(a), hgt), target,
                                   dist=dist, principal_point=pp))
    return Rig(tuple(cams), metadata={"source": "datasets.projected.uneven_studio", "seed": seed})
