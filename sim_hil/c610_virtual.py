"""Virtual DJI C610 motor controllers: the CAN side of each emulated actuator.

Wire format (DESIGN.md): command frames 0x200 (ESC IDs 1-4) and 0x1FF (ESC IDs 5-8), each
four big-endian int16 current set-points in mA, slot = (ID - 1) % 4; the C610 clamps them to
+/-10000 mA. Feedback frame 0x200 + ID, every 1 ms: bytes 0-1 rotor angle (u16, 0..8191 per
rotor turn), 2-3 rotor speed (int16 rpm), 4-5 measured current (int16 mA), 6-7 zero.

Joint mapping (the exact inverse of the firmware's): the motor's true output angle is
``theta_true = sign * (q_phys + mount)``; the encoder sits on the rotor, behind the gearbox's
torsional compliance (``robot.GEARBOX_STIFFNESS_NM_PER_RAD``, k), which the motor's torque
``36 * k_t * i`` winds up, so the reported rotor count is
``floor(theta_true * 36 / (2 pi) * 8192 + i * WINDUP_COUNTS_PER_A) mod 8192`` with
``WINDUP_COUNTS_PER_A = 36 / (2 pi) * 8192 * 36 k_t / k`` (5.8 counts per A: a rotor moves
when its torque changes, even against a blocked output; encoder quantisation), the rotor
speed ``round(sign * dq_phys * 36 * 60 / (2 pi))`` rpm (the output's: the wind-up's rate, at
most 46 rpm, is left out; rpm quantisation, saturating to int16), the
current ``round(1000 * i)`` mA in the motor's direction. Faults: ``feedback_stopped`` (the
controller stays silent) and ``encoder_stuck`` (the angle freezes at its last value and the
speed, derived from the encoder, reads 0).
"""
import array
import math
import struct

from firmware_py import robot

from .errors import SimError

COMMAND_ID_LOW = 0x200         # ESC IDs 1..4
COMMAND_ID_HIGH = 0x1FF        # ESC IDs 5..8
FEEDBACK_ID_BASE = 0x200
COUNTS_PER_TURN = robot.ENCODER_COUNTS_PER_ROTOR_TURN
GEAR_RATIO = robot.GEAR_RATIO
MAX_SETPOINT_MA = robot.C610_MAX_CURRENT_MA
_TWO_PI = 2.0 * math.pi
COUNTS_PER_OUTPUT_RAD = GEAR_RATIO * COUNTS_PER_TURN / _TWO_PI
RPM_PER_OUTPUT_RAD_S = GEAR_RATIO * 60.0 / _TWO_PI
# rotor counts of gearbox wind-up per A of motor current (module doc)
WINDUP_COUNTS_PER_A = (COUNTS_PER_OUTPUT_RAD * GEAR_RATIO * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A
                       / robot.GEARBOX_STIFFNESS_NM_PER_RAD)
_FB = struct.Struct(">HhhH")
_CMD = struct.Struct(">hhhh")
# Bumped whenever any controller's fault flags change: the plant re-checks which buses have
# a faulted controller (those take the Python path) only then.
_fault_epoch = [0]


def fault_epoch():
    """A number that changes whenever any VirtualC610's fault flags change."""
    return _fault_epoch[0]


def command_frame_id(esc_id):
    """(CAN ID, slot 0..3) of the command frame carrying ESC ``esc_id`` (1..8)."""
    if not isinstance(esc_id, int) or not 1 <= esc_id <= 8:
        raise SimError("esc_id must be an int 1..8, got %r" % (esc_id,))
    if esc_id <= 4:
        return COMMAND_ID_LOW, esc_id - 1
    return COMMAND_ID_HIGH, esc_id - 5


def feedback_frame_id(esc_id):
    command_frame_id(esc_id)
    return FEEDBACK_ID_BASE + esc_id


def rotor_count(theta_true_rad, current_a=0.0):
    """Encoder count 0..8191 of the rotor for a true output angle (rad, motor direction) and
    motor current (A, motor direction: the gearbox wind-up)."""
    return math.floor(theta_true_rad * COUNTS_PER_OUTPUT_RAD
                      + current_a * WINDUP_COUNTS_PER_A) % COUNTS_PER_TURN


def rotor_rpm(omega_out_rad_s):
    """Quantised rotor speed (int rpm, int16-saturated) for an output speed (rad/s)."""
    rpm = round(omega_out_rad_s * RPM_PER_OUTPUT_RAD_S)
    return -32768 if rpm < -32768 else (32767 if rpm > 32767 else rpm)


def current_ma(current_a):
    """Quantised current (int mA, int16-saturated)."""
    ma = round(current_a * 1000.0)
    return -32768 if ma < -32768 else (32767 if ma > 32767 else ma)


def encode_feedback(count, rpm, cur_ma):
    """The 8 data bytes of a feedback frame."""
    return _FB.pack(count, rpm, cur_ma, 0)


def decode_command(data):
    """Four int16 mA set-points of a command frame's 8 data bytes."""
    if len(data) != 8:
        raise SimError("C610 command frame data must be 8 bytes, got %d" % len(data))
    return _CMD.unpack(data)


