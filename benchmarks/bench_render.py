"""Render speed and fidelity: the ray-cast renderer beside a painted-disc baseline.

    python benchmarks/bench_render.py [--repeat 30]

Prints Markdown tables. One core: OpenCV and BLAS threads are limited to one.
The baseline is what a quick simulator does instead of ray casting: OpenCV's
anti-aliased ``cv2.circle`` at 1/256 px precision, painted at the projected
centre with the projected radius, blurred, with the same noise.
"""

from __future__ import annotations

import argparse
import os
import time
import tracemalloc

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from datasets.geometry import SceneFrame  # noqa: E402
from datasets.render import Optics, render_signal, render_view  # noqa: E402
from datasets.rigs import default_studio  # noqa: E402
from datasets.scenes import walk_scene  # noqa: E402
from datasets.sensor import Sensor  # noqa: E402

cv2.setNumThreads(1)


def random_markers(n: int, seed: int, radius_m: float) -> SceneFrame:
    rng = np.random.default_rng(seed)
    rho = 1.3 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    pos = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 2.0, n)])
    return SceneFrame(positions=pos, radius_m=radius_m)


def painted(cam, frame: SceneFrame, sensor: Sensor, rng, sigma: float) -> np.ndarray:
    """Painted-disc baseline: anti-aliased circles at the projected centres."""
    h, w = cam.height, cam.width
    canvas = np.zeros((h, w), np.float32)
    proj = cam.project(frame.positions)
    depth = cam.to_camera(frame.positions)[:, 2]
    r_px = cam.K[0, 0] * frame.radius_m / depth
    peak = sensor.peak_e_at(np.linalg.norm(cam.to_camera(frame.positions), axis=1))
    shift = 8
    for (x, y), r, p in zip(proj, r_px, peak):
        if not (0 <= x < w and 0 <= y < h):
            continue
        cv2.circle(canvas, (int(round(x * 256)), int(round(y * 256))), int(round(r * 256)),
                   float(p), -1, cv2.LINE_AA, shift)
    if sigma > 0:
        canvas = cv2.GaussianBlur(canvas, (0, 0), sigma)
    # The same read-out as the renderer: the background bank, exact noise where there is light.
    img = sensor.background((h, w), rng)
    lit = np.flatnonzero(canvas > 0)
    img.flat[lit] = sensor.digitise(canvas.ravel()[lit], rng)
    return img


