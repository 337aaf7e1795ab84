"""The ``sim`` port of the host SDK: ``Pupper.connect("sim")`` runs on the emulator.

Importing this module registers the transport scheme ``sim`` in ``host_sdk.transport``
(the SDK imports it on first use of ``"sim"``). Opening the port starts an ``Emulator`` in
this process, one of two ways; closing the transport (the client's ``close()``) stops it.

- ``clock=realtime`` (the default): the emulator runs at 1 kHz on a background thread with
  its host link on a pty, which the transport opens with pyserial exactly as a real
  ``/dev/ttyACM0``.
- ``clock=lockstep``: the emulator runs only when the client reads (``LockstepTransport``):
  in simulated time, as fast as the machine allows, the same trace for the same seed. The
  client then needs no thread; ``pupper demo``, ``pupper trot --port sim`` and the
  benchmarks drive the robot this way.

Options ride in the port string, URL-query style (``&`` or ``,`` between them)::

    sim                                   defaults: cpython firmware, flat scene, seed 0
    sim://?firmware=micropython&scene=dyno&seed=3
    sim:seed=7,initial=standing

Keys: ``firmware`` (cpython|micropython), ``scene`` (flat|dyno), ``seed`` (int), ``can``
(direct|virtual), ``initial`` (lying|standing|suspended: lifted, for ``pupper calibrate``),
``calibrated`` (1|0), ``heapsize`` (the MicroPython heap, e.g. 2M), ``link`` (pty, the
default, or queue: the in-process byte queues instead of a pty, a little faster, same
behaviour; lockstep always uses the queues), ``clock`` (realtime|lockstep). A lockstep
transport also takes a ``plant`` keyword (a ``sim_hil.plant.Plant``, e.g. with the Scramble
course's obstacles): ``Pupper.connect("sim:clock=lockstep", plant=p)``, and
``energy_meter=True`` (integrate the plant's electrical power, ``LockstepTransport``).
"""
import threading
import weakref
from urllib.parse import parse_qsl

from host_sdk.errors import ConnectionFailed, LinkLost
from host_sdk.transport import SerialTransport, Transport, register_transport
from sim_hil.errors import SimError

SCHEME = "sim"
OPTION_CHOICES = {
    "firmware": ("cpython", "micropython"),
    "scene": ("flat", "dyno"),
    "can": ("direct", "virtual"),
    "initial": ("lying", "standing", "suspended"),
    "calibrated": ("1", "0", "true", "false", "yes", "no"),
    "link": ("pty", "queue"),
    "host_link": ("relay", "direct"),
    "clock": ("realtime", "lockstep"),
}
OPTION_KEYS = ("firmware", "scene", "seed", "can", "initial", "calibrated", "heapsize",
               "link", "host_link", "clock")
POWER_SAMPLE_TICKS = 3      # lockstep energy meter: coprime with the 10 ms control period


_RUNNING = weakref.WeakSet()
_LOCK = threading.Lock()


def running_emulators():
    """The emulators started by open ``sim`` ports (most recent last), e.g. to inject a
    fault from a script: ``running_emulators()[-1].faults.stop_feedback(4)``."""
    with _LOCK:
        emus = [e for e in _RUNNING if not e._closed]
    return sorted(emus, key=lambda e: e.started_at)


class SimPortError(SimError, ConnectionFailed):
    """A ``sim`` port string is malformed or names a bad option (says which and why)."""


def parse_port(port):
    """``"sim://?seed=3&firmware=micropython"`` -> {"seed": 3, "firmware": "micropython"}."""
    if not isinstance(port, str) or not port.startswith(SCHEME):
        raise SimPortError("sim port: %r does not start with %r" % (port, SCHEME))
    rest = port[len(SCHEME):]
    if rest.startswith("://"):
        rest = rest[3:]
    elif rest.startswith(":"):
        rest = rest[1:]
    elif rest:
        raise SimPortError("sim port: cannot parse %r (use sim://?key=value&...)" % (port,))
    if "?" in rest:
        head, _, rest = rest.partition("?")
        if head.strip("/"):
            raise SimPortError("sim port %r: unexpected %r before '?'" % (port, head))
    rest = rest.replace(",", "&")
    try:
        pairs = parse_qsl(rest, keep_blank_values=True, strict_parsing=bool(rest))
    except ValueError as e:
        raise SimPortError("sim port %r: %s" % (port, e)) from e
    out = {}
    for key, value in pairs:
        if key not in OPTION_KEYS:
            raise SimPortError("sim port %r: unknown option %r (options: %s)" % (
                port, key, ", ".join(OPTION_KEYS)))
        choices = OPTION_CHOICES.get(key)
        if choices is not None and value not in choices:
            raise SimPortError("sim port %r: option %s=%r, expected one of %s" % (
                port, key, value, "/".join(choices)))
        if key == "seed":
            try:
                value = int(value)
            except ValueError:
                raise SimPortError("sim port %r: option seed=%r is not an integer" % (
                    port, value)) from None
        elif key == "calibrated":
            value = value in ("1", "true", "yes")
        out[key] = value
    return out


