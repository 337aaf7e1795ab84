""""Hold the pose you read" with the knees on their hard stops, end to end in lockstep:
the emulated knees rest a little past the -2.88 rad limit, TELEMETRY reads that, and a
JointPDCommand built from it is accepted (SDK and firmware clamp to the limit)."""
from firmware_py import robot
from host_sdk import JointPDCommand
from protocol import schema
from sim_hil.runner import Emulator

KNEES = (2, 5, 8, 11)


def test_hold_the_pose_read_with_the_knees_on_their_stops():
    emu = Emulator(link="queue", initial="lying", seed=0)
    try:
        host = emu.host
        host.hello()
        emu.run_for(0.01)
        seq = host.send("ARM")
        emu.run_for(0.01)
        assert host.result(seq)[0] == "ACK"
        tau = [0.0] * 12
        for j in KNEES:
            tau[j] = -0.4                  # fold the knees onto their stops
        for _ in range(40):
            host.send("TORQUE_COMMAND", tau=tau)
            emu.run_for(0.01)
        for _ in range(20):
            host.send("TORQUE_COMMAND", tau=[0.0] * 12)
            emu.run_for(0.01)
        q = list(host.telemetry.q)
        lo = robot.Q_MIN_RAD
        past = [lo[j] - q[j] for j in KNEES]
        # on the stops: read past the limit, by less than the tolerance
        assert all(0.0 < d < robot.Q_LIMIT_TOLERANCE_RAD for d in past), past
        hold = JointPDCommand(q_ref=q, kp=4.0, kd=0.1)
        assert [hold.q_ref[j] for j in KNEES] == [lo[j] for j in KNEES]
        name, fields = hold.to_wire()
        for _ in range(30):
            last = host.send(name, **fields)
            emu.run_for(0.01)
        assert host.result(last) is None                # no NACK (commands get none)
        t = host.telemetry
        assert t.mode == schema.MODE_JOINT_PD and t.last_cmd_seq == last
        assert t.status & schema.STATUS_ARMED
        for j in range(12):
            assert abs(t.q[j] - q[j]) < 0.02, (j, t.q[j], q[j])
        # the firmware's own clamp: the telemetry values sent as they are (no SDK)
        seq = host.joint_pd(q, 4.0, 0.1)
        emu.run_for(0.005)
        assert host.result(seq) is None and not host.nacks, host.nacks
        assert host.telemetry.last_cmd_seq == seq
        assert [emu.firmware._p_q[j] for j in KNEES] == [
            emu.firmware.config.q_min[j] for j in KNEES]
    finally:
        emu.close()
