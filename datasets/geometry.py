"""What a simulated studio frame contains: marker spheres, tape, and opaque occluders.

Every occluder answers one question, vectorised over rays: at which distance
along each ray does it first block the light? Rays start at a camera centre
and are given in world coordinates (metres). Occluders are black (they return
no light) and opaque.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from datasets.errors import SceneError

__all__ = [
    "CylinderOccluder",
    "DiscOccluder",
    "Occluder",
    "RectOccluder",
    "SceneFrame",
    "SphereOccluder",
    "segment_distances",
    "sphere_hit_distance",
]

_EPS = 1e-12


class Occluder(Protocol):
    """An opaque black object between cameras and markers."""

    def hit_distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Distance to the first hit along each ray.

        Parameters
        ----------
        origin : (3,) float
            Ray origin (the camera centre), world frame, metres.
        dirs : (M, 3) float
            Unit ray directions, world frame.

        Returns
        -------
        (M,) float
            Distance in metres to the first intersection in front of the
            origin, ``inf`` where the ray misses.
        """
        ...

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Centre (3,) and radius (m) of a sphere enclosing the occluder."""
        ...

    def bounding_capsule(self) -> tuple[np.ndarray, np.ndarray, float]:
        """End points (3,), (3,) and radius (m) of a capsule enclosing the occluder."""
        ...


def _vec(v, name: str, shape=(3,)) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise SceneError(f"{name} must be a finite array of shape {shape}, got {np.shape(v)}")
    a = a.copy()
    a.setflags(write=False)
    return a


def _positive(x: float, name: str) -> float:
    x = float(x)
    if not (x > 0 and np.isfinite(x)):
        raise SceneError(f"{name} must be positive and finite, got {x}")
    return x


def _plane_hit(origin, dirs, point, normal):
    """Ray parameter of the intersection with a plane (inf when parallel or behind)."""
    denom = dirs @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((point - origin) @ normal) / denom
    t[~(np.abs(denom) > _EPS) | ~(t > 0)] = np.inf
    return t


@dataclass(frozen=True)
class RectOccluder:
    """A flat rectangle (a board, a wall panel, a hand held flat).

    Parameters
    ----------
    center : (3,) float, metres.
    half_u, half_v : (3,) float, metres
        Perpendicular half-edge vectors; the rectangle is
        ``center + a * half_u + b * half_v`` for ``|a|, |b| <= 1``.
    """

    center: np.ndarray
    half_u: np.ndarray
    half_v: np.ndarray

    def __post_init__(self) -> None:
        for name in ("center", "half_u", "half_v"):
            object.__setattr__(self, name, _vec(getattr(self, name), name))
        lu, lv = np.linalg.norm(self.half_u), np.linalg.norm(self.half_v)
        if lu == 0 or lv == 0 or abs(self.half_u @ self.half_v) > 1e-9 * lu * lv:
            raise SceneError("RectOccluder: half_u and half_v must be non-zero and perpendicular")

    def hit_distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """See :meth:`Occluder.hit_distance`."""
        normal = np.cross(self.half_u, self.half_v)
        t = _plane_hit(origin, dirs, self.center, normal)
        ok = np.isfinite(t)
        p = origin + dirs[ok] * t[ok, None] - self.center
        a = p @ self.half_u / (self.half_u @ self.half_u)
        b = p @ self.half_v / (self.half_v @ self.half_v)
        inside = (np.abs(a) <= 1) & (np.abs(b) <= 1)
        tt = t[ok]
        tt[~inside] = np.inf
        t[ok] = tt
        return t

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """See :meth:`Occluder.bounding_sphere`."""
        return self.center, float(np.hypot(np.linalg.norm(self.half_u), np.linalg.norm(self.half_v)))

    def bounding_capsule(self) -> tuple[np.ndarray, np.ndarray, float]:
        """See :meth:`Occluder.bounding_capsule`."""
        c, r = self.bounding_sphere()
        return c, c, r


@dataclass(frozen=True)
class DiscOccluder:
    """A flat disc of given radius (a round plate, a lens cap, a palm)."""

    center: np.ndarray
    normal: np.ndarray
    radius_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec(self.center, "center"))
        n = _vec(self.normal, "normal")
        if np.linalg.norm(n) == 0:
            raise SceneError("DiscOccluder: normal must be non-zero")
        object.__setattr__(self, "normal", _vec(n / np.linalg.norm(n), "normal"))
        object.__setattr__(self, "radius_m", _positive(self.radius_m, "radius_m"))

    def hit_distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """See :meth:`Occluder.hit_distance`."""
        t = _plane_hit(origin, dirs, self.center, self.normal)
        ok = np.isfinite(t)
        p = origin + dirs[ok] * t[ok, None] - self.center
        tt = t[ok]
        tt[np.einsum("ij,ij->i", p, p) > self.radius_m**2] = np.inf
        t[ok] = tt
        return t

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """See :meth:`Occluder.bounding_sphere`."""
        return self.center, self.radius_m

    def bounding_capsule(self) -> tuple[np.ndarray, np.ndarray, float]:
        """See :meth:`Occluder.bounding_capsule`."""
        return self.center, self.center, self.radius_m


@dataclass(frozen=True)
class SphereOccluder:
    """An opaque black sphere (a head, a ball): not a marker."""

    center: np.ndarray
    radius_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec(self.center, "center"))
        object.__setattr__(self, "radius_m", _positive(self.radius_m, "radius_m"))

    def hit_distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """See :meth:`Occluder.hit_distance`."""
        return sphere_hit_distance(origin, dirs, self.center, self.radius_m)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """See :meth:`Occluder.bounding_sphere`."""
        return self.center, self.radius_m

    def bounding_capsule(self) -> tuple[np.ndarray, np.ndarray, float]:
        """See :meth:`Occluder.bounding_capsule`."""
        return self.center, self.center, self.radius_m


@dataclass(frozen=True)
class CylinderOccluder:
    """A solid capped cylinder between two points (a limb segment, a rod).

    Parameters
    ----------
    p0, p1 : (3,) float
        Centres of the two end caps, metres.
    radius_m : float
        Radius, metres.
    """

    p0: np.ndarray
    p1: np.ndarray
    radius_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0", _vec(self.p0, "p0"))
        object.__setattr__(self, "p1", _vec(self.p1, "p1"))
        object.__setattr__(self, "radius_m", _positive(self.radius_m, "radius_m"))
        if np.linalg.norm(self.p1 - self.p0) == 0:
            raise SceneError("CylinderOccluder: p0 and p1 must differ")

    def hit_distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """See :meth:`Occluder.hit_distance`."""
        axis = self.p1 - self.p0
        length = np.linalg.norm(axis)
        a = axis / length
        w = origin - self.p0
        # Components perpendicular to the axis.
        d_perp = dirs - np.outer(dirs @ a, a)
        w_perp = w - (w @ a) * a
        A = np.einsum("ij,ij->i", d_perp, d_perp)
        B = 2.0 * (d_perp @ w_perp)
        C = w_perp @ w_perp - self.radius_m**2
        disc = B * B - 4 * A * C
        t = np.full(len(dirs), np.inf)
        ok = (disc >= 0) & (A > _EPS)
        sq = np.sqrt(disc[ok])
        for sign in (-1.0, 1.0):
            ts = np.full(len(dirs), np.inf)
            ts[ok] = (-B[ok] + sign * sq) / (2 * A[ok])
            s = (w @ a) + np.where(np.isfinite(ts), ts, 0.0) * (dirs @ a)  # axial coord. of hit
            good = np.isfinite(ts) & (ts > 0) & (s >= 0) & (s <= length)
            t = np.where(good & (ts < t), ts, t)
        # Inside the infinite cylinder's radius already: the side is not hit from outside.
        for centre in (self.p0, self.p1):
            tc = _plane_hit(origin, dirs, centre, a)
            okc = np.isfinite(tc)
            p = origin + dirs[okc] * tc[okc, None] - centre
            r2 = np.einsum("ij,ij->i", p, p)
            tcc = tc[okc]
            tcc[r2 > self.radius_m**2] = np.inf
            tc[okc] = tcc
            t = np.minimum(t, tc)
        return t

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """See :meth:`Occluder.bounding_sphere`."""
        half = 0.5 * np.linalg.norm(self.p1 - self.p0)
        return 0.5 * (self.p0 + self.p1), float(np.hypot(half, self.radius_m))

    def bounding_capsule(self) -> tuple[np.ndarray, np.ndarray, float]:
        """See :meth:`Occluder.bounding_capsule`."""
        return self.p0, self.p1, self.radius_m * np.sqrt(2.0)  # the capped ends' corners


def segment_distances(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest distances between each segment ``p[i] q[i]`` and each segment ``a[k] b[k]``.

    Parameters
    ----------
    p, q : (M, 3) float
        End points of M segments, metres.
    a, b : (K, 3) or (3,) float
        End points of K segments (a point when ``a == b``).

    Returns
    -------
    (M, K) float, metres; (M,) when ``a`` and ``b`` are single points.
    """
    single = np.ndim(a) == 1
    a = np.atleast_2d(a)[None, :, :]
    b = np.atleast_2d(b)[None, :, :]
    p = np.asarray(p, dtype=np.float64)[:, None, :]
    d1 = np.asarray(q, dtype=np.float64)[:, None, :] - p  # (M, 1, 3)
    d2 = b - a  # (1, K, 3)
    r = p - a  # (M, K, 3)
    A = np.sum(d1 * d1, axis=2)  # (M, 1)
    E = np.sum(d2 * d2, axis=2)  # (1, K)
    F = np.sum(r * d2, axis=2)
    C = np.sum(d1 * r, axis=2)
    B = np.sum(d1 * d2, axis=2)
    tiny = 1e-300
    with np.errstate(invalid="ignore", divide="ignore"):
        denom = A * E - B * B
        s = np.where(denom > 1e-12 * np.maximum(A * E, tiny), (B * F - C * E) / denom, 0.0)
        point = E <= 1e-18  # the second segment is a point
        s = np.where(point, -C / np.maximum(A, tiny), s)
        s = np.clip(s, 0.0, 1.0)
        t = np.where(point, 0.0, (B * s + F) / np.maximum(E, tiny))
        t_clip = np.clip(t, 0.0, 1.0)
        # Where t was clamped, the best s follows from the clamped t.
        s = np.where(t != t_clip, np.clip((t_clip * B - C) / np.maximum(A, tiny), 0.0, 1.0), s)
    diff = r + d1 * s[..., None] - d2 * t_clip[..., None]
    out = np.sqrt(np.sum(diff * diff, axis=2))
    return out[:, 0] if single else out


