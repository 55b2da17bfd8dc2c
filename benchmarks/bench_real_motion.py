"""Reconstruction and tracking of real motion projected into a studio unlike the default one.

    python benchmarks/bench_real_motion.py [--quick] [--rates 30 100 200] [--noise 0.05 0.2 0.5]

Prints one Markdown table (also run by ``bench_triangulate.py --only real``).

The motion is the bundled Qualisys walk (55 markers, 200 Hz, 1.7 s, cubic
splines to each rate), centred on the walkway. The layout "walk + hand
clusters" adds two rigid 5-marker clusters riding on the walker's wrists,
markers 15 to 25 mm apart (a hand or finger layout: the closest blobs in the
images are 5 to 10 px apart). Both are projected into
``datasets.projected.uneven_studio()`` (8 cameras at irregular places, two
sensor sizes, k1 from -0.22 to -0.08) by :func:`datasets.projected.project_detections`:
blobs closer than 4 px in an image dropped (merged), 5 % dropped at random,
Gaussian centre noise of each level, 3 or 10 stray blobs a camera a frame,
rows shuffled. No setting is changed from its default across the rows.

- recall: true markers seen by 2+ cameras that have a point within 10 mm;
- ghosts: points with no true marker within 10 mm, over all points; ghosts
  tracked: the same over the measured points of the tracks kept (what the
  C3D holds: tracks of two-view points only are dropped, ``start_views``);
- RMS: 3D error of the found markers, mm; oracle: the same markers
  triangulated from the true correspondences (``triangulate_full``, the same
  noisy centres), mm;
- switches per 10k: tracks (``track_points``, default settings) whose
  nearest true marker changes between consecutive measured rows, per 10,000
  marker-frames;
- mislabelled: cluster markers labelled (``label_tracks`` with the clusters'
  marker sets) with another marker's name, over the labelled rows;
  labelled: labelled rows over the clusters' marker-frames;
- ms a frame: CPU time of ``reconstruct`` plus tracking, one core.

A second table feeds the tracker the exact true positions (every marker,
every frame, rows shuffled; no reconstruction): switches, tracks kept and
the CPU time of ``link_tracks``.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from datasets.projected import ProjectionNoise, project_detections, uneven_studio  # noqa: E402
from datasets.walking import load_c3d_markers, resample  # noqa: E402
from mocap.markdown import markdown_table  # noqa: E402
from triangulate import MarkerSet, reconstruct, track_points, triangulate_full  # noqa: E402
from triangulate.marker_sets import label_tracks  # noqa: E402

HAND_OFFSETS_M = (np.array([[0.0, 0.0, 0.0], [0.018, 0.0, 0.0], [0.0, 0.022, 0.0],
                            [0.0, 0.0, 0.016], [0.015, 0.015, 0.012]]),
                  np.array([[0.0, 0.0, 0.0], [0.025, 0.0, 0.0], [0.0, 0.0165, 0.0],
                            [0.0, 0.0, 0.02], [-0.013, 0.014, 0.013]]))
"""The two 5-marker hand clusters (left, right), metres: nearest neighbours 16 to 20 mm apart."""


def walk(rate_hz: float) -> tuple[np.ndarray, tuple[str, ...]]:
    """(F, 55, 3) m: the walk at ``rate_hz``, its pelvis's mean at x = y = 0; and the labels."""
    w = load_c3d_markers()
    if rate_hz != w.rate_hz:
        w = resample(w, rate_hz)
    P = w.positions.copy()
    P[..., :2] -= np.nanmean(P[:, :4], axis=(0, 1))[:2]
    return P, tuple(w.labels)


