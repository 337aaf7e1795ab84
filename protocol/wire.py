"""Portable codec of the Pupper protocol: stdlib ``struct`` + ``protocol.framing``.

Runs unchanged under CPython and MicroPython; the firmware uses it, and so does the host
on the 1 kHz path. ``protocol.host`` (construct) is the reference it is tested against.

    frame = encode("PING", seq=7, nonce=42)      # one frame, both flags included
    dec = Decoder()
    for msg in dec.feed(frame):                  # any chunking, any garbage in between
        print(msg.name, msg.seq, msg.nonce)
    dec.stats  # {'frames', 'crc_errors', 'malformed', 'oversize', 'unknown', 'nonfinite', ...}

Decoding never raises on bad input: every dropped segment is counted once. A float field
holding NaN or infinity is reported in ``msg.nonfinite`` (e.g. ``"kp[3]"``) and counted,
so a receiver can refuse it before it reaches control.

The per-message layouts and generated functions are ``protocol.message_codec``. The CRC is
checked against the CRC-32 residue of the whole body, so the CRC is never sliced off or
unpacked. A chunk holding exactly one frame (what a packetised link delivers) skips the
stream loop; on MicroPython, where every allocation costs, such a frame is decoded in place
when its body holds no escape byte.
"""
import binascii
import struct

from protocol import framing, schema
from protocol.message_codec import (FLOAT_TYPES, INT_RANGES, KIND_ARRAY,  # noqa: F401
                                    KIND_SCALAR, KIND_STRING, PACK_ERRORS, RESERVED_NAMES,
                                    Codec, Decoded, build_codecs, _MICROPYTHON, _nf32)

_FLAG = framing.FLAG_BYTES
_FLAG_INT = framing.FLAG
_ESC = b"\x7d"
_MAX_STUFFED = framing.MAX_STUFFED
_OVERHEAD = framing.OVERHEAD
_HEADER = framing.HEADER_SIZE
_RESIDUE = framing.CRC_RESIDUE
_crc32 = binascii.crc32
_unstuff = framing.unstuff

CODECS, CODECS_BY_ID = build_codecs(schema.MESSAGES)


def codec(name):
    """The ``Codec`` of message ``name``; ValueError for an unknown name."""
    c = CODECS.get(name)
    if c is None:
        raise ValueError("unknown message %r" % (name,))
    return c


def _flatten(c, fields):
    """Field dict -> flat value list in wire order, with errors naming the field."""
    values = []
    for f in c.mdef.fields:
        if f.name not in fields:
            raise ValueError("%s: missing field %r" % (c.name, f.name))
        v = fields[f.name]
        if f.wtype == "s":
            if isinstance(v, str):
                v = v.encode()
            elif not isinstance(v, (bytes, bytearray)):
                raise ValueError("%s: field %r needs a str, got %r" % (c.name, f.name, v))
            if len(v) > f.count:
                raise ValueError("%s: field %r is %d bytes, at most %d fit" % (
                    c.name, f.name, len(v), f.count))
            if b"\x00" in v:
                raise ValueError("%s: field %r value %r contains a NUL byte" % (
                    c.name, f.name, v))
            values.append(bytes(v))
        elif f.count > 1:
            try:
                n = len(v)
            except TypeError:
                raise ValueError("%s: field %r needs %d values, got %r" % (
                    c.name, f.name, f.count, v))
            if n != f.count:
                raise ValueError("%s: field %r needs %d values, got %d" % (
                    c.name, f.name, f.count, n))
            values.extend(v)
        else:
            values.append(v)
    if len(fields) != len(c.mdef.fields):
        for k in fields:
            if k not in c.field_names:
                raise ValueError("%s: unknown field %r" % (c.name, k))
    return values


