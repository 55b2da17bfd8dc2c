"""The numbers of a take's report, from its whole tables or gathered block by block.

:class:`TakeFigures` holds what ``report.md`` says of the detections, the 3D
points, the reprojection residuals and the tracks: :func:`figures_of_tables`
computes it from a run's whole tables (:mod:`studio.tables`,
:mod:`studio.reprojection`); the gatherers (:class:`DetectionFigures`,
:class:`PointFigures`, :class:`ReprojectionFigures`) build the same numbers
from blocks of whole frames, holding counts a camera, a frame or a track, not
a row a blob, point or view. The exact percentiles (the median point RMS, each
camera's 95th percentile residual) take two passes (:class:`TwoPassQuantile`):
the first counts the values in narrow bins, the second keeps only the values
of the bins the percentile falls in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from calib import Rig

__all__ = ["DetectionFigures", "PointFigures", "ReprojectionFigures", "TakeFigures", "TwoPassQuantile",
           "figures_of_tables", "numpy_percentile"]

_BIN_SHIFT = 44  # a bin: sign, exponent and 8 mantissa bits of a float64 (0.4 % wide)


@dataclass(frozen=True, eq=False)
class TakeFigures:
    """What a run's report says of its detections, points, residuals and tracks.

    Attributes
    ----------
    n_frames : int
        The take's frames.
    cameras : list of str
        The take's cameras.
    blobs : int
        Detections of the run's estimator.
    judge : str
        The estimator whose ``occluded`` column the occluded fraction is of.
    detections : DataFrame
        :func:`studio.tables.detection_statistics`.
    measured : int
        Points measured (not filled).
    per_frame : tuple of (float, int, int)
        Mean, min and max measured points a frame (frames without a point count 0).
    n_cams : Series
        Measured points by cameras seen in (index ``n_cams``, sorted).
    n_cams_mean : float
        Mean cameras a measured point.
    median_rms_px : float
        Median point RMS (px; NaN without points).
    reprojection : DataFrame
        :func:`studio.reprojection.reprojection_summary` of the measured points.
    tracks : dict
        :func:`studio.tables.track_statistics`.
    point_rms_px : float
        The quadratic mean of the measured points' RMS (px; NaN without points).
    """

    n_frames: int
    cameras: list[str]
    blobs: int
    judge: str
    detections: pd.DataFrame
    measured: int
    per_frame: tuple[float, int, int]
    n_cams: pd.Series
    n_cams_mean: float
    median_rms_px: float
    reprojection: pd.DataFrame
    tracks: dict[str, Any]
    point_rms_px: float = float("nan")


def figures_of_tables(rig: Rig, cameras: list[str], frames: list[int], detections: dict[str, pd.DataFrame],
                      estimator: str, points: pd.DataFrame, observations: pd.DataFrame) -> TakeFigures:
    """The :class:`TakeFigures` of a run's whole tables.

    Parameters
    ----------
    rig : Rig
    cameras : list of str
        The take's cameras.
    frames : list of int
        The take's frames.
    detections : dict of str to DataFrame
        Each estimator's detections (``two_hypothesis``'s, when there, judges occlusion).
    estimator : str
        The run's estimator.
    points : DataFrame
        The tracked points (measured and filled).
    observations : DataFrame
        The views of the measured points.
    """
    from studio.reprojection import reprojection_summary
    from studio.tables import detection_statistics, measured, track_statistics

    det = detections[estimator]
    judge = "two_hypothesis" if "two_hypothesis" in detections else estimator
    pts = measured(points)
    n = len(frames)
    per_frame = (pts.groupby("frame").size().reindex(frames, fill_value=0) if len(pts)
                 else pd.Series(np.zeros(n, np.int64)))
    nc = pts["n_cams"].value_counts().sort_index() if len(pts) else pd.Series(dtype=np.int64)
    return TakeFigures(
        n_frames=n, cameras=list(cameras), blobs=len(det), judge=judge,
        detections=detection_statistics(det, list(cameras), n, detections[judge]),
        measured=len(pts), per_frame=(float(per_frame.mean()), int(per_frame.min()), int(per_frame.max())),
        n_cams=nc, n_cams_mean=float(pts["n_cams"].mean()) if len(pts) else float("nan"),
        median_rms_px=float(np.median(pts["rms_px"])) if len(pts) else float("nan"),
        reprojection=reprojection_summary(rig, pts, observations), tracks=track_statistics(points),
        point_rms_px=float(np.sqrt(np.mean(pts["rms_px"] ** 2))) if len(pts) else float("nan"))


# ---------------------------------------------------------------------- exact percentiles in two passes
def numpy_percentile(lo: float, hi: float, q: float, n: int) -> float:
    """``np.percentile(values, q)`` (linear) from the two values it falls between.

    Parameters
    ----------
    lo, hi : float
        The sorted values at ranks ``floor(q / 100 * (n - 1))`` and the next.
    q : float
        Percent.
    n : int
        Values.
    """
    virtual = np.true_divide(q, 100) * (n - 1)
    t = virtual - np.floor(virtual)
    a, b = np.float64(lo), np.float64(hi)
    diff = b - a
    return float(b - diff * (1 - t)) if t >= 0.5 else float(a + diff * t)


class TwoPassQuantile:
    """Exact percentiles of non-negative values seen twice, in bounded memory.

    Pass 1: :meth:`count` each block (a count a bin of 0.4 % width). Pass 2:
    :meth:`keep` the same values again (only those in the bins of the asked
    ranks are kept). :meth:`percentile` and :meth:`median` are then
    ``np.percentile`` and ``np.median`` of all the values, to the bit.
    """

    def __init__(self) -> None:
        self.n = 0
        self._bins: dict[int, int] = {}
        self._want: dict[int, int] | None = None  # bin -> count of values below it
        self._kept: dict[int, list[np.ndarray]] = {}

    @staticmethod
    def _keys(values: np.ndarray) -> np.ndarray:
        v = np.ascontiguousarray(values, dtype=np.float64) + 0.0  # -0.0 becomes 0.0
        return v.view(np.int64) >> _BIN_SHIFT

    def count(self, values: np.ndarray) -> None:
        """Pass 1: count a block of values (finite, >= 0)."""
        if not len(values):
            return
        keys, counts = np.unique(self._keys(values), return_counts=True)
        for k, c in zip(keys.tolist(), counts.tolist()):
            self._bins[k] = self._bins.get(k, 0) + c
        self.n += len(values)

    def _ranks(self) -> list[int]:
        n = self.n
        ranks = {(n - 1) // 2, n // 2}
        virtual = np.true_divide(95, 100) * (n - 1)
        r = int(np.floor(virtual))
        ranks |= {r, min(r + 1, n - 1)}
        return sorted(ranks)

    def plan(self) -> None:
        """Between the passes: the bins the median and the 95th percentile fall in."""
        self._want = {}
        keys = sorted(self._bins)
        cum = np.cumsum([self._bins[k] for k in keys]) if keys else np.zeros(0, np.int64)
        for r in self._ranks() if self.n else []:
            i = int(np.searchsorted(cum, r, side="right"))
            self._want[keys[i]] = int(cum[i - 1]) if i else 0
        self._kept = {k: [] for k in self._want}

    def keep(self, values: np.ndarray) -> None:
        """Pass 2: the same values again (any blocks, any order)."""
        if self._want is None:
            self.plan()
        if not len(values) or not self._want:
            return
        v = np.asarray(values, dtype=np.float64)
        keys = self._keys(v)
        for k in self._want:
            sel = keys == k
            if sel.any():
                self._kept[k].append(v[sel])

    def _at(self, rank: int) -> float:
        for k, below in self._want.items():
            n_bin = self._bins[k]
            if below <= rank < below + n_bin:
                vals = np.sort(np.concatenate(self._kept[k]))
                return float(vals[rank - below])
        raise RuntimeError(f"rank {rank} not planned")  # pragma: no cover - ranks come from _ranks

    def percentile(self, q: float = 95.0) -> float:
        """``np.percentile(values, q)`` (q = 95 planned); NaN without values."""
        if not self.n:
            return float("nan")
        virtual = np.true_divide(q, 100) * (self.n - 1)
        r = int(np.floor(virtual))
        return numpy_percentile(self._at(r), self._at(min(r + 1, self.n - 1)), q, self.n)

    def median(self) -> float:
        """``np.median(values)``; NaN without values."""
        if not self.n:
            return float("nan")
        a, b = self._at((self.n - 1) // 2), self._at(self.n // 2)
        return float(np.mean(np.array([a, b]))) if (self.n % 2 == 0) else a


# ---------------------------------------------------------------------- detections
@dataclass
class DetectionFigures:
    """:func:`studio.tables.detection_statistics` gathered from chunks of whole frames.

    Per camera: blobs, images with a blob, the fewest and most blobs of such
    an image, and the occluded blobs of the estimator and of the judge; the
    cameras with an occluded blob of two hypotheses (the recording draws them).
    """

    cameras: list[str]
    blobs: dict = field(default_factory=dict)
    images: dict = field(default_factory=dict)
    least: dict = field(default_factory=dict)
    most: dict = field(default_factory=dict)
    occluded: dict = field(default_factory=dict)
    judged_occluded: dict = field(default_factory=dict)
    judged_rows: dict = field(default_factory=dict)
    rows: int = 0
    judged_total: int = 0
    has_occluded: bool = False
    judged_has_occluded: bool = False
    judge: str = ""
    occlusion_cameras: set = field(default_factory=set)

    def add(self, det: pd.DataFrame, judged: pd.DataFrame | None = None) -> None:
        """Count a chunk of whole frames (``judged``: the same blobs by the judging estimator)."""
        judged = det if judged is None else judged
        self.rows += len(det)
        self.judged_total += len(judged)
        self.has_occluded |= "occluded" in det
        self.judged_has_occluded |= "occluded" in judged
        if len(det) and "occluded" in det and "x_alt" in det:  # cameras the recording draws hypotheses of
            two = det["occluded"].astype(bool).to_numpy() & np.isfinite(det["x_alt"].to_numpy(np.float64))
            self.occlusion_cameras |= set(map(str, pd.unique(det["camera"].astype(str).to_numpy()[two])))
        if len(det):
            per_image = det.groupby(["camera", "frame"], observed=True).size()
            cams = per_image.index.get_level_values(0).astype(str)
            vals = per_image.to_numpy(np.int64)
            for c in pd.unique(cams):
                v = vals[cams == c]
                self.blobs[c] = self.blobs.get(c, 0) + int(v.sum())
                self.images[c] = self.images.get(c, 0) + len(v)
                self.least[c] = min(self.least.get(c, v.min()), int(v.min()))
                self.most[c] = max(self.most.get(c, 0), int(v.max()))
        for table, occ, rows in ((det, self.occluded, None),
                                 (judged, self.judged_occluded, self.judged_rows)):
            if "occluded" not in table or not len(table):
                continue
            cam = table["camera"].astype(str).to_numpy()
            o = table["occluded"].astype(bool).to_numpy()
            for c in pd.unique(cam):
                sel = cam == c
                occ[c] = occ.get(c, 0) + int(o[sel].sum())
                if rows is not None:
                    rows[c] = rows.get(c, 0) + int(sel.sum())

    def table(self, n_frames: int) -> pd.DataFrame:
        """The per-camera table of :func:`studio.tables.detection_statistics`."""
        use_judge = self.judged_total == self.rows
        occ = self.judged_occluded if use_judge else self.occluded
        has = self.judged_has_occluded if use_judge else self.has_occluded
        out = {}
        for cam in self.cameras:
            n = self.blobs.get(cam, 0)
            images = max(self.images.get(cam, 0), n_frames)
            lo = self.least.get(cam, 0) if self.images.get(cam, 0) >= images else 0
            rows = (self.judged_rows.get(cam, 0) if use_judge else n)
            out[cam] = {"blobs": n, "blobs_per_image": n / max(n_frames, 1),
                        "min_per_image": int(lo) if images else 0,
                        "max_per_image": int(self.most.get(cam, 0)) if images else 0,
                        "occluded_pct": 100.0 * float(occ.get(cam, 0) / rows) if has and rows else np.nan}
        df = pd.DataFrame.from_dict(out, orient="index")
        df.index.name = "camera"
        return df


# ---------------------------------------------------------------------- points and tracks
class PointFigures:
    """Points per frame, cameras per point, point RMS and the tracks, gathered block by block.

    Blocks are of whole frames, in frame order (a track's points in frame order).
    """

    def __init__(self) -> None:
        self.measured = 0
        self.frames_seen = 0
        self.least: int | None = None
        self.most = 0
        self.n_cams: dict[int, int] = {}
        self.n_cams_sum = 0
        self.rms = TwoPassQuantile()
        self.rms_sq = 0.0
        self.untracked = 0
        self.filled = 0
        self.rows = 0
        self.has_track = False
        size = 0
        self._first = np.zeros(size, np.int64)
        self._last = np.zeros(size, np.int64)
        self._measured = np.zeros(size, np.int64)
        self._gaps = np.zeros(size, np.int64)
        self._was_filled = np.zeros(size, bool)
        self._seen = np.zeros(size, bool)

    def _grow(self, n: int) -> None:
        if n <= len(self._first):
            return
        m = max(n, 2 * len(self._first))
        for name, dtype in (("_first", np.int64), ("_last", np.int64), ("_measured", np.int64),
                            ("_gaps", np.int64), ("_was_filled", bool), ("_seen", bool)):
            old = getattr(self, name)
            new = np.zeros(m, dtype)
            new[:len(old)] = old
            setattr(self, name, new)

    def add(self, points: pd.DataFrame) -> np.ndarray:
        """Count a block of tracked points; returns its measured rows' mask."""
        self.rows += len(points)
        filled = points["filled"].to_numpy(bool) if "filled" in points else np.zeros(len(points), bool)
        m = ~filled
        fr = points["frame"].to_numpy(np.int64)[m]
        if len(fr):
            _, per = np.unique(fr, return_counts=True)
            self.frames_seen += len(per)
            self.least = int(per.min()) if self.least is None else min(self.least, int(per.min()))
            self.most = max(self.most, int(per.max()))
            self.measured += len(fr)
            nc = points["n_cams"].to_numpy(np.int64)[m]
            k, c = np.unique(nc, return_counts=True)
            for a, b in zip(k.tolist(), c.tolist()):
                self.n_cams[a] = self.n_cams.get(a, 0) + b
            self.n_cams_sum += int(nc.sum())
            rms = points["rms_px"].to_numpy(np.float64)[m]
            self.rms.count(rms)
            self.rms_sq += float(np.sum(rms**2))
        if "track" in points and len(points):
            self.has_track = True
            self._add_tracks(points, filled)
        return m

    def _add_tracks(self, points: pd.DataFrame, filled: np.ndarray) -> None:
        trk = points["track"].to_numpy(np.int64)
        self.untracked += int((trk < 0).sum())
        keep = trk >= 0
        t, f, fl = trk[keep], points["frame"].to_numpy(np.int64)[keep], filled[keep]
        self.filled += int(fl.sum())
        if not len(t):
            return
        order = np.lexsort((f, t))
        t, f, fl = t[order], f[order], fl[order]
        self._grow(int(t.max()) + 1)
        ids, start, counts = np.unique(t, return_index=True, return_counts=True)
        new = ~self._seen[ids]
        self._first[ids[new]] = f[start[new]]
        self._seen[ids] = True
        self._last[ids] = f[start + counts - 1]
        np.add.at(self._measured, t, (~fl).astype(np.int64))
        prev = np.empty(len(fl), bool)
        prev[1:] = fl[:-1]
        prev[start] = self._was_filled[ids]  # the track's last point of the blocks before
        np.add.at(self._gaps, t, (fl & ~prev).astype(np.int64))
        self._was_filled[ids] = fl[start + counts - 1]

    def track_statistics(self) -> dict[str, Any]:
        """:func:`studio.tables.track_statistics` of the points counted."""
        if not self.has_track or not self.rows:
            return {"tracks": 0, "untracked": self.rows, "filled": 0, "gaps": 0}
        ids = np.flatnonzero(self._seen)
        span = (self._last[ids] - self._first[ids] + 1).astype(np.int64)
        meas = self._measured[ids]
        return {"tracks": int(len(ids)), "length_min": int(span.min()) if len(span) else 0,
                "length_median": float(pd.Series(span).median()) if len(span) else np.nan,
                "length_max": int(span.max()) if len(span) else 0,
                "measured_median": float(pd.Series(meas).median()) if len(meas) else np.nan,
                "untracked": self.untracked, "filled": self.filled,
                "gaps": int(self._gaps[ids].sum()) if len(ids) else 0}

    def per_frame(self, n_frames: int) -> tuple[float, int, int]:
        """Mean, min and max measured points a frame of the take's ``n_frames``."""
        if not self.measured:
            return (0.0, 0, 0) if n_frames else (float("nan"), 0, 0)
        least = self.least if self.frames_seen >= n_frames else 0
        return float(np.float64(self.measured) / max(n_frames, self.frames_seen)), int(least), int(self.most)

    def n_cams_series(self) -> pd.Series:
        """Measured points by cameras (``value_counts().sort_index()``)."""
        keys = sorted(self.n_cams)
        s = pd.Series([self.n_cams[k] for k in keys], index=pd.Index(keys, name="n_cams"), dtype=np.int64,
                      name="count")
        return s


# ---------------------------------------------------------------------- reprojection
class ReprojectionFigures:
    """:func:`studio.reprojection.reprojection_summary` gathered over blocks (two passes for the p95)."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        n = len(rig)
        self.views = np.zeros(n, np.int64)
        self.sq = np.zeros(n, np.float64)
        self.p95 = [TwoPassQuantile() for _ in range(n)]

    def residuals(self, points: pd.DataFrame, observations: pd.DataFrame) -> tuple[np.ndarray, np.ndarray,
                                                                                  np.ndarray]:
        """Each view's residual (n, 2) px, its camera index and its frame, of a block."""
        from studio.reprojection import _observed, _residuals

        xyz, cam, seen, f = _observed(self.rig, points, observations)
        return _residuals(self.rig, xyz, cam, seen), cam, f

    def add(self, r: np.ndarray, cam: np.ndarray) -> None:
        """Pass 1: a block's residuals."""
        for ci in range(len(self.rig)):
            e = r[cam == ci]
            self.views[ci] += len(e)
            self.sq[ci] += float(np.sum(e**2))
            self.p95[ci].count(np.hypot(e[:, 0], e[:, 1]))

    def keep(self, r: np.ndarray, cam: np.ndarray) -> None:
        """Pass 2: the same residuals again."""
        for ci in range(len(self.rig)):
            e = r[cam == ci]
            self.p95[ci].keep(np.hypot(e[:, 0], e[:, 1]))

    def table(self) -> pd.DataFrame:
        """Indexed by camera: ``views``, ``rms_px`` (per axis), ``p95_px`` (radial)."""
        rows = {}
        for ci, name in enumerate(self.rig.names):
            n = int(self.views[ci])
            rows[name] = {"views": n, "rms_px": float(np.sqrt(self.sq[ci] / (2 * n))) if n else np.nan,
                          "p95_px": self.p95[ci].percentile(95.0) if n else np.nan}
        out = pd.DataFrame.from_dict(rows, orient="index")
        out.index.name = "camera"
        return out
