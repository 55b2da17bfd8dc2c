"""What every estimator returns: centres inside their blobs or NaN, never an exception."""

import numpy as np
import pandas as pd
from hypothesis import given, settings
from hypothesis import strategies as st

from detect import ESTIMATORS, Centres, detect_blobs, detect_markers
from detect.centres import PIXEL_MARGIN_PX, confine


def _fuzz_image(rng) -> np.ndarray:
    """A small image of random discs (bright and dark) on a random, sloping, noisy background."""
    h, w = rng.integers(1, 40, 2)
    wide = rng.random() < 0.3
    top = 4095 if wide else 255
    img = rng.normal(rng.uniform(0, 0.3) * top, rng.uniform(0, 0.05) * top, (h, w))
    yy, xx = np.mgrid[:h, :w]
    img += rng.uniform(-0.2, 0.2) * top * xx / max(w, 1)
    for _ in range(rng.integers(0, 5)):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.5, 8)
        img[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] += rng.uniform(-0.3, 1.5) * top
    return np.clip(np.rint(img), 0, top).astype(np.uint16 if wide else np.uint8)


def _outside(d: pd.DataFrame, bbox: np.ndarray) -> np.ndarray:
    x, y = d.x.to_numpy(), d.y.to_numpy()
    m = PIXEL_MARGIN_PX + 1e-9
    return ~((x >= bbox[:, 0] - m) & (x <= bbox[:, 2] + m) & (y >= bbox[:, 1] - m) & (y <= bbox[:, 3] + m))


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), method=st.sampled_from(["iterative", "otsu", "noise", "fixed"]))
def test_every_estimator_gives_a_centre_inside_its_blob_or_nan(seed, method):
    """The property of the issue's fuzzing (282 of 2,000 images broke it for ``grey_com_bg``;
    ``circle_ransac`` raised on one image in ten): for every estimator, a centre lies in
    its blob's bounding box + 0.5 px or is NaN with a NaN sigma; occluded blobs (whose
    hypotheses may lie on the hidden side) at least have NaN sigma with a NaN centre."""
    rng = np.random.default_rng(seed)
    img = _fuzz_image(rng)
    thr = float(rng.uniform(0, np.iinfo(img.dtype).max - 1)) if method == "fixed" else method
    blobs = detect_blobs(img, thr)
    for est in ESTIMATORS:
        d = detect_markers(img, est, threshold=thr)
        assert len(d) == blobs.n, est
        if not len(d):
            continue
        nan = d.x.isna().to_numpy()
        assert (nan == d.y.isna().to_numpy()).all(), est
        assert d.sigma_px[nan].isna().all(), est
        occluded = d.occluded.to_numpy()
        bad = _outside(d, blobs.bbox) & ~nan & ~occluded
        assert not bad.any(), (est, d[bad][["x", "y"]], blobs.bbox[bad])


def test_confine_blanks_centres_outside_and_their_sigma():
    class B:
        bbox = np.array([[10, 10, 12, 12], [0, 0, 3, 3], [5, 5, 5, 5]])
        area = np.array([9, 16, 1])

    c = Centres.simple(np.array([12.4, 3.6, np.nan]), np.array([10.0, 1.0, 5.0]),
                       np.array([0.1, 0.2, 0.3]))
    out = confine(c, B)
    assert out.x[0] == 12.4 and np.isnan(out.x[1]) and np.isnan(out.y[1]) and np.isnan(out.sigma[1])
    assert np.isnan(out.sigma[2])              # a NaN centre never keeps a finite sigma
    occ = Centres(x=np.array([20.0, 1.0, 5.0]), y=np.array([10.0, 1.0, 5.0]), sigma=np.ones(3),
                  occluded=np.array([True, False, False]), x_alt=np.array([np.nan, 1.0, 9.0]),
                  y_alt=np.array([np.nan, 1.0, np.nan]))
    out = confine(occ, B)
    assert out.x[0] == 20.0                    # a hypothesis on the hidden side stays
    assert np.isnan(out.x_alt[2]) and out.x_alt[1] == 1.0


def test_registered_estimators_are_confined():
    from detect.centroid import grey_com_bg

    assert grey_com_bg.__wrapped__.__name__ == "grey_com_bg"
