"""triangulate: 2D centres of many views -> 3D points.

- :func:`triangulate` / :func:`triangulate_full`: labelled points,
  ``(n_cams, N, 2)`` px with NaN = unseen -> ``(N, 3)`` m, batched linear
  solution and Gauss-Newton refinement, RMS, views used, covariance, an
  optional robust choice of views.
- :func:`reconstruct`: unlabelled blobs of one or many frames -> the 3D
  points table, each blob used at most once, ghosts suppressed, occluded
  blobs' two centres decided by the other views (the one-frame search is
  in :mod:`triangulate.matching`; the stacked rig, undistortion and
  projection in :mod:`triangulate.views`).
- :func:`resolve_hypotheses`: labelled points whose views may offer two centres.
- :func:`triangulate_spheres`, :func:`correct_eccentricity`: the sphere
  image's perspective eccentricity removed.
- :func:`fit_taped_spheres` (:mod:`triangulate.sphere_fit`): taped markers
  (crescents in every view) located by fitting the sphere with its hidden
  cap to the pixels of all their views at once.
- :func:`track_points` (:mod:`triangulate.tracks`): 3D points linked into
  trajectories, gaps filled, tracks labelled with :class:`MarkerSet` s
  (:func:`read_marker_set`, :func:`write_marker_set`: marker-set files;
  learn_marker_set: a set learned from a labelled take).
- :func:`write_c3d`, :func:`write_trc`, :func:`read_c3d`, :func:`read_trc`:
  C3D and TRC files for biomechanics tools (re-exported from the base layer,
  :mod:`mocap.motion_files`).
"""

from mocap.motion_files import read_c3d, read_trc, write_c3d, write_trc
from triangulate.correspond import (
    OBSERVATION_COLUMNS,
    POINT_COLUMNS,
    Reconstruction,
    ReconstructOptions,
    blob_ids,
    blob_rows,
    match_frame,
    observed_pixels,
    reconstruct,
)
from triangulate.eccentricity import correct_eccentricity, eccentricity_px, triangulate_spheres
from triangulate.hypotheses import HypothesisChoice, choose_hypotheses, resolve_hypotheses
from triangulate.linear import (
    STATUS,
    RigArrays,
    Triangulation,
    TriangulationInputError,
    rig_arrays,
    triangulate,
    triangulate_full,
)
from triangulate.marker_set_files import (
    MarkerSetFileError,
    learn_marker_set,
    marker_set_from_take,
    read_marker_set,
    write_marker_set,
)
from triangulate.marker_sets import MarkerSet, label_tracks, track_points
from triangulate.sphere_fit import fit_taped_spheres
from triangulate.tracks import TrackerConfig

__all__ = [
    "OBSERVATION_COLUMNS",
    "POINT_COLUMNS",
    "Reconstruction",
    "blob_ids",
    "blob_rows",
    "observed_pixels",
    "STATUS",
    "TrackerConfig",
    "HypothesisChoice",
    "fit_taped_spheres",
    "MarkerSet",
    "MarkerSetFileError",
    "label_tracks",
    "learn_marker_set",
    "marker_set_from_take",
    "read_marker_set",
    "write_marker_set",
    "ReconstructOptions",
    "RigArrays",
    "Triangulation",
    "TriangulationInputError",
    "choose_hypotheses",
    "correct_eccentricity",
    "eccentricity_px",
    "match_frame",
    "read_c3d",
    "read_trc",
    "reconstruct",
    "resolve_hypotheses",
    "rig_arrays",
    "triangulate",
    "triangulate_full",
    "track_points",
    "triangulate_spheres",
    "write_c3d",
    "write_trc",
]
