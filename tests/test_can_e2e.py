"""End to end over real protocols, three processes and the test: ``pupper sim serve --can
slcan`` (the 12 emulated C610s, each bus as SLCAN ptys), ``pupper firmware run --can
slcan:<can0>,<can1>`` (the firmware core as a Linux process, python-can's slcan interface
on the first port of each bus), python-can's slcan interface and cantools on the second
port of each bus (``tests/_can_sniffer.py``, decoding every frame with the DBC), and the
SDK over the firmware's pty.

The emulated robot's joint angles are read off the wire: the sniffer keeps the rotor angle
of every C610 feedback frame it decodes during the hold, and the test turns the target
pose into the rotor angle each motor must report there (``theta = sign * (q + mount)``,
``count = theta * 36 * 8192 / (2 pi) mod 8192``; the mount offsets are the emulator's for
the seed, which the firmware's config store also gets, as ``pupper calibrate`` would find
them), so the check does not go through the firmware. Fault injection reaches the running
emulator as ``sim serve --stop-feedback JOINT@S`` (S seconds after it started).

A scenario that fails on a stall of the machine is run once more, and only then: a stall
is a fault the firmware latched for all six joints of a bus within 3 ticks (FEEDBACK_LOST
or TURN_COUNT_LOST), which no motor of these scenarios produces (they silence at most joint
7, and its bus's other five keep talking). It is what the firmware rightly does when a
bus's feedback reaches it 8-10 ms late: over ptys the frames go through the kernel's tty
buffer worker, a normal-priority kernel thread, and on a loaded VM it (or the emulator)
is held up that long now and then while both processes run on time. The first attempt's
faults and both processes' stderr (lateness, missed ticks) are printed; any other failure,
or a second stall, fails the test.
"""
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest

from firmware_py import robot as desc
from host_sdk import CommandRejected, JointPDCommand, Pupper
from protocol import schema

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _sim_runner_util import Commander, wait_until  # noqa: E402

pytest.importorskip("cantools")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED = 3
COUNTS_PER_OUTPUT_RAD = 36 * 8192 / (2 * math.pi)
TOLERANCE_RAD = 0.02
STOP_FEEDBACK_AT_S = 12.0     # after sim serve started: the hold is on by then
FEEDBACK_LOST_CODE = [n for n, _ in schema.STATUS_BITS].index("FEEDBACK_LOST")
# the pose held: joints a little off where the suspended legs hang, inside the limits
TARGET = [0.1, 0.6, -1.2, -0.1, 0.6, -1.2, 0.1, 0.6, -1.2, -0.1, 0.6, -1.2]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _spawn(argv, stdin=None):
    return subprocess.Popen(argv, env=_env(), stdin=stdin, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, bufsize=1)


def _pupper(*args, stdin=None):
    return _spawn([sys.executable, "-m", "host_sdk.cli"] + list(args), stdin=stdin)


def _lines(proc):
    """A queue of ``proc``'s stdout lines, filled by a thread (None at EOF)."""
    q = queue.Queue()

    def pump():
        for line in proc.stdout:
            q.put(line)
        q.put(None)
    threading.Thread(target=pump, daemon=True).start()
    return q


def _readline(proc, timeout_s=60.0):
    if not hasattr(proc, "lines"):
        proc.lines = _lines(proc)
    try:
        line = proc.lines.get(timeout=timeout_s)
    except queue.Empty:
        raise AssertionError("no line from %r within %.0f s" % (proc.args, timeout_s))
    if line is None:
        raise AssertionError("%r ended: %s" % (proc.args, proc.stderr.read()[-3000:]))
    return line


def _stop(proc, sig=signal.SIGTERM, timeout_s=30.0):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return out, err


def mount_offsets(seed):
    """The emulated plant's mount offsets for ``seed`` (what homing would find)."""
    from sim_hil.plant import Plant
    with Plant(scene="flat", seed=seed, initial="suspended") as plant:
        return list(plant.mount_offsets)