def emulator_kwargs(options):
    """Keyword arguments of ``Emulator`` for parsed port options."""
    kw = {"link": "pty"}
    for key in ("firmware", "scene", "seed", "can", "initial", "calibrated", "link"):
        if key in options:
            kw[key] = options[key]
    if options.get("clock") == "lockstep":
        if options.get("link", "queue") != "queue" or options.get("host_link") == "direct":
            raise SimPortError("sim port: clock=lockstep runs on the in-process queue link; "
                               "it cannot take link=%s / host_link=%s" % (
                                   options.get("link"), options.get("host_link")))
        kw["link"] = "queue"
    mp = {}
    if "heapsize" in options:
        mp["heapsize"] = options["heapsize"]
    if options.get("host_link") == "direct":
        mp["direct_pty"] = True
    if mp:
        kw["mp_options"] = mp
    return kw


class SimTransport(SerialTransport):
    """pyserial on the pty of an emulator it owns; ``close()`` stops the emulator too.

    ``emulator`` is the running ``sim_hil.runner.Emulator`` (for fault injection from a
    test or script: ``transport.emulator.faults``).
    """

    def __init__(self, port, emulator, **kwargs):
        self.emulator = emulator
        SerialTransport.__init__(self, emulator.serial_path, **kwargs)
        self.port = port
        self.serial_path = emulator.serial_path

    def ground_truth(self):
        """The plant's state now (``sim_hil.plant.PlantState``), between two ticks."""
        with self.emulator.lock:
            return self.emulator.plant.state()

    def close(self):
        try:
            SerialTransport.close(self)
        finally:
            self.emulator.close()
            with _LOCK:
                _RUNNING.discard(self.emulator)


class SimQueueTransport(Transport):
    """The SDK end of an emulator's in-process queue link; ``close()`` stops the emulator."""

    def __init__(self, port, emulator, timeout_s):
        self.emulator = emulator
        self.port = port
        self.serial_path = None
        self._q = emulator.link.host
        self._q.timeout = timeout_s

    def read(self, max_bytes=65536):
        if not self._q.is_open:
            raise LinkLost("sim port %r closed" % self.port)
        return self._q.read(max_bytes)

    def write(self, data):
        if not self._q.is_open:
            raise LinkLost("sim port %r closed" % self.port)
        self._q.write(data)

    def reset_input(self):
        self._q.reset_input_buffer()

    ground_truth = SimTransport.ground_truth

    @property
    def is_open(self):
        return self._q.is_open

    def close(self):
        try:
            self._q.close()
        finally:
            self.emulator.close()
            with _LOCK:
                _RUNNING.discard(self.emulator)


class LockstepClock:
    """Simulated time of a lockstep emulator: ``sleep`` runs it (``Emulator.run_for``)."""

    def __init__(self, transport):
        self._transport = transport

    def now_s(self):
        return self._transport.emulator.sim_time_s

    def sleep(self, seconds):
        if seconds > 0:
            self._transport.advance(seconds)


