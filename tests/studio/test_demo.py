"""The demo on a small simulated studio: every output written, consistent, and close to the truth."""

import numpy as np
import pytest

from calib import Rig
from studio.config import RunConfig
from studio.demo import run_demo
from studio.demo_stages import SPHERE_FIT, DemoPlan


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    # One process: a pool is slower than one on takes this small. The smallest calibration take
    # that calibrates; the bar compared with two estimators only (grey_com_bg, two_hypothesis);
    # a recording without the images (they are tested in test_recording.py).
    plan = DemoPlan(calibration_frames=300, bar_frames=3, walk_frames=6, workers=1)
    config = RunConfig.from_dict({"detect": {"compare": ["two_hypothesis"]},
                                  "recording": {"images": False}})
    return run_demo(out, plan, config, say=lambda s: None)


def test_every_output_is_written(demo):
    names = ("calibration", "calibration_report", "calibration_figure", "calibration_figure_residuals",
             "calibration_figure_wand_length", "calibration_figure_volume", "points", "observations", "c3d",
             "report", "recording", "figure_bar", "figure_walk")
    assert sorted(demo.files) == sorted(names)
    for name in names:
        assert demo.files[name].is_file(), name
    assert not [p for p in demo.out.rglob("*") if p.name.startswith(".mocap-tmp-")]  # no temporary left
    assert sorted(p.name for p in demo.out.iterdir()) == sorted(
        ["calibration.toml", "calibration_report.md", "calibration_report_coverage.png",
         "calibration_report_residuals.png", "calibration_report_wand_length.png",
         "calibration_report_volume.png", "figures",
         "observations.parquet", "points.parquet", "recording.rrd", "report.md", "take.c3d"])
    report = demo.files["report"].read_text()
    for section in ("## 1. Calibration", "## 2. Marker centres", "## 3. The bar in 3D",
                    "## 4. Occluded markers", "## 5. The walking take", "## 6. Time per stage"):
        assert section in report
    assert (demo.out / "figures" / "bar_length.png").stat().st_size > 1000


def test_the_walks_points_and_observations_agree(demo):
    """points.parquet and observations.parquet are the walk's; each view names a blob at its centre."""
    from mocap.files import read_table
    from triangulate import observed_pixels

    pts = read_table(demo.files["points"])
    obs = read_table(demo.files["observations"])
    det = demo.walk.detections
    assert len(pts) == len(demo.walk.points) and len(obs) == len(demo.walk.stage3d.observations)
    assert obs["blob_id"].isin(det["blob_id"]).all()
    px = observed_pixels(det, obs["blob_id"].to_numpy(), obs["used_alt"].to_numpy(bool))
    np.testing.assert_array_equal(px, obs[["x_px", "y_px"]].to_numpy())
    measured = pts[~pts["filled"]].set_index(["frame", "point"])["n_cams"].sort_index()
    assert obs.groupby(["frame", "point"]).size().sort_index().tolist() == measured.tolist()


def test_calibration_is_close_to_the_true_rig(demo):
    rig = Rig.load(demo.files["calibration"])
    err = demo.calibration.errors
    assert list(err.index) == rig.names
    assert err.centre_mm.max() < 5.0 and err.rotation_deg.max() < 0.1
    assert max(demo.calibration.report.rms_px.values()) < 0.05


def test_reconstruction_against_the_truth(demo):
    s = demo.walk.summary
    assert s.reconstructed > 0.98 and s.ghosts < 0.01
    assert s.median_mm < 0.3
    bare = demo.bar.metrics[(demo.bar.metrics.set == "bare")
                            & (demo.bar.metrics.estimator == "grey_com_bg")].dropna()
    assert len(bare) >= 2
    assert np.abs(bare.length_error_mm).max() < 1.0
    np.testing.assert_allclose(bare.cross_ratio, 4 / 3, atol=2e-3)


def test_the_taped_markers_are_located_by_the_sphere_fit(demo):
    m = demo.bar.metrics.dropna()
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    taped = m[m.set == "taped"]
    fit = taped[taped.estimator == SPHERE_FIT].marker_rms_mm
    before = taped[taped.estimator == "two_hypothesis"].marker_rms_mm
    bare = m[(m.set == "bare") & (m.estimator == "two_hypothesis")].marker_rms_mm
    assert len(fit) >= 2
    # The taped markers' crescents, decided in 2D, are biased; the fit of all views is not.
    assert rms(fit) < 0.5 * rms(before)
    assert rms(fit) < 2.0 * max(rms(bare), 0.03)


def test_recording_holds_the_rig_and_the_points(demo):
    from studio.recording import read_recording

    rec = read_recording(demo.files["recording"])
    rig = Rig.load(demo.files["calibration"])
    for cam in rig:
        row = {c: v for r in rec[f"/world/cams/{cam.name}"].to_pylist() for c, v in r.items()
               if v is not None}
        K = np.asarray(row["Pinhole:image_from_camera"][0]).reshape(3, 3).T
        np.testing.assert_allclose(K[0, 0], cam.K[0, 0], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(row["Transform3D:translation"][0]), cam.t, atol=1e-6)
    pts = rec["/world/points"]
    frames = pts.column("frame").to_pylist()
    f0 = int(demo.walk.points.frame.min())
    first = np.asarray(pts.column("Points3D:positions").to_pylist()[frames.index(f0)], float)
    want = demo.walk.points[demo.walk.points.frame == f0][["x", "y", "z"]].to_numpy()
    assert len(first) == len(want)
    d = np.linalg.norm(first[:, None] - want[None], axis=2).min(axis=1)
    assert d.max() < 1e-5
    assert "/report" in rec
    assert any(k.startswith("/metrics/reprojection_rms_px") for k in rec)


def test_recording_shows_the_bar_as_best_measured(demo):
    from studio.recording import read_recording
    rec = read_recording(demo.files["recording"])
    bar = rec["/world/bar"]
    frames = bar.column("frame").to_pylist()
    shift = demo.plan.walk_frames  # the bar take follows the walk
    bars = demo.bar.bars[SPHERE_FIT]
    m = demo.bar.metrics
    taped = [f for f in m[(m.set == "taped") & (m.estimator == SPHERE_FIT)].frame
             if f in bars and f + shift in frames]
    assert taped
    f = taped[0]
    strip = np.asarray(bar.column("LineStrips3D:strips").to_pylist()[frames.index(f + shift)][0], float)
    np.testing.assert_allclose(strip, bars[f], atol=1e-6)
