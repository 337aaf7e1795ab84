"""The planner's leg kinematics (the firmware's, plus workspace clamping, joint limits and
joint velocities): golden poses, FK/IK round trips, clamping properties."""
import math

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from firmware_py import kinematics, robot
from host_sdk.planner.config import UnreachableTarget
from host_sdk.planner.ik import (joint_velocities, limit_to_joints, solve3, solve_leg,
                                 workspace_point)

legs = st.integers(0, 3)
q_abd = st.floats(-0.78, 0.78)
q_hip = st.floats(-1.2, 2.0)
q_knee = st.floats(-2.8, -0.08)
coordinate = st.floats(-0.6, 0.6)

L1 = 0.08            # upper leg (m), Pupper v2
L2 = 0.11            # lower leg
D = 0.0395           # abduction offset


def _sagittal_z(qh, qk):
    return -L1 * math.cos(qh) - L2 * math.cos(qh + qk)


def _hip_distances(leg, x, y, z):
    """(distance from the abduction axis, hip-to-foot distance in the sagittal plane)."""
    ox, oy, oz = robot.LEG_ORIGINS_M[leg]
    axis = math.hypot(y - oy, z - oz)
    return axis, math.sqrt(max(axis * axis - D * D, 0.0) + (x - ox) ** 2)


def test_golden_poses():
    # Leg hanging straight: foot below the hip, hip 0.0395 m outboard of the abduction axis.
    for leg in range(4):
        ox, oy, _ = robot.LEG_ORIGINS_M[leg]
        side = robot.LEG_SIDES[leg]
        qa, qh, qk, cl = solve_leg(leg, ox, oy + side * D, -(L1 + L2))
        assert not cl
        assert (qa, qh, qk) == pytest.approx((0.0, 0.0, 0.0), abs=1e-7)
    # Knee bent back 90 deg: lower leg points forward (+x) -> foot at hip + (0.11, 0, -0.08).
    qa, qh, qk, _ = solve_leg(0, 0.10 + L2, -0.047 - D, -L1)
    assert (qa, qh, qk) == pytest.approx((0.0, 0.0, -math.pi / 2), abs=1e-9)
    # Abduction 90 deg on the left front leg: (y, z) = Rx(pi/2) (0.0395, -0.19) = (0.19, 0.0395).
    qa, qh, qk, _ = solve_leg(1, 0.10, 0.047 + 0.19, D)
    assert (qa, qh, qk) == pytest.approx((math.pi / 2, 0.0, 0.0), abs=1e-6)


@given(legs, q_abd, q_hip, q_knee)
def test_fk_ik_round_trip(leg, qa, qh, qk):
    target = kinematics.leg_fk(leg, qa, qh, qk)
    qa2, qh2, qk2, cl = solve_leg(leg, *target)
    assert cl is False
    assert kinematics.leg_fk(leg, qa2, qh2, qk2) == pytest.approx(target, abs=1e-12)
    assume(_sagittal_z(qh, qk) < -0.01)          # the IK's branch: foot below the hip
    assert (qa2, qh2, qk2) == pytest.approx((qa, qh, qk), abs=1e-8)


@given(legs, st.floats(-0.12, 0.12), st.floats(-0.12, 0.12), st.floats(-0.18, -0.06))
def test_reachable_box_round_trip(leg, dx, dy, z):
    ox, oy, _ = robot.LEG_ORIGINS_M[leg]
    target = (ox + dx, oy + robot.LEG_SIDES[leg] * D + dy, z)
    _, reach = _hip_distances(leg, *target)
    assume(0.05 < reach < 0.185)
    qa, qh, qk, cl = solve_leg(leg, *target)
    assert not cl
    assert qk <= 0.0
    assert kinematics.leg_fk(leg, qa, qh, qk) == pytest.approx(target, abs=1e-12)


