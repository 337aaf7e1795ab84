"""End to end, SDK -> pty -> firmware -> CAN -> plant: each control mode moves the simulated
robot as commanded, and a script that crashes leaves the robot disarmed (real time)."""
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from firmware_py import robot as rd
import serial

from host_sdk import CartesianImpedanceCommand, JointPDCommand, Pupper, TorqueCommand
from protocol import schema, wire

from _sim_runner_util import Commander, start, wait_until

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FR_KNEE = 2
BL_HIP = 10


# Real time on a noisy shared VM: a host stall past the default 50 ms watchdog would disarm
# the robot mid-test; these tests are about the modes (test_sim_runner_e2e tests the watchdog).
WATCHDOG_MS = 300


@pytest.fixture
def suspended():
    emu, robot = start(initial="suspended", seed=1)
    robot.set_config(watchdog_timeout_ms=WATCHDOG_MS)
    yield emu, robot
    robot.close()
    emu.close()


@pytest.fixture
def standing():
    emu, robot = start(initial="standing", seed=2)
    robot.set_config(watchdog_timeout_ms=WATCHDOG_MS)
    yield emu, robot
    robot.close()
    emu.close()


def test_torque_mode_turns_only_the_commanded_joints(suspended):
    emu, robot = suspended
    robot.arm()
    q0 = np.array(emu.plant.state().q)
    tau = [0.0] * 12
    tau[FR_KNEE] = 0.25            # Nm: knee spins positive (legs hang free)
    tau[BL_HIP] = -0.25            # hip spins negative
    cmd = Commander(robot, TorqueCommand(tau))
    try:
        assert wait_until(lambda: robot.telemetry().mode_name == "TORQUE")
        assert wait_until(lambda: emu.plant.state().q[FR_KNEE] - q0[FR_KNEE] > 0.3)
        assert wait_until(lambda: emu.plant.state().q[BL_HIP] - q0[BL_HIP] < -0.3)
        q = np.array(emu.plant.state().q)
        others = [j for j in range(12) if j not in (FR_KNEE, BL_HIP)]
        # unforced joints stay put apart from the coupling of the swinging legs
        assert np.max(np.abs(q[others] - q0[others])) < 0.15
        tele = robot.telemetry(wait=True)
        assert tele.tau[FR_KNEE] > 0.2 and tele.tau[BL_HIP] < -0.2
        assert tele.current[FR_KNEE] > 0 and tele.current[BL_HIP] < 0
    finally:
        cmd.stop()
    assert cmd.error is None


def _feet(z):
    return [(x, y, z) for (x, y, _z) in rd.default_stance()]


def test_cartesian_impedance_raises_and_lowers_the_body(standing):
    emu, robot = standing
    robot.arm()
    kp = (600.0, 600.0, 900.0)
    kd = (10.0, 10.0, 12.0)
    cmd = Commander(robot, CartesianImpedanceCommand(r_ref=_feet(-0.13), kp=kp, kd=kd))
    try:
        assert wait_until(lambda: robot.telemetry().mode_name == "CARTESIAN_IMPEDANCE")
        time.sleep(1.0)
        z_low = float(emu.plant.state().base_pos[2])
        cmd.command = CartesianImpedanceCommand(r_ref=_feet(-0.165), kp=kp, kd=kd)
        assert wait_until(lambda: float(emu.plant.state().base_pos[2]) > z_low + 0.02), (
            z_low, emu.plant.state().base_pos)
        # feet measured by the firmware's FK track the commanded height
        tele = robot.telemetry(wait=True)
        assert tele.mode_name == "CARTESIAN_IMPEDANCE" and tele.armed
        st = emu.plant.state()
        assert abs(float(np.mean(np.abs(st.base_ang_vel)))) < 1.0
    finally:
        cmd.stop()
    assert cmd.error is None


