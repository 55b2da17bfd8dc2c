"""studio: the ``mocap`` command line, run configs, end-to-end sessions, reports and Rerun recordings.

- :mod:`studio.cli`: the ``mocap`` commands (``demo``, ``simulate``, ``detect``,
  ``calibrate``, ``triangulate``, ``run``, ``report``, ``config``, ``view``, ``info``);
- :mod:`studio.session` and :mod:`studio.run_report`: the demo's end-to-end run on the
  simulated studio and its accuracy report;
- :mod:`studio.run_take` and :mod:`studio.run_take_report`: the same on a take on disk;
- :mod:`studio.config`: every parameter of a run, as a TOML file;
- :mod:`studio.recording` and :mod:`studio.rrd`: Rerun recordings, written and read back.
"""
