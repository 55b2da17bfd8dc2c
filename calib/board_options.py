"""The settings of :func:`calib.calibrate_board` and its report (what it did and how good it is)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calib.bundle import INTRINSIC_NAMES
from mocap.options import option, validate

__all__ = ["BoardCalibrationOptions", "BoardCalibrationReport"]


@dataclass(frozen=True)
class BoardCalibrationOptions:
    """Settings of :func:`calibrate_board`.

    Attributes
    ----------
    world_frame : int
        Frame whose board pose is the world; -1: the first frame seen by the
        most cameras.
    world : {"board", "floor"}
        "board": the world is the board's frame in ``world_frame``; "floor":
        the floor under the board lying still in ``floor_frames`` (module).
    floor_frames : tuple of int
        Frames in which the board lies still, face up, on the floor.
    board_thickness_m : float
        Height of the printed face above the floor, metres.
    floor_still_deg, floor_still_mm : float
        A warning when the board's poses in ``floor_frames`` spread more
        than this (it moved: the floor is their mean).
    min_corners : int
        A camera's view of the board with fewer corners is left out.
    min_views : int
        Views (frames) of the board each camera needs.
    fixed : tuple of str
        Intrinsics held at their per-camera start (``k3`` by default).
    loss : {"huber", "cauchy", "none"}
        Robust loss of each residual component.
    loss_sigmas : float
        Scale of the robust loss, in units of the estimated residual noise.
    outlier_sigmas : float
        A corner whose residual norm exceeds this many noise sigmas is an outlier.
    min_noise_px : float
        Floor of the estimated noise, px (exact synthetic corners).
    max_iterations : int
        Levenberg-Marquardt iterations per pass at most.
    frames_per_factor : int
        Frames per gtsam factor (speed only).
    marginals : bool
        Compute the camera centres' standard deviations.
    focal_drift_warning : float
        Warn when a camera's focal length ends this fraction away from its guess.
    """

    world_frame: int = option(-1, "frame whose board pose is the world (-1: the first frame seen by "
                              "the most cameras)", ge=-1)
    world: str = option("board", "world: 'board' (the board in world_frame) or 'floor' (the floor "
                        "under the board lying in floor_frames)", choices=("board", "floor"))
    floor_frames: tuple[int, ...] = option((), "frames in which the board lies still, face up, on "
                                           "the floor (world = 'floor')")
    board_thickness_m: float = option(0.0, "height of the board's printed face above the floor, m",
                                      ge=0.0)
    floor_still_deg: float = option(0.05, "warn when the floor frames' board rotations spread more, "
                                    "degrees", gt=0.0)
    floor_still_mm: float = option(1.0, "warn when the floor frames' board positions spread more, mm",
                                   gt=0.0)
    min_corners: int = option(6, "views of the board with fewer corners are left out", ge=4)
    min_views: int = option(4, "views of the board each camera needs", ge=3)
    fixed: tuple[str, ...] = option(("k3",), "intrinsics held at their start", each_in=INTRINSIC_NAMES)
    loss: str = option("huber", "robust loss: 'huber', 'cauchy' or 'none'",
                       choices=("huber", "cauchy", "none"))
    loss_sigmas: float = option(3.0, "robust loss scale, in residual noise sigmas", gt=0.0)
    outlier_sigmas: float = option(6.0, "outlier threshold, in residual noise sigmas", gt=0.0)
    min_noise_px: float = option(0.01, "floor of the estimated residual noise, pixels", gt=0.0)
    max_iterations: int = option(100, "Levenberg-Marquardt iterations per pass at most", ge=1)
    frames_per_factor: int = option(8, "frames per gtsam factor (speed only)", ge=1)
    marginals: bool = option(True, "compute camera-centre uncertainties")
    focal_drift_warning: float = option(0.1, "warn when a focal length ends this fraction away from "
                                        "its guess", gt=0.0)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True, eq=False)
class BoardCalibrationReport:
    """What :func:`calibrate_board` did and how good it is.

    Attributes
    ----------
    cameras : tuple of str
    rms_px : dict of str to float
        Reprojection RMS of each camera's inlier corners, px (root mean square
        of the 2D residual norms).
    n_corners, n_views, outliers : dict of str to int
        Corners used, views used and outlier corners of each camera.
    centre_std_mm : dict of str to float
        Standard deviation of each camera centre (root of the summed variances of
        its three coordinates) relative to the world board, from the marginals
        scaled by the a-posteriori noise, mm; NaN if not computed.
    initial_rms_px : dict of str to float
        ``cv2.calibrateCamera``'s RMS of each camera alone, px.
    noise_px : float
        Robust estimate of the residual noise of one coordinate, px.
    frames : (n_frames,) int
        Frames used (any camera saw the board).
    world_from_board : (n_frames, 4, 4) float
        The board's pose in each of ``frames``, metres.
    world_frame : int
        The frame whose board fixed the adjustment's gauge (the world when
        ``world`` is "board").
    residuals_px : dict of str to (n,) float
        Each camera's inlier residual norms, px.
    rotation_std_deg : dict of str to float
        Standard deviation of each camera's rotation (root of the summed
        variances of its three angles), from the marginals, degrees; NaN if
        not computed.
    world : str
        What the world is: ``"board frame <k>"`` or ``"floor under the board in frames [...]"``.
    tree : list of (str, str, int)
        Edges of the spanning tree: parent, child, shared frames.
    iterations : int
    converged : bool
    time_s : float
    warnings : list of str
    """

    cameras: tuple[str, ...]
    rms_px: dict[str, float]
    n_corners: dict[str, int]
    n_views: dict[str, int]
    outliers: dict[str, int]
    centre_std_mm: dict[str, float]
    initial_rms_px: dict[str, float]
    noise_px: float
    frames: np.ndarray
    world_from_board: np.ndarray
    world_frame: int
    tree: list[tuple[str, str, int]]
    iterations: int
    converged: bool
    time_s: float
    warnings: list[str] = field(default_factory=list)
    world: str = ""
    residuals_px: dict[str, np.ndarray] = field(default_factory=dict)
    rotation_std_deg: dict[str, float] = field(default_factory=dict)

    @property
    def frames_used(self) -> int:
        """Frames in the adjustment."""
        return len(self.frames)
