"""``mocap triangulate DETECTIONS.parquet`` streamed: throughput and peak memory by take length and workers.

Usage::

    .venv/bin/python benchmarks/bench_scale.py                # 1,000 -> 100,000 frames, workers 1 and 2
    .venv/bin/python benchmarks/bench_scale.py --quick        # 200 and 1,000 frames
    .venv/bin/python benchmarks/bench_scale.py --frames 20000 --workers 1
    .venv/bin/python benchmarks/bench_scale.py --labelling 20000 100000   # label_tracks' peak memory
    .venv/bin/python benchmarks/bench_scale.py --images 100 500 2000 --workers 1 --before ../old-checkout
    .venv/bin/python benchmarks/bench_scale.py --overheads    # a second worker's start-up and pickling
    .venv/bin/python benchmarks/bench_scale.py --cores        # what the machine's cores give together
    .venv/bin/python benchmarks/bench_scale.py --run-images 100 500 2000 --before ../old-checkout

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

``--labelling`` measures :func:`triangulate.label_tracks`' peak memory
(``tracemalloc``) on the take's tracks, and the streamed run's way
(:func:`triangulate.marker_sets.label_positions` on the trajectories);
``--images`` renders small image takes once (:func:`write_images`) and runs
``mocap detect`` on the first N frames (and, with ``--before``, another
checkout's suite on the same takes); ``--run-images`` runs ``mocap run`` (every
stage, the report and the recording with its images) on those takes, each run's
peak memory its own (:func:`measured`: a launcher process that waits for it alone).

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
    p = subprocess.run([sys.executable, "-m", "studio", "-v", "triangulate", str(table),
                        "--calibration", str(cal),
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
    # a forkserver's processes are its children, not the command's: it reports their CPU
    cpu += split.get("pool processes", 0.0)
    pool = re.findall(r"reconstruction: .*", p.stderr)
    return {"wall": wall, "cpu": cpu, "rss_mb": after.ru_maxrss / 1024, "load": load,
            "summary": summary + (f"; {pool[-1]}" if pool else ""), "split": split}


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of a running process, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pool_overheads(n_frames: int = 1000, n_markers: int = 50) -> list[tuple[str, str]]:
    """What a second worker costs, measured in this process: start-up, bytes pickled, pickling CPU.

    The take of :func:`write_take`; its 50-frame blocks
    (:data:`triangulate.stream.RECONSTRUCT_FRAMES`) as the pool's tasks
    ``(rig, detections, options)`` and their results
    (``(Reconstruction, seconds, pid)``), pickled as ``ProcessPoolExecutor``
    does (protocol 5); a spawned worker's imports (a subprocess importing
    :mod:`triangulate.stream`: its CPU); a :class:`studio.executors.LocalPool`
    of 1 process: wall seconds until it answers, and the CPU of its
    forkserver (its imports) and of the forked process.
    """
    import pickle
    from dataclasses import replace

    import pandas as pd

    from calib import Rig
    from studio.config import RunConfig
    from studio.executors import LocalPool
    from triangulate.stream import NOISE_FRAMES, RECONSTRUCT_FRAMES, _reconstruct_chunk, noise_scale

    rows: list[tuple[str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        table, cal = write_take(Path(tmp), n_frames, n_markers)
        det = pd.read_parquet(table)
        rig = Rig.load(cal)
    opts = RunConfig().reconstruct_options()
    c = time.process_time()
    opts = replace(opts, noise_scale=noise_scale(rig, det[det["frame"] < NOISE_FRAMES], opts))
    rows.append((f"the noise sample ({NOISE_FRAMES} frames, in this process before any block)",
                 f"{time.process_time() - c:.2f} s CPU"))
    f = det["frame"].to_numpy()
    sent = got = 0
    t_dump = t_load = t_rec = 0.0
    n_blocks = 0
    for lo in range(0, n_frames, RECONSTRUCT_FRAMES):
        block = det[(f >= lo) & (f < lo + RECONSTRUCT_FRAMES)]
        c = time.process_time()
        task = pickle.dumps((rig, block, opts), protocol=5)
        t_dump += time.process_time() - c
        c = time.process_time()
        pickle.loads(task)
        t_load += time.process_time() - c
        result = _reconstruct_chunk(rig, block, opts)
        t_rec += result[1]
        c = time.process_time()
        back = pickle.dumps(result, protocol=5)
        t_dump += time.process_time() - c
        c = time.process_time()
        pickle.loads(back)
        t_load += time.process_time() - c
        sent += len(task)
        got += len(back)
        n_blocks += 1
    rows += [("blocks (50 frames)", f"{n_blocks}"),
             ("bytes a block: task / result",
              f"{sent / n_blocks / 1e6:.2f} MB / {got / n_blocks / 1e6:.2f} MB"),
             ("reconstruct CPU a block", f"{1e3 * t_rec / n_blocks:.1f} ms"),
             ("pickling CPU a block (both ways, dump + load)",
              f"{1e3 * (t_dump + t_load) / n_blocks:.1f} ms ({100 * (t_dump + t_load) / t_rec:.1f} % of its "
              "reconstruction)")]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import triangulate.stream, studio.config"], check=True,
                   env=dict(os.environ, PYTHONPATH=str(ROOT)))
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    rows.append(("a spawned worker's imports (triangulate.stream)",
                 f"{(after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime):.2f} s CPU, "
                 f"{time.perf_counter() - t0:.2f} s wall"))
    for k in (1, 2):
        t0 = time.perf_counter()
        pool = LocalPool(1, ("triangulate.stream", "studio.config"))
        pool.wait_ready()
        up = time.perf_counter() - t0
        cpu = pool.cpu_seconds()
        pool.shutdown()
        which = "first: the forkserver starts" if k == 1 else "second: forked at once"
        rows.append((f"LocalPool(1) up ({which})",
                     f"{up:.2f} s wall; the forkserver's and its process's CPU {cpu:.2f} s"))
    t0 = time.perf_counter()
    pool = LocalPool(1, method="fork")  # mocap triangulate's (studio.streaming.POOL_METHOD)
    pool.wait_ready()
    up = time.perf_counter() - t0
    forked = sum(_proc_cpu(pid) for pid in pool._processes)
    t0 = time.perf_counter()
    pool.shutdown()
    rows.append(("LocalPool(1, method='fork') up, and shut down",
                 f"{up:.2f} s wall, its process's CPU {forked:.2f} s; shut down in "
                 f"{time.perf_counter() - t0:.2f} s"))
    rows.append(("load (1 min)", f"{os.getloadavg()[0]:.2f}"))
    return rows


IMAGE_SIZE = (640, 512)
"""Images of the image-level runs, px (small: the bench measures memory against frames, not pixels)."""


def write_images(folder: Path, n_frames: int, n_markers: int = 50) -> Path:
    """A folder of per-camera image subfolders: the bench's markers as bright spots, 8 small cameras.

    :func:`datasets.rigs.default_studio` at :data:`IMAGE_SIZE`; each
    projected marker (and stray) a Gaussian spot (sigma 1.2 px, 200 DN) on a
    10 DN background with 1.5 DN noise (7 noise fields, reused); BMP files
    (PNG's encoding of noise took 40-120 ms an image here, BMP 8 ms); a ``rig.toml`` beside the cameras.
    """
    import cv2

    from datasets.projected import ProjectionNoise, project_detections
    from datasets.rigs import default_studio

    rig = default_studio(size=IMAGE_SIZE)
    folder.mkdir(parents=True, exist_ok=True)
    rig.save(folder / "rig.toml")
    w, h = IMAGE_SIZE
    yy, xx = np.mgrid[-4:5, -4:5]
    rng = np.random.default_rng(0)
    backgrounds = [10.0 + rng.normal(0.0, 1.5, (h, w)) for _ in range(7)]  # reused: rendering stays cheap
    names = list(rig.names)
    for cam in names:
        (folder / cam).mkdir(exist_ok=True)
    for lo in range(0, n_frames, BLOCK):
        frames = np.arange(lo, min(lo + BLOCK, n_frames))
        det = project_detections(rig, moving_markers(frames, n_markers),
                                 ProjectionNoise(seed=lo, noise_px=0.0, spurious_per_camera=1.0)).detections
        key = det["frame"].to_numpy(np.int64) * len(names) + \
            det["camera"].astype(str).map({c: i for i, c in enumerate(names)}).to_numpy(np.int64)
        order = np.argsort(key, kind="stable")
        key, xy = key[order], det[["x", "y"]].to_numpy(np.float64)[order]
        bounds = np.searchsorted(key, np.arange(len(frames) * len(names) + 1))
        for k in range(len(frames)):
            for ci, cam in enumerate(names):
                img = backgrounds[(lo + k + ci) % len(backgrounds)].copy()
                g = k * len(names) + ci
                for x, y in xy[bounds[g]:bounds[g + 1]]:
                    cx, cy = int(round(x)), int(round(y))
                    if 4 <= cx < w - 4 and 4 <= cy < h - 4:
                        img[cy - 4:cy + 5, cx - 4:cx + 5] += 200.0 * np.exp(
                            -((xx + cx - x) ** 2 + (yy + cy - y) ** 2) / (2 * 1.2 ** 2))
                cv2.imwrite(str(folder / cam / f"{lo + k:06d}.bmp"), np.clip(img, 0, 255).astype(np.uint8))
    return folder


def image_take(images: Path, folder: Path, n_frames: int) -> Path:
    """The first ``n_frames`` frames of :func:`write_images`' folder (symbolic links), as a take."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "rig.toml").write_bytes((images / "rig.toml").read_bytes())
    for cam in sorted(p for p in images.iterdir() if p.is_dir()):
        (folder / cam.name).mkdir(exist_ok=True)
        for f in range(n_frames):
            name = f"{f:06d}.bmp"
            (folder / cam.name / name).symlink_to(cam / name)
    return folder


def run_detect(take: Path, out: Path, workers: int, code: Path = ROOT) -> dict:
    """``mocap detect TAKE --out det.parquet`` in a subprocess (the suite at ``code``): wall, CPU, RSS."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=str(code))
    p = subprocess.run([sys.executable, "-m", "studio", "detect", str(take), "--out", str(out),
                        "--workers", str(workers), "--quiet"],
                       capture_output=True, text=True, env=env, cwd=code)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode:
        raise RuntimeError(p.stderr[-2000:])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall": wall, "cpu": cpu, "rss_mb": after.ru_maxrss / 1024, "load": load,
            "summary": p.stdout.strip().splitlines()[0]}


_LAUNCHER = """
import json, resource, subprocess, sys
p = subprocess.run(sys.argv[1:], capture_output=True, text=True)
u = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"rc": p.returncode, "out": p.stdout, "err": p.stderr[-2000:], "rss_kb": u.ru_maxrss,
                  "cpu": u.ru_utime + u.ru_stime}))
