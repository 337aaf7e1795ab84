"""Typed motion commands and the firmware configuration, validated before they are sent.

Each class mirrors one host->firmware message of ``protocol.schema``. Values are SI (rad,
rad/s, Nm, m, m/s, N, N/m, N s/m, A, ms); arrays take any sequence or numpy array. Per-joint
fields have 12 values in actuator order (index = 3 * leg + joint, legs FR, FL, BR, BL,
joints abduction, hip, knee); Cartesian fields are 4 legs x (x, y, z) in the body frame
(x forward, y left, z up) and accept a (4, 3) array or 12 flat values. A scalar is broadcast
to every entry, and for Cartesian fields one (x, y, z) triple is broadcast to every leg.

Validation happens at construction: wrong shape, NaN/infinity or a value outside its limits
raises ``InvalidCommand`` naming the field, the value and (for arrays) the index, so a bad
command never reaches the wire. ``to_wire()`` returns ``(message name, fields)`` for
``protocol.wire.encode``. Instances are immutable (their arrays are read-only).
"""
import math

import numpy as np

from firmware_py import robot
from host_sdk.errors import InvalidCommand

NUM_JOINTS = robot.NUM_JOINTS
NUM_LEGS = robot.NUM_LEGS

# Sanity bounds of the SDK (the firmware enforces its own, configurable, limits as well).
MAX_JOINT_TORQUE_NM = 10.0          # far above the M2006 P36 peak (~3.2 Nm): catches unit slips
MAX_JOINT_SPEED_RAD_S = robot.MAX_OUTPUT_SPEED_RAD_S * 2.0
MAX_FOOT_DISTANCE_M = 0.5           # |r_ref| component bound (the legs reach ~0.25 m)
MAX_FOOT_SPEED_M_S = 10.0
MAX_FOOT_FORCE_N = 200.0
_LIMIT_SLACK_RAD = 1e-6             # float32 round-off of a limit read back from telemetry
# A q_ref at most this far beyond a joint limit is clamped to the limit (a joint on its
# hard stop reads a little past it); farther out it is refused. The firmware's own rule.
Q_LIMIT_TOLERANCE_RAD = robot.Q_LIMIT_TOLERANCE_RAD
_Q_MIN = tuple(float(x) for x in robot.Q_MIN_RAD)
_Q_MAX = tuple(float(x) for x in robot.Q_MAX_RAD)

# Default gains: the original firmware's joint PD (10 A/rad, 2 A s/rad) converted to SI
# with 36 * 0.0069 Nm/A = 0.2484 Nm/A at the output, rounded.
DEFAULT_JOINT_KP_NM_PER_RAD = 2.5
DEFAULT_JOINT_KD_NM_S_PER_RAD = 0.1
DEFAULT_CART_KP_N_PER_M = (400.0, 400.0, 400.0)
DEFAULT_CART_KD_N_S_PER_M = (8.0, 8.0, 8.0)

# Firmware configuration defaults and bounds: the firmware's own table (firmware_py.config,
# portable code shared with the board) so a Config() is what a fresh firmware uses and a
# value the firmware would NACK is refused here already, with the field named.
_LOCAL_DEFAULTS = {
    "watchdog_timeout_ms": 50, "damping_timeout_ms": 1000, "feedback_timeout_ms": 10,
    "telemetry_decimation": 1, "current_limit_a": 7.0,
    "q_min": robot.Q_MIN_RAD, "q_max": robot.Q_MAX_RAD,
    "kp_max": 20.0, "kd_max": 2.0, "cart_kp_max": 5000.0, "cart_kd_max": 250.0,
    "damping_kd": 0.1, "zero_offset": (0.0,) * robot.NUM_JOINTS,
}
_LOCAL_LIMITS = {
    "watchdog_timeout_ms": (5, 5000), "damping_timeout_ms": (0, 60000),
    "feedback_timeout_ms": (2, 1000), "telemetry_decimation": (1, 1000),
    "current_limit_a": (0.1, robot.MAX_CURRENT_A),
    "q_min": (-2 * math.pi, 2 * math.pi), "q_max": (-2 * math.pi, 2 * math.pi),
    "kp_max": (0.0, 100.0), "kd_max": (0.0, 10.0), "cart_kp_max": (0.0, 20000.0),
    "cart_kd_max": (0.0, 1000.0), "damping_kd": (0.0, 10.0), "zero_offset": (-100.0, 100.0),
}
try:
    from firmware_py import config as _fw_config
    CONFIG_DEFAULTS = dict(_LOCAL_DEFAULTS, **getattr(_fw_config, "DEFAULTS", {}))
    CONFIG_LIMITS = dict(_LOCAL_LIMITS, **getattr(_fw_config, "LIMITS", {}))
