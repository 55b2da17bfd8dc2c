"""The images of the Cramér-Rao bound: a marker's expected signal and the derivatives of its DN."""

import numpy as np
import pytest

from calib.camera import Camera
from datasets.crb_images import CRB_PARAMS, crb_images
from datasets.errors import SceneError
from datasets.geometry import SceneFrame
from datasets.render import Optics, render_signal
from datasets.sensor import Sensor

CAM = Camera.look_at("c", (160, 120), 800.0, (0, 0, 0), (0, 0, 1.0), up=(0, -1, 0))
MARKER = SceneFrame(positions=[[0.0123, 0.0071, 1.0]], radius_m=0.005)  # 4 px radius, off-grid
SENSOR = Sensor(bit_depth=12, marker_peak_e=230.0)


def test_derivative_images_move_the_light_by_one_pixel_per_pixel():
    img = crb_images(CAM, MARKER, 0, sensor=SENSOR)
    assert img.params == CRB_PARAMS and img.derivatives.shape == (5, len(img.flat_index))
    rows, cols = np.divmod(img.flat_index, CAM.width)
    g = SENSOR.gain_dn_per_e
    mu = g * img.own_e
    flux = mu.sum()
    xc, yc = cols - (cols * mu).sum() / flux, rows - (rows * mu).sum() / flux
    d_x, d_y, d_amp, d_bg, d_rad = img.derivatives
    # Moving the image by a pixel moves its light's centroid by about a pixel (the derivatives
    # follow the silhouette's centre, which the limb-darkened light follows to about 1 %), and
    # changes its amount only a little (perspective: the marker is off the optical axis).
    assert (xc * d_x).sum() / flux == pytest.approx(1.0, abs=0.02)
    assert (yc * d_y).sum() / flux == pytest.approx(1.0, abs=0.02)
    assert abs((yc * d_x).sum()) < 0.02 * flux and abs((xc * d_y).sum()) < 0.02 * flux
    assert abs(d_x.sum()) < 0.01 * flux and abs(d_y.sum()) < 0.01 * flux
    np.testing.assert_allclose(d_amp, g * img.own_e)
    assert (d_bg == 1).all() and d_rad.sum() > 0  # a bigger sphere images more light
    # The window's signal is the whole rendered image there (one marker: all its own).
    dense = render_signal(CAM, MARKER, Optics(samples=8), SENSOR).dense().ravel()
    np.testing.assert_allclose(img.signal_e, dense[img.flat_index])
    np.testing.assert_allclose(img.own_e, img.signal_e)
    assert dense[np.setdiff1d(np.arange(dense.size), img.flat_index)].max() <= 1e-3
    assert img.derivatives_half_step is None and not img.saturated.any()


def test_half_step_and_saturation():
    img = crb_images(CAM, MARKER, 0, sensor=Sensor(bit_depth=12, marker_peak_e=1500.0), half_step=True)
    assert img.saturated.sum() > 10
    np.testing.assert_allclose(img.derivatives_half_step[:2], img.derivatives[:2],
                               atol=0.05 * np.abs(img.derivatives[:2]).max())


def test_bad_inputs_raise_scene_errors():
    with pytest.raises(SceneError, match="marker must be a row"):
        crb_images(CAM, MARKER, 1)
    with pytest.raises(SceneError, match="step_px"):
        crb_images(CAM, MARKER, 0, step_px=1.0)
    with pytest.raises(SceneError, match="view"):
        crb_images(CAM, SceneFrame(positions=[[0.0, 0.0, -1.0]], radius_m=0.005), 0)
    with pytest.raises(SceneError, match="Sensor"):
        crb_images(CAM, MARKER, 0, sensor="bright")
