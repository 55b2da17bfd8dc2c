"""``mocap triangulate``: a take's blobs -> 3D points -> tracks -> Parquet, C3D, TRC.

Steps: detect every image of the take (:func:`detect.batch.detect_take`; or
read a detections table made by ``mocap detect``), reconstruct the 3D points
of every frame (:func:`triangulate.reconstruct`, in chunks of frames for the
progress line), link them into tracks, fill short gaps and label marker sets
(:func:`triangulate.tracks.track_points`), write the tables and files.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["MARKER_SETS", "cmd_triangulate", "register", "run_triangulate"]

MARKER_SETS = ("bar", "wand")
"""Marker sets ``--label`` knows: the study's bar (4 markers, 0, 1/3, 2/3, 1 m) and the 3-marker wand."""

_CHUNK_FRAMES = 25  # frames reconstructed per call (the progress line moves between calls)


def _marker_set(name: str):
    from datasets.scenes import BAR_OFFSETS_M, THREE_WAND_OFFSETS_M
    from triangulate.tracks import MarkerSet

    if name == "bar":
        return MarkerSet.from_offsets("bar", ("bar0", "bar1", "bar2", "bar3"), BAR_OFFSETS_M)
    if name == "wand":
        return MarkerSet.from_offsets("wand", ("wand0", "wand1", "wand2"), THREE_WAND_OFFSETS_M)
    raise ValueError(f"unknown marker set {name!r}; choose from {MARKER_SETS}")


def _read_detections(path: Path):
    from mocap.files import read_table

    return read_table(path, columns=["frame", "camera", "x", "y"])


def _reconstruct_chunks(rig, det, options, progress):
    """reconstruct() over runs of frames; blob_<camera> rows refer to ``det`` (sorted by frame)."""
    import pandas as pd

    from triangulate import reconstruct

    frame = det["frame"].to_numpy(np.int64)
    frames = np.unique(frame)
    parts, unused = [], 0
    for k in range(0, len(frames), _CHUNK_FRAMES):
        lo = int(np.searchsorted(frame, frames[k], side="left"))
        hi = int(np.searchsorted(frame, frames[min(k + _CHUNK_FRAMES, len(frames)) - 1], side="right"))
        pts = reconstruct(rig, det.iloc[lo:hi], options)
        unused += int(pts.attrs.get("unused_blobs", 0))
        blob_cols = [c for c in pts.columns if c.startswith("blob_")]
        pts[blob_cols] = np.where(pts[blob_cols] >= 0, pts[blob_cols] + lo, -1)
        pts.attrs = {}
        parts.append(pts)
        if progress is not None:
            progress(min(k + _CHUNK_FRAMES, len(frames)))
    if not parts:
        return reconstruct(rig, det.iloc[:0], options), 0
    return pd.concat(parts, ignore_index=True), unused