except ImportError:  # an SDK-only install without the firmware package
    CONFIG_DEFAULTS = dict(_LOCAL_DEFAULTS)
    CONFIG_LIMITS = dict(_LOCAL_LIMITS)

DEFAULT_WATCHDOG_TIMEOUT_MS = CONFIG_DEFAULTS["watchdog_timeout_ms"]
DEFAULT_DAMPING_TIMEOUT_MS = CONFIG_DEFAULTS["damping_timeout_ms"]
DEFAULT_FEEDBACK_TIMEOUT_MS = CONFIG_DEFAULTS["feedback_timeout_ms"]
DEFAULT_TELEMETRY_DECIMATION = CONFIG_DEFAULTS["telemetry_decimation"]
DEFAULT_CURRENT_LIMIT_A = CONFIG_DEFAULTS["current_limit_a"]
DEFAULT_KP_MAX_NM_PER_RAD = CONFIG_DEFAULTS["kp_max"]
DEFAULT_KD_MAX_NM_S_PER_RAD = CONFIG_DEFAULTS["kd_max"]
DEFAULT_CART_KP_MAX_N_PER_M = CONFIG_DEFAULTS["cart_kp_max"]
DEFAULT_CART_KD_MAX_N_S_PER_M = CONFIG_DEFAULTS["cart_kd_max"]
DEFAULT_DAMPING_KD_NM_S_PER_RAD = CONFIG_DEFAULTS["damping_kd"]


def _fail(cls_name, field, message, value, index=None):
    where = "%s.%s" % (cls_name, field) if index is None else "%s.%s[%d]" % (cls_name, field,
                                                                              index)
    raise InvalidCommand("%s = %r: %s" % (where, value, message), field=field, value=value,
                         index=index)


def _as_float_array(cls_name, field, value):
    try:
        a = np.array(value, dtype=float)    # always a copy: the caller's array stays theirs
    except (TypeError, ValueError):
        _fail(cls_name, field, "not a number or sequence of numbers", value)
    return a


def joint_vector(value, field="value", owner="command"):
    """``value`` (scalar or 12 values) -> float64 array of shape (12,); InvalidCommand if not."""
    a = _as_float_array(owner, field, value)
    if a.ndim == 0:
        return np.full(NUM_JOINTS, float(a))
    if a.shape != (NUM_JOINTS,):
        _fail(owner, field, "needs 12 joint values (or one scalar), got shape %s"
              % (a.shape,), value)
    return a


def leg_vector(value, field="value", owner="command"):
    """``value`` (scalar, (x, y, z) for every leg, (4, 3) or 12 flat) -> shape (12,)."""
    a = _as_float_array(owner, field, value)
    if a.ndim == 0:
        a = np.full(NUM_JOINTS, float(a))
    elif a.shape == (3,):
        a = np.tile(a, NUM_LEGS)
    elif a.shape in ((NUM_LEGS, 3), (NUM_JOINTS,)):
        a = a.reshape(NUM_JOINTS).copy()
    else:
        _fail(owner, field, "needs 4 legs x (x, y, z): shape (4, 3), 12 values, one (x, y, z) "
              "or a scalar; got shape %s" % (a.shape,), value)
    return a


