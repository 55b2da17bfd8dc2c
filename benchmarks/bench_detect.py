"""Marker detection: speed on a studio frame and accuracy against rendered truth, beside peers.

    python benchmarks/bench_detect.py [--repeat 50] [--images 40] [--quick] [--ab CHECKOUT]

Prints Markdown tables. One core (OpenCV and BLAS threads limited to one).

Speed: one 1280x1024 uint8 image of the default studio with 50 markers (25 mm,
random positions in the volume), the whole detection (threshold, regions,
centres), for every estimator, beside OpenCV's SimpleBlobDetector (its default
sweep of thresholds, and our threshold as its one threshold), OpenCV contours +
``cv2.moments``, and scikit-image ``label`` + ``regionprops``; and the same
markers on a noisy background (thresholds, ``grey_com``, ``grey_com_bg`` and
SimpleBlobDetector).

Accuracy: single markers rendered at random sub-pixel positions in each
condition (image diameter 3 to 25 px; bright and dim; blurred; saturated;
half taped; half hidden by a straight edge), every estimator and the peers on
the same images: RMS error and bias against the silhouette-ellipse centre
(px), and the ratio of the RMS to the Cramer-Rao bound of the same images
(unoccluded, unsaturated conditions).
"""

from __future__ import annotations

import argparse
import functools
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
NOISY_SENSOR = {"read_noise_e": 30.0, "background_e": 400.0}
"""The noisy frame's sensor: a bright, noisy background (14 DN, 4 DN RMS at 8 bits)."""


def studio_frame(n: int = 50, seed: int = 1, sensor: Sensor | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rho = 1.3 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    pos = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 2.0, n)])
    img, _ = render_view(default_studio()[0], SceneFrame(positions=pos, radius_m=0.0125),
                         np.random.default_rng(seed), sensor=sensor or Sensor())
    return img


def timeit(fn, repeat: int) -> tuple[float, float, float]:
    """``repeat`` single calls after a warm-up: (best wall s, best CPU s, median CPU s) per call.

    CPU time is ``time.process_time`` (this process, all threads; BLAS and OpenCV are held to
    one thread). The best is the run least disturbed by other work on the machine; the median
    says how steady the time is.
    """
    fn()
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        cpus.append(time.process_time() - c0)
        walls.append(time.perf_counter() - t0)
    return min(walls), min(cpus), float(np.median(cpus))


def _without_kernel(fn):
    """Run ``fn`` with detect's compiled kernel switched off (its numpy fallback)."""
    import detect.noise_threshold as noise_threshold
    import detect.regions as regions
    import detect.threshold as threshold

    saved = regions._scan, threshold._scan, noise_threshold._scan
    regions._scan = threshold._scan = noise_threshold._scan = None
    try:
        return fn()
    finally:
        regions._scan, threshold._scan, noise_threshold._scan = saved


def simple_blob_default():
    """OpenCV's SimpleBlobDetector with its default parameters, bright blobs (``blobColor``
    255): its own sweep of thresholds 10-220 DN in steps of 10, repeatability 2, area 25-5000
    px, circularity, inertia and convexity filters."""
    p = cv2.SimpleBlobDetector_Params()
    p.blobColor = 255
    return cv2.SimpleBlobDetector_create(p)


