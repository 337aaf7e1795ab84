"""Host link of the firmware: frames in and out over the injected byte stream (portable).

Incoming bytes go through ``protocol.wire.Decoder(report_unknown=True,
report_malformed=True)``; every intact frame is answered by the rules below, state
decisions being delegated to a handler (the core) whose ``on_*`` methods return
``(code, detail)`` with ``code`` a ``protocol.schema.ERR_*`` value (``ERR_OK`` =
accepted):

- ``HELLO`` -> ``HELLO_ACK``: ``result`` ERR_OK, or ERR_VERSION_MISMATCH when the host's
  major version differs, or when major and minor agree but the schema hash does not (two
  builds of the same version from different schemas). An accepted HELLO opens a session
  (``handler.on_hello(True)``), a refused one ends it; the handler owns the session and
  ends it by its own rules too (``firmware_py.safety``: DISARM, watchdog, host silent,
  host disconnected); ``Link.session`` reads it.
- ``ARM`` / ``DISARM`` / ``ESTOP`` / ``CLEAR_ESTOP`` / ``SET_CONFIG`` -> ``ACK`` or
  ``NACK`` (``SET_CONFIG``: ``ACK`` then ``CONFIG`` with the configuration in force).
- ``GET_CONFIG`` -> ``CONFIG``; ``PING`` -> ``PONG``.
- motion commands: accepted silently (``TELEMETRY.last_cmd_seq`` echoes the seq) or ``NACK``.
  They are decoded straight into preallocated float arrays (``CommandSlots``, no float
  object, no tuple): two slots per message alternate, the frame goes into the spare one
  and only ``DecodedCommand.accept()`` (the handler, after every check passed) makes it
  the command in force.
- a float field holding NaN/inf -> ``NACK`` ERR_NON_FINITE (``detail`` names the field);
  an unknown id, or a firmware->host message sent to the firmware -> ``NACK``
  ERR_UNKNOWN_MESSAGE. Every NACK leaves the previous state and command in force.
- an intact frame (good CRC) of a known id whose payload length no minor version
  produces (e.g. a short motion command) -> ``NACK`` ERR_MALFORMED, ``detail``
  ``"payload 40 B, expected 48"`` (the NACK's ``msg_id`` names the message); counted in
  ``rx_malformed``. Segments that cannot name a frame (shorter than id + seq + CRC, bad
  byte stuffing, bad CRC, oversize) are only counted (``rx_malformed``,
  ``rx_crc_errors``, ``rx_oversize``), never answered.

Outgoing frames carry one sequence counter shared by all messages (as MAVLink): a host
counts lost frames from gaps across everything it receives. Incoming sequence gaps are
counted (``seq_gaps``; a HELLO restarts the count) and reported in TELEMETRY with the
decoder's error counters.
"""
import struct
from array import array

from firmware_py import kernels
from protocol import framing, schema, wire

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython
const = micropython.const

# byte stuffing into a reused buffer: the C kernel where the image has it, else the viper
# loop where the port has viper, else (CPython) protocol.framing.stuff
_stuff_into = getattr(kernels.native, "stuff_into", None)
if _stuff_into is None:
    try:
        from firmware_py._fast import stuff_into as _stuff_into
        if _stuff_into(b"\x7e\x01", 2, bytearray(6)) != 5:
            _stuff_into = None
    except Exception:        # CPython, or a runtime without viper: portable fallback
        _stuff_into = None

ERR_OK = const(0)
ERR_UNKNOWN_MESSAGE = const(1)
ERR_VERSION_MISMATCH = const(5)
ERR_NON_FINITE = const(4)
ERR_MALFORMED = const(7)

_ID_TORQUE = const(0x10)
_ID_JPD = const(0x11)
_ID_CART = const(0x12)
assert (schema.BY_NAME["TORQUE_COMMAND"].id, schema.BY_NAME["JOINT_PD_COMMAND"].id,
        schema.BY_NAME["CARTESIAN_IMPEDANCE_COMMAND"].id) == (_ID_TORQUE, _ID_JPD, _ID_CART)

_C_HELLO_ACK = wire.codec("HELLO_ACK")
_C_ACK = wire.codec("ACK")
_C_NACK = wire.codec("NACK")
_C_FAULT = wire.codec("FAULT")
_C_PONG = wire.codec("PONG")
_C_CONFIG = wire.codec("CONFIG")
_C_TELEMETRY = wire.codec("TELEMETRY")

