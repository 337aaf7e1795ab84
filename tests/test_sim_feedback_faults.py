"""Feedback-integrity faults in the emulator (lockstep): the turn count across feedback gaps
and dropped CAN frames, the stuck encoder, CAN loss accounting.

The host is the SDK client on the lockstep transport (``sim_hil.sdk_port.lockstep_client``).
The turn-count check runs every tick: before each firmware tick it reads the feedback
frames waiting in the firmware's CAN receive queues (what that tick decodes) and, from
the plant's true joint angle at the instant those frames were sampled, the angle each
frame stands for (the unwrapping of its count nearest the true rotor position). The
TELEMETRY of that tick (every tick: decimation 1) must then give that angle within
0.01 rad on every joint whenever the firmware is armed, and a joint whose angle is ever
off must have been reported lost (FAULT TURN_COUNT_LOST naming it). The same scenarios
run with the firmware under the MicroPython unix port.
"""
import math
import random
import shutil

import pytest

from firmware_py import robot
from host_sdk import CartesianImpedanceCommand
from host_sdk.cli_cmds.sim import TrotAfterStand
from host_sdk.errors import CommandRejected
from protocol import schema
from sim_hil.runner import Emulator
from sim_hil.scripts import StandController
from sim_hil.sdk_port import lockstep_client

from benchmarks.stuck_encoder import stuck_run

HAVE_MP = shutil.which("micropython") is not None
FIRMWARES = ["cpython"] + (["micropython"] if HAVE_MP else [])
CODE = {name: k for k, (name, _) in enumerate(schema.STATUS_BITS)}
COUNTS_PER_RAD = 8192 * 36 / (2 * math.pi)
TOL_RAD = 0.01


class TurnTruth:
    """Per-tick comparison of the firmware's q (TELEMETRY) with the true joint angles; the
    ``on_tick`` of ``StandController.run``. ``bad_armed``: (tick, joint, error) while
    armed (must stay empty); ``off``: joint -> first tick its angle was off (must all be
    reported lost); ``checked``: armed ticks compared."""

    def __init__(self, robot):
        self.robot = robot
        self.emu = emu = robot.transport.emulator
        self.mount = list(emu.plant.mount_offsets)
        self.ports = list(emu.plant.firmware_buses)
        self.q_prev = None                 # true angles at the previous tick (frames' time)
        self.q_prev_tick = None
        self.expect = {}                   # firmware tick -> expected q (list, None = unknown)
        self.current = [None] * 12
        self.bad_armed = []
        self.off = {}
        self.checked = 0
        self.armed_ticks = 0

    def _frame_angle(self, j, count, q_true):
        s = robot.DIRECTION_SIGNS[j]
        c_true = math.floor(s * (q_true + self.mount[j]) * COUNTS_PER_RAD)
        d = ((count - c_true + 4096) & 8191) - 4096
        return s * (c_true + d) / COUNTS_PER_RAD - self.mount[j]

    def __call__(self, client, script):
        emu = self.emu
        ticks = emu.ticks
        q_now = [float(x) for x in emu.plant.state().q]
        # the frames the next firmware tick decodes were sampled at the previous tick (after
        # ticks run unwatched, e.g. while ARM waited for its answer, the angles are unknown)
        if self.q_prev_tick != ticks - 1:
            self.current = [None] * 12
        elif self.q_prev is not None:
            for b, port in enumerate(self.ports):
                for can_id, data in list(port.rx):
                    k = can_id - 0x201
                    if 0 <= k < 6 and len(data) >= 6:
                        j = 6 * b + k
                        count = (data[0] << 8) | data[1]
                        self.current[j] = self._frame_angle(j, count, self.q_prev[j])
        self.expect[ticks + 1] = list(self.current)
        self.q_prev = q_now
        self.q_prev_tick = ticks
        t = client.telemetry()
        if t.tick in self.expect:
            exp = self.expect.pop(t.tick)
            armed = bool(t.status & schema.STATUS_ARMED)
            self.armed_ticks += armed
            for j in range(12):
                if exp[j] is None:
                    continue
                err = abs(float(t.q[j]) - exp[j])
                if err > TOL_RAD:
                    self.off.setdefault(j, t.tick)
                    if armed:
                        self.bad_armed.append((t.tick, j, err))
            self.checked += armed
        for k in [k for k in self.expect if k < ticks - 5]:
            del self.expect[k]
        return None

    def lost_reported(self):
        return set(_codes(self.robot, "TURN_COUNT_LOST"))

    def assert_ok(self):
        assert not self.bad_armed, self.bad_armed[:10]
        missing = set(self.off) - self.lost_reported()
        assert not missing, ("wrong turn counts not reported", self.off, self.lost_reported())


