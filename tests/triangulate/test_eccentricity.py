"""The sphere image's eccentricity, against the exact silhouette of datasets.silhouette."""

import numpy as np
import pytest

from calib import Rig
from datasets.rigs import default_studio
from datasets.silhouette import perspective_offset_px, silhouette_ellipse
from triangulate import (
    TriangulationInputError,
    eccentricity_px,
    reconstruct,
    rig_arrays,
    triangulate_full,
    triangulate_spheres,
)


def _ellipse_centres(rig, X, radius_m):
    """Exact centres of the spheres' silhouette ellipses, distorted, (n_cams, N, 2) px."""
    out = []
    for cam in rig:
        Xc = cam.to_camera(X)
        ell = silhouette_ellipse(cam.K, Xc, radius_m).center  # ideal pixels
        xy = (ell - cam.K[:2, 2]) / np.diag(cam.K)[:2]
        out.append(cam.normalized_to_pixels(xy))
    return np.stack(out)


def _close_wide_rig():
    """Six cameras 1.6 m from the centre with a 90-degree lens: where eccentricity matters."""
    cams = default_studio(n_cameras=6, radius_m=1.6, height_m=1.5, hfov_deg=90.0).cameras
    return Rig(cams)


def test_offset_matches_the_exact_silhouette():
    rig = _close_wide_rig()
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.4, 0.4, 50), rng.uniform(0.6, 1.4, 50)])
    R = 0.02
    exact = _ellipse_centres(rig, X, R) - rig.project(X)
    off = eccentricity_px(rig_arrays(rig), X, R)
    assert np.abs(off - exact).max() < 1e-9
    # Its length is r_p R^2 / (Z^2 - R^2), radially outward (here without distortion's scale).
    cam = rig[0]
    Xc = cam.to_camera(X)
    ideal = Xc[:, :2] / Xc[:, 2:] * cam.K[0, 0] + cam.K[:2, 2]
    r_p = np.linalg.norm(ideal - cam.K[:2, 2], axis=1)
    expect = perspective_offset_px(r_p, Xc[:, 2], R)
    assert np.allclose(np.linalg.norm(off[0], axis=1), expect, rtol=0.1)
    assert np.all(np.einsum("ni,ni->n", off[0], ideal - cam.K[:2, 2]) > 0)


@pytest.mark.parametrize("close", [False, True])
def test_corrected_centres_triangulate_the_sphere_centre(close):
    rig = _close_wide_rig() if close else default_studio()
    rng = np.random.default_rng(1)
    n = 200
    lim = 0.4 if close else 1.0
    X = np.column_stack([rng.uniform(-lim, lim, n), rng.uniform(-lim, lim, n),
                         rng.uniform(0.6, 1.4, n)])
    R = 0.02
    ell = _ellipse_centres(rig, X, R)
    plain = triangulate_full(rig, ell).points
    fixed = triangulate_spheres(rig, ell, R).points
    err_plain = np.linalg.norm(plain - X, axis=1)
    err = np.linalg.norm(fixed - X, axis=1)
    assert err.max() < 2e-3 * err_plain.max()
    assert err.max() < 1e-7
    twice = triangulate_spheres(rig, ell, R, iterations=2).points
    assert np.linalg.norm(twice - X, axis=1).max() < 1e-9
    if close:  # a close, wide studio: the eccentricity is a visible bias
        assert err_plain.max() > 1e-4
    else:  # the default studio, 40 mm markers: tens of micrometres
        assert err_plain.max() < 5e-5


def test_reconstruct_with_marker_radius():
    rig = _close_wide_rig()
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(-0.3, 0.3, 12), rng.uniform(-0.3, 0.3, 12), rng.uniform(0.7, 1.3, 12)])
    ell = _ellipse_centres(rig, X, 0.02)
    import pandas as pd

    det = pd.DataFrame({"frame": 0, "camera": np.repeat(rig.names, 12),
                        "x": ell[..., 0].ravel(), "y": ell[..., 1].ravel()})
    pts = reconstruct(rig, det, marker_radius_m=0.02).points
    plain = reconstruct(rig, det).points
    assert len(pts) == 12
    got = pts[["x", "y", "z"]].to_numpy()
    d = np.linalg.norm(got[:, None] - X[None], axis=2).min(axis=1)
    d_plain = np.linalg.norm(plain[["x", "y", "z"]].to_numpy()[:, None] - X[None], axis=2).min(axis=1)
    assert d.max() < 1e-7 < d_plain.max()


def test_bad_radius():
    rig = default_studio()
    X = np.array([[0.0, 0.0, 1.0]])
    with pytest.raises(TriangulationInputError, match="radius_m"):
        triangulate_spheres(rig, rig.project(X), -0.01)
    with pytest.raises(TriangulationInputError, match="radius_m"):
        triangulate_spheres(rig, rig.project(X), [0.01, 0.02])
