"""DJI C610 CAN driver: command frames, feedback decoding, unwrapping (portable).

Wire format (CAN 2.0, standard ids, 8 data bytes, big-endian):

- command 0x200: current set-points (int16 mA, -10000..10000) of ESC ids 1, 2, 3, 4;
  command 0x1FF: ESC ids 5, 6, 7, 8;
- feedback 0x200 + id: rotor angle u16 (0..8191 per rotor turn), rotor speed int16 rpm,
  measured current int16 mA, 2 unused bytes.

Twelve motors on two buses: bus 0 carries FR, FL (joints 0..5 = ESC ids 1..6), bus 1 BR,
BL (joints 6..11 = ESC ids 1..6); ``robot.joint_bus`` / ``robot.joint_esc_id``.

Joint angle mapping (the emulator is its exact inverse): unwrapping starts at the first
sample's rotor count and follows whole rotor turns by the shortest step between samples
(a step of more than half a turn is taken the other way round). With ``total`` the
unwrapped rotor count::

    theta = total * 2 pi / (8192 * 36)        output angle, motor direction (rad)
    q     = DIRECTION_SIGNS[j] * theta - zero_offset[j]
    dq    = DIRECTION_SIGNS[j] * rpm * 2 pi / 60 / 36
    i     = DIRECTION_SIGNS[j] * current_mA / 1000          (joint side, A)

and a joint-side current command i is sent as the set-point sign * i * 1000 mA, rounded
half away from zero and clamped to +/-10000.
"""
import math
import struct

from firmware_py import robot

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython
const = micropython.const

CMD_ID_LOW = const(0x200)     # ESC ids 1..4
CMD_ID_HIGH = const(0x1FF)    # ESC ids 5..8
FEEDBACK_BASE = const(0x200)  # feedback id = 0x200 + ESC id
MAX_SETPOINT_MA = const(10000)
COUNTS = const(8192)
_HALF = const(4096)
NJ = const(12)
MOTORS_PER_BUS = const(6)

GEAR = robot.GEAR_RATIO
RAD_PER_COUNT = 2.0 * math.pi / (COUNTS * GEAR)      # output rad per rotor count
RAD_S_PER_RPM = 2.0 * math.pi / 60.0 / GEAR          # output rad/s per rotor rpm

# CPython has precompiled structs (one C call decodes a feedback frame, packs a command
# frame); MicroPython has not, and keeps its native byte-indexing loops.
try:
    _S_FB = struct.Struct(">Hhh")
    _S_CMD = struct.Struct(">hhhh")
except AttributeError:
    _S_FB = _S_CMD = None
_StructError = getattr(struct, "error", ValueError)


def command_id(esc_id):
    """CAN id of the command frame carrying ``esc_id`` (1..8)."""
    if esc_id < 1 or esc_id > 8:
        raise ValueError("esc_id %r not in 1..8" % (esc_id,))
    return CMD_ID_LOW if esc_id <= 4 else CMD_ID_HIGH


def clamp_setpoint(ma):
    """Integer set-point clamped to the C610 range -10000..10000 mA."""
    if ma > MAX_SETPOINT_MA:
        return MAX_SETPOINT_MA
    if ma < -MAX_SETPOINT_MA:
        return -MAX_SETPOINT_MA
    return int(ma)


def pack_command(s1, s2, s3, s4):
    """8 data bytes of one command frame: four set-points (mA), clamped, big-endian int16."""
    return struct.pack(">hhhh", clamp_setpoint(s1), clamp_setpoint(s2),
                       clamp_setpoint(s3), clamp_setpoint(s4))


def unpack_feedback(data):
    """(angle_counts, rpm, current_mA) of one feedback frame's data (>= 6 bytes)."""
    return struct.unpack_from(">Hhh", data, 0)


