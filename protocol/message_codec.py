"""Per-message struct layout of the portable codec (``protocol.wire``): one ``Codec`` per
``MessageDef``, and ``Decoded``, the class of a decoded message.

Runs unchanged under CPython and MicroPython. Where the port has ``exec``, each ``Codec``
generates straight-line functions for its message (decode a frame body, flatten a field
dict, check integer ranges), so the per-frame work is one ``struct`` call plus attribute
stores and no per-field loop in Python; a port without ``exec`` uses the generic loops
beside them, which give the same results. MicroPython's ``struct`` wraps out-of-range
integers silently, so there ``check_ints`` tests the ranges before packing.

A float field holding NaN or infinity is reported in ``Decoded.nonfinite``. The test picks
what costs least on each interpreter and allocates nothing where allocation costs:
``isfinite(sum(values))`` on CPython; on MicroPython a viper scan of the raw float32
exponents, or a big-integer mask test on the raw bits where there is no viper or there are
float64 fields. Only when something is non-finite are the values scanned one by one to name
the field.
"""
import math
import struct
import sys

from protocol import framing

_HEADER = framing.HEADER_SIZE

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
        self.field_names = tuple(f.name for f in mdef.fields)
        float_words = self._lay_out(mdef)
        self._nf_mask, self._nf_one, self._nf_sign = _nonfinite_masks(float_words)
        self.f32_runs = _float32_runs(float_words)
        self.nonfinite_test = self._choose_nonfinite_test()
        try:
            self._pack = struct.Struct(self.frame_fmt).pack
            self._unpack_from = struct.Struct(self.frame_fmt).unpack_from
        except AttributeError:  # MicroPython has no struct.Struct
            self._pack = None
            self._unpack_from = None
        self.cls = self._make_class()
        self._make_functions()

    def _lay_out(self, mdef):
        """Set the struct format, sizes, layout and per-kind slots from the fields; returns
        (byte offset in payload, width) of every float value."""
        fmt = "<"
        layout = []
        index = 0
        size = 0
        base_size = 0
        boundaries = []
        has_string = False
        float_fields = []
        float_words = []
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
        self.size = size
        self.base_size = base_size
        self.boundaries = tuple(boundaries)
        self.layout = tuple(layout)
        self.float_fields = tuple(float_fields)
        self.has_string = has_string
        self.nvalues = index
        self.int_slots = tuple(int_slots)
        return float_words

    def _choose_nonfinite_test(self):
        """How decode_body tests for NaN/inf: "sum" (CPython, no strings), "viper"
        (MicroPython with float32 fields only), "mask" (the big-integer test), or None
        (no float fields)."""
        if not self.float_fields:
            return None
        if not _MICROPYTHON and not self.has_string:
            return "sum"
        if _nf32 is not None and self.f32_runs and len(self.f32_runs) <= 4:
            return "viper"
        return "mask"

    def _make_functions(self):
        """``decode_body``, ``flatten`` and ``check_ints``: generated where the port has
        exec, the generic methods otherwise (``flatten`` only generated; ``check_ints``
        only on MicroPython, whose struct does not check ranges)."""
        self.decode_body = None
        self.check_ints = None
        self.flatten = None
        if _exec is not None:
            self.decode_body = self._generate_decoder()
            if not self.has_string:
                self.flatten = self._generate_flatten()
            if _MICROPYTHON and self.int_slots:
                self.check_ints = self._generate_int_check()
        if self.decode_body is None:
            self.decode_body = self._generic_decoder
        if _MICROPYTHON and self.int_slots and self.check_ints is None:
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
        per_field = (_MICROPYTHON and self.layout
                     and not [x for x in self.layout if x[3] != KIND_ARRAY])
        if per_field:
            # MicroPython, arrays only (the motion commands): one unpack per field makes
            # the field tuples directly (no whole-message tuple, no slices)
            lines.append("    m = _new(_cls)\n")
            lines.append("    m.seq = b[o + 1] | (b[o + 2] << 8)\n")
            off = _HEADER
            for f in self.mdef.fields:
                lines.append("    m.%s = _unpack_from(%r, b, o + %d)\n" % (
                    f.name, "<%d%s" % (f.count, f.wtype), off))
                off += f.count * struct.calcsize("<" + f.wtype)
            nf = self._nonfinite_src()
            if nf is not None:
                lines.append(nf)
                lines.append("        m.nonfinite = _first(_c, _unpack_from(_FMT, b, o)[2:])\n")
            lines.append("    return m\n")
        elif self._unpack_from is not None:
            lines.append("    t = _unpack_from(b, o)\n")
        else:
            lines.append("    t = _unpack_from(_FMT, b, o)\n")
        if not per_field:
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


def _nonfinite_masks(float_words):
    """Big-integer masks over the frame body (header included) for the NaN/inf test: a
    float is non-finite iff its exponent bits are all ones, i.e. iff adding one to the
    (masked) exponent carries into the (masked-off) sign bit. Each is a pair: for a body
    at offset 0, and at offset 1 behind a flag byte."""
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
    return (mask, mask << 8), (one, one << 8), (sign, sign << 8)


def _float32_runs(float_words):
    """Contiguous runs (start, end) of float32 words in the frame body, or None when there
    are float64 fields (the viper scan knows float32 only)."""
    runs = []
    for off, width in float_words:
        if width != 4:
            return None
        a = _HEADER + off
        if runs and runs[-1][1] == a:
            runs[-1][1] = a + 4
        else:
            runs.append([a, a + 4])
    return tuple((r[0], r[1]) for r in runs)
