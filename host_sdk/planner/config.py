"""Configuration of the trot planner: the gait (a contact table), the planner gains and
limits, and the robot geometry, each validated at construction.

The robot-specific numbers live only in ``RobotGeometry`` (built from the one robot
description, ``firmware_py.robot``) and in ``PlannerConfig.default_stance_m``; the gait,
stance and swing code is robot-agnostic and reads everything from these objects.

Contact table orientation (the source of truth of a gait): ``contacts[leg][phase]``, one row
per leg in the order FR, FL, BR, BL and one column per phase; 1 = foot on the ground
(stance), 0 = foot in the air (swing). This is the orientation of the reference controller's
``contact_phases`` (it reads the contacts of a phase as a column), and the only one in which
the reference trot table ``[[1,1,1,0],[1,0,1,1],[1,0,1,1],[1,1,1,0]]`` starts with an
all-feet-down overlap phase: phase 0 = all down, phase 1 = FL+BR swing, phase 2 = all down,
phase 3 = FR+BL swing (diagonal pairs).
"""
import math
from dataclasses import dataclass, field

from firmware_py import robot as _robot
from host_sdk.errors import PupperError

NUM_LEGS = 4


class PlannerConfigError(PupperError, ValueError):
    """A planner or gait configuration value is invalid; ``field`` and ``value`` name it."""

    def __init__(self, message, field=None, value=None):
        super().__init__(message)
        self.field = field
        self.value = value


class UnreachableTarget(PupperError, ValueError):
    """A foot target is outside the leg's workspace (raised only when clamping is off)."""

    def __init__(self, message, leg=None, target=None):
        super().__init__(message)
        self.leg = leg
        self.target = target


def _fail(name, value, why):
    raise PlannerConfigError("%s = %r: %s" % (name, value, why), field=name, value=value)


def _real(name, value):
    """``value`` as a finite float, or PlannerConfigError naming ``name``."""
    if isinstance(value, (bool, str, bytes)):
        _fail(name, value, "must be a number, not %s" % type(value).__name__)
    try:
        v = float(value)
    except (TypeError, ValueError):
        _fail(name, value, "must be a number")
    if not math.isfinite(v):
        _fail(name, value, "must be finite")
    return v


def _check_range(name, value, lo=None, hi=None, lo_open=False, hi_open=False):
    v = _real(name, value)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        _fail(name, value, "must be %s %g" % (">" if lo_open else ">=", lo))
    if hi is not None and (v > hi or (hi_open and v == hi)):
        _fail(name, value, "must be %s %g" % ("<" if hi_open else "<=", hi))
    return v


def _vector(name, value, n):
    """``value`` as a tuple of ``n`` finite floats."""
    try:
        seq = list(value)
    except TypeError:
        _fail(name, value, "must be a sequence of %d numbers" % n)
    if len(seq) != n:
        _fail(name, value, "must have %d entries, has %d" % (n, len(seq)))
    return tuple(_real("%s[%d]" % (name, i), x) for i, x in enumerate(seq))


def _matrix(name, value, rows, cols):
    """``value`` as a tuple of ``rows`` tuples of ``cols`` finite floats."""
    try:
        seq = list(value)
    except TypeError:
        _fail(name, value, "must be a %dx%d sequence" % (rows, cols))
    if len(seq) != rows:
        _fail(name, value, "must have %d rows, has %d" % (rows, len(seq)))
    out = []
    for r, row in enumerate(seq):
        try:
            row = list(row)
        except TypeError:
            _fail("%s[%d]" % (name, r), row, "must be a sequence of %d numbers" % cols)
        if len(row) != cols:
            _fail("%s[%d]" % (name, r), row, "must have %d entries, has %d" % (cols, len(row)))
        out.append(tuple(_real("%s[%d][%d]" % (name, r, c), x) for c, x in enumerate(row)))
    return tuple(out)


# ---------------------------------------------------------------------------------------
# Gait tables: contacts[leg][phase], legs FR, FL, BR, BL; 1 = stance, 0 = swing.

