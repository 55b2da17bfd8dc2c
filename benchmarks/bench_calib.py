"""Wand calibration of the simulated default studio: accuracy against the true rig, and speed.

Usage::

    .venv/bin/python benchmarks/bench_calib.py                     # 2,000 rendered wand frames
    .venv/bin/python benchmarks/bench_calib.py --projected 0.02    # projected truth + noise (fast)
    .venv/bin/python benchmarks/bench_calib.py --detections out/cal_det.parquet  # cache detections
    .venv/bin/python benchmarks/bench_calib.py --focal-error 0.02  # focal guesses 2% off
    .venv/bin/python benchmarks/bench_calib.py --short-takes       # 60-300 frames x 3 seeds

The rendered route simulates the calibration take in memory, detects every
image (``grey_com_bg``), finds the wand (``detect.pattern``) and the L-frame
and calibrates from nominal intrinsic guesses (focal length of the 56 degree
lens, principal point at the image centre, no distortion). Accuracy is
measured after a similarity alignment of the camera centres onto the truth
(and, for the floor, without one). aniposelib's ``bundle_adjust_iter`` is run
in the same process from the same initialisation, on the wand markers as
independent points (it has no wand model), if it imports.

Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np
from scipy.spatial.transform import Rotation

from calib import Camera, Rig
from calib.calibrate import CalibrationOptions, calibrate_take, calibrate_wand, triangulate_wand
from calib.floor import LFrame
from calib.initialise import initialise
from datasets.scenes import calibration_scene
from mocap.markers import BAR_OFFSETS_M, L_FRAME_BASE_M, L_FRAME_M


def guesses(rig: Rig, focal_error: float = 0.0) -> list[Camera]:
    """The nominal lens (56 degree field), off by ``focal_error``; principal point centred, no distortion."""
    cams = []
    for c in rig:
        w, h = c.size
        f0 = (w / 2) / np.tan(np.radians(28.0)) * (1.0 + focal_error)
        cams.append(Camera(c.name, c.size, K=np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2],
                                                        [0, 0, 1]])))
    return cams


def similarity(A, B):
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma) / len(A))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.mean(np.sum((A - ma) ** 2, axis=1))
    return s, R, mb - s * R @ ma


def accuracy(est: list[Camera], truth: Rig) -> dict:
    tr = [truth[c.name] for c in est]
    Ce = np.stack([c.center for c in est])
    Ct = np.stack([c.center for c in tr])
    s, R, t = similarity(Ce, Ct)
    return {
        "scale": s,
        "centre_mm": 1e3 * np.linalg.norm(s * Ce @ R.T + t - Ct, axis=1),
        "rot_deg": np.array([np.degrees(Rotation.from_matrix(b.R @ (a.R @ R.T).T).magnitude())
                             for a, b in zip(est, tr)]),
        "focal_pct": np.array([100 * (a.K[0, 0] / b.K[0, 0] - 1) for a, b in zip(est, tr)]),
        "pp_px": np.array([np.linalg.norm(a.K[:2, 2] - b.K[:2, 2]) for a, b in zip(est, tr)]),
        "dist": np.stack([a.dist - b.dist for a, b in zip(est, tr)]),
    }


def projected_observations(scene, noise_px: float, seed: int = 0):
    tr = scene.truth3d()
    tr = tr[tr.segment == "wand"]
    n = int(tr.frame.max()) + 1
    X = np.full((n, 4, 3), np.nan)
    X[tr.frame, tr.marker] = tr[["x", "y", "z"]].to_numpy()
    obs = np.stack([c.project(X.reshape(-1, 3)).reshape(n, 4, 2) for c in scene.rig])
    inside = np.stack([c.in_image(o.reshape(-1, 2)).reshape(n, 4) for c, o in zip(scene.rig, obs)])
    obs[~inside] = np.nan
    rng = np.random.default_rng(seed)
    obs += rng.normal(0, noise_px, obs.shape)
    flip = rng.uniform(size=obs.shape[:2]) < 0.5
    obs[flip] = obs[flip][:, ::-1]
    return obs


def detections(frames: int, path: str | None, workers: int):
    import pandas as pd

    from datasets.simulate import simulated_take
    from detect.batch import detect_take

    if path:
        try:
            return pd.read_parquet(path), 0.0
        except FileNotFoundError:
            pass
    opener = functools.partial(simulated_take, "calibration", frames=frames, seed=0)
    t0 = time.perf_counter()
    det = detect_take(opener(), "grey_com_bg", workers=workers, opener=opener)
    dt = time.perf_counter() - t0
    if path:
        det.to_parquet(path)
    return det, dt


def anipose(obs, ini_cams, truth):
    """aniposelib's bundle_adjust_iter from our initialisation; the wand markers as free points."""
    try:
        from aniposelib.cameras import Camera as ACam
        from aniposelib.cameras import CameraGroup
    except Exception as e:  # noqa: BLE001  (an optional peer: any import failure is reported)
        return None, f"aniposelib not importable: {e}"
    try:
        import jax  # noqa: F401
    except ImportError:  # its triangulate needs jax: give it the same linear DLT in numpy
        CameraGroup.triangulate = _numpy_triangulate
        note = "aniposelib's triangulate needs jax (not installed): replaced by the same DLT in numpy"
    else:
        note = ""
    cams = [ACam(matrix=c.K, dist=np.zeros(5), size=c.size, rvec=c.rvec, tvec=c.t, name=c.name)
            for c in ini_cams]
    cg = CameraGroup(cams)
    p2d = obs.reshape(obs.shape[0], -1, 2)
    t0 = time.perf_counter()
    cg.bundle_adjust_iter(p2d, verbose=False)
    dt = time.perf_counter() - t0
    out = []
    for c, a in zip(ini_cams, cg.cameras):
        d = np.zeros(5)
        d[:len(np.ravel(a.get_distortions()))] = np.ravel(a.get_distortions())[:5]
        out.append(Camera(c.name, c.size, K=np.asarray(a.get_camera_matrix()), dist=d,
                          R=Rotation.from_rotvec(np.ravel(a.get_rotation())).as_matrix(),
                          t=np.ravel(a.get_translation())))
    return (out, dt), note


