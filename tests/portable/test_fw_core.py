"""End to end through the core: HELLO/ARM/commands in, currents on the fake buses and
TELEMETRY/ACK/NACK/FAULT out; the plant follows the modes."""
from _fw_fakes import Rig, stance_q, stance_r
from firmware_py import actuator, kinematics
from firmware_py.core import Core
from firmware_py.interfaces import FakeBus, FakeHost
from protocol import schema, wire


def test_joint_pd_moves_plant_to_target():
    r = Rig()
    r.start()
    target = [0.2 * ((j % 3) - 1) for j in range(12)]
    for _ in range(600):
        r.jpd(target, kp=3.0, kd=0.08)
        r.run(1)
    for j in range(12):
        assert abs(r.plant.q[j] - target[j]) < 0.01, (j, r.plant.q[j], target[j])
    t = r.telemetry()
    assert t.mode == schema.MODE_JOINT_PD and t.status == schema.STATUS_ARMED
    for j in range(12):
        assert abs(t.q[j] - r.plant.q[j]) < 1e-3
        assert abs(t.current[j] - r.plant.joint_current(j)) < 0.01


def test_cartesian_impedance_holds_feet_on_targets():
    q0 = stance_q()
    r = Rig(q0=[q + 0.05 for q in q0])
    r.start()
    r_ref = stance_r()
    for _ in range(600):
        r.cart(r_ref, kp=[400.0, 400.0, 600.0] * 4, kd=[8.0] * 12)
        r.run(1)
    for leg in range(4):
        b = 3 * leg
        p = kinematics.leg_fk(leg, r.plant.q[b], r.plant.q[b + 1], r.plant.q[b + 2])
        for k in range(3):
            assert abs(p[k] - r_ref[b + k]) < 2e-3, (leg, k, p, r_ref[b:b + 3])
    assert r.core.mode == schema.MODE_CARTESIAN_IMPEDANCE


def test_torque_mode_current_on_the_bus():
    r = Rig()
    r.start()
    tau = [0.3, -0.2, 0.5, 0.0, 0.1, -0.4, 0.25, 0.0, -0.15, 0.05, -0.05, 0.6]
    r.torque(tau)
    r.run(1)
    sp = r.sent_setpoints()
    dq = r.core.motors.dq
    for j in range(12):
        v = r.plant.signs[j] * actuator.current_for_torque(tau[j], dq[j]) * 1000.0
        want = int(v + 0.5) if v >= 0 else -int(0.5 - v)
        assert sp[j] == want, (j, sp[j], want)
    # four frames a tick: 0x200 and 0x1FF on each bus
    n0 = r.buses[0].sends
    r.run(1)
    assert r.buses[0].sends - n0 == 2


def test_full_session_messages():
    r = Rig()
    r.run(3)
    r.hello()
    ok, bad, msgs = r.arm()
    assert r.telemetry(msgs).status & schema.STATUS_ARMED
    seq = r.jpd([0.0] * 12)
    r.run(1)
    t = r.telemetry()
    assert t.last_cmd_seq == seq and t.mode == schema.MODE_JOINT_PD
    seq = r.send("ESTOP")
    r.run(1)
    msgs = r.out()
    names = [m.name for m in msgs]
    assert "ACK" in names and "FAULT" in names and "TELEMETRY" in names
    assert r.telemetry(msgs).mode == schema.MODE_IDLE


def test_clock_wrap_and_large_times():
    # now_us may wrap at 2**30 (MicroPython ticks_us) or be a large monotonic count
    for start in ((1 << 30) - 20000, 5 * 10 ** 12):
        r = Rig(damping_timeout_ms=30)
        r.now_us = start

        def tick():
            r.core.tick(r.now_us & 0x3FFFFFFF if start < (1 << 30) else r.now_us)
            r.plant.step(0.001)
            r.now_us += 1000

        for _ in range(3):
            tick()
        r.out()
        r.hello()
        r.arm()
        r.jpd([0.0] * 12)
        tick()
        for _ in range(49):
            tick()
        assert r.core.mode == schema.MODE_JOINT_PD and not r.core.status & ~1
        tick()
        assert r.core.status & schema.STATUS_WATCHDOG
        for _ in range(30):
            tick()
        assert r.core.mode == schema.MODE_IDLE


def test_deterministic_output():
    outs = []
    for k in range(2):
        r = Rig()
        r.run(3)
        r.hello()
        r.arm()
        for i in range(30):
            r.cart(stance_r())
            r.run(1)
        outs.append(r.host.take())
    assert outs[0] == outs[1] and len(outs[0]) > 1000


def test_core_without_imu_store_or_plant():
    buses = [FakeBus(), FakeBus()]
    host = FakeHost()
    core = Core(buses, host)
    for k in range(20):
        core.tick(k * 1000)
    msgs = wire.Decoder().feed(host.take())
    t = [m for m in msgs if m.name == "TELEMETRY"]
    assert len(t) == 20 and t[-1].quat == (1.0, 0.0, 0.0, 0.0)
    assert t[-1].status & schema.STATUS_FEEDBACK_LOST
    assert not t[-1].status & schema.STATUS_IMU_ERROR
    assert core.board == "unknown" and core.tick_count == 20 and core.errors == 0


def test_tick_us_max_reported():
    r = Rig()
    r.core.report_tick_us(123)
    r.core.report_tick_us(80)
    r.run(1)
    assert r.telemetry().tick_us_max == 123
    r.run(1)
    assert r.telemetry().tick_us_max == 0
    r.core.report_tick_us(10 ** 6)
    r.run(1)
    assert r.telemetry().tick_us_max == 65535


def test_hold_the_pose_you_read_with_the_knees_on_their_stops():
    # the plant lies with every knee a count and a half beyond its -2.88 rad stop; the
    # TELEMETRY q read back is sent as the JOINT_PD target: accepted, the knee targets
    # clamped to the limit, the others as read
    count = 2 * 3.141592653589793 / (8192 * 36)
    q0 = [0.0, 0.8, -2.88 - 1.5 * count] * 4
    r = Rig(q0=q0)
    r.start()
    r.run(1)
    q = list(r.telemetry().q)
    for leg in range(4):
        assert q[3 * leg + 2] < r.core.config.q_min[3 * leg + 2], q
    seq = r.jpd(q, kp=2.0)
    r.run(2)
    msgs = r.out()
    assert not r.named(msgs, "NACK"), msgs
    assert r.telemetry(msgs).last_cmd_seq == seq and r.core.mode == schema.MODE_JOINT_PD
    for j in range(12):
        if j % 3 == 2:
            assert r.core._p_q[j] == r.core.config.q_min[j]
        else:
            assert r.core._p_q[j] == q[j]
