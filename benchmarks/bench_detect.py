"""Marker detection: speed on a studio frame and accuracy against rendered truth, beside peers.

    python benchmarks/bench_detect.py [--repeat 50] [--images 40] [--quick]

Prints Markdown tables. One core (OpenCV and BLAS threads limited to one).

Speed: one 1280x1024 uint8 image of the default studio with 50 markers (25 mm,
random positions in the volume), the whole detection (threshold, regions,
centres), for every estimator, beside OpenCV's SimpleBlobDetector, OpenCV
contours + ``cv2.moments``, and scikit-image ``label`` + ``regionprops``.

Accuracy: single markers rendered at random sub-pixel positions in each
condition (image diameter 3 to 25 px; bright and dim; blurred; saturated;
half taped; half hidden by a straight edge), every estimator and the peers on
the same images: RMS error and bias against the silhouette-ellipse centre
(px), and the ratio of the RMS to the Cramer-Rao bound of the same images
(unoccluded, unsaturated conditions).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from calib import Camera  # noqa: E402
from datasets.geometry import RectOccluder, SceneFrame  # noqa: E402
from datasets.render import Optics, render_view  # noqa: E402
from datasets.rigs import default_studio  # noqa: E402
from datasets.sensor import Sensor  # noqa: E402
from detect import ESTIMATORS, compute_threshold, detect_markers  # noqa: E402

cv2.setNumThreads(1)


# ---------------------------------------------------------------------- peers
def blob_detector(threshold: float):
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor, p.blobColor = True, 255
    p.minThreshold, p.maxThreshold, p.thresholdStep = threshold, threshold + 1, 10
    p.minRepeatability = 1
    p.filterByArea, p.minArea, p.maxArea = True, 1, 1e6
    p.filterByCircularity = p.filterByConvexity = p.filterByInertia = False
    p.minDistBetweenBlobs = 1
    return cv2.SimpleBlobDetector_create(p)


def peer_simpleblob(img, thr, det=None):
    det = det or blob_detector(thr)
    return np.array([k.pt for k in det.detect(img)]).reshape(-1, 2)


def peer_moments(img, thr):
    """Threshold, external contours, and ``cv2.moments`` of each blob's grey values."""
    _, mask = cv2.threshold(img, int(thr), 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        sub = np.where(mask[y:y + h, x:x + w] > 0, img[y:y + h, x:x + w], 0)
        m = cv2.moments(sub.astype(np.float32))
        if m["m00"] > 0:
            out.append((x + m["m10"] / m["m00"], y + m["m01"] / m["m00"]))
    return np.array(out).reshape(-1, 2)


def peer_regionprops(img, thr):
    from skimage.measure import label, regionprops

    lab = label(img > thr, connectivity=2)
    props = regionprops(lab, intensity_image=img)
    return np.array([(p.centroid_weighted[1], p.centroid_weighted[0]) for p in props]).reshape(-1, 2)


def peer_photutils(img, thr, fn_name):
    """photutils' centroid on a cutout around each thresholded blob."""
    import photutils.centroids as pc

    fn = getattr(pc, fn_name)
    b = detect_markers(img, "binary_com", threshold=thr)
    out = []
    for x, y, area in zip(b.x, b.y, b.area):
        r = int(np.ceil(np.sqrt(area / np.pi))) + 4  # the blob's radius and its blurred rim
        x0, y0 = int(round(x)) - r, int(round(y)) - r
        cut = img[max(y0, 0):y0 + 2 * r + 1, max(x0, 0):x0 + 2 * r + 1].astype(float)
        cut = cut - np.median(img)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cx, cy = fn(cut)
        out.append((max(x0, 0) + cx, max(y0, 0) + cy))
    return np.array(out).reshape(-1, 2)


PEERS = {
    "cv2.SimpleBlobDetector": peer_simpleblob,
    "cv2.moments (grey, thresholded)": peer_moments,
    "skimage regionprops weighted": peer_regionprops,
    "photutils centroid_com": lambda img, thr: peer_photutils(img, thr, "centroid_com"),
    "photutils centroid_2dg": lambda img, thr: peer_photutils(img, thr, "centroid_2dg"),
}


def available_peers() -> dict:
    out = {}
    for name, fn in PEERS.items():
        try:
            if "skimage" in name:
                import skimage  # noqa: F401
            if "photutils" in name:
                import photutils  # noqa: F401
        except ImportError:
            continue
        out[name] = fn
    return out


# ---------------------------------------------------------------------- speed
def studio_frame(n: int = 50, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rho = 1.3 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    pos = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 2.0, n)])
    img, _ = render_view(default_studio()[0], SceneFrame(positions=pos, radius_m=0.0125),
                         np.random.default_rng(seed))
    return img