class Wire:
    """The three processes (see the module docstring)."""

    def __init__(self, tmp_path, sim_options=()):
        self.procs = {}
        self.started = time.monotonic()
        self.sim = self.procs["sim"] = _pupper(
            "sim", "serve", "--can", "slcan", "--initial", "suspended", "--seed", str(SEED),
            *sim_options)
        first = _readline(self.sim)
        assert first.strip() == "serial: none", first
        self.ports = []
        for b in (0, 1):
            line = _readline(self.sim).split()
            assert line[0] == "can%d:" % b and len(line) == 3, line    # two ports per bus
            self.ports.append(line[1:])
        self.offsets = mount_offsets(SEED)
        from sim_hil.firmware_backends import config_bytes
        store = os.path.join(str(tmp_path), "firmware-config.bin")
        with open(store, "wb") as f:
            f.write(config_bytes(self.offsets))
        self.sniffer = self.procs["sniffer"] = _spawn(
            [sys.executable, os.path.join(ROOT, "tests", "_can_sniffer.py"),
             self.ports[0][1], self.ports[1][1]], stdin=subprocess.PIPE)
        assert "ready" in json.loads(_readline(self.sniffer))
        self.firmware = self.procs["firmware"] = _pupper(
            "firmware", "run", "--can", "slcan:%s,%s" % (self.ports[0][0], self.ports[1][0]),
            "--can-option", "sleep_after_open=0", "--store", store)
        line = _readline(self.firmware)
        assert line.startswith("serial: /dev/pts/"), line
        self.serial = line.split(": ", 1)[1].strip()
        self.stderr = {}

    def sniff(self, command):
        self.sniffer.stdin.write(command + "\n")
        self.sniffer.stdin.flush()

    def sniffer_report(self):
        self.sniff("report")
        report = json.loads(_readline(self.sniffer))
        self.stderr["sniffer"] = _stop(self.sniffer)[1]
        return report

    def close(self):
        for name in ("firmware", "sniffer", "sim"):
            proc = self.procs[name]
            if name not in self.stderr:
                self.stderr[name] = _stop(proc)[1]


@pytest.fixture
def make_wire(tmp_path):
    made = []

    def make(*sim_options):
        made.append(Wire(tmp_path, sim_options))
        return made[-1]
    yield make
    for w in made:
        w.close()
        sys.stderr.write("".join("--- %s stderr ---\n%s" % (k, v[-3000:])
                                 for k, v in w.stderr.items()))


def rotor_error_rad(count, joint, q_target, offsets):
    """Output-side angle between the rotor count a motor reported and the count it reports
    at ``q_target`` (shortest way round the rotor turn)."""
    sign = desc.DIRECTION_SIGNS[joint]
    expected = (sign * (q_target + offsets[joint]) * COUNTS_PER_OUTPUT_RAD) % 8192
    d = (count - expected + 4096) % 8192 - 4096
    return d / COUNTS_PER_OUTPUT_RAD


def test_rotor_error_golden():
    offsets = [0.0] * 12
    # joint 2 (sign +1): q = 0.01 rad -> 0.01 * 36 * 8192 / 2pi = 469.4 counts
    assert abs(rotor_error_rad(469.4, 2, 0.01, offsets)) < 1e-5
    assert abs(rotor_error_rad(469.4 + 100, 2, 0.01, offsets) - 100 / 46937.2) < 1e-4
    # wrapping: q = 0.2 rad is 9387.4 counts, i.e. 1195.4 in the second rotor turn
    assert abs(rotor_error_rad(1195.4, 2, 0.2, offsets)) < 1e-5
    # joint 0 (sign -1)
    assert desc.DIRECTION_SIGNS[0] == -1
    assert abs(rotor_error_rad((-469.4) % 8192, 0, 0.01, offsets)) < 1e-5