def pack_feedback(angle, rpm, current_ma):
    """8 data bytes of a feedback frame (for fakes and tests); angle is taken mod 8192."""
    return struct.pack(">Hhhh", angle % COUNTS, rpm, current_ma, 0)


class Unwrapper:
    """Unwrapped rotor count of one motor from its 0..8191 samples (see module doc)."""

    def __init__(self):
        self.total = 0
        self.last = 0
        self.seen = False

    def update(self, count):
        if self.seen:
            d = count - self.last
            if d > _HALF:
                d -= COUNTS
            elif d < -_HALF:
                d += COUNTS
            self.total += d
        else:
            self.total = count
            self.seen = True
        self.last = count
        return self.total

    def reset(self):
        self.seen = False
        self.total = 0
        self.last = 0


class _OneFrame:
    def __init__(self, can_id, data):
        self.frame = (can_id, data)

    def recv(self):
        f = self.frame
        self.frame = None
        return f


class MotorArray:
    """State of the 12 motors from their feedback frames, and their command frames.

    Joint-side state in preallocated lists: ``q`` (rad), ``dq`` (rad/s), ``current``
    (A), ``seen`` (1 once a frame arrived), ``total`` (unwrapped rotor counts), ``frames``
    (frames read, all joints). ``fresh`` is a bit mask of joints that reported since the last
    ``take_fresh()``. ``zero_offset`` is a list the configuration owns (read each frame).
    """

    def __init__(self, zero_offset=None, signs=robot.DIRECTION_SIGNS):
        self.signs = tuple(signs)
        self.k_q = [s * RAD_PER_COUNT for s in self.signs]
        self.k_dq = [s * RAD_S_PER_RPM for s in self.signs]
        self.k_i = [s * 0.001 for s in self.signs]
        self.zero_offset = zero_offset if zero_offset is not None else [0.0] * NJ
        self.q = [0.0] * NJ
        self.dq = [0.0] * NJ
        self.current = [0.0] * NJ
        self.total = [0] * NJ
        self.last = [0] * NJ
        self.seen = [0] * NJ
        self.frames = 0
        self.fresh = 0
        self.unknown_frames = 0
        self._sp = [0] * 6
        self.k_ma = [s * 1000.0 for s in self.signs]

    def feed(self, bus, can_id, data):
        """Apply one received frame; returns the joint index, or -1 if not a feedback
        frame of a motor on this bus (counted in ``unknown_frames``). Same code path as
        ``drain``."""
        before = self.unknown_frames
        self.drain(bus, _OneFrame(can_id, data), 1)
        if self.unknown_frames != before:
            return -1
        return bus * MOTORS_PER_BUS + can_id - 0x201

    @micropython.native
    def drain(self, bus, dev, limit):
        """Receive and apply up to ``limit`` frames from CAN bus object ``dev`` (bus index
        ``bus``); returns the number of frames read. Same decoding as ``feed``."""
        base = bus * 6
        seen = self.seen
        last = self.last
        tot = self.total
        qs = self.q
        dqs = self.dq
        cur = self.current
        kq = self.k_q
        kdq = self.k_dq
        ki = self.k_i
        zero = self.zero_offset
        fresh = self.fresh
        n = 0
        while n < limit:
            fr = dev.recv()
            if fr is None:
                break
            n += 1
            data = fr[1]
            k = fr[0] - 0x201
            if k < 0 or k >= 6 or len(data) < 6 or base + k >= 12:
                self.unknown_frames += 1
                continue
            j = base + k
            count = (data[0] << 8) | data[1]
            rpm = (data[2] << 8) | data[3]
            if rpm >= 0x8000:
                rpm -= 0x10000
            ma = (data[4] << 8) | data[5]
            if ma >= 0x8000:
                ma -= 0x10000
            if seen[j]:
                d = count - last[j]
                if d > 4096:
                    d -= 8192
                elif d < -4096:
                    d += 8192
                total = tot[j] + d
            else:
                total = count
                seen[j] = 1
            tot[j] = total
            last[j] = count
            qs[j] = total * kq[j] - zero[j]
            dqs[j] = rpm * kdq[j]
            cur[j] = ma * ki[j]
            fresh |= 1 << j
        self.fresh = fresh
        self.frames += n
        return n

    @micropython.native
    def apply_frames(self, bus, frames):
        """Apply a sequence of received frames of CAN bus ``bus`` (oldest first, as a bus's
        optional ``recv_many(limit)`` returns them); returns their number. The same
        decoding as ``drain`` (which takes the frames one ``recv()`` at a time)."""
        base = bus * 6
        seen = self.seen
        last = self.last
        tot = self.total
        qs = self.q
        dqs = self.dq
        cur = self.current
        kq = self.k_q
        kdq = self.k_dq
        ki = self.k_i
        zero = self.zero_offset
        fresh = self.fresh
        n = 0
        for fr in frames:
            n += 1
            data = fr[1]
            k = fr[0] - 0x201
            if k < 0 or k >= 6 or len(data) < 6 or base + k >= 12:
                self.unknown_frames += 1
                continue
            j = base + k
            count = (data[0] << 8) | data[1]
            rpm = (data[2] << 8) | data[3]
            if rpm >= 0x8000:
                rpm -= 0x10000
            ma = (data[4] << 8) | data[5]
            if ma >= 0x8000:
                ma -= 0x10000
            if seen[j]:
                d = count - last[j]
                if d > 4096:
                    d -= 8192
                elif d < -4096:
                    d += 8192
                total = tot[j] + d
            else:
                total = count
                seen[j] = 1
            tot[j] = total
            last[j] = count
            qs[j] = total * kq[j] - zero[j]
            dqs[j] = rpm * kdq[j]
            cur[j] = ma * ki[j]
            fresh |= 1 << j
        self.fresh = fresh
        self.frames += n
        return n

    def _drain_struct(self, bus, dev, limit):
        """``drain`` for runtimes with ``struct.Struct`` (CPython): the same decoding,
        one C call per frame."""
        base = bus * 6
        seen = self.seen
        last = self.last
        tot = self.total
        qs = self.q
        dqs = self.dq
        cur = self.current
        kq = self.k_q
        kdq = self.k_dq
        ki = self.k_i
        zero = self.zero_offset
        fresh = self.fresh
        unpack = _S_FB.unpack_from
        bad = _StructError
        recv = dev.recv
        kmax = 12 - base if base > 6 else 6       # ESC ids 1..6 on buses 0 and 1
        n = 0
        while n < limit:
            fr = recv()
            if fr is None:
                break
            n += 1
            data = fr[1]
            k = fr[0] - 0x201
            if k < 0 or k >= kmax:
                self.unknown_frames += 1
                continue
            j = base + k
            try:
                count, rpm, ma = unpack(data)
            except bad:                # shorter than 6 bytes
                self.unknown_frames += 1
                continue
            except TypeError:          # not a buffer (a list of byte values)
                if len(data) < 6:
                    self.unknown_frames += 1
                    continue
                count = (data[0] << 8) | data[1]
                rpm = (data[2] << 8) | data[3]
                if rpm >= 0x8000:
                    rpm -= 0x10000
                ma = (data[4] << 8) | data[5]
                if ma >= 0x8000:
                    ma -= 0x10000
            if seen[j]:
                d = count - last[j]
                if d > 4096:
                    d -= 8192
                elif d < -4096:
                    d += 8192
                total = tot[j] + d
            else:
                total = count
                seen[j] = 1
            tot[j] = total
            last[j] = count
            qs[j] = total * kq[j] - zero[j]
            dqs[j] = rpm * kdq[j]
            cur[j] = ma * ki[j]
            fresh |= 1 << j
        self.fresh = fresh
        self.frames += n
        return n

    def _apply_frames_struct(self, bus, frames):
        """``apply_frames`` for runtimes with ``struct.Struct`` (CPython), decoding as
        ``_drain_struct``."""
        base = bus * 6
        seen = self.seen
        last = self.last
        tot = self.total
        qs = self.q
        dqs = self.dq
        cur = self.current
        kq = self.k_q
        kdq = self.k_dq
        ki = self.k_i
        zero = self.zero_offset
        fresh = self.fresh
        unpack = _S_FB.unpack_from
        bad = _StructError
        kmax = 12 - base if base > 6 else 6
        n = 0
        for fr in frames:
            n += 1
            data = fr[1]
            k = fr[0] - 0x201
            if k < 0 or k >= kmax:
                self.unknown_frames += 1
                continue
            j = base + k
            try:
                count, rpm, ma = unpack(data)
            except bad:
                self.unknown_frames += 1
                continue
            except TypeError:
                if len(data) < 6:
                    self.unknown_frames += 1
                    continue
                count = (data[0] << 8) | data[1]
                rpm = (data[2] << 8) | data[3]
                if rpm >= 0x8000:
                    rpm -= 0x10000
                ma = (data[4] << 8) | data[5]
                if ma >= 0x8000:
                    ma -= 0x10000
            if seen[j]:
                d = count - last[j]
                if d > 4096:
                    d -= 8192
                elif d < -4096:
                    d += 8192
                total = tot[j] + d
            else:
                total = count
                seen[j] = 1
            tot[j] = total
            last[j] = count
            qs[j] = total * kq[j] - zero[j]
            dqs[j] = rpm * kdq[j]
            cur[j] = ma * ki[j]
            fresh |= 1 << j
        self.fresh = fresh
        self.frames += n
        return n

    _drain_index = drain
    _apply_frames_index = apply_frames
    if _S_FB is not None:
        drain = _drain_struct
        apply_frames = _apply_frames_struct

    def requalify(self):
        """Recompute q after a zero-offset change (no new frame needed)."""
        for j in range(NJ):
            if self.seen[j]:
                self.q[j] = self.total[j] * self.k_q[j] - self.zero_offset[j]

    def take_fresh(self):
        f = self.fresh
        self.fresh = 0
        return f

    def command_frames(self, bus, current_a):
        """(data_0x200, data_0x1FF) for ``bus`` from 12 joint-side currents (A), as new
        bytes (``command_frames_into``; the tick fills preallocated buffers instead)."""
        lo = bytearray(8)
        hi = bytearray(8)
        command_frames_into(current_a, self.k_ma, bus, lo, hi)
        return bytes(lo), bytes(hi)


