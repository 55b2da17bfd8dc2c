"""The run config: defaults, TOML round trip, validation naming the bad key and value."""

import argparse
import dataclasses
import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datasets.scenes import BAR_OFFSETS_M
from detect import ESTIMATORS
from studio import cmd_config
from studio.config import ConfigError, DetectConfig, RunConfig, WandConfig, default_config_toml, load_config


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
        for f in dataclasses.fields(getattr(RunConfig(), sec.name)):
            assert f.name in doc[sec.name]
            assert f"{f.name} = " in text and f.metadata["help"] in text


def test_defaults_match_the_rest_of_the_suite():
    cfg = RunConfig()
    assert cfg.wand.offsets_m == BAR_OFFSETS_M  # the simulated studio's bar
    assert cfg.detect.estimator in ESTIMATORS and set(cfg.detect.compare) <= set(ESTIMATORS)
    from calib.bundle import INTRINSIC_NAMES

    bundle_fixed = next(f for f in dataclasses.fields(cfg.bundle) if f.name == "fixed")
    assert tuple(bundle_fixed.metadata["each_in"]) == INTRINSIC_NAMES
    kw = cfg.detect.detect_kwargs()
    assert kw["max_area"] is None and kw["connectivity"] == 8


@pytest.mark.parametrize("build,section,module,name,extra,key,value", [
    # per-camera fixes (fixed_by_camera) are set through the API, not the file
    ("bundle_options", "bundle", "calib.bundle", "BundleOptions", {"fixed_by_camera"}, "loss_scale_px",
     3.0),
    ("calibration_options", "calibration", "calib.calibrate", "CalibrationOptions", {"bundle"},
     "min_frames", 70),
    ("reconstruct_options", "triangulate", "triangulate", "ReconstructOptions", {"marker_radius_m"},
     "tol_px", 1.5),
    ("tracker_config", "tracking", "triangulate.tracks", "TrackerConfig", {}, "max_gap", 4),
])
def test_sections_build_the_stages_options_and_cover_every_one(build, section, module, name, extra, key,
                                                               value):
    import importlib

    cls = getattr(importlib.import_module(module), name)
    ours = {f.name for f in dataclasses.fields(getattr(RunConfig(), section))}
    theirs = {f.name for f in dataclasses.fields(cls)} - set(extra)
    assert theirs <= ours, f"[{section}] lacks {sorted(theirs - ours)}"
    built, default = getattr(RunConfig(), build)(), cls()
    for f in theirs:  # the config's defaults are the library's
        assert getattr(built, f) == getattr(default, f), f
    assert getattr(getattr(RunConfig.from_dict({section: {key: value}}), build)(), key) == value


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
    assert cfg.triangulate == RunConfig().triangulate and cfg.wand == WandConfig()
    args = _parser().parse_args(["config", str(path)])
    assert args.func(args) == 0
    assert load_config(path) == RunConfig.from_toml(capsys.readouterr().out)


@pytest.mark.parametrize("text,needle", [
    ("[detect]\nconnectivity = 5\n", "detect.connectivity must be one of 4, 6, 8, got 5"),
    ("[detect]\nestimator = 'nope'\n", "detect.estimator: unknown estimator 'nope'"),
    ("[detect]\ncompare = ['grey_com', 'nope']\n", "detect.compare: unknown estimator 'nope'"),
    ("[detect]\nthreshold = 'median'\n", "detect.threshold must be 'iterative', 'otsu' or a number"),
    ("[detect]\nthreshold = -3\n", "detect.threshold must be a non-negative"),
    ("[detect]\nfoo = 1\n", "unknown key detect.foo"),
    ("[detection]\nestimator = 'grey_com'\n", "unknown table [detection]"),
    ("detect = 3\n", "[detect] must be a table"),
    ("[wand]\noffsets_m = [0.0, 0.5, 0.2]\n", "wand.offsets_m must be increasing, got [0.0, 0.5, 0.2]"),
    ("[wand]\noffsets_m = [0.0, 0.5]\n", "wand.offsets_m needs at least 3 values"),
    ("[wand]\noffsets_m = [0.0, 'a', 1.0]\n", "wand.offsets_m[1] must be a number, got 'a'"),
    ("[wand]\nmarker_diameter_m = 0\n", "wand.marker_diameter_m must be greater than 0.0, got 0.0"),
    ("[triangulate]\nmin_views = 1.5\n", "triangulate.min_views must be an integer, got 1.5"),
    ("[triangulate]\nmin_views = 1\n", "triangulate.min_views must be at least 2, got 1"),
    ("[bundle]\nfixed = ['k3', 'k4']\n", "bundle.fixed: 'k4' is not one of fx, fy, cx"),
    ("[bundle]\nshare = ['cam0']\n", "bundle.share[0] must be a list of strings, got 'cam0'"),
    ("[tracking]\nfill = 'cubic'\n", "tracking.fill must be one of 'spline', 'linear', got 'cubic'"),
    ("[recording]\nenabled = 1\n", "recording.enabled must be true/false, got 1"),
    ("[recording]\njpeg_quality = 101\n", "recording.jpeg_quality must be at most 100, got 101"),
    ("[bundle]\nloss = 'l1'\n", "bundle.loss must be one of 'huber', 'cauchy', 'none', got 'l1'"),
    ("[run]\nfps = nan\n", "run.fps must be a number, got nan"),
    ("[run\n", "not valid TOML"),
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
    with pytest.raises(ConfigError, match="detect.min_area_px must be at least 1, got 0"):
        DetectConfig(min_area_px=0)
    with pytest.raises(ConfigError, match=r"\[wand\] must be a WandConfig"):
        RunConfig(wand=DetectConfig())
    assert load_config(None) == RunConfig()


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
