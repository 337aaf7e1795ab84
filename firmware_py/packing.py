"""Host-frame packing kernels: the Python references of ``pupper_kernels.pack_f32le_into``
and ``pupper_kernels.crc32_append`` (``firmware_py.kernels`` picks the C form where the
image has it; ``tests/portable/test_fw_kernels.py`` pins the two to each other)."""
import binascii
import struct


def pack_f32le_into(buf, offset, src, n):
    """The first ``n`` floats of ``src`` (list, tuple or array) as little-endian float32
    into ``buf[offset:offset + 4 n]``."""
    for i in range(n):
        struct.pack_into("<f", buf, offset + 4 * i, src[i])


def crc32_append(buf, n):
    """The CRC-32 (IEEE, ``binascii.crc32``) of ``buf[0:n]`` as little-endian u32 into
    ``buf[n:n + 4]`` (the frame trailer)."""
    struct.pack_into("<I", buf, n, binascii.crc32(memoryview(buf)[0:n]) & 0xFFFFFFFF)
