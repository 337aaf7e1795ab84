"""The teleop loop on the lockstep emulator (firmware in the loop, deterministic): keys
typed through the terminal's decoder drive the robot forward and the dead-man rule stops
it; end of file stands it and ends; a firmware fault or a stopped command stream damps it
and shows on the status lines; CARTESIAN_IMPEDANCE drives too."""
import pytest

from host_sdk.locomotion import open_session
from host_sdk.teleop import ScriptedKeys, StatusLine, TeleopDriver, TeleopSettings
from host_sdk.teleop.control import InputSource

STAND_UP_S = 1.5       # GaitParams: stand_s 1.0 + settle_s 0.5
CYCLE_S = 0.4          # the trot's cycle (0.05 + 0.15 + 0.05 + 0.15)


def repeat(key, t0, t1, hz=30.0):
    """A held key: the terminal's auto-repeat, ``hz`` presses a second from t0 to t1."""
    n = int((t1 - t0) * hz)
    return [(t0 + i / hz, key) for i in range(n + 1)]


def drive(chunks, seconds, **kwargs):
    settings = TeleopSettings(deadman_s=0.5)
    with open_session("sim:seed=0") as session:
        src = kwargs.pop("source", None) or ScriptedKeys(settings, chunks, quit_at_end=False,
                                                         eof_at_s=kwargs.pop("eof_at_s", None))
        status = StatusLine(enabled=False)
        d = TeleopDriver(session, src, settings=settings, status=status, record=True,
                         max_seconds=seconds, **kwargs)
        summary = d.run()
    return d, summary


def at(trace, t):
    return min(trace, key=lambda r: abs(r["t_s"] - t))


def first(trace, pred, after=0.0):
    return next((r for r in trace if r["t_s"] >= after and pred(r)), None)


@pytest.fixture(scope="module")
def forward_run():
    # t, then w held for 2 s (from 0.1 to 0.6 m/s in five presses, then at the limit)
    last_key_s = 4.5
    chunks = [(2.0, b"t")] + repeat(b"w", 2.5, last_key_s)
    return drive(chunks, 8.0) + (last_key_s,)


def test_keys_drive_forward_then_deadman_ramps_to_zero_and_stands(forward_run):
    d, s, last_key_s = forward_run
    tr = d.trace
    assert at(tr, STAND_UP_S + 0.2)["phase"] == "stand"
    assert at(tr, 2.2)["phase"] == "trot"                   # t: trot (in place)
    assert max(r["command"][0] for r in tr) == pytest.approx(0.6)   # the planner's limit
    r = at(tr, last_key_s)
    assert r["command"][0] == pytest.approx(0.6) and not r["deadman"]
    assert r["truth"][0] > 0.3                                # moving forward
    assert s["distance"]["source"] == "ground truth"
    assert s["distance"]["forward_m"] > 0.5
    assert abs(s["distance"]["lateral_m"]) < 0.25 * s["distance"]["forward_m"]
    # dead-man: no key for 0.5 s -> target zero; 0.6 m/s at 1 m/s^2 -> zero 0.6 s later
    # (trace rows are stamped at the end of their period: a tick or two of slack)
    trip = first(tr, lambda r: r["deadman"], after=last_key_s)
    assert trip["t_s"] == pytest.approx(last_key_s + 0.5, abs=0.03)
    stopped = first(tr, lambda r: r["command"] == (0.0, 0.0, 0.0), after=last_key_s)
    assert stopped["t_s"] == pytest.approx(last_key_s + 0.5 + 0.6, abs=0.03)
    # then one gait cycle for the feet to come home, and the stand at an all-feet-down tick
    stand = first(tr, lambda r: r["phase"] == "stand", after=last_key_s)
    assert stopped["t_s"] + CYCLE_S <= stand["t_s"] <= stopped["t_s"] + CYCLE_S + 0.21
    end = tr[-1]
    assert end["phase"] == "stand" and abs(end["truth"][0]) < 0.05
    assert end["mode"] == "JOINT_PD" and end["status"] & 1     # armed, standing
    assert s["phase"] == "stand" and s["fault"] is None and s["deadman"]
    # standing still: the pose no longer changes
    p0, p1 = at(tr, stand["t_s"] + 0.5)["pose"], end["pose"]
    assert abs(p1[0] - p0[0]) < 0.01 and abs(p1[1] - p0[1]) < 0.01


