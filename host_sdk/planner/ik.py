"""The planner's leg kinematics: the firmware's (``firmware_py.kinematics``) plus what a
planner needs on top of it.

The inverse kinematics, forward kinematics and Jacobian are the firmware's functions, called
as they are (so the planner's joint targets are exactly the angles the firmware would solve
for the same foot positions). Added here, built on them:

- ``workspace_point``: an out-of-reach target moved onto the reachable set (a planner keeps
  going where the firmware's ``leg_ik`` raises);
- ``solve_leg``: the firmware's IK, or the IK of the workspace point with ``clamped = True``
  (or ``UnreachableTarget`` when ``strict``);
- ``limit_to_joints``: angles clipped to the joint limits and the foot moved to where they
  put it;
- ``joint_velocities``: J(q)^-1 v with the firmware's Jacobian, bounded per joint.

Conventions (``firmware_py.robot``): q = 0 leg straight down; abduction about +x, hip and
knee about +y; knee-backward branch (knee <= 0). The leg dimensions are the robot
description's; ``RobotGeometry`` carries the joint limits and the speed bound.
"""
import math

from firmware_py import kinematics, robot
from host_sdk.planner.config import UnreachableTarget

#: Relative margin by which ``workspace_point`` stays inside the workspace boundary, so the
#: firmware's IK accepts the point despite rounding (1e-12 of 0.19 m: 0.2 pm).
WORKSPACE_MARGIN = 1e-12

#: Depth (m) below the hip circle to which ``workspace_point`` pushes a target that lies
#: within the abduction offset of the abduction axis (where the leg's sagittal plane is
#: undefined): small enough not to move the foot, large enough to fix the plane.
MIN_SAGITTAL_DEPTH_M = 1e-6

_MAX_REACH_M = (robot.UPPER_LEG_M + robot.LOWER_LEG_M) * (1.0 - WORKSPACE_MARGIN)
_MIN_REACH_M = abs(robot.UPPER_LEG_M - robot.LOWER_LEG_M) * (1.0 + WORKSPACE_MARGIN)
_MIN_AXIS_DISTANCE_M = math.sqrt(robot.ABDUCTION_OFFSET_M ** 2 + MIN_SAGITTAL_DEPTH_M ** 2)


def workspace_point(leg, x, y, z):
    """The reachable point closest in direction to target (x, y, z) of ``leg`` (body frame).

    Seen from the abduction axis, a target closer than the abduction offset is pushed
    radially out to just beyond it (``MIN_SAGITTAL_DEPTH_M`` below the hip; straight down
    if it lies on the axis). Then, in the leg's sagittal
    plane (which the abduction angle fixes), the hip-to-target vector is scaled to the
    reach of the leg: at most fully stretched, at least fully folded. The abduction angle
    is unchanged, so the foot stays in the plane the target asked for.
    """
    o = robot.LEG_ORIGINS_M[leg]
    rx = x - o[0]
    ry = y - o[1]
    rz = z - o[2]
    axis2 = ry * ry + rz * rz
    min_axis = _MIN_AXIS_DISTANCE_M
    if axis2 < min_axis * min_axis:
        if axis2 == 0.0:
            ry, rz = 0.0, -min_axis
        else:
            scale = min_axis / math.sqrt(axis2)
            ry *= scale
            rz *= scale
        axis2 = ry * ry + rz * rz
    offset = robot.ABDUCTION_OFFSET_M
    sagittal_z = -math.sqrt(max(axis2 - offset * offset, 0.0))
    side_offset = robot.LEG_SIDES[leg] * offset
    # (ry, rz) = Rx(q_abd) (side_offset, sagittal_z): the sagittal plane's unit z axis is
    # (-sin q_abd, cos q_abd) with these cosine and sine.
    cos_abd = (side_offset * ry + sagittal_z * rz) / axis2
    sin_abd = (side_offset * rz - sagittal_z * ry) / axis2
    reach = math.sqrt(rx * rx + sagittal_z * sagittal_z)
    target_reach = min(max(reach, _MIN_REACH_M), _MAX_REACH_M)
    if reach == 0.0:
        delta_z = -target_reach - sagittal_z
    else:
        k = target_reach / reach
        rx *= k
        delta_z = (k - 1.0) * sagittal_z
    return (o[0] + rx, o[1] + ry - delta_z * sin_abd, o[2] + rz + delta_z * cos_abd)