def timeit(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def speed_table(repeat: int) -> str:
    rig = default_studio()
    cam = rig[0]
    sensor = Sensor()
    rng = np.random.default_rng(0)
    rows = []
    for label, radius in (("14 mm", 0.007), ("25 mm", 0.0125)):
        fr = random_markers(50, 1, radius)
        for n in (4, 8):
            optics = Optics(samples=n)
            dt = timeit(lambda fr=fr, optics=optics: render_view(cam, fr, rng, optics, sensor), repeat)
            tracemalloc.start()
            render_view(cam, fr, rng, optics, sensor)
            peak = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
            rows.append((f"ray-cast, {n}x{n} rays/px", label, dt, peak))
        dt = timeit(lambda fr=fr: painted(cam, fr, sensor, rng, 0.6), repeat)
        rows.append(("painted cv2.circle (baseline)", label, dt, float("nan")))
    walk = walk_scene(n_frames=5)
    wf = walk.frames[2]
    dt = timeit(lambda: render_view(walk.rig[0], wf, rng, walk.optics, walk.sensor, walk.extras),
                repeat)
    rows.append((f"ray-cast walk frame ({wf.n_markers} markers, {len(wf.occluders)} occluders)",
                 "14 mm", dt, float("nan")))
    out = ["| renderer | markers | ms / frame | frames / s | peak memory (MiB) |",
           "|---|---|---|---|---|"]
    for name, label, dt, mem in rows:
        m = "" if np.isnan(mem) else f"{mem:.1f}"
        out.append(f"| {name} | 50 x {label} | {dt * 1e3:.1f} | {1 / dt:.0f} | {m} |"
                   if "walk" not in name else
                   f"| {name} | {label} | {dt * 1e3:.1f} | {1 / dt:.0f} | {m} |")
    return "\n".join(out)


def _centroid(img: np.ndarray) -> np.ndarray:
    y, x = np.indices(img.shape)
    return np.array([(img * x).sum(), (img * y).sum()]) / img.sum()


def fidelity_table(n_markers: int = 30) -> str:
    """Centroid of a noise-free, unblurred, uniformly bright marker, one marker at a time.

    The reference is the same marker ray-cast with 32 x 32 rays a pixel; the
    error of the default 4 x 4 rays and of the painted baseline is measured
    against it (the pixel binning itself is in both, so it cancels).
    """
    cam = default_studio()[1]
    rng = np.random.default_rng(3)
    pos = np.column_stack([rng.uniform(-1.3, 1.3, n_markers), rng.uniform(-1.3, 1.3, n_markers),
                           rng.uniform(0.3, 2.0, n_markers)])
    sensor = Sensor()
    uniform = dict(psf_sigma_px=0, limb_exponent=0)
    out = ["| marker | median radius (px) | ray-cast 4x4 vs 32x32, RMS (px) | ray-cast 8x8 vs 32x32, "
           "RMS (px) | painted vs 32x32, RMS (px) | perspective offset, max (px) |",
           "|---|---|---|---|---|---|"]
    for name, radius in (("14 mm", 0.007), ("25 mm", 0.0125), ("50 mm", 0.025)):
        errs = {4: [], 8: [], "paint": []}
        radii, offs = [], []
        for p in pos:
            fr = SceneFrame(positions=p[None], radius_m=radius)
            ref = render_signal(cam, fr, Optics(samples=32, **uniform), sensor)
            c_ref = _centroid(ref.dense())
            t = ref.truth.iloc[0]
            radii.append(t.semi_minor_px)
            offs.append(np.hypot(t.x_ellipse - t.x_proj, t.y_ellipse - t.y_proj))
            for n in (4, 8):
                sig = render_signal(cam, fr, Optics(samples=n, **uniform), sensor)
                errs[n].append(np.hypot(*(_centroid(sig.dense()) - c_ref)))
            canvas = np.zeros((cam.height, cam.width), np.float32)
            depth = cam.to_camera(p[None])[0, 2]
            cv2.circle(canvas, (int(round(t.x_proj * 256)), int(round(t.y_proj * 256))),
                       int(round(cam.K[0, 0] * radius / depth * 256)), 1.0, -1, cv2.LINE_AA, 8)
            errs["paint"].append(np.hypot(*(_centroid(canvas) - c_ref)))
        rms = {k: np.sqrt(np.mean(np.square(v))) for k, v in errs.items()}
        out.append(f"| {name} | {np.median(radii):.2f} | {rms[4]:.1e} | {rms[8]:.1e} | "
                   f"{rms['paint']:.3f} | {np.max(offs):.4f} |")
    return "\n".join(out)


def edge_table(n_markers: int = 25) -> str:
    """Centroid of half-taped and rod-occluded markers against a 32x32-ray reference.

    Tape and occluder edges are not integrated analytically like the rim:
    pixels they cross are cast again with ``refine`` times the rays.
    """
    from datasets.geometry import CylinderOccluder

    cam = default_studio()[1]
    rng = np.random.default_rng(5)
    out = ["| marker | case | 4x4, no refinement, RMS (px) | 4x4, refine 4 (default), RMS (px) | "
           "8x8, refine 4, RMS (px) |", "|---|---|---|---|---|"]
    for name, radius in (("14 mm", 0.007), ("25 mm", 0.0125)):
        errs: dict = {}
        for _ in range(n_markers):
            p = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 1.8)])
            los = cam.center - p
            ax = rng.standard_normal(3)
            ax -= (ax @ los) / (los @ los) * los  # tape edge through the line of sight
            side = np.cross(los, [0, 0, 1])
            q = p + 0.5 * los / np.linalg.norm(los) + side / np.linalg.norm(side) * 0.002
            cases = {
                "half taped": SceneFrame(positions=p[None], radius_m=radius,
                                         tape_axis=(ax / np.linalg.norm(ax))[None]),
                "6 mm rod 0.5 m in front": SceneFrame(
                    positions=p[None], radius_m=radius,
                    occluders=(CylinderOccluder(q - [0, 0, 0.2], q + [0, 0, 0.2], 0.003),)),
            }
            for case, fr in cases.items():
                ref = _centroid(render_signal(cam, fr, Optics(samples=32, psf_sigma_px=0)).dense())
                for key, optics in (("4/1", Optics(samples=4, psf_sigma_px=0, refine=1)),
                                    ("4/4", Optics(samples=4, psf_sigma_px=0)),
                                    ("8/4", Optics(samples=8, psf_sigma_px=0))):
                    c = _centroid(render_signal(cam, fr, optics).dense())
                    errs.setdefault(case, {}).setdefault(key, []).append(np.hypot(*(c - ref)))
        for case, e in errs.items():
            rms = {k: np.sqrt(np.mean(np.square(v))) for k, v in e.items()}
            out.append(f"| {name} | {case} | {rms['4/1']:.4f} | {rms['4/4']:.4f} | {rms['8/4']:.4f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    import platform

    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                if ln.startswith("model name")), platform.processor()) if os.path.exists(
        "/proc/cpuinfo") else platform.processor()
    print(f"Machine: {cpu}; Python {platform.python_version()}, numpy {np.__version__}, "
          f"OpenCV {cv2.__version__}; one thread.\n")
    print("## Render speed: one 1280x1024 image of the default studio, one core\n")
    print(speed_table(args.repeat))
    print("\n## Render fidelity: centroid of a noise-free, unblurred, uniformly bright marker"
          " against a 32x32-ray reference, 30 markers one at a time in cam1 (distortion on)\n")
    print(fidelity_table())
    print("\n## Tape and occluder edges: centroid of a half-taped or rod-occluded marker (noise-free,"
          " unblurred, Lambertian) against a 32x32-ray reference, 25 markers each in cam1\n")
    print(edge_table())


if __name__ == "__main__":
    main()
