"""The run configuration: every parameter of a run, generated from the stages' option dataclasses.

A run config file has one table per stage, and each table *is* the option
dataclass of that stage, so its keys, their help and their valid ranges are
the library's own (:func:`mocap.options.option` fields):

========================  ==================================================
table                     option dataclass
========================  ==================================================
``[run]``                 :class:`RunSection` (seed, frame rate)
``[detect]``              :class:`DetectSection` (``detect.DetectOptions`` +
                          the estimators compared in the report)
``[wand]``                :class:`WandSection` (the wand's markers)
``[calibration]``         ``calib.calibrate.CalibrationOptions``
``[bundle]``              ``calib.bundle.BundleOptions``
``[triangulate]``         :class:`TriangulateSection`
                          (``triangulate.ReconstructOptions`` + two switches)
``[tracking]``            ``triangulate.tracks.TrackerConfig``
``[recording]``           ``studio.recording.RecordingOptions``
``[certificate]``         ``calib.certificate.CertificateTolerances`` (the
                          calibration report's PASS/FAIL tolerances)
========================  ==================================================

Every key is optional: a missing key takes its default, so the smallest
valid file is empty. An unknown table or key, a value of the wrong type, or a
value out of range is a :class:`ConfigError` that names the file, the key and
the value; it is raised when the config is read, before any stage runs
(:func:`check_for_rig` adds the checks that need the cameras).

>>> cfg = RunConfig.from_dict({"detect": {"connectivity": 4}})
>>> cfg.detect.connectivity, cfg.triangulate.min_views
(4, 2)
>>> RunConfig.from_toml(cfg.to_toml()) == cfg
True

``mocap config --default`` prints :func:`default_config_toml`.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calib.bundle import BundleOptions
from calib.calibrate import CalibrationOptions
from calib.certificate import CertificateTolerances
from calib.wand import Wand
from detect.options import DetectOptions
from mocap.errors import MocapError
from mocap.files import write_atomic
from mocap.markers import BAR_OFFSETS_M, MARKER_DIAMETER_M
from mocap.options import OptionError, convert, option, plain, toml_value, validate
from studio.recording import RecordingOptions
from triangulate.correspond import ReconstructOptions
from triangulate.tracks import TrackerConfig

__all__ = ["ConfigError", "DetectSection", "RunConfig", "RunSection", "TriangulateSection", "WandSection",
           "check_for_rig", "default_config_toml", "load_config"]

_COMPARE = ("binary_com", "grey_com", "grey_com_bg", "ellipse", "two_hypothesis", "gaussian")


class ConfigError(MocapError):
    """A run config is invalid: the message names the file, the key and the value."""


@dataclass(frozen=True)
class RunSection:
    """What the run does besides its stages."""

    seed: int = option(0, "random seed of simulated takes and of any random choice")
    fps: float = option(0.0, "frame rate of the take, Hz; 0 = the take's own", ge=0.0)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class DetectSection(DetectOptions):
    """Marker detection (``detect.DetectOptions``) and the estimators compared in reports."""

    compare: tuple[str, ...] = option(_COMPARE, "estimators also run and compared in the report "
                                      "(takes with the simulator's truth)")

    def __post_init__(self) -> None:
        super().__post_init__()
        from detect import ESTIMATORS

        bad = [e for e in self.compare if e not in ESTIMATORS]
        if bad:
            raise OptionError("compare", f"has unknown estimator {bad[0]!r}; choose from {ESTIMATORS}")

    def options(self) -> DetectOptions:
        """The library's :class:`detect.DetectOptions` of this section."""
        return _build(DetectOptions, self)


@dataclass(frozen=True)
class WandSection:
    """The calibration wand and the markers."""

    offsets_m: tuple[float, ...] = option(BAR_OFFSETS_M, "marker positions along the wand, metres, in "
                                          "order", min_len=3, increasing=True)
    marker_diameter_m: float = option(MARKER_DIAMETER_M, "marker diameter, metres", gt=0.0, le=0.2)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class TriangulateSection(ReconstructOptions):
    """Correspondence and triangulation (``triangulate.ReconstructOptions``), and two switches."""

    correct_eccentricity: bool = option(True, "correct the sphere image's eccentricity (marker radius "
                                        "from [wand])")
    taped_sphere_fit: bool = option(True, "bar take: locate points using an occluded blob by fitting "
                                    "the sphere with a hidden cap (tape) to all their views (marker "
                                    "radius from [wand])")


_SECTIONS: dict[str, type] = {
    "run": RunSection, "detect": DetectSection, "wand": WandSection,
    "calibration": CalibrationOptions, "bundle": BundleOptions, "triangulate": TriangulateSection,
    "tracking": TrackerConfig, "recording": RecordingOptions, "certificate": CertificateTolerances,
}


def _keys(cls: type) -> dict[str, dataclasses.Field]:
    """The fields of an option class that a config file may set."""
    return {f.name: f for f in dataclasses.fields(cls)
            if "help" in f.metadata and f.metadata.get("config", True)}