def _arm_and_hold(robot, target, kp=10.0, kd=0.3, ramp_s=0.5):
    """ARM, ramp to ``target`` over ``ramp_s``, then a ``Commander`` holding it. A refusal
    says which faults the firmware reported (a stall of this machine longer than the
    firmware's feedback rules allow shows up here as TURN_COUNT_LOST or FEEDBACK_LOST).

    The command watchdog (and the host-silence rule) gets 500 ms instead of 50: the SDK
    runs in this test process at normal priority on a loaded VM, and the watchdog is not
    what this test is about (tests/test_sim_runner_e2e.py covers it)."""
    try:
        robot.set_config(watchdog_timeout_ms=500)
        robot.arm()
        q0 = list(robot.telemetry(wait=True).q)
        n = int(ramp_s / 0.01)
        for k in range(1, n + 1):
            s = k / n
            robot.send(JointPDCommand(q_ref=[a + (b - a) * s for a, b in zip(q0, target)],
                                      kp=kp, kd=kd))
            time.sleep(0.01)
    except CommandRejected as e:
        raise AssertionError("%s; faults reported: %s" % (e, robot.faults)) from e
    return Commander(robot, JointPDCommand(q_ref=target, kp=kp, kd=kd))


FEEDBACK_FAULTS = ("FEEDBACK_LOST", "TURN_COUNT_LOST")


STALL_TICKS = 3    # a bus's six joints report 1 ms apart: their ages cross a limit together


def wire_stall(faults):
    """A description of the first fault that all six joints of a bus (or of both)
    latched, FEEDBACK_LOST or TURN_COUNT_LOST, within ``STALL_TICKS`` ticks (a stall of
    the bus's delivery: see the module doc), or None."""
    lost = [f for f in faults if f.get("fault") in FEEDBACK_FAULTS
            and f.get("joint") is not None and f.get("tick") is not None]
    for first in sorted(lost, key=lambda f: f["tick"]):
        near = [f for f in lost if f["fault"] == first["fault"]
                and 0 <= f["tick"] - first["tick"] < STALL_TICKS]
        joints = {f["joint"] for f in near}
        buses = [b for b in range(desc.NUM_BUSES)
                 if {j for j in range(12) if desc.joint_bus(j) == b} <= joints]
        if buses:
            gaps = sorted({round(f["value"] * 1e3, 1) for f in near if "value" in f})
            return ("%s on every joint of bus %s at firmware tick %d (gap %s ms)"
                    % (first["fault"], " and ".join(str(b) for b in buses), first["tick"],
                       gaps))
    return None


def test_wire_stall_is_a_whole_bus_within_a_few_ticks():
    one = [{"fault": "FEEDBACK_LOST", "joint": 7, "tick": 900, "value": 0.0101}]
    assert wire_stall(one) is None
    bus1 = [{"fault": "FEEDBACK_LOST", "joint": j, "tick": 50, "value": 0.011}
            for j in (6, 7, 8, 9, 10, 11)]
    assert "bus 1 at firmware tick 50" in wire_stall(bus1)
    assert wire_stall(bus1[:5] + one) is None              # joint 11 never lost
    split = bus1[:3] + [dict(f, tick=52) for f in bus1[3:]]
    assert "bus 1 at firmware tick 50" in wire_stall(split)   # within STALL_TICKS
    apart = bus1[:3] + [dict(f, tick=53) for f in bus1[3:]]
    assert wire_stall(apart) is None                          # not
    mixed = bus1[:3] + [dict(f, fault="TURN_COUNT_LOST") for f in bus1[3:]]
    assert wire_stall(mixed) is None
    turn = [{"fault": "TURN_COUNT_LOST", "joint": j, "tick": 11, "value": 0.0085}
            for j in range(12)]
    assert "TURN_COUNT_LOST on every joint of bus 0 and 1 at firmware tick 11" \
        in wire_stall(turn)


