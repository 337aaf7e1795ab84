"""Gamepad input over Linux evdev (as on the Pupper's Raspberry Pi): events -> ``Intent``s.

The default mapping is the original Pupper's PS4 (DualShock 4) layout, with the event codes
the Linux ``hid-sony`` / ``hid-playstation`` drivers report (sticks 0..255, centre 128,
up and left are low values; D-pad as a hat, -1..1, up = -1):

========================  ==================  =========================================
control                   evdev code          does
========================  ==================  =========================================
L1                        BTN_TL              activate (arm, stand up) / deactivate (damp)
R1                        BTN_TR              trot on / off
left stick up/down        ABS_Y               forward/back, up to 0.6 m/s
left stick left/right     ABS_X               sideways (left/right), up to 0.6 m/s
right stick left/right    ABS_RX              turn left/right, up to 2.5 rad/s
right stick up/down       ABS_RY              pitch nose down/up, up to 30 degrees
D-pad up/down             ABS_HAT0Y           body 1 cm higher/lower per press
D-pad left/right          ABS_HAT0X           roll 0.05 rad left/right per press
PS button                 BTN_MODE            quit
========================  ==================  =========================================

``GamepadMap`` holds it; ``GamepadMap.load(FILE)`` reads an override (JSON, any subset of
``DEFAULT_MAP``'s keys; codes by evdev name or number). ``GamepadState`` turns one event
``(type, code, value)`` at a time into intents; ``GamepadInput`` reads a real device and
``ReplayGamepad`` a recorded event stream through the same ``GamepadState``, so a recording
exercises exactly the code a controller does. evdev is imported only here, on first use.

Dead-man: a stick held off its centre (beyond the axis's flat zone) is live input on every
poll, even without new events; centred sticks and no button for ``deadman_s`` trip the
rule; a read error (the controller unplugged or out of range) is ``INPUT_LOST``.
"""
import json
import math

from host_sdk.errors import InvalidCommand
from host_sdk.teleop.control import (ACTIVATE_TOGGLE, HEIGHT_STEP, INPUT_LOST, PITCH_SET,
                                     QUIT, ROLL_STEP, TROT_TOGGLE, VELOCITY_SET,
                                     InputSource, Intent)

# axis: (code, sign): +1 means the high end of the axis is the positive direction
DEFAULT_MAP = {
    "axes": {
        "vx": ["ABS_Y", -1],          # stick up (low values) = forward
        "vy": ["ABS_X", -1],          # stick left = +y (left)
        "yaw_rate": ["ABS_RX", -1],   # stick left = counter-clockwise
        "pitch": ["ABS_RY", -1],      # stick up = nose down (+pitch)
    },
    "hats": {
        "height": ["ABS_HAT0Y", -1],  # D-pad up (-1) = higher
        "roll": ["ABS_HAT0X", 1],     # D-pad right (+1) = +roll (left side up, lean right)
    },
    "buttons": {
        "activate": "BTN_TL",
        "trot": "BTN_TR",
        "quit": "BTN_MODE",
    },
    # when the device does not say (a recording without absinfo): DS4 stick range
    "axis_range": {"min": 0, "max": 255, "flat": 8},
}
AXIS_NAMES = ("vx", "vy", "yaw_rate", "pitch")
HAT_NAMES = ("height", "roll")
BUTTON_NAMES = ("activate", "trot", "quit")
_BUTTON_INTENTS = {"activate": ACTIVATE_TOGGLE, "trot": TROT_TOGGLE, "quit": QUIT}
DS4_NAMES = ("Wireless Controller", "Sony Interactive Entertainment Wireless Controller",
             "Sony Computer Entertainment Wireless Controller", "DualShock 4")


def _evdev():
    try:
        import evdev
    except ImportError as e:
        raise ImportError("the gamepad needs the 'evdev' package: pip install 'pupper[gamepad]' "
                          "(or pip install evdev)") from e
    return evdev


def _ecodes():
    return _evdev().ecodes


