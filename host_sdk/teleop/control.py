"""Operator intents and the teleop controller: what the inputs ask for, turned into the
body motion the trot planner is commanded with, under the dead-man rule.

Every input backend (``keyboard``, ``gamepad``, a script in a test) produces ``Intent``s:
high-level requests with the time they were read, in the teleop loop's clock (seconds).
``TeleopController`` is pure logic (no I/O, no clock of its own): ``handle(intent)`` and
``update(now_s, dt_s)`` once per controller period give the ``MotionCommand`` to send
and whether the robot should walk.

Dead-man rule: an input counts as alive while it produces intents (a key press or its
auto-repeat, a gamepad event, a stick held off its centre). With no intent for
``deadman_s`` (0.5 s by default), or at once when the input is lost (end of file, SIGHUP,
gamepad read error), the velocity targets go to zero; the commanded velocity follows its
target at ``accel_m_s2`` / ``yaw_accel_rad_s2`` (1.0 m/s^2 and 5.0 rad/s^2), so from the
planner's limits (0.6 m/s, 2.5 rad/s) it reaches zero within 0.6 s, and the teleop loop
then brings the trot to a stand.
"""
import math
from collections import namedtuple
from dataclasses import dataclass

from host_sdk.errors import InvalidCommand
from host_sdk.planner import MotionCommand

Intent = namedtuple("Intent", "t_s kind value")
Intent.__doc__ = """One operator request: ``t_s`` (teleop clock, s), ``kind`` (one of
``INTENT_KINDS``) and ``value`` (see there)."""

# kind -> what value is
VELOCITY_STEP = "velocity_step"    # (dvx m/s, dvy m/s, dyaw rad/s) added to the targets
VELOCITY_SET = "velocity_set"      # (vx, vy, yaw_rate) absolute targets (a stick)
PITCH_SET = "pitch_set"            # pitch rad, absolute (a stick)
HEIGHT_STEP = "height_step"        # dh m added to the body height
ROLL_STEP = "roll_step"            # droll rad added to the body roll
STOP = "stop"                      # None: velocity targets to zero
TROT_TOGGLE = "trot_toggle"        # None: stand <-> trot
ACTIVATE_TOGGLE = "activate_toggle"  # None: stand up (arm) <-> damped (disarm)
QUIT = "quit"                      # None
INPUT_LOST = "input_lost"          # reason (str): EOF, SIGHUP, gamepad unplugged
INTENT_KINDS = (VELOCITY_STEP, VELOCITY_SET, PITCH_SET, HEIGHT_STEP, ROLL_STEP, STOP,
                TROT_TOGGLE, ACTIVATE_TOGGLE, QUIT, INPUT_LOST)


class InputSource:
    """An input backend: ``poll(now_s)`` returns the intents read since the last call
    (never blocks for long), stamped ``now_s``; ``close()`` releases the device.
    ``name`` says what it is (shown on the status line); ``lost`` is the reason once the
    input is gone (None while it works)."""

    name = "input"
    lost = None

    def poll(self, now_s):
        raise NotImplementedError

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class CombinedInput(InputSource):
    """Several sources polled together (a gamepad plus the terminal's quit keys). Lost
    only when every source is lost."""

    def __init__(self, sources):
        self.sources = list(sources)
        self.name = "+".join(s.name for s in self.sources)

    @property
    def lost(self):
        reasons = [s.lost for s in self.sources]
        return None if any(r is None for r in reasons) else "; ".join(reasons)

    def poll(self, now_s):
        out = []
        for s in self.sources:
            out.extend(s.poll(now_s))
        return out

    def close(self):
        for s in self.sources:
            s.close()


class ScriptedInput(InputSource):
    """Intents from a script: ``[(t_s, kind, value), ...]`` (times relative to the first
    poll), delivered once the teleop clock reaches them; QUIT after the last unless
    ``quit_at_end`` is False. For tests and scripted demos."""

    name = "script"

    def __init__(self, script, quit_at_end=True):
        self._script = sorted(((float(t), k, v) for t, k, v in script), key=lambda e: e[0])
        for _, kind, _ in self._script:
            if kind not in INTENT_KINDS:
                raise InvalidCommand("ScriptedInput: unknown intent kind %r (kinds: %s)"
                                     % (kind, ", ".join(INTENT_KINDS)), field="kind",
                                     value=kind)
        self._quit_at_end = quit_at_end
        self._t0 = None
        self._next = 0

    def poll(self, now_s):
        if self._t0 is None:
            self._t0 = now_s
        out = []
        s = self._script
        while self._next < len(s) and s[self._next][0] <= now_s - self._t0 + 1e-9:
            _, kind, value = s[self._next]
            out.append(Intent(now_s, kind, value))
            self._next += 1
        if self._next >= len(s) and self._quit_at_end:
            out.append(Intent(now_s, QUIT, None))
        return out


