"""Planner configuration defaults and validation errors (field and value named)."""
import math

import pytest

from firmware_py import robot
from host_sdk.errors import InvalidCommand, PupperError
from host_sdk.planner import (GaitConfig, MotionCommand, PlannerConfig, PlannerConfigError,
                              RobotGeometry, TrotPlanner)


def test_defaults_are_the_reference_controller():
    c = PlannerConfig()
    assert c.dt_s == 0.01
    assert c.gait.contacts == ((1, 1, 1, 0), (1, 0, 1, 1), (1, 0, 1, 1), (1, 1, 1, 0))
    assert c.gait.phase_durations_s == (0.05, 0.15, 0.05, 0.15)
    assert c.z_clearance_m == 0.08
    assert c.alpha == 0.5 and c.beta == 0.5
    assert c.body_height_m == 0.14
    assert (c.max_vx_m_s, c.max_vy_m_s, c.max_yaw_rate_rad_s) == (0.6, 0.6, 2.5)
    assert c.stance_z_time_constant_s == 0.02
    # Default stance: delta_x 0.10, delta_y 0.10, x_shift 0.005, z = -0.14 (DESIGN.md).
    flat = [v for p in c.default_stance_m for v in p]
    assert flat == pytest.approx([0.105, -0.10, -0.14, 0.105, 0.10, -0.14, -0.095, -0.10, -0.14,
                                  -0.095, 0.10, -0.14])
    assert c.default_stance_m == robot.default_stance()
    assert c.geometry == RobotGeometry.from_robot(robot)
    assert c.gait.frequency_hz == pytest.approx(2.5)


def _err(fn, **kw):
    with pytest.raises(PlannerConfigError) as e:
        fn(**kw)
    assert isinstance(e.value, PupperError) and isinstance(e.value, ValueError)
    return e.value


@pytest.mark.parametrize("field, value", [
    ("dt_s", 0.0), ("dt_s", -0.01), ("dt_s", float("nan")), ("dt_s", 0.5), ("dt_s", "fast"),
    ("z_clearance_m", -0.01), ("z_clearance_m", float("inf")), ("alpha", 1.5), ("beta", -0.1),
    ("body_height_m", 0.5), ("body_height_m", 0.01), ("max_vx_m_s", -1.0),
    ("max_yaw_rate_rad_s", float("nan")), ("max_pitch_rad", 2.0),
    ("stance_z_time_constant_s", 0.0), ("clamp_unreachable", "yes"), ("alpha", True),
])
def test_planner_config_errors_name_field_and_value(field, value):
    e = _err(PlannerConfig, **{field: value})
    assert e.field == field
    assert field in str(e) and repr(value) in str(e)
    if isinstance(value, float) and math.isnan(value):
        assert math.isnan(e.value)
    else:
        assert e.value == value


def test_default_stance_shape_and_values_checked():
    e = _err(PlannerConfig, default_stance_m=((0, 0, 0),) * 3)
    assert e.field == "default_stance_m"
    e = _err(PlannerConfig, default_stance_m=((0.1, 0.1, -0.14),) * 3 + ((0.1, float("nan"), 0),))
    assert e.field == "default_stance_m[3][1]"


@pytest.mark.parametrize("kwargs, field", [
    (dict(contacts=((1, 0), (1, 0), (1, 0))), "contacts"),
    (dict(contacts=((1, 0), (1, 0), (1, 0), (1, 0, 1)), phase_durations_s=(0.1, 0.1)),
     "contacts[3]"),
    (dict(contacts=((1, 2), (1, 0), (1, 0), (1, 0)), phase_durations_s=(0.1, 0.1)),
     "contacts[0][1]"),
    (dict(contacts=((1, 0), (0, 0), (1, 0), (1, 0)), phase_durations_s=(0.1, 0.1)),
     "contacts[1]"),
    (dict(contacts=((1, 0), (1, 0), (1, 0), (1, 0)), phase_durations_s=(0.1,)),
     "phase_durations_s"),
    (dict(contacts=((1, 0), (1, 0), (1, 0), (1, 0)), phase_durations_s=(0.1, -0.1)),
     "phase_durations_s[1]"),
    (dict(contacts=((1, 0), (1, 0), (1, 0), (1, 0)), phase_durations_s=(0.0, 0.0)),
     "phase_durations_s"),
    (dict(contacts=((1, 0), (1, 0), (1, 0), (1, 0)), phase_durations_s=(0.0, 0.1)),
     "contacts[0]"),
])
def test_gait_config_errors(kwargs, field):
    e = _err(GaitConfig, **kwargs)
    assert e.field == field
    assert field in str(e)


