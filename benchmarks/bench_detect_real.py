"""Detection on what real cameras deliver: frames with no marker, reflections, independent noise.

    python benchmarks/bench_detect_real.py [--frames 50] [--quick] [--no-memory]

Prints Markdown tables. One core (OpenCV and BLAS threads limited to one); times
are CPU time (``time.process_time``) per frame, over ``--frames`` frames.

1. Frames with no marker, 1280 x 1024: the suite's sensor model at 8, 10, 12 and
   16 bits, and noise drawn by numpy alone (Gaussian; Poisson with and without
   read noise; 12 and 16 bits): blobs found by each threshold (no blob limit),
   and the time of the threshold alone and of ``detect_markers`` (``grey_com``,
   ``two_hypothesis``; the default ``max_blobs``).
2. A saturated reflection of 5, 10 and 20 px radius beside 52 markers (an
   independent numpy renderer: blurred discs of 2.5 px radius, 60 DN over an
   8 DN background with shot and read noise; and the suite's renderer): markers
   lost per threshold, and the level the global thresholds jump to.
3. The noise threshold's time on quiet and noisy backgrounds (the suite's studio
   render, its sensor with 4x the read noise, the independent frames).
4. Recall, false blobs and accuracy on the default studio's renders and on the
   independent frames, iterative against noise threshold, per estimator.
5. ``two_hypothesis``'s peak memory on a frame with no marker (a child process,
   ``resource.getrusage``).
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from datasets.geometry import SceneFrame  # noqa: E402
from datasets.render import render_signal, render_view  # noqa: E402
from datasets.rigs import default_studio  # noqa: E402
from datasets.sensor import Sensor  # noqa: E402
from detect import compute_threshold, detect_blobs, detect_markers  # noqa: E402

cv2.setNumThreads(1)
SHAPE = (1024, 1280)
THRESHOLDS = ("iterative", "otsu", "noise")


# ---------------------------------------------------------------------- frames
def sensor_background(bits: int, rng, read_noise_e: float = 8.0) -> np.ndarray:
    return Sensor(bit_depth=bits, read_noise_e=read_noise_e).background(SHAPE, rng)


def numpy_noise(kind: str, rng) -> np.ndarray:
    """Background-only frames drawn by numpy alone (no part of the suite)."""
    if kind == "gauss 8-bit (8 DN, sd 2)":
        return np.rint(rng.normal(8, 2, SHAPE)).clip(0, 255).astype(np.uint8)
    if kind == "Poisson 8-bit (8 DN)":
        return rng.poisson(8, SHAPE).clip(0, 255).astype(np.uint8)
    if kind == "Poisson + read 8-bit (8 DN, read 1.5)":
        return np.rint(rng.poisson(8, SHAPE) + rng.normal(0, 1.5, SHAPE)).clip(0, 255).astype(np.uint8)
    if kind == "gauss 12-bit (200 DN, sd 20)":
        return np.rint(rng.normal(200, 20, SHAPE)).clip(0, 4095).astype(np.uint16)
    if kind == "Poisson 16-bit (1000 DN)":
        return rng.poisson(1000, SHAPE).clip(0, 65535).astype(np.uint16)
    raise ValueError(kind)


NOISE_KINDS = ("gauss 8-bit (8 DN, sd 2)", "Poisson 8-bit (8 DN)", "Poisson + read 8-bit (8 DN, read 1.5)",
               "gauss 12-bit (200 DN, sd 20)", "Poisson 16-bit (1000 DN)")


def no_marker_sources():
    out = [(f"suite sensor {b}-bit", lambda rng, b=b: sensor_background(b, rng)) for b in (8, 10, 12, 16)]
    out += [(f"numpy {k}", lambda rng, k=k: numpy_noise(k, rng)) for k in NOISE_KINDS]
    return out


def disc(img: np.ndarray, cx: float, cy: float, radius: float, peak: float, blur: float = 0.7) -> None:
    """Add a disc of ``radius`` px, ``peak`` above the image, pixel-integrated (4 x 4) and blurred."""
    h, w = img.shape
    r = int(radius + 4 * blur + 3)
    x0, y0 = int(cx) - r, int(cy) - r
    yy, xx = np.mgrid[0:2 * r + 1, 0:2 * r + 1]
    off = (np.arange(4) + 0.5) / 4 - 0.5
    cover = sum(((xx + x0 + dx - cx) ** 2 + (yy + y0 + dy - cy) ** 2 <= radius**2).astype(float)
                for dy in off for dx in off) / 16
    cover = cv2.GaussianBlur(cover, (0, 0), blur)
    ys, xs = slice(max(y0, 0), min(y0 + 2 * r + 1, h)), slice(max(x0, 0), min(x0 + 2 * r + 1, w))
    img[ys, xs] += peak * cover[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0]


def marker_positions(rng, n: int, margin: int = 30, apart: float = 12.0) -> np.ndarray:
    pts: list = []
    while len(pts) < n:
        p = rng.uniform([margin, margin], [SHAPE[1] - margin, SHAPE[0] - margin])
        if all(np.hypot(*(p - q)) > apart for q in pts):
            pts.append(p)
    return np.array(pts)


def independent_frame(rng, centres, radius=2.5, peak=60.0, bg=8.0, gain=1.0, read=1.5,
                      reflection=None) -> np.ndarray:
    """8-bit frame by numpy: discs on ``bg`` DN, Poisson shot noise (``gain`` DN/e), read noise."""
    img = np.zeros(SHAPE)
    for cx, cy in centres:
        disc(img, cx, cy, radius, peak)
    if reflection is not None:
        disc(img, *reflection, 2000.0)
    e = rng.poisson((img + bg) / gain) * gain + rng.normal(0, read, SHAPE)
    return np.clip(np.rint(e), 0, 255).astype(np.uint8)


def studio_scene(seed: int, n: int = 50):
    rng = np.random.default_rng(seed)
    rho = 1.3 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    pos = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 2.0, n)])
    return default_studio()[0], SceneFrame(positions=pos, radius_m=0.0125)


def studio_frame(seed: int, sensor: Sensor = Sensor(), reflection=None):
    """The default studio's camera 0, 50 markers; optionally a saturated reflection (x, y, r px)."""
    cam, fr = studio_scene(seed)
    rng = np.random.default_rng(seed)
    if reflection is None:
        return render_view(cam, fr, rng, sensor=sensor)
    sig = render_signal(cam, fr, sensor=sensor)
    dense = sig.dense()
    spot = np.zeros(SHAPE)
    disc(spot, *reflection, 3.0 * sensor.full_well_e)
    dense += spot
    img = sensor.background(SHAPE, rng)
    lit = dense > 1e-3
    img[lit] = sensor.digitise(dense[lit], rng)
    return img, sig.truth