def test_measured_velocity_follows_the_ground_truth(forward_run):
    d, _, last_key_s = forward_run
    r = at(d.trace, last_key_s)
    # leg odometry (what a real robot knows) agrees with the emulator's truth on the sign
    # and roughly on the size while trotting straight
    assert r["measured"][0] > 0.3 and abs(r["measured"][0] - r["truth"][0]) < 0.15


def test_status_lines_show_command_measurement_mode_faults_and_link(forward_run):
    d, _, _ = forward_run
    lines = d.status_lines()
    assert all(len(line) <= 80 for line in lines)          # fits an SSH terminal
    assert lines[0].startswith("stand (trot on)") and "cmd vx=+0.00" in lines[0]
    assert "h=0.140" in lines[0]
    assert lines[1].startswith("measured vx=") and "truth vx=" in lines[1]
    assert lines[2].startswith("firmware JOINT_PD armed  faults:")
    assert lines[3].startswith("link: ") and "0 CRC errors" in lines[3]
    assert "gaps 0 host / 0 firmware, last 0 ms ago" in lines[3]
    assert lines[4].startswith("input keys (scripted): last ") and "dead-man" in lines[4]


def test_end_of_file_while_walking_stops_stands_and_ends():
    chunks = [(2.0, b"t")] + repeat(b"\x1b[A", 2.2, 3.5)        # arrow up = w
    d, s = drive(chunks, 10.0, eof_at_s=3.5)
    tr = d.trace
    assert max(r["command"][0] for r in tr) == pytest.approx(0.6)
    lost = first(tr, lambda r: r["deadman"], after=3.0)
    assert lost["t_s"] == pytest.approx(3.5, abs=0.03)          # at once, not after 0.5 s
    stand = first(tr, lambda r: r["phase"] == "stand", after=3.5)
    assert stand is not None and stand["t_s"] < 3.5 + 0.6 + CYCLE_S + 0.25
    # it ends lost_exit_s (1 s) after standing, still standing (the caller disarms)
    assert s["seconds"] == pytest.approx(stand["t_s"] + 1.0, abs=0.03)
    assert s["input_lost"] and "end of file" in s["input_lost"]
    assert s["phase"] == "stand" and s["firmware_mode"] == "JOINT_PD"
    assert s["distance"]["forward_m"] > 0.2


class FaultAt(InputSource):
    """An input source plus faults injected into the emulator: ``inject`` at ``t_s``, or
    a list of (t_s, inject)."""

    name = "keys+fault"

    def __init__(self, keys, t_s, inject=None):
        self.keys = keys
        self.pending = sorted(t_s, key=lambda e: e[0]) if inject is None else [(t_s, inject)]

    def poll(self, now_s):
        while self.pending and now_s >= self.pending[0][0]:
            self.pending.pop(0)[1]()
        return self.keys.poll(now_s)


def run_with_fault(inject_name):
    settings = TeleopSettings()
    with open_session("sim:seed=0") as session:
        faults = session.emulator.faults
        inject = {"feedback": lambda: faults.stop_feedback(4),
                  "stream": faults.stop_host_stream}[inject_name]
        disarms = []
        disarm = session.disarm
        session.disarm = lambda: (disarms.append(session.time_s), disarm())
        keys = ScriptedKeys(settings, [(2.0, b"t")] + repeat(b"w", 2.1, 6.0), quit_at_end=False)
        d = TeleopDriver(session, FaultAt(keys, 3.0, inject), settings=settings,
                         status=StatusLine(enabled=False), record=True, max_seconds=4.5)
        s = d.run()
        sent_after = session.client.stats["frames_tx"]
        session.wait(0.2)
        final = session.telemetry()
        assert session.client.stats["frames_tx"] == sent_after        # nothing sent once faulted
        assert not final.status & 1                  # disarmed (ARMED bit clear)
        assert len(disarms) == 1                     # DISARM sent, once, at the fault
        fault_row = first(d.trace, lambda r: r["phase"] == "fault")
        assert abs(disarms[0] - fault_row["t_s"]) < 0.02
    return d, s, final.mode


