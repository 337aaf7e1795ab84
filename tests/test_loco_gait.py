"""GaitParams validation and JSON round trip, metrics arithmetic, leg odometry math."""
import glob
import json
import math
import os

import numpy as np
import pytest

from host_sdk.paper_benchmarks import metrics
from host_sdk.errors import InvalidCommand
from host_sdk.locomotion import (PHASE_STAND, PHASE_TROT, GaitParams, LegOdometry,
                                 Trajectory, roll_pitch_yaw)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_defaults_are_the_reference_planner():
    g = GaitParams()
    cfg = g.planner_config()
    assert cfg.gait.phase_durations_s == (0.05, 0.15, 0.05, 0.15)
    assert cfg.z_clearance_m == 0.08 and cfg.body_height_m == 0.14
    assert cfg.max_vx_m_s == 0.6 and cfg.max_yaw_rate_rad_s == 2.5
    assert g.kp_nm_per_rad == (10.0, 10.0, 10.0)


def test_json_round_trip(tmp_path):
    g = GaitParams(vx_m_s=0.9, swing_s=0.12, overlap_s=0.03, kp_nm_per_rad=(8, 12, 12),
                   planner={"stance_z_time_constant_s": 0.03}, max_vx_m_s=1.0)
    path = str(tmp_path / "g.json")
    g.save(path)
    with open(path) as f:
        d = json.load(f)
    assert d["kp_nm_per_rad"] == [8.0, 12.0, 12.0]
    back = GaitParams.load(path)
    assert back == g
    assert back.planner_config().stance_z_time_constant_s == 0.03
    assert back.planner_config().gait.phase_durations_s == (0.03, 0.12, 0.03, 0.12)


def test_partial_dict_keeps_defaults_and_accepts_result_json():
    g = GaitParams.from_dict({"vx_m_s": 0.3})
    assert g.vx_m_s == 0.3 and g.swing_s == 0.15
    assert GaitParams.from_dict({"gait": {"swing_s": 0.1}, "score_m_s": 0.5}).swing_s == 0.1


@pytest.mark.parametrize("bad, field", [
    ({"vx_ms": 0.3}, "vx_ms"),
    ({"mode": "torque"}, "mode"),
    ({"swing_s": 0.0}, "swing_s"),
    ({"kp_nm_per_rad": [1, 2]}, "kp_nm_per_rad"),
    ({"kd_nm_s_per_rad": -1}, "kd_nm_s_per_rad"),
    ({"z_clearance_m": float("nan")}, "z_clearance_m"),
    ({"planner": {"dt_s": 0.02}}, "planner"),
    ({"planner": {"no_such": 1}}, "planner"),
])
def test_bad_values_name_the_field(bad, field):
    with pytest.raises(InvalidCommand) as e:
        GaitParams.from_dict(bad)
    assert e.value.field == field
    assert field in str(e.value)


def test_planner_refusal_names_its_field():
    with pytest.raises(Exception) as e:   # a phase shorter than half a tick
        GaitParams(overlap_s=0.002)
    assert "phase_durations_s" in str(e.value)


def test_shipped_gait_files_load():
    files = sorted(glob.glob(os.path.join(ROOT, "gaits", "*.json")))
    assert files, "gaits/*.json missing"
    for f in files:
        g = GaitParams.load(f)
        g.planner_config()


def test_cost_of_transport_arithmetic():
    assert metrics.cost_of_transport(100.0, 5.0, mass_kg=2.0) == pytest.approx(
        100.0 / (2.0 * 9.81 * 5.0))
    assert metrics.cost_of_transport(None, 5.0) is None
    assert metrics.cost_of_transport(10.0, 0.0) is None


def _quat(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _traj(rows):
    tr = Trajectory(GaitParams(), (0.5, 0.0, 0.0), "test")
    for k, (pos, quat) in enumerate(rows):
        tr._append(t_s=0.01 * k, phase=PHASE_TROT if k else PHASE_STAND, cmd=(0.5, 0, 0),
                   base_pos=pos, base_vel=(0, 0, 0), base_quat=quat, power_w=10.0,
                   energy_j=0.1 * k, quat=quat, gyro=(0, 0, 0), accel=(0, 0, 9.81),
                   q=(0,) * 12, dq=(0,) * 12, current_a=(1.0,) * 12, tau_nm=(0,) * 12,
                   status=1, odom=(0, 0, 0), contacts=(1, 1, 1, 1), mode="JOINT_PD")
    tr._finish()
    return tr


def test_quaternion_angles_and_orientation_error():
    for r, p, y in ((0.1, -0.2, 0.3), (0.0, 0.0, -2.0), (-0.4, 0.3, 1.0)):
        assert np.allclose(roll_pitch_yaw(_quat(r, p, y)), (r, p, y), atol=1e-12)
    rows = [((0.01 * k, 0.002 * k, 0.14), _quat(0.1, -0.05, 0.2 + 0.01 * k)) for k in range(11)]
    tr = _traj(rows)
    sl = slice(0, 11)
    o = metrics.orientation_error(tr, sl)["truth"]
    assert o["roll_rms_rad"] == pytest.approx(0.1)
    assert o["pitch_rms_rad"] == pytest.approx(0.05)
    yaw = 0.01 * np.arange(11)
    assert o["yaw_rms_rad"] == pytest.approx(math.sqrt(np.mean(yaw ** 2)))
    d = metrics.lateral_drift(tr, sl)
    assert d["final_m"] == pytest.approx(0.02) and d["max_abs_m"] == pytest.approx(0.02)
    m = metrics.course_metrics(tr, 1, 10, 0.1)
    assert m["energy_j"] == pytest.approx(1.0)          # rows 0..10, 0.1 J each
    from firmware_py import robot
    assert 2.1 < robot.TOTAL_MASS_KG < 2.2                # DESIGN.md: about 2.1 kg
    assert m["cost_of_transport"] == pytest.approx(1.0 / (robot.TOTAL_MASS_KG * 9.81 * 0.1))
    assert m["duration_s"] == pytest.approx(0.09)


def test_leg_odometry_integrates_stance_feet():
    from firmware_py import kinematics
    from sim_hil.physics import standing_joints_rad
    q = standing_joints_rad()
    odo = LegOdometry()
    # joint speeds that move every foot backward at 0.2 m/s (body forward at 0.2 m/s)
    dq = []
    for leg in range(4):
        j = np.array(kinematics.leg_jacobian(leg, *q[3 * leg:3 * leg + 3])).reshape(3, 3)
        dq += list(np.linalg.solve(j, [-0.2, 0.0, 0.0]))
    for _ in range(100):
        x, y, _ = odo.update(q, dq, (1, 1, 1, 1), 0.0, 0.01)
    assert x == pytest.approx(0.2, rel=1e-6) and abs(y) < 1e-9
    odo2 = LegOdometry()
    odo2.update(q, dq, (1, 1, 1, 1), 0.0, 0.01)        # sets the reference heading
    x2, y2, _ = odo2.update(q, dq, (1, 1, 1, 1), math.pi / 2, 1.0)
    assert y2 == pytest.approx(0.2, rel=1e-6)           # turned left: forward is +y
    assert x2 == pytest.approx(0.002, rel=1e-6)
