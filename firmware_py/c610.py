"""DJI C610 CAN driver: command frames, feedback decoding, unwrapping (portable).

Wire format (CAN 2.0, standard ids, 8 data bytes, big-endian):

- command 0x200: current set-points (int16 mA, -10000..10000) of ESC ids 1, 2, 3, 4;
  command 0x1FF: ESC ids 5, 6, 7, 8;
- feedback 0x200 + id: rotor angle u16 (0..8191 per rotor turn), rotor speed int16 rpm,
  measured current int16 mA, 2 unused bytes.

Twelve motors on two buses: bus 0 carries FR, FL (joints 0..5 = ESC ids 1..6), bus 1 BR,
BL (joints 6..11 = ESC ids 1..6); ``robot.joint_bus`` / ``robot.joint_esc_id``.

Joint angle mapping (the emulator is its exact inverse): unwrapping starts at the first
sample's rotor count and follows whole rotor turns by prediction (below). With ``total``
the unwrapped rotor count::

    theta = total * 2 pi / (8192 * 36)        rotor angle / 36, motor direction (rad)
    i     = DIRECTION_SIGNS[j] * current_mA / 1000          (joint side, A)
    q     = DIRECTION_SIGNS[j] * theta - zero_offset[j] - WINDUP_RAD_PER_A * i
    dq    = DIRECTION_SIGNS[j] * rpm * 2 pi / 60 / 36

and a joint-side current command i is sent as the set-point sign * i * 1000 mA, rounded
half away from zero and clamped to +/-10000.

The wind-up term: the rotor angle is 36 (theta_out + tau / k) with the gearbox's torsional
stiffness k and tau = 36 k_t i, so the rotor leads the output by 36 k_t i / k. ``q`` takes
out the wind-up of the stiffest plausible gearbox (``robot.GEARBOX_STIFFNESS_NM_PER_RAD``,
1.24e-4 rad/A): exact for the emulator's gearbox, and for any softer one it removes part of
the error and never overshoots.

Turn count across feedback gaps. A frame gives the rotor angle only modulo one turn, so
the unwrapper predicts the rotor's displacement since the joint's previous frame from the
two frames' speeds and the time between the ticks that decoded them (``now_us``, integer
microseconds modulo 2^30), ``p = mean(rpm) * dt``, and takes the whole turn that puts the
measured displacement nearest to ``p``. The prediction's error is bounded by

    u = ACCEL_MAX * dt^2 / 4  +  max|rpm| * JITTER_US  +  2 counts

(rotor counts): with the rotor acceleration bounded by ``ACCEL_MAX`` and both end speeds
known, the displacement lies within ``a dt^2 / 4`` of the trapezoid ``p``; each frame may
wait up to one tick in the receive queue, so ``dt`` is known to ``JITTER_US``; 2 counts
cover the quantisation. On a gap (``dt > GAP_US``): ``u >= 4096`` (half a rotor turn: two
turns fit the data) marks the joint's turn count lost (``lost_new``, ``turn_lost``);
otherwise a measured displacement more than ``u`` off ``p`` (the data contradicts the
bounds; the nearest turn is still taken) counts in ``turn_ambiguous``. With the defaults a
gap is lost after 8.3 ms at rest and after about 5 ms at 60 rad/s. ``ACCEL_MAX`` is an
output-side bound: the actuator's 3.2 Nm negative-work peak plus as much again of external
load (ground reaction, impacts) over the reflected rotor inertia, 1.3e-3 kg m^2 (36^2 times
the M2006 rotor's 1.0e-6 kg m^2; links only add inertia): 4.9e3, rounded up to 5000 rad/s^2.

Stuck encoder. The encoder is on the rotor, behind the gearbox's torsional compliance: the
rotor angle is 36 (theta_out + tau / k), so a rotor whose output is blocked (a hard stop, a
closed chain through the ground) still turns when its torque changes, unless friction
between rotor and spring holds it. While a motor's count stays exactly the same, every
frame narrows the band of spring torques (mA) consistent with it: with the measured
current i the torque the gearbox holds lies within ``i +/- (STUCK_BAND0_MA + 0.556 |i|)``:
twice the sliding friction of the paper's model (0.021 Nm + 10 |tau_m|, as a bound on
stiction anywhere in the gearbox) in current units, 169 mA + 0.556 |i|, plus 172 mA, the
spring torque of one rotor count in the stiffest plausible gearbox
(``robot.GEARBOX_STIFFNESS_NM_PER_RAD``, 2000 Nm/rad; ``STUCK_COUNT_MA``: twice what a rotor
moving within its count needs), plus 59 mA of measurement margin. With the output
still too the spring torque cannot change, so an empty band (the current changed by more
than friction and a count of wind-up explain) means the rotor must have moved; it is
implausible once the count still has not changed ``STUCK_CONFIRM_US`` later (the rotor
follows its torque within a period of its resonance on the gearbox spring, 5 ms at 2000
Nm/rad with the 1.3e-3 kg m^2 reflected rotor inertia). A count that stands while
the output moves back against a rising torque by exactly the wind-up cannot be told from
a stuck encoder; no such motion lasts in the benchmark runs. The second rule: a speed
reading of ``STUCK_RPM`` or more with the count standing for ``STUCK_MIN_US``. Either way
the joint is marked stuck (``stuck``) and its turn count lost (the rotor moved unseen).

Feedback accounting per bus: ``fb_received`` (frames decoded) and ``fb_missing`` (on a
gap, ``round(dt / 1 ms) - 1`` frames; a second frame of a motor in the same tick takes
back one, since it was late, not lost).
"""
import math
import struct
from array import array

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
# gearbox wind-up (output rad per A of motor current) of the stiffest plausible gearbox
WINDUP_RAD_PER_A = (GEAR * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A
                    / robot.GEARBOX_STIFFNESS_NM_PER_RAD)