def _code(name_or_number, where):
    if isinstance(name_or_number, bool):
        raise InvalidCommand("gamepad map %s = %r: must be an evdev code name or number"
                             % (where, name_or_number), field=where, value=name_or_number)
    if isinstance(name_or_number, int):
        return name_or_number
    if isinstance(name_or_number, str):
        v = getattr(_ecodes(), name_or_number, None)
        if isinstance(v, int):
            return v
    raise InvalidCommand("gamepad map %s = %r: not an evdev code (e.g. 'ABS_X', 'BTN_TL')"
                         % (where, name_or_number), field=where, value=name_or_number)


def _signed(entry, where):
    if not (isinstance(entry, (list, tuple)) and len(entry) == 2 and entry[1] in (1, -1)):
        raise InvalidCommand("gamepad map %s = %r: must be [code, 1 or -1]" % (where, entry),
                             field=where, value=entry)
    return _code(entry[0], where), int(entry[1])


class GamepadMap:
    """A resolved mapping: ``axes`` {name: (code, sign)}, ``hats`` {name: (code, sign)},
    ``buttons`` {name: code}, ``axis_range`` (min, max, flat) for axes the device does not
    describe. Build with ``GamepadMap()`` (the PS4 layout), ``from_dict`` or ``load``."""

    def __init__(self, mapping=None):
        m = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULT_MAP.items()}
        if mapping is not None:
            if not isinstance(mapping, dict):
                raise InvalidCommand("gamepad map must be a JSON object, got %r" % (mapping,),
                                     field="gamepad_map", value=mapping)
            for key, value in mapping.items():
                if key not in DEFAULT_MAP:
                    raise InvalidCommand("gamepad map: unknown key %r (keys: %s)" % (
                        key, ", ".join(DEFAULT_MAP)), field=key, value=value)
                if not isinstance(value, dict):
                    raise InvalidCommand("gamepad map %s = %r: must be an object"
                                         % (key, value), field=key, value=value)
                names = {"axes": AXIS_NAMES, "hats": HAT_NAMES, "buttons": BUTTON_NAMES,
                         "axis_range": ("min", "max", "flat")}[key]
                for k in value:
                    if k not in names:
                        raise InvalidCommand("gamepad map %s: unknown entry %r (entries: %s)"
                                             % (key, k, ", ".join(names)),
                                             field="%s.%s" % (key, k), value=value[k])
                m[key].update(value)
        self.axes = {n: _signed(m["axes"][n], "axes.%s" % n) for n in AXIS_NAMES
                     if m["axes"].get(n) is not None}
        self.hats = {n: _signed(m["hats"][n], "hats.%s" % n) for n in HAT_NAMES
                     if m["hats"].get(n) is not None}
        self.buttons = {n: _code(m["buttons"][n], "buttons.%s" % n) for n in BUTTON_NAMES
                        if m["buttons"].get(n) is not None}
        r = m["axis_range"]
        for k in ("min", "max", "flat"):
            if isinstance(r.get(k), bool) or not isinstance(r.get(k), int):
                raise InvalidCommand("gamepad map axis_range.%s = %r: must be an integer"
                                     % (k, r.get(k)), field="axis_range." + k, value=r.get(k))
        if r["max"] <= r["min"] or r["flat"] < 0:
            raise InvalidCommand("gamepad map axis_range = %r: needs min < max and flat >= 0"
                                 % (r,), field="axis_range", value=r)
        self.axis_range = (r["min"], r["max"], r["flat"])

    @classmethod
    def load(cls, path):
        """Read a JSON override (errors name the file)."""
        try:
            with open(path) as f:
                d = json.load(f)
        except OSError as e:
            raise InvalidCommand("cannot read gamepad map %r: %s" % (path, e),
                                 field="gamepad_map", value=path) from e
        except ValueError as e:
            raise InvalidCommand("gamepad map %r is not valid JSON: %s" % (path, e),
                                 field="gamepad_map", value=path) from e
        try:
            return cls(d)
        except InvalidCommand as e:
            raise InvalidCommand("gamepad map %r: %s" % (path, e), field=e.field,
                                 value=e.value) from e


