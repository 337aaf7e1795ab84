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

Speed: each ``Codec`` generates (with ``exec``, where the port has it) one straight-line
function that unpacks a frame body and fills a per-message ``Decoded`` subclass, so a
decode is one ``struct`` call plus attribute stores; the CRC is checked against the CRC-32
residue of the whole body (no slicing or unpacking of the CRC); a chunk holding exactly one
frame skips the stream loop (``framing.unstuff_frame_into``: unstuffed and CRC-checked into
a reused buffer, one C call on the firmware images). The NaN/inf test
(``Codec.nonfinite_test``) is ``isfinite(sum(values))`` on CPython, and on MicroPython
(where float additions allocate) an allocation-free viper scan of the raw float32 words'
exponents, or a big-integer mask test on the raw float bits where there is no viper or
there are float64 fields; all fall back to a per-value scan only when something is
non-finite. (The firmware decodes motion commands into preallocated arrays instead:
``firmware_py.link.CommandSlots``.)
"""
import binascii
import math
import struct
import sys

from protocol import framing, schema

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

_FLAG = framing.FLAG_BYTES
_FLAG_INT = framing.FLAG
_ESC = b"\x7d"
_MAX_STUFFED = framing.MAX_STUFFED
_OVERHEAD = framing.OVERHEAD
_HEADER = framing.HEADER_SIZE
_RESIDUE = framing.CRC_RESIDUE
_crc32 = binascii.crc32
_unstuff = framing.unstuff

_MICROPYTHON = sys.implementation.name == "micropython"

KIND_SCALAR = 0
KIND_ARRAY = 1
KIND_STRING = 2

# Integer wire types and their ranges (MicroPython's struct wraps silently, so encode
# checks ranges itself there; CPython's struct refuses out-of-range values).
INT_RANGES = {
    "b": (-0x80, 0x7F), "B": (0, 0xFF),
    "h": (-0x8000, 0x7FFF), "H": (0, 0xFFFF),
    "i": (-0x80000000, 0x7FFFFFFF), "I": (0, 0xFFFFFFFF),
    "l": (-0x80000000, 0x7FFFFFFF), "L": (0, 0xFFFFFFFF),
    "q": (-0x8000000000000000, 0x7FFFFFFFFFFFFFFF), "Q": (0, 0xFFFFFFFFFFFFFFFF),
}
FLOAT_TYPES = "fd"
# Names a field may not take: they are attributes of every Decoded. (A field may be called
# ``msg_id``, as in ACK/NACK: on such a message the field's value shadows the frame's id,
# which stays available as ``frame_id``.)
RESERVED_NAMES = ("name", "seq", "frame_id", "nonfinite", "as_dict", "_codec")

# What struct raises for a value that does not fit (MicroPython has no struct.error).
PACK_ERRORS = (TypeError, ValueError, OverflowError)
if hasattr(struct, "error"):
    PACK_ERRORS = PACK_ERRORS + (struct.error,)

try:
    _exec = exec
except NameError:  # a port built without exec: generic (slower) code paths
    _exec = None

# MicroPython: a viper scan of the raw float32 words for an all-ones exponent (NaN/inf),
# no allocation (the big-integer mask test makes four ~frame-sized integers per frame).
# None where the port has no viper emitter (or no exec): the mask test then.
_NF32_SRC = """
@micropython.viper
def _nf32(buf, start: int, end: int) -> int:
    p = ptr8(buf)
    i = start
    while i < end:
        if (p[i + 3] & 0x7F) == 0x7F and (p[i + 2] & 0x80) != 0:
            return 1
        i += 4
    return 0