#: Diagonal trot of the reference controller: [overlap, FL+BR swing, overlap, FR+BL swing].
TROT_CONTACTS = ((1, 1, 1, 0), (1, 0, 1, 1), (1, 0, 1, 1), (1, 1, 1, 0))
#: Pace (lateral pairs): [overlap, FL+BL swing, overlap, FR+BR swing].
PACE_CONTACTS = ((1, 1, 1, 0), (1, 0, 1, 1), (1, 1, 1, 0), (1, 0, 1, 1))
#: Bound (front pair, rear pair): [overlap, rear swing, overlap, front swing].
BOUND_CONTACTS = ((1, 1, 1, 0), (1, 1, 1, 0), (1, 0, 1, 1), (1, 0, 1, 1))
#: Four-beat walk, one leg at a time in the order BR, FR, BL, FL with an all-feet-down
#: overlap before each swing: [overlap, BR, overlap, FR, overlap, BL, overlap, FL].
WALK_CONTACTS = (
    (1, 1, 1, 0, 1, 1, 1, 1),   # FR
    (1, 1, 1, 1, 1, 1, 1, 0),   # FL
    (1, 0, 1, 1, 1, 1, 1, 1),   # BR
    (1, 1, 1, 1, 1, 0, 1, 1),   # BL
)
#: Pronk: [all feet down, all feet in the air]. A kinematic example: with a flight phase
#: the body is not carried by the planner's stance feet.
PRONK_CONTACTS = ((1, 0), (1, 0), (1, 0), (1, 0))
#: Standing: every foot always down (the planner then only shifts and tilts the body).
STAND_CONTACTS = ((1,), (1,), (1,), (1,))