def run_once_more_on_a_stall(make_wire, scenario, sim_options=()):
    """``scenario(wire, seen)`` on a new wire; if it fails and the faults the firmware
    reported (``seen["robot"].faults``) are a ``wire_stall``, report it and run it once
    more on another new wire (module doc)."""
    seen = {}
    wire = make_wire(*sim_options)
    try:
        return scenario(wire, seen)
    except AssertionError as e:
        robot = seen.get("robot")
        stall = wire_stall(robot.faults) if robot is not None else None
        if stall is None:
            raise
        wire.close()
        sys.stderr.write("test_can_e2e: a stall of the machine, running the scenario once "
                         "more: %s\n  failure: %s\n%s" % (
                             stall, str(e)[:500],
                             "".join("--- %s stderr ---\n%s" % (k, v[-1500:])
                                     for k, v in wire.stderr.items() if k != "sniffer")))
    return scenario(make_wire(*sim_options), {})


def test_a_scenario_runs_once_more_only_on_a_stall(capsys):
    class FakeWire:
        def __init__(self):
            self.stderr = {"firmware": "fw summary", "sim": "sim summary"}
            self.closed = False

        def close(self):
            self.closed = True

    class FakeRobot:
        def __init__(self, faults):
            self.faults = faults
    stall = [{"fault": "FEEDBACK_LOST", "joint": j, "tick": 7, "value": 0.01}
             for j in range(6)]
    made = []

    def make_wire(*options):
        made.append(FakeWire())
        return made[-1]

    def failing(faults_per_attempt):
        def scenario(wire, seen):
            seen["robot"] = FakeRobot(faults_per_attempt[len(made) - 1])
            raise AssertionError("attempt %d" % len(made))
        return scenario
    # a stall, then a pass
    calls = []

    def stall_then_pass(wire, seen):
        calls.append(wire)
        if len(calls) == 1:
            seen["robot"] = FakeRobot(stall)
            raise AssertionError("armed no more")
        return "ok"
    assert run_once_more_on_a_stall(make_wire, stall_then_pass) == "ok"
    assert len(made) == 2 and made[0].closed
    err = capsys.readouterr().err
    assert "FEEDBACK_LOST on every joint of bus 0 at firmware tick 7" in err
    assert "armed no more" in err and "fw summary" in err and "sim summary" in err
    # any other failure is not retried
    made.clear()
    one = [{"fault": "FEEDBACK_LOST", "joint": 3, "tick": 7, "value": 0.01}]
    with pytest.raises(AssertionError, match="attempt 1"):
        run_once_more_on_a_stall(make_wire, failing([one, []]))
    assert len(made) == 1
    # a second stall fails
    made.clear()
    with pytest.raises(AssertionError, match="attempt 2"):
        run_once_more_on_a_stall(make_wire, failing([stall, stall]))
    assert len(made) == 2


def test_sdk_holds_a_pose_through_firmware_run_on_the_slcan_wire(make_wire):
    run_once_more_on_a_stall(make_wire, _hold_scenario)


