"""Wand calibration of the simulated studio from projected wand markers, and its bad input."""

import dataclasses
import functools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import Camera
from calib.bundle import BundleOptions
from calib.calibrate import CalibrationError, CalibrationOptions, calibrate_wand
from datasets.rigs import default_studio
from datasets.scenes import BAR_OFFSETS_M, THREE_WAND_OFFSETS_M, calibration_scene
from mocap.options import OptionError


def wand_take(n=200, wand="bar", noise_px=0.05, seed=1, every=8, flip=True, rig=None):
    """Projected true wand markers (n frames spread over a longer tour), noisy, orders flipped."""
    sc = calibration_scene(n_frames=n * every, seed=seed, wand=wand, n_lframe_frames=0)
    if rig is not None:
        sc = dataclasses.replace(sc, rig=rig)
    tr = sc.truth3d()
    off = np.array(BAR_OFFSETS_M if wand == "bar" else THREE_WAND_OFFSETS_M)
    X = np.full((n * every, len(off), 3), np.nan)
    X[tr.frame.to_numpy(), tr.marker.to_numpy()] = tr[["x", "y", "z"]].to_numpy()
    X = X[::every]
    rng = np.random.default_rng(seed)
    obs = np.stack([c.project(X.reshape(-1, 3)).reshape(n, len(off), 2) for c in sc.rig])
    inside = np.stack([c.in_image(o.reshape(-1, 2)).reshape(n, len(off)) for c, o in zip(sc.rig, obs)])
    obs[~inside] = np.nan
    obs += rng.normal(0, noise_px, obs.shape)
    if flip and wand == "bar":  # one image cannot order the symmetric bar
        f = rng.uniform(size=obs.shape[:2]) < 0.5
        obs[f] = obs[f][:, ::-1]
    return obs, off, sc.rig, X


def guesses(rig):
    """Nominal lens: the studio's nominal focal length, centred principal point, no distortion."""
    cams = []
    for c in rig:
        w, h = c.size
        f0 = (w / 2) / np.tan(np.radians(28.0))
        cams.append(Camera(c.name, c.size, K=np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2],
                                                        [0, 0, 1]])))
    return cams


def similarity(A, B):
    """s, R, t with s R A + t ~ B (Umeyama)."""
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma) / len(A))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.mean(np.sum((A - ma) ** 2, axis=1))
    return s, R, mb - s * R @ ma


def errors(est, truth):
    names = [c.name for c in est]
    tr = [truth[n] for n in names]
    Ce, Ct = est.centers(), np.stack([c.center for c in tr])
    s, R, t = similarity(Ce, Ct)
    centre_mm = 1e3 * np.linalg.norm(s * Ce @ R.T + t - Ct, axis=1)
    rot_deg = np.array([np.degrees(Rotation.from_matrix(ct.R @ (ce.R @ R.T).T).magnitude())
                        for ce, ct in zip(est, tr)])
    focal_pct = np.array([100 * (ce.K[0, 0] / ct.K[0, 0] - 1) for ce, ct in zip(est, tr)])
    dist = np.stack([ce.dist - ct.dist for ce, ct in zip(est, tr)])
    return s, centre_mm, rot_deg, focal_pct, dist


FAST = CalibrationOptions(marginals=False, first_pass_frames=80, k3="fixed")


def test_bar_calibration_recovers_the_studio():
    obs, off, truth, _ = wand_take(200)
    rig, rep = calibrate_wand(obs, off, guesses(truth), CalibrationOptions(k3="fixed"))
    s, c_mm, r_deg, f_pct, dist = errors(rig, truth)
    sig = np.array([rep.centre_sigma_mm[n] for n in rig.names])
    assert len(rig) == 8 and not rep.excluded
    assert abs(s - 1) < 2e-3  # the wand sets the scale
    assert np.all(c_mm < 4 * sig + 0.5), (c_mm, sig)  # the marginals describe the error
    assert c_mm.max() < 5 and r_deg.max() < 0.05 and np.abs(f_pct).max() < 0.2
    assert np.abs(dist[:, 0]).max() < 0.005  # k1 recovered, not dropped
    expected = 0.05 * np.sqrt(2)  # 2D RMS of the noise, less the fitted degrees of freedom
    for v in rep.rms_px.values():
        assert 0.8 * expected < v < 1.05 * expected
    mean_mm, std_mm, n = rep.wand_length_mm
    assert n > 150 and abs(mean_mm) < 0.1 and std_mm < 0.5
    assert 0.9 < rep.wand_fit_ratio < 1.1