def hand_clusters(P: np.ndarray, labels: tuple[str, ...], rate_hz: float
                  ) -> tuple[np.ndarray, list[MarkerSet]]:
    """(F, 10, 3) m: two 5-marker clusters 6 cm beside each hand, turning at 0.5 and 0.8 turns a second."""
    out, sets = [], []
    t = np.arange(len(P)) / rate_hz
    for side, (name, speed) in enumerate((("L_", 0.5), ("R_", 0.8))):
        base = P[:, labels.index(name + "HM2")]  # the second metacarpal's marker
        rot = Rotation.from_rotvec(np.outer(2 * np.pi * speed * t, [0.3, 0.5, 0.8]))
        pts = base[:, None] + np.array([0.0, 0.06 if side else -0.06, 0.0]) \
            + np.einsum("fij,mj->fmi", rot.as_matrix(), HAND_OFFSETS_M[side])
        out.append(pts)
        sets.append(MarkerSet.from_positions(f"hand{side}", tuple(f"h{side}_{k}" for k in range(5)),
                                             HAND_OFFSETS_M[side], tolerance_m=0.003))
    return np.concatenate(out, axis=1), sets


def _nearest(P: np.ndarray, X: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) of each point to its frame's nearest true marker, and that marker (index)."""
    F, M = P.shape[:2]
    key = np.column_stack([P.reshape(-1, 3), np.repeat(np.arange(F), M) * 100.0])
    fin = np.isfinite(key).all(axis=1)
    d, i = cKDTree(key[fin]).query(np.column_stack([X, f * 100.0]))
    return d, np.flatnonzero(fin)[i] % M


def switches(tracked, P: np.ndarray) -> int:
    """Consecutive measured rows of a track whose nearest true markers differ."""
    rows = tracked[(tracked["track"] >= 0) & ~tracked["filled"].to_numpy(bool)]
    _, near = _nearest(P, rows[["x", "y", "z"]].to_numpy(), rows["frame"].to_numpy())
    t = rows["track"].to_numpy()
    order = np.lexsort((rows["frame"].to_numpy(), t))
    t, near = t[order], near[order]
    return int(np.sum((t[1:] == t[:-1]) & (near[1:] != near[:-1])))


def run(P: np.ndarray, rate_hz: float, noise_px: float, spurious: float, sets: list[MarkerSet],
        first_cluster: int, seed: int = 0) -> list:
    """One row of the table."""
    rig = uneven_studio()
    take = project_detections(rig, P, ProjectionNoise(noise_px=noise_px, spurious_per_camera=spurious,
                                                      seed=seed))
    t0 = time.process_time()
    rec = reconstruct(rig, take.detections)
    tracked = track_points(rec.points, rate_hz)
    cpu = time.process_time() - t0
    F, M = P.shape[:2]
    X = rec.points[["x", "y", "z"]].to_numpy()
    d, m = _nearest(P, X, rec.points["frame"].to_numpy())
    hit = d <= 0.01
    flat = rec.points["frame"].to_numpy()[hit] * M + m[hit]
    seen = np.isfinite(take.observed_px[..., 0]).sum(axis=0) >= 2
    found = np.unique(flat[seen[flat]])
    oracle = triangulate_full(rig, take.observed_px, sigma_px=1.0)
    e_or = np.linalg.norm(oracle.points - P.reshape(-1, 3), axis=1)[np.unique(flat)]
    sw = switches(tracked, P)
    kept = tracked[(tracked["track"] >= 0) & ~tracked["filled"].to_numpy(bool)]
    dk, _ = _nearest(P, kept[["x", "y", "z"]].to_numpy(), kept["frame"].to_numpy())
    ghosts_tracked = float(np.mean(dk > 0.01)) if len(kept) else 0.0
    lab, wrong = "", ""
    if sets:
        labelled = label_tracks(tracked, sets)
        names = [s for ms in sets for s in ms.labels]
        rows = labelled[labelled["label"].isin(names) & ~labelled["filled"].to_numpy(bool)]
        want = first_cluster + np.array([names.index(s) for s in rows["label"]], dtype=np.int64)
        _, near = _nearest(P, rows[["x", "y", "z"]].to_numpy(), rows["frame"].to_numpy())
        wrong = f"{int(np.sum(near != want))} / {len(rows)}"
        lab = f"{100 * len(rows) / (F * (M - first_cluster)):.1f} %"
    return [f"{rate_hz:g}", f"{noise_px:g}", f"{spurious:g}", f"{100 * len(found) / seen.sum():.2f} %",
            f"{100 * (1 - hit.mean()):.2f} %", f"{100 * ghosts_tracked:.2f} %",
            f"{1000 * np.sqrt(np.mean(d[hit] ** 2)):.3f}",
            f"{1000 * np.sqrt(np.nanmean(e_or ** 2)):.3f}", f"{1e4 * sw / max(int(seen.sum()), 1):.1f}",
            wrong, lab, f"{1000 * cpu / F:.2f}"]


