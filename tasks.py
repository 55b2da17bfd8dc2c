#!/usr/bin/env python3
"""Set-up and everyday tasks, needing nothing but Python 3.11 and pip.

    python3 tasks.py demo     # create .venv, install the suite, run `mocap demo`
    python3 tasks.py test     # create .venv, install the suite with test extras, run pytest
    python3 tasks.py bench    # also install the benchmark peers, run benchmarks/

Extra arguments after the task go to the command (``python3 tasks.py test -k render``).
The suite lives in its own virtual environment (``.venv``): its top-level package
names (``datasets``, ``eval``, ...) are generic and must not meet other projects'.
"""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
# the cluster extra (dask[distributed], ~5 MB of wheels) so that the LocalCluster tests run
EXTRAS = {"demo": "test", "test": "test,cluster", "bench": "test,bench,cluster"}


def run(*cmd: str | Path) -> None:
    """Echo and run a command in the project folder; raise if it fails."""
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], check=True, cwd=ROOT)


def ensure_env(extras: str) -> None:
    """Create the venv and (re)install the suite when pyproject.toml changed."""
    if not (BIN / "python").exists():
        venv.EnvBuilder(with_pip=True).create(VENV)
        run(BIN / "python", "-m", "pip", "install", "-q", "--upgrade", "pip")
    stamp = VENV / f".installed-{extras.replace(',', '-')}"
    # reinstall when the package's definition or its compiled kernel changed
    sources = [ROOT / "pyproject.toml", ROOT / "setup.py", *ROOT.glob("*/_*.c")]
    if not stamp.exists() or stamp.stat().st_mtime < max(p.stat().st_mtime for p in sources):
        run(BIN / "python", "-m", "pip", "install", "-q", "-e", f".[{extras}]")
        if "bench" in extras:
            # aniposelib depends on the non-headless OpenCV wheel, which would shadow
            # opencv-contrib-python-headless: install it without its dependencies.
            run(BIN / "python", "-m", "pip", "install", "-q", "--no-deps", "aniposelib==0.8.0")
        stamp.touch()


def main(argv: list[str]) -> int:
    """Run one task; return its exit status."""
    if not argv or argv[0] not in EXTRAS:
        print(__doc__)
        return 2
    task, rest = argv[0], argv[1:]
    ensure_env(EXTRAS[task])
    try:
        if task == "demo":
            run(BIN / "mocap", "demo", *rest)
        elif task == "test":
            # one test process per core (pytest-xdist), a test file kept on one worker (its fixtures)
            run(BIN / "python", "-m", "pytest", "-q", "-n", "auto", "--dist", "loadfile", *rest)
        elif task == "bench":
            for script in sorted((ROOT / "benchmarks").glob("bench_*.py")):
                run(BIN / "python", script, *rest)
    except subprocess.CalledProcessError as e:
        return e.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