def test_k3_is_freed_only_where_the_lenses_need_it():
    from calib import Rig

    # k3 = 1 bends the image corners by tens of px; k1, k2 cannot absorb it
    strong = Rig(tuple(c.replace(dist=c.dist + [0, 0, 0, 0, 1.0]) for c in default_studio()))
    auto = CalibrationOptions(marginals=False, first_pass_frames=80, k3="auto")
    obs, off, truth, _ = wand_take(100, seed=8, rig=strong)
    rig, rep = calibrate_wand(obs, off, guesses(truth), auto)
    assert any(n.startswith("k3 adjusted") for n in rep.notes)
    assert abs(np.mean([c.dist[4] for c in rig]) - 1.0) < 0.5  # k3 trades with k2: loosely
    assert max(rep.rms_px.values()) < 1.05 * 0.05 * np.sqrt(2)  # the model fits to the noise
    # the studio's lenses have k3 = 0: the test keeps it fixed
    obs, off, truth, _ = wand_take(100, seed=8)
    rig, rep = calibrate_wand(obs, off, guesses(truth), auto)
    assert any(n.startswith("k3 held") for n in rep.notes)
    assert all(abs(c.dist[4]) < 1e-9 for c in rig)


def test_three_marker_wand():
    obs, off, truth, _ = wand_take(120, wand="three", seed=2)
    rig, rep = calibrate_wand(obs, off, guesses(truth), FAST)
    s, c_mm, r_deg, f_pct, _ = errors(rig, truth)
    assert c_mm.max() < 5 and r_deg.max() < 0.25 and np.abs(f_pct).max() < 0.3


def test_camera_that_never_sees_the_wand_is_named():
    obs, off, truth, _ = wand_take(120, seed=3)
    obs[5] = np.nan
    rig, rep = calibrate_wand(obs, off, guesses(truth), FAST)
    assert "cam5" not in rig and len(rig) == 7
    assert "cam5" in rep.excluded and any("cam5" in w for w in rep.warnings)
    assert rig.metadata["excluded_cameras"]["cam5"]


def test_too_few_cameras_or_frames_stop():
    obs, off, truth, _ = wand_take(120, seed=3)
    cut = obs.copy()
    cut[1:] = np.nan
    with pytest.raises(CalibrationError, match="fewer than two cameras"):
        calibrate_wand(cut, off, guesses(truth), FAST)
    with pytest.raises(CalibrationError, match="too few wand frames"):
        calibrate_wand(obs[:, :40], off, guesses(truth),
                       CalibrationOptions(min_frames_per_camera=20, marginals=False))


def test_half_seen_frames_are_used():
    obs, off, truth, _ = wand_take(100, seed=4)
    rng = np.random.default_rng(0)
    half = rng.uniform(size=obs.shape[:2]) < 0.2
    drop = rng.integers(0, 4, size=obs.shape[:2])
    c, f = np.nonzero(half)
    obs[c, f, drop[c, f]] = np.nan
    rig, rep = calibrate_wand(obs, off, guesses(truth), FAST)
    _, c_mm, r_deg, _, _ = errors(rig, truth)
    assert c_mm.max() < 5 and r_deg.max() < 0.25
    assert rep.coverage.frames_partial.sum() > 0


def test_wrong_wand_geometry_is_reported():
    obs, off, truth, _ = wand_take(80, wand="three", seed=2, noise_px=0.05)
    wrong = off.copy()
    wrong[1] += 0.01  # the middle marker 10 mm off
    opt = CalibrationOptions(marginals=False, first_pass_frames=80, k3="fixed",
                             bundle=BundleOptions(max_iterations=10))
    _, rep = calibrate_wand(obs, wrong, guesses(truth), opt)
    assert rep.wand_fit_ratio > 1.5
    assert any("does not fit" in w for w in rep.warnings)


