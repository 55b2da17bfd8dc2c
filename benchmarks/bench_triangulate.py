"""Triangulation: speed and accuracy, beside aniposelib, and on simulated takes.

    python benchmarks/bench_triangulate.py [--points 100000] [--ransac-points 200]
        [--bar-frames 10] [--walk-frames 10] [--quick]

Prints Markdown tables. One core (BLAS and OpenCV threads limited to one);
timings on a shared machine are noisy: each is the best of several runs of
the process's CPU time (``time.process_time``; the process runs one thread),
with the wall time of the same runs beside it where it matters, and the load
average printed.

1. Unlabelled, one frame: 50 markers at random in the volume, 8 cameras,
   0.05 px noise, 10% of views missing, 0.3 spurious blobs a view, blobs
   shuffled: ``reconstruct`` (the table out) and ``match_frame`` (the
   correspondence alone) per frame; and 20 such frames in one call.
2. Labelled: 100,000 points in the volume, 0.1 px noise, 30% of views
   missing: ``triangulate`` (linear; + Gauss-Newton) beside aniposelib's
   ``CameraGroup.triangulate`` on the same points, from the same calibration
   file (``Rig.save`` -> ``CameraGroup.load``). With 10% of views moved by
   5-30 px: ``triangulate(robust=True)`` beside ``triangulate_ransac`` (run
   on ``--ransac-points`` points, its speed per point extrapolated).
   aniposelib 0.8 triangulates with jax; without jax installed a numpy
   stand-in runs its code (same arithmetic, so its accuracy; not its speed,
   quoted elsewhere as about 70,000 points/s and 18 ms a point).
3. Simulated takes (rendered, detected with ``two_hypothesis``, reconstructed
   unlabelled): the bar (bare and taped: the two centre markers half taped),
   its 3D error, length and cross-ratio, with the occluded blobs' two centres
   resolved by the other views or not; the walk: markers seen by 2 or more
   cameras reconstructed, ghost points, 3D error.
4. Sphere eccentricity: the 3D error of exact ellipse centres with and without
   the correction, in the default studio and in closer, wider ones.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from calib import Rig  # noqa: E402
from datasets.rigs import default_studio  # noqa: E402
from detect.threshold import DEFAULT_THRESHOLD  # noqa: E402
from triangulate import (  # noqa: E402
    ReconstructOptions,
    blob_ids,
    blob_rows,
    eccentricity_px,
    fit_taped_spheres,
    match_frame,
    reconstruct,
    rig_arrays,
    triangulate_full,
    triangulate_spheres,
)

try:
    from triangulate.views import undistort_rows
except ImportError:  # before triangulate.views (to time an older tree with this script)
    from triangulate.correspond import _undistort_rows as undistort_rows

RIG = default_studio()


def cpu_best(fn, repeat: int = 5, number: int = 1) -> float:
    """Best over ``repeat`` runs of the CPU time of ``number`` calls, seconds per call."""
    return cpu_wall_best(fn, repeat, number)[0]


def cpu_wall_best(fn, repeat: int = 5, number: int = 1) -> tuple[float, float]:
    """Best over ``repeat`` runs of ``number`` calls: process CPU time and wall time, s per call."""
    best_cpu = best_wall = np.inf
    for _ in range(repeat):
        t, w = time.process_time(), time.perf_counter()
        for _ in range(number):
            fn()
        best_cpu = min(best_cpu, (time.process_time() - t) / number)
        best_wall = min(best_wall, (time.perf_counter() - w) / number)
    return best_cpu, best_wall


def load_note() -> str:
    """The machine's load average, for the reader of the timings."""
    try:
        one, five, _ = os.getloadavg()
    except OSError:
        return "load average unknown"
    return f"load average {one:.1f} (1 min), {five:.1f} (5 min) on {os.cpu_count()} cores"


def volume_points(rng, n):
    """Points within 1.2 m of the axis, 0.1 to 2 m up: (n, 3) m."""
    r = 1.2 * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.1, 2.0, n)])


