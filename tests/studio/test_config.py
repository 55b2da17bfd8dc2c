"""The run config: defaults, TOML round trip, validation naming the bad key and value."""

import argparse
import dataclasses
import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.scenes import BAR_OFFSETS_M
from detect import ESTIMATORS
from detect.options import DetectOptions
from mocap.errors import MocapError
from mocap.options import OptionError
from studio import cmd_config
from studio.config import (
    ConfigError,
    DetectSection,
    RunConfig,
    WandSection,
    check_for_rig,
    default_config_toml,
    load_config,
)
from triangulate import ReconstructOptions


def _option_fields(cls) -> set[str]:
    """The fields of an option dataclass a config file may set (help given, not API-only)."""
    return {f.name for f in dataclasses.fields(cls)
            if "help" in f.metadata and f.metadata.get("config", True)}


def _parser():
    p = argparse.ArgumentParser(prog="mocap")
    cmd_config.register(p.add_subparsers(dest="command"))
    return p


def test_defaults_print_as_toml_that_loads_back_to_the_defaults(capsys):
    args = _parser().parse_args(["config", "--default"])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    doc = tomllib.loads(text)
    assert set(doc) == {f.name for f in dataclasses.fields(RunConfig)}
    assert RunConfig.from_dict(doc) == RunConfig()
    assert text == default_config_toml()
    # every key of every section is printed, with its help as a comment
    for sec in dataclasses.fields(RunConfig):
        section = type(getattr(RunConfig(), sec.name))
        assert set(doc[sec.name]) == _option_fields(section), sec.name
        for f in dataclasses.fields(section):
            if f.name in doc[sec.name]:
                assert f"{f.name} = " in text and f.metadata["help"] in text


def test_defaults_match_the_rest_of_the_suite():
    cfg = RunConfig()
    assert cfg.wand.offsets_m == BAR_OFFSETS_M  # the simulated studio's bar
    assert cfg.detect.estimator in ESTIMATORS and set(cfg.detect.compare) <= set(ESTIMATORS)
    from calib.bundle import INTRINSIC_NAMES

    bundle_fixed = next(f for f in dataclasses.fields(cfg.bundle) if f.name == "fixed")
    assert tuple(bundle_fixed.metadata["each_in"]) == INTRINSIC_NAMES
    kw = cfg.detect.options().kwargs()
    assert kw["max_area"] is None and kw["connectivity"] == 8
    assert cfg.detect.options() == DetectOptions()


@pytest.mark.parametrize("section,module,name,api_only,key,value", [
    ("detect", "detect.options", "DetectOptions", set(), "connectivity", 4),
    # per-camera fixes (fixed_by_camera) are set through the API, not the file
    ("bundle", "calib.bundle", "BundleOptions", {"fixed_by_camera"}, "loss_scale_px", 3.0),
    ("calibration", "calib.calibrate", "CalibrationOptions", {"bundle"}, "min_frames", 70),
    ("triangulate", "triangulate", "ReconstructOptions",
     {"marker_radius_m", "box_min_m", "box_max_m", "noise_scale"},
     "tol_px", 1.5),
    ("tracking", "triangulate.tracks", "TrackerConfig", set(), "max_gap", 4),
    ("recording", "studio.recording", "RecordingOptions", set(), "jpeg_quality", 70),
])
def test_sections_are_generated_from_the_stages_option_dataclasses(section, module, name, api_only, key,
                                                                   value):
    """Each table's keys are the library dataclass's option fields: a field added there is a key here."""
    import importlib

    cls = getattr(importlib.import_module(module), name)
    keys = set(RunConfig().to_dict()[section])
    theirs = {f.name for f in dataclasses.fields(cls)}
    assert theirs - api_only <= keys, f"[{section}] lacks {sorted(theirs - api_only - keys)}"
    assert not keys & api_only
    assert keys - theirs == _option_fields(type(getattr(RunConfig(), section))) - _option_fields(cls)
    assert isinstance(getattr(RunConfig(), section), cls)  # the section is (a subclass of) the library's
    for f in theirs - api_only:  # the config's defaults are the library's
        assert getattr(getattr(RunConfig(), section), f) == getattr(cls(), f), f
    cfg = RunConfig.from_dict({section: {key: value}})
    assert getattr(getattr(cfg, section), key) == value
    # what the stage is given carries it
    built = {"detect": lambda c: c.detect.options(), "calibration": lambda c: c.calibration_options(),
             "bundle": lambda c: c.calibration_options().bundle,
             "triangulate": lambda c: c.reconstruct_options()}.get(section, lambda c: getattr(c, section))
    assert type(built(cfg)) is cls and getattr(built(cfg), key) == value