def _numpy_triangulate(self, points, undistort=True, progress=False, fast=False, disable_64bit=False):
    """aniposelib's CameraGroup.triangulate (linear DLT on undistorted points) without jax."""
    from calib.initialise import triangulate_normalised

    one = points.ndim == 2
    pts = points.reshape(len(self.cameras), -1, 2).astype(np.float64)
    xn = np.full(pts.shape, np.nan)
    for i, cam in enumerate(self.cameras):
        ok = np.all(np.isfinite(pts[i]), axis=1)
        if ok.any():
            xn[i, ok] = cam.undistort_points(np.copy(pts[i, ok])).reshape(-1, 2)
    M = np.stack([cam.get_extrinsics_mat()[:3] for cam in self.cameras])
    X = triangulate_normalised(M[:, :, :3], M[:, :, 3], xn)
    return X[0] if one else X


def short_takes(sizes=(60, 100, 150, 200, 300), seeds=(0, 1, 2), noise_px: float = 0.05) -> None:
    """Short wand takes, projected truth + noise: the worst camera's errors per size and seed.

    Two kinds of take: ``spread``, every 8th frame of a tour 8 times longer
    (a short take sampled over a longer wave, 150 frames = 10 s of motion at
    120 Hz), and ``consecutive``, every frame of a short wave (150 frames =
    1.25 s).
    """
    off = np.array(BAR_OFFSETS_M)
    print(f"## Short wand takes (projected truth + {noise_px} px noise, nominal focal guesses)\n")
    print("| take | frames | seed | worst centre error (mm) | worst rotation error (deg) | "
          "RMS (px) | result | time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for kind, every in (("spread", 8), ("consecutive", 1)):
        for n in sizes:
            for seed in seeds:
                scene = calibration_scene(n_frames=n * every, seed=seed, n_lframe_frames=0)
                obs = projected_observations(scene, noise_px, seed)[:, ::every]
                t0 = time.perf_counter()
                try:
                    rig, rep = calibrate_wand(obs, off, guesses(scene.rig),
                                              CalibrationOptions(marginals=False))
                except ValueError as e:
                    print(f"| {kind} | {n} | {seed} | | | | refused: {str(e)[:160]} | "
                          f"{time.perf_counter() - t0:.1f} |")
                    continue
                acc = accuracy(list(rig), scene.rig)
                rms = np.sqrt(np.mean(np.square(list(rep.rms_px.values()))))
                what = f"{len(rig)} cameras" + (f", {len(rep.warnings)} warning(s): "
                                                 + "; ".join(w[:80] for w in rep.warnings)
                                                 if rep.warnings else "")
                print(f"| {kind} | {n} | {seed} | {acc['centre_mm'].max():.2f} | "
                      f"{acc['rot_deg'].max():.3f} | {rms:.4f} | {what} | "
                      f"{time.perf_counter() - t0:.1f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--projected", type=float, default=None,
                    help="use projected truth with this noise (px) instead of rendered detections")
    ap.add_argument("--detections", default=None, help="cache of the rendered take's detections")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-anipose", action="store_true")
    ap.add_argument("--focal-error", type=float, default=0.0,
                    help="relative error of the focal-length guesses (e.g. 0.02)")
    ap.add_argument("--short-takes", action="store_true",
                    help="calibrate projected 60-300 frame takes over 3 seeds (table only)")
    args = ap.parse_args()
    if args.short_takes:
        short_takes()
        return

    scene = calibration_scene(n_frames=args.frames, seed=0)
    truth = scene.rig
    init = guesses(truth, args.focal_error)
    off = np.array(BAR_OFFSETS_M)
    lframe = LFrame.from_xy(L_FRAME_M, L_FRAME_BASE_M + 0.0125)
    det_time = 0.0
    if args.projected is not None:
        obs = projected_observations(scene, args.projected)
        t0 = time.perf_counter()
        rig, rep = calibrate_wand(obs, off, init, CalibrationOptions())
        source = f"projected truth + {args.projected} px noise"
    else:
        det, det_time = detections(args.frames, args.detections, args.workers)
        wf = list(range(*scene.segments["wand"]))
        lf = list(range(*scene.segments["lframe"]))
        t0 = time.perf_counter()
        rig, rep = calibrate_take(det, off, init, wand_frames=wf, lframe=lframe, lframe_frames=lf)
        source = "rendered images, grey_com_bg detections"
    total = time.perf_counter() - t0
    acc = accuracy(list(rig), truth)
    mean, std, n_len = rep.wand_length_mm
    print(f"## Wand calibration, {args.frames} frames ({source}; focal guesses "
          f"{100 * args.focal_error:+.1f}% off the nominal lens)\n")
    print(f"calibration {total:.1f} s (stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in rep.time_s.items())
          + (f"; detection of the rendered take {det_time:.0f} s, not included" if det_time else "")
          + "); timings on a shared 2-core machine are noisy\n")
    print("| camera | centre error (mm) | centre sigma (mm) | rotation error (deg) | focal error (%) | "
          "principal point error (px) | k1 error | k2 error | p1 error | p2 error | RMS (px) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, c in enumerate(rig):
        d = acc["dist"][i]
        print(f"| {c.name} | {acc['centre_mm'][i]:.3f} | {rep.centre_sigma_mm[c.name]:.3f} | "
              f"{acc['rot_deg'][i]:.4f} | {acc['focal_pct'][i]:+.4f} | {acc['pp_px'][i]:.3f} | "
              f"{d[0]:+.5f} | {d[1]:+.5f} | {d[2]:+.6f} | {d[3]:+.6f} | {rep.rms_px[c.name]:.4f} |")
    print(f"\nscale of the similarity: {acc['scale']:.6f}; wand length of independently triangulated "
          f"markers: error {mean:+.4f} mm, std {std:.4f} mm over {n_len} frames; wand fit ratio "
          f"{rep.wand_fit_ratio:.3f}; conditioning {rep.conditioning:.3f}; outliers "
          f"{sum(rep.outliers.values())}")
    if rep.floor:
        raw = 1e3 * np.linalg.norm(rig.centers() - truth.centers(), axis=1)
        print(f"floor: L-frame fit {rep.floor['fit_rms_mm']:.3f} mm, size ratio {rep.floor['scale']:.5f}; "
              f"camera centres in the floor frame, without alignment: max {raw.max():.2f} mm")
    if rep.warnings:
        print("warnings: " + "; ".join(rep.warnings))

    if args.no_anipose:
        return
    if args.projected is None:
        from calib.wand import Wand, wand_observations

        wf = list(range(*scene.segments["wand"]))
        obs, _, _ = wand_observations(det[det.frame.isin(wf)], Wand(tuple(off)), cameras=truth.names,
                                      frames=wf)
    ini = initialise(obs, off, init)
    from calib.initialise import orient_by_reprojection

    obs_o = orient_by_reprojection(ini.observations, off, list(ini.cameras), ini.world_from_wand)
    result, why = anipose(obs_o, list(ini.cameras), truth)
    print("\n## aniposelib bundle_adjust_iter from the same initialisation\n")
    if result is None:
        print(why)
        return
    if why:
        print(why + "\n")
    cams, dt = result
    a = accuracy(cams, truth)
    X = triangulate_wand(obs_o, cams)
    L = np.linalg.norm(X[:, -1] - X[:, 0], axis=1)
    L = L[np.isfinite(L)] * a["scale"]
    res = np.concatenate([np.linalg.norm(obs_o[i] - c.project(X.reshape(-1, 3)).reshape(X.shape[0], 4, 2),
                                         axis=-1).ravel() for i, c in enumerate(cams)])
    res = res[np.isfinite(res)]
    print("| tool | time (s) | centre error max (mm) | rotation error max (deg) | focal error max (%) | "
          "k1 error max | k2 error max | wand length std (mm) | RMS (px) |")
    print("|---|---|---|---|---|---|---|---|---|")
    ours_s = rep.time_s.get("initialise", 0.0) + rep.time_s.get("bundle", 0.0)
    print(f"| ours (gtsam, rigid wand) | {ours_s:.1f} | {acc['centre_mm'].max():.3f} | "
          f"{acc['rot_deg'].max():.4f} | {np.abs(acc['focal_pct']).max():.4f} | "
          f"{np.abs(acc['dist'][:, 0]).max():.5f} | {np.abs(acc['dist'][:, 1]).max():.5f} | {std:.4f} | "
          f"{np.sqrt(np.mean(np.square(list(rep.rms_px.values())))):.4f} |")
    print(f"| aniposelib bundle_adjust_iter | {dt:.1f} | {a['centre_mm'].max():.3f} | "
          f"{a['rot_deg'].max():.4f} | "
          f"{np.abs(a['focal_pct']).max():.4f} | {np.abs(a['dist'][:, 0]).max():.5f} | "
          f"{np.abs(a['dist'][:, 1]).max():.5f} | {1e3 * L.std(ddof=1):.4f} | "
          f"{np.sqrt(np.mean(res ** 2)):.4f} |")
    print("\nTimes: ours is initialisation + bundle adjustment (finding the wand and the floor "
          "excluded); aniposelib's is its bundle_adjust_iter alone, started from our initialisation. "
          "aniposelib has no scale (its result is aligned by a similarity, scale included) and "
          "keeps only k1 of the distortion.")


if __name__ == "__main__":
    main()