# ---------------------------------------------------------------------- 1. one frame
def unlabelled_frame(rng, n=50, noise_px=0.05, hide=0.1, spurious=0.3):
    X = volume_points(rng, n)
    p = RIG.project(X) + rng.normal(0, noise_px, (len(RIG), n, 2))
    rows = []
    for c, cam in enumerate(RIG):
        keep = (rng.random(n) > hide) & cam.in_image(p[c])
        k = rng.poisson(spurious)
        rows.append(pd.DataFrame({
            "frame": 0, "camera": cam.name, "x": np.r_[p[c, keep, 0], rng.uniform(0, cam.width - 1, k)],
            "y": np.r_[p[c, keep, 1], rng.uniform(0, cam.height - 1, k)],
            "marker": np.r_[np.flatnonzero(keep), np.full(k, -1)]}))
    det = pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=int(rng.integers(1 << 30)))
    return det.reset_index(drop=True), X


def with_hypotheses(det: pd.DataFrame, rng, fraction=0.06, offset_px=1.0) -> pd.DataFrame:
    """``det`` with ``fraction`` of the marker blobs judged occluded: the true centre and one off by
    ``offset_px``, in random order (as two_hypothesis gives them: the 3D stage must choose)."""
    det = det.copy()
    occ = (det["marker"].to_numpy() >= 0) & (rng.random(len(det)) < fraction)
    ang = rng.uniform(0, 2 * np.pi, occ.sum())
    off = offset_px * np.column_stack([np.cos(ang), np.sin(ang)])
    xy = det.loc[occ, ["x", "y"]].to_numpy()
    swap = rng.random(occ.sum()) < 0.5
    det["occluded"] = occ
    det["x_alt"], det["y_alt"] = np.nan, np.nan
    det.loc[occ, "x_alt"] = xy[:, 0] + off[:, 0]
    det.loc[occ, "y_alt"] = xy[:, 1] + off[:, 1]
    moved = det.loc[occ, ["x", "y", "x_alt", "y_alt"]].to_numpy()
    moved[swap] = moved[swap][:, [2, 3, 0, 1]]
    det.loc[occ, ["x", "y", "x_alt", "y_alt"]] = moved
    return det