@dataclass(frozen=True)
class TeleopSettings:
    """Steps, rates and limits of teleoperation (SI units).

    ``deadman_s``: no intent for this long -> velocity targets to zero. ``accel_m_s2`` /
    ``yaw_accel_rad_s2``: the commanded velocity follows its target at most this fast
    (both ways). ``key_step_m_s`` / ``key_yaw_step_rad_s``: one key press's velocity step.
    ``height_step_m`` / ``roll_step_rad``: one key or D-pad press's body height / roll step.
    ``max_vx_m_s``, ``max_vy_m_s``, ``max_yaw_rate_rad_s``, ``min_body_height_m``,
    ``max_body_height_m``, ``max_pitch_rad``, ``max_roll_rad``: the limits (use
    ``from_planner`` to take the planner's). ``body_height_m``: where the body starts.
    """

    deadman_s: float = 0.5
    accel_m_s2: float = 1.0
    yaw_accel_rad_s2: float = 5.0
    key_step_m_s: float = 0.1
    key_yaw_step_rad_s: float = 0.25
    height_step_m: float = 0.01
    roll_step_rad: float = 0.05
    max_vx_m_s: float = 0.6
    max_vy_m_s: float = 0.6
    max_yaw_rate_rad_s: float = 2.5
    min_body_height_m: float = 0.10
    max_body_height_m: float = 0.17
    max_pitch_rad: float = math.radians(30.0)
    max_roll_rad: float = math.radians(30.0)
    body_height_m: float = 0.14

    def __post_init__(self):
        for name in ("deadman_s", "accel_m_s2", "yaw_accel_rad_s2", "key_step_m_s",
                     "key_yaw_step_rad_s", "height_step_m", "roll_step_rad", "max_vx_m_s",
                     "max_vy_m_s", "max_yaw_rate_rad_s", "min_body_height_m",
                     "max_body_height_m", "max_pitch_rad", "max_roll_rad", "body_height_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise InvalidCommand("TeleopSettings.%s = %r: must be a finite number >= 0"
                                     % (name, v), field=name, value=v)
        for name in ("deadman_s", "accel_m_s2", "yaw_accel_rad_s2"):
            if getattr(self, name) <= 0:
                raise InvalidCommand("TeleopSettings.%s = %r: must be > 0"
                                     % (name, getattr(self, name)), field=name,
                                     value=getattr(self, name))
        if not self.min_body_height_m <= self.body_height_m <= self.max_body_height_m:
            raise InvalidCommand("TeleopSettings.body_height_m = %r: must be within %r..%r"
                                 % (self.body_height_m, self.min_body_height_m,
                                    self.max_body_height_m), field="body_height_m",
                                 value=self.body_height_m)

    @classmethod
    def from_planner(cls, config, **changes):
        """Settings whose limits and start height are ``config``'s (a ``PlannerConfig``)."""
        return cls(max_vx_m_s=config.max_vx_m_s, max_vy_m_s=config.max_vy_m_s,
                   max_yaw_rate_rad_s=config.max_yaw_rate_rad_s,
                   min_body_height_m=config.min_body_height_m,
                   max_body_height_m=config.max_body_height_m,
                   max_pitch_rad=config.max_pitch_rad, max_roll_rad=config.max_roll_rad,
                   body_height_m=config.body_height_m, **changes)


def _clip(v, limit):
    return min(limit, max(-limit, v))


def _toward(value, target, max_step):
    if target > value:
        return min(target, value + max_step)
    return max(target, value - max_step)