def test_the_extra_keys_of_the_studio_sections():
    d = RunConfig().to_dict()
    assert set(d["triangulate"]) - _option_fields(ReconstructOptions) == {
        "correct_eccentricity", "taped_sphere_fit"}
    assert set(d["detect"]) - _option_fields(DetectOptions) == {"compare"}
    assert set(d["run"]) == {"seed", "fps"} and set(d["wand"]) == {"offsets_m", "marker_diameter_m"}


def test_marker_radius_and_wand_come_from_the_wand_table():
    cfg = RunConfig.from_dict({"wand": {"marker_diameter_m": 0.014, "offsets_m": [0.0, 0.15, 0.5]}})
    assert cfg.reconstruct_options().marker_radius_m == 0.007
    assert tuple(cfg.wand_model().offsets_m) == (0.0, 0.15, 0.5)
    off = RunConfig.from_dict({"triangulate": {"correct_eccentricity": False}})
    assert off.reconstruct_options().marker_radius_m is None
    assert RunConfig.from_dict({"bundle": {"loss": "cauchy"}}).calibration_options().bundle.loss == "cauchy"


def test_a_partial_file_keeps_the_other_defaults(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text('[detect]\nestimator = "two_hypothesis"\nthreshold = 40\n\n'
                    '[tracking]\nmax_gap = 2\n')
    cfg = load_config(path)
    assert cfg.detect.estimator == "two_hypothesis" and cfg.detect.threshold == 40.0
    assert cfg.tracking.max_gap == 2
    assert cfg.triangulate == RunConfig().triangulate and cfg.wand == WandSection()
    args = _parser().parse_args(["config", str(path)])
    assert args.func(args) == 0
    assert load_config(path) == RunConfig.from_toml(capsys.readouterr().out)


@pytest.mark.parametrize("text,needle", [
    ("[detect]\nconnectivity = 5\n", "detect.connectivity must be one of 4, 6, 8, got 5"),
    ("[detect]\nestimator = 'nope'\n", "detect.estimator must be one of binary_com, grey_com"),
    ("[detect]\ncompare = ['grey_com', 'nope']\n", "detect.compare has unknown estimator 'nope'"),
    ("[detect]\nthreshold = 'median'\n", "detect.threshold must be one of iterative, otsu, noise or a "),
    ("[detect]\nmin_area_px = 0\n", "detect.min_area_px must be at least 1, got 0"),
    ("[detect]\nthreshold = -3\n", "detect.threshold must be a number of DN in [0, 65535]"),
    ("[detect]\nfoo = 1\n", "unknown key detect.foo"),
    ("[detection]\nestimator = 'grey_com'\n", "unknown table [detection]"),
    ("detect = 3\n", "[detect] must be a table"),
    ("[wand]\noffsets_m = [0.0, 0.5, 0.2]\n", "wand.offsets_m must be increasing, got [0.0, 0.5, 0.2]"),
    ("[wand]\noffsets_m = [0.0, 0.5]\n", "wand.offsets_m needs at least 3 values"),
    ("[wand]\noffsets_m = [0.0, 'a', 1.0]\n", "wand.offsets_m[1] must be a number, got 'a'"),
    ("[wand]\nmarker_diameter_m = 0\n", "wand.marker_diameter_m must be greater than 0.0, got 0.0"),
    ("[triangulate]\nmin_views = 1.5\n", "triangulate.min_views must be an integer, got 1.5"),
    ("[triangulate]\nmin_views = 1\n", "triangulate.min_views must be at least 2, got 1"),
    ("[triangulate]\nmin_angle_deg = 0\n", "triangulate.min_angle_deg must be greater than 0.0, got 0.0"),
    ("[triangulate]\nmin_views = 4\nmin_support = 3\n", "triangulate.min_support must be at least min_views"),
    ("[triangulate]\nmarker_radius_m = 0.01\n", "unknown key triangulate.marker_radius_m"),
    ("[bundle]\nfixed = ['k3', 'k4']\n", "bundle.fixed has 'k4', which is not one of fx, fy, cx"),
    ("[bundle]\nshare = ['cam0']\n", "bundle.share[0] must be a list of strings, got 'cam0'"),
    ("[tracking]\nfill = 'cubic'\n", "tracking.fill must be one of 'spline', 'linear', got 'cubic'"),
    ("[recording]\nenabled = 1\n", "recording.enabled must be true/false, got 1"),
    ("[recording]\njpeg_quality = 101\n", "recording.jpeg_quality must be at most 100, got 101"),
    ("[bundle]\nloss = 'l1'\n", "bundle.loss must be one of 'huber', 'cauchy', 'none', got 'l1'"),
    ("[run]\nfps = nan\n", "run.fps must be a number, got nan"),
    ("[run\n", "not valid TOML"),
    ("a = " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
    ("[run]\nseed = " + "{a = " * 5000 + "1" + "}" * 5000 + "\n", "nested too deeply"),
])
def test_bad_values_are_named(tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert needle in str(e.value) and str(path) in str(e.value)


def test_missing_file_and_sections_built_in_code_are_checked(tmp_path):
    with pytest.raises(FileNotFoundError, match="run config not found"):
        load_config(tmp_path / "none.toml")
    with pytest.raises(OptionError, match="min_area_px must be at least 1, got 0"):
        DetectSection(min_area_px=0)
    with pytest.raises(ConfigError, match=r"\[wand\] must be a WandSection, got DetectSection"):
        RunConfig(wand=DetectSection())
    assert issubclass(ConfigError, MocapError) and issubclass(OptionError, MocapError)
    assert load_config(None) == RunConfig()
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe[run]\n")
    with pytest.raises(ConfigError, match="bin.toml: not a text file"):
        load_config(tmp_path / "bin.toml")


def test_checks_that_need_the_rig_name_the_key_and_the_cameras():
    cfg = RunConfig.from_dict({"triangulate": {"min_views": 9, "min_support": 9}})
    check_for_rig(cfg, 9)  # a 9-camera rig can
    with pytest.raises(ConfigError, match="triangulate.min_views is 9 but the calibration has only 8 cam"):
        check_for_rig(cfg, 8)
    cfg = RunConfig.from_dict({"triangulate": {"min_support": 5}})
    with pytest.raises(ConfigError, match="triangulate.min_support is 5 .* only 4 cameras"):
        check_for_rig(cfg, 4)
    check_for_rig(RunConfig(), 3)


def test_save_is_atomic_and_round_trips(tmp_path):
    cfg = RunConfig.from_dict({"detect": {"estimator": "ellipse", "connectivity": 4},
                               "wand": {"offsets_m": [0.0, 0.15, 0.5]},
                               "bundle": {"share": [["cam0", "cam1"], ["cam2", "cam3"]]}})
    path = cfg.save(tmp_path / "sub" / "run.toml")
    assert load_config(path) == cfg
    assert [p.name for p in path.parent.iterdir()] == ["run.toml"]


@settings(max_examples=40, deadline=None)
@given(offsets=st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=6, unique=True),
       radius=st.floats(1e-4, 0.2), gate=st.floats(1e-3, 1e3), conn=st.sampled_from([4, 6, 8]),
       thr=st.one_of(st.sampled_from(["iterative", "otsu"]), st.floats(0, 65535)))
def test_any_valid_config_round_trips_through_toml(offsets, radius, gate, conn, thr):
    cfg = RunConfig.from_dict({"wand": {"offsets_m": sorted(offsets), "marker_diameter_m": radius},
                               "triangulate": {"tol_px": gate},
                               "detect": {"connectivity": conn, "threshold": thr}})
    assert RunConfig.from_toml(cfg.to_toml()) == cfg


def test_config_command_needs_default_or_a_file(capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["config"])
    assert e.value.code == 2 and "--default" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parser().parse_args(["config", "--default", "run.toml"])


def test_config_command_refuses_a_bad_file_naming_the_key(tmp_path, capsys):
    from studio.cli import EXIT_BAD_INPUT, main

    path = tmp_path / "run.toml"
    path.write_text("[triangulate]\nmin_angle_deg = 0\n")
    assert main(["config", str(path)]) == EXIT_BAD_INPUT
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mocap: error: ")
    assert "triangulate.min_angle_deg" in err[0] and str(path) in err[0]
    assert captured.out == ""  # not printed as valid