def _check(owner, field, a, lo=None, hi=None, what=None, slack=0.0, clamp=False):
    """Finite and within [lo, hi] (scalars or per-entry sequences); raises naming the index.
    An entry at most ``slack`` beyond a bound passes; with ``clamp`` it is set to the bound.

    The fast path works on a Python list (for 12 values far cheaper than numpy calls); the
    slow path only runs to find and report the first offending entry (or to clamp)."""
    vals = a.tolist()
    s = 0.0 if clamp else slack         # clamp: the quick test is exact, the slow path clamps
    bad = not math.isfinite(sum(vals))
    if not bad and lo is not None:
        if isinstance(lo, (int, float)):
            bad = min(vals) < lo - s
        else:
            bad = any(x < b - s for x, b in zip(vals, lo))
    if not bad and hi is not None:
        if isinstance(hi, (int, float)):
            bad = max(vals) > hi + s
        else:
            bad = any(x > b + s for x, b in zip(vals, hi))
    if bad:
        for i, x in enumerate(vals):
            if not math.isfinite(x):
                _fail(owner, field, "not finite", x, i)
        for i, x in enumerate(vals):
            if lo is not None:
                b = lo if isinstance(lo, (int, float)) else lo[i]
                if x < b - slack:
                    _fail(owner, field, what or "below the limit %r" % float(b), x, i)
                if clamp and x < b:
                    a[i] = b
            if hi is not None:
                b = hi if isinstance(hi, (int, float)) else hi[i]
                if x > b + slack:
                    _fail(owner, field, what or "above the limit %r" % float(b), x, i)
                if clamp and x > b:
                    a[i] = b
    a.flags.writeable = False
    return a


def _readonly(a):
    a.flags.writeable = False
    return a


class _Message:
    """Common behaviour: array fields listed in ``FIELDS``, equality, repr, to_wire."""

    MESSAGE = None
    FIELDS = ()

    def to_wire(self):
        """``(message name, {field: list of floats})`` ready for ``protocol.wire.encode``."""
        return self.MESSAGE, {f: getattr(self, f).tolist() for f in self.FIELDS}

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(np.array_equal(getattr(self, f), getattr(other, f)) for f in self.FIELDS)

    def __hash__(self):
        return hash(tuple(tuple(getattr(self, f).tolist()) for f in self.FIELDS))

    def __setattr__(self, name, value):
        if getattr(self, "_frozen", False):
            raise AttributeError("%s is immutable; build a new one" % type(self).__name__)
        object.__setattr__(self, name, value)

    def __repr__(self):
        parts = ", ".join("%s=%s" % (f, np.array2string(getattr(self, f), precision=4,
                                                        separator=", ", max_line_width=1000))
                          for f in self.FIELDS)
        return "%s(%s)" % (type(self).__name__, parts)


class TorqueCommand(_Message):
    """TORQUE mode: joint torques ``tau`` (Nm, 12 values or one scalar) passed through the
    firmware's actuator model. |tau| <= MAX_JOINT_TORQUE_NM (the firmware then applies its
    current limit)."""

    MESSAGE = "TORQUE_COMMAND"
    FIELDS = ("tau",)

    def __init__(self, tau):
        n = type(self).__name__
        self.tau = _check(n, "tau", joint_vector(tau, "tau", n),
                          -MAX_JOINT_TORQUE_NM, MAX_JOINT_TORQUE_NM)
        self._frozen = True