def _trot(vx=0.5):
    return StandController(stand_s=1.0, hold_s=0.2, after=TrotAfterStand(vx=vx))


def _codes(client, name):
    client.telemetry()              # take what the emulator sent (FAULTs included)
    return [f["joint"] for f in client.faults if f["code"] == CODE[name]]


def _client(firmware, seed, initial="lying"):
    return lockstep_client(Emulator(firmware=firmware, link="queue", initial=initial,
                                    seed=seed))


# ---- turn count ---------------------------------------------------------------------------

@pytest.mark.parametrize("firmware", FIRMWARES)
def test_long_feedback_gap_of_a_driven_leg_is_reported_and_refuses_arm(firmware):
    """The issue's case: joint 4's feedback stops for 0.5 s while the leg is driven (here:
    trotting). The firmware damps on FEEDBACK_LOST, and when the feedback comes back it
    cannot know the rotor turn: TURN_COUNT_LOST naming joint 4, and ARM is refused with
    that reason (before: q[4] off by whole turns, no fault, ARM accepted)."""
    with _client(firmware, 3) as client:
        emu = client.transport.emulator
        ctl = _trot()
        chk = TurnTruth(client)
        ctl.run(client, 1.6 - emu.sim_time_s, chk)
        assert ctl.phase == "after" and emu.status & schema.STATUS_ARMED
        emu.faults.stop_feedback(4)
        ctl.run(client, 0.5, chk)
        emu.faults.clear()
        ctl.run(client, 0.1, chk)
        assert 4 in _codes(client, "FEEDBACK_LOST")
        assert _codes(client, "TURN_COUNT_LOST") == [4]
        assert emu.status & schema.STATUS_TURN_COUNT_LOST
        assert not emu.status & schema.STATUS_ARMED
        chk.assert_ok()
        with pytest.raises(CommandRejected) as refused:
            client.arm()
        assert refused.value.detail == "joint 4 turn count lost: rehome", refused.value


@pytest.mark.parametrize("firmware,seed", [("cpython", 11), ("cpython", 12), ("cpython", 13)]
                         + [("micropython", 11)] * HAVE_MP)
def test_random_feedback_gaps_while_trotting(firmware, seed):
    """Feedback of random joints stops for random 1..40 ms while the robot trots: every
    armed tick the firmware's q agrees with the truth, and every gap it could not bridge
    is reported (TURN_COUNT_LOST naming the joint)."""
    rng = random.Random(seed)
    with _client(firmware, seed) as client:
        emu = client.transport.emulator
        ctl = _trot(vx=0.4 + 0.1 * (seed % 3))
        chk = TurnTruth(client)
        ctl.run(client, 1.3 - emu.sim_time_s, chk)
        for _ in range(12):
            j = rng.randrange(12)
            emu.faults.stop_feedback(j)
            ctl.run(client, rng.randint(1, 40) * 1e-3, chk)
            emu.faults.clear()
            ctl.run(client, rng.randint(20, 120) * 1e-3, chk)
        chk.assert_ok()
        assert chk.checked > 200


def _drop_run(firmware, p, seconds=2.5, seed=5):
    with _client(firmware, seed) as client:
        emu = client.transport.emulator
        ctl = _trot()
        chk = TurnTruth(client)
        ctl.run(client, 1.2 - emu.sim_time_s, chk)
        assert emu.status & schema.STATUS_ARMED
        t0 = client.telemetry().feedback
        emu.faults.set_can_drop_rate(p)
        ctl.run(client, seconds, chk)
        t1 = client.telemetry().feedback
        rx = [t1["can_fb_received"][b] - t0["can_fb_received"][b] for b in range(2)]
        miss = [t1["can_fb_missing"][b] - t0["can_fb_missing"][b] for b in range(2)]
        return chk, [(f["code"], f["joint"]) for f in client.faults], rx, miss, t1


