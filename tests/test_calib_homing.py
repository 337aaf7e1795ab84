"""`pupper calibrate` / host_sdk.calibrate against the emulator, which models the hard stops
(MuJoCo joint limits = firmware_py.robot's limits) with the robot lifted (initial="suspended").

The firmware starts with wrong zero offsets (the plant's mount offsets plus a few degrees,
inside one rotor turn, or all zero); homing must find the mount offsets, store them in the
board's config store, and leave firmware q equal to the physical q.
"""
import io
import json
import math
from contextlib import redirect_stderr, redirect_stdout

import mujoco
import numpy as np
import pytest

import firmware_py
from firmware_py import config as fw_config
from firmware_py import robot
from host_sdk import cli
from host_sdk.calibrate import (CalibrationError, HomingSettings, StopNotFound, calibrate,
                                homing_groups)
from host_sdk.client import Pupper
from sim_hil import firmware_backends as sim_board
from sim_hil import physics
from sim_hil.plant import Plant
from sim_hil.runner import Emulator

# Wrong by up to 5 degrees (one rotor turn is 10 degrees at the output), both signs.
OFFSET_ERROR_DEG = (3.0, -4.0, 2.5, -1.5, 5.0, -3.0, 4.0, 2.0, -5.0, 1.0, -2.0, 3.5)
# Homing lands within the hard stop's compliance under ~1.2 Nm (a few 1e-4 rad) plus the
# encoder quantum (2.1e-5 rad).
OFFSET_TOL_RAD = 1e-3


def _emulator(seed, offsets):
    plant = Plant(initial="suspended", seed=seed)
    store = sim_board.calibrated_store(list(offsets))
    emu = Emulator(plant=plant, store=store, link="pty")
    emu.start()
    return emu


def _at_rest(r):
    return r.wait_for(lambda f: f.mode_name == "IDLE" and float(np.abs(f.dq).max()) < 1e-3,
                      timeout=20.0)


def test_homing_table_is_the_robot_description_and_the_emulator_stops():
    # The original firmware's homing directions (DJI Pupper DriveSystem), written out.
    assert robot.HOMING_DIRECTIONS == (-1, 1, -1, 1, 1, -1, -1, 1, -1, 1, 1, -1)
    assert robot.HOMING_JOINT_ORDER == (2, 0, 1)            # knees, abduction, hips
    assert homing_groups() == [[2, 5, 8, 11], [0, 3, 6, 9], [1, 4, 7, 10]]
    assert robot.HOMING_STOP_RAD == (-0.785, 4.451, -2.880, 0.785, 4.451, -2.880,
                                     -0.785, 4.451, -2.880, 0.785, 4.451, -2.880)
    assert robot.HOMING_STEP_RAD_PER_TICK == 0.0015 and robot.HOMING_SPEED_RAD_S == 1.5
    assert (robot.HOMING_CURRENT_LIMIT_A, robot.HOMING_TRIP_CURRENT_A) == (6.0, 5.0)
    # The emulator's hard stops are exactly these angles.
    p = physics.RobotPhysics(initial="suspended")
    m = p.model
    for j, name in enumerate(physics.JOINT_NAMES):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert m.jnt_limited[jid]
        lo, hi = m.jnt_range[jid]
        assert (lo, hi) == (robot.Q_MIN_RAD[j], robot.Q_MAX_RAD[j])
        assert robot.HOMING_STOP_RAD[j] == (hi if robot.HOMING_DIRECTIONS[j] > 0 else lo)
    # Suspended: the base is held in the air, out of reach of the floor.
    assert p.base_pos()[2] > robot.UPPER_LEG_M + robot.LOWER_LEG_M + robot.FOOT_RADIUS_M + 0.05


def test_calibrate_finds_the_mount_offsets_stores_and_verifies():
    mount = np.array(Plant(initial="suspended", seed=3).mount_offsets)
    wrong = mount + np.radians(OFFSET_ERROR_DEG)
    emu = _emulator(seed=3, offsets=wrong)              # same seed: same plant, same mounts
    assert np.array_equal(emu.plant.mount_offsets, mount)
    store = emu.store
    try:
        with Pupper.connect(emu.serial_path, timeout=5.0) as r:
            before = r.get_config()
            assert np.allclose(before.zero_offset, wrong, atol=1e-6)
            messages = []

            class Log:
                def message(self, text):
                    messages.append(text)

            result = calibrate(r, progress=Log())
            # Found, stored in the board's store, echoed.
            zo = np.array(result.zero_offset)
            assert np.abs(zo - mount).max() < OFFSET_TOL_RAD, (zo - mount)
            assert np.allclose(result.correction_rad, -np.radians(OFFSET_ERROR_DEG),
                               atol=OFFSET_TOL_RAD)
            assert result.persisted and store.saves == 1
            stored = fw_config.unpack(store.data)
            assert np.abs(np.array(stored.zero_offset) - mount).max() < OFFSET_TOL_RAD
            assert np.allclose(stored.zero_offset, zo, atol=1e-6)
            assert np.allclose(result.stored_zero_offset, zo, atol=1e-6)
            # Everything else is the configuration from before (homing settings undone).
            after = r.get_config()
            assert after.isclose(before.replace(zero_offset=list(zo)))
            assert stored.current_limit_a == before.current_limit_a == 7.0
            # Each joint tripped on current at its stop, pushing in its homing direction.
            for h in result.joints:
                j = h.joint
                assert h.detected_by == "current", h
                assert h.direction * h.trip_current_a >= robot.HOMING_TRIP_CURRENT_A
                assert abs(h.trip_current_a) < robot.HOMING_CURRENT_LIMIT_A + 0.5
                assert h.stop_rad == robot.HOMING_STOP_RAD[j]
                assert 0.0 < h.travel_rad < robot.Q_MAX_RAD[j] - robot.Q_MIN_RAD[j] + 0.3
            # Knees first, then abduction, then hips (progress reports in that order).
            homing = [m for m in messages if m.startswith("homing ")]
            assert homing[:3] == ["homing FR_knee, FL_knee, BR_knee, BL_knee",
                                  "homing FR_abduction, FL_abduction, BR_abduction, "
                                  "BL_abduction",
                                  "homing FR_hip, FL_hip, BR_hip, BL_hip"]
            # Verified: every joint re-homed reads its stop angle.
            assert sorted(result.verify_errors_rad) == list(range(12))
            assert max(abs(e) for e in result.verify_errors_rad.values()) < 0.01
            json.dumps(result.as_dict())
            # The firmware's q is now the physical q.
            frame = _at_rest(r)
            with emu.lock:
                q_phys = emu.plant.state().q
            assert not frame.armed
            assert np.abs(np.array(frame.q) - q_phys).max() < OFFSET_TOL_RAD
    finally:
        emu.close()


