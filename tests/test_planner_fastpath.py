"""TrotPlanner's written-out step and joint_targets against the composition of the planner's
building blocks (stance.stance_step, swing.swing_step, ik.make_leg_ik, ik.make_leg_fk_jac,
ik.solve3, the builtin min/max bound): bit-identical outputs, every field, any config.

``ReferencePlanner`` below is the step and joint_targets as they were before they were
written out for speed (same state, same order of operations, calling the building blocks);
MotionCommand's fast path is checked against the per-field conversion it skips.
"""
import math
import random

import pytest

from host_sdk.errors import InvalidCommand
from host_sdk.planner import (GaitConfig, MotionCommand, PlannerConfig, RobotGeometry,
                              TrotPlanner, UnreachableTarget)
from host_sdk.planner.ik import solve3
from host_sdk.planner.stance import stance_step
from host_sdk.planner.swing import swing_step
from host_sdk.planner.trot import JointTargets, PlannerOutput


def bits(x):
    """A canonical string of ``x`` (floats as hex, so -0.0 != 0.0), container types kept."""
    if type(x) is float:
        return x.hex()
    if isinstance(x, (tuple, list)):
        return type(x).__name__ + "(" + ",".join(bits(v) for v in x) + ")"
    if isinstance(x, PlannerOutput):
        return "PO(" + ",".join(bits(getattr(x, f)) for f in PlannerOutput.__slots__) + ")"
    if isinstance(x, MotionCommand):
        return "MC(" + ",".join(bits(getattr(x, f)) for f in
                                ("vx", "vy", "yaw_rate", "body_height", "pitch", "roll")) + ")"
    return repr(x)


class ReferencePlanner(TrotPlanner):
    """step / joint_targets through the building blocks (the pre-speedup code)."""

    def step(self, command):
        if command is not self._cmd_in:
            self._set_command(command)
        tick = self._tick
        sched = self._schedule[tick % self._cycle]
        p = self._feet
        sk = self._stance_k
        kz = sk[4]
        zt = -self._h_cmd
        h = self._h
        h = h + (self._h_cmd - h) * kz
        self._h = h
        zg = -h
        zc = self._zc
        dt = self._dt
        tdc = self._td
        rot = self._tilt
        feet = []
        vels = []
        q = []
        clamped = []
        for leg in range(4):
            contact, e, n, nst = sched[leg]
            x, y, z = p[leg]
            if contact:
                x, y, z, vx, vy, vz = stance_step(x, y, z, zt, sk)
            else:
                td = tdc[leg]
                if td is None or td[0] != nst:
                    td = self._touchdown(leg, nst)
                x, y, z, vx, vy, vz = swing_step(x, y, td[1], td[2], n - e, (e + 1) / n, zg, zc,
                                                 n * dt, dt)
            p[leg] = (x, y, z)
            if rot is not None:
                r = rot
                x, y, z = (r[0] * x + r[1] * y + r[2] * z, r[3] * x + r[4] * y + r[5] * z,
                           r[6] * x + r[7] * y + r[8] * z)
                vx, vy, vz = (r[0] * vx + r[1] * vy + r[2] * vz, r[3] * vx + r[4] * vy + r[5] * vz,
                              r[6] * vx + r[7] * vy + r[8] * vz)
            feet.append((x, y, z))
            vels.append((vx, vy, vz))
            qa, qh, qk, cl = self._ik(leg, x, y, z)
            lo = self._q_lo[leg]
            hi = self._q_hi[leg]
            if (cl or qa < lo[0] or qa > hi[0] or qh < lo[1] or qh > hi[1] or qk < lo[2]
                    or qk > hi[2]):
                qa, qh, qk, x, y, z = self._limit(leg, qa, qh, qk, x, y, z)
                feet[-1] = (x, y, z)
                cl = True
            q += (qa, qh, qk)
            clamped.append(cl)
        self._tick = tick + 1
        out = PlannerOutput(tick, (tick + 1) * dt, self._contact_schedule[tick % self._cycle],
                            tuple(feet), tuple(vels), tuple(q), tuple(clamped), h, self._cmd)
        self._last = out
        return out

    def joint_targets(self, output=None):
        out = self._last if output is None else output
        q = out.joint_angles
        vmax = self.config.geometry.max_joint_speed_rad_s
        dq = []
        for leg in range(4):
            sol = None
            if not out.clamped[leg]:
                _, jac = self._fk_jac(leg, q[3 * leg], q[3 * leg + 1], q[3 * leg + 2])
                sol = solve3(jac, out.foot_velocities[leg])
            if sol is None:
                dq += (0.0, 0.0, 0.0)
            else:
                dq += [min(max(v, -vmax), vmax) for v in sol]
        return JointTargets(q, tuple(dq))


