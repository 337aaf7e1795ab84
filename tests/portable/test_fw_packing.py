"""The host-frame packing kernels (``firmware_py.kernels.pack_f32le_into`` and
``crc32_append``: the C form on the images, else ``firmware_py.packing``) against values
computed independently: ``struct`` packing of the whole vector, and the CRC-32 check value
and binascii.crc32 of the frame bytes. Runs everywhere (CPython, unix port, the images)."""
import binascii
import struct

from firmware_py import kernels, packing

IMPLS = [packing]
if kernels.NATIVE:
    IMPLS.append(kernels.native)


def test_pack_f32le_into_writes_float32_little_endian():
    values = [0.0, -0.0, 1.0, -2.5, 3.14159, 1e-40, 123456.789, -1e30, 0.1, 7.0, 8.0, 9.5]
    for impl in IMPLS:
        for src in (values, tuple(values)):
            buf = bytearray(b"\xee" * 53)
            impl.pack_f32le_into(buf, 3, src, 12)
            assert buf[:3] == b"\xee" * 3
            assert bytes(buf[3:51]) == struct.pack("<12f", *values), impl
            assert buf[51:] == b"\xee\xee"
        buf = bytearray(b"\xee" * 8)
        impl.pack_f32le_into(buf, 0, values, 0)            # n = 0 writes nothing
        assert buf == bytearray(b"\xee" * 8)
        impl.pack_f32le_into(buf, 4, values, 1)
        assert bytes(buf) == b"\xee" * 4 + b"\x00\x00\x00\x00"


def test_crc32_append_writes_the_crc_of_the_body():
    for impl in IMPLS:
        buf = bytearray(b"123456789") + bytearray(4)
        impl.crc32_append(buf, 9)
        assert bytes(buf[9:]) == struct.pack("<I", 0xCBF43926), impl     # the check value
        body = bytearray(range(256)) + bytearray(range(256))
        buf = body + bytearray(b"\x55" * 6)
        impl.crc32_append(buf, len(body))
        assert bytes(buf[:len(body)]) == bytes(body)
        assert struct.unpack("<I", buf[len(body):len(body) + 4])[0] == \
            binascii.crc32(bytes(body)) & 0xFFFFFFFF
        assert bytes(buf[len(body) + 4:]) == b"\x55\x55"
        buf = bytearray(4)
        impl.crc32_append(buf, 0)
        assert bytes(buf) == b"\x00\x00\x00\x00"           # CRC-32 of nothing


def test_stuff_into_makes_the_framed_bytes():
    from protocol import framing
    impls = [packing.stuff_into] + ([kernels.native.stuff_into] if kernels.NATIVE else [])
    for impl in impls:
        src = bytearray(b"\x01\x7e\x02\x7d\x7d\x5e\x7e") + bytearray(3)
        dst = bytearray(2 * 7 + 2)
        n = impl(src, 7, dst)
        assert bytes(dst[:n]) == b"\x7e\x01\x7d\x5e\x02\x7d\x5d\x7d\x5d\x5e\x7d\x5e\x7e"
        assert bytes(dst[:n]) == (framing.FLAG_BYTES + framing.stuff(bytes(src[:7]))
                                  + framing.FLAG_BYTES)
        assert impl(src, 0, bytearray(2)) == 2