@micropython.native
def command_frames_into(current_a, k_ma, bus, lo, hi):
    """The 8 data bytes of the 0x200 and 0x1FF command frames of CAN bus ``bus`` (0 or 1;
    joints 6 bus .. 6 bus + 5) into the bytearrays ``lo`` and ``hi``, from 12 joint-side
    currents (A) and ``k_ma`` (``MotorArray.k_ma``: sign * 1000 mA/A per joint): set-point
    k_ma * i rounded half away from zero, clamped to +/-10000."""
    if bus < 0 or bus > 1:
        raise ValueError("bus %d not in 0..1" % bus)
    b = bus * 6
    v = current_a[b] * k_ma[b]
    s0 = ((int(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-int(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 1] * k_ma[b + 1]
    s1 = ((int(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-int(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 2] * k_ma[b + 2]
    s2 = ((int(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-int(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 3] * k_ma[b + 3]
    s3 = ((int(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-int(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 4] * k_ma[b + 4]
    s4 = ((int(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-int(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 5] * k_ma[b + 5]
    s5 = ((int(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-int(0.5 - v) if v > -10000.0 else -10000))
    struct.pack_into(">hhhh", lo, 0, s0, s1, s2, s3)
    struct.pack_into(">hhhh", hi, 0, s4, s5, 0, 0)
