"""The emulator's parts the SDK uses, found by name and imported on first use.

``host_sdk`` never imports the emulator package ``sim_hil``: the few emulator objects that
SDK code needs (the characterisation dyno, the
Scramble plant, the MuJoCo model the URDF is read from, the ``pupper sim`` command's
emulator) are named here as ``"module:attribute"`` text and loaded by ``load(name)``. This
is the pattern of python-can's interface table (``can.interfaces.BACKENDS``: interface name
-> (module, class), imported when a bus of that kind is made) and of pyserial's
``serial_for_url`` (a URL scheme ``XYZ://`` -> the module ``protocol_XYZ`` in one of the
packages listed in ``serial.protocol_handler_packages``, imported when such a URL opens). The
``sim`` transport scheme is found the same way, in ``host_sdk.transport``.

The SDK works without the emulator installed: ``load`` then raises ``ExtensionMissing``
naming the part and the module it needs.
"""
import importlib
import threading

from host_sdk.errors import PupperError

# part name -> "module:attribute" (the emulator package's SDK extensions and entry points)
EMULATOR_PARTS = {
    "Emulator": "sim_hil.runner:Emulator",
    "StandController": "sim_hil.scripts:StandController",
    "lag_report": "sim_hil.runner:lag_report",
    "SimError": "sim_hil.errors:SimError",
    "make_can": "sim_hil.can_bridge:make_can",
    "parse_sim_port": "sim_hil.sdk_port:parse_port",
    "SimDyno": "sim_hil.rigs:SimDyno",
    "scramble_plant": "sim_hil.rigs:scramble_plant",
    "robot_mjcf": "sim_hil.physics:robot_mjcf",
}

_LOCK = threading.Lock()
_LOADED = {}


class ExtensionMissing(PupperError):
    """A part named in a by-name table cannot be imported (says which and why)."""


def resolve(target, what="extension", hint=""):
    """The object a ``"module:attribute"`` text names (``what`` labels errors, ``hint`` is
    added when the module is not available)."""
    if not isinstance(target, str) or ":" not in target:
        raise ExtensionMissing("%s: expected 'module:attribute', got %r" % (what, target))
    mod_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        raise ExtensionMissing("%s %r needs the module %s, which is not available (%s)%s"
                               % (what, target, mod_name, e, hint)) from e
    try:
        return getattr(module, attr)
    except AttributeError as e:
        raise ExtensionMissing("%s %r: module %s has no %r" % (what, target, mod_name,
                                                               attr)) from e


def load(name):
    """The emulator part ``name`` (a key of ``EMULATOR_PARTS``), imported on first use."""
    with _LOCK:
        if name in _LOADED:
            return _LOADED[name]
    target = EMULATOR_PARTS.get(name)
    if target is None:
        raise ExtensionMissing("unknown emulator part %r (known: %s)"
                               % (name, ", ".join(sorted(EMULATOR_PARTS))))
    obj = resolve(target, "emulator part %r" % name,
                  "; it is provided by the emulator package (install the full 'pupper' "
                  "distribution, or use a robot's serial port)")
    with _LOCK:
        _LOADED[name] = obj
    return obj
