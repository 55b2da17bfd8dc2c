"""Detection of a video take: decoding in order against seeking for every frame.

    python benchmarks/bench_video.py [--frames 400] [--seek-frames 100] [--quick]

Writes a 640 x 480 video per codec (MPEG-4 ``mp4v`` in .mp4, Motion-JPEG in
.avi) with ``cv2.VideoWriter``: 10 markers drawn as blurred discs of 3-5 px
radius (230 DN on a 12 DN background, sensor noise of sd 2 DN), moving 1-3 px a
frame. Then, on one core (the process pinned to one CPU, so FFmpeg's decoding
threads cannot borrow a second; OpenCV threads limited to one), CPU ms a frame
(``time.process_time``, every thread of the process: other work on a shared
machine does not count), the best of ``--repeat`` rounds (each round times every single-process row):

- decode: ``cv2.VideoCapture.read`` frame after frame, converted to grey;
- detect: ``detect_blobs`` + the estimator on frames already decoded (at most
  400, spread evenly over the video, so memory stays small; and, for
  reference, ``detect_markers``, which also makes each frame's table);
- in order: ``detect_take`` on ``open_take(video)`` (what ``mocap detect`` runs);
  the ratio to decode + detect is the target (at most 1.5);
- seek per frame: the path ``detect_take`` used to take (reopen the video and
  seek with ``CAP_PROP_POS_FRAMES`` for every image), on ``--seek-frames`` frames;
- 2 workers: ``detect_take(..., workers=2)`` (wall clock, two CPUs, pool start
  included).

The detections of the seek path and of 2 workers are compared with the in-order
table on the same frames ("identical"). Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from datasets.takes import open_take  # noqa: E402
from detect.batch import detect_take  # noqa: E402
from detect.centres import Centres, get_estimator  # noqa: E402
from detect.core import DEFAULT_THRESHOLD, detect_blobs, detect_markers  # noqa: E402

cv2.setNumThreads(1)
ALL_CPUS = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else {0}
W, H = 640, 480
N_MARKERS = 10
_KEPT = 400  # decoded frames held in memory for the detection-only rows (evenly spread)
CODECS = (("mp4v", ".mp4", "MPEG-4 (mp4v)"), ("MJPG", ".avi", "Motion-JPEG"))


def write_video(path: Path, fourcc: str, n_frames: int, seed: int = 0) -> None:
    """``n_frames`` frames of blurred moving discs, written with ``cv2.VideoWriter``."""
    rng = np.random.default_rng(seed)
    x0, y0 = rng.uniform(60, W - 60, N_MARKERS), rng.uniform(60, H - 60, N_MARKERS)
    speed, phase = rng.uniform(0.02, 0.06, N_MARKERS), rng.uniform(0, 2 * np.pi, N_MARKERS)
    radius = rng.uniform(3, 5, N_MARKERS)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 50.0, (W, H), isColor=False)
    if not writer.isOpened():
        raise SystemExit(f"cv2.VideoWriter cannot write {fourcc} {path.suffix} here")
    for f in range(n_frames):
        img = np.full((H, W), 12, np.float32)
        x = x0 + 50 * np.sin(speed * f + phase)
        y = y0 + 40 * np.cos(0.7 * speed * f + phase)
        for xi, yi, ri in zip(x, y, radius, strict=True):
            cv2.circle(img, (round(xi * 16), round(yi * 16)), round(ri * 16), 230, -1,
                       cv2.LINE_AA, shift=4)
        img = cv2.GaussianBlur(img, (0, 0), 1.0) + rng.normal(0, 2, img.shape)
        writer.write(np.clip(img, 0, 255).astype(np.uint8))
    writer.release()


def decode_all(path: Path, keep_every: int = 0) -> list[np.ndarray]:
    """Every frame in order, converted to grey; every ``keep_every``-th kept (0: none)."""
    cap = cv2.VideoCapture(str(path))
    kept, f = [], 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if keep_every and f % keep_every == 0:
            kept.append(grey)
        f += 1
    cap.release()
    return kept


def detect_all(frames: list[np.ndarray], estimator: str, threshold) -> tuple[int, float]:
    """Blobs and estimator on decoded frames: (blobs found, seconds)."""
    fn = get_estimator(estimator)
    t0 = time.perf_counter()
    n = 0
    for img in frames:
        blobs = detect_blobs(img, threshold)
        if blobs.n:
            fn(blobs)
        else:
            Centres.empty()
        n += blobs.n
    return n, time.perf_counter() - t0


class BySeeking:
    """The former per-image path: reopen the video and seek for every image."""

    def __init__(self, take, frames: list[int]) -> None:
        self.cameras, self.frames, self._take = take.cameras, frames, take

    def image(self, camera: str, frame: int) -> np.ndarray:
        return self._take._source.read_by_seeking(camera, frame)


def timed(fn, repeat: int = 1, clock=time.process_time):
    """``fn()``'s result and its best time of ``repeat`` runs on ``clock``, s."""
    best = np.inf
    for _ in range(repeat):
        t0 = clock()
        out = fn()
        best = min(best, clock() - t0)
    return out, best


