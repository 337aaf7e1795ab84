"""Gait parameters: everything a gait is, validated, and its JSON form.

``GaitParams`` holds the planner's parameters (swing and overlap times, step height, body
height, Raibert gains, limits), the command gains of both firmware modes and the trot
driver's own (command ramp, IMU heading hold, stand-up). It round-trips through JSON
(``pupper bench sprint --gait FILE``); bad values raise ``InvalidCommand`` naming the field.
"""
import json
import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from firmware_py import robot as _robot
from host_sdk.errors import InvalidCommand, PupperError
from host_sdk.planner import GaitConfig, PlannerConfig

MODES = ("joint_pd", "cartesian")


class LocomotionError(PupperError):
    """The locomotion driver could not do what it was asked (no answer, arming refused,
    bad parameter); the message says which and why."""


def _triple(name, value, lo=0.0):
    """A scalar or (a, b, c) -> tuple of 3 finite floats >= lo; InvalidCommand naming it."""
    if isinstance(value, (bool, str, bytes)):
        raise InvalidCommand("GaitParams.%s = %r: must be a number or 3 numbers" % (name, value),
                             field=name, value=value)
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidCommand("GaitParams.%s = %r: must be a number or 3 numbers"
                             % (name, value), field=name, value=value) from None
    if a.ndim == 0:
        a = np.full(3, float(a))
    if a.shape != (3,):
        raise InvalidCommand("GaitParams.%s = %r: needs one value or 3 (abduction/x, hip/y, "
                             "knee/z)" % (name, value), field=name, value=value)
    if not np.all(np.isfinite(a)) or np.any(a < lo):
        raise InvalidCommand("GaitParams.%s = %r: every entry must be finite and >= %g"
                             % (name, value, lo), field=name, value=value)
    return tuple(float(x) for x in a)


def _number(name, value, lo=None, hi=None):
    if isinstance(value, (bool, str, bytes)) or value is None:
        raise InvalidCommand("GaitParams.%s = %r: must be a number" % (name, value),
                             field=name, value=value)
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidCommand("GaitParams.%s = %r: must be a number" % (name, value),
                             field=name, value=value) from None
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise InvalidCommand("GaitParams.%s = %r: must be finite and within %s..%s"
                             % (name, value, lo, hi), field=name, value=value)
    return v