def run_triangulate(take_path, out, *, calibration=None, c3d=None, trc=None, detections_out=None,
                    estimator: str = "two_hypothesis", threshold="iterative", workers: int | None = 1,
                    fps: float | None = None, marker_radius_m: float | None = None,
                    tol_px: float = 2.0, min_views: int = 2, max_gap: int = 10,
                    marker_sets=(), taped: bool = False, progress: bool | None = None) -> dict:
    """Detect, reconstruct, track and write one take; return a summary (counts, seconds).

    Parameters
    ----------
    take_path : path-like
        A take folder, image folder or video (detected here), or a detections
        table (``.parquet``, as ``mocap detect`` writes).
    out : path-like
        The tracked 3D points table to write (Parquet): the columns of
        :func:`triangulate.reconstruct` (``blob_<camera>`` = row in the
        detections sorted by frame, as ``detections_out`` holds them) plus
        ``track``, ``filled`` and, with marker sets, ``label``, ``marker_set``.
    calibration : path-like, optional
        Rig file; default the take's own ``rig.toml``.
    c3d, trc, detections_out : path-like, optional
        Further files to write.
    estimator, threshold, workers
        Detection settings, as ``mocap detect`` (:func:`detect.batch.detect_take`);
        not used for a detections table.
    fps : float, optional
        Frame rate, Hz; default the take's.
    marker_radius_m : float, optional
        Correct the sphere eccentricity for markers of this radius, metres.
    tol_px, min_views
        Of :class:`triangulate.ReconstructOptions`.
    max_gap : int
        Longest gap filled, frames.
    marker_sets : sequence of str
        Names from :data:`MARKER_SETS` to label.
    taped : bool
        Half-taped markers: the points with an occluded blob among their views
        are located by fitting the sphere with its hidden cap to all their
        views (:func:`triangulate.fit_taped_spheres`; needs ``marker_radius_m``
        and the take's images, not a detections table). For tape only: a
        marker hidden by something in front of it is not a capped sphere.
    progress : bool or None
        Progress lines on stderr; None: only on a terminal.

    Raises
    ------
    ValueError
        No calibration, unknown frame rate, bad options, detections that do
        not fit the rig (the library's own errors, all ValueError subclasses).
    FileNotFoundError
        A missing take or calibration file.
    """
    import functools

    from calib import Rig
    from datasets.takes import Progress, open_take
    from mocap.files import write_table
    from triangulate import ReconstructOptions
    from triangulate.export import write_c3d, write_trc
    from triangulate.tracks import TrackerConfig, track_points, trajectories

    take_path = Path(take_path)
    if taped and marker_radius_m is None:
        raise ValueError("--taped needs the marker radius (--marker-radius-mm)")
    if taped and take_path.suffix.lower() == ".parquet":
        raise ValueError("--taped needs the take's images, not a detections table")
    seconds: dict[str, float] = {}
    sets = [_marker_set(n) for n in marker_sets]
    options = ReconstructOptions(tol_px=tol_px, min_views=min_views,
                                 min_support=max(3, min_views), marker_radius_m=marker_radius_m)
    config = TrackerConfig(max_gap=max_gap)
    t0 = time.perf_counter()
    if take_path.suffix.lower() == ".parquet":
        if not take_path.is_file():
            raise FileNotFoundError(f"detections table not found: {take_path}")
        det, take_rig, take_fps = _read_detections(take_path), None, None
    else:
        take = open_take(take_path)
        take_rig, take_fps = take.rig, take.fps
        bar = Progress(f"detect {take_path.name}", len(take), progress)
        from detect.batch import detect_take

        det = detect_take(take, estimator, threshold, workers=workers,
                          opener=functools.partial(open_take, take_path),
                          progress=lambda k, n: bar.update(k))
        bar.close()
    seconds["detect"] = time.perf_counter() - t0
    if calibration is not None:
        rig = Rig.load(calibration)
    elif take_rig is not None:
        rig = take_rig
    else:
        raise ValueError(f"{take_path} has no rig.toml: pass --calibration")
    rate = fps if fps is not None else take_fps
    if rate is None or not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"the frame rate of {take_path} is unknown: pass --fps")
    det = det.sort_values("frame", kind="stable").reset_index(drop=True)
    n_frames = int(det["frame"].nunique())

    t0 = time.perf_counter()
    bar = Progress("reconstruct", n_frames, progress)
    points, unused = _reconstruct_chunks(rig, det, options, bar.update)
    bar.close()
    seconds["reconstruct"] = time.perf_counter() - t0
    n_fitted = 0
    if taped:
        from triangulate import fit_taped_spheres

        t0 = time.perf_counter()
        points = fit_taped_spheres(rig, take.image, det, points, marker_radius_m)
        n_fitted = int(points["sphere_fit"].sum())
        seconds["sphere fit"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    tracked = track_points(points, rate, config, sets)
    seconds["track"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    written = [write_table(out, tracked)]
    if detections_out is not None:
        written.append(write_table(detections_out, det))
    if c3d is not None or trc is not None:
        if not (tracked["track"] >= 0).any():
            raise ValueError("no tracked points: nothing to write to C3D or TRC")
        traj = trajectories(tracked, order=[lab for s in sets for lab in s.labels])
        if c3d is not None:
            written.append(write_c3d(c3d, traj, rate))
        if trc is not None:
            written.append(write_trc(trc, traj, rate))
    seconds["write"] = time.perf_counter() - t0
    measured = tracked[~tracked["filled"]]
    kept = tracked["track"] >= 0
    labels = tracked["label"] if "label" in tracked.columns else None
    return {
        "written": written, "frames": n_frames, "blobs": len(det), "unused_blobs": unused,
        "points": len(measured), "tracks": int(tracked.loc[kept, "track"].nunique()),
        "untracked_points": int((~kept).sum()), "filled": int(tracked["filled"].sum()),
        "labels": sorted(set(labels[labels != ""])) if labels is not None else [],
        "median_rms_px": float(np.median(measured["rms_px"])) if len(measured) else float("nan"),
        "mean_n_cams": float(measured["n_cams"].mean()) if len(measured) else float("nan"),
        "rate_hz": float(rate), "seconds": seconds, "sphere_fits": n_fitted,
    }


def cmd_triangulate(args) -> int:
    """``mocap triangulate``: run :func:`run_triangulate`, print what was written."""
    threshold = args.threshold
    try:
        threshold = float(threshold)
    except ValueError:
        pass
    radius = None if args.marker_radius_mm is None else args.marker_radius_mm / 1000.0
    s = run_triangulate(args.take, args.out, calibration=args.calibration, c3d=args.c3d, trc=args.trc,
                        detections_out=args.detections, estimator=args.estimator, threshold=threshold,
                        workers=args.workers, fps=args.fps, marker_radius_m=radius, tol_px=args.tol_px,
                        min_views=args.min_views, max_gap=args.max_gap, marker_sets=args.label or (),
                        taped=args.taped, progress=None if not args.quiet else False)
    for path in s["written"]:
        print(f"wrote {path}")
    t = s["seconds"]
    print(f"{s['frames']} frames at {s['rate_hz']:g} Hz: {s['blobs']} blobs ({s['unused_blobs']} unused) "
          f"-> {s['points']} points ({s['points'] / max(s['frames'], 1):.1f} a frame, "
          f"{s['mean_n_cams']:.1f} cameras each, median RMS {s['median_rms_px']:.3f} px) "
          f"-> {s['tracks']} tracks ({s['untracked_points']} points left out, {s['filled']} filled)")
    if s["labels"]:
        print(f"labelled: {', '.join(s['labels'])}")
    if args.taped:
        print(f"taped-sphere fit: {s['sphere_fits']} points located ({t['sphere fit']:.1f} s)")
    print(f"times: detect {t['detect']:.1f} s, reconstruct {t['reconstruct']:.1f} s, "
          f"track {t['track']:.2f} s, write {t['write']:.2f} s")
    return 0


def _positive_float(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def register(sub) -> None:
    """Add ``triangulate`` to ``mocap``'s subparsers ``sub``."""
    from detect import ESTIMATORS
    from studio.cli import _positive_int

    t = sub.add_parser("triangulate", help="3D points and tracks of a take: detect, reconstruct, track, "
                       "write Parquet (and C3D, TRC)")
    t.add_argument("take", help="take folder, image folder or video; or a detections table (.parquet)")
    t.add_argument("--calibration", default=None,
                   help="rig file (calibration.toml); default the take's rig.toml")
    t.add_argument("--out", required=True, help="tracked 3D points table to write (.parquet)")
    t.add_argument("--c3d", default=None, help="also write the trajectories as C3D (mm)")
    t.add_argument("--trc", default=None, help="also write the trajectories as TRC (OpenSim, mm)")
    t.add_argument("--detections", default=None, help="also write the detections table (.parquet)")
    t.add_argument("--estimator", default="two_hypothesis", choices=ESTIMATORS,
                   help="centre estimator (default two_hypothesis: the other views pick an occluded "
                   "blob's centre)")
    t.add_argument("--threshold", default="iterative",
                   help="iterative (default), otsu, or a fixed value in DN")
    t.add_argument("--fps", type=_positive_float, default=None, help="frame rate, Hz (default the take's)")
    t.add_argument("--marker-radius-mm", type=_positive_float, default=None, dest="marker_radius_mm",
                   help="correct the sphere eccentricity for markers of this radius, mm")
    t.add_argument("--tol-px", type=_positive_float, default=2.0, dest="tol_px",
                   help="epipolar and reprojection tolerance of the correspondence, px (default 2)")
    t.add_argument("--min-views", type=_positive_int, default=2, dest="min_views",
                   help="fewest cameras of a point (default 2)")
    t.add_argument("--max-gap", type=int, default=10, dest="max_gap",
                   help="longest gap filled, frames (default 10)")
    t.add_argument("--label", action="append", choices=MARKER_SETS, default=None,
                   help="label this marker set's tracks (repeat for several)")
    t.add_argument("--workers", type=_positive_int, default=None,
                   help="detection processes (default: one per core)")
    t.add_argument("--taped", action="store_true",
                   help="half-taped markers: locate the points with an occluded blob by fitting the sphere "
                   "with its hidden cap to all their views (needs --marker-radius-mm and the images)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.set_defaults(func=cmd_triangulate)
