"""The trot planner: the paper's reference controller (StanfordQuadruped's Pupper
controller) as one deterministic step function.

Each ``TrotPlanner.step(command)`` advances one controller tick: the gait schedule says
which feet are down; stance feet move opposite to the commanded body velocity and yaw rate
and settle to the commanded body height; swing feet fly on a straight line to the Raibert
touchdown point under a smooth height profile; the feet are then rotated by the commanded
body pitch and roll, and joint angles come from analytic inverse kinematics.
The outputs feed either firmware mode: ``foot_positions`` / ``foot_velocities`` as
CARTESIAN_IMPEDANCE ``r_ref`` / ``v_ref``, or ``joint_targets()`` (q_ref, dq_ref) for
JOINT_PD.

Pure float math on tuples and lists (no numpy): about 25x faster than the numpy reference
at this size (see ``python -m benchmarks.planner``).

Body attitude convention: ``pitch`` and ``roll`` are the body's attitude relative to the
ground plane, right-hand rule about the body axes (positive pitch = nose down, positive
roll = left side up), so feet in the body frame are the level-frame feet rotated by
R^T = Rx(-roll) Ry(-pitch).
"""
import math
from collections import namedtuple
from dataclasses import dataclass

from host_sdk.errors import InvalidCommand
from host_sdk.planner.config import NUM_LEGS, PlannerConfig, UnreachableTarget
from host_sdk.planner.gait import Gait
from host_sdk.planner.ik import _MIN_R2, make_leg_fk_jac, make_leg_ik
from host_sdk.planner.stance import stance_coefficients
from host_sdk.planner.swing import touchdown

_isfinite = math.isfinite
_sin = math.sin
_cos = math.cos
_sqrt = math.sqrt
_acos = math.acos
_atan2 = math.atan2
_PI = math.pi
_TWO_PI = 2.0 * math.pi
_ZERO3 = (0.0, 0.0, 0.0)

JointTargets = namedtuple("JointTargets", "q_ref dq_ref")
JointTargets.__doc__ = """JOINT_PD targets: ``q_ref`` (12 rad) and ``dq_ref`` (12 rad/s),
index = 3*leg + joint (legs FR, FL, BR, BL; joints abduction, hip, knee)."""

CartesianTargets = namedtuple("CartesianTargets", "r_ref v_ref")
CartesianTargets.__doc__ = """CARTESIAN_IMPEDANCE targets: ``r_ref`` (4x3 m) and ``v_ref``
(4x3 m/s), body frame, legs FR, FL, BR, BL."""

_COMMAND_FIELDS = ("vx", "vy", "yaw_rate", "body_height", "pitch", "roll")


@dataclass(frozen=True, slots=True)
class MotionCommand:
    """What the body should do: ``vx``, ``vy`` (m/s, body frame), ``yaw_rate`` (rad/s),
    ``body_height`` (m above the feet; None = the planner's default), ``pitch``, ``roll``
    (rad, body attitude, right-hand rule). Values must be finite; the planner clips them
    to its limits (the clipped command is in ``PlannerOutput.command``).
    """

    vx: float = 0.0
    vy: float = 0.0
    yaw_rate: float = 0.0
    body_height: float = None
    pitch: float = 0.0
    roll: float = 0.0

    def __post_init__(self):
        # Fast path: every value already a finite float (and body_height None or > 0), so the
        # conversion below would store each value unchanged (float(x) is x for a float).
        # The sum of finite floats is finite or overflows (then the checks below run); any
        # inf or nan makes it non-finite.
        vx = self.vx
        vy = self.vy
        wz = self.yaw_rate
        pitch = self.pitch
        roll = self.roll
        h = self.body_height
        if (type(vx) is float and type(vy) is float and type(wz) is float
                and type(pitch) is float and type(roll) is float):
            if h is None:
                if _isfinite(vx + vy + wz + pitch + roll):
                    return
            elif type(h) is float and h > 0.0 and _isfinite(vx + vy + wz + pitch + roll + h):
                return
        for name in _COMMAND_FIELDS:
            v = getattr(self, name)
            if v is None and name == "body_height":
                continue
            if isinstance(v, (bool, str, bytes)):
                raise InvalidCommand("MotionCommand.%s = %r: must be a number" % (name, v),
                                     field=name, value=v)
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise InvalidCommand("MotionCommand.%s = %r: must be a number" % (name, v),
                                     field=name, value=v) from None
            if not math.isfinite(f):
                raise InvalidCommand("MotionCommand.%s = %r: must be finite" % (name, v),
                                     field=name, value=v)
            if name == "body_height" and f <= 0.0:
                raise InvalidCommand("MotionCommand.body_height = %r: must be > 0 m" % (v,),
                                     field=name, value=v)
            object.__setattr__(self, name, f)

    def mirrored(self):
        """The left/right mirror image of this command (y, yaw rate and roll negated)."""
        return MotionCommand(self.vx, -self.vy, -self.yaw_rate, self.body_height, self.pitch,
                             -self.roll)


