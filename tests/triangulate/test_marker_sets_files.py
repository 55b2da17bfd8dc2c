"""Marker-set files: round trip, learning from a labelled take, bad input named."""

import numpy as np
import pytest

from mocap.errors import MocapError
from mocap.motion_files import read_c3d
from mocap.trajectories import Trajectories
from triangulate.marker_set_files import (
    MarkerSetFileError,
    learn_marker_set,
    marker_set_from_take,
    read_marker_set,
    write_marker_set,
)
from triangulate.marker_sets import MarkerSet

QUALISYS = "datasets/data/Qualisys.c3d"

GOOD = """
name = "lower_body"
tolerance_m = 0.004

[[markers]]
name = "LASI"
[[markers]]
name = "RASI"
[[markers]]
name = "LPSI"
[[markers]]
name = "RPSI"
[[markers]]
name = "L-KNE"

[[segments]]
name = "pelvis"
markers = ["LASI", "RASI", "LPSI", "RPSI"]
distances_m = { "LASI-RASI" = 0.24, "LPSI-RPSI" = 0.09 }
"""


def write(tmp_path, text, name="set.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_file_reads_as_written(tmp_path):
    ms = read_marker_set(write(tmp_path, GOOD))
    assert ms.name == "lower_body" and ms.labels == ("LASI", "RASI", "LPSI", "RPSI", "L-KNE")
    assert ms.tolerance_m == 0.004
    assert ms.segments == (("pelvis", ("LASI", "RASI", "LPSI", "RPSI")),)
    assert ms.distances_m[0, 1] == ms.distances_m[1, 0] == 0.24 and ms.distances_m[2, 3] == 0.09
    assert np.isnan(ms.distances_m[0, 2]) and np.isnan(ms.distances_m[4]).sum() == 4
    again = read_marker_set(write_marker_set(ms, tmp_path / "again.toml"))
    assert again.labels == ms.labels and again.segments == ms.segments
    assert again.tolerance_m == ms.tolerance_m
    np.testing.assert_array_equal(again.distances_m, ms.distances_m)


def test_a_set_without_segments_is_written_as_one_segment(tmp_path):
    bar = MarkerSet.from_offsets("bar", ("b0", "b1", "b2"), (0.0, 0.3, 1.0), tolerance_m=0.002)
    back = read_marker_set(write_marker_set(bar, tmp_path / "bar.toml"))
    assert back.segments == (("bar", ("b0", "b1", "b2")),)
    np.testing.assert_array_equal(back.distances_m, bar.distances_m)


def test_the_set_learned_from_the_qualisys_take_keeps_its_rigid_pairs(tmp_path):
    truth = read_c3d(QUALISYS)
    ms = marker_set_from_take(QUALISYS, "walk")
    assert "R_SCAP" not in ms.labels  # every sample of it is filled: not measured
    assert len(ms.labels) == 54 and ms.name == "walk"
    # Rigid pairs: their distance's standard deviation over the take is under 3 mm.
    i, j = ms.labels.index("L_IAS"), ms.labels.index("R_IAS")
    d = np.linalg.norm(truth.marker("L_IAS") - truth.marker("R_IAS"), axis=1)
    assert ms.distances_m[i, j] == pytest.approx(np.median(d), abs=1e-6)
    knee, hip = ms.labels.index("L_FLE"), ms.labels.index("L_IAS")
    assert np.isnan(ms.distances_m[knee, hip])  # across the hip joint: not rigid
    assert 0.003 <= ms.tolerance_m <= 0.006
    assert sum(len(m) for _, m in ms.segments) == 54
    back = read_marker_set(write_marker_set(ms, tmp_path / "walk.toml"))
    assert back.labels == ms.labels and back.segments == ms.segments
    np.testing.assert_array_equal(back.distances_m, ms.distances_m)


def test_a_template_keeps_its_distances_and_learns_the_missing_ones(tmp_path):
    truth = read_c3d(QUALISYS)
    text = GOOD.replace("LASI", "L_IAS").replace("RASI", "R_IAS").replace("LPSI", "L_IPS") \
        .replace("RPSI", "R_IPS").replace("L-KNE", "L_FLE")
    template = read_marker_set(write(tmp_path, text))
    ms = learn_marker_set(truth, template=template)
    assert ms.labels == template.labels and ms.name == "lower_body"
    assert ms.distances_m[0, 1] == 0.24  # given: kept
    d = np.linalg.norm(truth.marker("L_IAS") - truth.marker("L_IPS"), axis=1)
    assert ms.distances_m[0, 2] == pytest.approx(np.median(d), abs=1e-6)  # learned
    assert np.isnan(ms.distances_m[4, :4]).all()  # the knee is in no segment


@pytest.mark.parametrize("text, match", [
    (GOOD.replace('name = "RPSI"', 'name = "LASI"'), r"markers\[3\].name 'LASI' names a marker twice"),
    (GOOD.replace('"LPSI", "RPSI"]', '"LPSI", "RPSX"]'), r"segments\[0\] \('pelvis'\).markers names 'RPSX'"),
    (GOOD.replace("0.09", "-0.09"), r"distances_m\['LPSI-RPSI'\] must be a positive"),
    (GOOD.replace("0.09", "0"), r"distances_m\['LPSI-RPSI'\] must be a positive"),
    (GOOD.replace('name = "lower_body"', ""), r"top level lacks the key 'name'"),
    (GOOD.replace('markers = ["LASI"', 'marker = ["LASI"'), r"unknown key 'marker' in segments\[0\]"),
    ("colour = 1\n" + GOOD, r"unknown key 'colour' in the file's top level"),
    (GOOD.replace('"LASI-RASI"', '"LASI-KNE"'), r"key 'LASI-KNE' must be two different markers"),
    (GOOD.replace("tolerance_m = 0.004", "tolerance_m = 0"), r"tolerance_m must be a positive"),
    ("name = [", r"not a TOML"),
])
def test_bad_files_are_named_with_the_field_and_the_file(tmp_path, text, match):
    path = write(tmp_path, text)
    with pytest.raises(MarkerSetFileError, match=match) as e:
        read_marker_set(path)
    assert str(path) in str(e.value) and isinstance(e.value, MocapError)


def test_missing_files_and_unusable_takes_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="marker-set file"):
        read_marker_set(tmp_path / "nope.toml")
    with pytest.raises(MarkerSetFileError, match=r"\.c3d or \.trc"):
        marker_set_from_take(write(tmp_path, GOOD))
    wobbly = Trajectories(("a", "b"), np.random.default_rng(0).normal(0, 0.1, (50, 2, 3)))
    with pytest.raises(MarkerSetFileError, match="no pair of markers keeps its distance"):
        learn_marker_set(wobbly)
    template = read_marker_set(write(tmp_path, GOOD))
    with pytest.raises(MarkerSetFileError, match="lacks the marker set 'lower_body'"):
        learn_marker_set(read_c3d(QUALISYS), template=template)