_TIME_MASK = const(0x3FFFFFFF)

# Turn count across gaps (module doc). ACCEL_MAX is output-side; _ACCEL_DIV turns dt_us^2
# into rotor counts of ACCEL_MAX * dt^2 / 4; a rotor at 1 rpm moves one count per 7324 us.
ACCEL_MAX_RAD_S2 = 5000.0
GAP_US = const(1500)             # a longer time between two frames of a motor is a gap
GAP_MAX_US = const(16000)        # (beyond any gap whose turn can be determined)
JITTER_US = const(1000)          # a frame waits up to one tick in the receive queue
US_PER_RPM_COUNT = const(7324)   # 60e6 / 8192
_ACCEL_DIV = const(17044)
_QUANT_COUNTS = const(2)
# Stuck encoder (module doc).
STUCK_MIN_US = const(10000)
STUCK_CONFIRM_US = const(10000)
STUCK_RPM = const(300)           # 0.87 rad/s at the output: >= 40 counts per ms
STUCK_BAND0_MA = const(400)      # 169 mA of friction, 172 mA of wind-up, 59 mA margin
_STUCK_BAND_K = const(569)       # / 1024: 0.556 = 2 * 10 * 0.0069 / (36 * 0.0069)
# one rotor count of gearbox wind-up at the stiffest plausible gearbox, in mA of current
STUCK_COUNT_MA = (robot.GEARBOX_STIFFNESS_NM_PER_RAD * RAD_PER_COUNT
                  / (GEAR * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A) * 1000.0)

assert abs(_ACCEL_DIV - 4e12 / (ACCEL_MAX_RAD_S2 * COUNTS * GEAR / (2.0 * math.pi))) < 1.0
assert abs(US_PER_RPM_COUNT - 60e6 / COUNTS) < 0.5
assert STUCK_BAND0_MA >= 2.0 * robot.FRICTION_COULOMB_NM / (
    GEAR * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A) * 1000.0 + STUCK_COUNT_MA + 50.0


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


