"""The firmware's validated configuration: defaults, limits, store format (portable).

The fields mirror ``protocol.schema``'s SET_CONFIG / CONFIG messages exactly (same names,
order and units; ``CONFIG_FIELDS`` is read from the schema). A configuration is replaced
only as a whole and only after ``check()`` passes; a refused one leaves the old one in
force. ``pack()`` / ``unpack()`` give the bytes kept in the board's config store:

    b"PUPC" | layout u32 LE | payload (CONFIG fields, schema wire types, LE) | crc32 u32 LE

``layout`` is the CRC-32 of the field list (names, types, counts), so a store written by a
firmware with a different field set is refused instead of being misread.
"""
import binascii
import math
import struct

from firmware_py import robot
from protocol import schema

CONFIG_FIELDS = schema.BY_NAME["CONFIG"].fields[1:]     # without ack_seq
FIELD_NAMES = tuple(f.name for f in CONFIG_FIELDS)

_FMT = "<"
for _f in CONFIG_FIELDS:
    _FMT += ("%d%s" % (_f.count, _f.wtype)) if _f.count > 1 else _f.wtype
del _f
PAYLOAD_FMT = _FMT
PAYLOAD_SIZE = struct.calcsize(PAYLOAD_FMT)
MAGIC = b"PUPC"
LAYOUT_ID = binascii.crc32(
    ";".join("%s:%s:%d" % (f.name, f.wtype, f.count) for f in CONFIG_FIELDS).encode()) & 0xFFFFFFFF
STORE_SIZE = 4 + 4 + PAYLOAD_SIZE + 4

_TWO_PI = 2.0 * math.pi
NJ = robot.NUM_JOINTS

# name: (default, minimum, maximum). Arrays: default is a tuple; bounds apply per element.
DEFAULTS = {
    "watchdog_timeout_ms": 50,
    "damping_timeout_ms": 1000,
    "feedback_timeout_ms": 10,
    "telemetry_decimation": 1,
    "current_limit_a": 7.0,
    "q_min": robot.Q_MIN_RAD,
    "q_max": robot.Q_MAX_RAD,
    "kp_max": 20.0,
    "kd_max": 2.0,
    "cart_kp_max": 5000.0,
    "cart_kd_max": 250.0,
    "damping_kd": 0.1,
    "zero_offset": (0.0,) * NJ,
}
LIMITS = {
    "watchdog_timeout_ms": (5, 5000),
    "damping_timeout_ms": (0, 60000),
    "feedback_timeout_ms": (2, 1000),
    "telemetry_decimation": (1, 1000),
    "current_limit_a": (0.1, robot.MAX_CURRENT_A),
    "q_min": (-_TWO_PI, _TWO_PI),
    "q_max": (-_TWO_PI, _TWO_PI),
    "kp_max": (0.0, 100.0),
    "kd_max": (0.0, 10.0),
    "cart_kp_max": (0.0, 20000.0),
    "cart_kd_max": (0.0, 1000.0),
    "damping_kd": (0.0, 10.0),
    "zero_offset": (-100.0, 100.0),
}


def check_persist(value):
    """None if ``value`` is a valid SET_CONFIG.persist flag (0: apply, 1: apply and save
    to the config store), else the NACK detail (``"persist=7: must be 0 or 1"``, at most
    27 bytes for a u8): a flag is validated like every field, not read as "non-zero"."""
    if value == 0 or value == 1:
        return None
    return "persist=%s: must be 0 or 1" % fmt_value(value)


class ConfigError(ValueError):
    """A configuration value is out of range; ``field`` and ``value`` say which."""

    def __init__(self, field, value, reason):
        super().__init__("config field %s = %s: %s" % (field, fmt_value(value), reason))
        self.field = field
        self.value = value
        self.reason = reason
        self.detail = short_detail(field, value, reason)


def fmt_value(v):
    """Short text of a number for NACK details (no float formatting on the 1 kHz path)."""
    if isinstance(v, float):
        return "%.6g" % v
    return "%r" % (v,)


def short_detail(field, value, reason):
    """``field=value reason`` cut to the 32 bytes of NACK.detail (field and value first)."""
    s = "%s=%s %s" % (field, fmt_value(value), reason)
    return s[:32]


