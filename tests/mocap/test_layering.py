"""The base layer imports no other package of the suite; eval's bound imports no renderer."""

import subprocess
import sys

SUITE = ("calib", "detect", "triangulate", "eval", "datasets", "studio")


def _imported(modules: str) -> set[str]:
    code = (f"import sys; import {modules}; "
            f"print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_the_base_layer_stands_alone():
    mods = "mocap, mocap.errors, mocap.files, mocap.markers, mocap.motion_files, mocap.options, " \
           "mocap.progress, mocap.spots, mocap.trajectories"
    assert _imported(mods).isdisjoint(SUITE)


def test_the_bound_takes_arrays_and_renders_nothing():
    assert "datasets" not in _imported("eval.crb")