def test_phase_too_short_for_dt_and_bad_frequency():
    e = _err(PlannerConfig, gait=GaitConfig.trot(overlap_s=0.002), dt_s=0.01)
    assert e.field == "gait.phase_durations_s[0]" and e.value == 0.002
    # The same gait is fine at 1 kHz.
    assert TrotPlanner(PlannerConfig(gait=GaitConfig.trot(overlap_s=0.002), dt_s=0.001))
    assert _err(GaitConfig.from_frequency, kind="trot", frequency_hz=0.0,
                stance_fraction=0.6).field == "frequency_hz"
    assert _err(GaitConfig.from_frequency, kind="trot", frequency_hz=2.0,
                stance_fraction=0.4).field == "stance_fraction"
    assert _err(GaitConfig.from_frequency, kind="walk", frequency_hz=1.0,
                stance_fraction=0.7).field == "stance_fraction"
    assert _err(GaitConfig.from_frequency, kind="gallop", frequency_hz=1.0,
                stance_fraction=0.7).field == "kind"


def test_geometry_errors():
    assert _err(RobotGeometry, upper_leg_m=0.0).field == "upper_leg_m"
    assert _err(RobotGeometry, leg_sides=(1, 1, 1, 0.5)).field == "leg_sides[3]"
    q_max = list(robot.Q_MAX_RAD)
    q_max[4] = -2.0
    e = _err(RobotGeometry, q_max_rad=q_max)
    assert e.field == "q_max_rad[4]" and e.value == -2.0
    assert _err(RobotGeometry, q_min_rad=(0.0,) * 11).field == "q_min_rad"
    assert _err(RobotGeometry, max_joint_speed_rad_s=0.0).field == "max_joint_speed_rad_s"


@pytest.mark.parametrize("field, value", [
    ("upper_leg_m", 0.1), ("lower_leg_m", 0.12), ("abduction_offset_m", 0.03),
    ("leg_sides", (1, 1, -1, -1)),
    ("leg_origins_m", ((0.11, -0.047, 0.0), (0.1, 0.047, 0.0), (-0.1, -0.047, 0.0),
                       (-0.1, 0.047, 0.0))),
])
def test_geometry_leg_dimensions_are_the_robot_description(field, value):
    # The planner's IK is the firmware's, built on firmware_py.robot: other leg dimensions
    # are refused, naming the field; the joint limits and the speed bound may differ.
    e = _err(RobotGeometry, **{field: value})
    assert e.field == field and "firmware_py.robot" in str(e)
    g = RobotGeometry(q_min_rad=tuple(0.5 * v for v in robot.Q_MIN_RAD),
                      max_joint_speed_rad_s=4.0)
    assert g.upper_leg_m == robot.UPPER_LEG_M and g.max_joint_speed_rad_s == 4.0


@pytest.mark.parametrize("field, value", [
    ("vx", float("nan")), ("vy", float("inf")), ("yaw_rate", "1"), ("body_height", -0.1),
    ("pitch", None), ("roll", True),
])
def test_motion_command_rejects_bad_values(field, value):
    with pytest.raises(InvalidCommand) as e:
        MotionCommand(**{field: value})
    assert e.value.field == field
    assert isinstance(e.value, PupperError) and isinstance(e.value, ValueError)
    assert field in str(e.value)


def test_step_requires_a_motion_command():
    p = TrotPlanner()
    with pytest.raises(InvalidCommand) as e:
        p.step((0.1, 0.0, 0.0))
    assert e.value.field == "command"