TELEMETRY_NVALUES = _C_TELEMETRY.nvalues
_REQUESTS = {}
for _n in schema.ACKED:
    _REQUESTS[schema.BY_NAME[_n].id] = _n
_TO_HOST = {}
for _m in schema.MESSAGES:
    if _m.direction == schema.TO_HOST:
        _TO_HOST[_m.id] = _m.name
del _n, _m


class FrameWriter:
    """Preallocated encoder of one message for the 1 kHz path: the same bytes as
    ``protocol.wire.encode_values`` (payload packed into a reused buffer, CRC-32 over a
    reused memoryview, byte stuffing by a viper loop where available), without its
    integer range checks - the caller keeps integer fields in range. ``encode`` returns
    a new ``bytes`` (the stream may keep it)."""

    def __init__(self, codec):
        self.codec = codec
        self.fmt = codec.frame_fmt
        self.id = codec.id
        n = framing.HEADER_SIZE + codec.size
        self.n = n
        self.raw = bytearray(n + framing.CRC_SIZE)
        self.body = memoryview(self.raw)[0:n]
        self.out = bytearray(2 * (n + framing.CRC_SIZE) + 2)
        self.out_mv = memoryview(self.out)

    def encode(self, seq, values):
        raw = self.raw
        struct.pack_into(self.fmt, raw, 0, self.id, seq & 0xFFFF, *values)
        _crc32_append(raw, self.n)
        if _stuff_into is not None:
            m = _stuff_into(raw, self.n + 4, self.out)
            return bytes(self.out_mv[0:m])
        return framing.FLAG_BYTES + framing.stuff(bytes(raw)) + framing.FLAG_BYTES


_TELEMETRY_FMT = "<IIBIH12f12f12f12f4f3f3fIIIIIIIHI2I2I"
_pack_into = struct.pack_into
_pack_f32 = kernels.pack_f32le_into
_crc32_append = kernels.crc32_append
_SMALL_INT_MAX = const(0x3FFFFFFF)      # the largest small int of a 32-bit MicroPython


class TelemetryWriter:
    """TELEMETRY for the 1 kHz path without large heap allocations.

    A MicroPython heap full of boxed-float garbage makes every multi-block allocation
    (a ``*args`` array, a 300-byte ``bytes``) scan far for a free run, so this writer
    packs the fields with explicit arguments into a reused buffer, stuffs it into a
    second reused buffer and returns a memoryview of the frame (valid until the next
    call, reused while the frame length repeats; host streams copy what they are
    given). Same bytes as ``wire.encode_values``. ``FAST`` is False if the schema's
    TELEMETRY layout is not the one this writer knows (then ``Link`` uses
    ``FrameWriter``)."""

    FAST = _C_TELEMETRY.fmt == _TELEMETRY_FMT

    def __init__(self):
        c = _C_TELEMETRY
        n = framing.HEADER_SIZE + c.size
        self.n = n
        self.raw = bytearray(n + framing.CRC_SIZE)
        self.body = memoryview(self.raw)[0:n]
        self.out = bytearray(2 * (n + framing.CRC_SIZE) + 2)
        self.out_mv = memoryview(self.out)
        self._view = self.out_mv[0:0]
        self._view_len = 0
        self.id = c.id
        # offsets in the frame body (after msg_id u8 + seq u16)
        self.o_q = 3 + 15
        self.o_misc = self.o_q + 4 * 48
        self.o_cnt = self.o_misc + 4 * 10

    @micropython.native
    def encode(self, seq, tick, ts, mode, status, last_seq, q, dq, cur, tau, quat, imu, cnt):
        """``imu`` = gyro xyz, accel xyz; ``cnt`` = the 7 rx counters, tick_us_max and the
        5 feedback counters (turn_ambiguous, can_fb_received[2], can_fb_missing[2])."""
        raw = self.raw
        _pack_into("<BHIIBIH", raw, 0, self.id, seq, tick, ts, mode, status, last_seq)
        o = self.o_q
        _pack_f32(raw, o, q, 12)
        _pack_f32(raw, o + 48, dq, 12)
        _pack_f32(raw, o + 96, cur, 12)
        _pack_f32(raw, o + 144, tau, 12)
        _pack_f32(raw, o + 192, quat, 4)
        _pack_f32(raw, o + 208, imu, 6)
        _pack_into("<IIIIIIIHIIIII", raw, self.o_cnt, cnt[0], cnt[1], cnt[2], cnt[3], cnt[4],
                   cnt[5], cnt[6], cnt[7], cnt[8], cnt[9], cnt[10], cnt[11], cnt[12])
        n = self.n
        _crc32_append(raw, n)
        if _stuff_into is not None:
            m = _stuff_into(raw, n + 4, self.out)
            if m != self._view_len:              # (a frame of the same length: same view)
                self._view_len = m
                self._view = self.out_mv[0:m]
            return self._view
        return framing.FLAG_BYTES + framing.stuff(bytes(raw)) + framing.FLAG_BYTES


