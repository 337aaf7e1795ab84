"""Stand up and trot: the locomotion driver shared by ``pupper trot``, ``pupper demo`` and
the benchmarks (``host_sdk.bench``).

    from host_sdk.locomotion import open_session, run_trot, GaitParams
    with open_session("sim") as session:            # lockstep emulator, firmware in the loop
        traj = run_trot(session, vx=0.4, seconds=5.0)
    print(traj.forward_distance_m(), traj.average_speed_m_s())

``run_trot`` arms the robot, stands it up from whatever pose it is in (lying, in the
emulator) by a smooth JOINT_PD interpolation to the planner's standing pose, holds it, then
runs the trot planner (``host_sdk.planner.TrotPlanner``) at its period (10 ms) and sends its
targets as JOINT_PD (joint targets through the planner's IK, ``dq_ref`` from the foot
velocities) or CARTESIAN_IMPEDANCE (foot targets and ``v_ref``) commands. It returns a
``Trajectory``: time, commands, telemetry (joints, currents, IMU, mode, status), leg
odometry and, in the emulator, the ground truth of ``plant.state()`` (base pose and
velocity, electrical power and energy).

Sessions hide where the robot is:

- ``LockstepSession`` (``sim_hil.rigs``, found by name through ``host_sdk.extensions``;
  also reachable as ``host_sdk.locomotion.LockstepSession``): the emulator
  (``sim_hil.runner.Emulator``) in this process on its queue link, stepped in simulated
  time (as fast as the machine allows, deterministic for a seed). The firmware in the loop
  is the real core (CPython or the MicroPython port).
- ``ClientSession``: a connected ``host_sdk.Pupper`` (a real robot, or ``"sim"`` in real
  time over the emulator's pty); time is the wall clock.

``open_session(port)`` picks one: ``"sim"`` / ``"sim:OPTIONS"`` -> lockstep (unless
``realtime=True``), anything else -> the SDK client.

``GaitParams`` is everything a gait is: the planner's parameters (swing and overlap times,
step height, body height, Raibert gains, limits), the command gains of both modes and the
driver's own (command ramp, IMU heading hold, stand-up). It round-trips through JSON
(``pupper bench sprint --gait FILE``).
"""
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from firmware_py import kinematics
from firmware_py import robot as _robot
from host_sdk import extensions
from host_sdk.commands import CartesianImpedanceCommand, JointPDCommand
from host_sdk.errors import InvalidCommand, PupperError
from host_sdk.planner import GaitConfig, MotionCommand, PlannerConfig, TrotPlanner

MODES = ("joint_pd", "cartesian")
NUM_JOINTS = _robot.NUM_JOINTS
_CONTROL_MODES = ("JOINT_PD", "CARTESIAN_IMPEDANCE")


class LocomotionError(PupperError):
    """The locomotion driver could not do what it was asked (no answer, arming refused,
    bad parameter); the message says which and why."""


# ---------------------------------------------------------------------------------------
# Gait parameters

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


# ---------------------------------------------------------------------------------------
# Telemetry in a common shape

class Sample:
    """One TELEMETRY frame in a session-independent shape: ``mode`` (name), ``status``
    (bit word), ``tick``, ``q``, ``dq``, ``current`` (A), ``tau`` (Nm) (12 each),
    ``quat`` (w, x, y, z), ``gyro`` (rad/s), ``accel`` (m/s^2)."""

    __slots__ = ("mode", "status", "tick", "q", "dq", "current", "tau", "quat", "gyro",
                 "accel")

    def __init__(self, mode, status, tick, q, dq, current, tau, quat, gyro, accel):
        self.mode = mode
        self.status = status
        self.tick = tick
        self.q = q
        self.dq = dq
        self.current = current
        self.tau = tau
        self.quat = quat
        self.gyro = gyro
        self.accel = accel

    @classmethod
    def from_message(cls, m):
        """From a ``protocol.wire`` TELEMETRY message or a ``host_sdk.Telemetry``."""
        mode = m.mode
        name = getattr(mode, "name", None)
        if name is None:
            from protocol import schema
            name = schema.MODE_NAMES[mode] if 0 <= mode < len(schema.MODE_NAMES) else str(mode)
        return cls(name, int(m.status), int(m.tick), tuple(m.q), tuple(m.dq),
                   tuple(m.current), tuple(m.tau), tuple(m.quat), tuple(m.gyro),
                   tuple(m.accel))


