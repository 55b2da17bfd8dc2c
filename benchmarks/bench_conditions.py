"""Detection under real-camera conditions: occlusion judgement, accuracy, honesty of sigma, cost.

    python benchmarks/bench_conditions.py [--frames 12] [--quick] [--conditions clean haloed ...]
        [--detectors two_hypothesis ...]

Prints Markdown tables. One core (OpenCV and BLAS threads limited to one); times are CPU
time of the process (``time.process_time``) per frame, threshold included.

Per condition (:data:`CONDITIONS`: a :mod:`datasets.camera_effects` preset, the markers'
image radius range and their peak) frames of 480x360 px, 8-bit, with 20 markers on a grid
at random sub-pixel places: 12 unoccluded, 4 half taped (a hemisphere of tape seen side on),
4 half hidden by a board whose edge crosses the marker's centre. Per estimator of
``detect.ESTIMATORS`` and for OpenCV's SimpleBlobDetector and contours + ``cv2.moments``
(both given the scalar value of the default threshold, whose cost is counted):

- ``false occ``: unoccluded markers found and flagged occluded (``occluded`` column), %;
- ``hit``: occluded markers (visible 30-80 %) of radius >= 3 px found and flagged, %;
- ``RMS``: per-axis error of the unoccluded markers against the silhouette-ellipse centre, px;
- ``/CRB``: RMS over the Cramer-Rao bound of the same markers rendered without the
  condition's effects (shot and read noise only; none where the markers saturate);
- ``/sigma``: RMS over the mean reported ``sigma_px`` (the issue's target: 0.7-1.4);
- ``ms``: CPU ms a frame; ``missed``: unoccluded markers with no detection within r + 2 px.

Then frames of 1280x1024 px: without any marker (dark, 8/10/12 bit, with and without
other conditions) and with 50 markers and one saturated reflection of 5, 10 or 20 px
radius: blobs found, markers lost and ms per estimator.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from dataclasses import replace

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from calib import Camera  # noqa: E402
from datasets.camera_effects import PRESETS, CameraEffects  # noqa: E402
from datasets.geometry import RectOccluder, SceneFrame  # noqa: E402
from datasets.render import Optics, render_view  # noqa: E402
from datasets.rigs import default_studio  # noqa: E402
from datasets.sensor import Sensor  # noqa: E402
from detect import ESTIMATORS, compute_threshold, detect_markers  # noqa: E402
from detect.noise_threshold import bit_depth_of  # noqa: E402

cv2.setNumThreads(1)

SIZE = (480, 360)
FOCAL_PX = 600.0
DEPTH_M = 2.0
GRID = (5, 4)
KINDS = ["plain"] * 12 + ["taped"] * 4 + ["edge"] * 4
CAMERA = Camera.look_at("bench", SIZE, FOCAL_PX, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
FULL_WELL_E = 10_000.0

CONDITIONS = {
    # name: (effects, image radius range px, peak in full wells before blur)
    "clean": (CameraEffects(), (3.0, 6.0), 0.8),
    "saturated (2 full wells)": (CameraEffects(), (3.0, 6.0), 2.0),
    "mpeg4_webcam (saturated)": (PRESETS["mpeg4_webcam"], (1.5, 3.0), 2.0),
    "jpeg_ir (saturated)": (PRESETS["jpeg_ir"], (3.0, 6.0), 2.0),
    "haloed (saturated)": (PRESETS["haloed"], (3.0, 6.0), 3.0),
    "hot_pixels": (PRESETS["hot_pixels"], (3.0, 6.0), 0.8),
    "reflections": (PRESETS["reflections"], (3.0, 6.0), 0.8),
    "vignetted": (PRESETS["vignetted"], (3.0, 6.0), 0.8),
    "far_markers (1.5-2.5 px)": (PRESETS["far_markers"], (1.5, 2.5), 1.0),
    "motion_blur": (PRESETS["motion_blur"], (3.0, 6.0), 0.8),
}


# ---------------------------------------------------------------------- scenes
def grid_frame(radius_range, rng: np.random.Generator) -> tuple[SceneFrame, np.ndarray]:
    """20 markers on a grid, a third of them half taped or half hidden: (frame, kinds)."""
    nx, ny = GRID
    w, h = SIZE
    gx = (np.arange(nx) + 0.5) * w / nx
    gy = (np.arange(ny) + 0.5) * h / ny
    px = np.array([(x, y) for y in gy for x in gx]) + rng.uniform(-0.5, 0.5, (nx * ny, 2))
    r_px = rng.uniform(*radius_range, nx * ny)
    kinds = np.array(KINDS, dtype=object)[rng.permutation(nx * ny)]
    cx, cy = CAMERA.K[0, 2], CAMERA.K[1, 2]
    pos = np.column_stack([(px[:, 0] - cx) / FOCAL_PX * DEPTH_M, (px[:, 1] - cy) / FOCAL_PX * DEPTH_M,
                           np.full(len(px), DEPTH_M)])
    radius_m = r_px * DEPTH_M / FOCAL_PX
    tape = np.zeros((len(px), 3))
    occluders = []
    for i in np.flatnonzero(kinds != "plain"):
        a = rng.uniform(0, 2 * np.pi)
        nrm = np.array([np.cos(a), np.sin(a), 0.0])
        if kinds[i] == "taped":
            tape[i] = nrm
        else:  # a board in front whose edge crosses the marker's middle
            s = 0.9 * 5 * radius_m[i]
            occluders.append(RectOccluder(pos[i] * 0.9 + s * nrm, s * nrm,
                                          np.array([-nrm[1], nrm[0], 0.0]) * s))
    return SceneFrame(positions=pos, radius_m=radius_m, tape_axis=tape,
                      occluders=tuple(occluders)), kinds


def condition_frames(name: str, n_frames: int, seed: int = 0):
    effects, rr, peak = CONDITIONS[name]
    sensor = Sensor(bit_depth=8, full_well_e=FULL_WELL_E, marker_peak_e=peak * FULL_WELL_E,
                    reference_distance_m=DEPTH_M)
    optics = Optics()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_frames):
        fr, kinds = grid_frame(rr, rng)
        img, truth = render_view(CAMERA, fr, rng, optics, sensor, effects=effects)
        truth = truth[truth.kind == "marker"].reset_index(drop=True)
        truth["what"] = kinds[truth.marker.to_numpy()]
        out.append((img, truth, fr))
    return out, optics, sensor, peak


def crb_of(frames, optics, sensor, n: int) -> float:
    """Root mean square Cramer-Rao bound (per axis) of up to ``n`` unoccluded markers."""
    from eval.crb import centre_crb

    s = []
    for _, truth, fr in frames:
        for _, t in truth[(truth.what == "plain") & ~truth.occluded].iterrows():
            s.append(centre_crb(CAMERA, fr, int(t.marker), optics, sensor).sigma)
            if len(s) >= n:
                return float(np.sqrt(np.mean(np.square(s))))
    return float(np.sqrt(np.mean(np.square(s)))) if s else np.nan


# ---------------------------------------------------------------------- peers
def blob_detector(threshold: float):
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor, p.blobColor = True, 255
    p.minThreshold, p.maxThreshold, p.thresholdStep = threshold, threshold + 1, 10
    p.minRepeatability = 1
    p.filterByArea, p.minArea, p.maxArea = True, 1, 1e7
    p.filterByCircularity = p.filterByConvexity = p.filterByInertia = False
    p.minDistBetweenBlobs = 1
    return cv2.SimpleBlobDetector_create(p)


def _to_8bit(img: np.ndarray) -> tuple[np.ndarray, float]:
    """The image (8-bit: SimpleBlobDetector takes no other) and the default threshold on its scale."""
    thr = compute_threshold(img).value
    if img.dtype == np.uint8:
        return img, thr
    shift = max(bit_depth_of(img) - 8, 0)
    return (img >> shift).astype(np.uint8), thr / 2**shift


def peer_simpleblob(img):
    img8, thr = _to_8bit(img)
    return np.array([k.pt for k in blob_detector(thr).detect(img8)]).reshape(-1, 2)


def peer_moments(img):
    thr = compute_threshold(img).value
    mask = (img > thr).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        sub = np.where(mask[y:y + h, x:x + w] > 0, img[y:y + h, x:x + w], 0)
        m = cv2.moments(sub.astype(np.float32))
        if m["m00"] > 0:
            out.append((x + m["m10"] / m["m00"], y + m["m01"] / m["m00"]))
    return np.array(out).reshape(-1, 2)


PEERS = {"cv2.SimpleBlobDetector": peer_simpleblob, "cv2.moments": peer_moments}


def run(name: str, img: np.ndarray):
    """One detector on one image: (detections DataFrame with x, y[, occluded, sigma_px], CPU s)."""
    t0 = time.process_time()
    if name in PEERS:
        xy = PEERS[name](img)
        dt = time.process_time() - t0
        return pd.DataFrame({"x": xy[:, 0], "y": xy[:, 1]}), dt
    d = detect_markers(img, name)
    return d, time.process_time() - t0


# ---------------------------------------------------------------------- measures
def _match(det: pd.DataFrame, truth: pd.DataFrame) -> np.ndarray:
    """Index of the nearest detection to each truth marker within r + 2 px, -1 for none."""
    if len(det) == 0:
        return np.full(len(truth), -1)
    dx = det.x.to_numpy()[None, :] - truth.x_ellipse.to_numpy()[:, None]
    dy = det.y.to_numpy()[None, :] - truth.y_ellipse.to_numpy()[:, None]
    d = np.hypot(dx, dy)
    d[np.isnan(d)] = np.inf
    j = np.argmin(d, axis=1)
    ok = d[np.arange(len(truth)), j] <= truth.semi_major_px.to_numpy() + 2.0
    return np.where(ok, j, -1)


def _pct(k: int, n: int) -> str:
    return f"{100 * k / n:.0f} %" if n else "-"


def condition_table(names, n_frames: int, crb_markers: int, detectors=None) -> str:
    detectors = detectors or list(ESTIMATORS) + list(PEERS)
    out = []
    for cond in names:
        frames, optics, sensor, peak = condition_frames(cond, n_frames)
        effects = CONDITIONS[cond][0]
        crb = crb_of(frames, optics, sensor, crb_markers) if peak < 1.0 and crb_markers else np.nan
        rr = CONDITIONS[cond][1]
        out.append(f"\n### {cond}: radius {rr[0]:g}-{rr[1]:g} px, peak {peak:g} full wells, "
                   f"{n_frames} frames x 20 markers"
                   + (f"; bound {crb:.4f} px" if np.isfinite(crb) else "") + "\n")
        out.append("| detector | false occ | hit (r >= 3 px) | RMS (px) | /CRB | /sigma | ms / frame "
                   "| missed | extra blobs / frame |")
        out.append("|---|---|---|---|---|---|---|---|---|")
        for name in detectors:
            err, sig, times = [], [], []
            fo = [0, 0]
            hit = [0, 0]
            missed = 0
            extra = 0
            for img, truth, _ in frames:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    det, dt = run(name, img)
                times.append(dt)
                j = _match(det, truth)
                extra += len(det) - len(set(j[j >= 0]))
                plain = ((truth.what == "plain") & ~truth.occluded).to_numpy()
                hidden = ((truth.what != "plain") & (truth.visible_fraction > 0.3)
                          & (truth.visible_fraction < 0.8) & (truth.semi_minor_px >= 3.0)).to_numpy()
                has_flag = "occluded" in det.columns
                for i in np.flatnonzero(plain):
                    if j[i] < 0:
                        missed += 1
                        continue
                    row = det.iloc[j[i]]
                    err.append((row.x - truth.x_ellipse[i], row.y - truth.y_ellipse[i]))
                    if "sigma_px" in det.columns:
                        sig.append(row.sigma_px)
                    if has_flag:
                        fo[0] += bool(row.occluded)
                        fo[1] += 1
                for i in np.flatnonzero(hidden):
                    if j[i] >= 0 and has_flag:
                        hit[0] += bool(det.iloc[j[i]].occluded)
                    hit[1] += 1
            e = np.array(err).reshape(-1, 2)
            e = e[np.isfinite(e).all(axis=1)]
            rms = np.sqrt(np.mean(e**2)) if len(e) else np.nan
            s = np.array(sig, float)
            s = s[np.isfinite(s)]
            judges = name == "two_hypothesis"
            cells = [f"`{name}`" if name in ESTIMATORS else name,
                     _pct(*fo) if judges else "-", _pct(*hit) if judges else "-",
                     f"{rms:.3f}", f"{rms / crb:.2f}" if np.isfinite(crb) else "",
                     f"{rms / s.mean():.2f}" if len(s) else "", f"{1e3 * np.median(times):.2f}",
                     str(missed), f"{extra / len(frames):.1f}"]
            out.append("| " + " | ".join(cells) + " |")
        del effects
    return "\n".join(out)


# ---------------------------------------------------------------------- big frames
def studio_frame(n: int, seed: int, sensor: Sensor, effects: CameraEffects | None):
    cam = default_studio()[0]
    rng = np.random.default_rng(seed)
    if n:
        rho = 1.3 * np.sqrt(rng.uniform(0, 1, n))
        phi = rng.uniform(0, 2 * np.pi, n)
        pos = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 2.0, n)])
    else:
        pos = np.zeros((0, 3))
    return render_view(cam, SceneFrame(positions=pos, radius_m=0.0125), rng, sensor=sensor,
                       effects=effects)


def big_frames_table(repeat: int, detectors=None) -> str:
    detectors = detectors or list(ESTIMATORS) + list(PEERS)
    cases = []
    for bits in (8, 10, 12):
        cases.append((f"dark, {bits}-bit", Sensor(bit_depth=bits), CameraEffects(dark=True), 0))
    for p in ("hot_pixels", "vignetted", "mpeg4_webcam"):
        e = replace(PRESETS[p], dark=True)
        cases.append((f"dark + {p}, 8-bit", Sensor(), e, 0))
    for r in (5.0, 10.0, 20.0):
        cases.append((f"50 markers + a reflection of {r:g} px", Sensor(),
                      CameraEffects(reflections_per_view=1, reflection_radius_px=(r, r)), 50))
    cases.append(("50 markers, no reflection", Sensor(), None, 50))
    head = ("| frame (1280x1024) | " + " | ".join(f"`{d}`" if d in ESTIMATORS else d for d in detectors)
            + " |")
    lines = [head, "|---|" + "---|" * len(detectors)]
    for label, sensor, effects, n in cases:
        img, truth = studio_frame(n, 1, sensor, effects)
        markers = truth[(truth.kind == "marker") & (truth.visible_fraction > 0.5)].reset_index(drop=True)
        cells = []
        for name in detectors:
            ts = []
            for _ in range(repeat):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    det, dt = run(name, img)
                ts.append(dt)
            cell = f"{len(det)} blobs, {1e3 * np.median(ts):.1f} ms"
            if n:
                lost = int((_match(det, markers) < 0).sum())
                cell += f", {lost} of {len(markers)} lost"
            cells.append(cell)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=12, help="frames per condition (20 markers each)")
    ap.add_argument("--crb", type=int, default=24, help="markers whose bound is computed per condition")
    ap.add_argument("--repeat", type=int, default=3, help="runs per big frame (median time)")
    ap.add_argument("--quick", action="store_true", help="3 frames a condition, 6 bounds, 1 run")
    ap.add_argument("--conditions", nargs="+", default=None, choices=list(CONDITIONS), metavar="NAME",
                    help=f"conditions to run (default all): {list(CONDITIONS)}")
    ap.add_argument("--no-big", action="store_true", help="skip the 1280x1024 frames")
    ap.add_argument("--detectors", nargs="+", default=None, metavar="NAME",
                    choices=list(ESTIMATORS) + list(PEERS),
                    help="detectors to run (default all), e.g. two_hypothesis")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.crb, args.repeat = 3, 6, 1
    t0 = time.perf_counter()
    print("## Detection per real-camera condition (480x360, 8-bit, one core; "
          "datasets.camera_effects presets)\n")
    print(condition_table(args.conditions or list(CONDITIONS), args.frames, args.crb, args.detectors))
    if not args.no_big:
        print("\n## Frames without markers and with a reflection (1280x1024; "
              "blobs found, CPU ms a frame, markers lost)\n")
        print(big_frames_table(args.repeat, args.detectors))
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