def sphere_hit_distance(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray,
                        radius_m: float) -> np.ndarray:
    """Distance to the near surface of a sphere along unit rays, ``inf`` on a miss.

    Parameters
    ----------
    origin : (3,) float, metres.
    dirs : (M, 3) float, unit vectors.
    center : (3,) float, metres.
    radius_m : float.

    Returns
    -------
    (M,) float, metres.
    """
    oc = center - origin
    b = dirs @ oc
    disc = b * b - (oc @ oc - radius_m**2)
    t = np.full(len(dirs), np.inf)
    ok = disc >= 0
    tn = b[ok] - np.sqrt(disc[ok])
    tn[~(tn > 0)] = np.inf
    t[ok] = tn
    return t


@dataclass(frozen=True, eq=False)
class SceneFrame:
    """Everything the renderer needs for one instant of a simulated take.

    Parameters
    ----------
    positions : (n_markers, 3) float
        Marker centres, world frame, metres; a row of NaN is a marker absent
        from this frame.
    radius_m : (n_markers,) float
        Marker sphere radii, metres (7 mm and 12.5 mm are common).
    tape_axis : (n_markers, 3) float
        Unit vector, world frame, of the taped cap of each marker; a row of
        zeros means no tape.
    tape_cos : (n_markers,) float
        The cap covers the surface whose outward normal ``n`` has
        ``n . tape_axis > tape_cos``; 0 is a hemisphere.
    occluders : tuple of Occluder
        Opaque black objects.
    marker_ids : (n_markers,) int
        Identifier of each marker, carried into the ground truth.
    """

    positions: np.ndarray
    radius_m: np.ndarray
    tape_axis: np.ndarray | None = None
    tape_cos: np.ndarray | None = None
    occluders: tuple = ()
    marker_ids: np.ndarray | None = None
    labels: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64).reshape(-1, 3)
        n = len(pos)
        rad = np.broadcast_to(np.asarray(self.radius_m, dtype=np.float64), (n,)).copy()
        if np.any(~(rad > 0)):
            raise SceneError("SceneFrame: every marker radius must be positive")
        axis = (np.zeros((n, 3)) if self.tape_axis is None
                else np.asarray(self.tape_axis, dtype=np.float64).reshape(n, 3))
        cos = (np.zeros(n) if self.tape_cos is None
               else np.broadcast_to(np.asarray(self.tape_cos, dtype=np.float64), (n,)).copy())
        ids = (np.arange(n) if self.marker_ids is None
               else np.asarray(self.marker_ids, dtype=np.int64).reshape(n))
        if self.labels and len(self.labels) != n:
            raise SceneError(f"SceneFrame: {len(self.labels)} labels for {n} markers")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "radius_m", rad)
        object.__setattr__(self, "tape_axis", axis)
        object.__setattr__(self, "tape_cos", cos)
        object.__setattr__(self, "marker_ids", ids)
        object.__setattr__(self, "occluders", tuple(self.occluders))

    @property
    def n_markers(self) -> int:
        """Number of markers (rows), present or not."""
        return len(self.positions)

    @property
    def taped(self) -> np.ndarray:
        """(n_markers,) bool: whether each marker carries tape."""
        return np.any(self.tape_axis != 0, axis=1)