def status_names(status):
    from protocol import schema
    return [n for n, bit in schema.STATUS_BITS if status & bit]


def roll_pitch_yaw(quat):
    """(roll, pitch, yaw) rad (ZYX) of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in quat)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    return roll, math.asin(s), math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ---------------------------------------------------------------------------------------
# Sessions (the emulator's lockstep session is ``sim_hil.rigs.LockstepSession``)

class ClientSession:
    """A connected ``host_sdk.Pupper`` (real robot or real-time emulator); wall-clock time.

    ``wait(seconds)`` keeps a fixed schedule (sleeps to the next deadline, so a late
    iteration does not shift the following ones). ``plant_state()`` is available when the
    client runs on the ``sim`` transport (the emulator in this process), else None.
    """

    kind = "client"

    def __init__(self, client, owns_client=True):
        self.client = client
        self.port = client.port
        self._owns = owns_client
        self._t0 = time.monotonic()
        self._next = self._t0
        self._emu = getattr(getattr(client, "_transport", None), "emulator", None)
        self.has_ground_truth = self._emu is not None
        self.energy_j = None
        self.energy_net_j = None

    def connect(self, timeout_s=1.0):
        self.client.telemetry(timeout=timeout_s)

    def arm(self):
        self.client.arm()
        self._t0 = self._next = time.monotonic()

    def disarm(self):
        try:
            self.client.disarm()
        except PupperError:
            pass

    def send(self, command):
        return self.client.send(command)

    def wait(self, seconds):
        self._next += seconds
        now = time.monotonic()
        if self._next > now:
            time.sleep(self._next - now)
        elif now - self._next > 0.1:  # far behind (a stall): do not try to catch up
            self._next = now

    def telemetry(self):
        return Sample.from_message(self.client.telemetry())

    @property
    def time_s(self):
        return time.monotonic() - self._t0

    @property
    def wall_s(self):
        return time.monotonic() - self._t0

    def plant_state(self):
        emu = self._emu
        if emu is None:
            return None
        with emu.lock:
            return emu.plant.state()

    def link_stats(self):
        s = self.client.stats
        return {"frames_rx": s.get("frames", 0), "crc_errors": s.get("crc_errors", 0),
                "malformed": s.get("malformed", 0), "frames_tx": s.get("frames_tx", 0),
                "telemetry_frames": s.get("telemetry_frames", 0),
                "telemetry_dropped": s.get("telemetry_dropped", 0),
                "nacks": s.get("nacks", 0), "faults": s.get("faults", 0),
                "firmware": s.get("firmware", {})}

    def faults(self):
        """FAULT reports in the lockstep session's shape (code, name, joint, value, tick)."""
        return [{"code": f.get("code"), "name": f.get("fault"), "joint": f.get("joint"),
                 "value": f.get("value"), "tick": f.get("tick")} for f in self.client.faults]

    def nacks(self):
        r = self.client.last_rejection
        return [] if r is None else [{"code": getattr(r, "code", None), "detail": str(r)}]

    def close(self):
        if self._owns:
            self.client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def is_sim_port(port):
    return isinstance(port, str) and (port == "sim" or port.startswith("sim:"))


def open_session(port="sim", realtime=False, firmware=None, seed=None, plant=None,
                 timeout_s=3.0):
    """A session on ``port``: ``"sim"`` (options as in ``sim_hil.sdk_port``, e.g.
    ``"sim:seed=3,firmware=micropython"``) gives a ``LockstepSession`` unless ``realtime``;
    other ports (``/dev/ttyACM0``, a pty, a pyserial URL) a ``ClientSession``.
    ``firmware``/``seed`` override the port's options; ``plant`` (lockstep only) replaces
    the emulator's plant (e.g. the Scramble scene)."""
    if is_sim_port(port) and not realtime:
        opts = extensions.load("parse_sim_port")(port)
        session = extensions.load("LockstepSession")
        return session(firmware=firmware or opts.get("firmware", "cpython"),
                       seed=opts.get("seed", 0) if seed is None else seed,
                       can=opts.get("can", "direct"),
                       initial=opts.get("initial", "lying"), plant=plant,
                       mp_options=({"heapsize": opts["heapsize"]}
                                   if "heapsize" in opts else None))
    if plant is not None:
        raise LocomotionError("a custom plant needs the lockstep emulator (port 'sim')")
    from host_sdk.client import Pupper
    if is_sim_port(port):
        extra = []
        if firmware:
            extra.append("firmware=%s" % firmware)
        if seed is not None:
            extra.append("seed=%d" % seed)
        if extra:
            port = port + ("," if ":" in port else ":") + ",".join(extra)
    return ClientSession(Pupper.connect(port, timeout=timeout_s))