class LockstepTransport(Transport):
    """The SDK end of an emulator's queue link, in lockstep: the emulator advances only
    when the client reads and nothing is waiting (one tick) or when ``clock.sleep``
    runs it (``Emulator.run_for``). Same seed, same
    bytes. ``close()`` stops the emulator.

    With ``energy_meter`` the plant's total electrical power is sampled every
    ``power_sample_ticks`` ticks while it runs and integrated: ``energy_j`` (the positive
    part) and ``energy_net_j`` (regeneration counted); both None without it.
    ``ground_truth()`` is ``plant.state()``.
    """

    lockstep = True

    def __init__(self, port, emulator, energy_meter=False,
                 power_sample_ticks=POWER_SAMPLE_TICKS):
        self.emulator = emulator
        self.port = port
        self.serial_path = None
        self._q = emulator.link.host
        self._q.timeout = 0
        self.clock = LockstepClock(self)
        self.energy_j = 0.0 if energy_meter else None
        self.energy_net_j = 0.0 if energy_meter else None
        self._power_every = max(1, int(power_sample_ticks))
        self._controller = self._meter if energy_meter else None
        from sim_hil.runner import TICK_S
        self._tick_s = TICK_S

    def _meter(self, emu):
        if emu.ticks % self._power_every == 0:
            p = emu.plant.state().electrical_power_total_w
            dt = self._power_every * 1e-3
            self.energy_net_j += p * dt
            if p > 0.0:
                self.energy_j += p * dt
        return None

    def advance(self, seconds):
        """Run the emulator ``seconds`` of simulated time."""
        if not self._q.is_open:
            raise LinkLost("sim port %r closed" % self.port)
        self.emulator.run_for(seconds, self._controller)

    @property
    def in_waiting(self):
        return self._q.in_waiting if self._q.is_open else 0

    def read(self, max_bytes=65536):
        if not self._q.is_open:
            raise LinkLost("sim port %r closed" % self.port)
        if not self._q.in_waiting:
            self.emulator.run_for(self._tick_s, self._controller)
        return self._q.read(max_bytes)

    def write(self, data):
        if not self._q.is_open:
            raise LinkLost("sim port %r closed" % self.port)
        self._q.write(data)

    def reset_input(self):
        self._q.reset_input_buffer()

    def ground_truth(self):
        """The plant's state now (``sim_hil.plant.PlantState``)."""
        return self.emulator.plant.state()

    @property
    def is_open(self):
        return self._q.is_open

    def close(self):
        try:
            self._q.close()
        finally:
            self.emulator.close()
            with _LOCK:
                _RUNNING.discard(self.emulator)


LOCKSTEP_PORT = "sim:clock=lockstep"
LOCKSTEP_SESSION_ID = 0x5EED    # a fixed HELLO session id: a seed then fixes every byte


def lockstep_client(emulator, timeout_s=1.0, session_id=LOCKSTEP_SESSION_ID,
                    energy_meter=False, **client_options):
    """A connected ``host_sdk.Pupper`` on ``emulator`` (built by the caller, ``link="queue"``:
    a scene, faults or a trace of its own) over a ``LockstepTransport``: the client's
    handshake, requests and reads step it in simulated time. Closing the client closes the
    emulator."""
    from host_sdk.client import Pupper

    if emulator.link is None or emulator.link.path is not None:
        raise SimPortError("lockstep_client: the emulator needs link='queue'")
    transport = LockstepTransport(LOCKSTEP_PORT, emulator, energy_meter=energy_meter)
    try:
        return Pupper.connect(transport, timeout=timeout_s, session_id=session_id,
                              **client_options)
    except BaseException:
        transport.close()
        raise


def open_sim(port, baudrate=None, timeout_s=None, plant=None, energy_meter=False,
             **options):
    """Transport factory of the ``sim`` scheme (see the module docstring)."""
    from host_sdk import transport as tr
    from sim_hil.runner import Emulator

    parsed = parse_port(port)
    kw = emulator_kwargs(parsed)
    lockstep = parsed.get("clock") == "lockstep"
    if plant is not None:
        if not lockstep:
            raise SimPortError("sim port %r: a plant= keyword needs clock=lockstep" % (port,))
        kw["plant"] = plant
    if energy_meter and not lockstep:
        raise SimPortError("sim port %r: energy_meter= needs clock=lockstep" % (port,))
    try:
        emu = Emulator(**kw)
    except SimError as e:
        raise SimPortError("sim port %r: emulator did not start: %s" % (port, e)) from e
    try:
        if lockstep:
            t = LockstepTransport(port, emu, energy_meter=energy_meter)
        elif kw["link"] == "queue":
            emu.start()
            t = SimQueueTransport(port, emu, tr.DEFAULT_READ_TIMEOUT_S if timeout_s is None
                                  else timeout_s)
        else:
            emu.start()
            t = SimTransport(port, emu,
                             baudrate=baudrate or tr.DEFAULT_BAUDRATE,
                             timeout_s=(tr.DEFAULT_READ_TIMEOUT_S if timeout_s is None
                                        else timeout_s), **options)
    except BaseException:
        emu.close()
        raise
    with _LOCK:
        _RUNNING.add(emu)
    return t


register_transport(SCHEME, open_sim)