def solve_leg(leg, x, y, z, strict=False):
    """Joint angles ``(q_abd, q_hip, q_knee, clamped)`` placing ``leg``'s foot at (x, y, z).

    Reachable: ``firmware_py.kinematics.leg_ik``, ``clamped = False``. Out of reach: the
    angles of ``workspace_point`` with ``clamped = True``, or, when ``strict``,
    ``UnreachableTarget`` naming the leg and target.
    """
    try:
        qa, qh, qk = kinematics.leg_ik(leg, x, y, z)
        return (qa, qh, qk, False)
    except ValueError as e:
        if strict:
            raise UnreachableTarget(str(e), leg=leg, target=(x, y, z)) from None
    qa, qh, qk = kinematics.leg_ik(leg, *workspace_point(leg, x, y, z))
    return (qa, qh, qk, True)


def limit_to_joints(leg, qa, qh, qk, q_min, q_max, strict=False, target=None):
    """``(q_abd, q_hip, q_knee, x, y, z)``: the angles clipped to ``q_min`` / ``q_max`` (3 each)
    and the foot where the clipped angles put it (``firmware_py.kinematics.leg_fk``).

    When ``strict`` and an angle is outside its limits: ``UnreachableTarget`` naming the leg,
    the ``target`` foot position and the angles.
    """
    q = [min(max(v, q_min[j]), q_max[j]) for j, v in enumerate((qa, qh, qk))]
    if strict and q != [qa, qh, qk]:
        raise UnreachableTarget(
            "leg %d target (%g, %g, %g) needs joint angles (%g, %g, %g) outside the joint "
            "limits" % ((leg,) + tuple(target) + (qa, qh, qk)), leg=leg, target=target)
    x, y, z = kinematics.leg_fk(leg, q[0], q[1], q[2])
    return (q[0], q[1], q[2], x, y, z)


def solve3(m, b):
    """Solve the 3x3 system m x = b (Cramer's rule); None when m is (near) singular."""
    (a, bb, c), (d, e, f), (g, h, i) = m
    co0 = e * i - f * h
    co1 = f * g - d * i
    co2 = d * h - e * g
    det = a * co0 + bb * co1 + c * co2
    if abs(det) < 1e-12:
        return None
    inv = 1.0 / det
    x, y, z = b
    return ((co0 * x + (c * h - bb * i) * y + (bb * f - c * e) * z) * inv,
            (co1 * x + (a * i - c * g) * y + (c * d - a * f) * z) * inv,
            (co2 * x + (bb * g - a * h) * y + (a * e - bb * d) * z) * inv)


def joint_velocities(leg, qa, qh, qk, foot_velocity, max_speed_rad_s, scratch=None):
    """Joint velocities (3, rad/s) moving ``leg``'s foot at ``foot_velocity`` (m/s, body
    frame) at angles q: J(q)^-1 v with the firmware's Jacobian, each bounded to
    +-``max_speed_rad_s``; zeros at a singular pose. ``scratch``: an optional list of >= 12
    floats for ``kinematics.leg_fk_jac`` to write into.
    """
    j = scratch if scratch is not None else [0.0] * 12
    kinematics.leg_fk_jac(leg, qa, qh, qk, j)
    sol = solve3(((j[3], j[4], j[5]), (j[6], j[7], j[8]), (j[9], j[10], j[11])), foot_velocity)
    if sol is None:
        return (0.0, 0.0, 0.0)
    lo = -max_speed_rad_s
    return (min(max(sol[0], lo), max_speed_rad_s), min(max(sol[1], lo), max_speed_rad_s),
            min(max(sol[2], lo), max_speed_rad_s))