class GamepadState:
    """Stick, hat and button state of one controller; ``event(type, code, value, now_s)``
    returns the intents of that event (button presses, D-pad steps), ``held(now_s)`` the
    velocity/pitch targets of the sticks when they changed or are off centre.

    ``absinfo``: {code: (min, max, flat)} of the device's axes (the map's ``axis_range``
    for the others). Stick values are normalised to -1..1 around the range's centre, zero
    within the flat zone (the larger of the device's ``flat`` and the map's: the DS4
    drivers report 0 while a resting stick wanders a few counts), and scaled to the
    ``settings`` limits.
    """

    def __init__(self, settings, mapping=None, absinfo=None):
        ec = _ecodes()
        self.EV_KEY, self.EV_ABS = ec.EV_KEY, ec.EV_ABS
        self.settings = settings
        self.map = GamepadMap() if mapping is None else mapping
        self.absinfo = dict(absinfo or {})
        self._axis_of = {code: (name, sign) for name, (code, sign) in self.map.axes.items()}
        self._hat_of = {code: (name, sign) for name, (code, sign) in self.map.hats.items()}
        self._button_of = {code: name for name, code in self.map.buttons.items()}
        self.axes = {name: 0.0 for name in self.map.axes}
        self._hat_value = {name: 0 for name in self.map.hats}
        self._changed = False

    def normalise(self, code, value):
        lo, hi, flat = self.absinfo.get(code, self.map.axis_range)
        flat = max(flat, self.map.axis_range[2])   # DS4 drivers report flat 0
        centre = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo)
        d = value - centre
        if abs(d) <= flat:
            return 0.0
        n = (abs(d) - flat) / max(1e-9, half - flat)
        return math.copysign(min(1.0, n), d)

    def event(self, etype, code, value, now_s):
        out = []
        if etype == self.EV_ABS and code in self._axis_of:
            name, sign = self._axis_of[code]
            n = sign * self.normalise(code, value)
            if n != self.axes[name]:
                self.axes[name] = n
                self._changed = True
        elif etype == self.EV_ABS and code in self._hat_of:
            name, sign = self._hat_of[code]
            v = sign * (1 if value > 0 else -1 if value < 0 else 0)
            if v != 0 and self._hat_value[name] == 0:       # a press steps once
                if name == "height":
                    out.append(Intent(now_s, HEIGHT_STEP, v * self.settings.height_step_m))
                else:
                    out.append(Intent(now_s, ROLL_STEP, v * self.settings.roll_step_rad))
            self._hat_value[name] = v
        elif etype == self.EV_KEY and code in self._button_of and value == 1:
            out.append(Intent(now_s, _BUTTON_INTENTS[self._button_of[code]], None))
        return out

    def held(self, now_s):
        """Stick targets: when a stick moved since the last call or is off centre."""
        a = self.axes
        off = any(v != 0.0 for v in a.values())
        if not (self._changed or off):
            return []
        self._changed = False
        s = self.settings
        out = [Intent(now_s, VELOCITY_SET, (a.get("vx", 0.0) * s.max_vx_m_s,
                                            a.get("vy", 0.0) * s.max_vy_m_s,
                                            a.get("yaw_rate", 0.0) * s.max_yaw_rate_rad_s))]
        if "pitch" in a:
            out.append(Intent(now_s, PITCH_SET, a["pitch"] * s.max_pitch_rad))
        return out


