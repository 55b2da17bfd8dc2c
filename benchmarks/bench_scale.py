"""``mocap triangulate DETECTIONS.parquet`` streamed: throughput and peak memory by take length and workers.

Usage::

    .venv/bin/python benchmarks/bench_scale.py                # 1,000 -> 100,000 frames, workers 1 and 2
    .venv/bin/python benchmarks/bench_scale.py --quick        # 200 and 1,000 frames
    .venv/bin/python benchmarks/bench_scale.py --frames 20000 --workers 1

A take of 50 markers (a grid 0.12 m apart, swaying through the volume, each
wobbling, 2 % of the samples hidden: gaps to fill) is projected into the 8
cameras of :func:`datasets.rigs.default_studio`
(:func:`datasets.projected.project_detections`: 0.05 px noise, 5 % dropout,
3 stray blobs a camera and frame), 1,000 frames at a time, and written as a
detections table sorted by frame in row groups. Each run is
``python -m studio triangulate TABLE --calibration cal.toml --out points.parquet --c3d take.c3d``
in a subprocess: its peak resident memory is the largest ``ru_maxrss`` of it
and its workers (``resource.getrusage(RUSAGE_CHILDREN)``), its CPU time theirs
(user + system, start-up, reading and writing included), its wall time the
clock's. The machine's load average (1 min) is printed with every run.

Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BLOCK = 1000


def moving_markers(frames: np.ndarray, n_markers: int, seed: int = 0) -> np.ndarray:
    """(len(frames), n_markers, 3) m: a swaying grid of wobbling markers, 2 % of samples hidden."""
    rng = np.random.default_rng(seed + int(frames[0]))
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, (1, n_markers, 1))
    side = int(np.ceil(np.sqrt(n_markers)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n_markers] * 0.12
    base = np.column_stack([g - g.mean(axis=0), np.full(n_markers, 1.0)])
    t = frames[:, None, None] / 100.0
    sway = np.concatenate([0.4 * np.sin(0.7 * t), 0.3 * np.cos(0.5 * t), 0.1 * np.sin(1.3 * t)], axis=2)
    pos = base[None] + sway + 0.01 * np.sin(3.0 * t + phase)
    pos[rng.random(pos.shape[:2]) < 0.02] = np.nan
    return pos


def write_take(folder: Path, n_frames: int, n_markers: int = 50) -> tuple[Path, Path]:
    """The detections table (row groups of <= 256k rows, sorted by frame) and the calibration."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from datasets.projected import ProjectionNoise, project_detections
    from datasets.rigs import default_studio

    rig = default_studio()
    cal = folder / "cal.toml"
    rig.save(cal)
    path = folder / f"detections_{n_frames}.parquet"
    writer = None
    next_id = 0
    for lo in range(0, n_frames, BLOCK):
        frames = np.arange(lo, min(lo + BLOCK, n_frames))
        take = project_detections(rig, moving_markers(frames, n_markers),
                                  ProjectionNoise(seed=lo))
        det = take.detections
        det["frame"] = det["frame"].to_numpy(np.int64) + lo
        det["blob_id"] = det["blob_id"].to_numpy(np.int64) + next_id
        next_id = int(det["blob_id"].max()) + 1
        det = det.sort_values("frame", kind="stable")
        t = pa.Table.from_pandas(det, preserve_index=False)
        if writer is None:
            writer = pq.ParquetWriter(path, t.schema)
        writer.write_table(t.cast(writer.schema), row_group_size=262_144)
    writer.close()
    return path, cal


