"""The Plant API end to end through its CAN buses, with a small firmware-style controller
written here (decode feedback, joint PD in current units, encode 0x200/0x1FF frames)."""
import math
import struct

import numpy as np
import pytest

from firmware_py import robot
from sim_hil import canbus, m2006, physics
from sim_hil.errors import SimError
from sim_hil.plant import Plant

QUANTUM_RAD = 2 * math.pi / 8192 / 36


class MiniFirmware:
    """Just enough firmware: the brief's mapping (q less the wind-up of a 2000 Nm/rad
    gearbox, 36 * 0.0069 Nm/A * i / 2000 Nm/rad), a joint PD, C610 command frames."""

    def __init__(self, plant, zero_offsets, joints=range(12)):
        self.plant = plant
        self.zero = list(zero_offsets)
        self.joints = list(joints)
        self.turns = [None] * 12
        self.last = [0] * 12
        self.q = [0.0] * 12
        self.dq = [0.0] * 12
        self.i_meas = [0.0] * 12
        self.frames = []          # (step, bus, can_id, data) of every frame received

    def read(self, step=0):
        for b, bus in enumerate(self.plant.firmware_buses):
            while True:
                f = bus.recv()
                if f is None:
                    break
                can_id, data = f
                self.frames.append((step, b, can_id, data))
                j = 6 * b + (can_id - 0x200) - 1
                count, rpm, ma, _ = struct.unpack(">HhhH", data)
                if self.turns[j] is None:
                    self.turns[j] = 0
                else:
                    d = count - self.last[j]
                    self.turns[j] += -1 if d > 4096 else (1 if d < -4096 else 0)
                self.last[j] = count
                s = robot.DIRECTION_SIGNS[j]
                theta = (self.turns[j] * 2 * math.pi + count * 2 * math.pi / 8192) / 36
                self.i_meas[j] = s * ma / 1000.0
                self.q[j] = s * theta - self.zero[j] - 36 * 0.0069 * self.i_meas[j] / 2000.0
                self.dq[j] = s * rpm * 2 * math.pi / 60 / 36

    @property
    def ready(self):
        return all(self.turns[j] is not None for j in self.joints)

    def send(self, i_joint):
        for b, bus in enumerate(self.plant.firmware_buses):
            ma = [0] * 8
            for e in range(6):
                j = 6 * b + e
                v = int(round(robot.DIRECTION_SIGNS[j] * i_joint[j] * 1000))
                ma[e] = max(-10000, min(10000, v))
            assert bus.send(0x200, struct.pack(">hhhh", *ma[0:4]))
            assert bus.send(0x1FF, struct.pack(">hhhh", *ma[4:8]))


def stand(plant, seconds=1.0, kp=14.0, kd=1.0, record=None):
    """Hold the default stance with a joint PD (A/rad, A s/rad) through the CAN buses."""
    fw = MiniFirmware(plant, plant.mount_offsets)
    q_des = np.array(physics.standing_joints_rad())
    for k in range(int(round(seconds * 1000))):
        fw.read(k)
        if fw.ready:
            i = kp * (q_des - np.array(fw.q)) - kd * np.array(fw.dq)
        else:
            i = np.zeros(12)
        fw.send(i)
        plant.step()
        if record is not None:
            record.append(plant.state())
    return fw


def test_bad_arguments_name_the_field():
    with pytest.raises(SimError, match="scene"):
        Plant(scene="moon")
    with pytest.raises(SimError, match="initial"):
        Plant(initial="flying")
    with pytest.raises(SimError, match="can"):
        Plant(can="socketcan")
    with pytest.raises(SimError, match="seed"):
        Plant(seed="x")
    p = Plant()
    with pytest.raises(SimError, match="joint"):
        p.faults.stop_feedback(12)
    with pytest.raises(SimError, match="dyno"):
        p.set_load_speed(1.0)
    p.close()
    with pytest.raises(SimError, match="closed"):
        p.step()


