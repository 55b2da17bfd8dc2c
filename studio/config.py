"""The run configuration: every parameter of a run, as a tree of dataclasses read from TOML.

A run config file has one table per stage (``[detect]``, ``[wand]``,
``[calibration]``, ``[bundle]``, ``[triangulate]``, ``[tracking]``,
``[recording]``) plus ``[run]``; the stage tables mirror the option
dataclasses of the stages (``calib.calibrate.CalibrationOptions``,
``calib.bundle.BundleOptions``, ``triangulate.ReconstructOptions``,
``triangulate.tracks.TrackerConfig``), which :meth:`RunConfig.calibration_options`
and its siblings build. Every key is optional: a missing key takes its default, so the
smallest valid file is empty. An unknown table or key, a value of the wrong
type, or a value out of range is an error that names the key and the value.

>>> cfg = RunConfig.from_dict({"detect": {"connectivity": 4}})
>>> cfg.detect.connectivity, cfg.triangulate.min_views
(4, 2)
>>> RunConfig.from_toml(cfg.to_toml()) == cfg
True

``mocap config --default`` prints :func:`default_config_toml`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocap.errors import MocapError
from mocap.files import write_atomic

__all__ = ["BundleConfig", "CalibrationConfig", "ConfigError", "DetectConfig", "RecordingConfig", "RunConfig",
           "RunSection", "TrackingConfig", "TriangulateConfig", "WandConfig", "default_config_toml",
           "load_config"]

_BAR_OFFSETS_M = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)  # datasets.scenes.BAR_OFFSETS_M
_COMPARE = ("binary_com", "grey_com", "grey_com_bg", "ellipse", "two_hypothesis", "gaussian")


class ConfigError(MocapError):
    """A run config is invalid: the message names the file, the key and the value."""


def _f(default: Any, help: str, **rules: Any) -> Any:
    """A config field: default, one-line help (units included) and validation rules.

    Rules: ``choices`` (allowed values), ``each_in`` (allowed items of a list),
    ``ge``/``gt``/``le`` (bounds of a number or of each item of a list), ``min_len``
    (of a list), ``increasing`` (a list's items).
    """
    if isinstance(default, (list, tuple)):
        value = tuple(default)
        return field(default_factory=lambda: value, metadata={"help": help, **rules})
    return field(default=default, metadata={"help": help, **rules})


class _Section:
    """Base of the config sections: validates every field when built."""

    _table = ""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            _check(f"{self._table}.{f.name}", getattr(self, f.name), f, hints[f.name])


@dataclass(frozen=True)
class RunSection(_Section):
    """What the run does besides its stages."""

    _table = "run"

    seed: int = _f(0, "random seed of simulated takes and of any random choice")
    fps: float = _f(0.0, "frame rate of the take, Hz; 0 = the take's own", ge=0.0)


@dataclass(frozen=True)
class DetectConfig(_Section):
    """Marker detection (``detect.detect_markers``)."""

    _table = "detect"

    estimator: str = _f("grey_com_bg", "centre estimator of the run (one of detect.ESTIMATORS)")
    threshold: str | float = _f("iterative", "'iterative', 'otsu', or a fixed value in DN")
    connectivity: int = _f(8, "pixel neighbourhood of a region: 4, 6 or 8", choices=(4, 6, 8))
    min_area_px: int = _f(1, "smallest blob kept, pixels", ge=1)
    max_area_px: int = _f(0, "largest blob kept, pixels; 0 = no limit", ge=0)
    compare: tuple[str, ...] = _f(_COMPARE, "estimators also run and compared in the report")

    def __post_init__(self) -> None:
        super().__post_init__()
        from detect import ESTIMATORS

        for key, names in (("detect.estimator", [self.estimator]), ("detect.compare", self.compare)):
            bad = [e for e in names if e not in ESTIMATORS]
            if bad:
                raise ConfigError(f"{key}: unknown estimator {bad[0]!r}; choose from {ESTIMATORS}")

    def detect_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``detect.detect_markers`` / ``detect.batch.detect_take``."""
        return {"estimator": self.estimator, "threshold": self.threshold,
                "connectivity": self.connectivity, "min_area": self.min_area_px,
                "max_area": self.max_area_px or None}


@dataclass(frozen=True)
class WandConfig(_Section):
    """The calibration wand and the markers."""

    _table = "wand"

    offsets_m: tuple[float, ...] = _f(_BAR_OFFSETS_M, "marker positions along the wand, metres, "
                                      "in order", min_len=3, increasing=True)
    marker_diameter_m: float = _f(0.025, "marker diameter, metres", gt=0.0, le=0.2)


@dataclass(frozen=True)
class CalibrationConfig(_Section):
    """Wand calibration (``calib.calibrate.CalibrationOptions``) and the floor."""

    _table = "calibration"

    min_frames_per_camera: int = _f(30, "frames a camera must see the whole wand in to be calibrated",
                                    ge=1)
    min_frames: int = _f(50, "frames seen whole by two cameras below which calibration stops", ge=1)
    first_pass_frames: int = _f(400, "frames of the first adjustment (finds the distortion)", ge=1)
    marginals: bool = _f(True, "compute camera-centre uncertainties")
    plane_warning: float = _f(0.15, "warn when the wand's motion spread its thinnest way is below "
                              "this (nearly a plane)", ge=0.0)
    plane_error: float = _f(0.02, "stop when that spread is below this (the calibration would be "
                            "wrong by centimetres); 0 accepts any motion", ge=0.0)
    k3: str = _f("auto", "sixth-order radial term: 'auto' (freed where a likelihood-ratio test "
                 "supports it), 'fixed' or 'free'", choices=("auto", "fixed", "free"))
    adaptive_loss: bool = _f(True, "set the second pass's robust scale and outlier threshold from "
                             "the first pass's noise")
    max_rms_px: float = _f(2.0, "stop when a camera's final reprojection RMS is above this, pixels "
                           "(the adjustment did not converge)", gt=0.0)
    max_outlier_fraction: float = _f(0.05, "stop when more than this fraction of the observations "
                                     "end as outliers", ge=0.0, le=1.0)
    wand_fit_warning: float = _f(1.5, "warn when the rigid wand fits worse than free markers by "
                                 "this factor", gt=0.0)
    align_floor: bool = _f(True, "put the world's origin and floor at the L-frame")
    floor_scale_tolerance: float = _f(0.01, "largest relative scale disagreement of the L-frame",
                                      gt=0.0)
    floor_tol_px: float = _f(2.0, "matching tolerance of the L-frame markers, pixels", gt=0.0)


@dataclass(frozen=True)
class BundleConfig(_Section):
    """Bundle adjustment (``calib.bundle.BundleOptions``)."""

    _table = "bundle"

    fixed: tuple[str, ...] = _f(("k3",), "intrinsics held at their start in every camera", each_in=(
        "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"))
    fixed_cameras: tuple[str, ...] = _f((), "cameras whose intrinsics are all held fixed")
    share: tuple[tuple[str, ...], ...] = _f((), "groups of cameras sharing one set of intrinsics, "
                                            "e.g. [[\"cam0\", \"cam1\"]]")
    loss: str = _f("huber", "robust loss: 'huber', 'cauchy' or 'none'", choices=("huber", "cauchy", "none"))
    loss_scale_px: float = _f(2.0, "scale of the robust loss, pixels", gt=0.0)
    outlier_px: float = _f(2.0, "residual above which an observation is reported an outlier, pixels",
                           gt=0.0)
    max_iterations: int = _f(100, "Levenberg-Marquardt iterations at most", ge=1)
    relative_tolerance: float = _f(1e-10, "stop when the cost changes by less than this fraction", gt=0.0)
    frames_per_factor: int = _f(8, "frames per gtsam factor (speed only)", ge=1)


@dataclass(frozen=True)
class TriangulateConfig(_Section):
    """Correspondence and triangulation (``triangulate.ReconstructOptions``)."""

    _table = "triangulate"

    tol_px: float = _f(2.0, "epipolar and reprojection tolerance of the search, pixels", gt=0.0)
    min_views: int = _f(2, "fewest views of a point", ge=2)
    min_support: int = _f(3, "fewest views of a point found by the verified search", ge=2)
    pair_tol_px: float = _f(0.5, "epipolar tolerance of a two-view point, pixels", gt=0.0)
    min_angle_deg: float = _f(2.0, "smallest angle between a seed pair's rays, degrees", ge=0.0)
    robust_px: float = _f(0.3, "the final triangulation drops views off by more, pixels", gt=0.0)
    robust_sigma: float = _f(3.0, "then views off by more than this many of their sigma are dropped, "
                             "the worst first, down to 2 views (0: off)", ge=0.0)
    refine: bool = _f(True, "Gauss-Newton refinement of the final points")
    sigma_px: float = _f(0.1, "2D noise per coordinate where detections give none, pixels", gt=0.0)
    sigma_floor_px: float = _f(0.02, "added in quadrature to the detections' own sigma_px (model "
                               "and calibration errors), pixels", ge=0.0)
    weight_by_sigma: bool = _f(True, "weight the views by the detections' sigma_px column")
    correct_eccentricity: bool = _f(True, "correct the sphere image's eccentricity (marker radius "
                                    "from [wand])")
    max_rounds: int = _f(20, "rounds of the greedy choice per frame", ge=1)
    taped_sphere_fit: bool = _f(True, "bar take: locate points using an occluded blob by fitting the "
                                "sphere with a hidden cap (tape) to all their views (marker radius "
                                "from [wand])")


@dataclass(frozen=True)
class TrackingConfig(_Section):
    """Linking 3D points into trajectories (``triangulate.tracks.TrackerConfig``)."""

    _table = "tracking"

    gate_m: float = _f(0.02, "distance from the prediction always accepted, metres", gt=0.0)
    accel_max_mps2: float = _f(100.0, "largest sustained acceleration of a marker, m/s^2", gt=0.0)
    max_gate_m: float = _f(0.15, "largest gate however long a track was lost, metres", gt=0.0)
    speed_max_mps: float = _f(8.0, "largest speed of a marker, m/s", gt=0.0)
    max_missed: int = _f(10, "frames a track may go unseen and still take a point", ge=0)
    min_length: int = _f(3, "tracks with fewer measured points are dropped (track -1)", ge=1)
    max_gap: int = _f(10, "longest gap filled by interpolation, frames", ge=0)
    fill: str = _f("spline", "gap interpolation: 'spline' or 'linear'", choices=("spline", "linear"))
    fill_context: int = _f(4, "measured frames each side of a gap for the spline", ge=1)


@dataclass(frozen=True)
class RecordingConfig(_Section):
    """The Rerun recording (``studio.recording``)."""

    _table = "recording"

    enabled: bool = _f(True, "write recording.rrd")
    images: bool = _f(True, "include the camera images (the bulk of the file)")
    image_format: str = _f("jpeg", "'jpeg' or 'png' (lossless; always used for 16-bit images)",
                           choices=("jpeg", "png"))
    jpeg_quality: int = _f(90, "JPEG quality, 1-100", ge=1, le=100)
    track_history_frames: int = _f(30, "frames of recent positions drawn behind each track", ge=1)
    detection_radius_px: float = _f(2.0, "radius of a drawn detection, pixels", gt=0.0)


@dataclass(frozen=True)
class RunConfig:
    """Every parameter of a run, one section per stage (see the module docstring)."""

    run: RunSection = field(default_factory=RunSection)
    detect: DetectConfig = field(default_factory=DetectConfig)
    wand: WandConfig = field(default_factory=WandConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    bundle: BundleConfig = field(default_factory=BundleConfig)
    triangulate: TriangulateConfig = field(default_factory=TriangulateConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)

    def __post_init__(self) -> None:
        for sec in dataclasses.fields(self):
            want = _hints(type(self))[sec.name]
            if not isinstance(getattr(self, sec.name), want):
                raise ConfigError(f"[{sec.name}] must be a {want.__name__}, "
                                  f"got {type(getattr(self, sec.name)).__name__}")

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
        sections = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, table in doc.items():
            if name not in sections:
                raise ConfigError(f"{source}: unknown table [{name}] (known: {', '.join(sections)})")
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: [{name}] must be a table, got {table!r}")
            sec_cls = _hints(cls)[name]
            known = {f.name: f for f in dataclasses.fields(sec_cls)}
            values = {}
            for key, raw in table.items():
                if key not in known:
                    raise ConfigError(f"{source}: unknown key {name}.{key} "
                                      f"(known in [{name}]: {', '.join(known)})")
                values[key] = _convert(f"{name}.{key}", raw, _hints(sec_cls)[key], source)
            try:
                kwargs[name] = sec_cls(**values)
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, text: str, source: str = "<config>") -> "RunConfig":
        """Parse TOML text (see :meth:`from_dict`)."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{source}: not valid TOML ({e})") from None
        return cls.from_dict(doc, source)

    # ------------------------------------------------------------------ writing
    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The config as nested dicts of plain TOML types (tuples as lists)."""
        return {sec.name: {f.name: _plain(getattr(getattr(self, sec.name), f.name))
                           for f in dataclasses.fields(getattr(self, sec.name))}
                for sec in dataclasses.fields(self)}

    # ------------------------------------------------------------------ the stages' options
    def bundle_options(self):
        """``calib.bundle.BundleOptions`` of ``[bundle]``."""
        from calib.bundle import BundleOptions

        return _build(BundleOptions, self.bundle)

    def calibration_options(self):
        """``calib.calibrate.CalibrationOptions`` of ``[calibration]`` and ``[bundle]``."""
        from calib.calibrate import CalibrationOptions

        return _build(CalibrationOptions, self.calibration, bundle=self.bundle_options())

    def reconstruct_options(self):
        """``triangulate.ReconstructOptions`` of ``[triangulate]`` (marker radius from ``[wand]``)."""
        from triangulate import ReconstructOptions

        radius = self.wand.marker_diameter_m / 2 if self.triangulate.correct_eccentricity else None
        return _build(ReconstructOptions, self.triangulate, marker_radius_m=radius)

    def tracker_config(self):
        """``triangulate.tracks.TrackerConfig`` of ``[tracking]``."""
        from triangulate.tracks import TrackerConfig

        return _build(TrackerConfig, self.tracking)

    def wand_model(self):
        """``calib.wand.Wand`` of ``[wand]``."""
        from calib.wand import Wand

        return Wand(offsets_m=self.wand.offsets_m)

    def to_toml(self) -> str:
        """The config as TOML text, each key with its help as a comment."""
        blocks = []
        for sec in dataclasses.fields(self):
            value = getattr(self, sec.name)
            title = type(value).__doc__.strip().splitlines()[0].replace("``", "`")
            lines = [f"[{sec.name}]  # {title}"]
            for f in dataclasses.fields(value):
                lines.append(f"{f.name} = {_toml_value(getattr(value, f.name))}"
                             f"  # {f.metadata['help']}")
            blocks.append("\n".join(lines) + "\n")
        return "\n".join(blocks)

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_toml` to ``path`` atomically (temporary name, then rename)."""
        path = Path(path)
        write_atomic(path, self.to_toml())
        return path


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


# ---------------------------------------------------------------------- helpers
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _name(tp: Any, plural: bool = False) -> str:
    if typing.get_origin(tp) is tuple:
        return ("lists" if plural else "a list") + f" of {_name(typing.get_args(tp)[0], True)}"
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " or ".join(_name(a, plural) for a in typing.get_args(tp))
    names = {bool: ("true/false", "true/false"), int: ("an integer", "integers"),
             float: ("a number", "numbers"), str: ("a string", "strings")}
    return names[tp][plural]


def _convert(key: str, raw: Any, tp: Any, source: str) -> Any:
    """Coerce a TOML value to the field's type (ints to floats, lists to tuples) or fail."""
    def bad() -> ConfigError:
        return ConfigError(f"{source}: " * bool(source) + f"{key} must be {_name(tp)}, got {raw!r}")

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return _convert(key, raw, arg, source)
            except ConfigError:
                continue
        raise bad()
    if origin is tuple:
        if not isinstance(raw, list):
            raise bad()
        item = typing.get_args(tp)[0]
        return tuple(_convert(f"{key}[{i}]", v, item, source) for i, v in enumerate(raw))
    if tp is bool:
        if not isinstance(raw, bool):
            raise bad()
        return raw
    if tp is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise bad()
        return raw
    if tp is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
            raise bad()
        return float(raw)
    if tp is str:
        if not isinstance(raw, str):
            raise bad()
        return raw
    raise TypeError(f"config field {key} has an unsupported type {tp}")  # pragma: no cover


def _check(key: str, value: Any, f: dataclasses.Field, tp: Any) -> None:
    """Validate one field's value against its type and its rules."""
    _convert(key, _plain(value), tp, "")
    m = f.metadata
    if "choices" in m and value not in m["choices"]:
        raise ConfigError(f"{key} must be one of {', '.join(map(repr, m['choices']))}, got {value!r}")
    if "each_in" in m:
        bad = [v for v in value if v not in m["each_in"]]
        if bad:
            raise ConfigError(f"{key}: {bad[0]!r} is not one of {', '.join(m['each_in'])}")
    items = value if isinstance(value, tuple) else (value,)
    for v in items:
        if isinstance(v, (str, bool, tuple)):
            continue
        if "ge" in m and not v >= m["ge"]:
            raise ConfigError(f"{key} must be at least {m['ge']}, got {value!r}")
        if "gt" in m and not v > m["gt"]:
            raise ConfigError(f"{key} must be greater than {m['gt']}, got {value!r}")
        if "le" in m and not v <= m["le"]:
            raise ConfigError(f"{key} must be at most {m['le']}, got {value!r}")
    if "min_len" in m and len(value) < m["min_len"]:
        raise ConfigError(f"{key} needs at least {m['min_len']} values, got {list(value)!r}")
    if m.get("increasing") and any(b <= a for a, b in zip(value, value[1:])):
        raise ConfigError(f"{key} must be increasing, got {list(value)!r}")
    if key == "detect.threshold" and isinstance(value, str) and value not in ("iterative", "otsu"):
        raise ConfigError(f"{key} must be 'iterative', 'otsu' or a number in DN, got {value!r}")
    if key == "detect.threshold" and not isinstance(value, str) and not value >= 0:
        raise ConfigError(f"{key} must be a non-negative number of DN, got {value!r}")


def _build(cls: type, section: Any, **extra: Any) -> Any:
    """An option dataclass of a stage from the section's fields that it has, plus ``extra``."""
    names = {f.name for f in dataclasses.fields(cls)}
    values = {f.name: getattr(section, f.name) for f in dataclasses.fields(section) if f.name in names}
    return cls(**values, **extra)


def _plain(value: Any) -> Any:
    return [_plain(v) for v in value] if isinstance(value, tuple) else value


def _toml_value(value: Any) -> str:
    """A scalar or list as inline TOML; floats in their shortest round-trip form."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, int):
        return str(value)
    return repr(float(value))
