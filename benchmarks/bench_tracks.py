"""Tracking speed: frames per second of linking, and the cost of gap filling and labelling.

    python benchmarks/bench_tracks.py [--repeat 5] [--rate 200]

Prints a Markdown table. One core (BLAS threads limited to one). The data are
the real Qualisys walk (55 markers, 340 frames at 200 Hz, or resampled to
``--rate``) plus the walk take's three rigid 4-marker clusters (67 markers,
the walk scene's count), the points of each frame shuffled. Variants add
occlusions (1% of the samples hidden, in runs of 2 to 8 frames) and ghost
points (2 a frame, uniform in the volume). "tracks" counts the tracks kept
(67 when every identity survives). Times are the best of ``--repeat`` runs;
the machine is shared, so they are noisy.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from datasets.walking import load_c3d_markers, resample, rigid_clusters  # noqa: E402
from triangulate.marker_sets import MarkerSet, label_tracks  # noqa: E402
from triangulate.tracks import (  # noqa: E402
    TrackerConfig,
    fill_gaps,
    link_tracks,
)


def walk_positions(rate_hz: float, seed: int = 0) -> tuple[np.ndarray, list[MarkerSet]]:
    walk = load_c3d_markers()
    if rate_hz != walk.rate_hz:
        walk = resample(walk, rate_hz)
    clusters = rigid_clusters(walk.n_frames, rate_hz, seed)
    pos = np.concatenate([walk.positions, clusters.positions], axis=1)
    sets = [MarkerSet.from_positions(f"C{i}", clusters.labels[4 * i:4 * i + 4],
                                     clusters.positions[0, 4 * i:4 * i + 4]) for i in range(3)]
    return pos, sets


def table(pos: np.ndarray, rng: np.random.Generator, hidden: float, ghosts: float) -> pd.DataFrame:
    n_frames, n_markers = pos.shape[:2]
    visible = np.ones((n_frames, n_markers), dtype=bool)
    n_runs = int(hidden * n_frames * n_markers / 5)
    for m, a, length in zip(rng.integers(0, n_markers, n_runs), rng.integers(0, n_frames - 8, n_runs),
                            rng.integers(2, 9, n_runs)):
        visible[a:a + length, m] = False
    fr, mk = np.nonzero(visible)
    parts = [pd.DataFrame({"frame": fr, "x": pos[fr, mk, 0], "y": pos[fr, mk, 1], "z": pos[fr, mk, 2]})]
    if ghosts:
        gf = np.repeat(np.arange(n_frames), rng.poisson(ghosts, n_frames))
        lo, hi = pos.reshape(-1, 3).min(axis=0), pos.reshape(-1, 3).max(axis=0)
        g = rng.uniform(lo, hi, (len(gf), 3))
        parts.append(pd.DataFrame({"frame": gf, "x": g[:, 0], "y": g[:, 1], "z": g[:, 2]}))
    df = pd.concat(parts, ignore_index=True).sample(frac=1.0, random_state=1)
    df = df.sort_values("frame", kind="stable").reset_index(drop=True)
    df["point"] = df.groupby("frame").cumcount()
    df["n_cams"], df["rms_px"] = 4, 0.1
    return df


def best(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rate", type=float, default=200.0, help="frame rate, Hz (default 200)")
    args = ap.parse_args()
    pos, sets = walk_positions(args.rate)
    n_frames = len(pos)
    cfg = TrackerConfig()
    print(f"Tracking speed, {pos.shape[1]} markers (walk + 3 clusters), {n_frames} frames at "
          f"{args.rate:g} Hz, one core, best of {args.repeat}\n")
    print("| case | points / frame | link (frames/s) | link (us / frame) | fill gaps (ms) | "
          "label 3 sets (ms) | tracks |")
    print("|---|---|---|---|---|---|---|")
    for name, hidden, ghosts in (("all seen", 0.0, 0.0), ("1% hidden", 0.01, 0.0),
                                 ("1% hidden + 2 ghosts/frame", 0.01, 2.0)):
        df = table(pos, np.random.default_rng(0), hidden, ghosts)
        t_link, linked = best(lambda df=df: link_tracks(df, args.rate, cfg), args.repeat)
        t_fill, filled = best(lambda linked=linked: fill_gaps(linked, cfg), args.repeat)
        t_label, _ = best(lambda filled=filled: label_tracks(filled, sets), max(1, args.repeat // 2))
        n_tracks = int(linked["track"].max()) + 1
        print(f"| {name} | {len(df) / n_frames:.1f} | {n_frames / t_link:.0f} | "
              f"{1e6 * t_link / n_frames:.0f} | {1e3 * t_fill:.1f} | {1e3 * t_label:.1f} | "
              f"{n_tracks} |")


if __name__ == "__main__":
    main()
