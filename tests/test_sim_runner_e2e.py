"""End to end through the emulator's pty with the SDK client, in real time: the firmware's
reactions to commands and to every injected fault."""
import os
import shutil
import time

import pytest

from host_sdk import CommandRejected, JointPDCommand, Pupper
from protocol import schema
from sim_hil.runner import standing_pose

from _sim_runner_util import Commander, hold_command, start, wait_until

FEEDBACK_LOST_CODE = [n for n, _ in schema.STATUS_BITS].index("FEEDBACK_LOST")


@pytest.fixture
def rig():
    emu, robot = start(initial="lying", seed=3)
    yield emu, robot
    robot.close()
    emu.close()


def _mode(robot):
    return robot.telemetry().mode_name


def test_handshake_arm_and_joint_pd_stand_the_robot(rig):
    emu, robot = rig
    assert robot.info.board == "sim-cpython"
    assert (robot.info.protocol_major, robot.info.protocol_minor) == (
        schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR)
    assert robot.info.schema_hash == schema.schema_hash()
    z_lying = float(emu.plant.state().base_pos[2])
    robot.arm()
    q0 = list(robot.telemetry().q)
    target = standing_pose()
    steps = 80
    for k in range(1, steps + 1):           # about 0.8 s of interpolation
        s = k / steps
        robot.send(JointPDCommand(q_ref=[a + (b - a) * s for a, b in zip(q0, target)],
                                  kp=6.0, kd=0.3))
        time.sleep(0.01)
    cmd = Commander(robot, hold_command())
    try:
        assert wait_until(lambda: float(emu.plant.state().base_pos[2]) > z_lying + 0.06)
        assert _mode(robot) == "JOINT_PD"
        assert wait_until(lambda: max(abs(a - b) for a, b in zip(
            robot.telemetry().q, target)) < 0.12)
        tele = robot.telemetry(wait=True)
        # LEG_SATURATED may come and go while the legs take the weight; nothing else
        assert tele.armed and not set(tele.faults) - {"LEG_SATURATED"}, tele.faults
        # firmware joint angles are the physical ones (calibrated store)
        q_phys = emu.plant.state().q
        assert max(abs(a - b) for a, b in zip(tele.q, q_phys)) < 0.02
    finally:
        cmd.stop()
    assert cmd.error is None


def test_watchdog_damps_then_idles_when_the_host_stops(rig):
    emu, robot = rig
    robot.set_config(damping_timeout_ms=300)
    robot.arm()
    cmd = Commander(robot, hold_command())
    assert wait_until(lambda: _mode(robot) == "JOINT_PD")
    cmd.stop()                                    # the script stops commanding
    assert wait_until(lambda: "WATCHDOG" in robot.telemetry().faults)
    tele = robot.telemetry()
    assert tele.mode_name in ("DAMPING", "IDLE") and not tele.armed
    assert wait_until(lambda: _mode(robot) == "IDLE")
    assert any(f["fault"] == "WATCHDOG" for f in robot.faults)

    def after_pd():
        names = [m for _, m, _ in emu.mode_changes]   # appended after the tick: may lag
        k = names.index("JOINT_PD")
        return names[k + 1:k + 3]
    assert wait_until(lambda: after_pd() == ["DAMPING", "IDLE"]), after_pd()


def test_stopped_command_stream_trips_the_watchdog(rig):
    emu, robot = rig
    robot.arm()
    cmd = Commander(robot, hold_command())
    try:
        assert wait_until(lambda: _mode(robot) == "JOINT_PD")
        emu.faults.stop_host_stream()             # the client keeps sending; nothing arrives
        assert wait_until(lambda: "WATCHDOG" in robot.telemetry().faults)
        assert robot.telemetry().mode_name in ("DAMPING", "IDLE")
        assert emu.link.to_firmware.bytes_blocked > 0
    finally:
        # stop commanding before the stream comes back; commands still in flight reach
        # the disarmed firmware and are refused "not armed", which arm() drops
        cmd.stop()
        emu.faults.resume_host_stream()
    robot.arm()                                   # re-arm clears the latch
    cmd = Commander(robot, hold_command())
    try:
        assert wait_until(lambda: _mode(robot) == "JOINT_PD"
                          and "WATCHDOG" not in robot.telemetry().faults)
    finally:
        cmd.stop()


