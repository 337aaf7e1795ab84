"""TrotPlanner behaviour: velocity tracking, yaw, symmetry, limits, tilt, determinism."""
import math
import random

import numpy as np
import pytest

from firmware_py import kinematics
from host_sdk.planner import (GaitConfig, MotionCommand, PlannerConfig, TrotPlanner,
                              UnreachableTarget)

FR, FL, BR, BL = range(4)
DTS = [0.01, 0.001]


def _planner(dt, **kw):
    return TrotPlanner(PlannerConfig(dt_s=dt, **kw))


@pytest.mark.parametrize("dt", DTS)
def test_stance_feet_move_at_minus_v(dt):
    p = _planner(dt)
    cmd = MotionCommand(vx=0.3, vy=-0.2)
    prev = p.last_output
    for _ in range(2 * p.gait.cycle_ticks):
        o = p.step(cmd)
        for leg in range(4):
            if o.contacts[leg]:
                d = [(o.foot_positions[leg][i] - prev.foot_positions[leg][i]) / dt
                     for i in range(2)]
                assert d == pytest.approx([-0.3, 0.2], abs=1e-9)
                assert o.foot_velocities[leg][:2] == pytest.approx((-0.3, 0.2), abs=1e-12)
                assert o.foot_velocities[leg][2] == pytest.approx(0.0, abs=1e-12)
        prev = o


@pytest.mark.parametrize("dt", DTS)
@pytest.mark.parametrize("vx, vy", [(0.4, 0.0), (-0.25, 0.3), (0.0, -0.5)])
def test_cycle_average_stance_velocity_equals_minus_command(dt, vx, vy):
    p = _planner(dt)
    cmd = MotionCommand(vx=vx, vy=vy)
    n = p.gait.cycle_ticks
    outs = [p.step(cmd) for _ in range(3 * n + 1)]
    # Steady state: the feet repeat every cycle.
    for k in range(2 * n, 3 * n):
        for leg in range(4):
            assert outs[k].foot_positions[leg] == pytest.approx(
                outs[k - n].foot_positions[leg], abs=1e-12)
    total = [0.0, 0.0]
    count = 0
    for k in range(2 * n + 1, 3 * n + 1):
        for leg in range(4):
            if outs[k].contacts[leg]:
                for i in range(2):
                    total[i] += (outs[k].foot_positions[leg][i]
                                 - outs[k - 1].foot_positions[leg][i]) / dt
                count += 1
    assert count == 4 * p.gait.stance_ticks(0)
    assert [t / count for t in total] == pytest.approx([-vx, -vy], abs=1e-9)
    # Body speed over the ground = stride length / cycle time: each foot advances
    # v * cycle per swing, so the body does too.
    lo = [o.foot_positions[FR] for o in outs[2 * n:3 * n] if o.contacts[FR]]
    # With alpha = 0.5 the stance is centred on the default stance.
    mid = [(lo[0][i] + lo[-1][i]) / 2 for i in range(2)]
    x0, y0 = p.config.default_stance_m[FR][:2]
    T = p.gait.stance_ticks(FR) * dt
    assert mid == pytest.approx([x0 - vx * dt / 2, y0 - vy * dt / 2], abs=1e-12)
    assert lo[0][0] - lo[-1][0] == pytest.approx(vx * (T - dt), abs=1e-12)


@pytest.mark.parametrize("dt", DTS)
def test_yaw_rotates_stance_feet_about_body_z(dt):
    p = _planner(dt)
    w = 1.2
    cmd = MotionCommand(yaw_rate=w)
    prev = p.last_output
    for _ in range(2 * p.gait.cycle_ticks):
        o = p.step(cmd)
        for leg in range(4):
            if o.contacts[leg]:
                x0, y0, _ = prev.foot_positions[leg]
                x1, y1, _ = o.foot_positions[leg]
                assert math.hypot(x1, y1) == pytest.approx(math.hypot(x0, y0), abs=1e-12)
                dth = math.atan2(y1, x1) - math.atan2(y0, x0)
                assert dth == pytest.approx(-w * dt, abs=1e-12)
                # Velocity = -omega x p.
                assert o.foot_velocities[leg][:2] == pytest.approx((w * y1, -w * x1), abs=1e-12)
        prev = o
    # Touchdown = Rz(beta * T_stance * w) * default stance.
    o = p.step(cmd)
    while not (not o.contacts[FR] and p.gait.swing_progress(FR, o.tick) == 1.0):
        o = p.step(cmd)
    th = 0.5 * 0.25 * w
    x, y = p.config.default_stance_m[FR][:2]
    assert o.foot_positions[FR][:2] == pytest.approx(
        (x * math.cos(th) - y * math.sin(th), x * math.sin(th) + y * math.cos(th)), abs=1e-12)


