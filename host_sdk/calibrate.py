"""Joint zero-offset calibration by homing against the hard stops (``pupper calibrate``).

The DJI encoders are on the rotors: after power-up the firmware knows each joint's angle
only up to a constant, its ``zero_offset`` (firmware: ``q = sign * theta - zero_offset``).
Homing finds it the way the original Pupper firmware did, driven here from the host through
the SDK:

1. The robot must be **lifted** (legs free to swing to both stops). The client disarms,
   remembers the configuration in force, and puts in a temporary homing configuration (not
   persisted): ``current_limit_a`` 6 A (``robot.HOMING_CURRENT_LIMIT_A``), a provisional
   zero offset per joint, position limits widened by ``limit_margin_rad``, telemetry every
   tick, a longer watchdog.
2. Joint groups in the order of ``robot.HOMING_JOINT_ORDER`` (knees, abduction, hips; the
   four joints of a group together): each joint's JOINT_PD target ramps at 1.5 rad/s
   (``robot.HOMING_STEP_RAD_PER_TICK`` = 0.0015 rad per 1 ms tick, timed by the firmware's
   own clock in TELEMETRY) in ``robot.HOMING_DIRECTIONS`` until its measured current, pushing
   in that direction, reaches ``robot.HOMING_TRIP_CURRENT_A`` (5 A) on two consecutive frames,
   or it stalls (``stall_current_a`` with less than ``stall_speed_rad_s`` for ``stall_time_s``).
   The raw angle there (``q + zero_offset``) belongs to the hard stop
   ``robot.HOMING_STOP_RAD`` (the joint limits of the robot description), so
   ``zero_offset = raw_at_stop - stop``. The joint then backs off ``backoff_rad`` and holds.
3. Disarm; the new offsets go in (RAM only) and are **verified**: the joints of
   ``verify_joints`` are homed once more and must now read their stop angle within
   ``verify_tolerance_rad``.
4. The configuration in force before, with the new ``zero_offset``, is set with
   ``persist=True`` (the board's config store) and read back with ``get_config``.

Any failure (a joint that does not reach its stop within its range plus
``travel_margin_rad``, a lost link, a firmware NACK, a failed verification) disarms,
restores the previous configuration and raises ``CalibrationError`` naming the joint;
nothing is persisted.

Provisional offsets: each joint's q is made to read the limit *opposite* to its stop when
homing starts, so while it travels (at most its full range) q stays inside the robot's
joint limits, which JointPDCommand requires. Where the ramp target would pass the limit,
the rest is sent as feed-forward torque (kp times the excess): the same PD law.

The offsets found are valid while each joint boots within the same rotor turn (10 degrees
at the output) as during calibration, because the rotor encoder is absolute only within one
turn: see docs/flashing.md.

    from host_sdk import Pupper
    from host_sdk.calibrate import calibrate
    with Pupper.connect("/dev/ttyACM0") as robot:      # lifted robot
        result = calibrate(robot)
        print(result.zero_offset)
"""
import math
from dataclasses import dataclass, field, fields

from firmware_py import robot as _robot
from host_sdk.commands import JointPDCommand
from host_sdk.errors import PupperError