def speed_frame_table(repeat: int) -> str:
    rng = np.random.default_rng(0)
    det, X = unlabelled_frame(rng)
    hard = with_hypotheses(unlabelled_frame(np.random.default_rng(1), spurious=3.0)[0], rng)
    # One frame: the best of many single calls (on a shared machine the best is the one no other
    # job slowed down); 20 frames: the best of several calls.
    single, batch = 40 * repeat, 4 * repeat
    t_hard = cpu_wall_best(lambda: reconstruct(RIG, hard), single, 1)
    many_hard = pd.concat([with_hypotheses(unlabelled_frame(np.random.default_rng(200 + f), spurious=3.0)[0],
                                           rng).assign(frame=f) for f in range(20)], ignore_index=True)
    t_many_hard = cpu_wall_best(lambda: reconstruct(RIG, many_hard), batch, 1)
    t_many_hard = (t_many_hard[0] / 20, t_many_hard[1] / 20)
    cams = rig_arrays(RIG)
    rec = reconstruct(RIG, det)
    pts = rec.points
    t_full = cpu_wall_best(lambda: reconstruct(RIG, det), single, 1)
    # The correspondence alone, on arrays (what a real-time loop would call).
    cam = pd.Index(RIG.names).get_indexer(det.camera)
    order = np.argsort(cam, kind="stable")
    cam_sorted, xy_sorted = cam[order], det[["x", "y"]].to_numpy()[order]
    nrm = undistort_rows(cams, cam_sorted, xy_sorted)
    opts = ReconstructOptions()
    blob = np.arange(len(det))
    t_match = cpu_wall_best(lambda: match_frame(cams, cam_sorted, nrm, blob, opts), single, 1)
    t_undist = cpu_wall_best(lambda: undistort_rows(cams, cam_sorted, xy_sorted), single, 1)
    # Many frames in one call: the final triangulation is batched over all of them.
    many = pd.concat([unlabelled_frame(np.random.default_rng(100 + f))[0].assign(frame=f)
                      for f in range(20)], ignore_index=True)
    t_many = cpu_wall_best(lambda: reconstruct(RIG, many), batch, 1)
    t_many = (t_many[0] / 20, t_many[1] / 20)
    m = det.marker.to_numpy()
    ids = rec.view_matrix(RIG.names)[0]  # the table has no blob_id: ids are row positions
    first = np.array([m[r[r >= 0][0]] for r in ids])
    err = np.linalg.norm(pts[["x", "y", "z"]].to_numpy() - X[np.maximum(first, 0)], axis=1)

    def ms(t):
        return f"{1000 * t[0]:.2f} | {1000 * t[1]:.2f}"

    lines = ["| step | CPU ms a frame (process) | wall ms a frame | target |", "|---|---|---|---|",
             f"| `reconstruct` (validation, undistortion, correspondence, hypotheses, robust "
             f"refinement, table) | {ms(t_full)} | 2 |",
             f"| `match_frame` (correspondence only) | {ms(t_match)} | |",
             f"| undistortion of the {len(det)} blobs | {ms(t_undist)} | |",
             f"| `reconstruct` of 20 such frames in one call, per frame | {ms(t_many)} | |",
             f"| `reconstruct`, 6 % of the blobs with two hypotheses, 3 spurious blobs a camera "
             f"({len(hard)} blobs) | {ms(t_hard)} | 2 |",
             f"| the same, 20 frames in one call, per frame | {ms(t_many_hard)} | 1 |",
             "", f"{len(det)} blobs ({(m < 0).sum()} spurious); {len(pts)} points of {len(X)} markers, "
             f"{(first < 0).sum()} made of spurious blobs; "
             f"3D error RMS {1000 * np.sqrt(np.mean(err**2)):.3f} mm. Best of {single} calls (one frame) "
             f"and of {batch} calls (20 frames); {load_note()}."]
    return "\n".join(lines)


# ---------------------------------------------------------------------- 2. labelled
def anipose_group(rig: Rig):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from aniposelib.cameras import CameraGroup
    with tempfile.TemporaryDirectory() as tmp:
        path = rig.save(os.path.join(tmp, "calibration.toml"))
        return CameraGroup.load(str(path))


def _jax_or_stand_in() -> bool:
    """True if jax is installed; else put a numpy stand-in for the part aniposelib 0.8 uses.

    aniposelib 0.8's ``triangulate`` (and so ``triangulate_ransac``) imports jax
    for a vmapped SVD per point. Without jax, ``jax.numpy`` is numpy, ``jit`` the
    identity and ``vmap`` a Python loop: the same arithmetic (its accuracy), not
    its speed.
    """
    import sys
    import types

    try:
        import jax  # noqa: F401
        return True
    except ImportError:
        pass

    def vmap(fn, in_axes=0):
        def mapped(*args):
            axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
            n = next(a.shape[ax] for a, ax in zip(args, axes) if ax is not None)
            return np.stack([fn(*[a if ax is None else np.take(a, k, axis=ax) for a, ax in zip(args, axes)])
                             for k in range(n)])
        return mapped

    jax = types.ModuleType("jax")
    jax.numpy = np
    jax.vmap = vmap
    jax.jit = lambda fn: fn
    jax.config = types.SimpleNamespace(update=lambda *a, **k: None)
    sys.modules["jax"] = jax
    sys.modules["jax.numpy"] = np
    return False