class JointPDCommand(_Message):
    """JOINT_PD mode: tau = kp (q_ref - q) + kd (dq_ref - dq) + tau_ff, per joint.

    ``q_ref`` joint position targets (rad, within the robot's joint limits; a target at
    most ``Q_LIMIT_TOLERANCE_RAD`` (four encoder counts, 8.5e-5 rad) beyond a limit, as a
    joint lying on its hard stop reads, is clamped to the limit), ``dq_ref``
    velocity targets (rad/s), ``kp`` (Nm/rad, >= 0), ``kd`` (Nm s/rad, >= 0) and ``tau_ff``
    feed-forward torque (Nm). Each takes 12 values or one scalar for every joint. Default
    gains are the original firmware's converted to SI.
    """

    MESSAGE = "JOINT_PD_COMMAND"
    FIELDS = ("q_ref", "dq_ref", "kp", "kd", "tau_ff")

    def __init__(self, q_ref, dq_ref=0.0, kp=DEFAULT_JOINT_KP_NM_PER_RAD,
                 kd=DEFAULT_JOINT_KD_NM_S_PER_RAD, tau_ff=0.0):
        n = type(self).__name__
        self.q_ref = _check(n, "q_ref", joint_vector(q_ref, "q_ref", n), _Q_MIN, _Q_MAX,
                            slack=Q_LIMIT_TOLERANCE_RAD, clamp=True)
        self.dq_ref = _check(n, "dq_ref", joint_vector(dq_ref, "dq_ref", n),
                             -MAX_JOINT_SPEED_RAD_S, MAX_JOINT_SPEED_RAD_S)
        self.kp = _check(n, "kp", joint_vector(kp, "kp", n), 0.0, None, "must be >= 0")
        self.kd = _check(n, "kd", joint_vector(kd, "kd", n), 0.0, None, "must be >= 0")
        self.tau_ff = _check(n, "tau_ff", joint_vector(tau_ff, "tau_ff", n),
                             -MAX_JOINT_TORQUE_NM, MAX_JOINT_TORQUE_NM)
        self._frozen = True


class CartesianImpedanceCommand(_Message):
    """CARTESIAN_IMPEDANCE mode, per leg: F = kp (r_ref - r) + kd (v_ref - v) + f_ff and
    tau = J^T F, everything in the body frame.

    ``r_ref`` foot position targets (m), ``v_ref`` foot velocity targets (m/s), ``f_ff``
    feed-forward foot force (N), ``kp`` stiffness (N/m, >= 0) and ``kd`` damping (N s/m,
    >= 0) per axis. Each takes a (4, 3) array, 12 flat values, one (x, y, z) triple for all
    legs, or a scalar. Properties ``r_ref_legs`` etc. give the (4, 3) view.
    """

    MESSAGE = "CARTESIAN_IMPEDANCE_COMMAND"
    FIELDS = ("r_ref", "v_ref", "f_ff", "kp", "kd")

    def __init__(self, r_ref, v_ref=0.0, f_ff=0.0, kp=DEFAULT_CART_KP_N_PER_M,
                 kd=DEFAULT_CART_KD_N_S_PER_M):
        n = type(self).__name__
        self.r_ref = _check(n, "r_ref", leg_vector(r_ref, "r_ref", n),
                            -MAX_FOOT_DISTANCE_M, MAX_FOOT_DISTANCE_M)
        self.v_ref = _check(n, "v_ref", leg_vector(v_ref, "v_ref", n),
                            -MAX_FOOT_SPEED_M_S, MAX_FOOT_SPEED_M_S)
        self.f_ff = _check(n, "f_ff", leg_vector(f_ff, "f_ff", n),
                           -MAX_FOOT_FORCE_N, MAX_FOOT_FORCE_N)
        self.kp = _check(n, "kp", leg_vector(kp, "kp", n), 0.0, None, "must be >= 0")
        self.kd = _check(n, "kd", leg_vector(kd, "kd", n), 0.0, None, "must be >= 0")
        self._frozen = True

    @property
    def r_ref_legs(self):
        """``r_ref`` as a read-only (4, 3) array (legs FR, FL, BR, BL; x, y, z)."""
        return self.r_ref.reshape(NUM_LEGS, 3)

    @property
    def v_ref_legs(self):
        return self.v_ref.reshape(NUM_LEGS, 3)

    @property
    def f_ff_legs(self):
        return self.f_ff.reshape(NUM_LEGS, 3)


COMMAND_TYPES = (TorqueCommand, JointPDCommand, CartesianImpedanceCommand)


def persist_flag(value):
    """SET_CONFIG.persist on the wire (0 or 1) from True/False or 1/0 (numpy bools too);
    anything else raises ``InvalidCommand`` naming the value, as the firmware NACKs it,
    so ``persist=7`` is an error, not "true"."""
    if isinstance(value, (bool, np.bool_)):
        return 1 if value else 0
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return int(value)
    raise InvalidCommand("Config.persist = %r: must be True/False (or 1/0)" % (value,),
                         field="persist", value=value)