def real_motion_table(rates=(30.0, 100.0, 200.0), noises=(0.05, 0.2, 0.5), spurious=(3.0, 10.0)) -> str:
    """The table (Markdown)."""
    rows = []
    for layout in ("walk", "walk + hand clusters"):
        for rate in rates:
            P, labels = walk(rate)
            sets, first = [], P.shape[1]
            if layout != "walk":
                C, sets = hand_clusters(P, labels, rate)
                P = np.concatenate([P, C], axis=1)
            for noise in noises:
                for sp in spurious:
                    rows.append([layout, *run(P, rate, noise, sp, sets, first)])
    head = ["layout", "Hz", "noise px", "strays/cam", "recall", "ghosts", "ghosts tracked", "RMS mm",
            "oracle mm", "switches /10k", "mislabelled", "labelled", "ms/frame"]
    return markdown_table(pd.DataFrame(rows, columns=head), index=False)


def true_positions_table(rates=(30.0, 100.0, 200.0)) -> str:
    """Tracking of the exact true positions (Markdown): switches per 10k, tracks, link CPU time."""
    from triangulate.tracks import link_tracks

    rows = []
    for layout in ("walk", "walk + hand clusters"):
        for rate in rates:
            P, labels = walk(rate)
            if layout != "walk":
                P = np.concatenate([P, hand_clusters(P, labels, rate)[0]], axis=1)
            F, M = P.shape[:2]
            fr, mk = np.nonzero(np.isfinite(P[..., 0]))
            order = np.random.default_rng(0).permutation(len(fr))
            fr, mk = fr[order], mk[order]
            pts = pd.DataFrame({"frame": fr, "x": P[fr, mk, 0], "y": P[fr, mk, 1], "z": P[fr, mk, 2],
                                "n_cams": 4}).sort_values("frame", kind="stable").reset_index(drop=True)
            cpu = []
            for _ in range(3):
                t0 = time.process_time()
                tracked = link_tracks(pts, rate)
                cpu.append(time.process_time() - t0)
            tracked["filled"] = False
            sw = switches(tracked, P)
            rows.append([layout, f"{rate:g}", len(pts), sw, f"{1e4 * sw / len(pts):.1f}",
                         int(tracked["track"].max()) + 1, M, f"{1e6 * min(cpu) / F:.0f}"])
    head = ["layout", "Hz", "marker-frames", "switches", "switches /10k", "tracks", "markers",
            "link us/frame (best of 3)"]
    return markdown_table(pd.DataFrame(rows, columns=head), index=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[30.0, 100.0, 200.0])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.2, 0.5])
    ap.add_argument("--quick", action="store_true", help="one rate, two noise levels")
    a = ap.parse_args()
    if a.quick:
        a.rates, a.noise = [100.0], [0.05, 0.5]
    print("## Real motion projected into an uneven studio (defaults throughout)\n")
    print(real_motion_table(tuple(a.rates), tuple(a.noise)), "\n")
    print("## Tracking the true positions (no reconstruction)\n")
    print(true_positions_table(tuple(a.rates)), "\n")


if __name__ == "__main__":
    main()