class PlannerOutput:
    """One tick of planner output (immutable by convention).

    ``tick``: the tick this output is for; ``time_s`` = (tick + 1) * dt_s, the time the
    targets are for (the end of the tick, counted from tick 0's start); ``contacts``: 4 ints
    (1 = stance); ``foot_positions`` / ``foot_velocities``: 4 (x, y, z) tuples, body frame
    (m, m/s); ``joint_angles``: 12 floats (rad, index 3*leg + joint); ``clamped``:
    4 bools, True where the target was out of reach or beyond the joint limits: the angles
    were moved to the workspace boundary / clipped to the limits and ``foot_positions``
    holds where they put the foot (the plan itself continues unclamped);
    ``body_height_m``: the filtered body height the swing feet use; ``command``: the
    clipped ``MotionCommand`` in force.
    """

    __slots__ = ("tick", "time_s", "contacts", "foot_positions", "foot_velocities",
                 "joint_angles", "clamped", "body_height_m", "command")

    def __init__(self, tick, time_s, contacts, foot_positions, foot_velocities, joint_angles,
                 clamped, body_height_m, command):
        self.tick = tick
        self.time_s = time_s
        self.contacts = contacts
        self.foot_positions = foot_positions
        self.foot_velocities = foot_velocities
        self.joint_angles = joint_angles
        self.clamped = clamped
        self.body_height_m = body_height_m
        self.command = command

    def __repr__(self):
        return ("PlannerOutput(tick=%d, contacts=%r, foot_positions=%r)"
                % (self.tick, self.contacts, self.foot_positions))


def _clip(v, limit):
    return limit if v > limit else (-limit if v < -limit else v)


def _tilt_matrix(pitch, roll):
    """R^T = Rx(-roll) Ry(-pitch) as 9 floats row-major, or None for zero tilt."""
    if pitch == 0.0 and roll == 0.0:
        return None
    cp = math.cos(pitch)
    sp = math.sin(pitch)
    cr = math.cos(roll)
    sr = math.sin(roll)
    return (cp, 0.0, -sp,
            sr * sp, cr, sr * cp,
            cr * sp, -sr, cr * cp)