def _hold_scenario(wire, seen):
    tele_q = []
    with Pupper.connect(wire.serial, timeout=5.0, handle_signals=False) as robot:
        seen["robot"] = robot
        assert robot.info.board == "linux-slcan"
        assert robot.info.schema_hash == schema.schema_hash()
        cmd = _arm_and_hold(robot, TARGET)
        try:
            time.sleep(0.7)                               # settle
            wire.sniff("mark hold")
            end = time.monotonic() + 2.0                  # the 2 s hold
            while time.monotonic() < end:
                t = robot.telemetry(wait=True)
                tele_q.append((t.mode_name, t.armed, list(t.q), list(t.faults)))
                time.sleep(0.05)
            wire.sniff("end")
        finally:
            cmd.stop()
        assert cmd.error is None, "%s; faults reported: %s" % (cmd.error, robot.faults)
        robot.disarm()
        assert wait_until(lambda: not robot.telemetry().armed
                          and robot.telemetry().mode_name in ("DAMPING", "IDLE"))
    report = wire.sniffer_report()
    # the firmware's own view: armed, JOINT_PD, no fault but CAN_LOSS, joints on target.
    # CAN_LOSS (more than 5 % of a bus's feedback missing over 200 ms; it does not disarm)
    # may latch: the emulated buses run at 96 % load, and this firmware's command frames
    # reach them with the jitter of two processes and a pty, so the lowest-priority
    # feedback frames are sometimes late or overwritten, as on a real bus
    assert len(tele_q) >= 20
    for mode, armed, q, faults in tele_q:
        assert mode == "JOINT_PD" and armed, (mode, faults)
        assert not set(faults) - {"LEG_SATURATED", "CAN_LOSS"}, faults
        assert max(abs(a - b) for a, b in zip(q, TARGET)) < TOLERANCE_RAD, q
    # the wire's view (python-can slcan + cantools in the third process)
    hold = report["windows"]["hold"]
    assert report["total"]["undecoded"] == 0
    for b in (0, 1):
        for name in ("C610_COMMAND_1_4", "C610_COMMAND_5_8"):
            assert hold["decoded"].get("%s@%d" % (name, b), 0) > 0, hold["decoded"]
        for esc in range(1, 7):
            assert hold["decoded"].get("C610_FEEDBACK_%d@%d" % (esc, b), 0) > 0, hold["decoded"]
    worst = 0.0
    for j in range(12):
        key = "%d,%d" % (desc.joint_bus(j), desc.joint_esc_id(j))
        counts = hold["rotor_angle"][key]
        assert counts, key
        for c in counts:
            worst = max(worst, abs(rotor_error_rad(c, j, TARGET[j], wire.offsets)))
    assert worst < TOLERANCE_RAD, worst
    # the commands on the wire are the firmware's: set-points within the current limit
    for key, values in hold["setpoints"].items():
        assert all(abs(v) <= 10000 for v in values.values()), (key, values)


def test_stopped_feedback_on_the_wire_latches_feedback_lost_naming_the_joint(make_wire):
    run_once_more_on_a_stall(make_wire, _stopped_feedback_scenario,
                             ("--stop-feedback", "7@%g" % STOP_FEEDBACK_AT_S))


def _stopped_feedback_scenario(wire, seen):
    with Pupper.connect(wire.serial, timeout=5.0, handle_signals=False) as robot:
        seen["robot"] = robot
        robot.set_config(damping_timeout_ms=300)
        cmd = _arm_and_hold(robot, TARGET, ramp_s=0.3)
        try:
            assert wait_until(lambda: robot.telemetry().mode_name == "JOINT_PD"), robot.faults
            assert time.monotonic() - wire.started < STOP_FEEDBACK_AT_S - 1.0, \
                "the start took too long: the fault was due before the hold began"
            assert not [f for f in robot.faults if f["fault"] == "FEEDBACK_LOST"]
            assert wait_until(lambda: any(f["fault"] == "FEEDBACK_LOST" for f in robot.faults),
                              STOP_FEEDBACK_AT_S + 20.0), robot.faults
            lost = [f for f in robot.faults if f["fault"] == "FEEDBACK_LOST"]
            assert lost[0]["joint"] == 7 and lost[0]["code"] == FEEDBACK_LOST_CODE, lost
            assert wait_until(lambda: robot.telemetry().mode_name == "IDLE")
            assert not robot.telemetry().armed
        finally:
            cmd.stop()
        with pytest.raises(CommandRejected, match="7"):
            robot.arm()
    # the sniffer may still be reading frames sent before the stop: a port keeps at most
    # 4 kB waiting for a slow reader and the kernel's tty buffers 68 kB more, about
    # 0.4 s of a bus's traffic, so a window from 1 s on holds only frames sent since
    wire.sniff("mark settle")
    time.sleep(1.0)
    wire.sniff("mark after")
    time.sleep(0.5)
    wire.sniff("end")
    report = wire.sniffer_report()
    after = report["windows"]["after"]["decoded"]
    # on the wire: joint 7 (bus 1, ESC 2) silent, its neighbours still talking
    assert desc.joint_bus(7) == 1 and desc.joint_esc_id(7) == 2
    assert after.get("C610_FEEDBACK_2@1", 0) == 0, after
    assert after.get("C610_FEEDBACK_1@1", 0) > 0 and after.get("C610_FEEDBACK_2@0", 0) > 0