@pytest.mark.parametrize("initial", ["lying", "standing"])
def test_boot_mapping_firmware_q_equals_physical_q(initial):
    p = Plant(initial=initial, seed=11)
    q_phys = p.state().q.copy()
    for j, c in enumerate(p._c610s):
        rotor = c.theta_true(q_phys[j]) * 36
        assert 0.0 <= rotor < 2 * math.pi            # the firmware's turn count starts right
    fw = MiniFirmware(p, p.mount_offsets)
    p.step()
    fw.read()
    assert fw.ready
    for j in range(12):
        assert abs(fw.q[j] - q_phys[j]) <= QUANTUM_RAD * 1.0001
    p.close()


def test_standing_pose_holds_for_one_second_under_joint_pd():
    p = Plant(initial="standing", seed=2)
    states = []
    stand(p, 1.0, record=states)
    z = np.array([s.base_pos[2] for s in states])
    height = robot.DEFAULT_BODY_HEIGHT_M + robot.FOOT_RADIUS_M     # body 0.14 m over feet
    print("standing under joint PD: body height min %.4f, final %.4f m (nominal %.3f)"
          % (z.min(), z[-1], height))
    assert z.min() > height - 0.015          # a 14 A/rad joint PD sags by about 1 cm
    assert abs(z[-1] - height) < 0.015
    assert abs(z[-1] - z[-200]) < 1e-3        # and has settled: the pose holds
    st = states[-1]
    w, x, y, zq = st.base_quat
    tilt = 2 * math.asin(min(1.0, math.hypot(x, y)))
    assert tilt < 0.05
    assert np.abs(st.base_lin_vel).max() < 0.01
    assert np.abs(st.q - np.array(physics.standing_joints_rad())).max() < 0.15
    # Currents, torques and power are reported and consistent with the model.
    assert np.abs(st.motor_current_a).max() > 0.3
    assert np.allclose(st.joint_current_a, np.array(robot.DIRECTION_SIGNS) * st.motor_current_a)
    assert st.electrical_power_total_w == pytest.approx(sum(st.electrical_power_w))
    assert st.electrical_power_total_w > 0.0
    stats = p.can_stats()
    for s in stats:
        print("bus %d: %d frames, load %.1f %% (peak ms %.1f %%), late %d"
              % (s["bus"], s["frames"], 100 * s["load"], 100 * s["peak_window_load"],
                 s["late_frames"]))
        assert s["frames"] == 8 * 1000
        assert s["load"] > 0.90
        assert s["tx_rejected"] == 0
    p.close()


def test_command_takes_effect_at_its_arrival_time():
    p = Plant(scene="dyno")
    bus = p.firmware_buses[0]
    data = struct.pack(">hhhh", 5000, 0, 0, 0)
    bus.send(0x200, data)
    p.step()
    # 0x200 wins arbitration over the feedback frame 0x201; it lands after its own length.
    arrive_us = canbus.frame_bits(0x200, data)
    tau = m2006.CURRENT_LOOP_TAU_S
    expect = 5.0 * (1 - math.exp(-(1000 - arrive_us) * 1e-6 / tau))
    assert p.state().motor_current_a[0] == pytest.approx(expect, rel=1e-9)
    assert p.state().current_setpoint_a[0] == 5.0
    fb = bus.recv()
    assert fb[0] == 0x201 and bus.recv() is None
    p.close()


def test_dyno_through_can_peak_torque_and_mapping_over_many_turns():
    p = Plant(scene="dyno", seed=4)
    sign = robot.DIRECTION_SIGNS[0]
    fw = MiniFirmware(p, p.mount_offsets, joints=[0])
    p.set_load_speed(1.0)
    for k in range(600):
        fw.read(k)
        i = [0.0] * 12
        i[0] = sign * 10.0                 # joint-side current that is +10 A at the motor
        fw.send(i)
        p.step()
    assert p.dyno_torque_nm() == pytest.approx(1.8, abs=0.05)
    st = p.state()
    assert st.dyno_torque_nm == pytest.approx(1.8, abs=0.05)
    # At constant speed the actuator's output torque equals what the load measures.
    assert st.joint_torque_nm[0] == pytest.approx(sign * st.dyno_torque_nm, abs=1e-3)
    assert st.motor_current_a[0] == pytest.approx(10.0)
    assert st.electrical_power_w[0] == pytest.approx(
        float(m2006.electrical_power_w(10.0, st.shaft_speed_rad_s)), rel=1e-6)
    # Spin freely at 3 A for 2 s (tens of rotor turns): firmware q tracks the physical q.
    p.set_load_free()
    worst = 0.0
    i = [0.0] * 12
    i[0] = sign * 3.0
    for k in range(2000):
        fw.send(i)
        q_before = p.state().q[0]          # feedback of this step is sampled from here
        p.step()
        fw.read(k)
        worst = max(worst, abs(fw.q[0] - q_before))
    st = p.state()
    assert abs(st.shaft_angle_rad) > 2 * math.pi            # many output turns
    assert st.q[0] == pytest.approx(sign * st.shaft_angle_rad)
    assert worst <= QUANTUM_RAD * 1.0001 + 1e-7     # (+ the mA rounding of the wind-up)
    p.close()