@pytest.mark.parametrize("p", [0.01, 0.10, 0.30])
def test_can_drop_while_trotting_keeps_the_turn_count_or_reports_it(p):
    chk, faults, rx, miss, t = _drop_run("cpython", p)
    chk.assert_ok()
    # the feedback accounting sees the drop rate (frames dropped at random on the bus)
    for b in range(2):
        share = miss[b] / float(rx[b] + miss[b])
        assert abs(share - p) < 0.25 * p + 0.005, (b, share, p)
    can_loss = (CODE["CAN_LOSS"], -1) in faults
    assert can_loss == (p > 0.05), faults           # threshold: 5 % over 200 ms


@pytest.mark.skipif(not HAVE_MP, reason="micropython not installed")
def test_can_drop_with_the_micropython_firmware():
    chk, faults, rx, miss, t = _drop_run("micropython", 0.10, seconds=1.5)
    chk.assert_ok()
    assert (CODE["CAN_LOSS"], -1) in faults
    assert 0.07 < miss[0] / float(rx[0] + miss[0]) < 0.13


def test_rehome_in_a_known_pose_clears_the_lost_turn_count():
    """The documented re-index: with the joint in a known pose (here the emulator's true
    angle stands for it), SET_CONFIG with zero_offset[j] = (q + zero_offset[j]) -
    q_known clears the lost turn count, q reads the known angle, and ARM is accepted."""
    with _client("cpython", 2) as client:
        emu = client.transport.emulator
        sleep = client.transport.clock.sleep
        sleep(0.05 - emu.sim_time_s)
        emu.faults.stop_feedback(2)
        sleep(0.3)
        emu.faults.clear()
        sleep(0.05)
        assert _codes(client, "TURN_COUNT_LOST") == [2]
        cfg = emu.firmware.config
        t = client.telemetry()
        q_known = float(emu.plant.state().q[2])
        zero = list(cfg.zero_offset)
        zero[2] = (float(t.q[2]) + zero[2]) - q_known
        client.set_config(zero_offset=zero, persist=False)    # raises on a NACK
        sleep(0.01)
        assert abs(float(client.telemetry().q[2]) - q_known) < 1e-3
        client.arm()                      # (a new HELLO: the silence above ended the session)
        assert client.telemetry().status & schema.STATUS_ARMED


# ---- stuck encoder ----------------------------------------------------------------------

@pytest.mark.parametrize("firmware", FIRMWARES)
def test_stuck_encoder_while_trotting_is_detected_and_damped(firmware):
    """stick_encoder while trotting: ENCODER_STUCK naming the joint, disarmed (DAMPING),
    the turn count lost with it (before: armed until THERMAL_LIMIT)."""
    latency, mode, status, stuck, lost = stuck_run(firmware, 2, 2.5)
    assert stuck == [2] and 2 in lost, (stuck, lost)
    assert mode == "DAMPING" and not status & schema.STATUS_ARMED
    assert latency < 50, latency                 # (simulated ms: the goal)


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_stuck_encoder_while_holding_is_detected_when_the_joint_is_moved(firmware):
    """Standing still, a stuck encoder reads like a still joint; once the host moves that
    joint's target (+0.4 rad), the measured current rises with no count change, which no
    gearbox allows: its rotor winds up with the torque (before: not detected, the band of
    loads drifting 20 mA/ms still fitted at the 7 A limit)."""
    latency, mode, status, stuck, lost = stuck_run(firmware, 7, 1.5, trot=False,
                                                    step_rad=0.4)
    assert stuck == [7] and 7 in lost and mode == "DAMPING", (stuck, lost, mode)
    assert latency < 50, latency


def _feet_flat(z):
    out = []
    for (x, y, _z) in robot.default_stance():
        out += [x, y, z]
    return out