def run(table: Path, cal: Path, workers: int, chunk: int, out: Path) -> dict:
    """One ``mocap triangulate`` in a subprocess: wall s, CPU s, peak RSS MB, its printed summary."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "studio", "triangulate", str(table), "--calibration", str(cal),
                        "--out", str(out / "points.parquet"), "--c3d", str(out / "take.c3d"), "--fps", "100",
                        "--workers", str(workers), "--chunk-frames", str(chunk), "--quiet"],
                       capture_output=True, text=True, env=env, cwd=out)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode:
        raise RuntimeError(p.stderr[-2000:])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = p.stdout.strip().splitlines()[-1]
    split = {k: float(v) for k, v in re.findall(r"CPU ([a-z ]+?) ([0-9.]+) s", summary)}
    return {"wall": wall, "cpu": cpu, "rss_mb": after.ru_maxrss / 1024, "load": load,
            "summary": summary, "split": split}


def plot(rows: list[dict], out: Path) -> None:
    """CPU ms a frame (split: reconstruct, link, fill gaps, rest) and peak RSS against take length."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted((r for r in rows if r["workers"] == 1), key=lambda r: r["frames"])
    n = np.array([r["frames"] for r in rows], float)
    parts = {k: np.array([1e3 * r["split"].get(k, 0.0) / r["frames"] for r in rows])
             for k in ("reconstruct", "link", "fill gaps")}
    parts["rest"] = np.array([1e3 * r["cpu"] / r["frames"] for r in rows]) - sum(parts.values())
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(n))
    bottom = np.zeros(len(n))
    for k, v in parts.items():
        a.bar(x, v, bottom=bottom, label=k)
        bottom += v
    a.axhline(1.0, color="k", ls="--", lw=1, label="target: reconstruct + track")
    a.set_xticks(x, [f"{int(v):,}" for v in n])
    a.set_xlabel("frames (8 cameras, 50 markers)")
    a.set_ylabel("CPU ms a frame")
    a.legend(fontsize=8)
    b.plot(n, [r["rss_mb"] for r in rows], "o-")
    b.axhline(1024, color="k", ls="--", lw=1, label="1 GB")
    b.set_xscale("log")
    b.set_xlabel("frames")
    b.set_ylabel("peak RSS, MB")
    b.set_ylim(0, 1100)
    b.legend(fontsize=8)
    fig.suptitle("mocap triangulate DETECTIONS.parquet, streamed (one worker)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="*", default=None)
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--chunk-frames", type=int, default=250, dest="chunk")
    ap.add_argument("--markers", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="200 and 1,000 frames")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file (for the plot)")
    ap.add_argument("--plot", nargs=2, metavar=("JSON", "PNG"), default=None,
                    help="only plot the rows of an earlier --json run")
    a = ap.parse_args(argv)
    if a.plot:
        plot(json.loads(Path(a.plot[0]).read_text()), Path(a.plot[1]))
        return
    sizes = a.frames or ([200, 1000] if a.quick else [1000, 10_000, 20_000, 100_000])
    print("| frames | workers | wall s | frames/s | CPU ms/frame | reconstruct | link | fill gaps | rest "
          "| peak RSS MB | load (1 min) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for n in sizes:
            table, cal = write_take(tmp, n, a.markers)
            for w in a.workers:
                r = run(table, cal, w, a.chunk, tmp)
                sp = r["split"]
                ms = {k: 1e3 * sp.get(k, float("nan")) / n for k in ("reconstruct", "link", "fill gaps")}
                rest = 1e3 * r["cpu"] / n - sum(ms.values())  # start-up, reading, writing, the pool
                print(f"| {n} | {w} | {r['wall']:.1f} | {n / r['wall']:.0f} | {1e3 * r['cpu'] / n:.2f} | "
                      f"{ms['reconstruct']:.2f} | {ms['link']:.2f} | {ms['fill gaps']:.2f} | {rest:.2f} | "
                      f"{r['rss_mb']:.0f} | {r['load']:.2f} |", flush=True)
                print(f"<!-- {r['summary']} -->", flush=True)
                rows.append({"frames": n, "workers": w, **{k: v for k, v in r.items() if k != "summary"}})
                if a.json:
                    Path(a.json).write_text(json.dumps(rows, indent=1))
            table.unlink()


if __name__ == "__main__":
    main()
