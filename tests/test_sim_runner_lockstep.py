"""Lockstep runs of the emulator: determinism, calibration mapping, and the same scenario
with the firmware in-process (CPython) and under the MicroPython unix port."""
import math
import shutil

import pytest

from protocol import schema
from sim_hil import firmware_backends as board
from sim_hil.runner import Emulator, EmulatorError, StandController, hold_then_watchdog, \
    standing_pose

HAVE_MP = shutil.which("micropython") is not None
RESOLUTION_RAD = 2 * math.pi / 8192 / 36      # one encoder count at the output


def _scenario(firmware):
    with Emulator(firmware=firmware, link="queue", initial="standing", seed=4) as emu:
        res = hold_then_watchdog(emu, hold_s=0.5, after_s=1.2)
        res["config"] = None
        return res


@pytest.fixture(scope="module")
def cpython_run():
    return _scenario("cpython")


def _check_scenario(res):
    assert res["phase"] == "hold", res["log"]
    events = [e for _, e in res["log"]]
    assert events[:2] == ["hello ok", "armed"]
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
    with Emulator(firmware="cpython", link="queue", initial="lying", seed=seed,
                  record=True) as emu:
        emu.faults.set_can_drop_rate(0.01)
        emu.faults.corrupt_serial(0.001, seed=seed)
        ctl = StandController(stand_s=0.3)
        emu.run_for(0.6, ctl)
        return emu.trace, emu.host.stats(), emu.link.stats()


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
    with Emulator(link="queue", initial="lying", seed=2) as emu:
        emu.host.hello()
        emu.run_for(0.3)
        tele = emu.host.telemetry
        q_phys = emu.plant.state().q
        for a, b in zip(tele.q, q_phys):
            assert abs(a - b) < 3 * RESOLUTION_RAD
    with Emulator(link="queue", initial="lying", seed=2, calibrated=False) as emu:
        emu.host.hello()
        emu.run_for(0.3)
        tele = emu.host.telemetry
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
    from protocol import framing
    with Emulator(link="queue", initial="standing", seed=1) as emu:
        host = emu.host
        host.hello()
        emu.run_for(0.005)
        arm = host.send("ARM")
        emu.run_for(0.005)
        assert host.result(arm)[0] == "ACK"
        host.send_command(JointPDCommand(q_ref=standing_pose(), kp=6.0, kd=0.3))
        emu.run_for(0.005)
        assert emu.mode_name == "JOINT_PD"
        q = standing_pose()
        q[3] = float("nan")
        bad = host.joint_pd(q, 6.0, 0.3)
        seq = (host.seq + 1) & 0xFFFF
        host.seq = seq
        host.port.write(framing.seal(bytes([0x55, seq & 0xFF, seq >> 8]) + b"\x00" * 4))
        emu.run_for(0.005)
        nack = host.result(bad)
        assert nack[0] == "NACK" and nack[1].code == schema.ERR_NON_FINITE
        assert "q_ref[3]" in nack[1].detail
        unknown = host.result(seq)
        assert unknown[0] == "NACK" and unknown[1].code == schema.ERR_UNKNOWN_MESSAGE
        assert emu.mode_name == "JOINT_PD"            # the previous command stays in force
        assert host.telemetry.rx_rejected >= 1 and host.telemetry.rx_unknown == 1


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
