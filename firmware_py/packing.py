"""Host-frame packing kernels: the Python references of ``pupper_kernels.pack_f32le_into``,
``pupper_kernels.crc32_append`` and ``pupper_kernels.stuff_into`` (``firmware_py.kernels``
picks the C form where the image has it; ``tests/portable/test_fw_kernels.py`` pins the
two to each other)."""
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


def stuff_into(src, n, dst):
    """RFC 1662 byte stuffing (``protocol.framing``) of ``src[0:n]`` into ``dst[1:]``, with
    a 0x7E flag at ``dst[0]`` and after the data; returns the frame length. ``dst`` must
    hold ``2 n + 2`` bytes."""
    if n < 0 or n > len(src) or len(dst) < 2 * n + 2:
        raise ValueError("n %d: src holds %d bytes, dst %d (needs 2 n + 2)"
                         % (n, len(src), len(dst)))
    dst[0] = 0x7E
    j = 1
    for i in range(n):
        c = src[i]
        if c == 0x7E or c == 0x7D:
            dst[j] = 0x7D
            dst[j + 1] = c ^ 0x20
            j += 2
        else:
            dst[j] = c
            j += 1
    dst[j] = 0x7E
    return j + 1