@dataclass(frozen=True)
class GaitConfig:
    """A gait: ``contacts[leg][phase]`` (see the module docstring) and phase durations (s).

    Durations are rounded to whole controller ticks by the planner; a phase of exactly 0 s
    is skipped, a positive one must last at least half a tick. Every leg must touch the
    ground in at least one phase.
    """

    contacts: tuple = TROT_CONTACTS
    phase_durations_s: tuple = (0.05, 0.15, 0.05, 0.15)
    name: str = "trot"

    def __post_init__(self):
        table = self.contacts
        try:
            rows = [list(r) for r in table]
        except TypeError:
            _fail("contacts", table, "must be a table contacts[leg][phase]")
        if len(rows) != NUM_LEGS:
            _fail("contacts", table, "must have one row per leg (%d rows: FR, FL, BR, BL), has %d"
                  % (NUM_LEGS, len(rows)))
        n = len(rows[0])
        if n == 0:
            _fail("contacts", table, "must have at least one phase (column)")
        clean = []
        for leg, row in enumerate(rows):
            if len(row) != n:
                _fail("contacts[%d]" % leg, table[leg],
                      "every leg row must have %d phases, this one has %d" % (n, len(row)))
            crow = []
            for ph, x in enumerate(row):
                if isinstance(x, bool):
                    x = int(x)
                if x not in (0, 1):
                    _fail("contacts[%d][%d]" % (leg, ph), x, "must be 0 (swing) or 1 (stance)")
                crow.append(int(x))
            clean.append(tuple(crow))
        try:
            durs = list(self.phase_durations_s)
        except TypeError:
            _fail("phase_durations_s", self.phase_durations_s, "must be a sequence of seconds")
        if len(durs) != n:
            _fail("phase_durations_s", self.phase_durations_s,
                  "must have one duration per phase (%d), has %d" % (n, len(durs)))
        durs = tuple(_check_range("phase_durations_s[%d]" % i, d, lo=0.0)
                     for i, d in enumerate(durs))
        if sum(durs) <= 0.0:
            _fail("phase_durations_s", self.phase_durations_s, "the gait cycle must last > 0 s")
        for leg in range(NUM_LEGS):
            if not any(clean[leg][p] and durs[p] > 0.0 for p in range(n)):
                _fail("contacts[%d]" % leg, clean[leg],
                      "leg %s never touches the ground (needs a stance phase of > 0 s)"
                      % _robot.LEG_NAMES[leg])
        object.__setattr__(self, "contacts", tuple(clean))
        object.__setattr__(self, "phase_durations_s", durs)
        if not isinstance(self.name, str):
            _fail("name", self.name, "must be a string")

    @property
    def num_phases(self):
        return len(self.phase_durations_s)

    @property
    def cycle_s(self):
        """Duration of one gait cycle (s), before rounding to ticks."""
        return sum(self.phase_durations_s)

    @property
    def frequency_hz(self):
        """Gait cycle (stride) frequency (Hz)."""
        return 1.0 / self.cycle_s

    def stance_fraction(self, leg):
        """Fraction of the cycle ``leg`` spends on the ground (its duty factor)."""
        down = sum(d for d, c in zip(self.phase_durations_s, self.contacts[leg]) if c)
        return down / self.cycle_s

    def swing_fraction(self, leg):
        """Fraction of the cycle ``leg`` spends in the air."""
        return 1.0 - self.stance_fraction(leg)

    # -- named gaits -----------------------------------------------------------------
    @classmethod
    def trot(cls, overlap_s=0.05, swing_s=0.15):
        """Diagonal trot [overlap, swing, overlap, swing] (reference: 0.05 s, 0.15 s)."""
        return cls(TROT_CONTACTS, (overlap_s, swing_s, overlap_s, swing_s), "trot")

    @classmethod
    def pace(cls, overlap_s=0.05, swing_s=0.15):
        """Pace (lateral pairs swing together)."""
        return cls(PACE_CONTACTS, (overlap_s, swing_s, overlap_s, swing_s), "pace")

    @classmethod
    def bound(cls, overlap_s=0.05, swing_s=0.15):
        """Bound (front pair, then rear pair)."""
        return cls(BOUND_CONTACTS, (overlap_s, swing_s, overlap_s, swing_s), "bound")

    @classmethod
    def walk(cls, overlap_s=0.05, swing_s=0.15):
        """Four-beat walk, one leg in the air at a time."""
        return cls(WALK_CONTACTS, (overlap_s, swing_s) * 4, "walk")

    @classmethod
    def pronk(cls, stance_s=0.2, flight_s=0.1):
        """Pronk: all feet down, then all feet in the air."""
        return cls(PRONK_CONTACTS, (stance_s, flight_s), "pronk")

    @classmethod
    def stand(cls, cycle_s=0.1):
        """All feet always down."""
        return cls(STAND_CONTACTS, (cycle_s,), "stand")

    @classmethod
    def from_frequency(cls, kind, frequency_hz, stance_fraction):
        """A named gait from its cycle frequency (Hz) and per-leg stance fraction (duty factor).

        ``kind`` is "trot", "pace" or "bound" (stance fraction in [0.5, 1)), "walk" ([0.75, 1))
        or "pronk" ((0, 1)). The reference trot is 2.5 Hz with stance fraction 0.625.
        """
        f = _check_range("frequency_hz", frequency_hz, lo=0.0, lo_open=True)
        kinds = ("trot", "pace", "bound", "walk", "pronk")
        if kind not in kinds:
            _fail("kind", kind, "must be one of %s" % ", ".join(kinds))
        lo = {"walk": 0.75, "pronk": 0.0}.get(kind, 0.5)
        d = _check_range("stance_fraction", stance_fraction, lo=lo, hi=1.0,
                         lo_open=(kind == "pronk"), hi_open=True)
        period = 1.0 / f
        swing = (1.0 - d) * period
        if kind == "pronk":
            return cls.pronk(stance_s=d * period, flight_s=swing)
        if kind == "walk":
            return cls.walk(overlap_s=max(0.0, 0.25 * period - swing), swing_s=swing)
        return getattr(cls, kind)(overlap_s=max(0.0, 0.5 * period - swing), swing_s=swing)


# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RobotGeometry:
    """Leg geometry and limits of the robot (m, rad), legs FR, FL, BR, BL.

    ``leg_origins_m``: abduction axis origin per leg (body frame); ``leg_sides``: +1 left,
    -1 right; the hip sits ``abduction_offset_m`` further out laterally; ``upper_leg_m``
    hip to knee, ``lower_leg_m`` knee to foot; ``q_min_rad`` / ``q_max_rad`` joint limits
    (12 each, index 3*leg + joint); ``max_joint_speed_rad_s`` bounds the joint velocity
    targets. Joint conventions as in ``firmware_py.robot``.

    The planner solves its joint angles with the firmware's kinematics
    (``firmware_py.kinematics``, built on ``firmware_py.robot``), so the leg dimensions
    (origins, sides, offset, leg lengths) must be the robot description's; the joint
    limits and the speed bound may be tighter or wider.
    """

    leg_origins_m: tuple = _robot.LEG_ORIGINS_M
    leg_sides: tuple = _robot.LEG_SIDES
    abduction_offset_m: float = _robot.ABDUCTION_OFFSET_M
    upper_leg_m: float = _robot.UPPER_LEG_M
    lower_leg_m: float = _robot.LOWER_LEG_M
    q_min_rad: tuple = _robot.Q_MIN_RAD
    q_max_rad: tuple = _robot.Q_MAX_RAD
    max_joint_speed_rad_s: float = _robot.MAX_OUTPUT_SPEED_RAD_S

    def __post_init__(self):
        object.__setattr__(self, "leg_origins_m", _matrix("leg_origins_m", self.leg_origins_m,
                                                          NUM_LEGS, 3))
        sides = _vector("leg_sides", self.leg_sides, NUM_LEGS)
        for i, s in enumerate(sides):
            if s not in (-1.0, 1.0):
                _fail("leg_sides[%d]" % i, s, "must be +1 (left) or -1 (right)")
        object.__setattr__(self, "leg_sides", sides)
        object.__setattr__(self, "abduction_offset_m",
                           _check_range("abduction_offset_m", self.abduction_offset_m, lo=0.0))
        object.__setattr__(self, "upper_leg_m",
                           _check_range("upper_leg_m", self.upper_leg_m, lo=0.0, lo_open=True))
        object.__setattr__(self, "lower_leg_m",
                           _check_range("lower_leg_m", self.lower_leg_m, lo=0.0, lo_open=True))
        robot_dimensions = (
            ("leg_origins_m", _matrix("LEG_ORIGINS_M", _robot.LEG_ORIGINS_M, NUM_LEGS, 3)),
            ("leg_sides", _vector("LEG_SIDES", _robot.LEG_SIDES, NUM_LEGS)),
            ("abduction_offset_m", float(_robot.ABDUCTION_OFFSET_M)),
            ("upper_leg_m", float(_robot.UPPER_LEG_M)),
            ("lower_leg_m", float(_robot.LOWER_LEG_M)))
        for name, expected in robot_dimensions:
            if getattr(self, name) != expected:
                _fail(name, getattr(self, name), "must be firmware_py.robot's %r (the planner "
                      "uses the firmware's kinematics)" % (expected,))
        qmin = _vector("q_min_rad", self.q_min_rad, 3 * NUM_LEGS)
        qmax = _vector("q_max_rad", self.q_max_rad, 3 * NUM_LEGS)
        for j in range(3 * NUM_LEGS):
            if qmax[j] < qmin[j]:
                _fail("q_max_rad[%d]" % j, qmax[j], "below q_min_rad[%d] = %r" % (j, qmin[j]))
        object.__setattr__(self, "q_min_rad", qmin)
        object.__setattr__(self, "q_max_rad", qmax)
        object.__setattr__(self, "max_joint_speed_rad_s", _check_range(
            "max_joint_speed_rad_s", self.max_joint_speed_rad_s, lo=0.0, lo_open=True))

    @classmethod
    def from_robot(cls, robot_module=_robot):
        """The geometry of a robot description module shaped like ``firmware_py.robot``."""
        return cls(robot_module.LEG_ORIGINS_M, robot_module.LEG_SIDES,
                   robot_module.ABDUCTION_OFFSET_M, robot_module.UPPER_LEG_M,
                   robot_module.LOWER_LEG_M, robot_module.Q_MIN_RAD, robot_module.Q_MAX_RAD,
                   robot_module.MAX_OUTPUT_SPEED_RAD_S)


