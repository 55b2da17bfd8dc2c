"""Fixtures shared by the whole suite (session-scoped: built once per run).

Rigs and cameras are frozen values, so sharing them between tests is safe. The
studio tests' takes and demo run are in ``tests/studio/conftest.py``.
"""

import pytest

from datasets.rigs import default_studio


@pytest.fixture(scope="session")
def studio_rig():
    """The default 8-camera studio (``datasets.rigs.default_studio``)."""
    return default_studio()