class MotorArray:
    """State of the 12 motors from their feedback frames, and their command frames.

    Joint-side state in preallocated lists: ``q`` (rad), ``dq`` (rad/s), ``current``
    (A), ``seen`` (1 once a frame arrived), ``total`` (unwrapped rotor counts), ``frames``
    (frames read, all joints). ``fresh`` is a bit mask of joints that reported since the last
    ``take_fresh()``. ``zero_offset`` is a list the configuration owns (read each frame).
    ``now_us`` is the clock of the tick that decodes (the core sets it each tick).
    ``windup_rad_per_a`` is the gearbox wind-up q takes out (``WINDUP_RAD_PER_A``).

    Monitors (module doc): ``turn_lost`` mask of joints whose turn count is lost (until
    ``rehome``), ``lost_new`` / ``stuck`` masks of new events for the safety monitor (which
    clears them), ``lost_us`` / ``stuck_us`` per joint the gap or frozen time that tripped,
    ``turn_ambiguous`` ambiguous turn choices, ``fb_received`` / ``fb_missing`` per bus.
    The per-joint lists and arrays are fixed objects (updated in place; the C decoder
    keeps them in ``_decode_lists``).
    """

    def __init__(self, zero_offset=None, signs=robot.DIRECTION_SIGNS):
        self.signs = tuple(signs)
        self.k_q = [s * RAD_PER_COUNT for s in self.signs]
        self.k_dq = [s * RAD_S_PER_RPM for s in self.signs]
        self.k_i = [s * 0.001 for s in self.signs]
        self.windup_rad_per_a = WINDUP_RAD_PER_A
        self.zero_offset = zero_offset if zero_offset is not None else [0.0] * NJ
        self.q = array("d", [0.0] * NJ)
        self.dq = array("d", [0.0] * NJ)
        self.current = array("d", [0.0] * NJ)
        self.last_ma = [0] * NJ
        self.total = [0] * NJ
        self.last = [0] * NJ
        self.seen = [0] * NJ
        self.frames = 0
        self.fresh = 0
        self.unknown_frames = 0
        self.now_us = 0
        self.last_us = [0] * NJ
        self.last_rpm = [0] * NJ
        self.still_us = [0] * NJ         # time of the joint's last count change
        self.band_lo = [0] * NJ              # the band of spring torques (mA, motor sign)
        self.band_hi = [0] * NJ
        # since when no spring torque fits (-1: one fits; a band starts anew at the first
        # frame after a count change, when still_us equals last_us)
        self.inconsistent_us = [-1] * NJ
        self.turn_lost = 0
        self.lost_new = 0
        self.stuck = 0
        self.lost_us = [0] * NJ
        self.stuck_us = [0] * NJ
        self.turn_ambiguous = 0
        self.fb_received = [0, 0]
        self.fb_missing = [0, 0]
        self._rx = [None] * 64
        self._one = [None]
        self._sp = [0] * 6
        self.k_ma = [s * 1000.0 for s in self.signs]
        from firmware_py import kernels          # (kernels imports this module)
        self._joint_state = kernels.joint_state
        self._decode_feedback = kernels.decode_feedback
        # the per-joint sequences the C decoder works on (fixed objects; the zero offset,
        # replaced by rehome, and the per-bus counters are read by name)
        self._decode_lists = (self.seen, self.last, self.total, self.last_us, self.last_rpm,
                              self.still_us, self.band_lo, self.band_hi, self.inconsistent_us,
                              self.last_ma, self.lost_us, self.stuck_us,
                              self.k_q, self.k_dq, self.k_i, self.q, self.dq, self.current)

    def feed(self, bus, can_id, data):
        """Apply one received frame; returns the joint index, or -1 if not a feedback
        frame of a motor on this bus (counted in ``unknown_frames``). Same decoding as
        ``drain``."""
        before = self.unknown_frames
        one = self._one
        one[0] = (can_id, data)
        self._decode_feedback(self, bus, one, 1)
        one[0] = None
        if self.unknown_frames != before:
            return -1
        return bus * MOTORS_PER_BUS + can_id - 0x201

    @micropython.native
    def drain(self, bus, dev, limit):
        """Receive and apply up to ``limit`` frames from CAN bus object ``dev`` (bus index
        ``bus``, ``recv() -> (can_id, data) | None``); returns the number of frames read."""
        rx = self._rx
        if limit > len(rx):
            rx.extend([None] * (limit - len(rx)))
        n = 0
        while n < limit:
            fr = dev.recv()
            if fr is None:
                break
            rx[n] = fr
            n += 1
        if n:
            self._decode_feedback(self, bus, rx, n)
        return n

    def apply_frames(self, bus, frames, n):
        """Apply the received frames ``frames[0:n]`` of CAN bus ``bus`` (oldest first, as a
        bus's optional ``recv_into(frames, limit)`` leaves them); returns n."""
        if n:
            self._decode_feedback(self, bus, frames, n)
        return n

    def rehome(self, zero_offset):
        """A new zero offset per joint (the configuration's list): joints whose offset
        changed are re-homed, and their lost turn count is cleared; q follows."""
        old = self.zero_offset
        lost = self.turn_lost
        if lost:
            for j in range(NJ):
                if (lost >> j) & 1 and zero_offset[j] != old[j]:
                    lost &= ~(1 << j)
            self.turn_lost = lost
        self.zero_offset = zero_offset
        self.requalify()

    def requalify(self):
        """Recompute q after a zero-offset change (no new frame needed): the joint state
        of every joint seen, from its last frame."""
        mask = 0
        for j in range(NJ):
            if self.seen[j]:
                mask |= 1 << j
        self._joint_state(mask, self.total, self.last_rpm, self.last_ma, self.k_q, self.k_dq,
                          self.k_i, self.zero_offset, self.windup_rad_per_a, self.q, self.dq,
                          self.current)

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
def decode_feedback(m, bus, frames, n):
    """The one feedback decoder: frames[0:n] (``(can_id, data)``) of bus ``bus`` into the
    MotorArray ``m`` at ``m.now_us`` (module doc: mapping, turn prediction, stuck encoder,
    accounting); the reference of ``pupper_kernels.decode_feedback``."""
    base = bus * 6
    seen = m.seen
    last = m.last
    tot = m.total
    t_last = m.last_us
    r_last = m.last_rpm
    still = m.still_us
    blo = m.band_lo
    bhi = m.band_hi
    inc = m.inconsistent_us
    ma_last = m.last_ma
    now = m.now_us
    updated = 0
    bad = 0
    missed = 0
    for i in range(n):
        fr = frames[i]
        data = fr[1]
        k = fr[0] - 0x201
        if k < 0 or k >= 6 or len(data) < 6 or base + k >= 12:
            bad += 1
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
            tl = t_last[j]
            dt = (now - tl) & 0x3FFFFFFF
            r0 = r_last[j]
            c0 = last[j]
            dp = dt if dt < 16000 else 16000                        # GAP_MAX_US
            p = ((rpm + r0) >> 1) * dp // 7324                      # US_PER_RPM_COUNT
            e = ((count - c0 - p + 4096) & 8191) - 4096             # nearest turn
            total = tot[j] + p + e
            if dt > 1500:                                           # GAP_US: a gap
                a = rpm if rpm >= 0 else -rpm
                b = r0 if r0 >= 0 else -r0
                if b > a:
                    a = b
                if dt >= 16000 or dt * dt // 17044 + a * 1000 // 7324 + 2 >= 4096:
                    m.lost_new |= 1 << j
                    m.turn_lost |= 1 << j
                    m.lost_us[j] = dt if dt < 100000000 else 100000000
                else:
                    u = dt * dt // 17044 + a * 1000 // 7324 + 2
                    if e > u or e < -u:
                        m.turn_ambiguous += 1
                missed += (dt + 500) // 1000 - 1
            elif dt < 500:
                missed -= 1                  # (late, not lost: see fb_missing)
            if count == c0:
                c = inc[j]
                st = still[j]
                if st == tl or ma != ma_last[j]:     # (a repeated current narrows nothing)
                    h = ma if ma >= 0 else -ma
                    w = 400 + ((h * 569) >> 10)      # STUCK_BAND0_MA + 0.556 |i|
                    if st == tl:                     # the first frame at this count
                        blo[j] = ma - w
                        bhi[j] = ma + w
                        inc[j] = -1
                        c = -1
                    else:
                        lo = ma - w
                        if lo > blo[j]:
                            blo[j] = lo
                        hi = ma + w
                        if hi < bhi[j]:
                            bhi[j] = hi
                        if c == -1 and blo[j] > bhi[j]:
                            inc[j] = now             # no spring torque fits from here
                            c = now
                if c >= 0 or rpm >= 300 or rpm <= -300:
                    s = (now - st) & 0x3FFFFFFF
                    if s >= 10000 and (rpm >= 300 or rpm <= -300 or (
                            c >= 0 and ((now - c) & 0x3FFFFFFF) >= 10000)):
                        m.stuck |= 1 << j         # (STUCK_MIN_US, STUCK_RPM,
                        m.stuck_us[j] = s         # STUCK_CONFIRM_US)
                        m.lost_new |= 1 << j
                        m.turn_lost |= 1 << j
                        m.lost_us[j] = s
                        still[j] = now       # (a new band from the next frame)
            else:
                still[j] = now               # (the count changed: a new band)
        else:
            total = count
            seen[j] = 1
            still[j] = now
        tot[j] = total
        last[j] = count
        t_last[j] = now
        r_last[j] = rpm
        ma_last[j] = ma
        updated |= 1 << j
    if updated:
        m._joint_state(updated, tot, r_last, ma_last, m.k_q, m.k_dq, m.k_i, m.zero_offset,
                       m.windup_rad_per_a, m.q, m.dq, m.current)
    m.fresh |= updated
    m.frames += n
    if bad:
        m.unknown_frames += bad
    if bus < 2:
        m.fb_received[bus] += n - bad
        if missed:
            t = m.fb_missing[bus] + missed
            m.fb_missing[bus] = t if t > 0 else 0


def joint_state(mask, total, rpm, ma, k_q, k_dq, k_i, zero, windup, q, dq, current):
    """Joint-side state of the joints in bit mask ``mask`` from their unwrapped counts
    ``total``, speeds ``rpm`` and currents ``ma`` (mA): current (A) = ma k_i,
    q (rad) = total k_q - zero - current windup (``windup``: the gearbox wind-up, rad/A),
    dq (rad/s) = rpm k_dq (the reference of ``pupper_kernels.joint_state``)."""
    for j in range(NJ):
        if (mask >> j) & 1:
            c = ma[j] * k_i[j]
            current[j] = c
            q[j] = total[j] * k_q[j] - zero[j] - c * windup
            dq[j] = rpm[j] * k_dq[j]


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