def _locate_pack_error(c, values):
    """Find which field does not fit its wire type; returns a ValueError naming it."""
    if len(values) != c.nvalues:
        return ValueError("%s: needs %d values in wire order, got %d" % (
            c.name, c.nvalues, len(values)))
    index = 0
    for f in c.mdef.fields:
        n = 1 if f.wtype == "s" else f.count
        chunk = values[index:index + n]
        index += n
        if f.wtype == "s":
            v = chunk[0]
            if not isinstance(v, (bytes, bytearray)) or len(v) > f.count:
                return ValueError("%s: field %r value %r does not fit wire type %r" % (
                    c.name, f.name, v, "%ds" % f.count))
            continue
        for k in range(n):
            x = chunk[k]
            bad = False
            if f.wtype in INT_RANGES:
                lo, hi = INT_RANGES[f.wtype]
                bad = not isinstance(x, int) or not lo <= x <= hi
            if not bad:
                try:
                    struct.pack("<" + f.wtype, x)
                except PACK_ERRORS:
                    bad = True
            if bad:
                where = ("%r[%d]" % (f.name, k)) if n > 1 else repr(f.name)
                return ValueError("%s: field %s value %r does not fit wire type %r" % (
                    c.name, where, x, f.wtype))
    return ValueError("%s: values do not fit the wire format" % c.name)


def encode_values(c, seq, values):
    """One complete frame of ``Codec`` c from a flat value sequence in wire order.

    ``seq`` is taken modulo 2**16. Raises ValueError naming the field whose value does not
    fit its wire type (also on MicroPython, whose ``struct`` would wrap integers)."""
    if c.check_ints is not None:
        try:
            ok = c.check_ints(values)
        except (TypeError, IndexError):
            ok = False
        if not ok:
            raise _locate_pack_error(c, list(values))
    try:
        if c._pack is not None:
            body = c._pack(c.id, seq & 0xFFFF, *values)
        else:
            body = struct.pack(c.frame_fmt, c.id, seq & 0xFFFF, *values)
    except PACK_ERRORS:
        raise _locate_pack_error(c, list(values))
    return framing.seal(body)


def encode(name, seq, **fields):
    """Encode message ``name`` with sequence number ``seq`` into one frame (both flags).

    Fields are keyword arguments; arrays are any sequence of the field's count; strings
    are str (UTF-8) or bytes, at most the field's size, without NUL. Raises ValueError
    naming the message and field for a missing or unknown field, a wrong count, or a
    value that does not fit its wire type.
    """
    c = CODECS.get(name)
    if c is None:
        raise ValueError("unknown message %r" % (name,))
    values = None
    if c.flatten is not None:
        values = c.flatten(fields)
    if values is None:
        values = _flatten(c, fields)
    return encode_values(c, seq, values)