def _configs():
    g0 = RobotGeometry()
    rng = random.Random(7)
    geo = RobotGeometry(
        leg_origins_m=tuple(tuple(v + rng.uniform(-0.01, 0.01) for v in o)
                            for o in g0.leg_origins_m),
        leg_sides=(1, 1, -1, -1),
        abduction_offset_m=0.03, upper_leg_m=0.1, lower_leg_m=0.13,
        q_min_rad=tuple(0.7 * v for v in g0.q_min_rad),
        q_max_rad=tuple(0.7 * v for v in g0.q_max_rad), max_joint_speed_rad_s=4.0)
    return [
        ("default", PlannerConfig()),
        ("dt 1 ms", PlannerConfig(dt_s=0.001)),
        ("walk", PlannerConfig(gait=GaitConfig.walk(), dt_s=0.005)),
        ("pronk", PlannerConfig(gait=GaitConfig.pronk(), z_clearance_m=0.12)),
        ("stand", PlannerConfig(gait=GaitConfig.stand())),
        ("no overlap", PlannerConfig(gait=GaitConfig.trot(0.0, 0.09), alpha=0.3, beta=0.9)),
        ("odd table", PlannerConfig(gait=GaitConfig(((1, 0, 1), (0, 1, 1), (1, 1, 0),
                                                     (1, 0, 0)), (0.03, 0.07, 0.05)))),
        ("geometry", PlannerConfig(geometry=geo, z_clearance_m=0.12, max_pitch_rad=0.5,
                                   max_roll_rad=0.5)),
    ]


def _command(rng, cfg):
    def val(limit):
        r = rng.random()
        if r < 0.2:
            return 0.0
        if r < 0.3:
            return rng.choice([-1.0, 1.0]) * limit * rng.uniform(1.0, 2.0)
        return rng.uniform(-limit, limit)
    tilt = rng.random() < 0.5
    return MotionCommand(vx=val(cfg.max_vx_m_s), vy=val(cfg.max_vy_m_s),
                         yaw_rate=val(cfg.max_yaw_rate_rad_s),
                         body_height=None if rng.random() < 0.3 else rng.uniform(0.08, 0.2),
                         pitch=val(cfg.max_pitch_rad) if tilt else 0.0,
                         roll=val(cfg.max_roll_rad) if tilt else 0.0)


@pytest.mark.parametrize("label, cfg", _configs(), ids=[c[0] for c in _configs()])
def test_step_and_joint_targets_bit_identical_to_the_building_blocks(label, cfg):
    rng = random.Random(sum(map(ord, label)))
    fast = TrotPlanner(cfg)
    ref = ReferencePlanner(cfg)
    cmd = _command(rng, cfg)
    clamped = 0
    old = []
    for k in range(1500):
        if rng.random() < 0.04:
            cmd = _command(rng, cfg)
        if rng.random() < 0.003:
            tick = rng.randrange(-20, 10 ** 5)
            fast.reset(tick=tick)
            ref.reset(tick=tick)
        a = fast.step(cmd)
        b = ref.step(cmd)
        assert bits(a) == bits(b), (label, k)
        assert bits(fast.joint_targets(a)) == bits(ref.joint_targets(b)), (label, k)
        assert bits(fast.joint_targets()) == bits(ref.joint_targets()), (label, k)
        assert fast.feet_level == ref.feet_level
        if old and rng.random() < 0.05:
            o = old[rng.randrange(len(old))]
            assert bits(fast.joint_targets(o)) == bits(ref.joint_targets(o))
        if rng.random() < 0.02:
            old.append(a)
        clamped += any(a.clamped)
    assert clamped > 0          # the clamped path is exercised too