@given(legs, coordinate, coordinate, coordinate)
def test_workspace_point_is_reachable_and_keeps_reachable_targets(leg, x, y, z):
    p = workspace_point(leg, x, y, z)
    q = kinematics.leg_ik(leg, *p)                 # never raises
    assert kinematics.leg_fk(leg, *q) == pytest.approx(p, abs=1e-9)
    axis, reach = _hip_distances(leg, x, y, z)
    if axis > D * 1.001 and abs(L2 - L1) * 1.001 < reach < (L1 + L2) * 0.999:
        assert p == pytest.approx((x, y, z), abs=1e-15)
    qa, qh, qk, cl = solve_leg(leg, x, y, z)
    assert kinematics.leg_fk(leg, qa, qh, qk) == pytest.approx(p, abs=1e-9)


@given(legs, st.floats(-0.3, 0.3), st.floats(-math.pi, math.pi), st.floats(0.2, 0.6))
def test_too_far_targets_clamp_to_the_stretched_leg_in_their_direction(leg, dx, angle, r):
    # A target beyond the reach, given by its sagittal offset dx and distance from the
    # axis r at angle ``angle`` in the y-z plane.
    ox, oy, oz = robot.LEG_ORIGINS_M[leg]
    target = (ox + dx, oy + r * math.cos(angle), oz + r * math.sin(angle))
    qa, qh, qk, cl = solve_leg(leg, *target)
    assert cl is True
    assert qk == pytest.approx(0.0, abs=1e-3)                 # knee straight
    foot = kinematics.leg_fk(leg, qa, qh, qk)
    assert _hip_distances(leg, *foot)[1] == pytest.approx(L1 + L2, abs=1e-9)
    # The abduction angle is the target's: the foot is in the target's sagittal plane,
    # and the hip-to-foot direction in it is the hip-to-target direction.
    assert qa == pytest.approx(kinematics.leg_ik(leg, *workspace_point(leg, *target))[0])
    hip_rotation = math.atan2(-dx, math.sqrt(r * r - D * D))
    assert qh == pytest.approx(hip_rotation, abs=1e-3)


def test_golden_clamps():
    # Straight below the FR hip, 0.5 m down: the stretched leg points straight down.
    far = (0.10, -0.047 - D, -0.5)
    qa, qh, qk, cl = solve_leg(0, *far)
    assert cl
    assert (qa, qh, qk) == pytest.approx((0.0, 0.0, 0.0), abs=1e-4)
    assert kinematics.leg_fk(0, qa, qh, qk) == pytest.approx((0.10, -0.047 - D, -0.19),
                                                             abs=1e-9)
    # 0.01 m below the FR hip: fully folded knee, foot 0.03 m below the hip.
    near = (0.10, -0.047 - D, -0.01)
    qa, qh, qk, cl = solve_leg(0, *near)
    assert cl and qk == pytest.approx(-math.pi, abs=1e-4)
    assert kinematics.leg_fk(0, qa, qh, qk) == pytest.approx((0.10, -0.047 - D, -0.03),
                                                             abs=1e-9)
    # On the abduction axis: pushed out to the hip circle, then folded.
    qa, qh, qk, cl = solve_leg(0, 0.10, -0.047, 0.0)
    assert cl
    axis, reach = _hip_distances(0, *kinematics.leg_fk(0, qa, qh, qk))
    assert reach == pytest.approx(L2 - L1, abs=1e-9)


def test_strict_raises_naming_leg_and_target():
    far = (0.10, -0.0865, -0.5)
    with pytest.raises(UnreachableTarget) as e:
        solve_leg(0, *far, strict=True)
    assert e.value.leg == 0 and e.value.target == far and "out of reach" in str(e.value)
    with pytest.raises(UnreachableTarget) as e:
        solve_leg(2, -0.10, -0.047, 0.0, strict=True)
    assert e.value.leg == 2 and "inside the abduction offset" in str(e.value)


