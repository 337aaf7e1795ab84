"""Host-frame packing for the tick: a field plan built from the protocol's schema, and the
Python references of ``pupper_kernels.pack_fields_into`` and ``pupper_kernels.frame_into``
(a whole frame: fields, CRC-32 trailer, byte stuffing; ``firmware_py.kernels`` picks the C
form where the image has it; ``tests/portable/test_fw_kernels.py`` pins the two to each
other).

A plan says, for every field of one message (the frame header ``msg_id`` and ``seq``
first), where its bytes go and where its values come from: the byte offsets and wire
types are the schema's (``protocol.wire.codec(name).mdef``), the sources the caller's
(``bind``), so a frame is packed from the firmware's own state in one call, without a
format string or argument tuple per frame.
"""
import binascii
import struct
from array import array

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

PLAN_STRIDE = 5      # offset, type (struct character code), count, source, start
HEADER_FIELDS = (("msg_id", "B"), ("seq", "H"))

_F32 = 0x66          # ord("f")
_F64 = 0x64          # ord("d")
_SMALL = 0x3FFFFFFF  # the largest small int of a 32-bit MicroPython
# struct character code -> (format, width, value mask, largest value packed unmasked,
# sign bias of a signed type or 0)
_INT_TYPES = {}
for _ch, _w, _signed in (("B", 1, 0), ("b", 1, 1), ("H", 2, 0), ("h", 2, 1), ("I", 4, 0),
                         ("i", 4, 1)):
    _mask = (1 << (8 * _w)) - 1
    _half = (_mask + 1) >> 1 if _signed else 0
    _top = (_half - 1) if _signed else _mask
    _INT_TYPES[ord(_ch)] = ("<" + _ch, _w, _mask, _top if _top < _SMALL else _SMALL, _half)
_FLOAT_TYPES = {_F32: ("<f", 4), _F64: ("<d", 8)}
del _ch, _w, _signed, _mask, _half, _top


def field_plan(codec, bind):
    """The plan (``array('H')``, ``PLAN_STRIDE`` entries per field) of ``codec`` (a
    ``protocol.wire`` Codec) with every field's values taken from
    ``sources[bind[name][0]][bind[name][1]:][:count]``; ``bind`` names every field of the
    message and ``msg_id`` and ``seq`` (the header), nothing else. Raises ValueError naming
    an unbound, unknown or string field."""
    fields = list(HEADER_FIELDS)
    for f in codec.mdef.fields:
        fields.append((f.name, f.wtype, f.count))
    plan = array("H")
    offset = 0
    for entry in fields:
        name = entry[0]
        code = ord(entry[1])
        count = entry[2] if len(entry) > 2 else 1
        if code in _INT_TYPES:
            width = _INT_TYPES[code][1]
        elif code in _FLOAT_TYPES:
            width = _FLOAT_TYPES[code][1]
        else:
            raise ValueError("%s: field %r of wire type %r is not packed by a plan"
                             % (codec.name, name, entry[1]))
        if name not in bind:
            raise ValueError("%s: field %r has no source" % (codec.name, name))
        src, start = bind[name]
        for v in (offset, code, count, src, start):
            plan.append(v)
        offset += width * count
    if offset != 3 + codec.size:
        raise ValueError("%s: plan of %d bytes, the codec's frame body is %d"
                         % (codec.name, offset, 3 + codec.size))
    if len(bind) != len(fields):
        names = [e[0] for e in fields]
        for k in bind:
            if k not in names:
                raise ValueError("%s: no field %r" % (codec.name, k))
    return plan


@micropython.native
def pack_fields_into(buf, plan, sources):
    """Every field of ``plan`` (``field_plan``) into ``buf``: ``count`` values from
    ``sources[source][start:]``, little-endian in the field's wire type from byte
    ``offset``. Integers are written modulo 2^bits (the u32 counters wrap), floats as
    struct packs them (float32: rounded to nearest). Returns the end of the last field
    (the C kernel returns None)."""
    k = 0
    n_plan = len(plan)
    while k < n_plan:
        off = plan[k]
        code = plan[k + 1]
        count = plan[k + 2]
        src = sources[plan[k + 3]]
        a = plan[k + 4]
        if code == _F32 or code == _F64:
            fmt, width = _FLOAT_TYPES[code]
            for i in range(count):
                struct.pack_into(fmt, buf, off + width * i, src[a + i])
        else:
            fmt, width, mask, top, half = _INT_TYPES[code]
            for i in range(count):
                v = src[a + i]
                if v < -half or v > top:
                    v = ((v + half) & mask) - half
                struct.pack_into(fmt, buf, off + width * i, v)
        k += 5
    end = 0
    k = 0
    while k < n_plan:
        code = plan[k + 1]
        width = _FLOAT_TYPES[code][1] if code == _F32 or code == _F64 else _INT_TYPES[code][1]
        e = plan[k] + width * plan[k + 2]
        if e > end:
            end = e
        k += 5
    return end


def frame_into(raw, plan, sources, out):
    """One frame of ``plan``: the fields into ``raw`` (``pack_fields_into``), the CRC-32 of
    the packed body ``raw[0:n]`` (n: the end of the plan's last field) at ``raw[n:n + 4]``,
    and ``raw[0:n + 4]`` byte-stuffed between two flags into ``out`` (at least
    ``2 len(raw) + 2`` bytes); returns the frame length."""
    if len(out) < 2 * len(raw) + 2:
        raise ValueError("out holds %d bytes, needs %d (2 len(raw) + 2)"
                         % (len(out), 2 * len(raw) + 2))
    n = pack_fields_into(raw, plan, sources)
    crc32_append(raw, n)
    return stuff_into(raw, n + 4, out)


def crc32_append(buf, n):
    """The CRC-32 (IEEE, ``binascii.crc32``) of ``buf[0:n]`` as little-endian u32 into
    ``buf[n:n + 4]`` (the frame trailer)."""
    struct.pack_into("<I", buf, n, binascii.crc32(memoryview(buf)[0:n]) & 0xFFFFFFFF)


@micropython.native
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