class TeleopController:
    """Intents in, body motion out (see the module docstring).

    State: ``active`` (the operator wants the robot up: armed and standing or walking;
    starts ``start_active``), ``trot`` (walking enabled), ``target`` and ``command``
    ((vx, vy, yaw_rate): what the operator asks and what is sent, rate-limited),
    ``body_height_m``, ``pitch_rad``, ``roll_rad``, ``last_input_s``, ``deadman``
    (True while the dead-man rule holds the targets at zero), ``input_lost`` (reason or
    None), ``quit``, ``events`` (list of (t_s, text): toggles, dead-man trips, losses).
    """

    def __init__(self, settings=None, start_active=True):
        self.settings = TeleopSettings() if settings is None else settings
        s = self.settings
        self.active = bool(start_active)
        self.trot = False
        self.target = (0.0, 0.0, 0.0)
        self.command = (0.0, 0.0, 0.0)
        self.body_height_m = s.body_height_m
        self.pitch_rad = 0.0
        self.roll_rad = 0.0
        self.last_input_s = None
        self.deadman = True
        self.input_lost = None
        self.quit = False
        self.events = []

    # -- intents -----------------------------------------------------------------------
    def handle(self, intent):
        """Apply one ``Intent``."""
        s = self.settings
        kind, v, t = intent.kind, intent.value, intent.t_s
        if kind == QUIT:
            if not self.quit:
                self.events.append((t, "quit"))
            self.quit = True
            return
        if kind == INPUT_LOST:
            if self.input_lost is None:
                self.events.append((t, "input lost: %s" % v))
            self.input_lost = str(v)
            self._trip(t)
            return
        if self.input_lost is not None:
            return
        self.last_input_s = t
        if self.deadman:
            self.deadman = False
            self.events.append((t, "input alive"))
        vx, vy, wz = self.target
        if kind == VELOCITY_STEP:
            dvx, dvy, dwz = v
            self.target = (_clip(vx + dvx, s.max_vx_m_s), _clip(vy + dvy, s.max_vy_m_s),
                           _clip(wz + dwz, s.max_yaw_rate_rad_s))
        elif kind == VELOCITY_SET:
            self.target = (_clip(float(v[0]), s.max_vx_m_s), _clip(float(v[1]), s.max_vy_m_s),
                           _clip(float(v[2]), s.max_yaw_rate_rad_s))
        elif kind == PITCH_SET:
            self.pitch_rad = _clip(float(v), s.max_pitch_rad)
        elif kind == HEIGHT_STEP:
            self.body_height_m = min(s.max_body_height_m,
                                     max(s.min_body_height_m, self.body_height_m + v))
        elif kind == ROLL_STEP:
            self.roll_rad = _clip(self.roll_rad + v, s.max_roll_rad)
        elif kind == STOP:
            self.target = (0.0, 0.0, 0.0)
            self.events.append((t, "stop"))
        elif kind == TROT_TOGGLE:
            self.trot = not self.trot
            self.events.append((t, "trot on" if self.trot else "trot off"))
        elif kind == ACTIVATE_TOGGLE:
            self.active = not self.active
            self.events.append((t, "activate" if self.active else "deactivate"))
            if not self.active:
                self._reset_motion()
        else:
            raise InvalidCommand("unknown intent kind %r" % (kind,), field="kind", value=kind)

    def _trip(self, t):
        if not self.deadman:
            self.events.append((t, "dead-man: velocity to zero"))
        self.deadman = True
        self.target = (0.0, 0.0, 0.0)

    def _reset_motion(self):
        self.target = (0.0, 0.0, 0.0)
        self.command = (0.0, 0.0, 0.0)
        self.trot = False

    # -- one period --------------------------------------------------------------------
    def update(self, now_s, dt_s):
        """Advance one period: apply the dead-man rule and the rate limits; returns the
        ``MotionCommand`` (velocities, body height, pitch, roll) for the planner."""
        s = self.settings
        if not self.deadman and (self.last_input_s is None
                                 or now_s - self.last_input_s > s.deadman_s):
            self._trip(now_s)
        if not self.active:
            self.target = (0.0, 0.0, 0.0)
            self.command = (0.0, 0.0, 0.0)
        else:
            if not self.trot:        # trot off: slow down, then the loop stands
                self.target = (0.0, 0.0, 0.0)
            dv = s.accel_m_s2 * dt_s
            dw = s.yaw_accel_rad_s2 * dt_s
            c, g = self.command, self.target
            self.command = (_toward(c[0], g[0], dv), _toward(c[1], g[1], dv),
                            _toward(c[2], g[2], dw))
        c = self.command
        return MotionCommand(vx=c[0], vy=c[1], yaw_rate=c[2], body_height=self.body_height_m,
                             pitch=self.pitch_rad, roll=self.roll_rad)

    @property
    def moving(self):
        """True while a non-zero velocity is commanded or targeted."""
        return any(v != 0.0 for v in self.command) or any(v != 0.0 for v in self.target)

    @property
    def wants_walk(self):
        """The robot should be trotting: active and either trot on with a live input, or
        still slowing down (after the dead-man rule or trot off)."""
        return self.active and ((self.trot and not self.deadman) or self.moving)