def test_limit_to_joints_clips_and_moves_the_foot():
    lo = (-0.5, -1.0, -2.0)
    hi = (0.5, 1.0, -0.5)
    qa, qh, qk, x, y, z = limit_to_joints(1, 0.7, -1.5, -0.2, lo, hi)
    assert (qa, qh, qk) == (0.5, -1.0, -0.5)
    assert (x, y, z) == kinematics.leg_fk(1, 0.5, -1.0, -0.5)
    assert limit_to_joints(1, 0.1, 0.2, -1.0, lo, hi)[:3] == (0.1, 0.2, -1.0)
    with pytest.raises(UnreachableTarget) as e:
        limit_to_joints(1, 0.7, 0.2, -1.0, lo, hi, strict=True, target=(0.1, 0.2, -0.1))
    assert e.value.leg == 1 and e.value.target == (0.1, 0.2, -0.1)
    assert "outside the joint limits" in str(e.value)


def test_solve3():
    m = ((2.0, 1.0, 0.0), (1.0, 3.0, 1.0), (0.0, 1.0, 4.0))
    x = (0.3, -1.2, 2.5)
    b = tuple(sum(m[r][c] * x[c] for c in range(3)) for r in range(3))
    assert solve3(m, b) == pytest.approx(x, abs=1e-12)
    assert solve3(((1, 2, 3), (2, 4, 6), (0, 1, 1)), (1, 2, 3)) is None


@given(legs, q_abd, q_hip, q_knee, st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
def test_joint_velocities_move_the_foot_at_the_velocity(leg, qa, qh, qk, wa, wh, wk):
    # Golden by central differences of the FK: the foot velocity of joint rates w, then
    # joint_velocities must give w back.
    eps = 1e-6
    plus = kinematics.leg_fk(leg, qa + eps * wa, qh + eps * wh, qk + eps * wk)
    minus = kinematics.leg_fk(leg, qa - eps * wa, qh - eps * wh, qk - eps * wk)
    v = tuple((p - m) / (2 * eps) for p, m in zip(plus, minus))
    assume(abs(math.sin(qk)) > 0.1)                # away from the straight/folded knee
    assert joint_velocities(leg, qa, qh, qk, v, 100.0) == pytest.approx((wa, wh, wk),
                                                                        abs=1e-5)


def test_joint_velocities_bounded_and_zero_when_singular():
    v = (0.0, 0.0, -5.0)
    dq = joint_velocities(0, 0.0, 0.8, -1.4, v, 3.0)
    assert max(abs(w) for w in dq) == 3.0
    assert joint_velocities(0, 0.0, 0.0, 0.0, (0.1, 0.0, 0.0), 3.0) == (0.0, 0.0, 0.0)


@given(legs, st.floats(-math.pi, math.pi), st.floats(-1.0, 1.0), st.sampled_from(
    [1.0 - 1e-15, 1.0, 1.0 + 1e-15, 1.0 + 1e-12]),
       st.sampled_from(["stretched", "folded", "offset"]))
def test_targets_on_the_workspace_boundary_never_fail(leg, angle, sagittal, scale, where):
    # Targets within rounding of the boundary: solve_leg either solves them or clamps them,
    # and the clamped foot is where the workspace point is.
    ox, oy, oz = robot.LEG_ORIGINS_M[leg]
    if where == "offset":             # on the hip circle around the abduction axis
        r = D * scale
        target = (ox + 0.05 + 0.1 * abs(sagittal), oy + r * math.cos(angle),
                  oz + r * math.sin(angle))
    else:
        reach = (L1 + L2 if where == "stretched" else L2 - L1) * scale
        theta = sagittal * math.pi
        x, zs = reach * math.sin(theta), -reach * math.cos(theta)
        side = robot.LEG_SIDES[leg] * D
        target = (ox + x, oy + side * math.cos(angle) - zs * math.sin(angle),
                  oz + side * math.sin(angle) + zs * math.cos(angle))
    qa, qh, qk, cl = solve_leg(leg, *target)
    foot = kinematics.leg_fk(leg, qa, qh, qk)
    assert foot == pytest.approx(target, abs=1e-6)