"""
_nf32 = None
if _MICROPYTHON and _exec is not None:
    try:
        import micropython as _micropython
        _g = {"micropython": _micropython}
        _exec(_NF32_SRC, _g)
        _nf32 = _g["_nf32"]
        # (self-check: 1.0, then +inf, -NaN as little-endian float32)
        if (_nf32(b"\x00\x00\x80\x3f", 0, 4) or not _nf32(b"\x00\x00\x80\x7f", 0, 4)
                or not _nf32(b"\x00\x00\xc0\xff", 0, 4)):
            _nf32 = None
        del _g, _micropython
    except Exception:  # noqa: BLE001 - no viper here
        _nf32 = None
del _NF32_SRC


def _decode_str(s):
    """Fixed-size string field -> str: up to the first NUL, UTF-8 (repr if invalid)."""
    k = s.find(b"\x00")
    if k >= 0:
        s = s[:k]
    try:
        return s.decode()
    except UnicodeError:
        return str(s)


class Decoded:
    """A decoded message: ``name``, ``seq``, ``msg_id`` and ``frame_id`` (the frame's id;
    in ACK/NACK ``msg_id`` is the field, the acknowledged id), ``nonfinite`` (None, or the
    first offending float field as ``"name[i]"``) and one attribute per field (tuples for
    arrays, str for strings). Each message's decoder returns instances of a subclass whose
    ``name``, ``msg_id`` and ``frame_id`` are class attributes."""

    nonfinite = None
    _codec = None

    def __init__(self, name, seq, msg_id):
        self.name = name
        self.seq = seq
        self.msg_id = msg_id
        self.frame_id = msg_id

    def as_dict(self):
        """Fields as a dict in schema order (without name/seq)."""
        c = self._codec
        d = {}
        if c is not None:
            for n in c.field_names:
                d[n] = getattr(self, n)
        return d

    def __repr__(self):
        return "<%s seq=%d %r>" % (self.name, self.seq, self.as_dict())


def _first_nonfinite(c, t):
    """Name (``"kp[3]"`` for arrays) of the first NaN/inf float in unpacked tuple ``t``
    (``c.layout`` indices, i.e. without the id/seq header), or None."""
    for name, a, b, kind in c.float_fields:
        for i in range(a, b):
            if not math.isfinite(t[i]):
                return ("%s[%d]" % (name, i - a)) if kind == KIND_ARRAY else name
    return None


class Codec:
    """Precomputed struct layout of one ``MessageDef``.

    ``fmt`` is the payload format, ``size`` its length, ``base_size`` the length without
    fields appended by later minor versions, ``layout`` (name, start, stop, kind) slices of
    the unpacked tuple, ``boundaries`` the payload lengths a sender of any minor may use.
    ``frame_fmt`` is ``"<BH"`` (id, seq) followed by the payload. ``decode_body(buf, off)``
    turns an unstuffed, CRC-checked body starting at ``buf[off]`` (``off`` 0 or 1, i.e.
    a body or a whole unstuffed frame with its flags) of ``_HEADER + size`` or more bytes
    into a ``Decoded``; ``cls`` is the ``Decoded`` subclass it returns.
    """

    def __init__(self, mdef):
        self.mdef = mdef
        self.id = mdef.id
        self.name = mdef.name
        fmt = "<"
        layout = []
        index = 0
        size = 0
        base_size = 0
        boundaries = []
        has_string = False
        float_fields = []
        float_words = []     # (byte offset in payload, width) of every float value
        int_slots = []       # (value index, lo, hi, field name)
        for f in mdef.fields:
            if f.name in RESERVED_NAMES:
                raise ValueError("%s: field name %r is reserved" % (mdef.name, f.name))
            if f.wtype == "s":
                fmt += "%ds" % f.count
                layout.append((f.name, index, index + 1, KIND_STRING))
                index += 1
                has_string = True
                size = struct.calcsize(fmt)
            else:
                if f.count < 1:
                    raise ValueError("%s: field %r has count %d" % (mdef.name, f.name, f.count))
                fmt += ("%d%s" % (f.count, f.wtype)) if f.count > 1 else f.wtype
                kind = KIND_ARRAY if f.count > 1 else KIND_SCALAR
                layout.append((f.name, index, index + f.count, kind))
                width = struct.calcsize("<" + f.wtype)
                if f.wtype in FLOAT_TYPES:
                    float_fields.append((f.name, index, index + f.count, kind))
                    for k in range(f.count):
                        float_words.append((size + k * width, width))
                elif f.wtype in INT_RANGES:
                    lo, hi = INT_RANGES[f.wtype]
                    for k in range(f.count):
                        int_slots.append((index + k, lo, hi, f.name))
                index += f.count
                size = struct.calcsize(fmt)
            if f.since == 0:
                base_size = size
            else:
                boundaries.append(size)
        if size > framing.MAX_PAYLOAD:
            raise ValueError("%s: payload of %d bytes exceeds MAX_PAYLOAD %d" % (
                mdef.name, size, framing.MAX_PAYLOAD))
        self.fmt = fmt
        self.frame_fmt = "<BH" + fmt[1:]
        self.size = struct.calcsize(fmt)
        self.base_size = base_size
        self.boundaries = tuple(boundaries)
        self.layout = tuple(layout)
        self.float_fields = tuple(float_fields)
        self.has_string = has_string
        self.nvalues = index
        self.field_names = tuple(f.name for f in mdef.fields)
        self.int_slots = tuple(int_slots)
        # Big-integer masks over the frame body (header included) for the NaN/inf test:
        # a float is non-finite iff its exponent bits are all ones, i.e. iff adding one
        # to the (masked) exponent carries into the (masked-off) sign bit.
        mask = 0
        one = 0
        sign = 0
        for off, width in float_words:
            bit = 8 * (_HEADER + off)
            if width == 4:
                mask |= 0x7F800000 << bit
                one |= 0x00800000 << bit
                sign |= 0x80000000 << bit
            else:
                mask |= 0x7FF0000000000000 << bit
                one |= 0x0010000000000000 << bit
                sign |= 0x8000000000000000 << bit
        # (for a body at offset 0, and at offset 1 behind a flag byte)
        self._nf_mask = (mask, mask << 8)
        # contiguous runs [start, end) of float32 words in the frame body, or None when
        # there are float64 fields (the viper scan knows float32 only)
        runs = []
        for off, width in float_words:
            if width != 4:
                runs = None
                break
            a = _HEADER + off
            if runs and runs[-1][1] == a:
                runs[-1][1] = a + 4
            else:
                runs.append([a, a + 4])
        self.f32_runs = None if runs is None else tuple((r[0], r[1]) for r in runs)
        # how decode_body tests for NaN/inf: "sum" (CPython, no strings), "viper"
        # (MicroPython with float32 fields only), "mask" (the big-integer test), or None
        self.nonfinite_test = None
        if float_fields:
            if not _MICROPYTHON and not has_string:
                self.nonfinite_test = "sum"
            elif _nf32 is not None and self.f32_runs and len(self.f32_runs) <= 4:
                self.nonfinite_test = "viper"
            else:
                self.nonfinite_test = "mask"
        self._nf_one = (one, one << 8)
        self._nf_sign = (sign, sign << 8)
        try:
            self._pack = struct.Struct(self.frame_fmt).pack
            self._unpack_from = struct.Struct(self.frame_fmt).unpack_from
        except AttributeError:  # MicroPython has no struct.Struct
            self._pack = None
            self._unpack_from = None
        self.cls = self._make_class()
        self.decode_body = None
        self.check_ints = None
        self.flatten = None
        if _exec is not None:
            self.decode_body = self._generate_decoder()
            if not has_string:
                self.flatten = self._generate_flatten()
            if _MICROPYTHON and int_slots:
                self.check_ints = self._generate_int_check()
        if self.decode_body is None:
            self.decode_body = self._generic_decoder
        if _MICROPYTHON and int_slots and self.check_ints is None:
            self.check_ints = self._generic_int_check

    def _make_class(self):
        """A fresh subclass of Decoded for this message (name, msg_id as class attributes)."""
        class _Message(Decoded):
            pass
        _Message.name = self.name
        _Message.msg_id = self.id
        _Message.frame_id = self.id
        _Message._codec = self
        return _Message

    def _nonfinite_src(self):
        kind = self.nonfinite_test
        if kind is None:
            return None
        if kind == "viper":
            return "    if %s:\n" % " or ".join(
                "_nf32(b, o + %d, o + %d)" % r for r in self.f32_runs)
        if kind == "mask":
            return "    if ((_from_bytes(b, 'little') & _M[o]) + _ONE[o]) & _S[o]:\n"
        return "    if not _isfinite(_sum(t)):\n"

    def _generate_decoder(self):
        lines = ["def _dec(b, o=0):\n"]
        if self._unpack_from is not None:
            lines.append("    t = _unpack_from(b, o)\n")
        else:
            lines.append("    t = _unpack_from(_FMT, b, o)\n")
        lines.append("    m = _new(_cls)\n")
        lines.append("    m.seq = t[1]\n")
        for name, a, b, kind in self.layout:
            if kind == KIND_SCALAR:
                lines.append("    m.%s = t[%d]\n" % (name, a + 2))
            elif kind == KIND_ARRAY:
                lines.append("    m.%s = t[%d:%d]\n" % (name, a + 2, b + 2))
            else:
                lines.append("    m.%s = _str(t[%d])\n" % (name, a + 2))
        nf = self._nonfinite_src()
        if nf is not None:
            lines.append(nf)
            lines.append("        m.nonfinite = _first(_c, t[2:])\n")
        lines.append("    return m\n")
        src = "".join(lines)
        allg = {"_unpack_from": self._unpack_from or struct.unpack_from,
                "_FMT": self.frame_fmt, "_new": object.__new__, "_cls": self.cls,
                "_str": _decode_str, "_from_bytes": int.from_bytes, "_M": self._nf_mask,
                "_ONE": self._nf_one, "_S": self._nf_sign, "_isfinite": math.isfinite,
                "_sum": sum, "_first": _first_nonfinite, "_c": self, "_nf32": _nf32}
        g = {}              # only the names this decoder uses (every codec keeps its dict)
        for k in allg:
            if k in src:
                g[k] = allg[k]
        try:
            _exec(src, g)
        except Exception:  # noqa: BLE001 - a restricted port: use the generic decoder
            return None
        return g["_dec"]

    def _generic_decoder(self, buf, o=0):
        t = struct.unpack_from(self.frame_fmt, buf, o)
        m = object.__new__(self.cls)
        m.seq = t[1]
        for name, a, b, kind in self.layout:
            if kind == KIND_SCALAR:
                setattr(m, name, t[a + 2])
            elif kind == KIND_ARRAY:
                setattr(m, name, t[a + 2:b + 2])
            else:
                setattr(m, name, _decode_str(t[a + 2]))
        if self.float_fields and ((int.from_bytes(buf, "little") & self._nf_mask[o])
                                  + self._nf_one[o]) & self._nf_sign[o]:
            m.nonfinite = _first_nonfinite(self, t[2:])
        return m

    def _generate_flatten(self):
        """Fast field-dict -> flat list for messages without strings; returns None when
        anything is off (missing/unknown field, wrong count), and ``_flatten`` then
        raises the error naming the field."""
        lines = ["def _flat(F):\n", "    if len(F) != %d:\n        return None\n" %
                 len(self.mdef.fields), "    try:\n"]
        scalars = []
        for f in self.mdef.fields:
            if f.count > 1:
                lines.append("        %s = F[%r]\n" % ("a_" + f.name, f.name))
                lines.append("        if len(a_%s) != %d:\n            return None\n" % (
                    f.name, f.count))
        lines.append("        v = []\n")
        for f in self.mdef.fields:
            if f.count > 1:
                if scalars:
                    lines.append("        v += (%s,)\n" % ", ".join(scalars))
                    scalars = []
                lines.append("        v.extend(a_%s)\n" % f.name)
            else:
                scalars.append("F[%r]" % f.name)
        if scalars:
            lines.append("        v += (%s,)\n" % ", ".join(scalars))
        lines.append("    except (KeyError, TypeError):\n        return None\n")
        lines.append("    return v\n")
        g = {}
        try:
            _exec("".join(lines), g)
        except Exception:  # noqa: BLE001
            return None
        return g["_flat"]

    def _generate_int_check(self):
        terms = []
        for i, lo, hi, _name in self.int_slots:
            terms.append("%d <= v[%d] <= %d" % (lo, i, hi))
        src = "def _chk(v):\n    return %s\n" % " and ".join(terms)
        g = {}
        try:
            _exec(src, g)
        except Exception:  # noqa: BLE001
            return None
        return g["_chk"]

    def _generic_int_check(self, v):
        for i, lo, hi, _name in self.int_slots:
            if not lo <= v[i] <= hi:
                return False
        return True


def build_codecs(messages):
    """Return ({name: Codec}, {id: Codec}) for a message table."""
    by_name = {}
    by_id = {}
    for m in messages:
        if m.name in by_name or m.id in by_id:
            raise ValueError("duplicate message %r / id 0x%02X" % (m.name, m.id))
        c = Codec(m)
        by_name[m.name] = c
        by_id[m.id] = c
    return by_name, by_id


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

    ``decoders`` ({msg_id: decoder}) replaces the Codecs of those messages: a decoder has
    the Codec's ``size``, ``base_size``, ``boundaries`` and ``decode_body(buf, off)``
    (the firmware decodes motion commands into preallocated arrays, reusing its message
    objects: it takes them one at a time with ``deliver``). A chunk that holds exactly one
    frame is unstuffed and CRC-checked into a reused buffer in one call,
    ``unstuff_frame_into`` (default ``protocol.framing.unstuff_frame_into``; the firmware
    passes its C kernel where the image has one); anything else takes the stream path.
    """

    def __init__(self, messages=None, report_unknown=False, report_malformed=False,
                 decoders=None, unstuff_frame_into=None):
        if messages is None:
            by_id = CODECS_BY_ID
        else:
            by_id = build_codecs(messages)[1]
        if decoders:
            by_id = dict(by_id)
            for k in decoders:
                by_id[k] = decoders[k]
        self._by_id = by_id
        self._unstuff_frame_into = unstuff_frame_into or framing.unstuff_frame_into
        self._body = bytearray(framing.MAX_BODY)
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
        out = []
        self.deliver(data, out.append)
        return out

    @micropython.native
    def deliver(self, data, handle):
        """Consume ``data`` (bytes-like) and call ``handle(msg)`` for each message it
        completes, in order, each before the next is decoded; returns how many."""
        n = len(data)
        self.stats["bytes"] += n
        pending = self._pending
        if not pending and n > 2 and data[0] == _FLAG_INT and not self._discarding:
            # Fast path: exactly one whole, intact frame (what a packetised link delivers)
            body = self._body
            m = self._unstuff_frame_into(data, n, body)
            if m >= 0:
                msg = self._message(body, m)
                if msg is None:
                    return 0
                handle(msg)
                return 1
        if type(data) is not bytes:
            data = bytes(data)
        self._pending = b""
        count = 0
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
                        count += 1
                        handle(msg)
            start = j + 1
        if self._discarding:
            return count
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
        return count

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
        return self._message(seg, nb)

    @micropython.native
    def _message(self, body, nb):
        """Decode the intact (CRC-checked) body ``body[0:nb]`` (None if dropped)."""
        stats = self.stats
        c = self._by_id.get(body[0])
        if c is None:
            stats["unknown"] += 1
            if self.report_unknown:
                return Decoded("UNKNOWN", body[1] | (body[2] << 8), body[0])
            return None
        plen = nb - _OVERHEAD
        if plen >= c.size:
            msg = c.decode_body(body, 0)
        elif plen == c.base_size or plen in c.boundaries:
            # An older minor version: appended fields it lacks read as zero.
            msg = c.decode_body(bytes(body[:_HEADER + plen]) + bytes(c.size - plen), 0)
        else:
            stats["malformed"] += 1
            if self.report_malformed:
                msg = Decoded("MALFORMED", body[1] | (body[2] << 8), body[0])
                msg.payload_len = plen
                msg.expected_len = c.size
                return msg
            return None
        if msg.nonfinite is not None:
            stats["nonfinite"] += 1
        stats["frames"] += 1
        return msg
