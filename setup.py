"""Build of the optional compiled kernels; everything else is in pyproject.toml.

Six small C kernels, no dependency but the Python headers: ``detect._scan``
(the two whole-image passes of detection), ``detect._cutdisc`` (the occlusion test's
cut-disc model and its Levenberg-Marquardt fit, window by window), ``detect._ellipse``
(the rim points' level crossings and the batched direct ellipse fit),
``triangulate._match`` (one frame's correspondence search), ``triangulate._solve``
(labelled triangulation and undistortion, one point at a time: a frame's few points or
millions) and
``triangulate._track`` (the tracker's frame loop: gates and assignments). Each is
optional: if it cannot be compiled the install goes on and its numpy path runs
(same results, slower).
"""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension("detect._scan", ["detect/_scan.c"], optional=True),
    Extension("detect._cutdisc", ["detect/_cutdisc.c"], optional=True),
    Extension("detect._ellipse", ["detect/_ellipse.c"], optional=True),
    Extension("triangulate._match", ["triangulate/_match.c"], optional=True),
    Extension("triangulate._solve", ["triangulate/_solve.c"], optional=True),
    Extension("triangulate._track", ["triangulate/_track.c"], optional=True),
])
