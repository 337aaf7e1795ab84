"""The trot planner: the paper's reference controller (StanfordQuadruped's Pupper
controller) as one deterministic step function.

Each ``TrotPlanner.step(command)`` advances one controller tick: the gait schedule says
which feet are down; stance feet move opposite to the commanded body velocity and yaw rate
and settle to the commanded body height; swing feet fly on a straight line to the Raibert
touchdown point under a smooth height profile; the feet are then rotated by the commanded
body pitch and roll, and joint angles come from the firmware's inverse kinematics
(``firmware_py.kinematics`` through ``ik.solve_leg`` / ``ik.limit_to_joints``). The step
composes those building blocks: ``gait.Gait``'s schedule, ``stance.stance_step``,
``swing.swing_step``. The outputs feed either firmware mode: ``foot_positions`` /
``foot_velocities`` as CARTESIAN_IMPEDANCE ``r_ref`` / ``v_ref``, or ``joint_targets()``
(q_ref, dq_ref) for JOINT_PD.

Pure float math on tuples (no numpy: small-array overhead dominates at this size; see
``python -m benchmarks.planner``).

Body attitude convention: ``pitch`` and ``roll`` are the body's attitude relative to the
ground plane, right-hand rule about the body axes (positive pitch = nose down, positive
roll = left side up), so feet in the body frame are the level-frame feet rotated by
R^T = Rx(-roll) Ry(-pitch).
"""
import math
from collections import namedtuple
from dataclasses import dataclass

from host_sdk.errors import InvalidCommand
from host_sdk.planner.config import NUM_LEGS, PlannerConfig
from host_sdk.planner.gait import Gait
from host_sdk.planner.ik import joint_velocities, limit_to_joints, solve_leg
from host_sdk.planner.stance import stance_coefficients, stance_step
from host_sdk.planner.swing import swing_step, touchdown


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


def _rotate(m, x, y, z):
    """The 3x3 matrix ``m`` (9 floats row-major) applied to (x, y, z)."""
    return (m[0] * x + m[1] * y + m[2] * z, m[3] * x + m[4] * y + m[5] * z,
            m[6] * x + m[7] * y + m[8] * z)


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
        g = config.geometry
        self._q_lo = tuple(g.q_min_rad[3 * i:3 * i + 3] for i in range(NUM_LEGS))
        self._q_hi = tuple(g.q_max_rad[3 * i:3 * i + 3] for i in range(NUM_LEGS))
        self._strict = not config.clamp_unreachable
        self._default_xy = tuple((p[0], p[1]) for p in config.default_stance_m)
        self._dt = config.dt_s
        self._jacobian_scratch = [0.0] * 12
        self.reset()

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
        schedule = self.gait.schedule[tick % self.gait.cycle_ticks]
        stance_k = self._stance_k
        z_target = -self._h_cmd
        height_filter = stance_k[4]            # 1 - exp(-dt/tau), as for the stance feet
        h = self._h + (self._h_cmd - self._h) * height_filter
        self._h = h
        dt = self._dt
        feet = []
        vels = []
        q = []
        clamped = []
        for leg in range(NUM_LEGS):
            contact, elapsed, length, next_stance = schedule[leg]
            x, y, z = self._feet[leg]
            if contact:
                x, y, z, vx, vy, vz = stance_step(x, y, z, z_target, stance_k)
            else:
                td = self._td[leg]
                if td is None or td[0] != next_stance:
                    td = self._touchdown(leg, next_stance)
                x, y, z, vx, vy, vz = swing_step(x, y, td[1], td[2], length - elapsed,
                                                 (elapsed + 1) / length, -h,
                                                 self.config.z_clearance_m, length * dt, dt)
            self._feet[leg] = (x, y, z)
            rot = self._tilt
            if rot is not None:
                x, y, z = _rotate(rot, x, y, z)
                vx, vy, vz = _rotate(rot, vx, vy, vz)
            qa, qh, qk, x, y, z, cl = self._leg_angles(leg, x, y, z)
            feet.append((x, y, z))
            vels.append((vx, vy, vz))
            q += (qa, qh, qk)
            clamped.append(cl)
        self._tick = tick + 1
        out = PlannerOutput(tick, (tick + 1) * dt, self.gait.contacts(tick), tuple(feet),
                            tuple(vels), tuple(q), tuple(clamped), h, self._cmd)
        self._last = out
        return out

    def _leg_angles(self, leg, x, y, z):
        """``(q_abd, q_hip, q_knee, x, y, z, clamped)`` for a foot target of ``leg``: the IK
        angles within the workspace and joint limits and the foot where they put it."""
        qa, qh, qk, cl = solve_leg(leg, x, y, z, self._strict)
        lo = self._q_lo[leg]
        hi = self._q_hi[leg]
        if (cl or qa < lo[0] or qa > hi[0] or qh < lo[1] or qh > hi[1] or qk < lo[2]
                or qk > hi[2]):
            qa, qh, qk, x, y, z = limit_to_joints(leg, qa, qh, qk, lo, hi, self._strict,
                                                  (x, y, z))
            cl = True
        return (qa, qh, qk, x, y, z, cl)

    def _static_output(self):
        """Output for the current state with zero velocities (used after reset)."""
        feet = []
        q = []
        clamped = []
        for leg in range(NUM_LEGS):
            x, y, z = self._feet[leg]
            if self._tilt is not None:
                x, y, z = _rotate(self._tilt, x, y, z)
            qa, qh, qk, x, y, z, cl = self._leg_angles(leg, x, y, z)
            feet.append((x, y, z))
            q += (qa, qh, qk)
            clamped.append(cl)
        return PlannerOutput(self._tick - 1, self._tick * self._dt, (1, 1, 1, 1),
                             tuple(feet), ((0.0, 0.0, 0.0),) * NUM_LEGS, tuple(q),
                             tuple(clamped), self._h, self._cmd)

    # -- targets for the firmware modes --------------------------------------------------
    def joint_targets(self, output=None):
        """JOINT_PD targets of ``output`` (default: the latest): q_ref = the IK angles,
        dq_ref = J(q)^-1 * foot velocity per leg (``ik.joint_velocities``), bounded by the
        geometry's ``max_joint_speed_rad_s`` (zero for a clamped leg or a singular pose)."""
        out = self._last if output is None else output
        q = out.joint_angles
        vmax = self.config.geometry.max_joint_speed_rad_s
        dq = []
        for leg in range(NUM_LEGS):
            if out.clamped[leg]:
                dq += (0.0, 0.0, 0.0)
            else:
                dq += joint_velocities(leg, q[3 * leg], q[3 * leg + 1], q[3 * leg + 2],
                                       out.foot_velocities[leg], vmax, self._jacobian_scratch)
        return JointTargets(q, tuple(dq))

    def cartesian_targets(self, output=None):
        """CARTESIAN_IMPEDANCE targets of ``output`` (default: the latest)."""
        out = self._last if output is None else output
        return CartesianTargets(out.foot_positions, out.foot_velocities)

    def run(self, command, ticks):
        """Step ``ticks`` times under one command; the list of outputs."""
        return [self.step(command) for _ in range(ticks)]