@pytest.mark.parametrize("dt", DTS)
def test_left_right_mirror_symmetry(dt):
    cmds = [MotionCommand(0.3, 0.15, 0.7, 0.13, 0.05, 0.08),
            MotionCommand(-0.2, -0.3, -1.1, 0.15, -0.04, -0.1)]
    a = _planner(dt)
    b = _planner(dt)
    half = a.gait.cycle_ticks // 2
    b.reset(tick=half)               # the mirrored leg swings half a cycle later
    mirror_leg = (FL, FR, BL, BR)
    for k in range(3 * a.gait.cycle_ticks):
        c = cmds[(k // 55) % 2]
        oa = a.step(c)
        ob = b.step(c.mirrored())
        for leg in range(4):
            m = mirror_leg[leg]
            assert oa.contacts[leg] == ob.contacts[m]
            x, y, z = ob.foot_positions[m]
            assert oa.foot_positions[leg] == pytest.approx((x, -y, z), abs=1e-12)
            vx, vy, vz = ob.foot_velocities[m]
            assert oa.foot_velocities[leg] == pytest.approx((vx, -vy, vz), abs=1e-9)
            qa, qh, qk = ob.joint_angles[3 * m:3 * m + 3]
            assert oa.joint_angles[3 * leg:3 * leg + 3] == pytest.approx((-qa, qh, qk),
                                                                         abs=1e-9)


def test_commands_are_clipped_to_limits():
    p = _planner(0.01)
    o = p.step(MotionCommand(vx=3.0, vy=-2.0, yaw_rate=9.0, body_height=0.5, pitch=1.2,
                             roll=-1.0))
    c = o.command
    assert (c.vx, c.vy, c.yaw_rate) == (0.6, -0.6, 2.5)
    assert c.body_height == 0.17
    assert c.pitch == pytest.approx(math.radians(30)) and c.roll == pytest.approx(-math.radians(30))
    assert p.clip(MotionCommand(vx=-1.0, body_height=0.01)).vx == -0.6
    assert p.clip(MotionCommand(body_height=0.01)).body_height == 0.10
    assert p.clip(MotionCommand()).body_height == 0.14
    # The clipped values are what moves the feet.
    q = _planner(0.01)
    q.step(MotionCommand(vx=0.6, vy=-0.6, yaw_rate=2.5, body_height=0.17, pitch=c.pitch,
                         roll=c.roll))
    p2 = _planner(0.01)
    o2 = p2.step(MotionCommand(vx=3.0, vy=-2.0, yaw_rate=9.0, body_height=0.5, pitch=1.2,
                               roll=-1.0))
    assert o2.foot_positions == q.last_output.foot_positions
    p3 = _planner(0.01, max_vx_m_s=0.2, max_vy_m_s=0.0)
    o3 = p3.step(MotionCommand(vx=1.0, vy=1.0))
    assert o3.foot_velocities[FR][:2] == pytest.approx((-0.2, 0.0), abs=1e-12)


@pytest.mark.parametrize("dt", DTS)
def test_body_height_first_order_lag(dt):
    p = _planner(dt)
    cmd = MotionCommand(body_height=0.12)
    k = round(0.02 / dt)                       # one time constant; FR stays in stance
    for _ in range(k):
        o = p.step(cmd)
    assert all(o.contacts[leg] for leg in (FR, BL))
    expected = -0.12 + (-0.14 + 0.12) * math.exp(-1.0)
    assert o.foot_positions[FR][2] == pytest.approx(expected, abs=1e-12)
    assert o.body_height_m == pytest.approx(-expected, abs=1e-12)
    assert o.foot_velocities[FR][2] == pytest.approx((-0.12 - expected) / 0.02, abs=1e-9)
    for _ in range(4 * p.gait.cycle_ticks):
        o = p.step(cmd)
    for leg in range(4):
        if o.contacts[leg]:
            assert o.foot_positions[leg][2] == pytest.approx(-0.12, abs=1e-9)


def test_pitch_and_roll_rotate_the_feet():
    p = _planner(0.01)
    level = p.step(MotionCommand()).foot_positions
    p.reset()
    pitch, roll = 0.2, -0.15
    o = p.step(MotionCommand(pitch=pitch, roll=roll))
    # Independent: feet in the tilted body frame = Rb^T p with Rb = Ry(pitch) Rx(roll).
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    rb = ry @ rx
    for leg in range(4):
        assert o.foot_positions[leg] == pytest.approx(tuple(rb.T @ np.array(level[leg])),
                                                      abs=1e-12)
    # Nose down (positive pitch): front feet higher in the body frame than rear feet.
    p.reset()
    o = p.step(MotionCommand(pitch=0.2))
    assert o.foot_positions[FR][2] > o.foot_positions[BR][2] + 0.03
    # Left side up (positive roll): left feet lower in the body frame.
    p.reset()
    o = p.step(MotionCommand(roll=0.2))
    assert o.foot_positions[FL][2] < o.foot_positions[FR][2] - 0.03
    # The level-frame state is untouched by the tilt.
    assert p.feet_level[FR] == pytest.approx(level[FR], abs=1e-12)


def test_velocities_match_finite_differences_at_1khz():
    dt = 0.001
    p = _planner(dt)
    cmd = MotionCommand(0.3, 0.1, 0.6, 0.13, 0.05, -0.03)
    outs = [p.step(cmd) for _ in range(900)]
    for k in range(500, 899):
        a, b = outs[k], outs[k + 1]
        for leg in range(4):
            if a.contacts[leg] != b.contacts[leg]:
                continue
            fd = [(b.foot_positions[leg][i] - a.foot_positions[leg][i]) / dt for i in range(3)]
            avg = [(a.foot_velocities[leg][i] + b.foot_velocities[leg][i]) / 2 for i in range(3)]
            assert fd == pytest.approx(avg, abs=2e-3)


def test_joint_targets_solve_the_jacobian():
    dt = 0.001
    p = _planner(dt)
    cmd = MotionCommand(0.3, -0.1, 0.5, 0.14, 0.03, 0.02)
    prev = None
    for k in range(600):
        o = p.step(cmd)
        t = p.joint_targets()
        assert t.q_ref == o.joint_angles
        for leg in range(4):
            jac = kinematics.leg_jacobian(leg, *o.joint_angles[3 * leg:3 * leg + 3])
            dq = t.dq_ref[3 * leg:3 * leg + 3]
            v = [sum(jac[r][c] * dq[c] for c in range(3)) for r in range(3)]
            assert v == pytest.approx(list(o.foot_velocities[leg]), abs=1e-9)
            if prev is not None and o.contacts[leg] and prev.contacts[leg] and k > 300:
                fd = [(o.joint_angles[3 * leg + j] - prev.joint_angles[3 * leg + j]) / dt
                      for j in range(3)]
                assert fd == pytest.approx(list(dq), abs=0.02)
        prev = o
    r_ref, v_ref = p.cartesian_targets()
    assert r_ref == o.foot_positions and v_ref == o.foot_velocities
    p.reset()
    assert p.joint_targets().dq_ref == (0.0,) * 12


def test_deterministic_and_reset_replays():
    rng = random.Random(7)
    cmds = [MotionCommand(rng.uniform(-0.7, 0.7), rng.uniform(-0.7, 0.7), rng.uniform(-3, 3),
                          rng.uniform(0.1, 0.16), rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2))
            for _ in range(30)]
    seq = [cmds[k // 13] for k in range(13 * 30)]

    def trace(pl):
        return [(o.tick, o.contacts, o.foot_positions, o.foot_velocities, o.joint_angles,
                 o.clamped) for o in (pl.step(c) for c in seq)]

    a = _planner(0.01)
    b = _planner(0.01)
    ta = trace(a)
    assert ta == trace(b)
    a.reset()
    assert trace(a) == ta
    assert a.tick == len(seq) and a.time_s == pytest.approx(len(seq) * 0.01)


@pytest.mark.parametrize("dt", DTS)
def test_agrees_with_numpy_reference(dt):
    from benchmarks.planner import NumpyReferencePlanner
    cfg = PlannerConfig(dt_s=dt)
    p = TrotPlanner(cfg)
    r = NumpyReferencePlanner(cfg)
    rng = random.Random(3)
    cmd = MotionCommand()
    for k in range(3 * p.gait.cycle_ticks):
        if k % 31 == 0:
            # Moderate changes: abrupt reversals at full speed drive stance feet out of
            # reach (in the original controller too); the comparison is about reachable poses.
            cmd = MotionCommand(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3),
                                rng.uniform(-1.0, 1.0), rng.uniform(0.12, 0.15),
                                rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1))
        o = p.step(cmd)
        assert not any(o.clamped)
        final, vel, contacts, q = r.step(cmd)
        assert tuple(int(c) for c in contacts) == o.contacts
        np.testing.assert_allclose(np.array(o.foot_positions).T, final, atol=1e-12)
        np.testing.assert_allclose(np.array(o.foot_velocities).T, vel, atol=1e-9)
        np.testing.assert_allclose(np.array(o.joint_angles).reshape(4, 3).T, q, atol=1e-10)


def test_same_trajectory_at_100hz_and_1khz():
    slow = _planner(0.01)
    fast = _planner(0.001)
    cmd = MotionCommand(vx=0.4, vy=-0.2, body_height=0.12, pitch=0.05)
    fast_out = {}
    for _ in range(800):
        o = fast.step(cmd)
        fast_out[round(o.time_s, 6)] = o
    for _ in range(80):
        o = slow.step(cmd)
        f = fast_out[round(o.time_s, 6)]
        assert o.contacts == f.contacts
        for leg in range(4):
            assert o.foot_positions[leg] == pytest.approx(f.foot_positions[leg], abs=1e-9)


@pytest.mark.parametrize("gait", [GaitConfig.walk(), GaitConfig.pace(), GaitConfig.bound(),
                                  GaitConfig.pronk(), GaitConfig.stand()])
def test_other_gaits_run_and_track_velocity(gait):
    p = _planner(0.01, gait=gait)
    cmd = MotionCommand(vx=0.2, vy=0.05)
    prev = p.last_output
    for _ in range(3 * p.gait.cycle_ticks + 5):
        o = p.step(cmd)
        assert not any(o.clamped)
        for leg in range(4):
            if o.contacts[leg]:
                if prev.contacts[leg] or gait.name == "stand":
                    assert o.foot_velocities[leg][:2] == pytest.approx((-0.2, -0.05), abs=1e-12)
            else:
                assert o.foot_positions[leg][2] >= -0.14 - 1e-12
        prev = o


@pytest.mark.parametrize("dt", DTS)
def test_extreme_commands_stay_within_joint_limits_and_consistent(dt):
    from firmware_py import robot
    p = _planner(dt)
    n = p.gait.cycle_ticks
    for vx in (-0.6, 0.6):
        for vy in (-0.6, 0.0, 0.6):
            for w in (-2.5, 2.5):
                for h in (0.10, 0.17):
                    p.reset()
                    cmd = MotionCommand(vx, vy, w, h, 0.3, -0.3)
                    for k in range(2 * n):
                        o = p.step(cmd)
                        if k % 7 and dt < 0.01:
                            continue
                        for j, q in enumerate(o.joint_angles):
                            assert robot.Q_MIN_RAD[j] <= q <= robot.Q_MAX_RAD[j]
                        for leg in range(4):
                            # foot_positions is always where joint_angles put the foot.
                            fk = kinematics.leg_fk(leg, *o.joint_angles[3 * leg:3 * leg + 3])
                            assert fk == pytest.approx(o.foot_positions[leg], abs=1e-9)


def test_joint_limits_clip_angles_and_move_the_foot():
    from host_sdk.planner import RobotGeometry
    g = RobotGeometry()
    q_min = list(g.q_min_rad)
    q_min[2] = -1.0                            # FR knee may not fold beyond -1 rad
    tight = RobotGeometry(q_min_rad=q_min)
    p = _planner(0.01, geometry=tight)
    o = p.step(MotionCommand())
    assert o.clamped == (True, False, False, False)
    assert o.joint_angles[2] == -1.0
    assert kinematics.leg_fk(0, *o.joint_angles[0:3]) == pytest.approx(o.foot_positions[0],
                                                                       abs=1e-12)
    assert p.feet_level[FR][2] == pytest.approx(-0.14)      # the plan is unchanged
    with pytest.raises(UnreachableTarget):
        TrotPlanner(PlannerConfig(geometry=tight, clamp_unreachable=False))


def test_out_of_reach_is_clamped_or_raises():
    far = ((0.30, -0.10, -0.14), (0.30, 0.10, -0.14), (-0.095, -0.10, -0.14),
           (-0.095, 0.10, -0.14))
    p = _planner(0.01, default_stance_m=far)
    o = p.step(MotionCommand())
    assert o.clamped == (True, True, False, False)
    for leg in (FR, FL):
        # The front feet reach 0.2 m ahead of their hips at 0.14 m down: out of the 0.19 m
        # reach. Clamped: the leg stretched toward the target, and the reported foot is
        # where the angles put it.
        x, y, z = o.foot_positions[leg]
        qa, qh, qk = o.joint_angles[3 * leg:3 * leg + 3]
        assert kinematics.leg_fk(leg, qa, qh, qk) == (x, y, z)
        # Target relative to the abduction axis: (0.20, -+0.053, -0.14); its sagittal plane
        # is at abduction atan2(rz, ry) - atan2(-depth, side * 0.0395), with depth the
        # distance below the hip in that plane.
        side = -1.0 if leg == FR else 1.0
        ry = side * 0.053
        depth = math.sqrt(ry * ry + 0.14 ** 2 - 0.0395 ** 2)
        assert qa == pytest.approx(math.atan2(-0.14, ry) - math.atan2(-depth, side * 0.0395),
                                   abs=1e-9)
        # In that plane the stretched leg (0.19 m) points from the hip at the target.
        assert qk == pytest.approx(0.0, abs=1e-5)
        assert qh == pytest.approx(math.atan2(-0.20, depth), abs=1e-5)
        assert math.dist((x, y, z), far[leg]) == pytest.approx(math.hypot(0.20, depth) - 0.19,
                                                               abs=1e-9)
        assert p.joint_targets(o).dq_ref[3 * leg:3 * leg + 3] == (0.0, 0.0, 0.0)
    with pytest.raises(UnreachableTarget) as e:
        TrotPlanner(PlannerConfig(default_stance_m=far, clamp_unreachable=False))
    assert e.value.leg == 0


def test_reset_sets_tick_and_height():
    p = _planner(0.01)
    p.reset(tick=17, body_height_m=0.12)
    assert p.tick == 17
    assert p.last_output.contacts == (1, 1, 1, 1)
    assert all(f[2] == pytest.approx(-0.12) for f in p.last_output.foot_positions)
    o = p.step(MotionCommand(body_height=0.12))
    assert o.tick == 17 and o.contacts == p.gait.contacts(17)
    assert o.time_s == pytest.approx(0.18)


def test_outputs_are_valid_sdk_commands():
    from host_sdk.commands import CartesianImpedanceCommand, JointPDCommand
    p = _planner(0.01)
    for cmd in (MotionCommand(0.6, 0.6, 2.5, 0.17, 0.5, 0.5),
                MotionCommand(-0.6, -0.6, -2.5, 0.10, -0.5, -0.5), MotionCommand(0.3)):
        p.reset()
        for _ in range(90):
            o = p.step(cmd)
            t = p.joint_targets()
            assert max(abs(v) for v in t.dq_ref) <= p.config.geometry.max_joint_speed_rad_s
            JointPDCommand(q_ref=t.q_ref, dq_ref=t.dq_ref)
            CartesianImpedanceCommand(r_ref=o.foot_positions, v_ref=o.foot_velocities)


def _bits(values):
    return [v if v is None else v.hex() for v in values]


@pytest.mark.parametrize("kw", [
    {}, {"vx": 0.3}, {"vx": -0.0, "roll": 0.0}, {"body_height": 0.12, "pitch": 0.1},
    {"vx": 1e308, "vy": 1e308}, {"vx": 1, "vy": 2}, {"vx": 1}, {"vy": -1}, {"yaw_rate": 2},
    {"pitch": 0}, {"roll": 1}, {"vx": 5e-324, "body_height": 5e-324},
])
def test_motion_command_stores_each_value_as_float(kw):
    # Golden: float(value) per field (numpy scalars too), -0.0 kept, defaults 0.0 / None.
    for variant in (kw, {k: np.float64(v) for k, v in kw.items()}):
        c = MotionCommand(**variant)
        got = [c.vx, c.vy, c.yaw_rate, c.body_height, c.pitch, c.roll]
        expect = [float(variant.get(n, 0.0)) for n in ("vx", "vy", "yaw_rate")] + [
            None if "body_height" not in variant else float(variant["body_height"])] + [
            float(variant.get(n, 0.0)) for n in ("pitch", "roll")]
        assert [type(v) for v in got] == [type(v) for v in expect]
        assert _bits(got) == _bits(expect)


@pytest.mark.parametrize("kw, field", [
    ({"yaw_rate": True}, "yaw_rate"), ({"vx": False}, "vx"), ({"vx": float("inf")}, "vx"),
    ({"roll": float("nan")}, "roll"), ({"body_height": float("inf")}, "body_height"),
    ({"body_height": 0.0}, "body_height"), ({"body_height": -0.1}, "body_height"),
    ({"pitch": "0.1"}, "pitch"), ({"vy": [1.0]}, "vy"), ({"vx": np.float64("nan")}, "vx"),
])
def test_motion_command_refuses_bad_values_naming_the_field(kw, field):
    from host_sdk.errors import InvalidCommand
    with pytest.raises(InvalidCommand) as e:
        MotionCommand(**kw)
    assert e.value.field == field