@dataclass(frozen=True)
class GaitParams:
    """A complete gait: planner parameters, command gains and driver settings (SI units).

    Planner (``host_sdk.planner.PlannerConfig``): ``swing_s`` and ``overlap_s`` (the trot's
    phase durations), ``z_clearance_m`` (step height), ``body_height_m``,
    ``stance_x_shift_m`` (the default stance's forward shift: where the feet stand relative to
    the body, hence to the centre of mass; DESIGN.md's 0.005 m), ``alpha``/``beta``
    (Raibert touchdown gains), ``max_vx_m_s``/``max_vy_m_s``/``max_yaw_rate_rad_s`` (the
    planner clips commands to these), and ``planner`` (any other PlannerConfig field by
    name). Gains: JOINT_PD ``kp_nm_per_rad``/``kd_nm_s_per_rad`` and CARTESIAN_IMPEDANCE
    ``cart_kp_n_per_m``/``cart_kd_n_s_per_m``, each one value or 3 (per joint abduction,
    hip, knee; per axis x, y, z). Driver: ``mode`` ("joint_pd" or "cartesian"),
    ``vx_m_s`` (the forward command the benchmarks use), ``accel_m_s2`` (the command ramps
    from rest at this rate), ``heading_kp_per_s`` (IMU heading hold: yaw-rate command =
    requested rate + gain * heading error; the stand-in for an operator's joystick; 0 = open
    loop), ``lateral_kp_per_s`` (line hold on a straight course, vy = 0 and yaw = 0: a
    lateral command of -gain * the leg-odometry offset from the start line; 0 = off),
    ``level_ki_per_s`` (body leveling on uneven ground: the planner's pitch and roll
    commands integrate -gain * the IMU's roll and pitch, within the planner's limits, so
    the legs lengthen and shorten to keep the body level; 0 = off), ``tilt_slowdown_rad``
    (speed governor: the speed command is scaled by 1 - tilt / this, at least 0.2, where
    tilt is the larger of the IMU's |roll| and |pitch|, so a robot knocked off balance
    slows down to recover; 0 = off), stand-up ``stand_s``, ``settle_s``, ``stand_kp_nm_per_rad``,
    ``stand_kd_nm_s_per_rad``.

    Defaults are the reference controller's gait (DESIGN.md) with the JOINT_PD gains tuned
    for the emulated M2006 actuators.
    """

    mode: str = "joint_pd"
    vx_m_s: float = 0.6
    swing_s: float = 0.15
    overlap_s: float = 0.05
    z_clearance_m: float = 0.08
    body_height_m: float = 0.14
    stance_x_shift_m: float = _robot.STANCE_X_SHIFT_M
    alpha: float = 0.5
    beta: float = 0.5
    max_vx_m_s: float = 0.6
    max_vy_m_s: float = 0.6
    max_yaw_rate_rad_s: float = 2.5
    kp_nm_per_rad: tuple = (10.0, 10.0, 10.0)
    kd_nm_s_per_rad: tuple = (0.9, 0.9, 0.9)
    cart_kp_n_per_m: tuple = (800.0, 800.0, 2000.0)
    cart_kd_n_s_per_m: tuple = (60.0, 60.0, 150.0)
    accel_m_s2: float = 1.0
    heading_kp_per_s: float = 1.0
    lateral_kp_per_s: float = 0.0
    level_ki_per_s: float = 0.0
    tilt_slowdown_rad: float = 0.0
    stand_s: float = 1.0
    settle_s: float = 0.5
    stand_kp_nm_per_rad: float = 6.0
    stand_kd_nm_s_per_rad: float = 0.3
    planner: dict = field(default_factory=dict)
    name: str = "reference"

    def __post_init__(self):
        s = object.__setattr__
        if self.mode not in MODES:
            raise InvalidCommand("GaitParams.mode = %r: must be one of %s"
                                 % (self.mode, ", ".join(MODES)), field="mode", value=self.mode)
        for name, lo, hi in (("vx_m_s", -5.0, 5.0), ("swing_s", 0.0, 2.0),
                             ("overlap_s", 0.0, 2.0), ("z_clearance_m", 0.0, 0.3),
                             ("body_height_m", 0.0, 0.3), ("stance_x_shift_m", -0.1, 0.1),
                             ("alpha", 0.0, 1.0),
                             ("beta", 0.0, 1.0), ("max_vx_m_s", 0.0, 5.0),
                             ("max_vy_m_s", 0.0, 5.0), ("max_yaw_rate_rad_s", 0.0, 20.0),
                             ("accel_m_s2", 0.0, 100.0), ("heading_kp_per_s", 0.0, 100.0),
                             ("lateral_kp_per_s", 0.0, 100.0), ("level_ki_per_s", 0.0, 100.0),
                             ("tilt_slowdown_rad", 0.0, 1.5),
                             ("stand_s", 0.0, 30.0), ("settle_s", 0.0, 30.0),
                             ("stand_kp_nm_per_rad", 0.0, 100.0),
                             ("stand_kd_nm_s_per_rad", 0.0, 10.0)):
            s(self, name, _number(name, getattr(self, name), lo, hi))
        if self.swing_s <= 0.0:
            raise InvalidCommand("GaitParams.swing_s = %r: must be > 0" % self.swing_s,
                                 field="swing_s", value=self.swing_s)
        for name in ("kp_nm_per_rad", "kd_nm_s_per_rad", "cart_kp_n_per_m",
                     "cart_kd_n_s_per_m"):
            s(self, name, _triple(name, getattr(self, name)))
        if not isinstance(self.planner, dict):
            raise InvalidCommand("GaitParams.planner = %r: must be a dict of PlannerConfig "
                                 "fields" % (self.planner,), field="planner", value=self.planner)
        known = {f.name for f in fields(PlannerConfig)}
        for k in self.planner:
            if k not in known or k in ("gait", "dt_s"):
                raise InvalidCommand("GaitParams.planner[%r]: not a PlannerConfig field one may "
                                     "override (fields: %s)" % (k, ", ".join(sorted(
                                         known - {"gait", "dt_s"}))), field="planner", value=k)
        if not isinstance(self.name, str):
            raise InvalidCommand("GaitParams.name = %r: must be a string" % (self.name,),
                                 field="name", value=self.name)
        self.planner_config()  # the planner validates the combination (raises naming it)

    # -- conversions -----------------------------------------------------------------
    def planner_config(self):
        """The ``PlannerConfig`` of this gait (the planner validates every value)."""
        kw = dict(self.planner)
        if "default_stance_m" in kw:
            kw["default_stance_m"] = tuple(tuple(float(v) for v in p)
                                           for p in kw["default_stance_m"])
        else:
            shift = self.stance_x_shift_m - _robot.STANCE_X_SHIFT_M
            kw["default_stance_m"] = tuple((x + shift, y, z)
                                           for x, y, z in _robot.default_stance())
        kw.update(gait=GaitConfig.trot(self.overlap_s, self.swing_s),
                  z_clearance_m=self.z_clearance_m, alpha=self.alpha, beta=self.beta,
                  body_height_m=self.body_height_m, max_vx_m_s=self.max_vx_m_s,
                  max_vy_m_s=self.max_vy_m_s, max_yaw_rate_rad_s=self.max_yaw_rate_rad_s)
        kw.setdefault("max_body_height_m", max(PlannerConfig.max_body_height_m,
                                               self.body_height_m))
        kw.setdefault("min_body_height_m", min(PlannerConfig.min_body_height_m,
                                               self.body_height_m))
        return PlannerConfig(**kw)

    def replace(self, **changes):
        """A copy with ``changes`` (validated)."""
        unknown = [k for k in changes if k not in self.field_names()]
        if unknown:
            raise InvalidCommand("GaitParams has no field %r (fields: %s)" % (
                unknown[0], ", ".join(self.field_names())), field=unknown[0],
                value=changes[unknown[0]])
        return replace(self, **changes)

    @classmethod
    def field_names(cls):
        return tuple(f.name for f in fields(cls))

    def to_dict(self):
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d, base=None):
        """From a dict (e.g. JSON) of fields; unknown keys raise naming the key. Keys not
        given keep ``base``'s values (default: the reference gait). A ``"gait"`` sub-dict
        (as in a benchmark result JSON) is accepted too."""
        if not isinstance(d, dict):
            raise InvalidCommand("gait parameters must be a JSON object, got %r" % (d,),
                                 field="gait", value=d)
        if "gait" in d and isinstance(d["gait"], dict) and not set(d) & set(cls.field_names()):
            d = d["gait"]
        base = cls() if base is None else base
        return base.replace(**{k: (tuple(v) if isinstance(v, list) and k != "planner" else v)
                               for k, v in d.items()})

    @classmethod
    def load(cls, path):
        """Read a gait JSON file (see ``from_dict``); errors name the file."""
        try:
            with open(path) as f:
                d = json.load(f)
        except OSError as e:
            raise LocomotionError("cannot read gait file %r: %s" % (path, e)) from e
        except ValueError as e:
            raise LocomotionError("gait file %r is not valid JSON: %s" % (path, e)) from e
        try:
            return cls.from_dict(d)
        except InvalidCommand as e:
            raise InvalidCommand("gait file %r: %s" % (path, e), field=e.field,
                                 value=e.value) from e

    def save(self, path):
        with open(path, "w") as f:
            json.dump(self.to_dict(), f, indent=2, sort_keys=True)
            f.write("\n")