def labelled_table(n_points: int, n_ransac: int, repeat: int) -> str:
    rng = np.random.default_rng(1)
    X = volume_points(rng, n_points)
    p = RIG.project(X) + rng.normal(0, 0.1, (len(RIG), n_points, 2))
    p[rng.random(p.shape[:2]) < 0.3] = np.nan
    ok = np.isfinite(p[..., 0]).sum(axis=0) >= 2
    rows = []

    def row(name, fn, n, Xt):
        t = cpu_best(fn, repeat if n >= 1000 else 1)
        e = np.linalg.norm(fn() - Xt, axis=1)
        good = np.isfinite(e)
        rows.append(f"| {name} | {n:,} | {n / t:,.0f} | {1e6 * t / n:.2f} | {good.mean():.2%} | "
                    f"{1000 * np.sqrt(np.mean(e[good] ** 2)):.4f} | {1000 * np.max(e[good]):.3f} |")

    cg = None
    try:
        cg = anipose_group(RIG)
    except Exception as exc:  # the benchmark extra is optional
        logging.warning("aniposelib not available (%s): its rows are skipped", exc)
    has_jax = _jax_or_stand_in()
    pv, Xv = p[:, ok], X[ok]
    nv = len(Xv)
    row("ours, linear", lambda: triangulate_full(RIG, pv, refine=False).points, nv, Xv)
    row("ours, linear + Gauss-Newton", lambda: triangulate_full(RIG, pv).points, nv, Xv)
    note = "" if has_jax else " (numpy stand-in for jax: its accuracy, not its speed)"
    if cg is not None:
        n_a = nv if has_jax else min(nv, n_ransac * 10)
        row("aniposelib `triangulate`" + note, lambda: cg.triangulate(pv[:, :n_a], undistort=True),
            n_a, Xv[:n_a])
        if n_a < nv:
            row("ours, linear + Gauss-Newton, the same points",
                lambda: triangulate_full(RIG, pv[:, :n_a]).points, n_a, Xv[:n_a])
    # Outliers: 10% of the views moved by 5-30 px.
    po = pv.copy()
    out = np.isfinite(po[..., 0]) & (rng.random(po.shape[:2]) < 0.1)
    phi = rng.uniform(0, 2 * np.pi, out.sum())
    po[out] += rng.uniform(5, 30, out.sum())[:, None] * np.column_stack([np.cos(phi), np.sin(phi)])
    row("ours, Gauss-Newton, 10% outlier views", lambda: triangulate_full(RIG, po).points, nv, Xv)
    row("ours, robust (`robust=True`), 10% outlier views",
        lambda: triangulate_full(RIG, po, robust=True, threshold_px=1.0).points, nv, Xv)
    if cg is not None:
        sub = slice(0, n_ransac)
        label = "aniposelib `triangulate_ransac`, 10% outlier views" + note
        row(label, lambda: cg.triangulate_ransac(po[:, sub], undistort=True, min_cams=2, progress=False)[0],
            n_ransac, Xv[sub])
        row("ours, robust, the same points",
            lambda: triangulate_full(RIG, po[:, sub], robust=True, threshold_px=1.0).points,
            n_ransac, Xv[sub])
    head = ["| method | points | points/s | µs a point | triangulated | RMS error mm | max error mm |",
            "|---|---|---|---|---|---|---|"]
    return "\n".join(head + rows)


# ---------------------------------------------------------------------- 3. takes
def _detect(take, frames, estimator="two_hypothesis"):
    from detect.batch import detect_take

    return detect_take(take, estimator, frames=frames)


def _nearest_truth(pts, t3, max_m=0.01):
    """Truth marker of each point (nearest within max_m in its frame), -1 none; and the distance."""
    from scipy.spatial import cKDTree

    marker = np.full(len(pts), -1)
    dist = np.full(len(pts), np.nan)
    for f, idx in pts.groupby("frame").indices.items():
        tf = t3[t3.frame == f]
        if not len(tf):
            continue
        d, i = cKDTree(tf[["x", "y", "z"]].to_numpy()).query(pts.iloc[idx][["x", "y", "z"]].to_numpy())
        hit = d <= max_m
        marker[idx[hit]] = tf.marker.to_numpy()[i[hit]]
        dist[idx] = d
    return marker, dist


