"""Virtual C610: golden frames computed by hand from the wire spec, command parsing, faults,
and the joint mapping round trip against a firmware-style decoder written here."""
import math
import struct

import pytest

from firmware_py import robot
from sim_hil import c610_virtual as c610
from sim_hil.errors import SimError

QUANTUM_RAD = 2 * math.pi / 8192 / 36          # one encoder count at the output


def test_golden_feedback_positive():
    # theta = 0.1 rad -> 0.1*36/(2 pi)*8192 = 4693.66, plus the gearbox wind-up of 1.234 A
    # (36 * 0.0069 Nm/A * 1.234 A / 2000 Nm/rad = 1.533e-4 rad = 7.19 counts) = 4700.86
    # -> 4700 = 0x125C; 1.0 rad/s -> 36*60/(2 pi) = 343.77 rpm -> 344 = 0x0158;
    # 1.234 A -> 1234 mA = 0x04D2.
    m = c610.VirtualC610(esc_id=2, sign=1, mount_rad=0.0)
    assert m.feedback(0.1, 1.0, 1.234) == (0x202, bytes.fromhex("125c015804d20000"))


def test_golden_feedback_negative_sign_and_mount():
    # sign -1, mount 0.15, q = 0.1 -> theta = -0.25 -> -11734.16, wind-up of -2.5 A (motor
    # direction) -14.57 counts -> -11748.73 -> floor -11749 -> mod 8192 = 4635 = 0x121B;
    # dq = 1.0 -> motor -1.0 rad/s -> -344 rpm = 0xFEA8 (int16); -2.5 A -> -2500 mA = 0xF63C.
    m = c610.VirtualC610(esc_id=5, sign=-1, mount_rad=0.15)
    assert m.feedback(0.1, 1.0, -2.5) == (0x205, bytes.fromhex("121bfea8f63c0000"))


def test_golden_negative_angle_wraps_and_speed_saturates():
    # theta = -0.1 -> -4693.67 -> -4694 -> 8192 - 4694 = 3498 = 0x0DAA; 100 rad/s = 34377 rpm
    # saturates to 32767 = 0x7FFF; 0 A.
    m = c610.VirtualC610(esc_id=1, sign=1)
    assert m.feedback(-0.1, 100.0, 0.0) == (0x201, bytes.fromhex("0daa7fff00000000"))


def test_command_frames_and_slots():
    assert c610.command_frame_id(1) == (0x200, 0)
    assert c610.command_frame_id(4) == (0x200, 3)
    assert c610.command_frame_id(5) == (0x1FF, 0)
    assert c610.command_frame_id(6) == (0x1FF, 1)
    low = bytes.fromhex("03e8fc182710d8f0")           # 1000, -1000, 10000, -10000 mA
    got = [c610.VirtualC610(e).handle_command(0x200, low) for e in (1, 2, 3, 4)]
    assert got == [1.0, -1.0, 10.0, -10.0]
    high = bytes.fromhex("7fff800000000000")          # 32767, -32768: clamped by the C610
    assert c610.VirtualC610(5).handle_command(0x1FF, high) == 10.0
    assert c610.VirtualC610(6).handle_command(0x1FF, high) == -10.0
    m = c610.VirtualC610(5)
    assert m.handle_command(0x200, low) is None       # not its frame
    assert m.handle_command(0x1FF, b"\x00") is None   # malformed: ignored
    assert m.setpoint_ma == 0
    with pytest.raises(SimError, match="esc_id"):
        c610.VirtualC610(9)
    with pytest.raises(SimError, match="sign"):
        c610.VirtualC610(1, sign=0)


def test_faults_stop_feedback_and_stuck_encoder():
    m = c610.VirtualC610(3, sign=1)
    _, a = m.feedback(0.2, 0.5, 0.0)
    m.stick_encoder()
    _, b = m.feedback(0.3, 0.5, 1.0)
    assert b[0:2] == a[0:2]                           # angle frozen
    assert struct.unpack(">h", b[2:4])[0] == 0        # speed from the encoder: 0
    assert struct.unpack(">h", b[4:6])[0] == 1000     # current still measured
    m.stop_feedback()
    assert m.feedback(0.3, 0.5, 1.0) is None
    m.clear_faults()
    _, c = m.feedback(0.3, 0.5, 1.0)
    assert struct.unpack(">H", c[0:2])[0] == c610.rotor_count(0.3, 1.0)


def test_a_blocked_output_s_rotor_moves_with_its_torque():
    # The encoder is on the rotor, behind the gearbox's compliance: with the output held at
    # 0, 10 A winds a 2000 Nm/rad gearbox by 36 * 0.0069 * 10 / 2000 = 1.242e-3 rad at the
    # output, 58.30 rotor counts (-10 A: -58.30 -> floor -59 -> 8133); 0.2 A -> 1.17 counts.
    m = c610.VirtualC610(1, sign=1)
    counts = [struct.unpack(">H", m.feedback(0.0, 0.0, i)[1][0:2])[0]
              for i in (0.0, 0.1, 0.2, 10.0, -10.0)]
    assert counts == [0, 0, 1, 58, 8133]


class FirmwareStyleDecoder:
    """The firmware's side of the mapping, written from the brief: unwrap the rotor angle
    from the first sample by shortest steps, theta = rotor / 36, q = sign * theta - zero
    less the wind-up of a 2000 Nm/rad gearbox under the joint-side current i,
    36 * 0.0069 Nm/A * i / 2000 Nm/rad."""

    def __init__(self, sign, zero_offset):
        self.sign = sign
        self.zero = zero_offset
        self.turns = None
        self.last = None

    def feed(self, data):
        count, rpm, ma, _ = struct.unpack(">HhhH", data)
        if self.turns is None:
            self.turns = 0
        else:
            d = count - self.last
            if d > 4096:
                self.turns -= 1
            elif d < -4096:
                self.turns += 1
        self.last = count
        theta = (self.turns * 2 * math.pi + count * 2 * math.pi / 8192) / 36
        i = self.sign * ma / 1000.0
        q = self.sign * theta - self.zero - 36 * 0.0069 * i / 2000.0
        dq = self.sign * rpm * 2 * math.pi / 60 / 36
        return q, dq, i


@pytest.mark.parametrize("joint", range(12))
def test_mapping_round_trip_over_many_rotor_turns(joint):
    sign = robot.DIRECTION_SIGNS[joint]
    q0 = 0.3 - 0.05 * joint
    # The emulator's rule: theta_true(boot) * 36 inside [0, 2 pi) -> mount = sign*theta0 - q0.
    theta0 = (0.2 + 0.05 * joint) * 2 * math.pi / 36
    mount = sign * theta0 - q0
    m = c610.VirtualC610(robot.joint_esc_id(joint), sign, mount)
    dec = FirmwareStyleDecoder(sign, zero_offset=mount)
    n = 600
    for k in range(n):
        # Out 2 rad and back (about 11 rotor turns each way), 0.012 rad per sample.
        q = q0 + 2.0 * math.sin(math.pi * k / (n - 1))
        dq = 0.7 - 0.01 * k
        _, data = m.feedback(q, dq, 0.5 * sign)
        q_fw, dq_fw, i_fw = dec.feed(data)
        assert abs(q_fw - q) <= QUANTUM_RAD * 1.0001
        assert abs(dq_fw - dq) <= 2 * math.pi / 60 / 36 / 2 + 1e-12     # half an rpm
        assert i_fw == pytest.approx(0.5)