def test_strict_planner_raises_at_the_same_point_with_the_same_state():
    g0 = RobotGeometry()
    geo = RobotGeometry(q_min_rad=tuple(0.6 * v for v in g0.q_min_rad),
                        q_max_rad=tuple(0.6 * v for v in g0.q_max_rad))
    cfg = PlannerConfig(clamp_unreachable=False, geometry=geo, z_clearance_m=0.15,
                        max_pitch_rad=0.7, max_roll_rad=0.7, max_vx_m_s=1.5)
    rng = random.Random(3)
    fast = TrotPlanner(cfg)
    ref = ReferencePlanner(cfg)
    raised = 0
    for k in range(3000):
        cmd = _command(rng, cfg) if rng.random() < 0.05 or k == 0 else cmd
        errs = []
        outs = []
        for p in (fast, ref):
            try:
                outs.append(bits(p.step(cmd)))
            except UnreachableTarget as e:
                errs.append((str(e), e.leg, bits(e.target)))
        assert outs == [] or len(outs) == 2
        assert errs == [] or (len(errs) == 2 and errs[0] == errs[1])
        assert fast.tick == ref.tick and bits(fast.body_height_m) == bits(ref.body_height_m)
        assert bits(fast.feet_level) == bits(ref.feet_level)
        if errs:
            raised += 1
            fast.reset()
            ref.reset()
    assert raised > 0


def _slow_fields(kw):
    """MotionCommand's per-field conversion (what the fast path must equal)."""
    out = []
    for name in ("vx", "vy", "yaw_rate", "body_height", "pitch", "roll"):
        v = kw.get(name, None if name == "body_height" else 0.0)
        out.append(v if v is None else float(v))
    return out


@pytest.mark.parametrize("kw", [
    {}, {"vx": 0.3}, {"vx": -0.0, "roll": 0.0}, {"body_height": 0.12, "pitch": 0.1},
    {"vx": 1e308, "vy": 1e308}, {"vx": 1, "vy": 2}, {"vx": 1}, {"vy": -1}, {"yaw_rate": 2},
    {"pitch": 0}, {"roll": 1}, {"yaw_rate": True}, {"vx": False},
    {"vx": float("inf")}, {"roll": float("nan")}, {"body_height": float("inf")},
    {"body_height": 0.0}, {"body_height": -0.1}, {"body_height": 1}, {"pitch": "0.1"},
    {"vx": 5e-324, "body_height": 5e-324},
])
def test_motion_command_fast_path_equals_conversion(kw):
    import numpy as np
    for variant in (kw, {k: np.float64(v) if type(v) is float else v for k, v in kw.items()}):
        try:
            expect = _slow_fields(variant)
            bad = any(isinstance(v, (bool, str)) for v in variant.values()) or any(
                v is not None and not math.isfinite(v) for v in expect) or (
                expect[3] is not None and expect[3] <= 0.0)
        except (TypeError, ValueError):
            bad = True
        if bad:
            with pytest.raises(InvalidCommand):
                MotionCommand(**variant)
            continue
        c = MotionCommand(**variant)
        got = [c.vx, c.vy, c.yaw_rate, c.body_height, c.pitch, c.roll]
        assert [type(v) for v in got] == [type(v) for v in expect]
        assert bits(got) == bits(expect)