def test_missing_motor_feedback_faults_naming_the_joint(rig):
    emu, robot = rig
    robot.set_config(damping_timeout_ms=300)
    robot.arm()
    cmd = Commander(robot, hold_command())
    try:
        assert wait_until(lambda: _mode(robot) == "JOINT_PD")
        emu.faults.stop_feedback(4)
        assert wait_until(lambda: any(f["fault"] == "FEEDBACK_LOST" for f in robot.faults))
        fault = [f for f in robot.faults if f["fault"] == "FEEDBACK_LOST"][0]
        assert fault["joint"] == 4 and fault["code"] == FEEDBACK_LOST_CODE
        assert wait_until(lambda: "FEEDBACK_LOST" in robot.telemetry().faults)
        assert wait_until(lambda: _mode(robot) == "IDLE")   # DAMPING, then IDLE
        names = [m for _, m, _ in emu.mode_changes]
        k = names.index("JOINT_PD")
        assert names[k + 1] == "DAMPING"
    finally:
        cmd.stop()
        emu.faults.clear()


def test_estop_latches_until_cleared_and_rearmed(rig):
    emu, robot = rig
    robot.arm()
    cmd = Commander(robot, hold_command())
    assert wait_until(lambda: _mode(robot) == "JOINT_PD")
    cmd.stop()
    robot.estop()
    assert wait_until(lambda: robot.telemetry().estop)
    tele = robot.telemetry(wait=True)
    assert not tele.armed and all(abs(t) < 1e-9 for t in tele.tau)
    with pytest.raises(CommandRejected):
        robot.arm()                               # latched: ARM refused until CLEAR_ESTOP
    with pytest.raises(CommandRejected):
        robot.send(hold_command(), wait=True)
    assert robot.telemetry(wait=True).estop
    robot.clear_estop()
    assert wait_until(lambda: not robot.telemetry().estop)
    robot.arm()
    robot.send(hold_command(), wait=True)
    assert wait_until(lambda: _mode(robot) == "JOINT_PD")


def test_bad_commands_are_nacked_and_the_previous_command_stays(rig):
    emu, robot = rig
    with pytest.raises(CommandRejected) as e:     # not armed yet
        robot.send(hold_command(), wait=True)
    assert e.value.code == schema.ERR_WRONG_STATE
    robot.arm()
    cmd = Commander(robot, hold_command())
    try:
        assert wait_until(lambda: _mode(robot) == "JOINT_PD")
        too_stiff = JointPDCommand(q_ref=standing_pose(), kp=[6.0] * 11 + [60.0], kd=0.3)
        with pytest.raises(CommandRejected) as e:
            robot.send(too_stiff, wait=True)
        assert e.value.code == schema.ERR_OUT_OF_RANGE
        assert "kp" in e.value.detail and "11" in e.value.detail
        tele = robot.telemetry(wait=True)
        assert tele.mode_name == "JOINT_PD" and tele.link["rx_rejected"] >= 2
    finally:
        cmd.stop()
    with pytest.raises(Exception):
        robot.set_config(current_limit_a=50.0)    # refused by the client or the firmware
    assert robot.get_config().current_limit_a <= 10.0


