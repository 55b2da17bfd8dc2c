"""studio: the ``mocap`` command line, run configs, end-to-end sessions, reports and Rerun recordings.

- :mod:`studio.cli`: the ``mocap`` commands (``demo``, ``simulate``, ``detect``,
  ``calibrate``, ``triangulate``, ``run``, ``report``, ``config``, ``view``, ``info``);
- :mod:`studio.pipeline`: the stages (detect, calibrate, reconstruct, track, evaluate)
  and their result types; :mod:`studio.inputs` and :mod:`studio.outputs`: the checked
  inputs of a run and its files, written all or nothing;
- :mod:`studio.runs` and :mod:`studio.report`: the commands' runs on a take on disk and
  a take's report;
- :mod:`studio.demo` and :mod:`studio.demo_report`: the demo's end-to-end run on the
  simulated studio and its accuracy report;
- :mod:`studio.config`: every parameter of a run, as a TOML file;
- :mod:`studio.recording` and :mod:`studio.rrd`: Rerun recordings, written and read back.
"""
