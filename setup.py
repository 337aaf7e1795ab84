"""Build of the optional C accelerator ``sim_hil._accel`` (all metadata is in pyproject.toml).

The extension is optional: without a C compiler (or Python headers) the build of it fails
quietly and the package works in pure Python (``sim_hil.accel.BACKEND == "python"``).
Floating point must equal the Python reference bit for bit, hence no FMA contraction and no
fast-math.
"""
from setuptools import Extension, setup

setup(ext_modules=[
    Extension("sim_hil._accel", ["sim_hil/_accel.c"], optional=True,
              extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"]),
])