# ---------------------------------------------------------------------------------------
# The trajectory record

_ARRAYS = (("t_s", ()), ("phase", ()), ("cmd", (3,)), ("base_pos", (3,)),
           ("base_vel", (3,)), ("base_quat", (4,)), ("power_w", ()), ("energy_j", ()),
           ("quat", (4,)), ("gyro", (3,)), ("accel", (3,)), ("q", (12,)), ("dq", (12,)),
           ("current_a", (12,)), ("tau_nm", (12,)), ("status", ()), ("odom", (3,)),
           ("contacts", (4,)))
PHASE_STAND = 0
PHASE_TROT = 1


class Trajectory:
    """What ``run_trot`` recorded, one row per controller period.

    Arrays (numpy, after ``run_trot`` returns): ``t_s`` (session time), ``phase``
    (0 stand, 1 trot), ``cmd`` (vx, vy, yaw rate sent to the planner), ground truth
    ``base_pos``, ``base_vel`` (world), ``base_quat``, ``power_w`` (total electrical power of
    the 12 motors) and ``energy_j`` (its positive part integrated) - NaN without a
    simulator -; telemetry ``quat`` (firmware attitude estimate), ``gyro``, ``accel``,
    ``q``, ``dq``, ``current_a``, ``tau_nm``, ``status``; ``odom`` (x, y, yaw from leg
    odometry: stance-foot velocities from the measured joints, rotated by the IMU yaw) and
    ``contacts`` (the planner's). ``modes`` lists the firmware mode name per row.
    Metadata: ``trot_start_s``, ``failed``, ``failure_reason``, ``events`` ([(t, text)]),
    ``faults``, ``nacks``, ``link``, ``gait`` (GaitParams), ``command`` (vx, vy, yaw),
    ``wall_s``, ``energy_j_total`` / ``energy_net_j_total`` (session integrals).
    """

    def __init__(self, gait, command, session_kind):
        self.gait = gait
        self.command = command
        self.session_kind = session_kind
        self._rows = {name: [] for name, _ in _ARRAYS}
        self.modes = []
        self.trot_start_s = None
        self.failed = False
        self.failure_reason = None
        self.events = []
        self.faults = []
        self.nacks = []
        self.link = {}
        self.wall_s = 0.0
        self.energy_j_total = None
        self.energy_net_j_total = None
        self.finished = False

    def _append(self, **row):
        rows = self._rows
        for name, _ in _ARRAYS:
            rows[name].append(row[name])
        self.modes.append(row["mode"])

    def _finish(self):
        for name, shape in _ARRAYS:
            data = self._rows[name]
            arr = np.array(data, dtype=float) if data else np.zeros((0,) + shape)
            setattr(self, name, arr)
        self.finished = True
        del self._rows

    def __len__(self):
        return len(self.t_s) if self.finished else len(self._rows["t_s"])

    # -- derived quantities -------------------------------------------------------------
    @property
    def has_ground_truth(self):
        return len(self) > 0 and bool(np.all(np.isfinite(self.base_pos[:, 0])))

    def trot_slice(self):
        """Index slice of the trot phase."""
        idx = np.nonzero(self.phase == PHASE_TROT)[0]
        return slice(int(idx[0]), int(idx[-1]) + 1) if len(idx) else slice(0, 0)

    def position(self):
        """(N, 2) x, y: ground truth if there is one, else leg odometry."""
        return self.base_pos[:, :2] if self.has_ground_truth else self.odom[:, :2]

    def _trot_span(self):
        """(first, last) row of the trot, the first being the last row before it (the robot
        standing at the start) when there is one."""
        sl = self.trot_slice()
        if sl.stop <= sl.start:
            return None
        return max(0, sl.start - 1), sl.stop - 1

    def forward_distance_m(self):
        """Forward (x) distance covered during the trot (ground truth, else odometry)."""
        span = self._trot_span()
        if span is None:
            return 0.0
        p = self.position()
        return float(p[span[1], 0] - p[span[0], 0])

    def trot_seconds(self):
        """Time from the trot's start to its last row."""
        span = self._trot_span()
        if span is None:
            return 0.0
        return float(self.t_s[span[1]] - (self.trot_start_s if self.trot_start_s is not None
                                          else self.t_s[span[0]]))

    def average_speed_m_s(self):
        d = self.trot_seconds()
        return self.forward_distance_m() / d if d > 0 else 0.0

    def speed_m_s(self, window_s=0.2):
        """Forward speed over time: a centred finite difference over ``window_s``."""
        p = self.position()[:, 0]
        t = self.t_s
        if len(t) < 3:
            return np.zeros(len(t))
        k = max(1, int(round(window_s / max(1e-6, float(np.median(np.diff(t)))) / 2)))
        out = np.zeros(len(t))
        for i in range(len(t)):
            a, b = max(0, i - k), min(len(t) - 1, i + k)
            out[i] = (p[b] - p[a]) / (t[b] - t[a]) if t[b] > t[a] else 0.0
        return out

    def to_dict(self, every=1):
        """JSON-friendly dict (arrays as lists, every ``every``-th row)."""
        d = {"gait": self.gait.to_dict(), "command": list(self.command),
             "session": self.session_kind, "trot_start_s": self.trot_start_s,
             "failed": self.failed, "failure_reason": self.failure_reason,
             "events": [[t, e] for t, e in self.events], "faults": self.faults,
             "nacks": self.nacks, "link": self.link, "wall_s": self.wall_s,
             "energy_j_total": self.energy_j_total, "modes": self.modes[::every]}
        for name, _ in _ARRAYS:
            a = getattr(self, name)[::every]
            d[name] = np.where(np.isfinite(a), a, np.nan).tolist()
        return d

    def save_npz(self, path):
        np.savez_compressed(path, **{name: getattr(self, name) for name, _ in _ARRAYS})


