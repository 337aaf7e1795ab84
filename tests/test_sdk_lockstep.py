"""The SDK client on the lockstep ``sim`` transport: no reader thread, progress only when
the client waits, timeouts on simulated time, and the same seed giving the same bytes."""
import threading

import pytest

from host_sdk.client import Pupper
from host_sdk.commands import JointPDCommand
from host_sdk.errors import Timeout
from host_sdk.locomotion import open_session, run_trot
from protocol import schema

PORT = "sim:clock=lockstep,initial=standing"


def test_the_client_reads_in_the_calling_thread_and_the_emulator_waits_for_it():
    before = threading.active_count()
    with Pupper.connect(PORT, timeout=0.5) as robot:
        t = robot.transport
        assert t.lockstep and robot._reader is None
        assert threading.active_count() == before
        emu = t.emulator
        first = robot.telemetry()
        ticks = emu.ticks
        # Nothing runs behind the client's back: no time passes until it waits.
        assert robot.telemetry() is first and emu.ticks == ticks
        frame = robot.telemetry(wait=True)           # one read: one tick
        assert emu.ticks == ticks + 1 and frame.tick == first.tick + 1
        t.clock.sleep(0.010)                          # the clock runs the emulator
        assert emu.ticks == ticks + 11
        assert robot.telemetry().tick == frame.tick + 10
        frames = list(robot.stream(max_frames=5))
        assert [f.tick for f in frames] == list(range(frame.tick + 11, frame.tick + 16))


def test_timeouts_count_simulated_time_not_wall_time():
    with Pupper.connect(PORT, timeout=0.5) as robot:
        emu = robot.transport.emulator
        emu.faults.stop_host_stream()                # the firmware hears nothing more
        t0 = emu.sim_time_s
        with pytest.raises(Timeout, match="PING"):
            robot.ping(timeout=0.25)
        assert 0.25 <= emu.sim_time_s - t0 <= 0.252


def test_a_command_with_wait_returns_once_telemetry_confirms_it():
    with Pupper.connect(PORT, timeout=0.5) as robot:
        robot.arm()
        q = robot.telemetry().q
        seq = robot.send(JointPDCommand(q_ref=q, kp=5.0, kd=0.2), wait=True)
        assert robot.telemetry().last_cmd_seq == seq
        assert robot.telemetry().mode_name == "JOINT_PD"


def _trace(seed):
    with open_session("sim:seed=%d" % seed) as session:
        traj = run_trot(session, vx=0.4, seconds=0.5)
        return traj.q.tobytes() + traj.base_pos.tobytes(), traj.link


def test_same_seed_same_trace_through_the_client():
    a, link_a = _trace(2)
    b, link_b = _trace(2)
    assert a == b and link_a == link_b
    assert link_a["telemetry_dropped"] == 0 and link_a["crc_errors"] == 0
    c, _ = _trace(3)
    assert c != a


def test_lockstep_port_options_that_cannot_hold_are_refused_naming_them():
    from host_sdk.errors import ConnectionFailed
    with pytest.raises(ConnectionFailed, match="clock=lockstep.*link=pty"):
        Pupper.connect("sim:clock=lockstep,link=pty", handle_signals=False)
    with pytest.raises(ConnectionFailed, match="clock=.sometimes.*realtime/lockstep"):
        Pupper.connect("sim:clock=sometimes", handle_signals=False)
    with pytest.raises(ConnectionFailed, match="plant= keyword needs clock=lockstep"):
        Pupper.connect("sim", plant=object(), handle_signals=False)


def test_session_keeps_every_nack_and_the_firmware_refuses_unarmed_commands():
    with open_session("sim:initial=standing") as session:
        session.connect()
        q = session.telemetry().q
        session.send(JointPDCommand(q_ref=q, kp=5.0, kd=0.2))     # not armed yet
        session.wait(0.01)
        session.telemetry()
        assert session.nacks() == [{"code": schema.ERR_WRONG_STATE, "detail": "not armed"}]
        assert session.link_stats()["nacks"] == 1


def test_sim_port_options_are_appended_in_the_port_syntax():
    from host_sdk.locomotion.session import sim_port_with
    from sim_hil.sdk_port import parse_port
    cases = {"sim": "sim:seed=3,clock=lockstep",
             "sim:": "sim:seed=3,clock=lockstep",
             "sim:firmware=micropython": "sim:firmware=micropython,seed=3,clock=lockstep",
             "sim://": "sim://?seed=3,clock=lockstep",
             "sim://?can=virtual": "sim://?can=virtual,seed=3,clock=lockstep"}
    for port, want in cases.items():
        got = sim_port_with(port, firmware=None, seed=3, clock="lockstep")
        assert got == want
        assert parse_port(got)["seed"] == 3 and parse_port(got)["clock"] == "lockstep"
    assert sim_port_with("sim:seed=1") == "sim:seed=1"