def test_raising_and_lowering_the_body_does_not_trip_encoder_stuck():
    """CARTESIAN_IMPEDANCE body height changes on a standing robot: a stance joint's
    output can stand exactly still while its current ramps through the closed chain (seed
    0: the BL abduction, 60 ms at 36 mA/ms); its rotor still turns with the gearbox's
    wind-up, so the count changes. (With a rigid encoder, the band without drift trips
    here); commands at 1, 10 and 23 ms periods."""
    kp = [600.0, 600.0, 900.0] * 4
    kd = [10.0, 10.0, 12.0] * 4
    for seed, period in ((0, 1), (0, 10), (0, 23), (1, 10)):
        with _client("cpython", seed, initial="standing") as client:
            emu = client.transport.emulator
            sleep = client.transport.clock.sleep
            sleep(0.05 - emu.sim_time_s)
            client.arm()
            for z, seconds in ((-0.13, 1.2), (-0.165, 2.0), (-0.12, 1.5)):
                # one command object per height, sent every ``period`` ticks
                command = CartesianImpedanceCommand(r_ref=_feet_flat(z), kp=kp, kd=kd)
                end = emu.ticks + int(round(seconds * 1000))
                while emu.ticks < end:
                    if emu.ticks % period == 0:
                        client.send(command)
                    sleep(min(period - emu.ticks % period, end - emu.ticks) * 1e-3)
            client.telemetry()
            bad = [(f["code"], f["joint"]) for f in client.faults
                   if f["code"] in (CODE["ENCODER_STUCK"], CODE["TURN_COUNT_LOST"])]
            assert not bad, (seed, period, bad)
            assert emu.mode_name == "CARTESIAN_IMPEDANCE", (seed, period, emu.mode_name)
            assert float(emu.plant.state().base_pos[2]) > 0.11


def test_healthy_runs_latch_no_feedback_fault():
    """Stand-up, hold and trot at several speeds and seeds: no ENCODER_STUCK,
    TURN_COUNT_LOST or CAN_LOSS, and no ambiguous turn choice."""
    for seed, vx in ((0, 0.5), (1, 0.3), (3, 0.6)):
        with _client("cpython", seed) as client:
            emu = client.transport.emulator
            _trot(vx).run(client, 4.0 - emu.sim_time_s)
            bad = [(f["code"], f["joint"]) for f in client.faults
                   if f["code"] in (CODE["ENCODER_STUCK"], CODE["TURN_COUNT_LOST"],
                                    CODE["CAN_LOSS"])]
            assert not bad, (seed, bad)
            fb = client.telemetry().feedback
            assert fb["turn_ambiguous"] == 0 and tuple(fb["can_fb_missing"]) == (0, 0)
            assert fb["can_fb_received"][0] > 23900       # 6 motors x 1 kHz x 4 s


# ---- re-homing through the SDK (real-time emulator, pty) ----------------------------------

def test_calibrate_and_reindex_clear_a_lost_turn_count():
    """After TURN_COUNT_LOST, ARM is refused naming the joint; ``pupper calibrate``'s flow
    (host_sdk.calibrate.calibrate) re-homes every joint, so ARM is accepted again; the
    re-index in a known pose (host_sdk.calibrate.reindex) does the same for one joint."""
    import numpy as np

    from host_sdk.calibrate import calibrate, reindex
    from host_sdk.client import Pupper
    from host_sdk.errors import CommandRejected
    from sim_hil import firmware_backends as sim_board
    from sim_hil.plant import Plant

    plant = Plant(initial="suspended", seed=3)
    emu = Emulator(plant=plant, store=sim_board.calibrated_store(list(plant.mount_offsets)),
                   link="pty")
    emu.start()

    def lose(r, j):
        emu.faults.stop_feedback(j)
        r.wait_for(lambda f: f.status & schema.STATUS_FEEDBACK_LOST, timeout=5.0)
        emu.faults.clear()
        r.wait_for(lambda f: f.status & schema.STATUS_TURN_COUNT_LOST, timeout=5.0)
        with pytest.raises(CommandRejected) as e:
            r.arm()
        assert "joint %d turn count lost: rehome" % j in str(e.value)

    try:
        with Pupper.connect(emu.serial_path, timeout=5.0) as r:
            lose(r, 4)
            calibrate(r, persist=False, verify_joints=())
            r.arm()
            r.disarm()
            lose(r, 8)
            frame = r.wait_for(lambda f: f.mode_name == "IDLE"
                               and float(np.abs(f.dq).max()) < 1e-3, timeout=20.0)
            assert frame is not None
            with emu.lock:
                q_phys = [float(x) for x in emu.plant.state().q]
            reindex(r, q_phys, joints=[8])
            frame = r.telemetry(wait=True)
            assert abs(float(frame.q[8]) - q_phys[8]) < 2e-3
            r.arm()
            r.disarm()
    finally:
        emu.close()
