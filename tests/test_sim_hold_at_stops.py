""""Hold the pose you read" with the knees on their hard stops, end to end in lockstep
through the SDK client: the emulated knees rest a little past the -2.88 rad limit,
TELEMETRY reads that, and a JointPDCommand built from it is accepted (SDK and firmware
clamp to the limit)."""
from firmware_py import robot as robot_desc
from host_sdk import JointPDCommand, TorqueCommand
from protocol import schema, wire
from sim_hil.runner import Emulator
from sim_hil.sdk_port import lockstep_client

KNEES = (2, 5, 8, 11)


def test_hold_the_pose_read_with_the_knees_on_their_stops():
    emu = Emulator(link="queue", initial="lying", seed=0)
    with lockstep_client(emu) as robot:
        sleep = robot.transport.clock.sleep
        nacks = []
        robot.on_event(lambda ev: nacks.append(ev) if ev["type"] == "NACK" else None)
        robot.arm()
        tau = [0.0] * 12
        for j in KNEES:
            tau[j] = -0.4                  # fold the knees onto their stops
        for _ in range(40):
            robot.send(TorqueCommand(tau=tau))
            sleep(0.01)
        for _ in range(20):
            robot.send(TorqueCommand(tau=0.0))
            sleep(0.01)
        q = [float(x) for x in robot.telemetry().q]
        lo = robot_desc.Q_MIN_RAD
        past = [lo[j] - q[j] for j in KNEES]
        # on the stops: read past the limit, by less than the tolerance
        assert all(0.0 < d < robot_desc.Q_LIMIT_TOLERANCE_RAD for d in past), past
        hold = JointPDCommand(q_ref=q, kp=4.0, kd=0.1)
        assert [hold.q_ref[j] for j in KNEES] == [lo[j] for j in KNEES]
        for _ in range(30):
            last = robot.send(hold)
            sleep(0.01)
        t = robot.telemetry()
        assert not nacks, nacks                         # no NACK (commands get none)
        assert t.mode == schema.MODE_JOINT_PD and t.last_cmd_seq == last
        assert t.status & schema.STATUS_ARMED
        for j in range(12):
            assert abs(t.q[j] - q[j]) < 0.02, (j, t.q[j], q[j])
        # the firmware's own clamp: the telemetry values written as they are (no SDK)
        seq = 0x6000
        robot.transport.write(wire.encode("JOINT_PD_COMMAND", seq, q_ref=q, dq_ref=[0.0] * 12,
                                          kp=[4.0] * 12, kd=[0.1] * 12, tau_ff=[0.0] * 12))
        sleep(0.005)
        assert not nacks, nacks
        assert robot.telemetry().last_cmd_seq == seq
        assert [emu.firmware._p_q[j] for j in KNEES] == [
            emu.firmware.config.q_min[j] for j in KNEES]