def timeit(fn, repeat: int) -> tuple[float, float]:
    """Best of 3 runs of ``repeat`` calls: (wall s, CPU s of this thread) per call."""
    fn()
    best, best_cpu = np.inf, np.inf
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(repeat):
            fn()
        best = min(best, (time.perf_counter() - t0) / repeat)
        best_cpu = min(best_cpu, (time.thread_time() - c0) / repeat)
    return best, best_cpu


def _without_kernel(fn):
    """Run ``fn`` with detect's compiled kernel switched off (its numpy fallback)."""
    import detect.regions as regions
    import detect.threshold as threshold

    saved = regions._scan, threshold._scan
    regions._scan = threshold._scan = None
    try:
        return fn()
    finally:
        regions._scan, threshold._scan = saved


def speed_table(repeat: int) -> str:
    import detect.regions as regions

    img = studio_frame()
    thr = compute_threshold(img, "iterative").value
    rows = [("threshold only (iterative, exact)", "",
             timeit(lambda: compute_threshold(img, "iterative"), repeat), None)]
    for est in ESTIMATORS:
        n = len(detect_markers(img, est, threshold=thr))
        rows.append((f"`{est}`", "fixed", timeit(lambda e=est: detect_markers(img, e, threshold=thr),
                                                 repeat), n))
        if est in ("grey_com", "grey_com_bg", "ellipse", "two_hypothesis"):
            for method in ("iterative", "noise"):
                rows.append((f"`{est}`", method,
                             timeit(lambda e=est, m=method: detect_markers(img, e, threshold=m), repeat),
                             len(detect_markers(img, est, threshold=method))))
    if regions._scan is not None:
        for est in ("grey_com", "ellipse", "two_hypothesis"):
            rows.append((f"`{est}`, numpy path (kernel off)", "noise",
                         _without_kernel(lambda e=est: timeit(lambda: detect_markers(img, e), repeat)),
                         len(detect_markers(img, est))))
    det = blob_detector(thr)
    for name, fn in available_peers().items():
        if "photutils" in name:
            continue  # per-blob cutouts after our own regions: not a detector of its own
        call = (lambda: peer_simpleblob(img, thr, det)) if "Simple" in name else (lambda f=fn: f(img, thr))
        rows.append((name, "fixed", timeit(call, max(repeat // 5, 3)), len(call())))
    kernel = "compiled kernel detect._scan in use" if regions._scan is not None else \
        "compiled kernel NOT built: numpy path"
    out = [f"({kernel}; best of 3 runs, wall clock and this thread's CPU time)", "",
           "| detector | threshold | ms / frame | CPU ms / frame | blobs found |",
           "|---|---|---|---|---|"]
    for name, t, (dt, cpu), n in rows:
        out.append(f"| {name} | {t} | {dt * 1e3:.2f} | {cpu * 1e3:.2f} | {'' if n is None else n} |")
    return "\n".join(out)


# ---------------------------------------------------------------------- accuracy
CONDITIONS = {
    # name: (diameter px, peak DN of 255, psf sigma, tape, edge)
    "3 px, bright": (3, 200, 0.6, False, False),
    "5 px, bright": (5, 200, 0.6, False, False),
    "8 px, bright": (8, 200, 0.6, False, False),
    "14 px, bright": (14, 200, 0.6, False, False),
    "25 px, bright": (25, 200, 0.6, False, False),
    "8 px, dim (peak 30 DN)": (8, 30, 0.6, False, False),
    "8 px, blurred (PSF 1.5 px)": (8, 200, 1.5, False, False),
    "8 px, saturated (3x full scale)": (8, 765, 0.6, False, False),
    "8 px, half taped": (8, 200, 0.6, True, False),
    "8 px, half hidden by an edge": (8, 200, 0.6, False, True),
}


def condition_images(name: str, n_images: int, seed: int = 0):
    """Single-marker 8-bit images of one condition, their truth and a (camera, frame) list."""
    diameter, peak_dn, sigma, tape, edge = CONDITIONS[name]
    R, z = 0.0125, 2.0
    f = diameter * z / (2 * R)
    size = int(max(48, 3 * diameter))
    cam = Camera.look_at("b", (size, size), f, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
    # Lambertian disc blurred: head-on peak electrons that give ~peak_dn after blur.
    sensor = Sensor(bit_depth=8, read_noise_e=8.0, background_e=10.0,
                    marker_peak_e=peak_dn / 0.0255 * (1.0 if diameter >= 5 else 1.6),
                    reference_distance_m=z)
    optics = Optics(psf_sigma_px=sigma)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_images):
        off = rng.uniform(-0.5, 0.5, 2) * z / f
        p = np.array([off[0], off[1], z])
        kw = {}
        if tape:
            a = rng.uniform(0, 2 * np.pi)
            kw["tape_axis"] = [[np.cos(a), np.sin(a), 0.0]]
        if edge:
            a = rng.uniform(0, 2 * np.pi)
            nrm = np.array([np.cos(a), np.sin(a), 0.0])
            c = p * 0.9 + 0.9 * 5 * R * nrm  # a board in front whose edge crosses the marker's middle
            kw["occluders"] = (RectOccluder(c, 0.9 * 5 * R * nrm, np.array([-nrm[1], nrm[0], 0]) * 0.5),)
        fr = SceneFrame(positions=[p], radius_m=R, **kw)
        img, t = render_view(cam, fr, rng, optics, sensor)
        out.append((img, t.iloc[0], cam, fr, optics, sensor))
    return out


def _nearest(found: np.ndarray, t) -> np.ndarray:
    if len(found) == 0:
        return np.array([np.nan, np.nan])
    d = np.hypot(found[:, 0] - t.x_ellipse, found[:, 1] - t.y_ellipse)
    return found[np.argmin(d)]


def accuracy_table(n_images: int, with_crb: bool = True, conditions=None) -> str:
    peers = available_peers()
    names = list(ESTIMATORS) + list(peers)
    header = ["| condition | bound (px) | " + " | ".join(f"`{n}`" if n in ESTIMATORS else n
                                                      for n in names) + " |",
              "|---|---|" + "---|" * len(names)]
    lines = []
    for cond in conditions or CONDITIONS:
        if cond not in CONDITIONS:
            raise SystemExit(f"unknown condition {cond!r}; choose from {list(CONDITIONS)}")
        imgs = condition_images(cond, n_images)
        crb = np.nan
        occluded = CONDITIONS[cond][3] or CONDITIONS[cond][4]
        saturated = CONDITIONS[cond][1] > 255
        if with_crb and not occluded and not saturated:
            try:
                from eval.crb import centre_crb

                crb = float(np.mean([centre_crb(cam, fr, 0, optics, sensor).sigma
                                     for _, _, cam, fr, optics, sensor in imgs[:5]]))
            except ImportError:
                pass
        cells = []
        for name in names:
            err = []
            for img, t, *_ in imgs:
                thr = compute_threshold(img, "iterative").value
                if name in ESTIMATORS:
                    d = detect_markers(img, name, threshold=thr)
                    found = d[["x", "y"]].to_numpy()
                    if name == "two_hypothesis" and occluded and len(d):
                        # The better of the two hypotheses: what the other cameras can pick.
                        alt = d[["x_alt", "y_alt"]].to_numpy()
                        found = np.vstack([found, alt[np.isfinite(alt[:, 0])]])
                else:
                    found = peers[name](img, thr)
                xy = _nearest(found, t)
                err.append(xy - [t.x_ellipse, t.y_ellipse])
            e = np.array(err)
            miss = np.isnan(e[:, 0]).sum()
            e = e[~np.isnan(e[:, 0])]
            rms = np.sqrt(np.mean(np.sum(e**2, axis=1)) / 2) if len(e) else np.nan  # per axis
            bias = np.hypot(*e.mean(axis=0)) if len(e) else np.nan
            cell = f"{rms:.3f} / {bias:.3f}"
            if np.isfinite(crb):
                cell += f" ({rms / crb:.2f}x)"
            if miss:
                cell += f" [{miss} missed]"
            cells.append(cell)
        lines.append(f"| {cond} | {'' if not np.isfinite(crb) else f'{crb:.4f}'} | "
                     + " | ".join(cells) + " |")
    return "\n".join(header + lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="speed table only")
    ap.add_argument("--conditions", nargs="+", default=None,
                    help="accuracy conditions to run (default all), e.g. '25 px, bright'")
    ap.add_argument("--no-speed", action="store_true", help="accuracy table only")
    args = ap.parse_args()
    if not args.no_speed:
        print("## Detection speed: one 1280x1024 uint8 frame, 50 markers, one core\n")
        print(speed_table(args.repeat))
    if args.quick:
        return
    print(f"\n## Accuracy: {args.images} single markers per condition, 8-bit sensor; cells: RMS error "
          "per axis / bias (px) against the silhouette-ellipse centre, (ratio to the Cramer-Rao "
          "bound); `two_hypothesis` on occluded markers: the better of its two hypotheses\n")
    print(accuracy_table(args.images, conditions=args.conditions))


if __name__ == "__main__":
    main()
