"""The host-frame packing kernels (``firmware_py.kernels.pack_fields_into``,
``crc32_append`` and ``stuff_into``: the C form on the images, else
``firmware_py.packing``) and the schema-driven ``field_plan`` against values computed
independently: ``struct`` packing of the written-out layout, the CRC-32 check value and
binascii.crc32 of the frame bytes. Runs everywhere (CPython, unix port, the images)."""
import binascii
import struct
from array import array

from firmware_py import kernels, packing

IMPLS = [packing]
if kernels.NATIVE:
    IMPLS.append(kernels.native)


def _plan(entries):
    plan = array("H")
    for e in entries:
        for v in e:
            plan.append(v)
    return plan


def test_pack_fields_into_writes_each_field_little_endian():
    floats = [0.0, -0.0, 1.0, -2.5, 3.14159, 1e-40, 123456.789, -1e30, 0.1, 7.0, 8.0, 9.5]
    ints = [0x82, 0xBEEF, 0x12345678, 200, -3, 0x7E7D, -129]
    # (offset, type, count, source, start): u8, u16, u32 from the int list, 12 float32 from
    # an array('d'), 2 float32 from a list's middle, a float64, i8/i16 wrapped, i32
    plan = _plan([(0, ord("B"), 1, 0, 0), (1, ord("H"), 1, 0, 1), (3, ord("I"), 1, 0, 2),
                  (7, ord("f"), 12, 1, 0), (55, ord("f"), 2, 2, 3), (63, ord("d"), 1, 2, 0),
                  (71, ord("b"), 1, 0, 4), (72, ord("h"), 1, 0, 6), (74, ord("i"), 1, 0, 4),
                  (78, ord("B"), 1, 0, 3)])
    want = (struct.pack("<BHI", 0x82, 0xBEEF, 0x12345678) + struct.pack("<12f", *floats)
            + struct.pack("<ff", floats[3], floats[4]) + struct.pack("<d", floats[0])
            + struct.pack("<bhiB", -3, -129, -3, 200))
    for impl in IMPLS:
        for arr in (array("d", floats), floats, tuple(floats)):
            buf = bytearray(b"\xee" * 81)
            impl.pack_fields_into(buf, plan, [ints, arr, floats])
            assert bytes(buf[:79]) == want, impl
            assert buf[79:] == b"\xee\xee"


def test_pack_fields_into_wraps_integers_modulo_their_width():
    big = [(1 << 32) + 5, -1, 0x1FFFF, 256 + 7, (1 << 40) + 0x7E7D, 0x3FFFFFFF, 0x40000000]
    plan = _plan([(0, ord("I"), 1, 0, 0), (4, ord("I"), 1, 0, 1), (8, ord("H"), 1, 0, 2),
                  (10, ord("B"), 1, 0, 3), (11, ord("I"), 1, 0, 4), (15, ord("I"), 2, 0, 5)])
    want = struct.pack("<IIHBIII", 5, 0xFFFFFFFF, 0xFFFF, 7, 0x7E7D, 0x3FFFFFFF, 0x40000000)
    for impl in IMPLS:
        buf = bytearray(23)
        impl.pack_fields_into(buf, plan, [big])
        assert bytes(buf) == want, impl


def test_field_plan_follows_the_schema_and_names_what_is_missing():
    from protocol import wire
    c = wire.codec("FAULT")          # code u8, joint i8, value f32, tick u32
    bind = {"msg_id": (0, 0), "seq": (0, 1), "code": (0, 2), "joint": (0, 3),
            "value": (1, 0), "tick": (0, 4)}
    plan = packing.field_plan(c, bind)
    assert list(plan) == [0, ord("B"), 1, 0, 0, 1, ord("H"), 1, 0, 1, 3, ord("B"), 1, 0, 2,
                          4, ord("b"), 1, 0, 3, 5, ord("f"), 1, 1, 0, 9, ord("I"), 1, 0, 4]
    buf = bytearray(3 + c.size)
    for impl in IMPLS:
        impl.pack_fields_into(buf, plan, [[c.id, 9, 13, -1, 12345], [2.5]])
        assert bytes(buf) == struct.pack("<BHBbfI", c.id, 9, 13, -1, 2.5, 12345)
    for broken, word in ((dict(bind, extra=(0, 5)), "extra"), ({"msg_id": (0, 0)}, "seq")):
        try:
            packing.field_plan(c, broken)
        except ValueError as e:
            assert word in str(e) and "FAULT" in str(e), str(e)
        else:
            raise AssertionError("field_plan accepted %r" % broken)
    nack = wire.codec("NACK")        # has a string field: not a plan's
    try:
        packing.field_plan(nack, {})
    except ValueError as e:
        assert "detail" in str(e) or "msg_id" in str(e), str(e)
    else:
        raise AssertionError("field_plan accepted NACK")


def test_crc32_append_writes_the_crc_of_the_body():
    for impl in (packing,):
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
    for impl in (packing.stuff_into,):
        src = bytearray(b"\x01\x7e\x02\x7d\x7d\x5e\x7e") + bytearray(3)
        dst = bytearray(2 * 7 + 2)
        n = impl(src, 7, dst)
        assert bytes(dst[:n]) == b"\x7e\x01\x7d\x5e\x02\x7d\x5d\x7d\x5d\x5e\x7d\x5e\x7e"
        assert bytes(dst[:n]) == (framing.FLAG_BYTES + framing.stuff(bytes(src[:7]))
                                  + framing.FLAG_BYTES)
        assert impl(src, 0, bytearray(2)) == 2


def test_frame_into_makes_the_sealed_frame():
    """Fields, CRC-32 trailer and stuffing in one call: the bytes of protocol.framing.seal
    of the struct-packed body, flag and escape bytes included."""
    from protocol import framing
    plan = _plan([(0, ord("B"), 1, 0, 0), (1, ord("H"), 1, 0, 1), (3, ord("I"), 2, 0, 2),
                  (11, ord("f"), 3, 1, 0)])
    ints = [0x82, 0x7E7D, 0x7E7E7E7E, 0x12345678]
    floats = [1.0, -2.5, 0.1]
    body = struct.pack("<BHII3f", 0x82, 0x7E7D, 0x7E7E7E7E, 0x12345678, 1.0, -2.5, 0.1)
    want = framing.seal(body)
    for impl in IMPLS:
        raw = bytearray(len(body) + 4)
        out = bytearray(2 * len(raw) + 2)
        m = impl.frame_into(raw, plan, [ints, floats], out)
        assert bytes(out[:m]) == want, impl
        crc = struct.unpack("<I", raw[len(body):])[0]
        assert crc == binascii.crc32(body) & 0xFFFFFFFF
