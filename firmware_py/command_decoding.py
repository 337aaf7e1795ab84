"""Motion-command decoding kernels: the Python references of ``pupper_kernels``'
``unpack_f32le_into`` and ``first_outside`` (``firmware_py.kernels`` picks the C form where
the image has it; ``tests/portable/test_fw_kernels.py`` pins the two to each other).
``firmware_py.link`` decodes a command's float32 fields into preallocated arrays with the
first, ``firmware_py.core`` tests all of its values against their bounds with the second."""
import math
import struct


def unpack_f32le_into(buf, offset, dst, n):
    """The ``n`` little-endian float32 at ``buf[offset:]`` into ``dst[0:n]`` (a list or
    array); returns the index of the first NaN/inf among them, or -1."""
    if n < 0 or offset < 0 or offset + 4 * n > len(buf):
        raise ValueError("offset %d: %d float32 do not fit in %d bytes" % (offset, n, len(buf)))
    values = struct.unpack_from("<%df" % n, buf, offset)
    first = -1
    for i in range(n):
        x = values[i]
        dst[i] = x
        if first < 0 and not math.isfinite(x):
            first = i
    return first


def first_outside(x, lo, hi, n):
    """The index of the first ``i < n`` whose ``x[i]`` is not within ``[lo[i], hi[i]]``
    (NaN is outside every band), or -1."""
    for i in range(n):
        if not lo[i] <= x[i] <= hi[i]:
            return i
    return -1