def pin(cpus: set[int]) -> None:
    """Run this process (and the workers it starts) on ``cpus``, where the OS allows it."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cpus)


def bench_codec(folder: Path, fourcc: str, ext: str, label: str, n_frames: int, n_seek: int,
                estimator: str, threshold, workers: bool, repeat: int) -> list[str]:
    path = folder / f"cam0{ext}"
    write_video(path, fourcc, n_frames)
    one, every = {min(ALL_CPUS)}, ALL_CPUS
    pin(one)
    frames = decode_all(path, keep_every=max(1, n_frames // _KEPT))  # bounded memory
    k = len(frames)
    take = open_take(path)
    t_decode = t_detect = t_markers = t_order = np.inf
    for _ in range(repeat):  # rounds of every timing, so a busy spell hits them alike
        t_decode = min(t_decode, timed(lambda: decode_all(path))[1])
        n_blobs, t = timed(lambda: detect_all(frames, estimator, threshold)[0])
        t_detect = min(t_detect, t * n_frames / k)  # as for every frame
        t = timed(lambda: [detect_markers(f, estimator, threshold) for f in frames])[1]
        t_markers = min(t_markers, t * n_frames / k)
        in_order, t = timed(lambda: detect_take(take, estimator, threshold))
        t_order = min(t_order, t)
    sub = take.frames[:n_seek]
    seek, t_seek = timed(lambda: detect_take(BySeeking(take, sub), estimator, threshold))
    same_seek = seek.drop(columns="blob_id").equals(
        in_order[in_order.frame.isin(sub)].reset_index(drop=True).drop(columns="blob_id"))
    n = n_frames
    ms = lambda t, k=n: 1e3 * t / k  # noqa: E731
    base = ms(t_decode) + ms(t_detect)
    rows = [
        f"| {label} | decode only | {n} | {ms(t_decode):.2f} | | |",
        f"| {label} | detect only (frames in memory) | {k} | {ms(t_detect):.2f} | | "
        f"{n_blobs / k:.1f} blobs a frame |",
        f"| {label} | `detect_markers` (frames in memory, a table each) | {k} | "
        f"{ms(t_markers):.2f} | | |",
        f"| {label} | decode + detect | {n} | {base:.2f} | 1.00 | |",
        f"| {label} | `detect_take`, in order | {n} | {ms(t_order):.2f} | {ms(t_order) / base:.2f} | "
        f"{len(in_order) / n:.1f} blobs a frame |",
        f"| {label} | `detect_take`, seek per frame (former path) | {len(sub)} | "
        f"{ms(t_seek, len(sub)):.2f} | {ms(t_seek, len(sub)) / base:.2f} | "
        f"identical: {'yes' if same_seek else 'NO'} |",
    ]
    if workers and len(every) > 1:
        pin(every)
        two, t_two = timed(lambda: detect_take(take, estimator, threshold, workers=2,
                                               opener=functools.partial(open_take, path)),
                           clock=time.perf_counter)
        same = pd.DataFrame.equals(two, in_order)
        rows.append(f"| {label} | `detect_take`, 2 workers (wall, with pool start) | {n} | "
                    f"{ms(t_two):.2f} | {ms(t_two) / base:.2f} | identical: {'yes' if same else 'NO'} |")
    take.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400, help="frames per video (default 400)")
    ap.add_argument("--seek-frames", type=int, default=100,
                    help="frames timed on the seek-per-frame path (default 100)")
    ap.add_argument("--estimator", default="grey_com_bg", help="centre estimator (default grey_com_bg)")
    ap.add_argument("--threshold", default=None,
                    help=f"threshold method or level (default {DEFAULT_THRESHOLD!r})")
    ap.add_argument("--repeat", type=int, default=3, help="runs per timing, best kept (default 3)")
    ap.add_argument("--no-workers", action="store_true", help="skip the 2-worker row")
    ap.add_argument("--quick", action="store_true", help="60 frames, 20 by seeking, no workers")
    args = ap.parse_args()
    logging.getLogger("detect.regions").setLevel(logging.ERROR)
    n, n_seek = (60, 20) if args.quick else (args.frames, args.seek_frames)
    threshold = DEFAULT_THRESHOLD if args.threshold is None else args.threshold
    try:
        threshold = float(threshold)
    except ValueError:
        pass
    print(f"## Video detection, {W} x {H}, {N_MARKERS} markers, `{args.estimator}`, threshold "
          f"`{threshold}`: CPU ms a frame, one core, best of {1 if args.quick else args.repeat}\n")
    print("| codec | path | frames | ms a frame | x (decode + detect) | |")
    print("|---|---|---:|---:|---:|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for fourcc, ext, label in CODECS:
            folder = Path(tmp) / fourcc
            folder.mkdir()
            for row in bench_codec(folder, fourcc, ext, label, n, n_seek, args.estimator,
                                   threshold, not (args.quick or args.no_workers),
                                   1 if args.quick else args.repeat):
                print(row, flush=True)


if __name__ == "__main__":
    main()