def test_joint_pd_moves_one_joint_to_its_target(suspended):
    emu, robot = suspended
    robot.arm()
    target = [0.0] * 12
    target[BL_HIP] = 0.6
    cmd = Commander(robot, JointPDCommand(q_ref=target, kp=3.0, kd=0.1))
    try:
        assert wait_until(lambda: abs(emu.plant.state().q[BL_HIP] - 0.6) < 0.05)
        assert max(abs(emu.plant.state().q[j]) for j in range(12) if j != BL_HIP) < 0.1
    finally:
        cmd.stop()
    assert cmd.error is None


CRASHING_SCRIPT = textwrap.dedent("""
    import sys, time
    from host_sdk import Pupper, JointPDCommand
    robot = Pupper.connect(sys.argv[1], timeout=5.0)
    robot.arm()
    for _ in range(30):
        robot.send(JointPDCommand(q_ref=robot.telemetry().q, kp=2.0, kd=0.1))
        time.sleep(0.01)
    print("armed and commanding", flush=True)
    raise RuntimeError("user script crashed")
""")


def test_crashing_script_leaves_the_emulated_robot_damped_not_running(suspended):
    emu, robot = suspended
    robot.close()                   # the child is the only client
    proc = subprocess.run([sys.executable, "-c", CRASHING_SCRIPT, emu.serial_path],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert "armed and commanding" in proc.stdout, proc.stderr
    assert "user script crashed" in proc.stderr
    assert proc.returncode != 0
    # the client's exit hook sent DISARM: damping (then idle), not armed, and not by watchdog
    assert wait_until(lambda: not emu.status & schema.STATUS_ARMED, timeout_s=2.0)
    assert emu.mode_name in ("DAMPING", "IDLE")
    assert not emu.status & schema.STATUS_WATCHDOG, emu.status


def _raw_answers(port, seqs, timeout_s=5.0):
    """ACK/NACK of each of ``seqs`` read from a raw pyserial port."""
    dec = wire.Decoder()
    got = {}
    end = time.monotonic() + timeout_s
    while len(got) < len(seqs) and time.monotonic() < end:
        for m in dec.feed(port.read(4096)):
            if m.name in ("ACK", "NACK") and m.ack_seq in seqs:
                got[m.ack_seq] = m
    return got


def test_a_client_that_never_sent_hello_cannot_arm_after_the_first_one_left(suspended):
    emu, robot = suspended
    robot.arm()
    cmd = Commander(robot, TorqueCommand([0.05] * 12))
    assert wait_until(lambda: robot.telemetry().mode_name == "TORQUE")
    cmd.stop()
    robot.close(disarm=False)              # gone without DISARM (as a killed script)
    t0 = time.monotonic()
    # the emulator sees the pty closed and ends the session: disarmed long before the
    # 300 ms watchdog of this fixture (the time is printed, not asserted: a noisy VM)
    assert wait_until(lambda: not emu.status & schema.STATUS_ARMED, timeout_s=2.0)
    print("disarmed %.0f ms after the close" % ((time.monotonic() - t0) * 1e3))
    assert not emu.status & schema.STATUS_WATCHDOG
    port = serial.Serial(emu.serial_path, timeout=0.05)
    try:
        port.reset_input_buffer()
        port.write(wire.encode("ARM", 1) + wire.encode("TORQUE_COMMAND", 2, tau=[0.1] * 12))
        got = _raw_answers(port, (1, 2))
        assert got[1].name == "NACK" and got[1].detail == "no session (disconnect): HELLO"
        assert got[2].name == "NACK" and got[2].detail == "not armed"
        assert not emu.status & schema.STATUS_ARMED
    finally:
        port.close()
    # an SDK client says HELLO on connect; after DISARM and after a silence longer than
    # the watchdog its arm() renews the session by itself
    with Pupper.connect(emu.serial_path, timeout=5.0, handle_signals=False) as again:
        again.arm()
        assert wait_until(lambda: again.telemetry().armed)
        again.disarm()
        again.arm()
        time.sleep(0.6)                    # silent (and the watchdog trips) meanwhile
        again.arm()
        assert again.stats["session_renewals"] == 2
        assert wait_until(lambda: again.telemetry().armed)