def _register(offset):
    """A VirtualC610 attribute kept in its ``registers`` buffer (the plant's kernel writes
    them there)."""
    def get(self):
        return self._registers[self._base + offset]

    def set_(self, value):
        self._registers[self._base + offset] = value
    return property(get, set_)


REGISTERS = 3      # per controller in ``registers``: set-point mA, commands, last count


class VirtualC610:
    """One C610 + M2006 on a bus: ESC ID, joint mapping (``sign``, ``mount_rad``), faults.

    ``handle_command(can_id, data)`` returns the new set-point in A (motor direction) if the
    frame addresses this controller, else None. ``feedback(q_phys, dq_phys, current_a)``
    returns ``(can_id, data)`` of the feedback frame, or None while feedback is stopped.
    ``registers`` (an int64 buffer, ``REGISTERS`` values from ``REGISTERS * index``) holds
    the set-point, the command count and the last reported count (-1: none yet); by default
    the controller has its own.
    """

    setpoint_ma = _register(0)
    commands = _register(1)
    _last_reported = _register(2)

    def __init__(self, esc_id, sign=1, mount_rad=0.0, joint=None, registers=None, index=0):
        self.frame_id, self.slot = command_frame_id(esc_id)
        if sign not in (1, -1):
            raise SimError("sign must be +1 or -1, got %r" % (sign,))
        self.esc_id = esc_id
        self.sign = sign
        self.mount_rad = float(mount_rad)
        self.joint = joint
        self.feedback_id = FEEDBACK_ID_BASE + esc_id
        if registers is None:
            registers, index = array.array("q", [0, 0, -1]), 0
        self._registers = registers
        self._base = REGISTERS * index
        self.setpoint_ma = 0
        self.commands = 0
        self._last_count = None
        self._feedback_stopped = False
        self._encoder_stuck = False
        self._stuck_count = None

    @property
    def _last_count(self):
        """The count of the last feedback frame (None before the first)."""
        v = self._last_reported
        return None if v < 0 else v

    @_last_count.setter
    def _last_count(self, count):
        self._last_reported = -1 if count is None else count

    @property
    def feedback_stopped(self):
        """Fault: the controller stays silent."""
        return self._feedback_stopped

    @feedback_stopped.setter
    def feedback_stopped(self, on):
        self._feedback_stopped = on
        _fault_epoch[0] += 1

    @property
    def encoder_stuck(self):
        """Fault: the angle stays at its last value and the speed reads 0."""
        return self._encoder_stuck

    @encoder_stuck.setter
    def encoder_stuck(self, on):
        self._encoder_stuck = on
        _fault_epoch[0] += 1

    def theta_true(self, q_phys):
        """True output angle (rad, motor direction) for a physical joint angle."""
        return self.sign * (q_phys + self.mount_rad)

    def handle_command(self, can_id, data):
        if can_id != self.frame_id or len(data) != 8:
            return None
        o = 2 * self.slot
        ma = (data[o] << 8) | data[o + 1]
        if ma >= 0x8000:
            ma -= 0x10000
        return self.apply_setpoint_ma(ma)

    def apply_setpoint_ma(self, ma):
        """Take a raw int16 set-point (mA) from this controller's slot; returns it in A
        after the C610's +/-10000 mA clamp."""
        if ma > MAX_SETPOINT_MA:
            ma = MAX_SETPOINT_MA
        elif ma < -MAX_SETPOINT_MA:
            ma = -MAX_SETPOINT_MA
        self.setpoint_ma = ma
        self.commands += 1
        return ma * 1e-3

    def stick_encoder(self, on=True):
        self.encoder_stuck = bool(on)
        self._stuck_count = self._last_count if on else None

    def stop_feedback(self, on=True):
        self.feedback_stopped = bool(on)

    def clear_faults(self):
        self.feedback_stopped = False
        self.stick_encoder(False)

    def feedback(self, q_phys, dq_phys, current_a):
        theta = self.sign * (q_phys + self.mount_rad)
        count = math.floor(theta * COUNTS_PER_OUTPUT_RAD
                           + current_a * WINDUP_COUNTS_PER_A) % COUNTS_PER_TURN
        rpm = round(self.sign * dq_phys * RPM_PER_OUTPUT_RAD_S)
        if rpm > 32767 or rpm < -32768:
            rpm = 32767 if rpm > 0 else -32768
        ma = round(current_a * 1000.0)
        if ma > 32767 or ma < -32768:
            ma = 32767 if ma > 0 else -32768
        if self.encoder_stuck or self.feedback_stopped:
            return self.feedback_from(count, rpm, ma)
        self._last_count = count
        return self.feedback_id, _FB.pack(count, rpm, ma, 0)

    def feedback_from(self, count, rpm, cur_ma):
        """Feedback frame from already quantised values (applies the faults), or None."""
        if self.encoder_stuck:
            if self._stuck_count is None:
                self._stuck_count = count
            count = self._stuck_count
            rpm = 0
        self._last_count = count
        if self.feedback_stopped:
            return None
        return self.feedback_id, _FB.pack(count, rpm, cur_ma, 0)
