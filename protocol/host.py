"""Host codec of the Pupper protocol, declared with construct (CPython only).

This is the reference definition and the test oracle of the portable codec
(``protocol.wire``). construct is far slower than ``struct`` (README, "Protocol", has the
numbers), so the 1 kHz host path uses ``protocol.wire``.
Everything is generated from ``protocol.schema.MESSAGES``:

- ``PAYLOADS[name]``: one construct ``Struct`` per message payload (``Int8ul`` ..
  ``Float32l``, ``Array`` for arrays, ``PaddedUtf8`` for fixed-size strings);
- ``BODY``: ``msg_id u8 | seq u16 | payload | crc32 u32`` with a construct ``Checksum``;
- ``FRAME``: ``0x7E | stuffed(BODY) | 0x7E`` (RFC 1662 stuffing as a ``Transformed``).

    frame = build("PING", 7, nonce=42)      # bytes, identical to protocol.wire.encode
    msg = parse(frame)                      # Container(name, msg_id, seq, fields, nonfinite)
    msg.fields.nonce                        # 42

The stuffing and CRC here are written independently of ``protocol.framing``.
"""
import binascii
import math

from construct import (
    Adapter, Array, Bytes, Checksum, ChecksumError, Const, Construct, ConstructError,
    Container, Float32l, Float64l, Int8sl, Int8ul, Int16sl, Int16ul, Int32sl, Int32ul,
    Int64sl, Int64ul, NullTerminated, RawCopy, StreamError, Struct, Terminated,
    Transformed, this,
)
from construct.core import stream_read, stream_size, stream_tell, stream_write

from protocol import schema

FLAG = 0x7E
ESCAPE = 0x7D
HEADER_SIZE = 3
CRC_SIZE = 4
OVERHEAD = HEADER_SIZE + CRC_SIZE
MAX_PAYLOAD = 512
MAX_STUFFED = 2 * (OVERHEAD + MAX_PAYLOAD)   # longest legal stuffed body between flags

SCALARS = {
    "b": Int8sl, "B": Int8ul, "h": Int16sl, "H": Int16ul, "i": Int32sl, "I": Int32ul,
    "l": Int32sl, "L": Int32ul, "q": Int64sl, "Q": Int64ul, "f": Float32l, "d": Float64l,
}


class FrameError(ValueError):
    """A frame the host codec refuses: bad flags, stuffing, CRC, id or length."""


# ---- byte stuffing and CRC (independent of protocol.framing) ------------------------

def stuff(data):
    """RFC 1662: 0x7E -> 0x7D 0x5E, 0x7D -> 0x7D 0x5D."""
    out = bytearray()
    for b in data:
        if b == FLAG or b == ESCAPE:
            out.append(ESCAPE)
            out.append(b ^ 0x20)
        else:
            out.append(b)
    return bytes(out)


