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
from array import array

from firmware_py import kernels, packing
from protocol import framing, schema, wire

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython
const = micropython.const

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

_REQUESTS = {}
for _n in schema.ACKED:
    _REQUESTS[schema.BY_NAME[_n].id] = _n
_TO_HOST = {}
for _m in schema.MESSAGES:
    if _m.direction == schema.TO_HOST:
        _TO_HOST[_m.id] = _m.name
del _n, _m


_frame_into = kernels.frame_into


class FrameWriter:
    """One message of the schema, encoded for the 1 kHz path in one kernel call
    (``kernels.frame_into``): its fields packed by a plan (``packing.field_plan``: the
    schema's offsets and wire types, the values from the caller's ``sources`` as ``bind``
    names them) into a reused buffer with the CRC-32 trailer, byte-stuffed into a second
    one. ``encode(sources)`` returns a memoryview of the frame (the same bytes as
    ``protocol.wire.encode_values``), valid until the next call (host streams copy what
    they are given). The stuffed length varies with the data: one view per length is made
    the first time that length occurs and kept, so a steady stream of frames allocates
    nothing. Integer fields are written modulo 2^bits (no range check: the caller keeps
    them in range, or lets a u32 counter wrap)."""

    def __init__(self, name, bind):
        c = wire.codec(name)
        self.codec = c
        self.plan = packing.field_plan(c, bind)
        n = framing.HEADER_SIZE + c.size
        self.raw = bytearray(n + framing.CRC_SIZE)
        self.out = bytearray(2 * (n + framing.CRC_SIZE) + 2)
        self._out_view = memoryview(self.out)
        self._frames = [None] * (len(self.out) + 1)     # the view of each frame length

    @micropython.native
    def encode(self, sources):
        m = _frame_into(self.raw, self.plan, sources, self.out)
        frame = self._frames[m]
        if frame is None:
            frame = self._out_view[0:m]
            self._frames[m] = frame
        return frame


# TELEMETRY's sources (Link._telemetry_sources): 0 the link's integer slots
# (Link._telemetry_ints, below), then the tick's arrays
_T_MSG_ID = const(0)
_T_SEQ = const(1)
_T_TICK = const(2)
_T_TIMESTAMP = const(3)
_T_MODE = const(4)
_T_STATUS = const(5)
_T_LAST_CMD_SEQ = const(6)
_T_RX_FRAMES = const(7)
_T_RX_CRC_ERRORS = const(8)
_T_RX_MALFORMED = const(9)
_T_RX_OVERSIZE = const(10)
_T_RX_UNKNOWN = const(11)
_T_RX_REJECTED = const(12)
_T_RX_SEQ_GAPS = const(13)
_T_TICK_US_MAX = const(14)
_T_TURN_AMBIGUOUS = const(15)
_T_COUNT = const(16)
_S_INTS = const(0)
_S_Q = const(1)
_S_DQ = const(2)
_S_CURRENT = const(3)
_S_TAU = const(4)
_S_QUAT = const(5)
_S_IMU = const(6)           # gyro xyz, accel xyz
_S_FB_RECEIVED = const(7)   # per CAN bus
_S_FB_MISSING = const(8)
_S_COUNT = const(9)
# every TELEMETRY field (and the header) by name: (source, first element); the offsets,
# types and order are the schema's (packing.field_plan refuses a field missing here)
TELEMETRY_SOURCES = {
    "msg_id": (_S_INTS, _T_MSG_ID), "seq": (_S_INTS, _T_SEQ), "tick": (_S_INTS, _T_TICK),
    "timestamp_us": (_S_INTS, _T_TIMESTAMP), "mode": (_S_INTS, _T_MODE),
    "status": (_S_INTS, _T_STATUS), "last_cmd_seq": (_S_INTS, _T_LAST_CMD_SEQ),
    "q": (_S_Q, 0), "dq": (_S_DQ, 0), "current": (_S_CURRENT, 0), "tau": (_S_TAU, 0),
    "quat": (_S_QUAT, 0), "gyro": (_S_IMU, 0), "accel": (_S_IMU, 3),
    "rx_frames": (_S_INTS, _T_RX_FRAMES), "rx_crc_errors": (_S_INTS, _T_RX_CRC_ERRORS),
    "rx_malformed": (_S_INTS, _T_RX_MALFORMED), "rx_oversize": (_S_INTS, _T_RX_OVERSIZE),
    "rx_unknown": (_S_INTS, _T_RX_UNKNOWN), "rx_rejected": (_S_INTS, _T_RX_REJECTED),
    "rx_seq_gaps": (_S_INTS, _T_RX_SEQ_GAPS), "tick_us_max": (_S_INTS, _T_TICK_US_MAX),
    "turn_ambiguous": (_S_INTS, _T_TURN_AMBIGUOUS), "can_fb_received": (_S_FB_RECEIVED, 0),
    "can_fb_missing": (_S_FB_MISSING, 0),
}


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
        self._telemetry = FrameWriter("TELEMETRY", TELEMETRY_SOURCES)
        ints = [0] * _T_COUNT
        ints[_T_MSG_ID] = _C_TELEMETRY.id
        self._telemetry_ints = ints
        self._telemetry_sources = [None] * _S_COUNT
        self._telemetry_sources[_S_INTS] = ints
        self._telemetry_bound = False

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

    def bind_telemetry(self, q, dq, current, tau, quat, imu, fb_received, fb_missing):
        """The state TELEMETRY reports, as the objects the core updates in place (read at
        every ``send_telemetry``): 12 q, dq, current, tau; quat (4); imu (gyro xyz, accel
        xyz); fb_received, fb_missing (per CAN bus)."""
        s = self._telemetry_sources
        s[_S_Q] = q
        s[_S_DQ] = dq
        s[_S_CURRENT] = current
        s[_S_TAU] = tau
        s[_S_QUAT] = quat
        s[_S_IMU] = imu
        s[_S_FB_RECEIVED] = fb_received
        s[_S_FB_MISSING] = fb_missing
        self._telemetry_bound = True

    @micropython.native
    def send_telemetry(self, tick, ts, mode, status, tick_us_max, turn_ambiguous):
        """TELEMETRY of the bound state (``bind_telemetry``), these values and this link's
        counters (the 1 kHz path). The u32 fields wrap; nothing is allocated."""
        if not self._telemetry_bound:
            raise ValueError("send_telemetry before bind_telemetry")
        seq = self.tx_seq
        self.tx_seq = (seq + 1) & 0xFFFF
        t = self._telemetry_ints
        st = self.stats
        t[_T_SEQ] = seq
        t[_T_TICK] = tick
        t[_T_TIMESTAMP] = ts
        t[_T_MODE] = mode
        t[_T_STATUS] = status
        t[_T_LAST_CMD_SEQ] = self.last_accepted_seq
        t[_T_RX_FRAMES] = st["frames"]
        t[_T_RX_CRC_ERRORS] = st["crc_errors"]
        t[_T_RX_MALFORMED] = st["malformed"]
        t[_T_RX_OVERSIZE] = st["oversize"]
        t[_T_RX_UNKNOWN] = st["unknown"]
        t[_T_RX_REJECTED] = self.rejected
        t[_T_RX_SEQ_GAPS] = self.seq_gaps
        t[_T_TICK_US_MAX] = tick_us_max
        t[_T_TURN_AMBIGUOUS] = turn_ambiguous
        frame = self._telemetry.encode(self._telemetry_sources)
        try:
            self.host.write(frame)
        except Exception:
            self.write_errors += 1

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
