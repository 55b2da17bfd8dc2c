"""The taped-sphere fit across views: its model is the renderer's, and it finds the sphere's centre."""

from functools import lru_cache

import numpy as np
import pandas as pd
import pytest

from datasets.render import render_signal
from datasets.simulate import simulated_take
from detect import detect_markers
from detect.batch import detect_take
from detect.threshold import DEFAULT_THRESHOLD
from eval.points3d import match_points
from triangulate import reconstruct, rig_arrays
from triangulate.linear import TriangulationInputError
from triangulate.sphere_fit import _shape, fit_taped_spheres, sphere_views


@lru_cache(maxsize=1)
def _take():
    return simulated_take("bar", frames=3, seed=1)  # frames 3-5: the centre markers half taped


def _clean_image(take, camera: str, frame: int) -> np.ndarray:
    """The expected image without noise, rounded to DN."""
    s = take.scene
    cam = take.rig[take.rig.names.index(camera)]
    e = render_signal(cam, s.frames[frame], s.optics, s.sensor).dense()
    return np.clip(np.round(s.sensor.expected_dn(e)), 0, 255).astype(np.uint8)


def test_the_model_reproduces_the_renderers_image_of_a_taped_marker():
    take = _take()
    s = take.scene
    frame = s.frames[4]
    cams = rig_arrays(take.rig)
    worst = 0.0
    for ci, cam in enumerate(take.rig):
        e = render_signal(cam, frame, s.optics, s.sensor).dense()
        for mk in (1, 2):
            C = cam.R @ frame.positions[mk] + cam.t
            u, v = cam.project(frame.positions[mk][None])[0]
            x0, y0 = int(round(u)) - 7, int(round(v)) - 7
            win = e[y0:y0 + 15, x0:x0 + 15]
            view = sphere_views(cams, ci, win, np.ones_like(win, bool), x0, y0, supersample=6,
                                psf_sigma_px=s.optics.psf_sigma_px)
            shape = _shape(view, C, float(frame.radius_m[mk]), cam.R @ frame.tape_axis[mk],
                           float(frame.tape_cos[mk]), s.optics.limb_exponent)
            scale = (shape * win).sum() / (shape * shape).sum()
            head_on = float(s.sensor.peak_e_at(np.linalg.norm(C)))  # a whole marker's peak, e-
            worst = max(worst, np.abs(scale * shape - win).max() / head_on)
    # The renderer casts 4 x 4 rays a pixel refined at edges; the model 6 x 6 with anti-aliased
    # edges: they agree to a per cent of the marker's brightness in every pixel.
    assert worst < 0.01


def _points(take, frames, images):
    det = pd.concat([detect_markers(images(c, f), "two_hypothesis", frame=f, camera=c)
                     for f in frames for c in take.rig.names], ignore_index=True)
    det["blob_id"] = np.arange(len(det)) + 100  # one image's table numbers its blobs from 0: renumber
    det = det.sample(frac=1.0, random_state=0)  # any row order: blobs are found by id, centre and area
    return det, reconstruct(take.rig, det)


def test_noise_free_taped_markers_are_found_at_the_sphere_centre():
    take = _take()
    images = lambda c, f: _clean_image(take, c, f)  # noqa: E731
    det, rec = _points(take, [3, 4], images)
    pts = rec.points
    fitted = fit_taped_spheres(take.rig, images, det, rec, float(take.truth3d.radius_m.iloc[0]),
                               threshold=DEFAULT_THRESHOLD)  # the detection's, found again
    t3 = take.truth3d[take.truth3d.frame.isin([3, 4])]
    m = match_points(fitted, t3)
    taped = m[m.taped.astype(bool)]
    before = match_points(pts, t3)
    before = before[before.taped.astype(bool)]
    assert len(taped) == 4 and fitted.sphere_fit.sum() == 4
    assert taped.error_mm.max() < 0.025  # the 8-bit rounding's share: bare markers are at 0.01
    assert before.error_mm.max() > 0.1  # what the fit removed: the crescents' bias
    # Untaped markers are not selected and keep their points.
    keep = ~fitted.sphere_fit.to_numpy()
    assert np.array_equal(fitted[["x", "y", "z"]].to_numpy()[keep], pts[["x", "y", "z"]].to_numpy()[keep])


def test_noisy_taped_markers_come_within_one_and_a_half_times_the_bare_ones():
    take = _take()
    det = detect_take(take, "two_hypothesis", frames=[3, 4, 5])
    rec = reconstruct(take.rig, det)
    pts = rec.points
    fitted = fit_taped_spheres(take.rig, take.image, det, rec, float(take.truth3d.radius_m.iloc[0]),
                               threshold=DEFAULT_THRESHOLD)
    t3 = take.truth3d[take.truth3d.frame.isin([3, 4, 5])]
    m = match_points(fitted, t3)
    taped = m.taped.astype(bool).to_numpy()
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    e_taped, e_bare = rms(m.error_mm[taped]), rms(m.error_mm[~taped])
    first = match_points(pts, t3)
    assert taped.sum() == 6
    assert e_taped < 1.5 * max(e_bare, 0.02)
    assert e_taped < 0.3 * rms(first.error_mm[first.taped.astype(bool)])


def test_bad_input_is_named():
    take = _take()
    images = lambda c, f: _clean_image(take, c, f)  # noqa: E731
    det, rec = _points(take, [3], images)
    pts = rec.points
    with pytest.raises(TriangulationInputError, match="radius_m"):
        fit_taped_spheres(take.rig, images, det, rec, 0.0)
    with pytest.raises(TriangulationInputError, match="lack column"):
        fit_taped_spheres(take.rig, images, det.drop(columns=["threshold"]), rec, 0.0125)
    with pytest.raises(TriangulationInputError, match="blob_id"):  # observations of other detections
        fit_taped_spheres(take.rig, images, det.assign(blob_id=det.blob_id + 10_000), rec, 0.0125)
    with pytest.raises(TriangulationInputError, match="select"):
        fit_taped_spheres(take.rig, images, det, rec, 0.0125, select=np.ones(len(pts) + 1, bool))
    # Nothing selected: the points come back as they were, marked not fitted.
    out = fit_taped_spheres(take.rig, images, det, rec, 0.0125, select=np.zeros(len(pts), bool))
    assert not out.sphere_fit.any() and np.array_equal(out[["x", "y", "z"]], pts[["x", "y", "z"]])


def test_untaped_markers_fit_as_whole_spheres():
    take = _take()
    images = lambda c, f: _clean_image(take, c, f)  # noqa: E731
    det, pts = _points(take, [3], images)
    out = fit_taped_spheres(take.rig, images, det, pts, 0.0125, select=np.ones(len(pts), bool),
                            threshold=DEFAULT_THRESHOLD)
    m = match_points(out, take.truth3d[take.truth3d.frame == 3])
    assert out.sphere_fit.all() and m.error_mm.max() < 0.025