def _seen_by(det, t2, n_cams=2):
    """(frame, marker) pairs detected (a detection matched to the truth) by n_cams or more cameras."""
    from eval.matching import match_detections

    m = match_detections(det, t2)
    m = m[m.kind == "marker"]
    c = m.groupby(["frame", "marker"]).camera.nunique()
    return {(int(f), int(k)) for (f, k), v in c.items() if v >= n_cams}, m


def _err_stats(e):
    e = e[np.isfinite(e)]
    return 1000 * np.sqrt(np.mean(e**2)), 1000 * np.median(e), len(e)


def bar_table(n_frames: int) -> str:
    from datasets.simulate import simulated_take
    from eval import cross_ratio

    take = simulated_take("bar", frames=n_frames, seed=3)
    frames = list(range(2 * n_frames))
    det = _detect(take, frames)
    t3 = take.truth3d
    _, matched = _seen_by(det, take.truth2d)
    lines = ["| set | centres | points | RMS error, end markers mm | RMS error, centre markers mm | "
             "length error RMS mm | cross-ratio error RMS | right choice |",
             "|---|---|---|---|---|---|---|---|"]
    # Whether the alternative centre is the right one: nearer the truth's ellipse centre.
    d1 = np.hypot(matched.x - matched.x_ellipse.astype(float), matched.y - matched.y_ellipse.astype(float))
    d2 = np.hypot(det.loc[matched.index, "x_alt"] - matched.x_ellipse.astype(float),
                  det.loc[matched.index, "y_alt"] - matched.y_ellipse.astype(float))
    alt_right = pd.Series(d2 < d1, index=matched.index)
    sphere = "two_hypothesis, then the taped-sphere fit of all views (`fit_taped_spheres`)"
    variants = {"two_hypothesis, resolved by the other views": det,
                sphere: det,
                "two_hypothesis, primary only (alternative ignored)": det.assign(x_alt=np.nan, y_alt=np.nan)}
    radius = float(t3.radius_m.iloc[0])
    fit_s = []
    for est in ("grey_com", "ellipse"):
        variants[est] = _detect(take, frames, est)
    for seg, (a, b) in take.scene.segments.items():
        for name, d_all in variants.items():
            d = d_all[(d_all.frame >= a) & (d_all.frame < b)]
            rec = reconstruct(RIG, d)
            pts = rec.points
            if name == sphere:
                t0 = time.perf_counter()
                pts = fit_taped_spheres(RIG, take.image, d, rec, radius, threshold=DEFAULT_THRESHOLD)
                fit_s.append((time.perf_counter() - t0, int(pts.sphere_fit.sum())))
            mk, dist = _nearest_truth(pts, t3)
            pts = pts.assign(marker=mk, err=dist)
            keep = pts.marker.to_numpy() >= 0
            good = pts[keep]
            view_ids, view_alt = (v[keep] for v in rec.view_matrix(RIG.names))
            many = good[good.n_cams >= 3]
            e_end = _err_stats(many[many.marker.isin([0, 3])].err.to_numpy())
            e_mid = _err_stats(many[many.marker.isin([1, 2])].err.to_numpy())
            # The bar: frames where all four markers were found once.
            full = good.groupby("frame").marker.apply(lambda s: sorted(s) == [0, 1, 2, 3])
            fr = full[full].index
            xyz = ["x", "y", "z"]
            P = (np.stack([good[good.frame == f].sort_values("marker")[xyz].to_numpy() for f in fr])
                 if len(fr) else np.zeros((0, 4, 3)))
            length = np.linalg.norm(P[:, 3] - P[:, 0], axis=1) - 1.0 if len(P) else np.array([np.nan])
            cr = cross_ratio(P) - 4 / 3 if len(P) else np.array([np.nan])
            # Hypothesis choices against the truth, on blobs that offered two centres.
            right = []
            for ci in range(len(RIG)):
                br = view_ids[:, ci]
                use = br >= 0
                rows = d.index[blob_rows(blob_ids(d), br[use])]  # the labels of the blobs used
                offered = d.loc[rows, "x_alt"].notna().to_numpy() & np.isin(rows, alt_right.index)
                if offered.any():
                    truth = alt_right.reindex(rows[offered]).to_numpy(bool)
                    right.append(view_alt[:, ci][use][offered] == truth)
            right = np.concatenate(right) if right else np.zeros(0, bool)
            choice = f"{right.mean():.1%} of {len(right)}" if len(right) and "resolved" in name else "-"
            lines.append(f"| {seg} | {name} | {len(good)} | {e_end[0]:.3f} | {e_mid[0]:.3f} | "
                         f"{1000 * np.sqrt(np.nanmean(length**2)):.3f} | "
                         f"{np.sqrt(np.nanmean(cr**2)):.5f} | {choice} |")
    n_fit, t_fit = sum(n for _, n in fit_s), sum(t for t, _ in fit_s)
    lines += ["", f"The taped-sphere fit ran on the points using a blob judged occluded: {n_fit} points "
              f"in {t_fit:.1f} s wall ({1000 * t_fit / max(n_fit, 1):.0f} ms a point, re-reading the "
              f"images included)."]
    return "\n".join(lines)