def test_calibrate_in_lockstep_recovers_the_offsets_and_repeats_exactly():
    """Through the same client on the lockstep sim transport: homing paced by simulated
    time finds the mount offsets, and the same seed gives the same offsets bit for bit."""
    port = "sim:initial=suspended,calibrated=0,clock=lockstep,seed=3"
    found = []
    for _ in range(2):
        with Pupper.connect(port, timeout=5.0) as r:
            assert r.transport.lockstep
            mount = np.array(r.transport.emulator.plant.mount_offsets)
            found.append(calibrate(r, verify_joints=(0,)).zero_offset)
    assert np.abs(np.array(found[0]) - mount).max() < OFFSET_TOL_RAD
    assert found[0] == found[1]


def test_a_joint_without_a_stop_fails_naming_it_and_nothing_is_persisted():
    emu = _emulator(seed=5, offsets=[0.0] * 12)
    store = emu.store
    stored_before = store.data
    m = emu.plant.physics.model
    with emu.lock:   # the BL knee's hard stop is gone: it can turn all the way round
        m.jnt_limited[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "BL_knee")] = 0
    try:
        with Pupper.connect(emu.serial_path, timeout=5.0) as r:
            before = r.get_config()
            with pytest.raises(StopNotFound) as ei:
                calibrate(r)
            e = ei.value
            assert isinstance(e, CalibrationError)
            assert (e.joint, e.joint_name, e.phase) == (11, "BL_knee", "homing")
            assert "BL_knee (joint 11) did not reach its hard stop" in str(e)
            # Nothing persisted, the previous configuration in force, the robot disarmed.
            assert store.saves == 0 and store.data == stored_before
            assert r.get_config() == before
            assert not r.telemetry(wait=True).armed
    finally:
        emu.close()


def test_bad_settings_are_refused_before_anything_moves():
    with pytest.raises(CalibrationError, match="trip_current_a"):
        HomingSettings(trip_current_a=7.0).check()
    with pytest.raises(CalibrationError, match="HomingSettings.speed_rad_s = -1"):
        HomingSettings(speed_rad_s=-1).check()


def test_cli_calibrates_a_fully_uncalibrated_micropython_firmware(tmp_path):
    """All offsets zero, the firmware core under the MicroPython unix port."""
    seed = 4
    mount = Plant(initial="suspended", seed=seed).mount_offsets
    out_json = tmp_path / "calib.json"
    out, err = io.StringIO(), io.StringIO()
    port = "sim://?firmware=micropython&initial=suspended&calibrated=0&seed=%d" % seed
    with redirect_stdout(out), redirect_stderr(err):
        rc = cli.main(["calibrate", "--port", port, "--yes", "--json", str(out_json),
                       "--verify-joints", "2,4"])
    assert rc == 0, err.getvalue()
    report = json.loads(out_json.read_text())
    assert report["ok"] is True and report["persisted"] is True
    assert report["firmware_version"] == firmware_py.FIRMWARE_VERSION
    assert report["board"] == "sim-micropython"
    assert report["previous_zero_offset"] == [0.0] * 12          # calibrated=0: all zero
    assert max(abs(a - b) for a, b in zip(report["zero_offset"], mount)) < OFFSET_TOL_RAD
    assert sorted(report["verify_errors_rad"]) == ["FL_hip", "FR_knee"]
    assert [h["name"] for h in report["joints"]][:3] == ["FR_abduction", "FR_hip", "FR_knee"]
    text = out.getvalue()
    assert "zero offsets stored in the board's config store" in text
    rows = [ln for ln in text.splitlines() if ln[:2] in ("FR", "FL", "BR", "BL")]
    assert len(rows) == 12
    change = {ln.split()[0]: float(ln.split()[5]) for ln in rows}   # degrees
    assert abs(change["BL_knee"] - math.degrees(mount[11])) < 0.1
    assert "LIFT THE ROBOT" in err.getvalue()


def test_cli_rejects_a_bad_joint_list():
    err = io.StringIO()
    with redirect_stderr(err):
        assert cli.main(["calibrate", "--port", "sim", "--verify-joints", "2,12", "--yes"]) == 2
    assert "12 is not a joint index" in err.getvalue()
