"""Tracking: identity switches on the real walk at 30/100/200 Hz, and tracking speed.

    python benchmarks/bench_tracks.py [--repeat 5] [--rate 200] [--rates 30 100 200]

Prints two Markdown tables.

Identities: the real Qualisys walk (55 markers, 200 Hz, resampled to each of
``--rates`` by cubic splines), fed as exact true positions, with 3D noise of
0.1 mm and 1 mm RMS (what 0.05 to 0.2 px of image noise gives in the
suite's studio), and 1 mm with 5 % of the samples dropped at random and 3
spurious points a frame (uniform in the walk's box). An *identity switch* is
a track whose nearest true marker changes: over each track's measured rows in
frame order, every pair of consecutive rows whose nearest true marker (in
their frame) differs counts one. "per 10k" is switches per 10,000
marker-frames (target at most 1). "left out" counts real markers' points in
no track (tracks shorter than ``min_length``: the tracker's breaks), "bad
fills" the filled rows nearer another marker than their track's.

Speed: One core (BLAS threads limited to one). The data are
the real Qualisys walk (55 markers, 340 frames at 200 Hz, or resampled to
``--rate``) plus the walk take's three rigid 4-marker clusters (67 markers,
the walk scene's count), the points of each frame shuffled. Variants add
occlusions (1% of the samples hidden, in runs of 2 to 8 frames) and ghost
points (2 a frame, uniform in the volume). "tracks" counts the tracks kept
(67 when every identity survives). Times are CPU times (``time.process_time``),
the best of ``--repeat`` runs; the machine is shared, so they are noisy. "link"
is :func:`link_tracks` on the whole table (its pandas sorting included), with
the compiled frame loop (``triangulate._track``) when it is built; "numpy loop"
the same with the numpy fallback.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import triangulate.track_step as track_step  # noqa: E402
from datasets.walking import load_c3d_markers, resample, rigid_clusters  # noqa: E402
from triangulate.gaps import fill_gaps  # noqa: E402
from triangulate.marker_sets import MarkerSet, label_tracks  # noqa: E402
from triangulate.tracks import (  # noqa: E402
    TrackerConfig,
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


def identity_switches(tracked: pd.DataFrame, truth: np.ndarray) -> int:
    """Tracks whose nearest true marker changes, counted over consecutive measured rows of a track.

    ``truth`` (n_frames, n_markers, 3) m; rows with ``track = -1`` or ``filled`` are not counted.
    """
    rows = tracked[tracked["track"] >= 0]
    if "filled" in rows.columns:
        rows = rows[~rows["filled"].to_numpy(bool)]
    t, near = _nearest(rows, truth)
    order = np.lexsort((rows["frame"].to_numpy(), t))
    t, near = t[order], near[order]
    return int(np.sum((t[1:] == t[:-1]) & (near[1:] != near[:-1])))


def _nearest(rows: pd.DataFrame, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(truth[rows["frame"].to_numpy()] - rows[["x", "y", "z"]].to_numpy()[:, None], axis=2)
    return rows["track"].to_numpy(), np.argmin(np.where(np.isfinite(d), d, np.inf), axis=1)


def bad_fills(tracked: pd.DataFrame, truth: np.ndarray) -> int:
    """Filled rows nearest to another true marker than the one most of their track's rows are."""
    measured = tracked[(tracked["track"] >= 0) & ~tracked["filled"].to_numpy(bool)]
    t, near = _nearest(measured, truth)
    own = pd.Series(near).groupby(t).agg(lambda v: v.mode().iloc[0])
    filled = tracked[tracked["filled"].to_numpy(bool)]
    if len(filled) == 0:
        return 0
    ft, fnear = _nearest(filled, truth)
    return int(np.sum(own.loc[ft].to_numpy() != fnear))