def speed_rows(img: np.ndarray, repeat: int, every_estimator: bool) -> list:
    """(name, threshold, (wall, cpu, median cpu), blobs) rows of one frame."""
    import detect.regions as regions

    thr = compute_threshold(img, "iterative").value
    rows = [("threshold only", "iterative", timeit(lambda: compute_threshold(img, "iterative"), repeat),
             None),
            ("threshold only", "noise", timeit(lambda: compute_threshold(img, "noise"), repeat), None)]
    for est in ESTIMATORS if every_estimator else ("grey_com", "grey_com_bg"):
        n = len(detect_markers(img, est, threshold=thr))
        rows.append((f"`{est}`", "fixed", timeit(lambda e=est: detect_markers(img, e, threshold=thr),
                                                 repeat if est in _FAST else max(repeat // 5, 3)), n))
        if est in ("binary_com", "grey_com", "grey_com_bg", "ellipse", "two_hypothesis"):
            for method in ("iterative", "noise"):
                rows.append((f"`{est}`", method,
                             timeit(lambda e=est, m=method: detect_markers(img, e, threshold=m), repeat),
                             len(detect_markers(img, est, threshold=method))))
    if regions._scan is not None and every_estimator:
        for est in ("grey_com", "grey_com_bg", "ellipse"):
            for method in ("iterative", "noise"):
                rows.append((f"`{est}`, numpy path (kernel off)", method, _without_kernel(
                    lambda e=est, m=method: timeit(lambda: detect_markers(img, e, threshold=m),
                                                   max(repeat // 5, 3))),
                    len(detect_markers(img, est, threshold=method))))
    sbd = simple_blob_default()
    rows.append(("cv2.SimpleBlobDetector, default parameters", "its sweep",
                 timeit(lambda: sbd.detect(img), repeat), len(sbd.detect(img))))
    det = blob_detector(thr)
    rows.append(("cv2.SimpleBlobDetector, one threshold (ours)", "fixed",
                 timeit(lambda: peer_simpleblob(img, thr, det), repeat), len(peer_simpleblob(img, thr, det))))
    rows.append(("cv2.SimpleBlobDetector, one threshold (ours)", "iterative",
                 timeit(lambda: peer_simpleblob(img, compute_threshold(img, "iterative").value, det),
                        repeat), len(peer_simpleblob(img, thr, det))))
    if every_estimator:
        for name, fn in available_peers().items():
            if "photutils" in name or "Simple" in name:
                continue  # photutils: per-blob cutouts after our own regions, not a detector
            rows.append((name, "fixed", timeit(lambda f=fn: f(img, thr), max(repeat // 5, 3)),
                         len(fn(img, thr))))
    return rows


_FAST = ("binary_com", "grey_com", "grey_com_bg", "ellipse", "ellipse_occlusion_filter",
         "two_hypothesis")


def _ratio_lines(rows: list) -> list[str]:
    """grey_com_bg's speed against SimpleBlobDetector's, from one frame's rows (best CPU)."""
    cpu = {(name, thr): t[1] for name, thr, t, _ in rows}
    med = {(name, thr): t[2] for name, thr, t, _ in rows}
    sweep = cpu[("cv2.SimpleBlobDetector, default parameters", "its sweep")]
    one = cpu[("cv2.SimpleBlobDetector, one threshold (ours)", "fixed")]
    one_est = cpu[("cv2.SimpleBlobDetector, one threshold (ours)", "iterative")]
    out = []
    for thr in ("fixed", "iterative", "noise"):
        ours = cpu[("`grey_com_bg`", thr)]
        out.append(f"`grey_com_bg`, {thr} threshold, {ours * 1e3:.2f} ms: SimpleBlobDetector's default "
                   f"sweep ({sweep * 1e3:.2f} ms) takes {sweep / ours:.1f} times as long; with our "
                   f"threshold as its one threshold ({one * 1e3:.2f} ms) {one / ours:.2f} times, "
                   f"{one_est / ours:.2f} times with the iterative threshold estimated first "
                   f"({one_est * 1e3:.2f} ms). Median / best CPU time: "
                   f"{med[('`grey_com_bg`', thr)] / ours:.2f} (SimpleBlobDetector's sweep "
                   f"{med[('cv2.SimpleBlobDetector, default parameters', 'its sweep')] / sweep:.2f}).")
    return out


def speed_table(repeat: int) -> str:
    import detect.regions as regions

    frames = {"quiet background (the default studio sensor: 4 DN, 0.4 DN RMS)":
              (studio_frame(), True),
              "noisy background (read noise 30 e, background 400 e: 14 DN, 4 DN RMS)":
              (studio_frame(sensor=Sensor(**NOISY_SENSOR)), False)}
    kernel = "compiled kernel detect._scan in use" if regions._scan is not None else \
        "compiled kernel NOT built: numpy path"
    load = "/".join(f"{v:.1f}" for v in os.getloadavg())
    out = [f"({kernel}; {repeat} single calls a row after a warm-up, fewer for the slow fits: "
           "CPU time `time.process_time`, one thread; best and median, and the best wall time; "
           f"{time.strftime('%Y-%m-%d %H:%M')}, load average {load} (1/5/15 min) at the start, "
           f"{os.cpu_count()} cores)"]
    for title, (img, every) in frames.items():
        rows = speed_rows(img, repeat, every)
        out += ["", f"#### {title}", "",
                "| detector | threshold | CPU ms / frame (best) | CPU ms (median) | wall ms (best) "
                "| blobs found |", "|---|---|---|---|---|---|"]
        for name, t, (wall, cpu, med), n in rows:
            out.append(f"| {name} | {t} | {cpu * 1e3:.2f} | {med * 1e3:.2f} | {wall * 1e3:.2f} "
                       f"| {'' if n is None else n} |")
        out += [""] + _ratio_lines(rows)
    out += ["", "(load average at the end: " + "/".join(f"{v:.1f}" for v in os.getloadavg()) + ")"]
    return "\n".join(out)


class _Checkout:
    """Another checkout's ``detect`` loaded beside this one (A/B in one process).

    Its modules are imported under their own names with the checkout first on the path, and
    kept aside; :meth:`call` puts them in ``sys.modules`` for the call (the package imports
    some modules inside functions) and this checkout's back after it.
    """

    def __init__(self, root: str) -> None:
        import importlib
        import sys

        mine = self._take()
        sys.path.insert(0, root)
        try:
            self.detect = importlib.import_module("detect")
            importlib.import_module("detect.core")
        finally:
            sys.path.remove(root)
        self.modules = self._take()
        sys.modules.update(mine)
        self.mine = mine
        if self.detect.__file__ == __import__("detect").__file__:
            raise SystemExit(f"--ab {root}: that is this checkout's detect")

    @staticmethod
    def _take() -> dict:
        import sys

        out = {k: v for k, v in sys.modules.items() if k == "detect" or k.startswith("detect.")}
        for k in out:
            del sys.modules[k]
        return out

    def call(self, fn):
        """``fn()`` with this checkout's modules swapped for the other's."""
        import sys

        sys.modules.update(self.modules)
        try:
            return fn()
        finally:
            sys.modules.update(self.mine)


def _ab_call(package, img: np.ndarray, what: str, threshold):
    """One timed call of ``package`` (a ``detect``): its threshold alone, or an estimator."""
    if what == "threshold only":
        return functools.partial(package.compute_threshold, img, threshold)
    return functools.partial(package.detect_markers, img, what, threshold=threshold)


def ab_table(other_root: str, repeat: int) -> str:
    """This checkout against another's ``detect``, calls interleaved in one process (best CPU ms)."""
    import sys

    other = _Checkout(other_root)
    frames = {"quiet": studio_frame(), "noisy": studio_frame(sensor=Sensor(**NOISY_SENSOR))}
    lines = [f"(this checkout against {other_root}: the two packages loaded side by side, the calls "
             f"alternated, {repeat} each; CPU time `time.process_time`, best; load average "
             + "/".join(f"{v:.1f}" for v in os.getloadavg()) + " at the start)", "",
             "| frame | detector | threshold | this checkout, ms | the other, ms | ratio |",
             "|---|---|---|---|---|---|"]
    for name, img in frames.items():
        thr = compute_threshold(img, "iterative").value
        rows = [("threshold only", m) for m in ("iterative", "noise")]
        rows += [(f"`{e}`", t) for e in ("grey_com", "grey_com_bg") for t in ("fixed", "iterative", "noise")]
        for label, t in rows:
            tt = thr if t == "fixed" else t
            mine, theirs = (_ab_call(package, img, label.strip("`"), tt)
                            for package in (sys.modules["detect"], other.detect))
            same = mine()
            alt = other.call(theirs)
            if label != "threshold only" and len(same) != len(alt):
                print(f"warning: {name} {label} {t}: {len(same)} blobs here, {len(alt)} there",
                      file=sys.stderr)
            best = [np.inf, np.inf]
            for _ in range(repeat):
                c0 = time.process_time()
                mine()
                best[0] = min(best[0], time.process_time() - c0)
                sys.modules.update(other.modules)
                c0 = time.process_time()
                theirs()
                best[1] = min(best[1], time.process_time() - c0)
                sys.modules.update(other.mine)
            lines.append(f"| {name} | {label} | {t} | {best[0] * 1e3:.2f} | {best[1] * 1e3:.2f} "
                         f"| {best[0] / best[1]:.2f} |")
    lines += ["", "(load average at the end: " + "/".join(f"{v:.1f}" for v in os.getloadavg()) + ")"]
    return "\n".join(lines)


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
    return marker_images(*CONDITIONS[name], n_images=n_images, seed=seed)


def jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """An 8-bit image through JPEG at ``quality`` (OpenCV's encoder and decoder)."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)


def marker_images(diameter: float, peak_dn: float, sigma: float, tape: bool, edge: bool,
                  n_images: int, seed: int = 0, quality: int | None = None):
    """Single-marker 8-bit images: ``(image, truth row, camera, frame, optics, sensor)`` each.

    ``diameter`` px of the marker's image, ``peak_dn`` its head-on peak (above 255:
    saturated), ``sigma`` the PSF px; ``tape``: half taped (a hemisphere, its edge
    through the middle at a random angle); ``edge``: half hidden by a board's straight
    edge; ``quality``: through JPEG at that quality.
    """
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
        if quality is not None:
            img = jpeg(img, quality)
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


# ---------------------------------------------------------------------- occlusion
OCCLUSION_CONDITIONS = {
    # name: (diameter px, peak DN, psf sigma, tape, edge, JPEG quality or None, clip DN or None)
    "3 px": (3, 200, 0.6, False, False, None, None),
    "5 px": (5, 200, 0.6, False, False, None, None),
    "8 px": (8, 200, 0.6, False, False, None, None),
    "14 px": (14, 200, 0.6, False, False, None, None),
    "25 px": (25, 200, 0.6, False, False, None, None),
    "8 px, dim (peak 30 DN)": (8, 30, 0.6, False, False, None, None),
    "8 px, blurred (PSF 1.5 px)": (8, 200, 1.5, False, False, None, None),
    "5 px, saturated": (5, 765, 0.6, False, False, None, None),
    "14 px, saturated": (14, 765, 0.6, False, False, None, None),
    "8 px, saturated, clipped at 240 DN": (8, 765, 0.6, False, False, None, 240),
    "5 px, JPEG q70": (5, 200, 0.6, False, False, 70, None),
    "8 px, saturated, JPEG q70": (8, 765, 0.6, False, False, 70, None),
    "14 px, JPEG q90": (14, 200, 0.6, False, False, 90, None),
    "25 px, JPEG q70": (25, 200, 0.6, False, False, 70, None),
    "3 px, half taped (1.5 px radius: below the limit)": (3, 200, 0.6, True, False, None, None),
    "4 px, half taped (2 px radius)": (4, 200, 0.6, True, False, None, None),
    "6 px, half taped": (6, 200, 0.6, True, False, None, None),
    "8 px, half taped": (8, 200, 0.6, True, False, None, None),
    "14 px, half taped": (14, 200, 0.6, True, False, None, None),
    "25 px, half taped": (25, 200, 0.6, True, False, None, None),
    "6 px, half hidden by an edge": (6, 200, 0.6, False, True, None, None),
    "14 px, half hidden by an edge": (14, 200, 0.6, False, True, None, None),
    "8 px, half taped, dim": (8, 30, 0.6, True, False, None, None),
    "8 px, half taped, saturated": (8, 765, 0.6, True, False, None, None),
    "8 px, half taped, JPEG q70": (8, 200, 0.6, True, False, 70, None),
    "8 px, edge, blurred (PSF 1.5 px)": (8, 200, 1.5, False, True, None, None),
}
OPEN_SCREEN = {"min_axis_ratio": 2.0}  # every blob goes to the likelihood-ratio test


def occlusion_table(n_images: int) -> str:
    """Confusion of ``two_hypothesis`` per condition: flagged or not, against the truth."""
    lines = ["| condition | truth | markers | flagged | not flagged | rate flagged "
             "| flagged, pre-screen open | blurred model (PSF option 1.5) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, (dia, peak, psf, tape, edge, quality, clip) in OCCLUSION_CONDITIONS.items():
        imgs = marker_images(dia, peak, psf, tape, edge, n_images, seed=11, quality=quality)
        flags = {"default": [], "open": [], "psf": []}
        for img, t, *_ in imgs:
            if clip is not None:
                img = np.minimum(img, clip).astype(np.uint8)
            thr = compute_threshold(img, "iterative").value
            for key, opts in (("default", {}), ("open", OPEN_SCREEN),
                              ("psf", {"psf_sigma_px": psf} if psf != 0.6 else None)):
                if opts is None:
                    continue
                d = detect_markers(img, "two_hypothesis", threshold=thr, **opts)
                if len(d) == 0:
                    continue
                j = int(np.argmin(np.hypot(d.x - t.x_ellipse, d.y - t.y_ellipse)))
                flags[key].append(bool(d.occluded.iloc[j]))
        f = np.array(flags["default"])
        truth = "occluded" if (tape or edge) else "whole"
        psf_cell = f"{np.mean(flags['psf']):.3f}" if flags["psf"] else ""
        lines.append(f"| {name} | {truth} | {len(f)} | {int(f.sum())} | {int((~f).sum())} "
                     f"| {f.mean():.3f} | {np.mean(flags['open']):.3f} | {psf_cell} |")
    return "\n".join(lines)


def occluded_studio_frame(n: int = 50, n_taped: int = 5, seed: int = 1,
                          sensor: Sensor | None = None) -> np.ndarray:
    """A 1280x1024 studio frame: ``n`` markers of 25 mm (2.5-4.5 px radius), the first
    ``n_taped`` half taped (the tape's edge across the line of sight)."""
    rng = np.random.default_rng(seed)
    cam = default_studio()[0]
    rho = 1.3 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    pos = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.2, 2.0, n)])
    axis = np.zeros((n, 3))
    for i in range(n_taped):
        v = pos[i] - cam.center
        a = np.cross(v / np.linalg.norm(v), rng.normal(size=3))
        axis[i] = a / np.linalg.norm(a)
    img, _ = render_view(cam, SceneFrame(positions=pos, radius_m=0.0125, tape_axis=axis), rng,
                         Optics(), sensor or Sensor())
    return img


def cpu_best(fn, repeat: int) -> float:
    """Best CPU time (``time.process_time``, s) of ``repeat`` calls, after one warm-up call."""
    fn()
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


FIRST_CALL = """
import time, numpy as np
from datasets.sensor import Sensor
import bench_detect as b
img = b.occluded_studio_frame()
from detect import detect_markers
t0 = time.process_time(); d = detect_markers(img, "two_hypothesis", threshold=50.0)
print(time.process_time() - t0)
"""


def occlusion_speed_table(repeat: int) -> str:
    """``two_hypothesis`` CPU time on 50-marker frames with 5 half taped, on several noises."""
    import subprocess
    import sys

    from detect.core import detect_blobs
    from detect.occlusion import two_hypothesis
    from detect.psf_estimate import estimate_psf

    closed = {"min_axis_ratio": 0.0, "min_fill": 0.0, "max_residual": np.inf,
              "max_elongation": np.inf, "neighbour_size_ratio": 0.0}
    sensors = {
        "8-bit, read 8 e, background 10 e (default)": Sensor(),
        "8-bit, read 30 e, background 400 e": Sensor(read_noise_e=30.0, background_e=400.0),
        "12-bit, read 8 e, background 10 e": Sensor(bit_depth=12),
        "12-bit, read 30 e, background 2000 e": Sensor(bit_depth=12, read_noise_e=30.0,
                                                         background_e=2000.0),
    }
    import detect.cut_disc as cut_disc_module
    import detect.ellipse as ellipse_module
    import detect.rim as rim_module

    kernels = [(m, name, getattr(m, name)) for m, name in
               ((cut_disc_module, "_cutdisc"), (ellipse_module, "_ellipse"), (rim_module, "_ellipse"))]

    def numpy_path(fn):
        """``fn()`` with the occlusion and ellipse kernels switched off."""
        for m, name, _ in kernels:
            setattr(m, name, None)
        try:
            return fn()
        finally:
            for m, name, k in kernels:
                setattr(m, name, k)

    lines = ["| frame | blobs | flagged (5 taped) | `ellipse` ms | `two_hypothesis` ms, a take's "
             "frame (the blur given) | `two_hypothesis` ms, the blur measured in the frame "
             "(`psf_sigma_px='auto'`) | `two_hypothesis`, iterative threshold, the blur given ms "
             "| test ms a flagged blob "
             "| `two_hypothesis` ms, numpy path (kernels `_cutdisc`, `_ellipse` off), the blur given |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, sensor in sensors.items():
        img = occluded_studio_frame(sensor=sensor)
        thr = compute_threshold(img, "iterative").value
        blobs = detect_blobs(img, thr)
        # A take's frames get their camera's blur, measured once (detect.batch.detect_take);
        # a lone frame measures its own ("auto").
        psf = estimate_psf(blobs).sigma_px
        c = two_hypothesis(blobs, psf_sigma_px=psf)
        t_e = cpu_best(lambda i=img, t=thr: detect_markers(i, "ellipse", threshold=t), repeat)
        t_2 = cpu_best(lambda i=img, t=thr, q=psf: detect_markers(i, "two_hypothesis", threshold=t,
                                                                  psf_sigma_px=q), repeat)
        t_a = cpu_best(lambda i=img, t=thr: detect_markers(i, "two_hypothesis", threshold=t), repeat)
        t_i = cpu_best(lambda i=img, q=psf: detect_markers(i, "two_hypothesis", threshold="iterative",
                                                           psf_sigma_px=q), repeat)
        t_open = cpu_best(lambda b=blobs, q=psf: two_hypothesis(b, psf_sigma_px=q), repeat)
        t_shut = cpu_best(lambda b=blobs, q=psf: two_hypothesis(b, psf_sigma_px=q, **closed), repeat)
        per = (t_open - t_shut) / max(int(c.occluded.sum()), 1)
        t_np = numpy_path(lambda i=img, t=thr, q=psf: cpu_best(
            lambda: detect_markers(i, "two_hypothesis", threshold=t, psf_sigma_px=q), repeat))
        lines.append(f"| {name} | {blobs.n} | {int(c.occluded.sum())} | {t_e * 1e3:.2f} "
                     f"| {t_2 * 1e3:.2f} | {t_a * 1e3:.2f} | {t_i * 1e3:.2f} | {per * 1e3:.2f} "
                     f"| {t_np * 1e3:.2f} |")
    here = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(here), here,
                                                        os.environ.get("PYTHONPATH", "")]))
    first = min(float(subprocess.run([sys.executable, "-c", FIRST_CALL], capture_output=True,
                                     text=True, check=True, env=env).stdout) for _ in range(3))
    lines.append("")
    lines.append(f"First call of `two_hypothesis` in a fresh interpreter (imports done, default "
                 f"frame): {first * 1e3:.1f} ms CPU (best of 3).")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="speed table only")
    ap.add_argument("--conditions", nargs="+", default=None,
                    help="accuracy conditions to run (default all), e.g. '25 px, bright'")
    ap.add_argument("--no-speed", action="store_true", help="accuracy table only")
    ap.add_argument("--occlusion", action="store_true",
                    help="only the occlusion tables (two_hypothesis: confusion per condition, speed)")
    ap.add_argument("--ab", metavar="CHECKOUT", default=None,
                    help="only an A/B of the speed against another checkout's detect (e.g. the "
                         "main branch's), the two loaded side by side and their calls alternated")
    args = ap.parse_args()
    if args.ab:
        print("## Detection speed: this checkout against another, one 1280x1024 frame, 50 markers\n")
        print(ab_table(args.ab, args.repeat))
        return
    if args.occlusion:
        print("## `two_hypothesis`: CPU time (time.process_time, one core, best of "
              f"{args.repeat}) on 1280x1024 frames, 50 markers, 5 half taped\n")
        print(occlusion_speed_table(args.repeat))
        print(f"\n## `two_hypothesis`: occlusion flagged against the truth, {args.images} single "
              "markers per condition (8-bit)\n")
        print(occlusion_table(args.images))
        return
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
