# pupper-targets: cpython
"""CPython-only forms of firmware tick paths (never in a board image).

Each computes exactly what its portable form computes, bit for bit, in a shape CPython's
interpreter runs faster. The module owning the portable form swaps its CPython form in at
import when it runs under CPython (keeping the portable one as ``_<name>_loop``);
MicroPython neither imports nor compiles this module. The tests pin every pair.

- ``limit_positions``: ``safety.Safety.limit_positions``.
"""


def limit_positions(self, q, dq, tau):
    """``Safety.limit_positions``: a straight-line test that every joint is within its
    limits (the common case: nothing to do) in front of the loop (``_limit_positions_loop``),
    which runs only otherwise; a NaN fails the test, and the loop then leaves it alone, as
    it would have."""
    cfg = self.config
    lo = cfg.q_min
    hi = cfg.q_max
    if (lo[0] <= q[0] <= hi[0] and lo[1] <= q[1] <= hi[1] and lo[2] <= q[2] <= hi[2]
            and lo[3] <= q[3] <= hi[3] and lo[4] <= q[4] <= hi[4] and lo[5] <= q[5] <= hi[5]
            and lo[6] <= q[6] <= hi[6] and lo[7] <= q[7] <= hi[7] and lo[8] <= q[8] <= hi[8]
            and lo[9] <= q[9] <= hi[9] and lo[10] <= q[10] <= hi[10]
            and lo[11] <= q[11] <= hi[11]):
        return
    self._limit_positions_loop(q, dq, tau)
