"""Lockstep runs of the emulator: determinism, calibration mapping, and the same scenario
with the firmware in-process (CPython) and under the MicroPython unix port."""
import math
import shutil

import pytest

from protocol import schema
from sim_hil import firmware_backends as board
from sim_hil.runner import Emulator, EmulatorError, standing_pose
from sim_hil.scripts import StandController, hold_then_watchdog
from sim_hil.sdk_port import lockstep_client

HAVE_MP = shutil.which("micropython") is not None
RESOLUTION_RAD = 2 * math.pi / 8192 / 36      # one encoder count at the output


def _scenario(firmware):
    emu = Emulator(firmware=firmware, link="queue", initial="standing", seed=4)
    with lockstep_client(emu) as robot:
        return hold_then_watchdog(robot, hold_s=0.5, after_s=1.2)


@pytest.fixture(scope="module")
def cpython_run():
    return _scenario("cpython")


def _check_scenario(res):
    assert res["phase"] == "hold", res["log"]
    events = [e for _, e in res["log"]]
    assert events[0] == "armed"
    modes = [(m, s) for _, m, s in res["mode_changes"]]
    names = [m for m, _ in modes]
    # IDLE at boot, ARM (damping until a command), JOINT_PD, watchdog DAMPING, then IDLE
    assert names == ["IDLE", "DAMPING", "JOINT_PD", "DAMPING", "IDLE"], res["mode_changes"]
    assert modes[2][1] & schema.STATUS_ARMED
    assert modes[3][1] & schema.STATUS_WATCHDOG and not modes[3][1] & schema.STATUS_ARMED
    t_pd = res["mode_changes"][2][0]
    t_wd = res["mode_changes"][3][0]
    t_idle = res["mode_changes"][4][0]
    # last command at about t_pd + 500 ms; 50 ms watchdog; 1000 ms of damping (defaults)
    assert 500 + 40 <= t_wd - t_pd <= 500 + 60
    assert 990 <= t_idle - t_wd <= 1010
    wd_bit = schema.STATUS_BITS.index(("WATCHDOG", schema.STATUS_WATCHDOG))
    assert (wd_bit, -1) in res["faults"]
    assert res["nacks"] == []
    # the hold keeps the standing pose (PD steady-state error under the body's weight),
    # and the robot sinks once the watchdog has damped the joints
    stand = standing_pose()
    q_hold = res["q"][450]
    assert max(abs(a - b) for a, b in zip(q_hold, stand)) < 0.12
    q_end = res["q"][-1]
    assert max(abs(a - b) for a, b in zip(q_end, stand)) > 0.2


def test_cpython_firmware_runs_the_scenario(cpython_run):
    _check_scenario(cpython_run)


@pytest.mark.skipif(not HAVE_MP, reason="micropython not installed")
def test_micropython_firmware_matches_cpython(cpython_run):
    mp = _scenario("micropython")
    _check_scenario(mp)
    assert mp["mode_changes"] == cpython_run["mode_changes"]
    assert mp["faults"] == cpython_run["faults"]
    assert len(mp["q"]) == len(cpython_run["q"])
    worst = max(abs(a - b) for qa, qb in zip(mp["q"], cpython_run["q"])
                for a, b in zip(qa, qb))
    assert worst < 1e-3, worst


def _trace(seed):
    emu = Emulator(firmware="cpython", link="queue", initial="lying", seed=seed, record=True)
    emu.faults.set_can_drop_rate(0.01)
    emu.faults.corrupt_serial(0.001, seed=seed)
    with lockstep_client(emu) as robot:
        StandController(stand_s=0.3).run(robot, 0.6 - emu.sim_time_s)
        stats = dict(robot.stats)
        return list(emu.trace), stats, emu.link.stats()


def test_lockstep_is_deterministic_per_seed():
    a = _trace(7)
    b = _trace(7)
    assert len(a[0]) == 600
    assert a == b
    c = _trace(8)
    assert c[0] != a[0]
    # the robot moved (stand-up from lying under JOINT_PD)
    z0 = a[0][0][4][2]
    z1 = a[0][-1][4][2]
    assert z1 > z0 + 0.03, (z0, z1)


def test_calibrated_store_makes_firmware_angles_physical():
    # lying robot at rest (IDLE): the feedback the firmware reads is 1 ms old, so compare
    # where nothing moves
    with lockstep_client(Emulator(link="queue", initial="lying", seed=2)) as robot:
        robot.transport.clock.sleep(0.3)
        tele = robot.telemetry()
        q_phys = robot.transport.ground_truth().q
        for a, b in zip(tele.q, q_phys):
            assert abs(a - b) < 3 * RESOLUTION_RAD
    emu = Emulator(link="queue", initial="lying", seed=2, calibrated=False)
    with lockstep_client(emu) as robot:
        robot.transport.clock.sleep(0.3)
        tele = robot.telemetry()
        q_phys = emu.plant.state().q
        for a, b, m in zip(tele.q, q_phys, emu.plant.mount_offsets):
            assert abs(a - (b + m)) < 3 * RESOLUTION_RAD