def noisy(pos: np.ndarray, rng: np.random.Generator, noise_m: float, dropout: float,
          spurious: float) -> tuple[pd.DataFrame, int]:
    """Points table of ``pos`` with noise, dropouts and spurious points; and the real points' count."""
    fr, mk = np.nonzero(rng.random(pos.shape[:2]) >= dropout)
    xyz = pos[fr, mk] + rng.normal(0.0, noise_m / np.sqrt(3), (len(fr), 3))
    parts = [pd.DataFrame({"frame": fr, "truth": mk, "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})]
    if spurious:
        gf = np.repeat(np.arange(len(pos)), rng.poisson(spurious, len(pos)))
        lo, hi = pos.reshape(-1, 3).min(axis=0), pos.reshape(-1, 3).max(axis=0)
        g = rng.uniform(lo, hi, (len(gf), 3))
        parts.append(pd.DataFrame({"frame": gf, "truth": -1, "x": g[:, 0], "y": g[:, 1], "z": g[:, 2]}))
    df = pd.concat(parts, ignore_index=True).sample(frac=1.0, random_state=2)
    return df.sort_values("frame", kind="stable").reset_index(drop=True), len(fr)


def identity_table(rates: list[float], repeat: int) -> None:
    walk = load_c3d_markers()
    cfg = TrackerConfig()
    print(f"Identities on the real walk ({len(walk.labels)} markers, {walk.n_frames / walk.rate_hz:.2f} s), "
          f"default TrackerConfig\n")
    print("| rate Hz | condition | marker-frames | switches | per 10k | tracks | left out | "
          "filled | bad fills | link frames/s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for rate in rates:
        pos = walk.positions if rate == walk.rate_hz else resample(walk, rate).positions
        for name, noise, drop, spur in (("true positions", 0.0, 0.0, 0.0), ("0.1 mm noise", 1e-4, 0.0, 0.0),
                                        ("1 mm noise", 1e-3, 0.0, 0.0),
                                        ("1 mm, 5 % dropped, 3 spurious/frame", 1e-3, 0.05, 3.0)):
            df, _ = noisy(pos, np.random.default_rng(0), noise, drop, spur)
            t_link, linked = best(lambda df=df, rate=rate: link_tracks(df, rate, cfg), repeat)
            filled = fill_gaps(linked, cfg)
            n_mf = pos.shape[0] * pos.shape[1]
            sw = identity_switches(linked, pos)
            left = int(((linked["track"] < 0) & (linked["truth"] >= 0)).sum())
            print(f"| {rate:g} | {name} | {n_mf} | {sw} | {1e4 * sw / n_mf:.2f} | "
                  f"{int(linked['track'].max()) + 1} | {left} | {int(filled['filled'].sum())} | "
                  f"{bad_fills(filled, pos)} | {len(pos) / t_link:.0f} |")
    print()


def best(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rate", type=float, default=200.0, help="speed table frame rate, Hz (default 200)")
    ap.add_argument("--rates", type=float, nargs="*", default=[30.0, 100.0, 200.0],
                    help="frame rates of the identity table, Hz (none: skip it)")
    args = ap.parse_args()
    if args.rates:
        identity_table(args.rates, args.repeat)
    pos, sets = walk_positions(args.rate)
    n_frames = len(pos)
    cfg = TrackerConfig()
    print(f"Tracking speed, {pos.shape[1]} markers (walk + 3 clusters), {n_frames} frames at "
          f"{args.rate:g} Hz, one core, best of {args.repeat}\n")
    print("| case | points / frame | link (frames/s) | link (us / frame) | numpy loop (frames/s) | "
          "fill gaps (ms) | label 3 sets (ms) | tracks |")
    print("|---|---|---|---|---|---|---|---|")
    for name, hidden, ghosts in (("all seen", 0.0, 0.0), ("1% hidden", 0.01, 0.0),
                                 ("1% hidden + 2 ghosts/frame", 0.01, 2.0)):
        df = table(pos, np.random.default_rng(0), hidden, ghosts)
        t_link, linked = best(lambda df=df: link_tracks(df, args.rate, cfg), args.repeat)
        kernel, track_step._track = track_step._track, None
        try:
            t_np, _ = best(lambda df=df: link_tracks(df, args.rate, cfg), max(1, args.repeat // 2))
        finally:
            track_step._track = kernel
        t_fill, filled = best(lambda linked=linked: fill_gaps(linked, cfg), args.repeat)
        t_label, _ = best(lambda filled=filled: label_tracks(filled, sets), max(1, args.repeat // 2))
        n_tracks = int(linked["track"].max()) + 1
        print(f"| {name} | {len(df) / n_frames:.1f} | {n_frames / t_link:.0f} | "
              f"{1e6 * t_link / n_frames:.0f} | {n_frames / t_np:.0f} | {1e3 * t_fill:.1f} | "
              f"{1e3 * t_label:.1f} | {n_tracks} |")


if __name__ == "__main__":
    main()