def _cut(s, n):
    b = s.encode() if isinstance(s, str) else bytes(s)
    return b[:n]


def nonfinite_detail(msg):
    """``field[i]=value`` for a message with a NaN/inf field (``msg.nonfinite``)."""
    name = msg.nonfinite
    k = name.find("[")
    try:
        if k >= 0:
            v = getattr(msg, name[:k])[int(name[k + 1:-1])]
        else:
            v = getattr(msg, name)
        return "%s=%r" % (name, v)
    except Exception:
        return name


_unpack_f32le_into = kernels.unpack_f32le_into


class DecodedCommand(wire.Decoded):
    """A motion command decoded into preallocated arrays: ``values`` (array('d') of every
    float32 field in wire order) and one attribute per field, a memoryview of its part of
    ``values`` (``fields``: all of them in schema order). ``name``, ``msg_id``, ``seq``
    and ``nonfinite`` (None or ``"kp[3]"``) as in any ``wire.Decoded``. Its contents are
    valid until the next frame of this message is decoded into the same slot."""

    def __init__(self, codec, slots):
        wire.Decoded.__init__(self, codec.name, 0, codec.id)
        self.nonfinite = None
        self._codec = codec
        self._slots = slots
        self.nvalues = codec.nvalues
        self.values = array("d", bytearray(8 * codec.nvalues))
        view = memoryview(self.values)
        fields = []
        for name, start, stop, kind in codec.layout:
            if kind != wire.KIND_ARRAY or codec.mdef.fields[len(fields)].wtype != "f":
                raise ValueError("%s: field %r is not a float32 array" % (codec.name, name))
            part = view[start:stop]
            setattr(self, name, part)
            fields.append(part)
        self.fields = tuple(fields)

    @micropython.native
    def accept(self):
        """Make this command the one in force: the next frame of its message is decoded
        into the other slot. Returns ``fields`` (the arrays the caller keeps using)."""
        pair = self._slots.slots
        self._slots.spare = pair[1] if self is pair[0] else pair[0]
        return self.fields

    def field_name(self, i):
        """``"name[k]"`` of value index ``i`` (wire order)."""
        for name, start, stop, kind in self._codec.layout:
            if start <= i < stop:
                return "%s[%d]" % (name, i - start)
        return "value[%d]" % i


class CommandSlots:
    """The decoder of one motion command message (``protocol.schema.COMMANDS``) for
    ``wire.Decoder(decoders=...)``: its float32 fields go straight into the arrays of the
    spare of two ``DecodedCommand`` slots (``pupper_kernels.unpack_f32le_into`` on the
    images: one call, no allocation), which also finds the first NaN/inf. The other slot
    holds the command in force, so a refused command (NACK) leaves it untouched."""

    def __init__(self, codec):
        self.name = codec.name
        self.id = codec.id
        self.size = codec.size
        self.base_size = codec.base_size
        self.boundaries = codec.boundaries
        self.slots = (DecodedCommand(codec, self), DecodedCommand(codec, self))
        self.spare = self.slots[0]

    @micropython.native
    def decode_body(self, buf, off):
        m = self.spare
        m.seq = buf[off + 1] | (buf[off + 2] << 8)
        i = _unpack_f32le_into(buf, off + framing.HEADER_SIZE, m.values, m.nvalues)
        m.nonfinite = None if i < 0 else m.field_name(i)
        return m


