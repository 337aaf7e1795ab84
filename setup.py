"""Build of the optional C kernels ``sim_hil._kernels`` (all metadata is in pyproject.toml).

The extension is optional: without a C compiler (or Python headers) the build of it fails
quietly and the package works in pure Python (``sim_hil.kernels.BACKEND == "python"``).
Floating point must equal the Python reference bit for bit, hence no FMA contraction and no
fast-math.
"""
import hashlib
import os

from setuptools import Extension, setup

SOURCE = os.path.join("sim_hil", "_kernels.c")
with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), SOURCE), "rb") as f:
    # sim_hil.kernels refuses a build whose source differs from the _kernels.c beside it
    SOURCE_SHA256 = hashlib.sha256(f.read()).hexdigest()

setup(ext_modules=[
    Extension("sim_hil._kernels", [SOURCE], optional=True,
              define_macros=[("KERNELS_SOURCE_SHA256", '"%s"' % SOURCE_SHA256)],
              extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"]),
])