NJ = _robot.NUM_JOINTS
JOINT_LABELS = tuple("%s_%s" % (_robot.LEG_NAMES[j // 3], _robot.JOINT_NAMES[j % 3])
                     for j in range(NJ))
GROUP_NAMES = {0: "abduction", 1: "hip", 2: "knee"}
_TIME_MASK = 0x3FFFFFFF            # firmware clocks may wrap at any multiple of 2^30 us
_CONFIG_LIMIT_RAD = 6.28           # firmware bound on q_min/q_max is 2 pi (float32-safe)
_TAU_FF_MAX_NM = 3.0               # well below the firmware's 4 Nm command bound
_ECHO_TOL_RAD = 1e-5               # float32 rounding of an offset read back


def joint_label(j):
    """``"FR_knee (joint 2)"``: how errors and reports name a joint."""
    return "%s (joint %d)" % (JOINT_LABELS[j], j)


def homing_groups(order=_robot.HOMING_JOINT_ORDER):
    """Joint index groups in homing order: [[2, 5, 8, 11], [0, 3, 6, 9], [1, 4, 7, 10]]."""
    return [[3 * leg + k for leg in range(_robot.NUM_LEGS)] for k in order]


class CalibrationError(PupperError):
    """Calibration failed; nothing was persisted and the previous configuration is back in
    force. ``joint`` is the joint index at fault (or None), ``phase`` one of ``setup``,
    ``homing``, ``verify``, ``store``."""

    def __init__(self, message, joint=None, phase=None):
        super().__init__(message)
        self.joint = joint
        self.joint_name = JOINT_LABELS[joint] if joint is not None else None
        self.phase = phase


class StopNotFound(CalibrationError):
    """A joint travelled its whole range (plus margin) without reaching a hard stop."""


class VerificationFailed(CalibrationError):
    """With the new offsets, a re-homed joint did not read its stop angle."""


@dataclass(frozen=True)
class HomingSettings:
    """Parameters of homing. Defaults: the original firmware's (``firmware_py.robot``) and
    gains that reach the 5 A trip within ~0.1 s of touching the stop."""

    speed_rad_s: float = _robot.HOMING_SPEED_RAD_S
    current_limit_a: float = _robot.HOMING_CURRENT_LIMIT_A
    trip_current_a: float = _robot.HOMING_TRIP_CURRENT_A
    trip_frames: int = 2                # consecutive frames at or above the trip current
    stall_current_a: float = 4.0        # ... or this much with the joint still ...
    stall_speed_rad_s: float = 0.05
    stall_time_s: float = 0.1           # ... for this long (firmware time)
    kp_nm_per_rad: float = 6.0
    kd_nm_s_per_rad: float = 0.15
    max_lead_rad: float = 0.4           # the ramp target never leads the measured q more
    backoff_rad: float = 0.1            # back off from the stop after the trip
    travel_margin_rad: float = 0.3      # beyond the joint's full range: no stop there
    limit_margin_rad: float = 0.5       # q_min/q_max widened by this while homing
    command_period_s: float = 0.005     # host command rate (200 Hz)
    watchdog_timeout_ms: int = 250      # while homing (noisy hosts); restored afterwards
    verify_tolerance_rad: float = 0.01
    telemetry_timeout_s: float = 2.0

    def check(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise CalibrationError("HomingSettings.%s = %r: must be a positive number"
                                       % (f.name, v), phase="setup")
        if self.trip_current_a > self.current_limit_a:
            raise CalibrationError("HomingSettings.trip_current_a = %r: above current_limit_a "
                                   "%r, the stop could never be detected"
                                   % (self.trip_current_a, self.current_limit_a), phase="setup")
        return self


@dataclass
class JointHoming:
    """What homing found for one joint."""

    joint: int
    name: str
    direction: int
    stop_rad: float              # hard-stop angle from the robot description
    raw_at_stop_rad: float       # q + zero_offset at the trip (sign * theta)
    zero_offset_rad: float       # raw_at_stop - stop
    trip_current_a: float        # joint-side measured current at the trip
    travel_rad: float            # how far it moved to reach the stop
    detected_by: str             # "current" or "stall"
    firmware_time_s: float       # from the start of its group to the trip

    def as_dict(self):
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class CalibrationResult:
    """Offsets found, what they replaced, verification errors and whether they were saved."""

    zero_offset: tuple
    previous_zero_offset: tuple
    joints: list
    verify_errors_rad: dict = field(default_factory=dict)   # joint -> error at its stop
    persisted: bool = False
    stored_zero_offset: tuple = ()                          # as get_config echoed it
    firmware_version: str = ""
    board: str = ""
    port: str = ""

    @property
    def correction_rad(self):
        return tuple(a - b for a, b in zip(self.zero_offset, self.previous_zero_offset))

    def as_dict(self):
        return {
            "ok": True, "port": self.port, "firmware_version": self.firmware_version,
            "board": self.board,
            "persisted": self.persisted, "zero_offset": list(self.zero_offset),
            "previous_zero_offset": list(self.previous_zero_offset),
            "correction_rad": list(self.correction_rad),
            "stored_zero_offset": list(self.stored_zero_offset),
            "verify_errors_rad": {JOINT_LABELS[j]: e for j, e in self.verify_errors_rad.items()},
            "joints": [h.as_dict() for h in self.joints],
        }


class _Progress:
    """Silent progress sink; the CLI prints through ``message``."""

    def message(self, text):
        pass


def _widened_limits(margin):
    lo = [max(-_CONFIG_LIMIT_RAD, q - margin) for q in _robot.Q_MIN_RAD]
    hi = [min(_CONFIG_LIMIT_RAD, q + margin) for q in _robot.Q_MAX_RAD]
    return lo, hi


def _homing_config(base, zero_offset, s):
    lo, hi = _widened_limits(s.limit_margin_rad)
    changes = {"zero_offset": list(zero_offset), "current_limit_a": s.current_limit_a,
               "q_min": lo, "q_max": hi, "telemetry_decimation": 1,
               "watchdog_timeout_ms": max(base.watchdog_timeout_ms, int(s.watchdog_timeout_ms))}
    if base.kp_max < s.kp_nm_per_rad:
        changes["kp_max"] = s.kp_nm_per_rad
    if base.kd_max < s.kd_nm_s_per_rad:
        changes["kd_max"] = s.kd_nm_s_per_rad
    return base.replace(**changes)


class _Homer:
    """Drives one homing pass (some joints, in groups) on an armed robot."""

    def __init__(self, robot, settings, zero_offset, progress):
        self.robot = robot
        self.s = settings
        self.zero = list(zero_offset)
        self.progress = progress
        # the command pacing runs on the transport's clock (simulated time in lockstep)
        self.now_s = robot.transport.clock.now_s
        self.target = None
        self.ramping = None
        self.last_send = 0.0

    def _send(self, target, ramping):
        s = self.s
        q_ref = []
        tau_ff = []
        dq_ref = []
        for j in range(NJ):
            t = target[j]
            lo, hi = _robot.Q_MIN_RAD[j], _robot.Q_MAX_RAD[j]
            c = lo if t < lo else (hi if t > hi else t)
            ff = s.kp_nm_per_rad * (t - c)
            ff = max(-_TAU_FF_MAX_NM, min(_TAU_FF_MAX_NM, ff))
            q_ref.append(c)
            tau_ff.append(ff)
            dq_ref.append(_robot.HOMING_DIRECTIONS[j] * s.speed_rad_s if ramping[j] else 0.0)
        self.robot.send(JointPDCommand(q_ref=q_ref, dq_ref=dq_ref, kp=s.kp_nm_per_rad,
                                       kd=s.kd_nm_s_per_rad, tau_ff=tau_ff))

    def run(self, groups):
        """Home ``groups`` (lists of joints) in order; returns {joint: JointHoming}."""
        found = {}
        with self.robot.stream(timeout=self.s.telemetry_timeout_s) as frames:
            first = next(frames)
            self.target = [float(x) for x in first.q]
            self.ramping = [False] * NJ
            self._send(self.target, self.ramping)
            self.last_send = self.now_s()
            for group in groups:
                found.update(self._home_group(group, frames))
            # hold the backed-off pose a moment so nothing is left pressing a stop
            end = self.now_s() + 0.05
            for frame in frames:
                self._send(self.target, [False] * NJ)
                if self.now_s() >= end:
                    break
        return found

    def _home_group(self, group, frames):
        """Ramp the joints of ``group`` to their stops together; {joint: JointHoming}."""
        s = self.s
        names = ", ".join(JOINT_LABELS[j] for j in group)
        self.progress.message("homing %s" % names)
        state = {"prev_ts": None, "t_group": 0.0, "start_q": {},
                 "trips": {j: 0 for j in group}, "stall": {j: 0.0 for j in group},
                 "max_travel": {j: (_robot.Q_MAX_RAD[j] - _robot.Q_MIN_RAD[j])
                                + s.travel_margin_rad for j in group}}
        active = set(group)
        found = {}
        for j in group:
            self.ramping[j] = True
        for frame in frames:
            ts = frame.timestamp_us
            prev_ts = state["prev_ts"]
            dt = 0.0 if prev_ts is None else ((ts - prev_ts) & _TIME_MASK) * 1e-6
            state["prev_ts"] = ts
            state["t_group"] += min(dt, 0.05)   # a gap in telemetry: do not jump the ramp
            for j in list(active):
                hit = self._step_joint(j, frame, min(dt, 0.05), state)
                if hit is not None:
                    found[j] = hit
                    active.discard(j)
            if not frame.armed:
                raise CalibrationError(
                    "the firmware disarmed while homing %s: mode %s, faults %s" % (
                        names, frame.mode_name, ", ".join(frame.faults) or "none"),
                    phase="homing")
            now = self.now_s()
            if not active or now - self.last_send >= s.command_period_s:
                self._send(self.target, self.ramping)
                self.last_send = now
            if not active:
                break
        else:
            raise CalibrationError("telemetry ended while homing %s" % names,
                                   phase="homing")
        for j in group:
            self.progress.message("  %-13s stop %+.3f rad: raw %+.4f rad, %s at %.2f A, "
                                  "moved %.2f rad" % (
                                      JOINT_LABELS[j], found[j].stop_rad,
                                      found[j].raw_at_stop_rad, found[j].detected_by,
                                      found[j].trip_current_a, found[j].travel_rad))
        return found

    def _step_joint(self, j, frame, dt, state):
        """One frame of joint ``j``'s ramp: its ``JointHoming`` when it reached the stop
        (current trip or stall; the target backs off), else None (the target moves on)."""
        s = self.s
        d = _robot.HOMING_DIRECTIONS[j]
        q, cur = float(frame.q[j]), float(frame.current[j])
        start_q = state["start_q"].setdefault(j, q)
        push = d * cur
        how = None
        if push >= s.trip_current_a:
            state["trips"][j] += 1
            if state["trips"][j] >= s.trip_frames:
                how = "current"
        else:
            state["trips"][j] = 0
        if how is None:
            if push >= s.stall_current_a and abs(frame.dq[j]) < s.stall_speed_rad_s:
                state["stall"][j] += dt
                if state["stall"][j] >= s.stall_time_s:
                    how = "stall"
            else:
                state["stall"][j] = 0.0
        travel = d * (q - start_q)
        if how is not None:
            raw = q + self.zero[j]
            stop = _robot.HOMING_STOP_RAD[j]
            self.ramping[j] = False
            self.target[j] = q - d * s.backoff_rad
            return JointHoming(joint=j, name=JOINT_LABELS[j], direction=d, stop_rad=stop,
                               raw_at_stop_rad=raw, zero_offset_rad=raw - stop,
                               trip_current_a=cur, travel_rad=travel, detected_by=how,
                               firmware_time_s=state["t_group"])
        max_travel = state["max_travel"][j]
        if travel > max_travel:
            raise StopNotFound(
                "%s did not reach its hard stop at %+.3f rad: it moved %.2f rad "
                "(its whole range %.2f rad plus %.2f) without the current "
                "reaching %.1f A; is the joint free, the stop in place, the "
                "motor coupled?" % (
                    joint_label(j), _robot.HOMING_STOP_RAD[j], travel,
                    max_travel - s.travel_margin_rad, s.travel_margin_rad,
                    s.trip_current_a), joint=j, phase="homing")
        t = self.target[j] + d * s.speed_rad_s * dt
        if d * (t - q) > s.max_lead_rad:
            t = q + d * s.max_lead_rad
        self.target[j] = t
        return None


def _disarm_quietly(robot):
    try:
        robot.disarm()
    except PupperError:
        pass


def _home_pass(robot, base_config, zero_offset, groups, settings, progress):
    """Homing config in, arm, home ``groups``, disarm. Returns {joint: JointHoming}."""
    robot.set_config(_homing_config(base_config, zero_offset, settings))
    robot.arm()
    try:
        return _Homer(robot, settings, zero_offset, progress).run(groups)
    finally:
        _disarm_quietly(robot)


def calibrate(robot, persist=True, verify_joints=tuple(range(NJ)), settings=None,
              progress=None):
    """Home every joint, store and verify the zero offsets; returns a CalibrationResult.

    ``robot``: a connected ``Pupper`` (the robot lifted, legs free). ``persist``: save the
    new configuration in the board's store (``False``: only in RAM until the next reset).
    ``verify_joints``: joints re-homed with the new offsets as a check (default all; they
    rest near their stops after homing, so this is quick; empty: skip; the
    config echo is always checked). ``settings``: ``HomingSettings``. ``progress``: an
    object with ``message(text)``. Raises ``CalibrationError`` (see the module docstring).
    """
    s = (settings or HomingSettings()).check()
    progress = progress or _Progress()
    verify_joints = [int(j) for j in verify_joints]
    for j in verify_joints:
        if not 0 <= j < NJ:
            raise CalibrationError("verify_joints: %r is not a joint index 0..11" % (j,),
                                   phase="setup")
    groups = homing_groups()
    _disarm_quietly(robot)
    try:
        original = robot.get_config()
    except PupperError as e:
        raise CalibrationError("cannot read the configuration: %s" % e, phase="setup") from e
    phase = "homing"
    saved_new = False
    try:
        frame = robot.telemetry(wait=True)
        raw = [float(frame.q[j]) + float(original.zero_offset[j]) for j in range(NJ)]
        # q reads the limit opposite to the stop: travel to the stop stays inside the limits
        start = [_robot.Q_MIN_RAD[j] if _robot.HOMING_DIRECTIONS[j] > 0 else _robot.Q_MAX_RAD[j]
                 for j in range(NJ)]
        provisional = [raw[j] - start[j] for j in range(NJ)]
        found = _home_pass(robot, original, provisional, groups, s, progress)
        new_offset = tuple(found[j].zero_offset_rad for j in range(NJ))

        errors = {}
        if verify_joints:
            phase = "verify"
            errors = _verify(robot, original, new_offset, groups, verify_joints, s, progress)

        phase = "store"
        final = original.replace(zero_offset=list(new_offset))
        robot.set_config(final, persist=persist)
        saved_new = persist
        echoed = robot.get_config()
        stored = tuple(float(x) for x in echoed.zero_offset)
        for j in range(NJ):
            if abs(stored[j] - new_offset[j]) > _ECHO_TOL_RAD:
                raise CalibrationError(
                    "the firmware echoes zero_offset[%d] = %r for %s, %r was sent"
                    % (j, stored[j], JOINT_LABELS[j], new_offset[j]), joint=j, phase="store")
    except BaseException as e:
        _disarm_quietly(robot)
        try:        # the previous configuration back (and in the store, if it was replaced)
            robot.set_config(original, persist=saved_new)
        except PupperError:
            pass
        if isinstance(e, CalibrationError) or not isinstance(e, PupperError):
            raise
        raise CalibrationError("calibration failed while %s: %s" % (
            {"homing": "homing", "verify": "verifying", "store": "storing"}[phase], e),
            phase=phase) from e
    info = robot.info
    return CalibrationResult(
        zero_offset=new_offset, previous_zero_offset=tuple(float(x) for x in original.zero_offset),
        joints=[found[j] for j in range(NJ)], verify_errors_rad=errors, persisted=persist,
        stored_zero_offset=stored, firmware_version=getattr(info, "firmware_version", ""),
        board=getattr(info, "board", ""), port=robot.port)


def _verify(robot, original, new_offset, groups, verify_joints, s, progress):
    """Re-home ``verify_joints`` with ``new_offset``: {joint: error at its stop (rad)};
    ``VerificationFailed`` beyond ``s.verify_tolerance_rad``."""
    vgroups = [[j for j in g if j in verify_joints] for g in groups]
    vgroups = [g for g in vgroups if g]
    progress.message("verifying with the new offsets: re-homing %s" % ", ".join(
        JOINT_LABELS[j] for g in vgroups for j in g))
    again = _home_pass(robot, original, new_offset, vgroups, s, progress)
    errors = {}
    for j in verify_joints:
        err = again[j].raw_at_stop_rad - new_offset[j] - _robot.HOMING_STOP_RAD[j]
        errors[j] = err
        if abs(err) > s.verify_tolerance_rad:
            raise VerificationFailed(
                "%s reads %+.4f rad at its hard stop %+.3f rad with the new offsets "
                "(error %+.4f rad, tolerance %.4f): the stop is not repeatable; "
                "check the joint for slip or backlash and calibrate again" % (
                    joint_label(j), again[j].raw_at_stop_rad - new_offset[j],
                    _robot.HOMING_STOP_RAD[j], err, s.verify_tolerance_rad),
                joint=j, phase="verify")
    return errors


def reindex(robot, q_known, joints=None, persist=False):
    """Re-index joints in a known pose, without homing: the firmware's documented way
    (docs/firmware.md, "Re-homing a joint") to clear a lost turn count (TURN_COUNT_LOST)
    when the robot's pose is known, e.g. every joint resting on its hard stop
    (``robot.HOMING_STOP_RAD``).

    ``q_known``: the 12 true joint angles (rad); ``joints``: the joints to re-index
    (default: all). The robot is disarmed first (the firmware takes a new zero offset only
    while disarmed); then, with the q it reads, ``zero_offset[j] = (q[j] + zero_offset[j])
    - q_known[j]`` goes in with the rest of the configuration unchanged (``persist``: also
    into the board's store). Returns the new zero offsets (tuple of 12)."""
    joints = list(range(NJ)) if joints is None else [int(j) for j in joints]
    q_known = [float(x) for x in q_known]
    if len(q_known) != NJ:
        raise CalibrationError("reindex: q_known needs %d angles, got %d" % (NJ, len(q_known)),
                               phase="setup")
    for j in joints:
        if not 0 <= j < NJ:
            raise CalibrationError("reindex: joint %r is not a joint index 0..11" % (j,),
                                   joint=None, phase="setup")
        if not math.isfinite(q_known[j]):
            raise CalibrationError("reindex: q_known[%d] = %r is not finite" % (j, q_known[j]),
                                   joint=j, phase="setup")
    robot.disarm()
    cfg = robot.get_config()
    frame = robot.telemetry(wait=True)
    zero = [float(x) for x in cfg.zero_offset]
    for j in joints:
        zero[j] = float(frame.q[j]) + zero[j] - q_known[j]
    robot.set_config(cfg.replace(zero_offset=zero), persist=persist)
    return tuple(zero)


__all__ = ["calibrate", "reindex", "CalibrationError", "StopNotFound", "VerificationFailed",
           "HomingSettings", "CalibrationResult", "JointHoming", "homing_groups", "JOINT_LABELS",
           "joint_label"]