class Link:
    """Host frames in and out. ``handler`` provides ``on_hello(accepted)``, ``on_arm(msg)``,
    ``on_disarm(msg)``, ``on_estop(msg)``, ``on_clear_estop(msg)``, ``on_set_config(msg)``,
    ``on_command(msg)`` (each returning ``(code, detail)``, except on_hello), ``config``
    (for CONFIG), ``tick_count`` / ``now_us`` (for PONG) and ``session`` (True while a
    session is open)."""

    def __init__(self, host, handler, board="unknown", firmware_version="0"):
        self.host = host
        self.handler = handler
        self.board = _cut(board, 16)
        self.firmware_version = _cut(firmware_version, 16)
        self.commands = {}
        for name in schema.COMMANDS:
            c = wire.codec(name)
            self.commands[c.id] = CommandSlots(c)
        self.decoder = wire.Decoder(report_unknown=True, report_malformed=True,
                                    decoders=self.commands,
                                    unstuff_frame_into=kernels.unstuff_frame_into)
        self._handle = self.handle        # (bound once: the decoder calls it per frame)
        self.stats = self.decoder.stats
        self.tx_seq = 0
        self.rejected = 0
        self.seq_gaps = 0
        self.write_errors = 0
        self.last_rx_seq = -1
        self.last_accepted_seq = 0
        self.session_id = 0
        self.host_version = (0, 0)
        self._ack = [0, 0]
        self._nack = [0, 0, 0, b""]
        self._fault = [0, 0, 0.0, 0]
        self._pong = [0, 0, 0, 0]
        self._telemetry = FrameWriter(_C_TELEMETRY)
        self._tw = TelemetryWriter() if TelemetryWriter.FAST else None
        self._cnt = [0] * 13

    @property
    def session(self):
        """True while the handler has a session open (an accepted HELLO, not yet ended)."""
        return self.handler.session

    # ---- output -------------------------------------------------------------------
    def _write(self, frame):
        try:
            self.host.write(frame)
        except Exception:
            self.write_errors += 1

    def _next_seq(self):
        s = self.tx_seq
        self.tx_seq = (s + 1) & 0xFFFF
        return s

    def send_values(self, codec, values):
        self._write(wire.encode_values(codec, self._next_seq(), values))

    def send_ack(self, seq, msg_id):
        v = self._ack
        v[0] = seq
        v[1] = msg_id
        self.send_values(_C_ACK, v)

    def send_nack(self, seq, msg_id, code, detail):
        self.rejected += 1
        v = self._nack
        v[0] = seq
        v[1] = msg_id
        v[2] = code
        v[3] = _cut(detail or "", 32)
        self.send_values(_C_NACK, v)

    def send_fault(self, code, joint, value, tick):
        v = self._fault
        v[0] = code
        v[1] = joint
        v[2] = value
        v[3] = tick & 0xFFFFFFFF
        self.send_values(_C_FAULT, v)

    def send_config(self, seq, config):
        self.send_values(_C_CONFIG, [seq] + config.values())

    def send_telemetry(self, values):
        """TELEMETRY from a flat value list in wire order (integers already in range)."""
        self._write(self._telemetry.encode(self._next_seq(), values))

    def send_telemetry_state(self, tick, ts, mode, status, q, dq, cur, tau, quat, imu,
                             tick_us_max, feedback):
        """TELEMETRY of the given state and this link's counters (the 1 kHz path);
        ``feedback``: turn_ambiguous, can_fb_received[0..1], can_fb_missing[0..1]."""
        st = self.stats
        c = self._cnt
        c[0] = st["frames"]
        c[1] = st["crc_errors"]
        c[2] = st["malformed"]
        c[3] = st["oversize"]
        c[4] = st["unknown"]
        c[5] = self.rejected
        c[6] = self.seq_gaps
        c[7] = tick_us_max
        c[8] = feedback[0]
        c[9] = feedback[1]
        c[10] = feedback[2]
        c[11] = feedback[3]
        c[12] = feedback[4]
        # u32 fields wrap; masking only counters past the small ints keeps the common case
        # free of big-int objects (x & 0xFFFFFFFF is one on a 32-bit MicroPython)
        for i in range(13):
            v = c[i]
            if v > _SMALL_INT_MAX or v < 0:
                c[i] = v & 0xFFFFFFFF
        if tick > _SMALL_INT_MAX or tick < 0:
            tick &= 0xFFFFFFFF
        if ts > _SMALL_INT_MAX or ts < 0:
            ts &= 0xFFFFFFFF
        seq = self.tx_seq                     # (_next_seq and _write, inlined)
        self.tx_seq = (seq + 1) & 0xFFFF
        w = self._tw
        if w is not None:
            frame = w.encode(seq, tick, ts, mode, status,
                             self.last_accepted_seq, q, dq, cur, tau, quat, imu, c)
            try:
                self.host.write(frame)
            except Exception:
                self.write_errors += 1
            return
        v = [tick, ts, mode, status, self.last_accepted_seq]
        for arr in (q, dq, cur, tau, quat, imu, c):
            v.extend(arr)
        self._write(self._telemetry.encode(seq, v))

    # ---- input --------------------------------------------------------------------
    def poll(self):
        """Read what the host stream has and handle every complete frame; returns the
        number of frames handled."""
        data = self.host.read()
        if not data:
            return 0
        return self.decoder.deliver(data, self._handle)

    def _count_seq(self, seq):
        last = self.last_rx_seq
        if last >= 0:
            gap = (seq - last - 1) & 0xFFFF
            if 0 < gap < 0x8000:
                self.seq_gaps += gap
        self.last_rx_seq = seq

    @micropython.native
    def handle(self, m):
        """Answer one decoded host frame (see module doc)."""
        mid = m.msg_id
        seq = m.seq
        if mid == 0x01:
            self.last_rx_seq = seq
        else:
            last = self.last_rx_seq           # (_count_seq, inlined)
            if last >= 0:
                gap = (seq - last - 1) & 0xFFFF
                if 0 < gap < 0x8000:
                    self.seq_gaps += gap
            self.last_rx_seq = seq
        if m.nonfinite is not None:
            self.send_nack(seq, mid, ERR_NON_FINITE, nonfinite_detail(m))
            return
        if m.name == "MALFORMED":
            self.send_nack(seq, mid, ERR_MALFORMED, "payload %d B, expected %d" % (
                m.payload_len, m.expected_len))
            return
        h = self.handler
        if _ID_TORQUE <= mid <= _ID_CART:     # the motion commands (ids 0x10..0x12)
            code, detail = h.on_command(m)
            if code:
                self.send_nack(seq, mid, code, detail)
            else:
                self.last_accepted_seq = seq
            return
        if mid == 0x01:
            self._hello(m)
            return
        if mid == 0x08:
            self.last_accepted_seq = seq
            v = self._pong
            v[0] = m.nonce
            v[1] = seq
            v[2] = h.now_us & 0xFFFFFFFF
            v[3] = h.tick_count & 0xFFFFFFFF
            self.send_values(_C_PONG, v)
            return
        if mid == 0x07:
            self.last_accepted_seq = seq
            self.send_config(seq, h.config)
            return
        name = _REQUESTS.get(mid)
        if name is not None:
            if name == "ARM":
                code, detail = h.on_arm(m)
            elif name == "DISARM":
                code, detail = h.on_disarm(m)
            elif name == "ESTOP":
                code, detail = h.on_estop(m)
            elif name == "CLEAR_ESTOP":
                code, detail = h.on_clear_estop(m)
            else:
                code, detail = h.on_set_config(m)
            if code:
                self.send_nack(seq, mid, code, detail)
            else:
                self.last_accepted_seq = seq
                self.send_ack(seq, mid)
                if name == "SET_CONFIG":
                    self.send_config(seq, h.config)
            return
        if m.name == "UNKNOWN":
            self.send_nack(seq, mid, ERR_UNKNOWN_MESSAGE, "unknown message id 0x%02x" % mid)
            return
        tn = _TO_HOST.get(mid, m.name)
        self.send_nack(seq, mid, ERR_UNKNOWN_MESSAGE, "%s is firmware->host" % tn)

    def _hello(self, m):
        major = m.proto_major
        minor = m.proto_minor
        self.host_version = (major, minor)
        result = ERR_OK
        if major != schema.PROTOCOL_MAJOR:
            result = ERR_VERSION_MISMATCH
        elif minor == schema.PROTOCOL_MINOR and m.schema_hash != schema.schema_hash():
            result = ERR_VERSION_MISMATCH
        accepted = result == ERR_OK
        self.session_id = m.session_id
        if accepted:
            self.last_accepted_seq = m.seq
        self.send_values(_C_HELLO_ACK, [
            schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR, schema.schema_hash(),
            self.firmware_version, self.board, schema.NUM_JOINTS, m.session_id & 0xFFFFFFFF,
            result])
        self.handler.on_hello(accepted)