def find_gamepad(path=None):
    """The evdev device at ``path``, or the first one that looks like a DualShock 4 (by
    name), else the first with sticks and buttons; ``InvalidCommand`` naming what was
    found when none fits."""
    evdev = _evdev()
    if path is not None:
        try:
            return evdev.InputDevice(path)
        except OSError as e:
            raise InvalidCommand("cannot open gamepad %r: %s" % (path, e), field="gamepad",
                                 value=path) from e
    ec = _ecodes()
    found = []
    candidates = []
    for p in evdev.list_devices():
        try:
            d = evdev.InputDevice(p)
        except OSError:
            continue
        found.append("%s (%s)" % (p, d.name))
        caps = d.capabilities()
        if ec.EV_ABS in caps and ec.EV_KEY in caps:
            candidates.append(d)
        else:
            d.close()
    for d in candidates:
        if any(n in d.name for n in DS4_NAMES):
            return d
    if candidates:
        return candidates[0]
    raise InvalidCommand("no gamepad found (input devices: %s); pair the controller or pass "
                         "--gamepad /dev/input/eventN" % (", ".join(found) or "none"),
                         field="gamepad", value=None)


class GamepadInput(InputSource):
    """A live evdev device (``find_gamepad(path)``) read without blocking."""

    name = "gamepad"

    def __init__(self, settings, path=None, mapping=None):
        self.device = find_gamepad(path)
        self.name = "gamepad %s" % self.device.name
        absinfo = {}
        ec = _ecodes()
        for code, info in self.device.capabilities(absinfo=True).get(ec.EV_ABS, []):
            absinfo[code] = (info.min, info.max, info.flat)
        self.state = GamepadState(settings, mapping, absinfo)
        self.lost = None

    def poll(self, now_s):
        if self.lost is not None:
            return []
        out = []
        try:
            while True:
                ev = self.device.read_one()
                if ev is None:
                    break
                out += self.state.event(ev.type, ev.code, ev.value, now_s)
        except OSError as e:
            self.lost = "gamepad read error: %s" % e
            return out + [Intent(now_s, INPUT_LOST, self.lost)]
        return out + self.state.held(now_s)

    def close(self):
        try:
            self.device.close()
        except Exception:
            pass


def load_recording(path):
    """A recorded event stream (JSON): ``{"name": ..., "absinfo": {code: [min, max, flat]},
    "events": [[t_s, type, code, value], ...], "unplugged_s": t or null}``."""
    with open(path) as f:
        d = json.load(f)
    for i, e in enumerate(d.get("events", ())):
        if not (isinstance(e, list) and len(e) == 4):
            raise InvalidCommand("recording %r: event %d = %r is not [t_s, type, code, value]"
                                 % (path, i, e), field="events", value=e)
    return d


class ReplayGamepad(InputSource):
    """A recording (``load_recording``) replayed in the teleop clock, times relative to the
    first poll, through ``GamepadState``. At ``unplugged_s`` the read fails like an unplugged
    controller (``INPUT_LOST``). After the last event: QUIT if ``quit_after_s`` is given,
    that many seconds later."""

    name = "gamepad (replay)"

    def __init__(self, settings, recording, mapping=None, quit_after_s=None):
        self.recording = recording
        absinfo = {int(k): tuple(v) for k, v in recording.get("absinfo", {}).items()}
        self.state = GamepadState(settings, mapping, absinfo)
        self._events = sorted((tuple(e) for e in recording["events"]), key=lambda e: e[0])
        self._unplug = recording.get("unplugged_s")
        end = self._events[-1][0] if self._events else 0.0
        if self._unplug is not None:
            end = max(end, self._unplug)
        self._quit_s = None if quit_after_s is None else end + quit_after_s
        self._t0 = None
        self._next = 0
        self.lost = None

    def poll(self, now_s):
        if self._t0 is None:
            self._t0 = now_s
        t = now_s - self._t0 + 1e-9
        out = []
        if self._quit_s is not None and t >= self._quit_s:
            out.append(Intent(now_s, QUIT, None))
        if self.lost is not None:
            return out
        ev = self._events
        while self._next < len(ev) and ev[self._next][0] <= t:
            if self._unplug is not None and ev[self._next][0] >= self._unplug:
                break
            _, etype, code, value = ev[self._next]
            out += self.state.event(etype, code, value, now_s)
            self._next += 1
        if self._unplug is not None and t >= self._unplug:
            self.lost = "gamepad read error: [Errno 19] No such device (replay)"
            return out + [Intent(now_s, INPUT_LOST, self.lost)]
        return out + self.state.held(now_s)