class Decoder:
    """Incremental frame decoder: ``feed(bytes) -> [Decoded, ...]``, never raises.

    ``stats`` counts ``frames`` (delivered), ``crc_errors``, ``malformed`` (bad stuffing,
    too short, a payload length no minor version produces), ``oversize`` (longer than the
    bound, or no flag within it), ``unknown`` (intact frame, unknown id), ``nonfinite``
    (delivered, but with a NaN/inf float) and ``bytes`` (fed). With ``report_unknown`` an
    intact frame of unknown id is also returned, as a Decoded named ``"UNKNOWN"``, so a
    firmware can NACK it by seq. With ``report_malformed`` an intact frame (CRC good) of a
    known id whose payload length no minor version produces is still counted as
    ``malformed`` and also returned, as a Decoded named ``"MALFORMED"`` with ``msg_id``
    (the frame's id), ``payload_len`` and ``expected_len`` (this schema's payload size), so
    a firmware can NACK it; a segment too short for id, seq and CRC, or with bad stuffing
    or a bad CRC, names nothing trustworthy and is only counted.
    """

    def __init__(self, messages=None, report_unknown=False, report_malformed=False):
        if messages is None:
            self._by_id = CODECS_BY_ID
        else:
            self._by_id = build_codecs(messages)[1]
        self.report_unknown = report_unknown
        self.report_malformed = report_malformed
        self._pending = b""
        self._discarding = False
        self.stats = {"frames": 0, "crc_errors": 0, "malformed": 0, "oversize": 0,
                      "unknown": 0, "nonfinite": 0, "bytes": 0}

    def reset(self):
        """Forget a partial frame (e.g. after reopening the port); counters stay."""
        self._pending = b""
        self._discarding = False

    def dropped(self):
        """Total segments dropped for any reason."""
        s = self.stats
        return s["crc_errors"] + s["malformed"] + s["oversize"] + s["unknown"]

    def feed(self, data):
        """Consume ``data`` (bytes-like) and return the messages completed by it, in order."""
        if type(data) is not bytes:
            data = bytes(data)
        n = len(data)
        self.stats["bytes"] += n
        pending = self._pending
        if (not pending and n > 2 and data[0] == _FLAG_INT and not self._discarding
                and data.find(_FLAG, 1) == n - 1):
            # Fast path: exactly one whole frame (what a packetised link delivers).
            if _MICROPYTHON:
                msg = self._whole_frame(data, n)
            else:
                msg = self._segment(data[1:n - 1])
            if msg is None:
                return []
            return [msg]
        out = []
        start = 0
        while True:
            j = data.find(_FLAG, start)
            if j < 0:
                break
            if self._discarding:
                self._discarding = False
            else:
                if pending:
                    seg = pending + data[start:j]
                    pending = b""
                else:
                    seg = data[start:j]
                if seg:
                    msg = self._segment(seg)
                    if msg is not None:
                        out.append(msg)
            start = j + 1
        if self._discarding:
            self._pending = b""
            return out
        if start < n:
            rest = data[start:] if start else data
            if pending:
                rest = pending + rest
            if len(rest) > _MAX_STUFFED:
                self.stats["oversize"] += 1
                self._discarding = True
                rest = b""
            self._pending = rest
        else:
            self._pending = pending
        return out

    def _whole_frame(self, data, n):
        """``_segment(data[1:n-1])`` without copying the body (MicroPython, where every
        allocation costs): CRC over a memoryview, decode at offset 1."""
        if n - 2 > _MAX_STUFFED or n - 2 < _OVERHEAD or data.find(_ESC, 1, n - 1) >= 0:
            return self._segment(data[1:n - 1])
        if _crc32(memoryview(data)[1:n - 1]) != _RESIDUE:
            self.stats["crc_errors"] += 1
            return None
        c = self._by_id.get(data[1])
        if c is None or n - 2 - _OVERHEAD < c.size:
            return self._segment(data[1:n - 1])
        msg = c.decode_body(data, 1)
        if msg.nonfinite is not None:
            self.stats["nonfinite"] += 1
        self.stats["frames"] += 1
        return msg

    def _segment(self, seg):
        """Classify and decode one non-empty segment between flags (None if dropped)."""
        stats = self.stats
        if len(seg) > _MAX_STUFFED:
            stats["oversize"] += 1
            return None
        if _ESC in seg:
            seg = _unstuff(seg)
            if seg is None:
                stats["malformed"] += 1
                return None
        nb = len(seg)
        if nb < _OVERHEAD:
            stats["malformed"] += 1
            return None
        if _crc32(seg) != _RESIDUE:
            stats["crc_errors"] += 1
            return None
        c = self._by_id.get(seg[0])
        if c is None:
            stats["unknown"] += 1
            if self.report_unknown:
                return Decoded("UNKNOWN", seg[1] | (seg[2] << 8), seg[0])
            return None
        plen = nb - _OVERHEAD
        if plen >= c.size:
            msg = c.decode_body(seg)
        elif plen == c.base_size or plen in c.boundaries:
            # An older minor version: appended fields it lacks read as zero.
            msg = c.decode_body(seg[:_HEADER + plen] + bytes(c.size - plen))
        else:
            stats["malformed"] += 1
            if self.report_malformed:
                msg = Decoded("MALFORMED", seg[1] | (seg[2] << 8), seg[0])
                msg.payload_len = plen
                msg.expected_len = c.size
                return msg
            return None
        if msg.nonfinite is not None:
            stats["nonfinite"] += 1
        stats["frames"] += 1
        return msg
