"""Per-frame costs and a Dask LocalCluster's cost per take: the inputs of docs/scale.md's archive sum.

    python benchmarks/bench_cluster.py [--frames 10] [--takes 4]

Simulates the walk (8 cameras, 1280 x 1024, 120 Hz, 67 markers) once to a
temporary folder and measures, in this process (CPU seconds, one core):

- detection, ms an image, at the default estimator (``grey_com_bg``, noise threshold);
- reconstruction + tracking, ms a frame (``reconstruct_stage`` + ``track_stage``).

Then it copies the take ``--takes`` times into a session and runs
``run_batch`` on it serially in this process and on a warm
``distributed.LocalCluster`` of one worker process (the same work, one at a
time): the difference of the wall times a take is the cluster's overhead per
take (sending the task, the worker's run, the result back). The cluster's
start, and the first run's extra time (the worker importing the suite), are
printed too. Prints Markdown tables. The machine is shared: CPU times are
steadier than wall times.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--takes", type=int, default=4)
    args = ap.parse_args()

    import distributed

    from datasets.simulate import simulate
    from datasets.takes import open_take
    from studio.batch import run_batch
    from studio.config import RunConfig
    from studio.inputs import take_config
    from studio.pipeline import detect_stage, reconstruct_stage, track_stage

    base = RunConfig.from_toml('[recording]\nenabled = false\n[detect]\ncompare = ["grey_com_bg"]\n')
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sim = simulate("walk", tmp / "walk", frames=args.frames, seed=3, workers=1, progress=False)
        cal = sim.rig.save(tmp / "cal.toml")
        take = open_take(tmp / "walk")
        config = take_config(take, base)
        n_img = len(take) * len(take.cameras)
        c = time.process_time()
        det = detect_stage(take, config, workers=1, progress=False)["grey_com_bg"]
        det_ms = 1000 * (time.process_time() - c) / n_img
        c = time.process_time()
        s3 = reconstruct_stage(take.rig, det, config, progress=False)
        track_stage(s3.points, config)
        rec_ms = 1000 * (time.process_time() - c) / len(take)
        print(f"{len(take)} frames x {len(take.cameras)} cameras, {len(det) / n_img:.1f} blobs an image, "
              f"{len(s3.points) / len(take):.1f} points a frame\n")
        print("| cost (one core) | ms |\n|---|---|")
        print(f"| detection, an image (grey_com_bg) | {det_ms:.1f} |")
        print(f"| reconstruction + tracking, a frame | {rec_ms:.2f} |\n")

        sess = tmp / "session"
        for i in range(args.takes):
            shutil.copytree(tmp / "walk", sess / f"take{i:02d}")
        t = time.perf_counter()
        run_batch(sess, cal, tmp / "serial", base, workers=1)
        serial = time.perf_counter() - t
        t = time.perf_counter()
        with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                      dashboard_address=":0", silence_logs=logging.ERROR) as cluster:
            start = time.perf_counter() - t
            walls = []
            for k in range(2):
                t = time.perf_counter()
                run_batch(sess, cal, tmp / f"cluster{k}", base, scheduler=cluster.scheduler_address)
                walls.append(time.perf_counter() - t)
        n = args.takes
        print("| LocalCluster (1 worker process) | s |\n|---|---|")
        print(f"| start | {start:.1f} |")
        print(f"| first run's extra (the worker imports the suite) | {walls[0] - walls[1]:.1f} |")
        print(f"| serial run, a take ({len(take)} frames) | {serial / n:.2f} |")
        print(f"| warm cluster run, a take | {walls[1] / n:.2f} |")
        print(f"| overhead a take | {(walls[1] - serial) / n:.2f} |")
        print(f"\n(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
