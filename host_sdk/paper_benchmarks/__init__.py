"""The paper's locomotion benchmarks, Sprint and Scramble, in the emulator and on a robot
(the top-level ``benchmarks`` package measures the software's performance instead).

- ``sprint``: ``run_sprint`` - cover 5 m from rest as fast as possible, score = 5 m / time;
  fall / lane / firmware-fault detection; offline metrics.
- ``scramble``: ``run_scramble`` - the obstacle course (two obstacles across the lane),
  score = time to complete.
- ``metrics``: cost of transport, orientation error, lateral drift.
- ``search``: parallel parameter search over gaits (concurrent.futures processes; Ray
  optional).
- ``plots``: the PNG figures (matplotlib, Agg backend).

Command line: ``pupper bench sprint|scramble`` (``host_sdk.cli_cmds.bench``).
"""
from host_sdk.paper_benchmarks.common import BenchmarkError  # noqa: F401