def planar(X, off):
    """The same wand poses flattened into the plane z = 1 m (centres and directions)."""
    Xp = X.copy()
    Xp[..., 2] = 1.0
    d = Xp[:, -1] - Xp[:, 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return Xp.mean(axis=1)[:, None] + (off - 0.5)[None, :, None] * d[:, None]


def test_planar_motion_stops_with_the_conditioning():
    _, off, truth, X = wand_take(60, seed=5)
    Xp = planar(X, off)
    obs = np.stack([cam.project(Xp.reshape(-1, 3)).reshape(Xp.shape[0], 4, 2) for cam in truth])
    obs += np.random.default_rng(0).normal(0, 0.05, obs.shape)
    with pytest.raises(CalibrationError, match=r"nearly a plane: its thinnest spread is 0\.0"):
        calibrate_wand(obs, off, guesses(truth), FAST)


def test_thin_motion_warns():
    obs, off, truth, _ = wand_take(100, seed=5)
    _, rep = calibrate_wand(obs, off, guesses(truth), CalibrationOptions(
        marginals=False, first_pass_frames=80, plane_warning=0.9))
    assert 0.2 < rep.conditioning < 0.9
    assert any("spans nearly" in w and f"{rep.conditioning:.4f}" in w for w in rep.warnings)
    assert rep.warnings == list(rep.metadata()["warnings"])


def test_bad_shapes_are_named():
    obs, off, truth, _ = wand_take(60, seed=6)
    with pytest.raises(CalibrationError, match="markers per wand"):
        calibrate_wand(obs[:, :, :3], off, guesses(truth))
    with pytest.raises(CalibrationError, match="cameras"):
        calibrate_wand(obs, off, guesses(truth)[:7])
    with pytest.raises(OptionError, match="k3"):
        CalibrationOptions(k3="maybe")
    with pytest.raises(ValueError, match="strictly increasing"):
        calibrate_wand(obs, off[::-1], guesses(truth))


def test_shared_and_fixed_intrinsics():
    obs, off, truth, _ = wand_take(100, seed=7)
    cams = [c.replace(K=t.K, dist=t.dist) for c, t in zip(guesses(truth), default_studio())]
    opt = CalibrationOptions(marginals=False, first_pass_frames=80,
                             bundle=BundleOptions(fixed_cameras=("cam0",), share=(("cam1", "cam2"),)))
    rig, _ = calibrate_wand(obs, off, cams, opt)
    np.testing.assert_allclose(rig["cam0"].K, truth["cam0"].K, rtol=1e-10)  # held fixed
    np.testing.assert_allclose(rig["cam1"].K, rig["cam2"].K)  # one lens for both
    assert rig["cam3"].K[0, 0] != truth["cam3"].K[0, 0]  # free: moved by the noise


# ---------------------------------------------------------------------- from a take's detections
@functools.lru_cache(maxsize=2)
def detections_of(n=70, every=8, spurious=2, seed=1, lframe_frames=3):
    """A detections table from the projected truth: wand frames then L-frame frames, with clutter."""
    import pandas as pd

    sc = calibration_scene(n_frames=n * every, seed=seed, n_lframe_frames=lframe_frames)
    tr = sc.truth3d()
    wand = tr[tr.segment == "wand"]
    wand = wand[wand.frame % every == 0].assign(frame=lambda d: d.frame // every)
    lf = tr[tr.segment == "lframe"].assign(frame=lambda d: d.frame - n * every + n)
    rng = np.random.default_rng(seed)
    rows = []
    for f, g in pd.concat([wand, lf]).groupby("frame"):
        P = g[["x", "y", "z"]].to_numpy()
        for c in sc.rig:
            p = c.project(P)
            p = p[c.in_image(p)] + rng.normal(0, 0.05, (int(c.in_image(p).sum()), 2))
            p = np.vstack([p, rng.uniform([0, 0], c.size, (spurious, 2))])
            rows.append(pd.DataFrame({"frame": f, "camera": c.name, "x": p[:, 0], "y": p[:, 1]}))
    det = pd.concat(rows, ignore_index=True)
    return det, sc, list(range(n)), list(range(n, n + lframe_frames))


def test_calibrate_take_finds_wand_and_floor():
    from calib.calibrate import calibrate_take
    from calib.floor import LFrame
    from datasets.scenes import L_FRAME_BASE_M, L_FRAME_M

    det, sc, wf, lff = detections_of()
    det = det.copy()
    lframe = LFrame.from_xy(L_FRAME_M, L_FRAME_BASE_M + 0.0125)
    rig, rep = calibrate_take(det, BAR_OFFSETS_M, guesses(sc.rig), wand_frames=wf, lframe=lframe,
                              lframe_frames=lff, options=FAST)
    truth = sc.rig
    # no similarity alignment here: the floor must have put the world where the truth is
    err_mm = 1e3 * np.linalg.norm(rig.centers() - truth.centers(), axis=1)
    assert err_mm.max() < 10, err_mm
    assert rep.floor is not None and abs(rep.floor["scale"] - 1) < 0.005
    assert "floor" in rig.metadata
    with pytest.raises(CalibrationError, match="no L-frame"):
        calibrate_take(det, BAR_OFFSETS_M, guesses(sc.rig), wand_frames=wf, options=FAST)


def test_wrong_wand_length_is_caught_by_the_l_frame():
    from calib.calibrate import calibrate_take
    from calib.floor import FloorError, LFrame
    from datasets.scenes import L_FRAME_BASE_M, L_FRAME_M

    det, sc, wf, lff = detections_of()
    lframe = LFrame.from_xy(L_FRAME_M, L_FRAME_BASE_M + 0.0125)
    long_wand = 1.03 * np.array(BAR_OFFSETS_M)  # declared 3% too long: residuals cannot tell
    with pytest.raises(FloorError, match=r"wand length given is probably too long by 3\.0"):
        calibrate_take(det.copy(), long_wand, guesses(sc.rig), wand_frames=wf, lframe=lframe,
                       lframe_frames=lff, options=FAST)


def test_command_line_writes_rig_and_report(tmp_path, capsys):
    import argparse

    from calib import Rig
    from datasets.takes import write_take
    from studio.cmd_calibrate import register

    det, sc, wf, lff = detections_of()
    blank = [np.zeros((c.height, c.width), np.uint8) for c in sc.rig]
    params = dict(sc.params, segments={"wand": [0, 70], "lframe": [70, 73]})
    frames = [(f, blank) for f in range(73)]  # the detections' frames (the images are not read)
    take = write_take(tmp_path / "take", sc.rig, frames, scene="calibration", params=params,
                      progress=False)
    det.to_parquet(tmp_path / "det.parquet")
    parser = argparse.ArgumentParser(prog="mocap")
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "cal" / "calibration.toml"
    args = parser.parse_args(["calibrate", str(take.path), "--out", str(out), "--detections",
                              str(tmp_path / "det.parquet")])
    assert args.func(args) == 0
    printed = capsys.readouterr()
    assert "wrote" in printed.out and "calibrate:" in printed.err  # progress on stderr
    rig = Rig.load(out)
    assert len(rig) == 8
    report = (out.parent / "calibration_report.md").read_text()
    assert "calibration_report_coverage.png" in report and "| cam7 |" in report
    assert (out.parent / "calibration_report_coverage.png").stat().st_size > 1000
    # without an L-frame the command refuses to write a file in the camera's frame
    params.pop("lframe_xy_m")
    take2 = write_take(tmp_path / "take2", sc.rig, frames, scene="calibration",
                       params=params, progress=False)
    args = parser.parse_args(["calibrate", str(take2.path), "--out", str(tmp_path / "x.toml"),
                              "--detections", str(tmp_path / "det.parquet"), "--quiet"])
    with pytest.raises(CalibrationError, match="no L-frame"):
        args.func(args)
    assert not (tmp_path / "x.toml").exists()


def off_guesses(rig, errors):
    """The nominal guesses with each camera's focal length off by the given fraction."""
    return [c.replace(K=np.diag([1 + e, 1 + e, 1.0]) @ c.K) for c, e in zip(guesses(rig), errors)]


@functools.lru_cache(maxsize=1)
def short_take():
    """120 consecutive frames of the tour (a short take), and its calibration from the nominal lens."""
    obs, off, truth, _ = wand_take(120, seed=2, every=1)
    return obs, off, truth, calibrate_wand(obs, off, guesses(truth), FAST)[0]


@pytest.mark.parametrize("focal_error", [-0.05, -0.02, 0.02, 0.05, "mixed"])
def test_converges_from_focal_guesses_a_few_percent_off(focal_error):
    # the initialisation once failed here (PnP on the wand centres, 150 degrees off)
    obs, off, truth, nominal = short_take()
    errs = (np.random.default_rng(0).uniform(-0.05, 0.05, len(truth)) if focal_error == "mixed"
            else np.full(len(truth), focal_error))
    rig, rep = calibrate_wand(obs, off, off_guesses(truth, errs), FAST)
    assert len(rig) == 8 and not rep.warnings
    # the same minimum as from the nominal lens: the start does not matter
    np.testing.assert_allclose(rig.centers(), nominal.centers(), atol=1e-4)
    np.testing.assert_allclose([c.K[0, 0] for c in rig], [c.K[0, 0] for c in nominal], rtol=1e-5)
    s, c_mm, r_deg, f_pct, dist = errors(rig, truth)  # and near the truth (120 frames: cm, not mm)
    assert c_mm.max() < 30 and r_deg.max() < 0.5 and np.abs(f_pct).max() < 1, (c_mm, r_deg, f_pct)
    assert np.abs(dist[:, 0]).max() < 0.02  # k1 (about -0.06) recovered, not dropped
    assert max(rep.rms_px.values()) < 1.1 * 0.05 * np.sqrt(2)  # at the noise level


def test_adjustment_stopped_early_says_so_with_the_rms():
    # 3 of the 5 iterations this take needs: near the noise, stopped (one iteration does not fit
    # the noise and is refused: test_adjustment_stopped_far_from_the_noise_is_refused)
    obs, off, truth, _ = wand_take(80, seed=5)
    opt = dataclasses.replace(FAST, bundle=BundleOptions(max_iterations=3))
    rig, rep = calibrate_wand(obs, off, off_guesses(truth, np.full(8, 0.05)), opt)
    text = [w for w in rep.warnings if "iteration limit" in w]
    assert len(text) == 1 and "final reprojection RMS" in text[0]
    assert text[0] in rig.metadata["warnings"]  # the written file says so too


def test_adjustment_stopped_far_from_the_noise_is_refused():
    obs, off, truth, _ = wand_take(80, seed=5)
    opt = dataclasses.replace(FAST, bundle=BundleOptions(max_iterations=1))
    with pytest.raises(CalibrationError) as e:
        calibrate_wand(obs, off, off_guesses(truth, np.full(8, 0.05)), opt)
    text = str(e.value)
    assert "stopped at its iteration limit (1)" in text and "converged" not in text
    ratios = [float(v) for v in __import__("re").findall(r"([0-9.]+) times the", text)]
    assert ratios and min(ratios) > 1.5 and "limit max_rms_ratio 1.5" in text


def test_calibration_that_does_not_fit_its_images_stops():
    obs, off, truth, _ = wand_take(80, seed=5)
    rng = np.random.default_rng(3)
    bad = rng.uniform(size=obs.shape[1]) < 0.3  # 30% of cam3's views: a wrong blob for one marker
    obs[3, bad, 1] += rng.normal(0, 15, (bad.sum(), 2))
    with pytest.raises(CalibrationError, match=r"does not fit its images.*RMS [0-9.]+ px.*cam3"):
        calibrate_wand(obs, off, guesses(truth), FAST)