def walk_table(n_frames: int, seed: int = 0) -> str:
    from datasets.simulate import simulated_take

    take = simulated_take("walk", frames=n_frames, seed=seed)
    det = _detect(take, list(range(n_frames)))
    seen2, matched = _seen_by(det, take.truth2d, 2)
    # Blobs of partly hidden markers (by the body or another marker): the truth's visible share < 0.9.
    hidden = np.zeros(len(det), dtype=bool)
    hidden[matched.index] = matched.visible_fraction.astype(float).to_numpy() < 0.9
    # Markers partly hidden in at least one view where they were detected (whether or not the
    # point then used that view): the half-occluded markers.
    part_hidden = {(int(f), int(m)) for f, m in
                   matched.loc[matched.visible_fraction.astype(float) < 0.9, ["frame", "marker"]].to_numpy()}
    t3 = take.truth3d
    lines = ["| options | points | seen by >= 2 cameras found | ghost points | RMS error, >= 3 views mm "
             "| median mm | RMS, points with a partly hidden blob mm | RMS, the others mm | ratio "
             "| RMS, markers partly hidden in a view mm | RMS, markers never hidden mm | ratio | "
             "CPU ms a frame |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, kw in (("default (noise measured, robust_sigma=3.5)", {}),
                      ("robust_sigma=0 (off: the pixel threshold alone)", {"robust_sigma": 0.0}),
                      ("robust_sigma=2.5", {"robust_sigma": 2.5}),
                      ("noise not measured (reported sigma_px as it is)", {"measure_noise": False}),
                      ("robust_px=0.3, robust_sigma=3 (the fixed thresholds before)",
                       {"robust_px": 0.3, "robust_sigma": 3.0, "measure_noise": False})):
        t = time.thread_time()
        rec = reconstruct(RIG, det, **kw)
        pts = rec.points
        dt = (time.thread_time() - t) / n_frames
        mk, dist = _nearest_truth(pts, t3)
        found = {(int(f), int(m)) for f, m in zip(pts.frame, mk) if m >= 0}
        ghosts = int((mk < 0).sum())
        many = (mk >= 0) & (pts.n_cams.to_numpy() >= 3)
        rms, med, _ = _err_stats(dist[many])
        ids = rec.view_matrix(RIG.names)[0]
        blobs = np.full(ids.shape, -1)
        blobs[ids >= 0] = blob_rows(blob_ids(det), ids[ids >= 0])  # row positions in det
        part = (hidden[np.maximum(blobs, 0)] & (blobs >= 0)).any(axis=1)
        r_hid, _, n_hid = _err_stats(dist[many & part])
        r_clear, _, _ = _err_stats(dist[many & ~part])
        marker_hidden = np.array([(int(f), int(m)) in part_hidden for f, m in zip(pts.frame, mk)], bool)
        m_hid, _, nm_hid = _err_stats(dist[many & marker_hidden])
        m_clear, _, _ = _err_stats(dist[many & ~marker_hidden])
        lines.append(f"| {label} | {len(pts)} | {len(found & seen2)} of {len(seen2)} "
                     f"({len(found & seen2) / max(1, len(seen2)):.2%}) | "
                     f"{ghosts} ({ghosts / max(1, len(pts)):.2%}) "
                     f"| {rms:.3f} | {med:.3f} | {r_hid:.3f} ({n_hid}) | {r_clear:.3f} | "
                     f"{r_hid / r_clear:.2f} | {m_hid:.3f} ({nm_hid}) | {m_clear:.3f} | "
                     f"{m_hid / m_clear:.2f} | {1000 * dt:.1f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- 4. eccentricity
def eccentricity_table() -> str:
    rng = np.random.default_rng(4)
    lines = ["| studio | marker diameter mm | max offset px | 3D error max, plain mm | "
             "3D error max, corrected mm |", "|---|---|---|---|---|"]
    setups = [("default (4.5 m, 56 deg)", default_studio(), 1.0),
              ("3 m radius, 56 deg", default_studio(radius_m=3.0), 0.8),
              ("1.6 m radius, 90 deg, 6 cameras", default_studio(6, radius_m=1.6, height_m=1.5,
                                                                 hfov_deg=90.0), 0.4)]
    for name, rig, lim in setups:
        cams = rig_arrays(rig)
        X = np.column_stack([rng.uniform(-lim, lim, 500), rng.uniform(-lim, lim, 500),
                             rng.uniform(0.6, 1.4, 500)])
        for diam in (0.0095, 0.025, 0.04):
            off = eccentricity_px(cams, X, diam / 2)
            ell = rig.project(X) + off
            plain = triangulate_full(rig, ell).points
            fixed = triangulate_spheres(rig, ell, diam / 2).points
            lines.append(f"| {name} | {1000 * diam:.1f} | {np.nanmax(np.linalg.norm(off, axis=2)):.4f} | "
                         f"{1000 * np.nanmax(np.linalg.norm(plain - X, axis=1)):.5f} | "
                         f"{1000 * np.nanmax(np.linalg.norm(fixed - X, axis=1)):.2e} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--ransac-points", type=int, default=200)
    ap.add_argument("--bar-frames", type=int, default=10)
    ap.add_argument("--walk-frames", type=int, default=10)
    ap.add_argument("--walk-seed", type=int, default=0, help="seed of the simulated walking take")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    ap.add_argument("--only", choices=["frame", "labelled", "bar", "walk", "eccentricity"], action="append")
    a = ap.parse_args()
    if a.quick:
        a.points, a.ransac_points, a.bar_frames, a.walk_frames, a.repeat = 5000, 20, 2, 2, 2
    only = set(a.only or ["frame", "labelled", "bar", "walk", "eccentricity"])
    if "frame" in only:
        print("## Unlabelled reconstruction, one frame (50 markers, 8 cameras)\n")
        print(speed_frame_table(a.repeat), "\n")
    if "labelled" in only:
        print(f"## Labelled triangulation ({a.points:,} points), beside aniposelib\n")
        print(labelled_table(a.points, a.ransac_points, a.repeat), "\n")
    if "bar" in only:
        print(f"## The bar in the studio ({a.bar_frames} bare + {a.bar_frames} taped frames)\n")
        print(bar_table(a.bar_frames), "\n")
    if "walk" in only:
        print(f"## The walk ({a.walk_frames} frames, seed {a.walk_seed}, two_hypothesis)\n")
        print(walk_table(a.walk_frames, a.walk_seed), "\n")
    if "eccentricity" in only:
        print("## Sphere eccentricity (exact ellipse centres, no noise)\n")
        print(eccentricity_table(), "\n")


if __name__ == "__main__":
    main()
