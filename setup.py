"""Build of the optional compiled kernel; everything else is in pyproject.toml.

``detect._scan`` (C, no dependency but the Python headers) does the two
whole-image passes of detection. It is optional: if it cannot be compiled the
install goes on and detection uses its numpy path (same results, slower).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("detect._scan", ["detect/_scan.c"], optional=True)])