def _default_gait():
    return GaitConfig.trot()


@dataclass(frozen=True)
class PlannerConfig:
    """Everything the trot planner needs; defaults are the reference controller's.

    Units: s, m, m/s, rad, rad/s. ``alpha`` / ``beta`` scale the Raibert touchdown offset
    (fraction of the stance displacement / stance rotation placed ahead of the default
    stance). ``default_stance_m``: nominal foot positions (x, y used; z is replaced by the
    body height; the range min..max keeps the default 0.08 m swing clearance within the
    joint limits). ``clamp_unreachable``: True moves out-of-reach targets to the workspace
    boundary and clips joint angles to the joint limits (flagging both in the output);
    False raises ``UnreachableTarget`` instead.
    """

    dt_s: float = 0.01
    gait: GaitConfig = field(default_factory=_default_gait)
    z_clearance_m: float = 0.08
    alpha: float = 0.5
    beta: float = 0.5
    default_stance_m: tuple = field(default_factory=_robot.default_stance)
    body_height_m: float = _robot.DEFAULT_BODY_HEIGHT_M
    min_body_height_m: float = 0.10
    max_body_height_m: float = 0.17
    max_vx_m_s: float = 0.6
    max_vy_m_s: float = 0.6
    max_yaw_rate_rad_s: float = 2.5
    max_pitch_rad: float = math.radians(30.0)
    max_roll_rad: float = math.radians(30.0)
    stance_z_time_constant_s: float = 0.02
    geometry: RobotGeometry = field(default_factory=RobotGeometry)
    clamp_unreachable: bool = True

    def __post_init__(self):
        s = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        s("dt_s", _check_range("dt_s", self.dt_s, lo=0.0, hi=0.1, lo_open=True))
        if not isinstance(self.gait, GaitConfig):
            _fail("gait", self.gait, "must be a GaitConfig")
        if not isinstance(self.geometry, RobotGeometry):
            _fail("geometry", self.geometry, "must be a RobotGeometry")
        for i, d in enumerate(self.gait.phase_durations_s):
            if 0.0 < d < 0.5 * self.dt_s:
                _fail("gait.phase_durations_s[%d]" % i, d,
                      "shorter than half a controller tick (dt_s = %g s)" % self.dt_s)
        s("z_clearance_m", _check_range("z_clearance_m", self.z_clearance_m, lo=0.0, hi=0.3))
        s("alpha", _check_range("alpha", self.alpha, lo=0.0, hi=1.0))
        s("beta", _check_range("beta", self.beta, lo=0.0, hi=1.0))
        s("default_stance_m", _matrix("default_stance_m", self.default_stance_m, NUM_LEGS, 3))
        s("min_body_height_m",
          _check_range("min_body_height_m", self.min_body_height_m, lo=0.0, lo_open=True))
        s("max_body_height_m", _check_range("max_body_height_m", self.max_body_height_m,
                                            lo=self.min_body_height_m))
        s("body_height_m", _check_range("body_height_m", self.body_height_m,
                                        lo=self.min_body_height_m, hi=self.max_body_height_m))
        for name in ("max_vx_m_s", "max_vy_m_s", "max_yaw_rate_rad_s"):
            s(name, _check_range(name, getattr(self, name), lo=0.0))
        for name in ("max_pitch_rad", "max_roll_rad"):
            s(name, _check_range(name, getattr(self, name), lo=0.0, hi=0.5 * math.pi))
        s("stance_z_time_constant_s", _check_range(
            "stance_z_time_constant_s", self.stance_z_time_constant_s, lo=0.0, lo_open=True))
        if not isinstance(self.clamp_unreachable, bool):
            _fail("clamp_unreachable", self.clamp_unreachable, "must be True or False")

    def with_gait(self, gait):
        """A copy of this configuration with another ``GaitConfig``."""
        from dataclasses import replace
        return replace(self, gait=gait)
