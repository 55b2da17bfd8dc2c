"""The moving take: a real walking subject with body-segment occluders, plus rigid clusters.

The motion is a real recording (``data/Qualisys.c3d``, 55 skin markers, 200 Hz,
see ``data/README.md``). Each body segment becomes an opaque occluder whose axis
follows joint centres estimated from the markers (hip by Harrington's
regression, knee, ankle, elbow and wrist as epicondyle / malleolus / styloid
midpoints, shoulder below the acromion, head behind the headband). Markers sit
on the skin, so every occluder keeps at least ``marker radius + 2 mm`` from
every marker centre in every frame: each segment's radius is the anatomical
default or the largest radius the whole take allows, whichever is smaller,
with the cylinder ends trimmed back from the joints where that gives more
silhouette. World frame: metres, z up, the walk along +x, centred on the
studio's origin.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from datasets.geometry import CylinderOccluder, SceneFrame, SphereOccluder
from mocap.motion_files import read_c3d
from mocap.trajectories import MarkerDataError, Trajectories, check_rate

__all__ = [
    "MarkerDataError",
    "SegmentTrack",
    "WalkingScene",
    "body_segments",
    "load_c3d_markers",
    "resample",
    "rigid_clusters",
    "walking_scene",
]

log = logging.getLogger(__name__)

DEFAULT_C3D = Path(__file__).parent / "data" / "Qualisys.c3d"
SKIN_MARGIN_M = 0.002  # free gap between a marker's surface-to-be and an occluder
VOLUME = ((-1.5, 1.5), (-1.5, 1.5), (0.3, 2.0))  # capture volume for clusters, m
_TRIMS = np.round(np.arange(0.0, 0.41, 0.05), 2)  # candidate end trims, fraction of length
_MIN_RADIUS_M = 0.015  # a segment allowed less than this is left out

# (name, proximal joint, distal joint, anatomical radius m); "sphere" has no distal joint.
_SEGMENTS = (
    ("torso_C", "torso_bottom_C", "torso_top_C", 0.10),  # midline: no slit between L and R
    ("torso_L", "torso_bottom_L", "torso_top_L", 0.10),
    ("torso_R", "torso_bottom_R", "torso_top_R", 0.10),
    ("neck", "neck_base", "head", 0.05),
    ("head", "head", None, 0.09),
    *((f"{s}_{seg}", f"{s}_{a}", f"{s}_{b}", r) for s in "LR" for seg, a, b, r in (
        ("upper_arm", "shoulder", "elbow", 0.045),
        ("forearm", "elbow", "wrist", 0.035),
        ("thigh", "hip", "knee", 0.075),
        ("shank", "knee", "ankle", 0.05),
        ("foot", "ankle", "toe", 0.035),
    )),
)


@dataclass(frozen=True, eq=False)
class SegmentTrack:
    """One body segment as an occluder over a take.

    Parameters
    ----------
    name : str
        E.g. ``"L_thigh"``; ``kind`` is ``"cylinder"`` or ``"sphere"``.
    p0, p1 : (n_frames, 3) float
        End-cap centres of the cylinder (for a sphere both are the centre),
        metres; NaN in frames where the segment cannot be placed.
    radius_m : float
    trims : (float, float)
        Fractions of the joint-to-joint length cut off the proximal and distal ends.
    """

    name: str
    kind: str
    p0: np.ndarray
    p1: np.ndarray
    radius_m: float
    trims: tuple[float, float] = (0.0, 0.0)

    def occluder(self, frame: int) -> CylinderOccluder | SphereOccluder | None:
        """Return the occluder of frame ``frame``, or None where its ends are unknown."""
        p0, p1 = self.p0[frame], self.p1[frame]
        if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(p1))):
            return None
        if self.kind == "sphere":
            return SphereOccluder(p0, self.radius_m)
        return CylinderOccluder(p0, p1, self.radius_m)


@dataclass(frozen=True, eq=False)
class WalkingScene:
    """A moving take ready to render.

    Parameters
    ----------
    frames : tuple of SceneFrame
        One per frame; markers in the order of ``labels``, ``marker_ids`` 0..n-1.
    labels : tuple of str
        Walker markers (the C3D labels) then cluster markers (``"C0_M0"``, ...).
    rate_hz : float
    params : dict
        JSON-serialisable record of everything used to build the scene.
    """

    frames: tuple[SceneFrame, ...]
    labels: tuple[str, ...]
    rate_hz: float
    params: dict

    @property
    def positions(self) -> np.ndarray:
        """(n_frames, n_markers, 3) float, metres: all marker centres of the take."""
        return np.stack([f.positions for f in self.frames])


def _rate(rate_hz: float, name: str) -> float:
    return check_rate(rate_hz, MarkerDataError, name)


def load_c3d_markers(path: str | Path | None = None) -> Trajectories:
    """Read the 3D marker trajectories of a C3D file, in metres (default: the bundled walk).

    :func:`mocap.motion_files.read_c3d` with the bundled file as default.

    Parameters
    ----------
    path : path-like, optional
        The C3D file; default the bundled walking take ``data/Qualisys.c3d``.

    Returns
    -------
    Trajectories
        Positions (n_frames, n_markers, 3) in metres, axes as stored in the
        file (z up for the bundled file); NaN where a point is missing
        (negative residual); the file's labels, rate and residuals.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    MarkerDataError
        If the file is not a readable C3D file or its point units are unknown
        (a :class:`mocap.motion_files.ExportError`).

    Examples
    --------
    >>> traj = load_c3d_markers()
    >>> traj.positions.shape, traj.rate_hz
    ((340, 55, 3), 200.0)
    """
    return read_c3d(DEFAULT_C3D if path is None else path)


def resample(traj: Trajectories, rate_hz: float) -> Trajectories:
    """Resample trajectories to a new frame rate by cubic-spline interpolation.

    New frame ``k`` is at ``k / rate_hz`` seconds, up to the last original
    frame's time. Each marker is interpolated over each run of consecutive
    valid frames separately (not-a-knot cubic spline in time, per
    coordinate), so gaps stay NaN: a new time inside a gap gets NaN. A run of
    a single frame is kept only at a new time equal to it.

    Parameters
    ----------
    traj : Trajectories
    rate_hz : float
        New frame rate, Hz.

    Returns
    -------
    Trajectories
        Positions (n_new, n_markers, 3), metres, ``n_new = floor(T * rate_hz) + 1``
        for a recording of duration ``T = (n_frames - 1) / traj.rate_hz``.

    Raises
    ------
    MarkerDataError
        If ``rate_hz`` is not positive.
    """
    rate = _rate(rate_hz, "rate_hz")
    t_old = np.arange(traj.n_frames) / traj.rate_hz
    n_new = int(np.floor(t_old[-1] * rate + 1e-9)) + 1 if traj.n_frames else 0
    t_new = np.arange(n_new) / rate
    out = np.full((n_new, len(traj.labels), 3), np.nan)
    valid = np.all(np.isfinite(traj.positions), axis=2)  # (n_frames, n_markers)
    full = np.flatnonzero(valid.all(axis=0))
    if traj.n_frames >= 2 and len(full):
        spline = CubicSpline(t_old, traj.positions[:, full], axis=0)
        out[:, full] = spline(t_new)
    for m in np.flatnonzero(~valid.all(axis=0)):
        edges = np.diff(np.concatenate([[0], valid[:, m].astype(np.int8), [0]]))
        for start, stop in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1),
                               strict=True):
            inside = (t_new >= t_old[start] - 1e-9) & (t_new <= t_old[stop - 1] + 1e-9)
            if stop - start == 1:
                out[inside, m] = traj.positions[start, m]
            elif inside.any():
                out[inside, m] = CubicSpline(t_old[start:stop], traj.positions[start:stop, m],
                                             axis=0)(t_new[inside])
    return Trajectories(traj.labels, out, rate, source=f"{traj.source} @ {rate:g} Hz")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _joint_centres(traj: Trajectories) -> dict[str, np.ndarray]:
    """Joint and segment-end centres (name -> (n_frames, 3) m) from the marker set."""
    m = traj.marker
    mid = lambda a, b: 0.5 * (m(a) + m(b))  # noqa: E731
    asis, psis = mid("L_IAS", "R_IAS"), mid("L_IPS", "R_IPS")
    pelvis = 0.5 * (asis + psis)
    left = _unit(m("L_IAS") - m("R_IAS"))
    fwd = _unit(asis - psis - np.sum((asis - psis) * left, -1, keepdims=True) * left)
    up = np.cross(fwd, left)
    width = np.nanmean(np.linalg.norm(m("L_IAS") - m("R_IAS"), axis=-1))
    depth = np.nanmean(np.linalg.norm(asis - psis, axis=-1))
    thorax_top = mid("SNJ", "CV7")
    thorax_up = _unit(thorax_top - pelvis)
    shoulder_left = _unit(m("L_SAJ") - m("R_SAJ"))
    shoulder_width = np.nanmean(np.linalg.norm(m("L_SAJ") - m("R_SAJ"), axis=-1))
    front, back = mid("L_HDF", "R_HDF"), mid("L_HDB", "R_HDB")
    j = {"neck_base": thorax_top, "torso_bottom_C": pelvis - 0.04 * up, "torso_top_C": thorax_top,
         # The headband's back markers sit at the temples: the skull centre is behind and below.
         "head": back + 0.6 * (back - front) - 0.03 * thorax_up}
    for s, sign in (("L", 1.0), ("R", -1.0)):
        # Harrington et al. (2007), J. Biomech. 40:595, pelvis width/depth regression (m).
        j[f"{s}_hip"] = (asis + (-0.24 * depth - 0.0099) * fwd + (-0.30 * width - 0.0109) * up
                         + sign * (0.33 * width + 0.0073) * left)
        j[f"{s}_knee"] = mid(f"{s}_FLE", f"{s}_FME")
        j[f"{s}_ankle"] = mid(f"{s}_FAL", f"{s}_TAM")
        j[f"{s}_toe"] = mid(f"{s}_FM1", f"{s}_FM5")
        j[f"{s}_shoulder"] = m(f"{s}_SAJ") - 0.06 * thorax_up
        j[f"{s}_elbow"] = mid(f"{s}_HLE", f"{s}_HME")
        j[f"{s}_wrist"] = mid(f"{s}_RSP", f"{s}_UHE")
        j[f"torso_bottom_{s}"] = pelvis - 0.04 * up + sign * 0.33 * width * left
        j[f"torso_top_{s}"] = thorax_top + sign * 0.25 * shoulder_width * shoulder_left
    return j


def _fit_cylinder(P, D, points, default_r, clearance):
    """Best (radius, trim0, trim1) for a segment from P to D (F, 3) clear of ``points``."""
    axis = D - P
    length2 = np.sum(axis * axis, -1)[:, None]  # (F, 1)
    rel = points - P[:, None]
    u = np.einsum("fmk,fk->fm", rel, axis) / length2  # axial coordinate, 0 at P, 1 at D
    perp2 = np.maximum(np.sum(rel * rel, -1) - u * u * length2, 0.0)
    a0, a1 = _TRIMS[:, None], _TRIMS[None, :]
    lo, hi = a0[..., None, None], 1 - a1[..., None, None]  # (T, T, 1, 1)
    du = u - np.clip(u, lo, hi)  # (T, T, F, M): axial distance beyond the trimmed ends
    limit = np.sqrt(np.nanmin(perp2 + du * du * length2, axis=(2, 3))) - clearance
    radius = np.minimum(default_r, np.floor(limit * 2000) / 2000)  # round down to 0.5 mm
    score = np.where((a0 + a1 <= 0.6 + 1e-9) & (radius > 0), radius * (1 - a0 - a1), 0.0)
    i, k = np.unravel_index(np.argmax(score), score.shape)  # first best: least trimmed
    if score[i, k] <= 0:
        return 0.0, 0.0, 0.0
    return float(radius[i, k]), float(_TRIMS[i]), float(_TRIMS[k])


def body_segments(traj: Trajectories, marker_radius_m: float = 0.007,
                  margin_m: float = SKIN_MARGIN_M) -> tuple[SegmentTrack, ...]:
    """Body segments of the walker as occluders clear of every marker.

    Each segment's radius is ``min(anatomical default, limit)``, where the
    limit is the smallest distance over the whole take from any marker centre
    to the segment's axis (a capsule distance, which bounds the distance to
    the flat-capped cylinder from below) minus ``marker_radius_m + margin_m``,
    rounded down to 0.5 mm. The two ends are trimmed back from the joint
    centres by the fractions (0 to 0.4 in steps of 0.05) that maximise
    radius times length. A segment allowed less than 15 mm is left out.

    Parameters
    ----------
    traj : Trajectories
        A take with the 55-marker set of the bundled file (labels as there).
    marker_radius_m : float
        Radius of the marker spheres, metres.
    margin_m : float
        Extra gap between a marker surface and any occluder, metres.

    Returns
    -------
    tuple of SegmentTrack

    Raises
    ------
    MarkerDataError
        If a marker the segments need is missing from ``traj``.
    """
    clearance = float(marker_radius_m) + float(margin_m)
    joints = _joint_centres(traj)
    tracks = []
    for name, prox, dist, default_r in _SEGMENTS:
        if dist is None:
            c = joints[prox]
            limit = np.nanmin(np.linalg.norm(traj.positions - c[:, None], axis=-1)) - clearance
            r, trims, p0, p1 = min(default_r, np.floor(limit * 2000) / 2000), (0.0, 0.0), c, c
            kind = "sphere"
        else:
            P, D = joints[prox], joints[dist]
            r, a0, a1 = _fit_cylinder(P, D, traj.positions, default_r, clearance)
            trims, p0, p1, kind = (a0, a1), P + a0 * (D - P), D - a1 * (D - P), "cylinder"
        if r < _MIN_RADIUS_M:
            log.debug("segment %s left out: only %.1f mm allowed", name, 1e3 * r)
            continue
        for a in (p0, p1):
            a.setflags(write=False)
        tracks.append(SegmentTrack(name, kind, p0, p1, float(r), trims))
    return tuple(tracks)


def _cluster_shape(rng: np.random.Generator) -> np.ndarray:
    """(4, 3) m: a non-coplanar tetrahedron, edges 5-15 cm, all differing by >= 5 mm."""
    for _ in range(10_000):
        pts = rng.uniform(-0.07, 0.07, size=(4, 3))
        d = np.array([np.linalg.norm(pts[a] - pts[b]) for a, b in combinations(range(4), 2)])
        if d.min() < 0.05 or d.max() > 0.15 or np.diff(np.sort(d)).min() < 0.005:
            continue
        volume = abs(np.linalg.det(pts[1:] - pts[0])) / 6
        faces = [np.linalg.norm(np.cross(pts[b] - pts[a], pts[c] - pts[a])) / 2
                 for a, b, c in combinations(range(4), 3)]
        if 3 * volume / max(faces) >= 0.02:  # every vertex >= 2 cm off the opposite face
            return pts - pts.mean(axis=0)
    raise RuntimeError("could not draw a cluster shape")  # pragma: no cover


def _smooth(rng: np.random.Generator, t: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(len(t), *shape) sums of 3 sinusoids (0.1-0.4 Hz), each channel scaled into [-1, 1]."""
    amp = rng.uniform(0.3, 1.0, size=(3, *shape))
    freq = rng.uniform(0.1, 0.4, size=(3, *shape))
    phase = rng.uniform(0, 2 * np.pi, size=(3, *shape))
    tt = t.reshape(-1, *([1] * (len(shape) + 1)))
    return np.sum(amp * np.sin(2 * np.pi * freq * tt + phase), axis=1) / amp.sum(axis=0)