@dataclass(frozen=True)
class RunConfig:
    """Every parameter of a run, one section per stage (see the module docstring)."""

    run: RunSection = field(default_factory=RunSection)
    detect: DetectSection = field(default_factory=DetectSection)
    wand: WandSection = field(default_factory=WandSection)
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)
    bundle: BundleOptions = field(default_factory=BundleOptions)
    triangulate: TriangulateSection = field(default_factory=TriangulateSection)
    tracking: TrackerConfig = field(default_factory=TrackerConfig)
    recording: RecordingOptions = field(default_factory=RecordingOptions)
    certificate: CertificateTolerances = field(default_factory=CertificateTolerances)

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            value = getattr(self, name)
            if not isinstance(value, cls):
                raise ConfigError(f"[{name}] must be a {cls.__name__}, got {type(value).__name__}")

    # ------------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "<config>") -> "RunConfig":
        """Build a config from a parsed TOML document; missing keys take their defaults.

        Raises
        ------
        ConfigError
            For an unknown table or key, a wrong type or a value out of range
            (the message names ``source``, the key and the value).
        """
        if not isinstance(doc, dict):
            raise ConfigError(f"{source}: a run config must be a table of tables")
        kwargs = {}
        for name, table in doc.items():
            if name not in _SECTIONS:
                raise ConfigError(f"{source}: unknown table [{name}] (known: {', '.join(_SECTIONS)})")
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: [{name}] must be a table, got {table!r}")
            sec_cls = _SECTIONS[name]
            known = _keys(sec_cls)
            hints = typing.get_type_hints(sec_cls)
            values = {}
            try:
                for key, raw in table.items():
                    if key not in known:
                        raise ConfigError(f"{source}: unknown key {name}.{key} "
                                          f"(known in [{name}]: {', '.join(known)})")
                    values[key] = convert(key, raw, hints[key])
                kwargs[name] = sec_cls(**values)
            except OptionError as e:
                raise ConfigError(f"{source}: {e.under(name + '.')}") from None
        config = cls(**kwargs)
        if config.calibration.bundle != config.bundle:  # [bundle] is the calibration's adjustment
            config = dataclasses.replace(config, calibration=dataclasses.replace(
                config.calibration, bundle=config.bundle))
        return config

    @classmethod
    def from_toml(cls, text: str, source: str = "<config>") -> "RunConfig":
        """Parse TOML text (see :meth:`from_dict`)."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{source}: not valid TOML ({e})") from None
        except RecursionError:
            raise ConfigError(f"{source}: nested too deeply to be a run config") from None
        return cls.from_dict(doc, source)

    # ------------------------------------------------------------------ writing
    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The config as nested dicts of plain TOML types (tuples as lists)."""
        return {name: {k: plain(getattr(getattr(self, name), k)) for k in _keys(cls)}
                for name, cls in _SECTIONS.items()}

    def to_toml(self) -> str:
        """The config as TOML text, each key with its help as a comment."""
        blocks = []
        for name, cls in _SECTIONS.items():
            value = getattr(self, name)
            title = (cls.__doc__ or name).strip().splitlines()[0].replace("``", "`")
            lines = [f"[{name}]  # {title}"]
            for key, f in _keys(cls).items():
                lines.append(f"{key} = {toml_value(getattr(value, key))}  # {f.metadata['help']}")
            blocks.append("\n".join(lines) + "\n")
        return "\n".join(blocks)

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_toml` to ``path`` atomically (temporary name, then rename)."""
        path = Path(path)
        write_atomic(path, self.to_toml())
        return path

    # ------------------------------------------------------------------ the stages' options
    def calibration_options(self) -> CalibrationOptions:
        """``calib.calibrate.CalibrationOptions`` with ``[bundle]`` as its adjustment."""
        return dataclasses.replace(self.calibration, bundle=self.bundle)

    def reconstruct_options(self) -> ReconstructOptions:
        """``triangulate.ReconstructOptions`` of ``[triangulate]`` (marker radius from ``[wand]``)."""
        radius = self.wand.marker_diameter_m / 2 if self.triangulate.correct_eccentricity else None
        return _build(ReconstructOptions, self.triangulate, marker_radius_m=radius)

    def wand_model(self) -> Wand:
        """``calib.wand.Wand`` of ``[wand]``."""
        return Wand(offsets_m=self.wand.offsets_m)


def check_for_rig(config: RunConfig, n_cameras: int, source: str = "the run config") -> None:
    """The checks of a config that need the rig: raise :class:`ConfigError` naming the key.

    Parameters
    ----------
    n_cameras : int
        Cameras of the rig the run will use.
    """
    t = config.triangulate
    if t.min_views > n_cameras:
        raise ConfigError(f"{source}: triangulate.min_views is {t.min_views} but the calibration has "
                          f"only {n_cameras} cameras")
    if t.min_support > n_cameras:
        raise ConfigError(f"{source}: triangulate.min_support is {t.min_support} but the calibration "
                          f"has only {n_cameras} cameras")


def load_config(path: str | os.PathLike | None) -> RunConfig:
    """Read a run config file; ``None`` gives the defaults.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ConfigError
        If it is not TOML or has a bad key or value (named in the message).
    """
    if path is None:
        return RunConfig()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"run config not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None
    return RunConfig.from_toml(text, str(path))


def default_config_toml() -> str:
    """The default run config as TOML (what ``mocap config --default`` prints)."""
    return "# mocap run config: every key is optional; missing keys take these defaults\n\n" + \
        RunConfig().to_toml()


def _build(cls: type, section: Any, **extra: Any) -> Any:
    """An option dataclass of a stage from the section's fields that it has, plus ``extra``."""
    names = {f.name for f in dataclasses.fields(cls)}
    values = {f.name: getattr(section, f.name) for f in dataclasses.fields(section)
              if f.name in names and f.name not in extra}
    return cls(**values, **extra)