_UINT16_FIELDS = ("watchdog_timeout_ms", "damping_timeout_ms", "feedback_timeout_ms",
                  "telemetry_decimation")
_FLOAT_FIELDS = ("current_limit_a", "kp_max", "kd_max", "cart_kp_max", "cart_kd_max",
                 "damping_kd")
_ARRAY_FIELDS = ("q_min", "q_max", "zero_offset")


class Config(_Message):
    """The firmware configuration (SET_CONFIG / CONFIG); defaults equal the firmware's.

    - ``watchdog_timeout_ms`` (50): no valid command for this long -> DAMPING (latched).
    - ``damping_timeout_ms`` (1000): time in DAMPING after a watchdog trip before IDLE.
    - ``feedback_timeout_ms`` (10): a motor silent this long -> FEEDBACK_LOST fault.
    - ``telemetry_decimation`` (1): one TELEMETRY every N control ticks (1 kHz / N).
    - ``current_limit_a`` (7.0): per-motor current limit, 0.1..10 A.
    - ``q_min`` / ``q_max`` (rad, 12 each; the robot's joint limits): position limits.
    - ``kp_max`` (Nm/rad), ``kd_max`` (Nm s/rad): caps on JOINT_PD gains.
    - ``cart_kp_max`` (N/m), ``cart_kd_max`` (N s/m): caps on CARTESIAN_IMPEDANCE gains.
    - ``damping_kd`` (Nm s/rad): joint damping gain in DAMPING mode.
    - ``zero_offset`` (rad, 12): joint angle at the motor's zero (calibration).

    Bounds are the firmware's (``CONFIG_LIMITS``, from ``firmware_py.config``).
    ``replace(**changes)`` returns a modified copy; ``to_wire(persist=False)`` the
    SET_CONFIG fields; ``from_fields(dict)`` builds one from a CONFIG message.
    """

    MESSAGE = "SET_CONFIG"
    FIELDS = _UINT16_FIELDS + _FLOAT_FIELDS + _ARRAY_FIELDS
    ORDER = ("watchdog_timeout_ms", "damping_timeout_ms", "feedback_timeout_ms",
             "telemetry_decimation", "current_limit_a", "q_min", "q_max", "kp_max", "kd_max",
             "cart_kp_max", "cart_kd_max", "damping_kd", "zero_offset")

    def __init__(self, watchdog_timeout_ms=DEFAULT_WATCHDOG_TIMEOUT_MS,
                 damping_timeout_ms=DEFAULT_DAMPING_TIMEOUT_MS,
                 feedback_timeout_ms=DEFAULT_FEEDBACK_TIMEOUT_MS,
                 telemetry_decimation=DEFAULT_TELEMETRY_DECIMATION,
                 current_limit_a=DEFAULT_CURRENT_LIMIT_A,
                 q_min=CONFIG_DEFAULTS["q_min"], q_max=CONFIG_DEFAULTS["q_max"],
                 kp_max=DEFAULT_KP_MAX_NM_PER_RAD, kd_max=DEFAULT_KD_MAX_NM_S_PER_RAD,
                 cart_kp_max=DEFAULT_CART_KP_MAX_N_PER_M,
                 cart_kd_max=DEFAULT_CART_KD_MAX_N_S_PER_M,
                 damping_kd=DEFAULT_DAMPING_KD_NM_S_PER_RAD,
                 zero_offset=CONFIG_DEFAULTS["zero_offset"]):
        n = "Config"
        given = {"watchdog_timeout_ms": watchdog_timeout_ms,
                 "damping_timeout_ms": damping_timeout_ms,
                 "feedback_timeout_ms": feedback_timeout_ms,
                 "telemetry_decimation": telemetry_decimation,
                 "current_limit_a": current_limit_a, "kp_max": kp_max, "kd_max": kd_max,
                 "cart_kp_max": cart_kp_max, "cart_kd_max": cart_kd_max,
                 "damping_kd": damping_kd}
        for name in _UINT16_FIELDS:
            v = given[name]
            lo, hi = CONFIG_LIMITS[name]
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                if isinstance(v, (float, np.floating)) and math.isfinite(v) and v == int(v):
                    v = int(v)
                else:
                    _fail(n, name, "must be an integer", v)
            v = int(v)
            if not lo <= v <= hi:
                _fail(n, name, "must be within %d..%d" % (lo, hi), v)
            object.__setattr__(self, name, v)
        for name in _FLOAT_FIELDS:
            v = given[name]
            lo, hi = CONFIG_LIMITS[name]
            try:
                f = float(v)
            except (TypeError, ValueError):
                _fail(n, name, "not a number", v)
            if not math.isfinite(f):
                _fail(n, name, "not finite", v)
            if not lo <= f <= hi:
                _fail(n, name, "must be within %g..%g" % (lo, hi), v)
            object.__setattr__(self, name, f)
        arrays = {}
        for name, v in (("q_min", q_min), ("q_max", q_max), ("zero_offset", zero_offset)):
            lo, hi = CONFIG_LIMITS[name]
            arrays[name] = _check(n, name, joint_vector(v, name, n), lo, hi,
                                  slack=_LIMIT_SLACK_RAD)
        qmin, qmax = arrays["q_min"], arrays["q_max"]
        bad = qmin >= qmax
        if bad.any():
            i = int(np.argmax(bad))
            _fail(n, "q_max", "must be greater than q_min[%d] = %r" % (i, float(qmin[i])),
                  float(qmax[i]), i)
        for name, a in arrays.items():
            object.__setattr__(self, name, a)
        self._frozen = True

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        for f in self.FIELDS:
            a, b = getattr(self, f), getattr(other, f)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    def __hash__(self):
        return hash(tuple(tuple(v) if isinstance(v, list) else v
                          for v in self.as_dict(lists=True).values()))

    def isclose(self, other, rtol=1e-6, atol=1e-6):
        """Equal up to float32 rounding (the wire stores float32)."""
        for f in self.FIELDS:
            a, b = getattr(self, f), getattr(other, f)
            if not np.allclose(a, b, rtol=rtol, atol=atol):
                return False
        return True

    def as_dict(self, lists=True):
        """Fields in wire order; arrays as lists (``lists=True``) or numpy arrays."""
        d = {}
        for f in self.ORDER:
            v = getattr(self, f)
            if isinstance(v, np.ndarray) and lists:
                v = v.tolist()
            d[f] = v
        return d

    def replace(self, **changes):
        """A copy with ``changes`` applied (validated like the constructor)."""
        unknown = [k for k in changes if k not in self.FIELDS]
        if unknown:
            raise InvalidCommand("Config has no field %r (fields: %s)" % (
                unknown[0], ", ".join(self.ORDER)), field=unknown[0], value=changes[unknown[0]])
        d = self.as_dict(lists=False)
        d.update(changes)
        return Config(**d)

    def to_wire(self, persist=False):
        """``("SET_CONFIG", fields)``; ``persist`` (True/False or 1/0, see
        ``persist_flag``) also writes the board's config store."""
        d = self.as_dict(lists=True)
        d["persist"] = persist_flag(persist)
        return "SET_CONFIG", d

    @classmethod
    def from_fields(cls, fields):
        """Build from a CONFIG message's fields (a dict or an object with attributes)."""
        if not isinstance(fields, dict):
            fields = {f: getattr(fields, f) for f in cls.ORDER}
        return cls(**{f: fields[f] for f in cls.ORDER})

    def __repr__(self):
        parts = []
        for f in self.ORDER:
            v = getattr(self, f)
            if isinstance(v, np.ndarray):
                v = np.array2string(v, precision=4, separator=", ", max_line_width=1000)
            else:
                v = repr(v)
            parts.append("%s=%s" % (f, v))
        return "Config(%s)" % ", ".join(parts)