# ---------------------------------------------------------------------- helpers
def cpu_ms(fn, frames: list) -> float:
    """CPU ms per call of ``fn(frame)`` over the frames (after one warm-up call)."""
    fn(frames[0])
    t0 = time.process_time()
    for f in frames:
        fn(f)
    return (time.process_time() - t0) / len(frames) * 1e3


def nearest(det, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each truth point: distance to the nearest detection, and its index."""
    if len(det) == 0 or len(xy) == 0:
        return np.full(len(xy), np.inf), np.zeros(len(xy), int)
    d = np.hypot(det.x.to_numpy()[None] - xy[:, 0, None], det.y.to_numpy()[None] - xy[:, 1, None])
    d = np.where(np.isnan(d), np.inf, d)
    return d.min(axis=1), d.argmin(axis=1)


# ---------------------------------------------------------------------- tables
def no_marker_table(n_frames: int) -> str:
    cols = [f"blobs, {t}" for t in THRESHOLDS] + [
        "ms threshold: iterative / noise", "ms `grey_com`: iterative / noise", "ms `two_hypothesis`: noise"]
    out = ["| frame (no marker) | " + " | ".join(cols) + " |",
           "|---|" + "---|" * (len(THRESHOLDS) + 3)]
    for name, make in no_marker_sources():
        rng = np.random.default_rng(1)
        frames = [make(rng) for _ in range(min(n_frames, 10))]
        frames = (frames * (n_frames // len(frames) + 1))[:n_frames]
        blobs = [np.mean([detect_blobs(f, t, max_blobs=None).n for f in frames[:3]]) for t in THRESHOLDS]
        t_thr = [cpu_ms(lambda f, t=t: compute_threshold(f, t), frames) for t in ("iterative", "noise")]
        t_det = [cpu_ms(lambda f, t=t: detect_markers(f, threshold=t), frames)
                 for t in ("iterative", "noise")]
        t_two = cpu_ms(lambda f: detect_markers(f, "two_hypothesis", threshold="noise"), frames)
        out.append(f"| {name} | " + " | ".join(f"{b:.0f}" for b in blobs)
                   + f" | {t_thr[0]:.2f} / {t_thr[1]:.2f} | {t_det[0]:.2f} / {t_det[1]:.2f} | {t_two:.2f} |")
    return "\n".join(out)


def reflection_table(n_frames: int) -> str:
    out = ["| renderer | reflection radius | markers (beside it) | lost: iterative | lost: otsu "
           "| lost: noise | level iterative / otsu (DN) | level noise at the markers (DN) |",
           "|---|---|---|---|---|---|---|---|"]
    for renderer in ("independent (numpy)", "suite (default studio)"):
        for radius in (0, 5, 10, 20):
            lost = {t: 0 for t in THRESHOLDS}
            total = 0
            levels = {t: [] for t in THRESHOLDS}
            for k in range(n_frames):
                rng = np.random.default_rng(100 + k)
                spot = None if radius == 0 else (640.0 + 37 * k % 200, 512.0 + 23 * k % 150, float(radius))
                if renderer.startswith("independent"):
                    xy = marker_positions(rng, 52)
                    img = independent_frame(rng, xy, reflection=spot)
                else:
                    img, truth = studio_frame(200 + k, reflection=spot)
                    t = truth[(truth.kind == "marker") & ~truth.at_border.astype(bool)
                              & (truth.visible_fraction.astype(float) > 0.99)]
                    xy = t[["x_ellipse", "y_ellipse"]].to_numpy(float)
                if spot is not None:
                    xy = xy[np.hypot(xy[:, 0] - spot[0], xy[:, 1] - spot[1]) > radius + 8]
                total += len(xy)
                for thr in THRESHOLDS:
                    det = detect_markers(img, threshold=thr)
                    d, _ = nearest(det, xy)
                    lost[thr] += int((d > 1.5).sum())
                    tv = compute_threshold(img, thr)
                    levels[thr].append(np.median(tv.level_at(xy[:, 0].astype(int), xy[:, 1].astype(int))))
            mean = {t: np.mean(v) for t, v in levels.items()}
            out.append(f"| {renderer} | {radius or 'none'} | {total} | {lost['iterative']} | "
                       f"{lost['otsu']} | {lost['noise']} | {mean['iterative']:.0f} / {mean['otsu']:.0f} | "
                       f"{mean['noise']:.0f} |")
    return "\n".join(out)


def speed_table(n_frames: int) -> str:
    cases = {
        "studio render, 8-bit (quiet: noise 0.2 DN)": lambda k: studio_frame(300 + k)[0],
        "studio render, 8-bit, 4x read noise (0.8 DN)":
            lambda k: studio_frame(300 + k, Sensor(read_noise_e=32.0))[0],
        "studio render, 12-bit": lambda k: studio_frame(300 + k, Sensor(bit_depth=12))[0],
        "independent frame, 8-bit (8 DN, shot + read)":
            lambda k: independent_frame(np.random.default_rng(k),
                                        marker_positions(np.random.default_rng(k), 50)),
        "no marker, numpy gauss 8-bit (sd 2)":
            lambda k: numpy_noise(NOISE_KINDS[0], np.random.default_rng(k)),
    }
    out = ["| frame (1280 x 1024) | ms threshold: iterative | ms threshold: noise | difference | "
           "ms `grey_com`: iterative | ms `grey_com`: noise | ms `grey_com_bg`: iterative "
           "| ms `grey_com_bg`: noise |",
           "|---|---|---|---|---|---|---|---|"]
    for name, make in cases.items():
        frames = [make(k) for k in range(min(n_frames, 5))]
        frames = (frames * (n_frames // len(frames) + 1))[:n_frames]
        ti = cpu_ms(lambda f: compute_threshold(f, "iterative"), frames)
        tn = cpu_ms(lambda f: compute_threshold(f, "noise"), frames)
        g = [cpu_ms(lambda f, t=t, e=e: detect_markers(f, e, threshold=t), frames)
             for e in ("grey_com", "grey_com_bg") for t in ("iterative", "noise")]
        out.append(f"| {name} | {ti:.2f} | {tn:.2f} | {tn - ti:+.2f} | {g[0]:.2f} | {g[1]:.2f} | "
                   f"{g[2]:.2f} | {g[3]:.2f} |")
    return "\n".join(out)


ACCURACY_ESTIMATORS = ("grey_com", "grey_com_bg", "ellipse", "circle_ransac", "gaussian", "disc_psf",
                       "two_hypothesis")


def accuracy_table(n_frames: int) -> str:
    out = ["| frames | estimator | threshold | recall | false blobs / frame | RMS px (per axis) "
           "| median abs. error px (per axis) | ms / frame |",
           "|---|---|---|---|---|---|---|---|"]
    sets = {}
    studio = []
    for k in range(n_frames):
        img, t = studio_frame(400 + k)
        every = t[["x_ellipse", "y_ellipse"]].to_numpy(float)
        r_all = t.semi_major_px.to_numpy(float)
        keep = ((t.kind == "marker") & ~t.at_border.astype(bool)).to_numpy()
        xy = every[keep]
        # Clean: unoccluded, and no other marker's image within 3 px of its own.
        gap = np.hypot(xy[:, None, 0] - every[None, :, 0], xy[:, None, 1] - every[None, :, 1]) \
            - r_all[keep][:, None] - r_all[None, :]
        gap[np.arange(len(xy)), np.flatnonzero(keep)] = np.inf
        clean = ~t.occluded.astype(bool).to_numpy()[keep] & (gap.min(axis=1) > 3)
        studio.append((img, every, xy, clean))
    sets["default studio, 8-bit, 50 markers"] = studio
    indep = []
    for k in range(n_frames):
        rng = np.random.default_rng(500 + k)
        xy = marker_positions(rng, 50)
        indep.append((independent_frame(rng, xy), xy, xy, np.ones(len(xy), bool)))
    sets["independent, 8-bit, 50 markers of 2.5 px"] = indep
    for name, frames in sets.items():
        for est in ACCURACY_ESTIMATORS:
            for thr in ("iterative", "noise"):
                found = total = false = 0
                err = []
                for img, every, xy, clean in frames:
                    det = detect_markers(img, est, threshold=thr)
                    d, j = nearest(det, xy)
                    hit = d < 1.5
                    found += int(hit.sum())
                    total += len(xy)
                    bx, by = det.x.to_numpy(), det.y.to_numpy()
                    if len(det) and len(every):
                        far = np.hypot(bx[:, None] - every[None, :, 0],
                                       by[:, None] - every[None, :, 1]).min(1) > 3
                        false += int((far & np.isfinite(bx)).sum())
                    sel = hit & clean
                    err.append(np.stack([bx[j[sel]] - xy[sel, 0], by[j[sel]] - xy[sel, 1]], 1))
                e = np.concatenate(err)
                rms = np.sqrt(np.mean(e**2)) if len(e) else np.nan
                med = np.median(np.abs(e)) if len(e) else np.nan
                ms = cpu_ms(lambda f, est=est, thr=thr: detect_markers(f[0], est, threshold=thr), frames)
                out.append(f"| {name} | `{est}` | {thr} | {found / total:.3f} | {false / len(frames):.1f} | "
                           f"{rms:.4f} | {med:.4f} | {ms:.2f} |")
    return "\n".join(out)


_MEMORY_CHILD = """
import resource, sys, time, numpy as np
from datasets.sensor import Sensor
from detect import detect_markers
bits, thr, limit = int(sys.argv[1]), sys.argv[2], sys.argv[3]
img = Sensor(bit_depth=bits).background((1024, 1280), np.random.default_rng(0))
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.process_time()
d = detect_markers(img, "two_hypothesis", threshold=thr, max_blobs=None if limit == "none" else int(limit))
print(len(d), time.process_time() - t0, (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024)
"""


def memory_table() -> str:
    out = ["| frame (no marker, 1280 x 1024) | threshold | max_blobs | blobs | CPU s "
           "| peak memory added (MB) |",
           "|---|---|---|---|---|---|"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")]))
    for bits in (8, 12):
        for thr, limit in (("iterative", "none"), ("iterative", "5000"), ("noise", "5000")):
            r = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(bits), thr, limit],
                               capture_output=True, text=True, env=env, timeout=1800)
            if r.returncode:
                why = r.stderr.strip()[-200:]
                out.append(f"| suite sensor {bits}-bit | {thr} | {limit} | failed: {why} | | |")
                continue
            n, cpu, mb = r.stdout.split()
            out.append(f"| suite sensor {bits}-bit | {thr} | {limit} | {n} | {float(cpu):.1f} | "
                       f"{float(mb):.0f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=50, help="frames timed per row (default 50)")
    ap.add_argument("--quick", action="store_true", help="fewer frames everywhere, no memory table")
    ap.add_argument("--no-memory", action="store_true", help="skip the memory table (minutes)")
    args = ap.parse_args()
    # Frames past max_blobs (a global threshold in the noise) get no blob, counted as lost
    # markers below; their warnings would drown the tables.
    logging.getLogger("detect.regions").setLevel(logging.ERROR)
    n = 5 if args.quick else args.frames
    print("## Frames with no marker: blobs per threshold (no blob limit) and CPU ms per frame "
          f"({n} frames)\n")
    print(no_marker_table(n))
    print("\n## A saturated reflection beside the markers: markers lost (more than 1.5 px from any "
          f"detection, `grey_com`), {max(n // 10, 2)} frames per row\n")
    print(reflection_table(max(n // 10, 2)))
    print(f"\n## The noise threshold's cost: CPU ms per frame over {n} frames\n")
    print(speed_table(n))
    print(f"\n## Recall and accuracy against the truth, {max(n // 10, 2)} frames per set (errors of "
          "the markers found that are unoccluded and 3 px or more from any other, against the "
          "silhouette-ellipse centre or the disc's centre)\n")
    print(accuracy_table(max(n // 10, 2)))
    if not (args.quick or args.no_memory):
        print("\n## `two_hypothesis` on a frame with no marker: peak memory (child process)\n")
        print(memory_table())


if __name__ == "__main__":
    main()