def rigid_clusters(n_frames: int, rate_hz: float, seed: int, n_clusters: int = 3, *,
                   keep_out_y_m: float = 0.6, marker_radius_m: float = 0.007,
                   gap_m: float = 0.03) -> Trajectories:
    """Rigid 4-marker clusters on smooth random paths beside the walkway.

    Each cluster is a random non-coplanar tetrahedron (edges 5-15 cm, all
    distinct by at least 5 mm) that translates along a sum of three
    sinusoids per axis and rotates by a rotation vector that is itself a sum
    of sinusoids. Cluster ``i`` keeps to its own box: side ``+y`` for even
    ``i``, ``-y`` for odd, ``|y| >= keep_out_y_m`` (the walkway stays free),
    the x range split between the clusters of a side, ``0.3 < z < 2.0``; the
    boxes are ``gap_m`` apart, so clusters never touch one another, and every
    marker sphere stays inside ``|x|, |y| < 1.5 m``.

    Parameters
    ----------
    n_frames, n_clusters : int
    rate_hz : float
    seed : int
        Seed of the numpy Generator; the first frames do not depend on ``n_frames``.
    keep_out_y_m, marker_radius_m, gap_m : float
        Walkway half-width, marker radius, least gap between two boxes; metres.

    Returns
    -------
    Trajectories
        Labels ``"C{i}_M{j}"``, positions (n_frames, 4 * n_clusters, 3), metres.

    Raises
    ------
    MarkerDataError
        If the counts are negative or the boxes do not fit in the volume.
    """
    if int(n_frames) < 0 or int(n_clusters) < 0:
        raise MarkerDataError(f"n_frames, n_clusters must be >= 0, got {n_frames}, {n_clusters}")
    rng = np.random.default_rng(seed)
    t = np.arange(int(n_frames)) / _rate(rate_hz, "rate_hz")
    n_slots = max(1, -(-int(n_clusters) // 2))
    (x_lo, x_hi), (_, y_hi), (z_lo, z_hi) = VOLUME
    slot_w = (x_hi - x_lo) / n_slots
    positions, labels = [], []
    for i in range(int(n_clusters)):
        local = _cluster_shape(rng)
        reach = np.linalg.norm(local, axis=1).max() + marker_radius_m + 0.005
        lo = np.array([x_lo + (i // 2) * slot_w + gap_m / 2, keep_out_y_m, z_lo]) + reach
        hi = np.array([x_lo + (i // 2 + 1) * slot_w - gap_m / 2, y_hi, z_hi]) - reach
        if np.any(hi <= lo):
            raise MarkerDataError(f"{n_clusters} clusters beside a walkway of half-width "
                                  f"{keep_out_y_m} m do not fit in the capture volume")
        centre = 0.5 * (lo + hi) + 0.5 * (hi - lo) * _smooth(rng, t, (3,))
        centre[:, 1] *= 1.0 if i % 2 == 0 else -1.0
        rotvec = rng.normal(0.0, 0.8, size=3) + 1.2 * _smooth(rng, t, (3,))
        rot = Rotation.from_rotvec(rotvec).as_matrix() if len(t) else np.zeros((0, 3, 3))
        positions.append(centre[:, None] + np.einsum("fij,mj->fmi", rot, local))
        labels += [f"C{i}_M{j}" for j in range(4)]
    pos = np.concatenate(positions, axis=1) if positions else np.zeros((len(t), 0, 3))
    return Trajectories(tuple(labels), pos, rate_hz, source=f"rigid_clusters(seed={seed})")


def _ping_pong(n_frames: int, n_rec: int) -> np.ndarray:
    """Frame indices 0..n_rec-1, back to 0, forward again, ... (n_frames of them)."""
    if n_rec == 1:
        return np.zeros(n_frames, dtype=int)
    k = np.arange(n_frames) % (2 * (n_rec - 1))
    return np.where(k < n_rec, k, 2 * (n_rec - 1) - k)


def walking_scene(n_frames: int | None = None, rate_hz: float = 120.0, seed: int = 0,
                  marker_radius_m: float = 0.007, with_clusters: bool = True,
                  segments: bool = True) -> WalkingScene:
    """Build the moving take: the real walker with body occluders, plus rigid clusters.

    The bundled recording is resampled to ``rate_hz`` and shifted so that the
    mean pelvis position (centre of the four pelvis markers) over the take is
    at x = y = 0 (heights kept; the walk runs along +x). When ``n_frames``
    exceeds the recording (340 frames at 200 Hz, 1.7 s), the walk plays
    back and forth (ping-pong: forward, then backward, ...); the clusters
    move on for all ``n_frames``.

    Parameters
    ----------
    n_frames : int, optional
        Number of frames; default the whole recording at ``rate_hz``.
    rate_hz : float
        Frame rate, Hz.
    seed : int
        Seed of the clusters' shapes and paths (the walk is fixed).
    marker_radius_m : float
        Radius of every marker sphere, metres.
    with_clusters : bool
        Add three rigid 4-marker clusters beside the walkway.
    segments : bool
        Give each frame the walker's body-segment occluders.

    Returns
    -------
    WalkingScene

    Raises
    ------
    MarkerDataError
        If ``n_frames`` or ``rate_hz`` is not positive.

    Examples
    --------
    >>> scene = walking_scene(n_frames=10)
    >>> len(scene.frames), scene.frames[0].n_markers
    (10, 67)
    """
    radius = float(marker_radius_m)
    if not (np.isfinite(radius) and radius > 0):
        raise MarkerDataError(f"marker_radius_m must be positive, got {marker_radius_m!r}")
    rate = _rate(rate_hz, "rate_hz")
    raw = load_c3d_markers()
    rec = raw if rate == raw.rate_hz else resample(raw, rate)
    pelvis = np.mean([rec.marker(s) for s in ("L_IAS", "R_IAS", "L_IPS", "R_IPS")], axis=0)
    offset = np.array([*np.nanmean(pelvis, axis=0)[:2], 0.0])
    walker = Trajectories(rec.labels, rec.positions - offset, rate, source=rec.source)
    n = rec.n_frames if n_frames is None else int(n_frames)
    if n < 1:
        raise MarkerDataError(f"n_frames must be >= 1, got {n_frames!r}")
    index = _ping_pong(n, rec.n_frames)
    tracks = body_segments(walker, radius) if segments else ()
    # The walkway the clusters avoid: everything the walker occupies, plus clearance.
    reach = [np.nanmax(np.abs(walker.positions[..., 1])) + radius]
    reach += [np.nanmax(np.abs(np.r_[s.p0[:, 1], s.p1[:, 1]])) + s.radius_m for s in tracks]
    keep_out = float(max(reach)) + radius + SKIN_MARGIN_M + 0.01
    labels = walker.labels
    cluster_pos = np.zeros((n, 0, 3))
    if with_clusters:
        clusters = rigid_clusters(n, rate, seed, keep_out_y_m=keep_out, marker_radius_m=radius)
        labels, cluster_pos = labels + clusters.labels, clusters.positions
    ids = np.arange(len(labels))
    frames = []
    for k, i in enumerate(index):
        occ = tuple(o for o in (s.occluder(i) for s in tracks) if o is not None)
        frames.append(SceneFrame(np.concatenate([walker.positions[i], cluster_pos[k]]), radius,
                                 occluders=occ, marker_ids=ids, labels=labels))
    params = {
        "source": DEFAULT_C3D.name, "recording_frames": rec.n_frames, "n_frames": n,
        "rate_hz": rate, "seed": int(seed), "marker_radius_m": radius,
        "with_clusters": bool(with_clusters), "segments": bool(segments),
        "loop": "ping-pong", "walk_offset_m": [float(v) for v in offset],
        "clearance_m": radius + SKIN_MARGIN_M, "cluster_keep_out_y_m": keep_out,
        "segment_list": [{"name": s.name, "kind": s.kind, "radius_m": s.radius_m,
                          "trims": list(s.trims)} for s in tracks],
    }
    return WalkingScene(tuple(frames), labels, rate, params)