def unstuff(data):
    """Inverse of ``stuff``; FrameError for a raw flag or an escape not followed by
    0x5D/0x5E."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        b = data[i]
        if b == FLAG:
            raise FrameError("bad stuffing: unescaped 0x7E at offset %d" % i)
        if b == ESCAPE:
            if i + 1 >= n:
                raise FrameError("bad stuffing: 0x7D at the end of the frame")
            e = data[i + 1]
            if e not in (0x5D, 0x5E):
                raise FrameError("bad stuffing: 0x7D followed by 0x%02X at offset %d" % (e, i))
            out.append(e ^ 0x20)
            i += 2
        else:
            out.append(b)
            i += 1
    return bytes(out)


def crc32(data):
    """CRC-32 (IEEE 802.3, reflected, as zlib/binascii)."""
    return binascii.crc32(data) & 0xFFFFFFFF


# ---- construct building blocks ---------------------------------------------------------

class PaddedUtf8(Adapter):
    """Fixed-size UTF-8 string, NUL-padded: parses up to the first NUL (an invalid UTF-8
    string parses to its bytes' repr, as the portable codec does); builds str/bytes of at
    most ``length`` bytes without NUL."""

    def __init__(self, length):
        super().__init__(Bytes(length))
        self.length = length

    def _decode(self, obj, context, path):
        k = obj.find(b"\x00")
        if k >= 0:
            obj = obj[:k]
        try:
            return obj.decode("utf-8")
        except UnicodeDecodeError:
            return str(obj)

    def _encode(self, obj, context, path):
        if isinstance(obj, str):
            obj = obj.encode("utf-8")
        if not isinstance(obj, (bytes, bytearray)):
            raise ConstructError("needs a str, got %r" % (obj,), path=path)
        if len(obj) > self.length:
            raise ConstructError("%d bytes, at most %d fit" % (len(obj), self.length), path=path)
        if b"\x00" in obj:
            raise ConstructError("contains a NUL byte", path=path)
        return bytes(obj) + bytes(self.length - len(obj))


class BytesBeforeTail(Construct):
    """All bytes of the stream except its last ``tail`` (the payload before the CRC)."""

    def __init__(self, tail):
        super().__init__()
        self.tail = tail

    def _parse(self, stream, context, path):
        n = stream_size(stream) - stream_tell(stream, path) - self.tail
        if n < 0:
            raise StreamError("frame too short", path=path)
        return stream_read(stream, n, path)

    def _build(self, obj, stream, context, path):
        stream_write(stream, obj, len(obj), path)
        return obj


def field_construct(f):
    """The construct of one schema ``Field``."""
    if f.wtype == "s":
        return PaddedUtf8(f.count)
    scalar = SCALARS[f.wtype]
    return Array(f.count, scalar) if f.count > 1 else scalar


def payload_struct(mdef):
    """The construct ``Struct`` of one message's payload (all fields, schema order)."""
    return Struct(*[f.name / field_construct(f) for f in mdef.fields])


def _stuff_bytes(data):
    return stuff(data)


def _unstuff_bytes(data):
    return unstuff(data)


BODY = Struct(
    "signed" / RawCopy(Struct(
        "msg_id" / Int8ul,
        "seq" / Int16ul,
        "payload" / BytesBeforeTail(CRC_SIZE),
    )),
    "crc" / Checksum(Int32ul, crc32, this.signed.data),
    Terminated,
)

FRAME = Struct(
    Const(bytes([FLAG])),
    "body" / NullTerminated(Transformed(BODY, _unstuff_bytes, None, _stuff_bytes, None),
                            term=bytes([FLAG])),
    Terminated,
)


def _nonfinite(mdef, fields):
    for f in mdef.fields:
        if f.wtype not in "fd":
            continue
        v = fields[f.name]
        if f.count == 1:
            if not math.isfinite(v):
                return f.name
        else:
            for i, x in enumerate(v):
                if not math.isfinite(x):
                    return "%s[%d]" % (f.name, i)
    return None


class HostCodec:
    """Construct Structs of one message table (``schema.MESSAGES`` by default), with
    ``build`` and ``parse``. A different table (e.g. a later minor version) makes a
    codec for that version."""

    def __init__(self, messages=None):
        self.messages = tuple(schema.MESSAGES if messages is None else messages)
        self.by_name = {m.name: m for m in self.messages}
        self.by_id = {m.id: m for m in self.messages}
        self.payloads = {m.name: payload_struct(m) for m in self.messages}
        self.sizes = {m.name: self.payloads[m.name].sizeof() for m in self.messages}
        self.base_sizes = {}
        self.boundaries = {}
        for m in self.messages:
            size = 0
            base = 0
            bounds = []
            for f in m.fields:
                size += field_construct(f).sizeof()
                if f.since == 0:
                    base = size
                else:
                    bounds.append(size)
            self.base_sizes[m.name] = base
            self.boundaries[m.name] = tuple(bounds)

    def build(self, name, seq, **fields):
        """One complete stuffed frame (both flags) of message ``name``; ``seq`` modulo
        2**16. ValueError naming the field for a missing/unknown field, a wrong count or
        a value that does not fit."""
        mdef = self.by_name.get(name)
        if mdef is None:
            raise ValueError("unknown message %r" % (name,))
        names = [f.name for f in mdef.fields]
        for f in mdef.fields:
            if f.name not in fields:
                raise ValueError("%s: missing field %r" % (name, f.name))
            if f.wtype != "s" and f.count > 1:
                v = fields[f.name]
                try:
                    n = len(v)
                except TypeError:
                    raise ValueError("%s: field %r needs %d values, got %r" % (
                        name, f.name, f.count, v)) from None
                if n != f.count:
                    raise ValueError("%s: field %r needs %d values, got %d" % (
                        name, f.name, f.count, n))
        for k in fields:
            if k not in names:
                raise ValueError("%s: unknown field %r" % (name, k))
        try:
            payload = self.payloads[name].build(fields)
        except (ConstructError, ValueError, TypeError, OverflowError) as e:
            raise ValueError("%s: %s" % (name, _describe_build_error(e))) from None
        return FRAME.build(dict(body=dict(signed=dict(value=dict(
            msg_id=mdef.id, seq=seq & 0xFFFF, payload=payload)))))

    def parse(self, frame):
        """Parse one frame (with or without its flags) into a Container with ``name``,
        ``msg_id``, ``seq``, ``fields`` (a Container in schema order) and ``nonfinite``
        (None or the first NaN/inf float, ``"name[i]"``). Raises FrameError for bad
        stuffing, CRC, unknown id or a payload length no minor version produces."""
        frame = bytes(frame)
        if not frame.startswith(b"\x7e"):
            frame = b"\x7e" + frame
        if len(frame) < 2 or not frame.endswith(b"\x7e"):
            frame = frame + b"\x7e"
        if frame.find(b"\x7e", 1) != len(frame) - 1:
            raise FrameError("not exactly one frame: a 0x7E flag inside")
        if len(frame) - 2 > MAX_STUFFED:
            raise FrameError("oversize: %d stuffed bytes, at most %d" % (
                len(frame) - 2, MAX_STUFFED))
        try:
            parsed = FRAME.parse(frame)
        except FrameError:
            raise
        except ChecksumError as e:
            raise FrameError("bad CRC: %s" % (_one_line(e),)) from None
        except ConstructError as e:
            raise FrameError("malformed frame: %s" % (_one_line(e),)) from None
        header = parsed.body.signed.value
        mdef = self.by_id.get(header.msg_id)
        if mdef is None:
            raise FrameError("unknown message id 0x%02X (seq %d)" % (header.msg_id, header.seq))
        payload = header.payload
        size = self.sizes[mdef.name]
        if len(payload) > size:
            payload = payload[:size]        # a newer minor version: ignore appended fields
        elif len(payload) < size:
            if len(payload) != self.base_sizes[mdef.name] and \
                    len(payload) not in self.boundaries[mdef.name]:
                raise FrameError("%s: payload of %d bytes, expected %d" % (
                    mdef.name, len(payload), size))
            payload = payload + bytes(size - len(payload))  # older minor: zeros
        values = self.payloads[mdef.name].parse(payload)
        fields = Container()
        for f in mdef.fields:
            fields[f.name] = values[f.name]
        return Container(name=mdef.name, msg_id=mdef.id, seq=header.seq, fields=fields,
                         nonfinite=_nonfinite(mdef, fields))


def _one_line(e):
    return " ".join(str(e).split("\n"))


def _describe_build_error(e):
    path = getattr(e, "path", None)
    text = str(e)
    if path:
        # construct paths read "(building) -> field -> ..."; name the field.
        parts = [p.strip() for p in str(path).split("->")]
        fields = [p for p in parts if p and not p.startswith("(")]
        if fields:
            return "field %r: %s" % (fields[0], text.split("\n")[-1])
    return text


DEFAULT = HostCodec()
PAYLOADS = DEFAULT.payloads


def build(name, seq, **fields):
    """``HostCodec().build`` for the current schema (see there)."""
    return DEFAULT.build(name, seq, **fields)


def parse(frame):
    """``HostCodec().parse`` for the current schema (see there)."""
    return DEFAULT.parse(frame)
