"""The calibration certificate: PASS or FAIL against stated tolerances, with the suite's version and date.

A studio hands its calibration on with a statement of how good it is. The
certificate checks a :class:`calib.calibrate.CalibrationReport` against
:class:`CertificateTolerances`: the reprojection RMS of every camera, the
standard deviation of the wand length measured by independently triangulated
markers (for a board calibration, :mod:`calib.board_report`: of the board's
corner spacing), and the standard deviation of every camera centre (from the
adjustment's marginals). Each check is one line, PASS or FAIL with its number
and its tolerance; a quantity that was not measured (marginals off) is NOT
MEASURED, and the verdict is PASS only when every check passes. A camera whose
image the wand covered poorly is a warning (it calibrates, but its lens model
is extrapolated near the image's edges).

>>> tol = CertificateTolerances(max_rms_px=0.2)
>>> Check("reprojection RMS", "cam0", 0.31, tol.max_rms_px, "px").line()
'FAIL reprojection RMS cam0: 0.310 px > 0.200 px'
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mocap.options import option, validate

__all__ = ["Check", "CertificateTolerances", "certify", "coverage_warnings", "suite_version", "today_utc",
           "verdict"]


@dataclass(frozen=True)
class CertificateTolerances:
    """The tolerances a calibration is certified against.

    Attributes
    ----------
    max_rms_px : float
        Largest reprojection RMS of any camera over its inlier observations,
        px (default 0.5: a studio's IR cameras reach 0.1-0.3 px; a webcam
        1-2 px and fails it).
    max_wand_length_std_mm : float
        Largest standard deviation of the wand length measured from
        independently triangulated end markers, mm (default 0.5 mm, the
        figure studio vendors quote for a good wand calibration).
    max_board_spacing_std_mm : float
        Largest standard deviation of the distance between neighbouring board
        corners (one square apart) triangulated independently, mm: the board
        calibration's counterpart of the wand length (default 0.5 mm).
    max_centre_sigma_mm : float
        Largest standard deviation of a camera centre from the adjustment's
        marginals, mm (default 2.0 mm; a 120-frame simulated take reaches
        0.6-1.0 mm, and :class:`calib.calibrate.CalibrationOptions` warns over 3 mm).
    min_area_fraction : float
        A camera whose image the wand (or the board) covered over less than this fraction of
        its area (cells of the coverage grid holding a marker) gets a warning
        (default 0.2; a short simulated take covers 25-40 %).
    """

    max_rms_px: float = option(0.5, "largest reprojection RMS of any camera, px", gt=0.0)
    max_wand_length_std_mm: float = option(0.5, "largest standard deviation of the independently "
                                           "triangulated wand length, mm", gt=0.0)
    max_board_spacing_std_mm: float = option(0.5, "largest standard deviation of the independently "
                                             "triangulated board corner spacing, mm", gt=0.0)
    max_centre_sigma_mm: float = option(2.0, "largest standard deviation of a camera centre (marginals), "
                                        "mm", gt=0.0)
    min_area_fraction: float = option(0.2, "warn when the wand (board) covered less than this fraction of a "
                                      "camera's image", ge=0.0, le=1.0)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class Check:
    """One stated tolerance and the value measured against it.

    Attributes
    ----------
    quantity : str
        What is checked ("reprojection RMS").
    subject : str
        A camera's name, or "wand".
    value : float
        Measured, in ``unit``; NaN when not measured.
    tolerance : float
        Largest value that passes, in ``unit``.
    unit : str
    """

    quantity: str
    subject: str
    value: float
    tolerance: float
    unit: str

    @property
    def status(self) -> str:
        """``"PASS"``, ``"FAIL"`` or ``"NOT MEASURED"`` (a NaN value)."""
        if not np.isfinite(self.value):
            return "NOT MEASURED"
        return "PASS" if self.value <= self.tolerance else "FAIL"

    def line(self) -> str:
        """``PASS reprojection RMS cam0: 0.071 px <= 0.500 px`` (or FAIL with ``>``)."""
        head = f"{self.status} {self.quantity} {self.subject}"
        if self.status == "NOT MEASURED":
            return f"{head} (tolerance {self.tolerance:.3f} {self.unit})"
        op = "<=" if self.status == "PASS" else ">"
        return f"{head}: {self.value:.3f} {self.unit} {op} {self.tolerance:.3f} {self.unit}"


def certify(report, tolerances: CertificateTolerances | None = None) -> list[Check]:
    """The checks of a calibration against its tolerances, one per camera and quantity.

    Parameters
    ----------
    report : calib.calibrate.CalibrationReport
    tolerances : CertificateTolerances, optional
        Default :class:`CertificateTolerances`.

    Returns
    -------
    list of Check
        Reprojection RMS of each calibrated camera, the wand length's standard
        deviation, then each camera centre's standard deviation.
    """
    tol = tolerances if tolerances is not None else CertificateTolerances()
    checks = [Check("reprojection RMS", c, float(report.rms_px.get(c, np.nan)), tol.max_rms_px, "px")
              for c in report.cameras]
    checks.append(Check("wand length std", "wand", float(report.wand_length_mm[1]),
                        tol.max_wand_length_std_mm, "mm"))
    checks += [Check("camera centre std", c, float(report.centre_sigma_mm.get(c, np.nan)),
                     tol.max_centre_sigma_mm, "mm") for c in report.cameras]
    return checks


def verdict(checks: Sequence[Check]) -> str:
    """``"PASS"`` when every check passes, ``"FAIL"`` when one fails, else ``"INCOMPLETE"``."""
    states = {c.status for c in checks}
    if "FAIL" in states:
        return "FAIL"
    return "PASS" if states == {"PASS"} else "INCOMPLETE"


def coverage_warnings(report, tolerances: CertificateTolerances | None = None) -> list[str]:
    """A warning for each camera whose image the wand covered less than ``min_area_fraction`` of."""
    tol = tolerances if tolerances is not None else CertificateTolerances()
    cov = report.coverage
    return [f"camera {name}'s image is poorly covered: the wand was seen over {100 * f:.0f}% of it "
            f"(warning below {100 * tol.min_area_fraction:.0f}%); its lens model is extrapolated near "
            "the edges: wave the wand where that camera sees the image's borders"
            for name, f in zip(cov.cameras, np.asarray(cov.area_fraction, float))
            if f < tol.min_area_fraction]


def suite_version() -> str:
    """``mocap-suite <version>`` of the installed suite."""
    from mocap import __version__

    return f"mocap-suite {__version__}"


def today_utc() -> str:
    """Now, UTC, to the minute."""
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