class TrotPlanner:
    """Deterministic trot planner; see the module docstring.

    State: the tick counter, the four foot positions in the level (untilted) body frame and
    the filtered body height. ``step`` is a function of that state and the command only.
    """

    def __init__(self, config=None):
        if config is None:
            config = PlannerConfig()
        if not isinstance(config, PlannerConfig):
            raise TypeError("config must be a PlannerConfig, got %r" % (config,))
        self.config = config
        self.gait = Gait(config.gait, config.dt_s)
        self._ik = make_leg_ik(config.geometry, strict=not config.clamp_unreachable)
        g = config.geometry
        self._q_lo = tuple(g.q_min_rad[3 * i:3 * i + 3] for i in range(NUM_LEGS))
        self._q_hi = tuple(g.q_max_rad[3 * i:3 * i + 3] for i in range(NUM_LEGS))
        self._fk_jac = make_leg_fk_jac(config.geometry)
        self._default_xy = tuple((p[0], p[1]) for p in config.default_stance_m)
        self._schedule = self.gait.schedule
        self._cycle = self.gait.cycle_ticks
        self._contact_schedule = self.gait.contact_schedule
        self._dt = config.dt_s
        self._zc = config.z_clearance_m
        self._init_fast_path()
        self.reset()

    def _init_fast_path(self):
        """Per-config constants of ``step`` and ``joint_targets`` (computed once).

        ``_plan[t]``: for tick ``t`` of the cycle, per leg ``None`` in stance or, in swing,
        ``(next_stance, f, inv_t, z_swing, vz)``: the parts of ``swing.swing_step`` that depend
        only on the schedule entry (elapsed ``e`` of ``n`` ticks) and the config, with the same
        operations: f = 1 / remaining, inv_t = 1 / (remaining * dt), z_swing = z_clearance *
        H(s), vz = z_clearance * dH/ds / (n * dt). ``_leg_k``: per leg the IK and limit
        constants (origin, side * abduction offset, joint limits), as ``ik.make_leg_ik``
        reads them. The step then does the same floating-point operations as
        ``stance.stance_step``, ``swing.swing_step``, ``ik.make_leg_ik`` and the limit
        check, in the same order (bit-identical outputs; tests/planner_equiv_compare.py).
        """
        dt = self._dt
        zc = self._zc
        plan = []
        for row in self._schedule:
            legs = []
            for contact, e, n, nst in row:
                if contact:
                    legs.append(None)
                    continue
                remaining = n - e
                s = (e + 1) / n
                if s <= 0.5:
                    u = 2.0 * s
                    dh = 12.0 * u * (1.0 - u)
                else:
                    u = 2.0 - 2.0 * s
                    dh = -12.0 * u * (1.0 - u)
                legs.append((nst, 1.0 / remaining, 1.0 / (remaining * dt),
                             zc * (u * u * (3.0 - 2.0 * u)), zc * dh / (n * dt)))
            plan.append(tuple(legs))
        self._plan = tuple(plan)
        g = self.config.geometry
        d = g.abduction_offset_m
        self._leg_k = tuple(
            tuple(g.leg_origins_m[leg]) + (g.leg_sides[leg] * d,) + self._q_lo[leg]
            + self._q_hi[leg] for leg in range(NUM_LEGS))
        l1 = g.upper_leg_m
        l2 = g.lower_leg_m
        # Same rounding as ik.make_leg_ik: d*d, l1*l1, l2*l2, 2.0*l1*l2.
        self._ik_k = (d * d, l1 * l1, l2 * l2, 2.0 * l1 * l2, l1, l2)
        self._strict = not self.config.clamp_unreachable
        self._vmax = g.max_joint_speed_rad_s

    # -- state ---------------------------------------------------------------------------
    def reset(self, tick=0, body_height_m=None):
        """Back to the default stance at ``body_height_m`` (default: the config's), at ``tick``."""
        if isinstance(tick, bool) or not isinstance(tick, int):
            raise InvalidCommand("tick = %r: must be an int" % (tick,), field="tick", value=tick)
        cfg = self.config
        h = cfg.body_height_m if body_height_m is None else self.clip(
            MotionCommand(body_height=body_height_m)).body_height
        self._tick = tick
        self._h = h
        self._feet = [(x, y, -h) for (x, y) in self._default_xy]
        self._cmd_in = None
        self._set_command(MotionCommand(body_height=h))
        self._last = self._static_output()

    @property
    def tick(self):
        """The tick the next ``step`` computes."""
        return self._tick

    @property
    def time_s(self):
        return self._tick * self._dt

    @property
    def body_height_m(self):
        return self._h

    @property
    def feet_level(self):
        """Current foot positions before the body tilt, 4 (x, y, z) tuples (m)."""
        return tuple(self._feet)

    @property
    def last_output(self):
        """The latest ``PlannerOutput`` (after reset: the standing pose, tick - 1)."""
        return self._last

    # -- commands ------------------------------------------------------------------------
    def clip(self, command):
        """``command`` clipped to the configured limits (body_height None -> default)."""
        if not isinstance(command, MotionCommand):
            raise InvalidCommand("command = %r: must be a MotionCommand" % (command,),
                                 field="command", value=command)
        c = self.config
        h = c.body_height_m if command.body_height is None else command.body_height
        h = min(max(h, c.min_body_height_m), c.max_body_height_m)
        return MotionCommand(_clip(command.vx, c.max_vx_m_s), _clip(command.vy, c.max_vy_m_s),
                             _clip(command.yaw_rate, c.max_yaw_rate_rad_s), h,
                             _clip(command.pitch, c.max_pitch_rad),
                             _clip(command.roll, c.max_roll_rad))

    def _set_command(self, command):
        cc = self.clip(command)
        c = self.config
        self._cmd_in = command
        self._cmd = cc
        self._stance_k = stance_coefficients(cc.vx, cc.vy, cc.yaw_rate, c.dt_s,
                                             c.stance_z_time_constant_s)
        self._h_cmd = cc.body_height
        self._tilt = _tilt_matrix(cc.pitch, cc.roll)
        self._td = [None] * NUM_LEGS          # per leg: (stance ticks, x, y) touchdown cache

    def _touchdown(self, leg, stance_ticks):
        cc = self._cmd
        c = self.config
        dx, dy = self._default_xy[leg]
        x, y = touchdown(dx, dy, cc.vx, cc.vy, cc.yaw_rate, stance_ticks * self._dt, c.alpha,
                         c.beta)
        entry = (stance_ticks, x, y)
        self._td[leg] = entry
        return entry

    # -- the step ------------------------------------------------------------------------
    def step(self, command):
        """Advance one tick under ``command`` (a ``MotionCommand``) -> ``PlannerOutput``."""
        if command is not self._cmd_in:
            self._set_command(command)
        tick = self._tick
        t = tick % self._cycle
        sched = self._plan[t]
        p = self._feet
        c, s, sdx, sdy, kz, svx, svy, wz, inv_tau = self._stance_k
        nwz = -wz
        h_cmd = self._h_cmd
        zt = -h_cmd
        h = self._h
        h = h + (h_cmd - h) * kz
        self._h = h
        zg = -h
        tdc = self._td
        rot = self._tilt
        dd, l1l1, l2l2, den, l1, l2 = self._ik_k
        strict = self._strict
        leg_k = self._leg_k
        if rot is not None:
            r0, r1, r2, r3, r4, r5, r6, r7, r8 = rot
        feet = []
        vels = []
        q = []
        clamped = []
        for leg in range(4):
            sw = sched[leg]
            x, y, z = p[leg]
            if sw is None:
                # stance.stance_step
                nx = c * x + s * y + sdx
                y = c * y - s * x + sdy
                x = nx
                z = z + (zt - z) * kz
                vx = wz * y - svx
                vy = nwz * x - svy
                vz = (zt - z) * inv_tau
            else:
                # swing.swing_step (schedule constants from _plan)
                nst, f, inv_t, zs, vz = sw
                td = tdc[leg]
                if td is None or td[0] != nst:
                    td = self._touchdown(leg, nst)
                ex = td[1] - x
                ey = td[2] - y
                x = x + ex * f
                y = y + ey * f
                z = zg + zs
                vx = ex * inv_t
                vy = ey * inv_t
            pos = (x, y, z)
            p[leg] = pos
            if rot is not None:
                x, y, z = pos = (r0 * x + r1 * y + r2 * z, r3 * x + r4 * y + r5 * z,
                                 r6 * x + r7 * y + r8 * z)
                vx, vy, vz = (r0 * vx + r1 * vy + r2 * vz, r3 * vx + r4 * vy + r5 * vz,
                              r6 * vx + r7 * vy + r8 * vz)
            feet.append(pos)
            vels.append((vx, vy, vz))
            # ik.make_leg_ik
            ox, oy, oz, sd, lo0, lo1, lo2, hi0, hi1, hi2 = leg_k[leg]
            rx = x - ox
            ry = y - oy
            rz = z - oz
            cl = False
            d2 = ry * ry + rz * rz - dd
            if d2 <= 0.0:
                if strict:
                    raise UnreachableTarget("leg %d target (%g, %g, %g) inside the abduction "
                                            "offset" % (leg, x, y, z), leg=leg, target=(x, y, z))
                d2 = _MIN_R2
                cl = True
            sq = _sqrt(d2)
            zp = -sq
            qa = _atan2(rz, ry) - _atan2(zp, sd)
            if qa > _PI:
                qa -= _TWO_PI
            elif qa < -_PI:
                qa += _TWO_PI
            ck = (rx * rx + zp * zp - l1l1 - l2l2) / den
            if ck > 1.0 or ck < -1.0:
                if strict:
                    raise UnreachableTarget("leg %d target (%g, %g, %g) out of reach"
                                            % (leg, x, y, z), leg=leg, target=(x, y, z))
                ck = 1.0 if ck > 1.0 else -1.0
                cl = True
            qk = -_acos(ck)
            qh = _atan2(-rx, sq) - _atan2(l2 * _sin(qk), l1 + l2 * _cos(qk))   # sq == -zp
            if cl or qa < lo0 or qa > hi0 or qh < lo1 or qh > hi1 or qk < lo2 or qk > hi2:
                qa, qh, qk, x, y, z = self._limit(leg, qa, qh, qk, x, y, z)
                feet[-1] = (x, y, z)
                cl = True
            q.append(qa)
            q.append(qh)
            q.append(qk)
            clamped.append(cl)
        self._tick = tick + 1
        out = PlannerOutput(tick, (tick + 1) * self._dt, self._contact_schedule[t],
                            tuple(feet), tuple(vels), tuple(q), tuple(clamped), h, self._cmd)
        self._last = out
        return out

    def _static_output(self):
        """Output for the current state with zero velocities (used after reset)."""
        rot = self._tilt
        feet = []
        q = []
        clamped = []
        for leg in range(NUM_LEGS):
            x, y, z = self._feet[leg]
            if rot is not None:
                r = rot
                x, y, z = (r[0] * x + r[1] * y + r[2] * z, r[3] * x + r[4] * y + r[5] * z,
                           r[6] * x + r[7] * y + r[8] * z)
            qa, qh, qk, cl = self._ik(leg, x, y, z)
            lo = self._q_lo[leg]
            hi = self._q_hi[leg]
            if cl or any(not lo[j] <= v <= hi[j] for j, v in enumerate((qa, qh, qk))):
                qa, qh, qk, x, y, z = self._limit(leg, qa, qh, qk, x, y, z)
                cl = True
            feet.append((x, y, z))
            q += (qa, qh, qk)
            clamped.append(cl)
        return PlannerOutput(self._tick - 1, self._tick * self._dt, (1, 1, 1, 1),
                             tuple(feet), ((0.0, 0.0, 0.0),) * NUM_LEGS, tuple(q),
                             tuple(clamped), self._h, self._cmd)

    def _limit(self, leg, qa, qh, qk, x, y, z):
        """Clip a leg's angles to the joint limits; the foot moves to where they put it."""
        lo = self._q_lo[leg]
        hi = self._q_hi[leg]
        q = [min(max(v, lo[j]), hi[j]) for j, v in enumerate((qa, qh, qk))]
        if not self.config.clamp_unreachable and q != [qa, qh, qk]:
            raise UnreachableTarget(
                "leg %d target (%g, %g, %g) needs joint angles (%g, %g, %g) outside the joint "
                "limits" % (leg, x, y, z, qa, qh, qk), leg=leg, target=(x, y, z))
        p, _ = self._fk_jac(leg, q[0], q[1], q[2])
        return (q[0], q[1], q[2], p[0], p[1], p[2])

    # -- targets for the firmware modes --------------------------------------------------
    def joint_targets(self, output=None):
        """JOINT_PD targets of ``output`` (default: the latest): q_ref = the IK angles,
        dq_ref = J(q)^-1 * foot velocity per leg, bounded by the geometry's
        ``max_joint_speed_rad_s`` (zero for a clamped leg or a singular pose).

        The Jacobian of ``ik.make_leg_fk_jac`` and ``ik.solve3`` written out with the same
        floating-point operations in the same order (the zero entry J[0][0] included), and
        the bound as ``min(max(v, -vmax), vmax)``: bit-identical to composing them."""
        out = self._last if output is None else output
        q = out.joint_angles
        clamped = out.clamped
        vels = out.foot_velocities
        vmax = self._vmax
        nvmax = -vmax
        _, _, _, _, l1, l2 = self._ik_k
        nl1 = -l1
        nl2 = -l2
        leg_k = self._leg_k
        dq = []
        for leg in range(NUM_LEGS):
            if clamped[leg]:
                dq += _ZERO3
                continue
            i = 3 * leg
            qa = q[i]
            qh = q[i + 1]
            qk = q[i + 2]
            # ik.make_leg_fk_jac (the Jacobian only)
            sa = _sin(qa)
            ca = _cos(qa)
            sh = _sin(qh)
            ch = _cos(qh)
            shk = _sin(qh + qk)
            chk = _cos(qh + qk)
            sd = leg_k[leg][3]
            xp = nl1 * sh - l2 * shk
            zp = nl1 * ch - l2 * chk
            dxk = nl2 * chk
            dzk = l2 * shk
            # ik.solve3 on ((0.0, zp, dxk), (jd, je, jf), (jg, jh, ji))
            jd = -sd * sa - zp * ca
            je = sa * xp
            jf = -sa * dzk
            jg = sd * ca - zp * sa
            jh = -ca * xp
            ji = ca * dzk
            co0 = je * ji - jf * jh
            co1 = jf * jg - jd * ji
            co2 = jd * jh - je * jg
            det = 0.0 * co0 + zp * co1 + dxk * co2
            if abs(det) < 1e-12:
                dq += _ZERO3
                continue
            inv = 1.0 / det
            bx, by, bz = vels[leg]
            # min(max(v, -vmax), vmax), spelled out (same comparisons as the builtins)
            v = (co0 * bx + (dxk * jh - zp * ji) * by + (zp * jf - dxk * je) * bz) * inv
            v = nvmax if nvmax > v else v
            dq.append(vmax if vmax < v else v)
            v = (co1 * bx + (0.0 * ji - dxk * jg) * by + (dxk * jd - 0.0 * jf) * bz) * inv
            v = nvmax if nvmax > v else v
            dq.append(vmax if vmax < v else v)
            v = (co2 * bx + (zp * jg - 0.0 * jh) * by + (0.0 * je - zp * jd) * bz) * inv
            v = nvmax if nvmax > v else v
            dq.append(vmax if vmax < v else v)
        return JointTargets(q, tuple(dq))

    def cartesian_targets(self, output=None):
        """CARTESIAN_IMPEDANCE targets of ``output`` (default: the latest)."""
        out = self._last if output is None else output
        return CartesianTargets(out.foot_positions, out.foot_velocities)

    def run(self, command, ticks):
        """Step ``ticks`` times under one command; the list of outputs."""
        return [self.step(command) for _ in range(ticks)]