"""


def measured(cmd: list[str], env: dict, cwd: Path) -> dict:
    """``cmd`` run by a launcher process of its own: wall s, CPU s and peak RSS MB of it alone.

    ``RUSAGE_CHILDREN``'s ``ru_maxrss`` is the largest of every child waited
    for, so in the bench's own process a run would report an earlier, larger
    one's peak; the launcher waits for this command only.
    """
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], capture_output=True, text=True, env=env,
                       cwd=cwd)
    wall = time.perf_counter() - t0
    r = json.loads(p.stdout.strip().splitlines()[-1])
    if r["rc"]:
        raise RuntimeError(r["err"])
    return {"wall": wall, "cpu": r["cpu"], "rss_mb": r["rss_kb"] / 1024, "load": load, "stdout": r["out"]}


def run_mocap_run(take: Path, out: Path, code: Path = ROOT, workers: int = 1) -> dict:
    """``mocap run TAKE --calibration TAKE/rig.toml --out-dir OUT`` (the suite at ``code``), measured."""
    config = out.parent / f"{out.name}.toml"
    config.write_text("[run]\nfps = 100.0\n")
    env = dict(os.environ, PYTHONPATH=str(code))
    r = measured([sys.executable, "-m", "studio", "run", str(take), "--calibration", str(take / "rig.toml"),
                  "--out-dir", str(out), "--config", str(config), "--workers", str(workers), "--quiet"],
                 env, code)
    r["summary"] = r["stdout"].strip().splitlines()[0]
    return r


def labelling_memory(n_frames: int, n_markers: int = 50) -> dict:
    """Peak memory (tracemalloc: Python and numpy) of :func:`triangulate.label_tracks` on a take's tracks.

    The bench's markers, one unbroken track each (2 % of samples hidden), as
    the streamed run hands them to ``label_tracks`` between its passes
    (frame, track, x, y, z, filled), labelled by a marker set of the grid
    (tolerance 2 cm: the markers wobble 1 cm, so every pair is in the exact
    percentile search, the costly case). Returns points, peak MB, bytes a
    point, seconds and the markers labelled.
    """
    import tracemalloc

    import pandas as pd

    from triangulate.marker_sets import MarkerSet, label_tracks

    frames = np.arange(n_frames)
    pos = moving_markers(frames, n_markers)
    seen = np.isfinite(pos[..., 0])
    f, t = np.nonzero(seen)
    points = pd.DataFrame({"frame": f.astype(np.int64), "track": t.astype(np.int64), "x": pos[f, t, 0],
                           "y": pos[f, t, 1], "z": pos[f, t, 2], "filled": np.zeros(len(f), bool)})
    del pos, seen, f, t
    base = moving_markers(np.zeros(1, np.int64), n_markers)[0]
    base = np.where(np.isfinite(base), base, moving_markers(np.ones(1, np.int64), n_markers)[0])
    ms = MarkerSet.from_positions("grid", [f"m{i}" for i in range(n_markers)], base, tolerance_m=0.02)
    tracemalloc.start()
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    out = label_tracks(points, [ms])
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    labelled = int((out.drop_duplicates("track")["label"] != "").sum())
    del out
    # the streamed run's way (triangulate.stream.ChunkTracker): the trajectories filled from the
    # spool's row groups, then label_positions; its peak includes the (F, T, 3) array
    from triangulate.marker_sets import label_positions

    f, t = points["frame"].to_numpy(), points["track"].to_numpy()
    xyz = points[["x", "y", "z"]].to_numpy()
    base_mem = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    pos = np.full((int(f.max()) - int(f.min()) + 1, int(t.max()) + 1, 3), np.nan)
    pos[f - f.min(), t] = xyz
    lab, _ = label_positions(pos, [ms])
    streamed = tracemalloc.get_traced_memory()[1] - base_mem
    tracemalloc.stop()
    assert int((lab != "").sum()) == labelled
    return {"frames": n_frames, "points": len(points), "peak_mb": peak / 2**20,
            "bytes_a_point": peak / len(points), "seconds": seconds, "labelled": labelled,
            "streamed_mb": streamed / 2**20, "streamed_bytes_a_point": streamed / len(points)}


def labelling_blocks_memory(n_frames: int, n_markers: int = 50, check_below: int = 20_001) -> dict:
    """Peak memory (tracemalloc) of :func:`triangulate.marker_sets.label_position_blocks` on the tracks.

    The take, tracks and marker set of :func:`labelling_memory`; the
    trajectories handed over a block of :data:`BLOCK` frames at a time, each
    block built from the points (as the streamed run builds them from its
    spool's row groups), so the peak is the labelling's working memory above
    the points. Below ``check_below`` frames the labels are checked against
    :func:`~triangulate.marker_sets.label_positions` on the whole trajectories.
    """
    import tracemalloc

    from triangulate.marker_sets import MarkerSet, label_position_blocks, label_positions

    frames = np.arange(n_frames)
    pos = moving_markers(frames, n_markers)
    seen = np.isfinite(pos[..., 0])
    f, t = np.nonzero(seen)
    xyz = pos[f, t]
    del pos, seen
    base = moving_markers(np.zeros(1, np.int64), n_markers)[0]
    base = np.where(np.isfinite(base), base, moving_markers(np.ones(1, np.int64), n_markers)[0])
    ms = MarkerSet.from_positions("grid", [f"m{i}" for i in range(n_markers)], base, tolerance_m=0.02)
    starts = np.searchsorted(f, np.arange(0, n_frames + BLOCK, BLOCK))

    def blocks():
        for k in range(len(starts) - 1):
            lo, hi = starts[k], starts[k + 1]
            if k * BLOCK >= n_frames:
                return
            b = np.full((min(BLOCK, n_frames - k * BLOCK), n_markers, 3), np.nan)
            b[f[lo:hi] - k * BLOCK, t[lo:hi]] = xyz[lo:hi]
            yield b

    tracemalloc.start()
    base_mem = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    lab, _ = label_position_blocks(blocks, n_markers, [ms])
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - base_mem
    tracemalloc.stop()
    same = None
    if n_frames < check_below:
        whole = np.full((n_frames, n_markers, 3), np.nan)
        whole[f, t] = xyz
        same = label_positions(whole, [ms])[0].tolist() == lab.tolist()
    return {"frames": n_frames, "points": len(f), "peak_mb": peak / 2**20, "bytes_a_point": peak / len(f),
            "seconds": seconds, "labelled": int((lab != "").sum()), "same": same}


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


def _spin(n: int) -> tuple[float, float]:
    """A pure-Python loop: (CPU s, wall s)."""
    t, w = time.process_time(), time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i
    return time.process_time() - t, time.perf_counter() - w


def core_ceiling(n: int = 20_000_000) -> list[tuple[str, str]]:
    """What this machine's cores give: the same CPU-bound loop alone, then one a core at once.

    On a machine whose cores are shared (SMT siblings, a hypervisor's time slices), two
    processes each run slower than one alone; the pool's speed-up can be no better than this.
    """
    from concurrent.futures import ProcessPoolExecutor

    alone = min(_spin(n)[1] for _ in range(2))
    k = os.cpu_count() or 1
    with ProcessPoolExecutor(k) as pool:
        w = time.perf_counter()
        walls = [r[1] for r in pool.map(_spin, [n] * k)]
        together = time.perf_counter() - w
    return [("cores", str(k)), ("the loop alone, wall s", f"{alone:.2f}"),
            (f"{k} loops at once, each, wall s", " / ".join(f"{x:.2f}" for x in walls)),
            ("throughput of all cores over one", f"{k * alone / together:.2f}"),
            ("ceiling of a pool's speed-up, share of linear", f"{alone / together:.0%}")]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="*", default=None)
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--chunk-frames", type=int, default=250, dest="chunk")
    ap.add_argument("--markers", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="200 and 1,000 frames")
    ap.add_argument("--images", type=int, nargs="*", default=None, metavar="FRAMES",
                    help="only run mocap detect on image takes of these lengths (rendered once, small)")
    ap.add_argument("--run-images", type=int, nargs="*", default=None, metavar="FRAMES", dest="run_images",
                    help="only run mocap run (every stage, report, recording) on image takes of these"
                    " lengths")
    ap.add_argument("--before", default=None, metavar="CHECKOUT",
                    help="with --images / --run-images: also run the suite of this checkout (the code "
                    "before)")
    ap.add_argument("--labelling", type=int, nargs="*", default=None, metavar="FRAMES",
                    help="only measure label_tracks' peak memory on takes of these lengths")
    ap.add_argument("--blocks-only", action="store_true", dest="blocks_only",
                    help="with --labelling: only the labelling in blocks (label_position_blocks)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file (for the plot)")
    ap.add_argument("--plot", nargs=2, metavar=("JSON", "PNG"), default=None,
                    help="only plot the rows of an earlier --json run")
    ap.add_argument("--overheads", action="store_true",
                    help="only measure what a second worker costs (start-up, bytes pickled, pickling CPU)")
    ap.add_argument("--cores", action="store_true",
                    help="only measure what the machine's cores give together (a CPU-bound loop)")
    a = ap.parse_args(argv)
    if a.cores:
        print("| machine | measured |\n|---|---|")
        for k, v in core_ceiling():
            print(f"| {k} | {v} |", flush=True)
        return
    if a.overheads:
        print("| cost | measured |\n|---|---|")
        for k, v in pool_overheads(max(a.frames or [1000]), a.markers):
            print(f"| {k} | {v} |", flush=True)
        return
    if a.plot:
        plot(json.loads(Path(a.plot[0]).read_text()), Path(a.plot[1]))
        return
    if a.images:
        print("| frames | images | code | wall s | images/s | CPU ms/image | peak RSS MB | load (1 min) |")
        print("|---:|---:|---|---:|---:|---:|---:|---:|")
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            images = write_images(tmp / "images", max(a.images), a.markers)
            for n in sorted(a.images):
                take = image_take(images, tmp / f"take_{n}", n)
                codes = [("this", ROOT)] + ([("before", Path(a.before))] if a.before else [])
                for name, code in codes:
                    for w in a.workers:
                        r = run_detect(take, tmp / f"det_{n}_{name}_{w}.parquet", w, code)
                        n_img = 8 * n
                        who = f"{name}, {w} worker{'s' if w > 1 else ''}"
                        print(f"| {n} | {n_img} | {who} | {r['wall']:.1f} | {n_img / r['wall']:.0f} | "
                              f"{1e3 * r['cpu'] / n_img:.2f} | {r['rss_mb']:.0f} | {r['load']:.2f} |",
                              flush=True)
                        print(f"<!-- {r['summary']} -->", flush=True)
        return
    if a.run_images:
        print("| frames | images | code | wall s | frames/s | CPU ms/frame | peak RSS MB | load (1 min) |")
        print("|---:|---:|---|---:|---:|---:|---:|---:|")
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            images = write_images(tmp / "images", max(a.run_images), a.markers)
            for n in sorted(a.run_images):
                take = image_take(images, tmp / f"take_{n}", n)
                codes = [("this", ROOT)] + ([("before", Path(a.before).resolve())] if a.before else [])
                for name, code in codes:
                    r = run_mocap_run(take, tmp / f"run_{n}_{name}", code)
                    print(f"| {n} | {8 * n} | {name} | {r['wall']:.1f} | {n / r['wall']:.1f} | "
                          f"{1e3 * r['cpu'] / n:.1f} | {r['rss_mb']:.0f} | {r['load']:.2f} |", flush=True)
                    print(f"<!-- {r['summary']} -->", flush=True)
        return
    if a.labelling and a.blocks_only:
        print("| frames | points | label_position_blocks peak MB | bytes a point | s | markers labelled "
              "| labels = label_positions' |")
        print("|---:|---:|---:|---:|---:|---:|---|")
        for n in a.labelling:
            r = labelling_blocks_memory(n, a.markers)
            same = "not checked" if r["same"] is None else ("yes" if r["same"] else "NO")
            print(f"| {n} | {r['points']} | {r['peak_mb']:.0f} | {r['bytes_a_point']:.1f} | "
                  f"{r['seconds']:.1f} | {r['labelled']} | {same} |", flush=True)
        return
    if a.labelling:
        print("| frames | points | label_tracks peak MB | bytes a point | s | markers labelled "
              "| streamed peak MB | bytes a point |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|")
        for n in a.labelling:
            r = labelling_memory(n, a.markers)
            print(f"| {n} | {r['points']} | {r['peak_mb']:.0f} | {r['bytes_a_point']:.0f} | "
                  f"{r['seconds']:.1f} | {r['labelled']} | {r['streamed_mb']:.0f} | "
                  f"{r['streamed_bytes_a_point']:.0f} |", flush=True)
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
