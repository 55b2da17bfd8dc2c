"""Rerun recording: time and size of recording a walking take, JPEG and PNG images.

    python benchmarks/bench_recording.py [--frames 60] [--repeat 1] [--all-cores]

Prints a Markdown table. The take is the simulated walk (8 cameras, 1280x1024
uint8, ``datasets.simulate.simulated_take("walk", frames=60)``), its detections
from ``detect.batch.detect_take(take, "two_hypothesis")``, and its 3D truth as the
points table (``marker`` as ``point`` and ``track``, so the tracks are drawn).
The images are rendered and the detections found before any timing: only the
recording is timed, part by part (images, detections, points, closing the file),
with :class:`studio.recording.RecordingWriter`; the row "none" is the recording
without images. One core: OpenCV and BLAS threads limited to one, and the process
(rerun's batching and file threads with it) pinned to one CPU unless
``--all-cores``. CPU time is the process's (every thread's); wall time on a
shared machine can be much more. Times are the best of ``--repeat`` runs, after
an untimed warm-up recording (rerun's imports).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from datasets.simulate import simulated_take  # noqa: E402
from detect.batch import detect_take  # noqa: E402
from studio.recording import RecordingOptions, RecordingWriter  # noqa: E402

cv2.setNumThreads(1)

PARTS = ("images", "detections", "points", "close")


class RenderedTake:
    """The take's images rendered once, in memory, behind the take interface ``detect_take`` reads."""

    def __init__(self, take, images: dict[int, dict[str, np.ndarray]]) -> None:
        self.cameras, self.frames, self.rig, self.fps = take.cameras, take.frames, take.rig, take.fps
        self._images = images

    def image(self, camera: str, frame: int) -> np.ndarray:
        return self._images[frame][camera]


class Clock:
    """Wall and process CPU seconds of the ``with`` blocks, summed per part."""

    def __init__(self) -> None:
        self.wall = dict.fromkeys(PARTS, 0.0)
        self.cpu = dict.fromkeys(PARTS, 0.0)
        self._part = ""

    def __call__(self, part: str) -> "Clock":
        self._part = part
        return self

    def __enter__(self) -> None:
        self._t = (time.perf_counter(), time.process_time())

    def __exit__(self, *exc) -> None:
        self.wall[self._part] += time.perf_counter() - self._t[0]
        self.cpu[self._part] += time.process_time() - self._t[1]


def record(path: Path, take: RenderedTake, images, detections, points, image_format: str) -> Clock:
    """Write one recording of the take; the clock of its parts."""
    clock = Clock()
    options = RecordingOptions(images=image_format != "none",
                              image_format="jpeg" if image_format == "none" else image_format)
    with clock("close"):  # opening the file (rig, blueprint) counts with closing it
        w = RecordingWriter(path, take.rig, fps=take.fps, name="walk", options=options, frames=take.frames)
    if options.images:
        with clock("images"):
            w.log_images((f, images[f]) for f in take.frames)
    with clock("detections"):
        w.log_detections(detections, "two_hypothesis")
    with clock("points"):
        w.log_points(points)
    with clock("close"):
        w.close()
    return clock


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--formats", nargs="+", default=["none", "jpeg", "png"], choices=["none", "jpeg", "png"])
    ap.add_argument("--all-cores", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args()
    if not args.all_cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    t0 = time.perf_counter()
    sim = simulated_take("walk", frames=args.frames)
    images = dict(sim.iter_frames())
    take = RenderedTake(sim, images)
    t_render = time.perf_counter() - t0
    t0 = time.perf_counter()
    detections = detect_take(take, "two_hypothesis")
    t_detect = time.perf_counter() - t0
    points = sim.truth3d.rename(columns={"marker": "point"})
    points["track"] = points["point"]
    n_images = len(take.frames) * len(take.cameras)
    w, h = take.rig[0].size

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        record(Path(tmp) / "warm.rrd", take, images, detections.head(0), points.head(0), "none")  # imports
        for fmt in args.formats:
            runs = []
            for k in range(args.repeat):
                path = Path(tmp) / f"walk_{fmt}_{k}.rrd"
                runs.append((record(path, take, images, detections, points, fmt), path.stat().st_size))
                path.unlink()
            best = min(runs, key=lambda r: sum(r[0].wall.values()))
            rows.append((fmt, *best))

    print(f"Recording the simulated walk: {len(take.frames)} frames x {len(take.cameras)} cameras "
          f"({n_images} images {w}x{h} uint8), {len(detections)} detections "
          f"({int(detections['occluded'].sum())} occluded), {len(points)} 3D points in "
          f"{points['track'].nunique()} tracks; rendering ({t_render:.1f} s) and detection "
          f"({t_detect:.1f} s) not timed. rerun-sdk {_rerun_version()}, "
          f"{'one CPU' if not args.all_cores else 'all CPUs'}, best of {args.repeat}.\n")
    print("Seconds as wall / CPU (CPU: every thread of the process); kB an image: the file's growth "
          "over the recording without images, per image.\n")
    print("| images | images s | detections s | points s | open + close s | total s "
          "| ms a frame | file MB | kB an image |")
    print("|---|---|---|---|---|---|---|---|---|")
    sizes = {fmt: size for fmt, _, size in rows}
    for fmt, clock, size in rows:
        total_w, total_c = sum(clock.wall.values()), sum(clock.cpu.values())
        cells = [f"{clock.wall[p]:.2f} / {clock.cpu[p]:.2f}" if (p != "images" or fmt != "none") else "-"
                 for p in PARTS]
        per_frame = f"{1e3 * total_w / len(take.frames):.1f} / {1e3 * total_c / len(take.frames):.1f}"
        image_bytes = size - sizes.get("none", 0)  # the images' share of the file
        per_image = f"{image_bytes / 1e3 / n_images:.1f}" if fmt != "none" else "-"
        print(f"| {fmt} | {' | '.join(cells)} | {total_w:.2f} / {total_c:.2f} | {per_frame} "
              f"| {size / 1e6:.1f} | {per_image} |")


def _rerun_version() -> str:
    import rerun

    return rerun.__version__


if __name__ == "__main__":
    main()
