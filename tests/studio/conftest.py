"""Shared fixtures of the studio tests: a small simulated take on disk, and ``mocap`` run two ways."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from calib import Rig

ROOT = Path(__file__).resolve().parents[2]  # the checkout whose packages are tested

NO_RECORDING = "[recording]\nenabled = false\n"


@pytest.fixture(scope="session")
def sim(tmp_path_factory):
    """A 4-frame simulated walk on disk, its true rig saved as a calibration, a config without recording.

    Returns
    -------
    root : Path
        Holds ``walk/`` (the take), ``calibration.toml`` (the true rig with a
        ``[metadata]`` of quality figures) and ``norec.toml``.
    take : Take
    calibration : Path
    """
    from datasets.simulate import simulate

    root = tmp_path_factory.mktemp("sim")
    take = simulate("walk", root / "walk", frames=4, seed=2, workers=1, progress=False)
    meta = {"method": "test", "date": "2026-01-01", "frames_used": 123,
            "rms_px": {c: 0.01 * (i + 1) for i, c in enumerate(take.rig.names)},
            "wand_length_error_mm": 0.02, "wand_length_std_mm": 0.3}
    cal = Rig(tuple(take.rig), metadata=meta).save(root / "calibration.toml")
    (root / "norec.toml").write_text(NO_RECORDING)
    return root, take, cal


@pytest.fixture
def mocap(capsys, tmp_path, monkeypatch):
    """Run ``mocap ARGS...`` in this process: ``(status, stdout, stderr)``.

    An argparse refusal (SystemExit) gives its status; any other exception
    propagates, as it would out of the console script. The working folder is
    the test's ``tmp_path`` (a default output folder lands there).
    """
    from studio.cli import main

    monkeypatch.chdir(tmp_path)

    def run(*argv):
        capsys.readouterr()
        try:
            status = main([str(a) for a in argv])
        except SystemExit as e:
            status = e.code
        out = capsys.readouterr()
        return status, out.out, out.err

    return run


@pytest.fixture(scope="session")
def mocap_process():
    """Run ``python -m studio.cli ARGS...`` in a subprocess, with this checkout's packages first."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])

    def run(*argv, timeout=300):
        return subprocess.run([sys.executable, "-m", "studio.cli", *map(str, argv)], capture_output=True,
                              text=True, timeout=timeout, env=env, cwd=ROOT)

    return run

