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
