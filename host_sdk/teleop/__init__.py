"""Drive the Pupper by hand: ``pupper teleop`` and its parts.

- ``control``: ``Intent`` (what an input asks for), ``InputSource`` (the backend interface),
  ``TeleopSettings`` (steps, rates, limits, the dead-man time) and ``TeleopController``
  (intents -> the planner's ``MotionCommand`` under the dead-man rule);
- ``keyboard``: the terminal (``KeyboardInput``; ``KeyDecoder`` for arrow-key escape
  sequences; ``ScriptedKeys`` types bytes through the same decoder in tests);
- ``gamepad``: Linux evdev with the original Pupper's PS4 layout (``GamepadInput``,
  ``ReplayGamepad`` for recorded event streams; evdev imported lazily);
- ``drive``: the loop (``TeleopDriver`` / ``run_teleop``): stand up, trot planner, status
  line, fault handling, summary.

docs/teleop.md has the key and gamepad tables and the dead-man rule.
"""
from host_sdk.teleop.control import (INTENT_KINDS, CombinedInput, InputSource,  # noqa: F401
                                     Intent, ScriptedInput, TeleopController, TeleopSettings)
from host_sdk.teleop.drive import StatusLine, TeleopDriver, run_teleop  # noqa: F401
from host_sdk.teleop.keyboard import KeyboardInput, KeyDecoder, ScriptedKeys  # noqa: F401

__all__ = ["Intent", "INTENT_KINDS", "InputSource", "CombinedInput", "ScriptedInput",
           "TeleopSettings", "TeleopController", "TeleopDriver", "run_teleop", "StatusLine",
           "KeyboardInput", "KeyDecoder", "ScriptedKeys"]