def test_feedback_fault_damps_the_robot_and_shows_on_screen():
    d, s, final_mode = run_with_fault("feedback")
    tr = d.trace
    fault = first(tr, lambda r: r["phase"] == "fault")
    assert 3.0 <= fault["t_s"] <= 3.1
    assert all(r["command"] == (0.0, 0.0, 0.0) for r in tr if r["t_s"] > fault["t_s"])
    assert "FEEDBACK_LOST" in s["fault"] and s["phase"] == "fault"
    lines = d.status_lines()
    assert lines[0].startswith("FAULT") and "FEEDBACK_LOST" in lines[2]
    assert lines[-2].startswith("FAULT: firmware left the control mode")
    assert "FEEDBACK_LOST" in lines[-2] and "damped" in lines[-1]
    assert final_mode in ("DAMPING", "IDLE")
    assert any("FAULT" in e and "DISARM" in e for _, e in s["events"])


def test_stopped_command_stream_is_a_watchdog_fault_and_the_robot_stays_damped():
    d, s, final_mode = run_with_fault("stream")
    assert "WATCHDOG" in s["fault"] and final_mode in ("DAMPING", "IDLE")
    fault = first(d.trace, lambda r: r["phase"] == "fault")
    assert 3.0 < fault["t_s"] < 3.2               # the 50 ms firmware watchdog


def test_cartesian_mode_drives_forward_and_sideways():
    # w held (its repeats keep the input alive), four presses of a in between
    chunks = [(2.0, b"t")] + repeat(b"w", 2.1, 4.0) + repeat(b"a", 2.11, 2.21)
    d, s = drive(chunks, 4.0, mode="cartesian")
    assert d.mode == "cartesian" and s["mode"] == "cartesian"
    assert s["firmware_mode"] == "CARTESIAN_IMPEDANCE" and s["fault"] is None
    assert s["max_command"]["vx"] == pytest.approx(0.6)
    assert s["max_command"]["vy"] == pytest.approx(0.4)        # 4 presses of 0.1
    assert s["distance"]["forward_m"] > 0.05 and s["distance"]["lateral_m"] > 0.03


def test_activate_after_a_fault_stands_up_again_and_deactivate_disarms():
    """The gamepad's L1 as intents: activate, trot, a watchdog fault (command stream
    stopped, then restored), activate again (arms, stands up), deactivate (disarmed)."""
    from host_sdk.teleop.control import (ACTIVATE_TOGGLE, TROT_TOGGLE, VELOCITY_SET,
                                         ScriptedInput)
    script = [(0.0, ACTIVATE_TOGGLE, None), (2.0, TROT_TOGGLE, None)]
    script += [(2.0 + 0.1 * i, VELOCITY_SET, (0.3, 0.0, 0.0)) for i in range(10)]
    script += [(4.0, ACTIVATE_TOGGLE, None), (6.5, ACTIVATE_TOGGLE, None),
               (7.0, TROT_TOGGLE, None)]
    settings = TeleopSettings()
    with open_session("sim:seed=0") as session:
        faults = session.emulator.faults
        src = FaultAt(ScriptedInput(script), [(2.5, faults.stop_host_stream),
                                              (3.5, faults.resume_host_stream)])
        d = TeleopDriver(session, src, settings=settings, start_active=False,
                         status=StatusLine(enabled=False), record=True)
        s = d.run()
    tr = d.trace
    assert at(tr, 2.3)["phase"] == "trot"
    assert at(tr, 3.0)["phase"] == "fault" and "WATCHDOG" in str(s["events"])
    assert at(tr, 3.9)["phase"] == "fault"                      # stays damped until asked
    restand = first(tr, lambda r: r["phase"] == "stand", after=4.0)
    assert restand["t_s"] == pytest.approx(4.0 + 1.5, abs=0.05)
    assert restand["mode"] == "JOINT_PD" and restand["status"] & 1
    assert at(tr, 6.4)["phase"] == "stand"
    off = at(tr, 6.8)
    assert off["phase"] == "inactive" and not off["status"] & 1 and off["mode"] == "DAMPING"
    assert s["phase"] == "inactive" and s["fault"] is None
    texts = [e for _, e in s["events"]]
    assert texts.count("arming and standing up") == 2 and "deactivated: disarmed (damped)" \
        in texts