# ---------------------------------------------------------------------------------------
# Leg odometry

class LegOdometry:
    """Dead reckoning from the joints: body velocity = -mean of the stance feet's velocity
    (J(q) dq, body frame) rotated by the IMU yaw, integrated. What a real robot knows
    without an external tracker (it drifts with foot slip)."""

    def __init__(self):
        self.x = 0.0
        self.y = 0.0
        self.yaw0 = None
        self._fk = [0.0] * 12

    def update(self, q, dq, contacts, yaw, dt):
        if self.yaw0 is None:
            self.yaw0 = yaw
        fk = self._fk
        vx = vy = 0.0
        n = 0
        for leg in range(4):
            if not contacts[leg]:
                continue
            b = 3 * leg
            kinematics.leg_fk_jac(leg, q[b], q[b + 1], q[b + 2], fk)
            d0, d1, d2 = dq[b], dq[b + 1], dq[b + 2]
            vx -= fk[3] * d0 + fk[4] * d1 + fk[5] * d2
            vy -= fk[6] * d0 + fk[7] * d1 + fk[8] * d2
            n += 1
        if n:
            vx /= n
            vy /= n
        a = _wrap(yaw - self.yaw0)
        c, s = math.cos(a), math.sin(a)
        self.x += (c * vx - s * vy) * dt
        self.y += (s * vx + c * vy) * dt
        return self.x, self.y, a


# ---------------------------------------------------------------------------------------
# The driver

def fall_monitor(max_tilt_rad=1.0, min_height_m=0.05, lane_half_width_m=None):
    """A ``monitor`` for ``run_trot``: returns a failure reason when the body tilts (roll or
    pitch, ground truth if available, else the IMU estimate) beyond ``max_tilt_rad``, the
    base drops below ``min_height_m`` (ground truth only) or leaves the lane
    |y| > ``lane_half_width_m`` (None: no lane)."""

    def monitor(row):
        quat = row["base_quat"] if math.isfinite(row["base_quat"][0]) else row["quat"]
        roll, pitch, _ = roll_pitch_yaw(quat)
        if abs(roll) > max_tilt_rad or abs(pitch) > max_tilt_rad:
            return "fall: tilt roll %.2f rad, pitch %.2f rad beyond %.2f rad" % (
                roll, pitch, max_tilt_rad)
        z = row["base_pos"][2]
        if math.isfinite(z) and z < min_height_m:
            return "fall: body height %.3f m below %.3f m" % (z, min_height_m)
        if lane_half_width_m is not None:
            y = row["base_pos"][1] if math.isfinite(row["base_pos"][1]) else row["odom"][1]
            if abs(y - row["y0"]) > lane_half_width_m:
                return "left the lane: |y| = %.3f m > %.3f m" % (abs(y - row["y0"]),
                                                                lane_half_width_m)
        return None
    return monitor