def test_config_store_bytes_follow_the_firmware_format():
    from firmware_py import config
    offsets = [0.01 * (i + 1) for i in range(12)]
    data = board.config_bytes(offsets, watchdog_timeout_ms=80)
    cfg = config.unpack(data)
    assert cfg.watchdog_timeout_ms == 80
    assert all(abs(a - b) < 1e-6 for a, b in zip(cfg.zero_offset, offsets))
    with pytest.raises(board.BoardError, match="watchdog_timeout_ms"):
        board.config_bytes(offsets, watchdog_timeout_ms=1)
    with pytest.raises(board.BoardError, match="no_such_field"):
        board.config_bytes(offsets, no_such_field=1)


def test_file_store_survives_and_memory_store_counts(tmp_path):
    fs = board.FileStore(tmp_path / "cfg.bin")
    assert fs.load() is None
    assert fs.save(b"abc") and fs.load() == b"abc"
    assert board.FileStore(tmp_path / "cfg.bin").load() == b"abc"
    ms = board.MemoryStore()
    assert ms.load() is None and ms.save(b"x") and ms.saves == 1


def test_bad_emulator_options_are_refused():
    with pytest.raises(EmulatorError, match="firmware"):
        Emulator(firmware="rust")
    with pytest.raises(EmulatorError, match="link"):
        Emulator(link="tcp")


def test_raw_protocol_nacks_in_lockstep():
    from host_sdk import JointPDCommand
    from protocol import framing, wire
    emu = Emulator(link="queue", initial="standing", seed=1)
    with lockstep_client(emu) as robot:
        nacks = []
        robot.on_event(lambda ev: nacks.append(ev) if ev["type"] == "NACK" else None)
        robot.arm()
        robot.send(JointPDCommand(q_ref=standing_pose(), kp=6.0, kd=0.3))
        robot.transport.clock.sleep(0.005)
        assert emu.mode_name == "JOINT_PD"
        # frames the SDK would refuse to build, written raw on its transport: a NaN target
        # and an unknown message id
        q = standing_pose()
        q[3] = float("nan")
        bad, unknown = 0x7001, 0x7002
        robot.transport.write(wire.encode("JOINT_PD_COMMAND", bad, q_ref=q, dq_ref=[0.0] * 12,
                                          kp=[6.0] * 12, kd=[0.3] * 12, tau_ff=[0.0] * 12))
        robot.transport.write(framing.seal(bytes([0x55, unknown & 0xFF, unknown >> 8])
                                           + b"\x00" * 4))
        robot.transport.clock.sleep(0.005)
        tele = robot.telemetry()
        by_seq = {ev["seq"]: ev for ev in nacks}
        assert by_seq[bad]["code"] == schema.ERR_NON_FINITE
        assert "q_ref[3]" in by_seq[bad]["detail"]
        assert by_seq[unknown]["code"] == schema.ERR_UNKNOWN_MESSAGE
        assert emu.mode_name == "JOINT_PD"            # the previous command stays in force
        assert tele.link["rx_rejected"] >= 1 and tele.link["rx_unknown"] == 1


def test_fault_calls_check_their_arguments_and_clear_resets():
    from sim_hil.errors import SimError
    from sim_hil.faults import FaultError
    with Emulator(link="queue", initial="lying") as emu:
        with pytest.raises(FaultError, match="direction"):
            emu.faults.corrupt_serial(0.1, direction="sideways")
        with pytest.raises(SimError, match="rate"):
            emu.faults.corrupt_serial(2.0)
        with pytest.raises(SimError, match="joint"):
            emu.faults.stop_feedback(12)
        emu.faults.corrupt_serial(0.5, direction="to_host", seed=1)
        emu.faults.stop_host_stream()
        emu.faults.stop_feedback(3)
        s = emu.faults.serial_stats()
        assert s["to_host"]["rate"] == 0.5 and s["to_firmware"]["blocked"]
        assert emu.plant.faults.active() == ["feedback stopped: joint 3"]
        emu.faults.clear()
        s = emu.faults.serial_stats()
        assert s["to_host"]["rate"] == 0.0 and not s["to_firmware"]["blocked"]
        assert emu.plant.faults.active() == []