def test_link_error_counters_match_injected_corruption(rig):
    emu, robot = rig
    robot.arm()
    cmd = Commander(robot, hold_command(), period_s=0.005)
    try:
        assert wait_until(lambda: _mode(robot) == "JOINT_PD")
        fw0 = robot.telemetry(wait=True).link["rx_crc_errors"]
        host0 = robot.stats["crc_errors"]
        to_fw0 = emu.link.to_firmware.frames_corrupted
        to_host0 = emu.link.to_host.frames_corrupted
        emu.faults.corrupt_serial(0.003, direction="both", seed=9)
        assert wait_until(lambda: emu.link.to_firmware.frames_corrupted - to_fw0 >= 10
                          and emu.link.to_host.frames_corrupted - to_host0 >= 30)
        emu.faults.corrupt_serial(0.0)
    finally:
        cmd.stop()
    hit_fw = emu.link.to_firmware.frames_corrupted - to_fw0
    hit_host = emu.link.to_host.frames_corrupted - to_host0
    # the next telemetry frames are clean; the firmware's count is in them
    assert wait_until(lambda: robot.telemetry(wait=True).link["rx_crc_errors"] - fw0 == hit_fw)
    assert robot.stats["crc_errors"] - host0 == hit_host
    assert emu.link.counters.bytes_to_host_dropped == 0
    assert robot.stats["telemetry_dropped"] >= hit_host - 5   # lost frames show as seq gaps


def test_sim_port_runs_an_emulator_for_the_client():
    from sim_hil.sdk_port import running_emulators
    before = len(running_emulators())
    robot = Pupper.connect("sim://?seed=5&initial=standing", timeout=5.0,
                           handle_signals=False)
    try:
        assert robot.info.board == "sim-cpython"
        emus = running_emulators()
        assert len(emus) == before + 1
        emu = emus[-1]
        assert emu.running and os.path.exists(emu.serial_path)
        robot.arm()
        robot.send(hold_command(), wait=True)
        assert wait_until(lambda: _mode(robot) == "JOINT_PD")
    finally:
        robot.close()
    assert not emu.running and emu not in running_emulators()


@pytest.mark.skipif(shutil.which("micropython") is None, reason="micropython not installed")
@pytest.mark.parametrize("host_link", ["relay", "direct"])
def test_micropython_firmware_over_the_pty(host_link):
    from sim_hil.sdk_port import running_emulators
    robot = Pupper.connect("sim://?firmware=micropython&initial=standing&seed=1&host_link=%s"
                           % host_link, timeout=5.0, handle_signals=False)
    emu = running_emulators()[-1]
    try:
        assert robot.info.board == "sim-micropython"
        assert emu.host_link_direct == (host_link == "direct")
        robot.arm()
        cmd = Commander(robot, hold_command())
        try:
            assert wait_until(lambda: _mode(robot) == "JOINT_PD")
        finally:
            cmd.stop()
        assert wait_until(lambda: "WATCHDOG" in robot.telemetry().faults)
        relayed = emu.link.stats()["bytes_to_host"]
        assert (relayed == 0) == (host_link == "direct")   # direct: not through the emulator
    finally:
        robot.close()
    assert not emu.running


def test_sim_port_options_and_errors():
    from host_sdk.errors import ConnectionFailed
    from sim_hil.sdk_port import parse_port
    assert parse_port("sim") == {}
    assert parse_port("sim://?firmware=micropython&scene=dyno&seed=3") == {
        "firmware": "micropython", "scene": "dyno", "seed": 3}
    assert parse_port("sim:seed=7,initial=standing,calibrated=0") == {
        "seed": 7, "initial": "standing", "calibrated": False}
    with pytest.raises(ConnectionFailed, match="firmware='rust'"):
        Pupper.connect("sim://?firmware=rust", handle_signals=False)
    with pytest.raises(ConnectionFailed, match="unknown option 'speed'"):
        Pupper.connect("sim://?speed=3", handle_signals=False)
    with pytest.raises(ConnectionFailed, match="seed='x'"):
        parse_port("sim://?seed=x")


def test_sim_port_over_the_queue_link():
    from sim_hil.sdk_port import running_emulators
    with Pupper.connect("sim:link=queue,initial=standing", timeout=5.0,
                        handle_signals=False) as robot:
        emu = running_emulators()[-1]
        assert emu.link.kind == "queue" and emu.serial_path is None
        robot.arm()
        cmd = Commander(robot, hold_command())
        try:
            assert wait_until(lambda: _mode(robot) == "JOINT_PD")
        finally:
            cmd.stop()
    assert not emu.running