class Config:
    """One complete configuration; attributes named as the CONFIG fields (lists for arrays)."""

    def __init__(self):
        for name in FIELD_NAMES:
            v = DEFAULTS[name]
            if isinstance(v, tuple):
                v = list(v)
            setattr(self, name, v)

    def copy(self):
        c = Config()
        for name in FIELD_NAMES:
            v = getattr(self, name)
            if isinstance(v, list):
                v = list(v)
            setattr(c, name, v)
        return c

    def values(self):
        """Flat value list in CONFIG wire order (for encoding CONFIG after ack_seq)."""
        out = []
        for name in FIELD_NAMES:
            v = getattr(self, name)
            if isinstance(v, list):
                out.extend(v)
            else:
                out.append(v)
        return out

    def set_from(self, src):
        """Copy every field from ``src`` (an object or Decoded message with those attributes)."""
        for f in CONFIG_FIELDS:
            v = getattr(src, f.name)
            if f.count > 1:
                v = [float(x) for x in v] if f.wtype in "fd" else [int(x) for x in v]
            elif f.wtype in "fd":
                v = float(v)
            else:
                v = int(v)
            setattr(self, f.name, v)
        return self

    def check(self):
        """None if valid, else a ConfigError naming the first bad field and its value."""
        for f in CONFIG_FIELDS:
            name = f.name
            lo, hi = LIMITS[name]
            v = getattr(self, name)
            if f.count > 1:
                if len(v) != f.count:
                    return ConfigError(name, len(v), "needs %d values" % f.count)
                for i in range(f.count):
                    err = _check_one("%s[%d]" % (name, i), v[i], lo, hi)
                    if err is not None:
                        return err
            else:
                err = _check_one(name, v, lo, hi)
                if err is not None:
                    return err
        for i in range(NJ):
            if not self.q_min[i] < self.q_max[i]:
                return ConfigError("q_min[%d]" % i, self.q_min[i],
                                   ">= q_max %s" % fmt_value(self.q_max[i]))
        return None

    def validate(self):
        """Raise ConfigError unless valid; returns self."""
        err = self.check()
        if err is not None:
            raise err
        return self

    def pack(self):
        """Bytes for the config store (magic, layout id, payload, CRC-32)."""
        body = MAGIC + struct.pack("<I", LAYOUT_ID) + struct.pack(PAYLOAD_FMT, *self.values())
        return body + struct.pack("<I", binascii.crc32(body) & 0xFFFFFFFF)

    def __eq__(self, other):
        if not isinstance(other, Config):
            return False
        for name in FIELD_NAMES:
            if getattr(self, name) != getattr(other, name):
                return False
        return True

    def __repr__(self):
        return "Config(%s)" % ", ".join("%s=%r" % (n, getattr(self, n)) for n in FIELD_NAMES)


def _check_one(name, v, lo, hi):
    if isinstance(v, float):
        if not math.isfinite(v):
            return ConfigError(name, v, "not finite")
    elif not isinstance(v, int) or isinstance(v, bool):
        return ConfigError(name, v, "not a number")
    if v < lo:
        return ConfigError(name, v, "< %s" % fmt_value(lo))
    if v > hi:
        return ConfigError(name, v, "> %s" % fmt_value(hi))
    return None


def unpack(data):
    """Config from store bytes; raises ValueError saying what is wrong (size, magic, CRC,
    layout or a field out of range)."""
    if data is None:
        raise ValueError("config store: empty")
    data = bytes(data)
    if len(data) != STORE_SIZE:
        raise ValueError("config store: %d bytes, expected %d" % (len(data), STORE_SIZE))
    if data[:4] != MAGIC:
        raise ValueError("config store: bad magic %r" % (data[:4],))
    n = len(data) - 4
    if (binascii.crc32(data[:n]) & 0xFFFFFFFF) != struct.unpack_from("<I", data, n)[0]:
        raise ValueError("config store: CRC mismatch")
    layout = struct.unpack_from("<I", data, 4)[0]
    if layout != LAYOUT_ID:
        raise ValueError("config store: layout 0x%08x, this firmware uses 0x%08x" % (
            layout, LAYOUT_ID))
    t = struct.unpack_from(PAYLOAD_FMT, data, 8)
    c = Config()
    k = 0
    for f in CONFIG_FIELDS:
        if f.count > 1:
            setattr(c, f.name, list(t[k:k + f.count]))
        else:
            setattr(c, f.name, t[k])
        k += f.count
    c.validate()
    return c