def test_faults_stop_feedback_stuck_encoder_and_drops():
    p = Plant(initial="lying", seed=1)
    fw = MiniFirmware(p, p.mount_offsets)
    p.faults.stop_feedback(4)                 # FL hip: bus 0, ESC 5 -> 0x205
    p.faults.stick_encoder(7)                 # BR hip: bus 1, ESC 2 -> 0x202
    for k in range(50):
        fw.read(k)
        p.step()
    ids0 = {f[2] for f in fw.frames if f[1] == 0 and f[0] > 0}
    assert 0x205 not in ids0 and len(ids0) == 5
    stuck = [f[3] for f in fw.frames if f[1] == 1 and f[2] == 0x202]
    assert len({d[0:2] for d in stuck}) == 1 and all(d[2:4] == b"\x00\x00" for d in stuck)
    assert "feedback stopped: joint 4" in p.faults.active()
    p.faults.clear()
    p.faults.set_can_drop_rate(0.5, bus=1)
    fw.frames.clear()
    for k in range(200):
        fw.read(k)
        p.step()
    n0 = sum(1 for f in fw.frames if f[1] == 0)
    n1 = sum(1 for f in fw.frames if f[1] == 1)
    assert n0 == 5 + 6 * 199                  # first read: the last faulted step's frames
    assert 0.35 * 1200 < n1 < 0.65 * 1200
    assert p.can_stats()[1]["dropped_frames"] > 0 and p.can_stats()[0]["dropped_frames"] == 0
    p.faults.clear()
    assert p.faults.active() == []
    p.close()


def test_extra_traffic_makes_frames_late_and_overwritten():
    p = Plant(initial="lying")
    bus = p.firmware_buses[0]
    for k in range(100):
        while bus.recv():
            pass
        for extra in range(4):                # four more zero frames per ms on bus 0
            bus.send(0x100 + extra, bytes(8))
        bus.send(0x200, bytes(8))
        bus.send(0x1FF, bytes(8))
        p.step()
    s = p.can_stats()[0]
    assert s["peak_window_load"] == pytest.approx(1.0)
    assert s["overwritten_frames"] > 0        # the highest feedback IDs starve
    assert p.unknown_frames == 400
    p.close()


def trace(can, seed, steps=300):
    p = Plant(can=can, seed=seed, initial="standing", imu_noise=True)
    fw = MiniFirmware(p, p.mount_offsets)
    q_des = np.array(physics.standing_joints_rad())
    out = []
    imu = [0.0] * 6
    for k in range(steps):
        fw.read(k)
        i = 14.0 * (q_des - np.array(fw.q)) - 1.0 * np.array(fw.dq) if fw.ready else np.zeros(12)
        fw.send(i)
        p.step()
        p.imu.read(imu)
        st = p.state()
        out.append((tuple(st.q), tuple(st.base_pos), tuple(imu)))
    frames = list(fw.frames)
    offsets = list(p.mount_offsets)
    p.close()
    return out, frames, offsets


def test_determinism_same_seed_same_trace():
    a, fa, oa = trace("direct", 7)
    b, fb, ob = trace("direct", 7)
    c, _, oc = trace("direct", 8)
    assert a == b and fa == fb and oa == ob
    assert oa != oc and a != c


def test_python_can_transport_carries_the_same_frames_as_direct():
    a, fa, _ = trace("direct", 3, steps=200)
    b, fb, _ = trace("virtual", 3, steps=200)
    assert len(fa) == 12 * 199                # read before each step: the last step unread
    assert fa == fb
    assert a == b
