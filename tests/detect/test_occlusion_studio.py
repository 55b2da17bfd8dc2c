"""The two-hypothesis fit on the taped bar in the simulated studio (all 8 cameras)."""

import numpy as np

from datasets.simulate import simulated_take
from detect.batch import detect_take
from eval.matching import match_detections


def test_two_hypothesis_on_the_taped_bar_in_the_studio():
    take = simulated_take("bar", frames=6, seed=2)
    frames = list(range(6, 12))  # the taped set
    det = detect_take(take, "two_hypothesis", frames=frames)
    t2 = take.truth2d[take.truth2d.frame.isin(frames)]
    m = match_detections(det, t2)
    m = m[m.kind == "marker"]
    taped = m[m.marker.isin([1, 2]) & (m.visible_fraction < 0.9)]
    r = taped.semi_minor_px.astype(float)
    err = np.hypot(taped.x - taped.x_ellipse.astype(float),
                   taped.y - taped.y_ellipse.astype(float)) / r
    assert len(taped) >= 40
    assert taped.occluded.mean() > 0.7
    assert (err < 0.15).mean() >= 0.85
    # The untaped end markers are not judged occluded.
    assert not m[m.marker.isin([0, 3])].occluded.any()


def test_the_cut_disc_centre_has_a_shorter_tail_than_the_rim_halves_circles():
    take = simulated_take("bar", frames=6, seed=2)
    frames = list(range(6, 12))
    errors = {}
    for refine in (False, True):
        det = detect_take(take, "two_hypothesis", frames=frames, refine=refine)
        m = match_detections(det, take.truth2d[take.truth2d.frame.isin(frames)], max_distance_px=6)
        m = m[(m.kind == "marker") & (m.visible_fraction.astype(float) < 0.9) & m.occluded.astype(bool)]
        tx, ty = m.x_ellipse.astype(float), m.y_ellipse.astype(float)
        # The primary centre, what one camera offers: the cut disc's, or the better-scoring
        # of the rim halves' circles.
        e = np.hypot(m.x - tx, m.y - ty)
        errors[refine] = (np.median(e), np.percentile(e, 90))
    assert len(m) >= 30
    # Typical errors alike (0.08 px); the circles' tail (a wrongly chosen half) is gone.
    assert errors[True][0] < 1.1 * errors[False][0] and errors[True][1] < 0.5 * errors[False][1]


def test_a_flagged_blob_reports_the_extrapolation_in_its_sigma():
    """The cut disc's covariance knows only the pixel noise; the hidden part is a model's
    extrapolation. On the taped bar the fit's sigma alone is 6.6 times too small (RMS
    error per axis 0.47 px against 0.07 px); with half the centre's move added, the
    reported sigma is about 1.7 times the error (it errs on the safe side)."""
    take = simulated_take("bar", frames=6, seed=2)
    frames = list(range(6, 12))
    ratio = {}
    for k in (0.0, None):
        kw = {} if k is None else {"shift_sigma_ratio": k}
        det = detect_take(take, "two_hypothesis", frames=frames, **kw)
        m = match_detections(det, take.truth2d[take.truth2d.frame.isin(frames)], max_distance_px=6)
        m = m[(m.kind == "marker") & m.occluded.astype(bool)]
        e = np.concatenate([m.x - m.x_ellipse.astype(float), m.y - m.y_ellipse.astype(float)])
        ratio[k] = np.sqrt(np.mean(e**2)) / np.sqrt(np.mean(m.sigma_px.to_numpy() ** 2))
    assert len(m) >= 40
    assert ratio[0.0] > 3.0 and 0.4 < ratio[None] < 1.5