def _command_for(mode, gait, planner, out):
    if mode == "joint_pd":
        q, dq = planner.joint_targets(out)
        return JointPDCommand(q_ref=q, dq_ref=dq, kp=list(gait.kp_nm_per_rad) * 4,
                              kd=list(gait.kd_nm_s_per_rad) * 4)
    return CartesianImpedanceCommand(r_ref=out.foot_positions, v_ref=out.foot_velocities,
                                     kp=gait.cart_kp_n_per_m, kd=gait.cart_kd_n_s_per_m)


def run_trot(session, vx=0.4, vy=0.0, yaw=0.0, seconds=10.0, mode=None, gains=None,
             gait=None, stand=True, monitor=None, stop=None, progress=None,
             disarm_at_end=False):
    """Stand up (from lying) and trot; returns a ``Trajectory``.

    ``vx``, ``vy`` (m/s, body frame) and ``yaw`` (rad/s) are the commanded motion; the
    command ramps from rest at ``gait.accel_m_s2`` and the IMU heading hold
    (``gait.heading_kp_per_s``) keeps the heading the yaw command integrates.
    ``seconds`` of trotting after the stand (``gait.stand_s`` + ``gait.settle_s``).
    ``mode``: "joint_pd" or "cartesian" (default: ``gait.mode``); ``gains``: a dict of
    GaitParams gain fields overriding the gait's (e.g. ``{"kp_nm_per_rad": 8}``).
    ``monitor(row) -> reason or None`` ends the run as failed (default: ``fall_monitor()``);
    ``stop(row, traj) -> bool`` ends it early as a success (e.g. a finish line); a row is a
    dict with the fields of ``Trajectory`` plus ``t_trot`` (time since the trot began) and
    ``x0``/``y0`` (position at the trot start). The firmware leaving the control mode
    (watchdog, lost feedback, e-stop...) also fails the run, naming the faults.
    ``progress(t_s, total_s, phase, row)`` is called every controller period.
    """
    gait = GaitParams() if gait is None else gait
    if not isinstance(gait, GaitParams):
        raise InvalidCommand("gait = %r: must be a GaitParams" % (gait,), field="gait",
                             value=gait)
    if gains:
        gait = gait.replace(**dict(gains))
    mode = gait.mode if mode is None else mode
    if mode not in MODES:
        raise InvalidCommand("mode = %r: must be one of %s" % (mode, ", ".join(MODES)),
                             field="mode", value=mode)
    for name, v in (("vx", vx), ("vy", vy), ("yaw", yaw), ("seconds", seconds)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InvalidCommand("run_trot: %s = %r must be a finite number" % (name, v),
                                 field=name, value=v)
    if seconds < 0:
        raise InvalidCommand("run_trot: seconds = %r must be >= 0" % (seconds,),
                             field="seconds", value=seconds)
    monitor = fall_monitor() if monitor is None else monitor
    planner = TrotPlanner(gait.planner_config())
    dt = planner.config.dt_s
    traj = Trajectory(gait, (float(vx), float(vy), float(yaw)), session.kind)
    odo = LegOdometry()
    wall0 = time.perf_counter()
    stand_total = (gait.stand_s + gait.settle_s) if stand else 0.0
    total = stand_total + seconds
    state = {"x0": 0.0, "y0": 0.0}

    session.connect()
    session.arm()
    traj.events.append((session.time_s, "armed"))
    sample = session.telemetry()
    ground = session.plant_state() is not None
    nan3 = (math.nan,) * 3

    def record(phase, cmd, contacts, t_trot):
        s = session.telemetry()
        st = session.plant_state() if ground else None
        _, _, yaw_est = roll_pitch_yaw(s.quat)
        ox, oy, oyaw = odo.update(s.q, s.dq, contacts, yaw_est, dt) if phase == PHASE_TROT \
            else (odo.x, odo.y, 0.0)
        row = {"t_s": session.time_s, "phase": phase, "cmd": cmd,
               "base_pos": tuple(st.base_pos) if st is not None else nan3,
               "base_vel": tuple(st.base_lin_vel) if st is not None else nan3,
               "base_quat": tuple(st.base_quat) if st is not None else (math.nan,) * 4,
               "power_w": st.electrical_power_total_w if st is not None else math.nan,
               "energy_j": session.energy_j if session.energy_j is not None else math.nan,
               "quat": s.quat, "gyro": s.gyro, "accel": s.accel, "q": s.q, "dq": s.dq,
               "current_a": s.current, "tau_nm": s.tau, "status": s.status,
               "odom": (ox, oy, oyaw), "contacts": tuple(contacts), "mode": s.mode}
        traj._append(**row)
        row["t_trot"] = t_trot
        row["x0"] = state["x0"]
        row["y0"] = state["y0"]
        return row, s

    def finish_checks(row, s, phase_name):
        if s.mode not in _CONTROL_MODES:
            names = status_names(s.status)
            return "firmware left the control mode during %s: mode %s, status %s" % (
                phase_name, s.mode, ",".join(names) or "-")
        return monitor(row)

    try:
        # -- stand up --------------------------------------------------------------------
        q_stand = list(planner.joint_targets().q_ref)
        if stand:
            q0 = list(sample.q)
            n_stand = int(round(gait.stand_s / dt))
            n_settle = int(round(gait.settle_s / dt))
            for k in range(n_stand + n_settle):
                t = (k + 1) * dt
                if t < gait.stand_s and gait.stand_s > 0:
                    sN = t / gait.stand_s
                    h = 3 * sN * sN - 2 * sN ** 3
                    dh = (6 * sN - 6 * sN * sN) / gait.stand_s
                    q = [a + (b - a) * h for a, b in zip(q0, q_stand)]
                    dq = [(b - a) * dh for a, b in zip(q0, q_stand)]
                else:
                    q, dq = q_stand, [0.0] * NUM_JOINTS
                session.send(JointPDCommand(q_ref=q, dq_ref=dq, kp=gait.stand_kp_nm_per_rad,
                                            kd=gait.stand_kd_nm_s_per_rad))
                session.wait(dt)
                row, s = record(PHASE_STAND, (0.0, 0.0, 0.0), (1, 1, 1, 1), 0.0)
                if progress is not None:
                    progress(row["t_s"], total, "stand", row)
                if k > 2 and s.mode not in _CONTROL_MODES:  # body checks start at the trot
                    traj.failed = True
                    traj.failure_reason = finish_checks(row, s, "the stand-up")
                    break
            traj.events.append((session.time_s, "standing"))
        # -- trot ------------------------------------------------------------------------
        if not traj.failed:
            st = session.plant_state() if ground else None
            if st is not None:
                state["x0"], state["y0"] = float(st.base_pos[0]), float(st.base_pos[1])
            s = session.telemetry()
            heading = roll_pitch_yaw(s.quat)[2]
            traj.trot_start_s = session.time_s
            traj.events.append((traj.trot_start_s, "trot"))
            planner.reset()
            n = int(round(seconds / dt))
            target = (float(vx), float(vy))
            speed_goal = math.hypot(*target)
            line_hold = gait.lateral_kp_per_s > 0 and vy == 0 and yaw == 0
            level = [0.0, 0.0]   # pitch, roll commands of the leveling integrator
            for k in range(n):
                t_trot = k * dt
                ramp = 1.0
                if gait.accel_m_s2 > 0 and speed_goal > 0:
                    ramp = min(1.0, gait.accel_m_s2 * t_trot / speed_goal)
                heading += yaw * dt
                _, _, yaw_est = roll_pitch_yaw(s.quat)
                yaw_cmd = yaw + gait.heading_kp_per_s * _wrap(heading - yaw_est)
                vy_cmd = target[1] * ramp
                if line_hold:
                    vy_cmd -= gait.lateral_kp_per_s * odo.y
                if gait.level_ki_per_s > 0:
                    r_est, p_est, _ = roll_pitch_yaw(s.quat)
                    lim_p, lim_r = planner.config.max_pitch_rad, planner.config.max_roll_rad
                    level[0] = min(lim_p, max(-lim_p, level[0] - gait.level_ki_per_s * p_est * dt))
                    level[1] = min(lim_r, max(-lim_r, level[1] - gait.level_ki_per_s * r_est * dt))
                if gait.tilt_slowdown_rad > 0:
                    r_est, p_est, _ = roll_pitch_yaw(s.quat)
                    gov = max(0.2, 1.0 - max(abs(r_est), abs(p_est)) / gait.tilt_slowdown_rad)
                    ramp = min(ramp, gov)
                    vy_cmd = min(abs(vy_cmd), abs(target[1]) * ramp) * (1 if vy_cmd >= 0 else -1) \
                        if not line_hold else vy_cmd
                cmd = (target[0] * ramp, vy_cmd, yaw_cmd)
                out = planner.step(MotionCommand(vx=cmd[0], vy=cmd[1], yaw_rate=cmd[2],
                                                 pitch=level[0], roll=level[1]))
                session.send(_command_for(mode, gait, planner, out))
                session.wait(dt)
                row, s = record(PHASE_TROT, cmd, out.contacts, t_trot + dt)
                if progress is not None:
                    progress(row["t_s"], total, "trot", row)
                reason = finish_checks(row, s, "the trot")
                if reason is not None:
                    traj.failed, traj.failure_reason = True, reason
                    break
                if stop is not None and stop(row, traj):
                    break
        traj.events.append((session.time_s, "failed: " + traj.failure_reason
                            if traj.failed else "done"))
    finally:
        if disarm_at_end:
            session.disarm()
        traj.faults = session.faults()
        traj.nacks = session.nacks()
        traj.link = session.link_stats()
        traj.energy_j_total = session.energy_j
        traj.energy_net_j_total = session.energy_net_j
        traj.wall_s = time.perf_counter() - wall0
        traj._finish()
    return traj


# ---------------------------------------------------------------------------------------
# Progress display for the command line

class ProgressLine:
    """A one-line progress display on ``stream`` (default stderr) for ``run_trot``'s
    ``progress`` callback: redrawn in place on a terminal (at most 10 times a second), a
    line every 10 % otherwise. ``done()`` ends the line."""

    def __init__(self, label="", enabled=True, stream=None):
        import sys
        self.stream = sys.stderr if stream is None else stream
        self.label = label
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._t0 = time.perf_counter()
        self._next_wall = 0.0
        self._next_decile = 0.1
        self._shown = False

    def __call__(self, t_s, total_s, phase, row=None):
        if not self.enabled:
            return
        wall = time.perf_counter() - self._t0
        frac = min(1.0, t_s / total_s) if total_s > 0 else 1.0
        x = ""
        if row is not None:
            bx = row["base_pos"][0]
            if math.isfinite(bx):
                x = " x %+.2f m" % (bx - row.get("x0", 0.0)) if phase == "trot" else ""
            elif phase == "trot":
                x = " odom %+.2f m" % row["odom"][0]
        if self.tty:
            if wall < self._next_wall and frac < 1.0:
                return
            self._next_wall = wall + 0.1
            bar = "#" * int(frac * 30)
            self.stream.write("\r%s[%-30s] %5.1f/%.1f s  %-5s%s  (%.1f s wall)   " % (
                self.label, bar, t_s, total_s, phase, x, wall))
        else:
            if frac + 1e-9 < self._next_decile and frac < 1.0:
                return
            self._next_decile = math.floor(frac * 10 + 1e-9) / 10.0 + 0.1
            self.stream.write("%s%3.0f%%  %.1f/%.1f s  %s%s  (%.1f s wall)\n" % (
                self.label, frac * 100, t_s, total_s, phase, x, wall))
        self._shown = True
        self.stream.flush()

    def done(self):
        if self.enabled and self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()


def __getattr__(name):
    # ``LockstepSession`` lives in the emulator (``sim_hil.rigs``); resolved by name on
    # first use, so importing this module does not import the emulator.
    if name == "LockstepSession":
        return extensions.load("LockstepSession")
    raise AttributeError("module %r has no attribute %r" % (__name__, name))
