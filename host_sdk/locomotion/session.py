"""The session ``run_trot`` and teleop drive: a connected ``host_sdk.Pupper`` and its clock.

There is one host: every session talks to the firmware through the SDK client. What
differs is the transport under it:

- the emulator in lockstep (``"sim"``, the default of ``open_session``): the ``sim``
  transport with ``clock=lockstep``, the emulator in this process stepped in simulated
  time as the client reads and the session waits (as fast as the machine allows, the same
  trace for the same seed); the firmware in the loop is the real core (CPython or the
  MicroPython port);
- a robot (``/dev/ttyACM0``), a pty, a pyserial URL, or ``"sim"`` with ``realtime=True``
  (the emulator at 1 kHz behind its pty): the wall clock.

``Session.wait`` keeps the controller's schedule on the transport's clock. Where the
transport is the emulator's, the session also reads its ground truth (``plant_state``) and
the electrical energy it meters (lockstep).
"""
from protocol import schema
from host_sdk.errors import PupperError
from host_sdk.locomotion.gait import LocomotionError

LOCKSTEP_SESSION_ID = 0x5EED    # lockstep: a fixed HELLO session id, so a seed fixes every byte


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
        """From a ``host_sdk.Telemetry`` (or a ``protocol.wire`` TELEMETRY message)."""
        mode = m.mode
        name = getattr(mode, "name", None)
        if name is None:
            name = schema.MODE_NAMES[mode] if 0 <= mode < len(schema.MODE_NAMES) else str(mode)
        return cls(name, int(m.status), int(m.tick), tuple(m.q), tuple(m.dq),
                   tuple(m.current), tuple(m.tau), tuple(m.quat), tuple(m.gyro),
                   tuple(m.accel))


class Session:
    """A connected ``host_sdk.Pupper`` driven on its transport's clock (see the module
    docstring). ``kind`` is "lockstep" or "client" (wall clock).

    ``wait(seconds)``: in lockstep the emulator runs exactly ``seconds``; on the wall clock
    the session keeps a fixed schedule (sleeps to the next deadline, so a late iteration
    does not shift the following ones). ``plant_state()`` is the emulator's ground truth
    when the transport is the emulator's, else None; ``energy_j`` / ``energy_net_j`` the
    lockstep transport's energy meter (None elsewhere).
    """

    def __init__(self, client, owns_client=True):
        self.client = client
        self.port = client.port
        self._owns = owns_client
        transport = client.transport
        self.transport = transport
        self.lockstep = bool(transport.lockstep)
        self.kind = "lockstep" if self.lockstep else "client"
        self.clock = transport.clock
        self.emulator = getattr(transport, "emulator", None)
        self._ground_truth = getattr(transport, "ground_truth", None)
        self.has_ground_truth = self._ground_truth is not None
        self._t0 = self._next = self.clock.now_s()
        self._nacks = []
        self._remove_listener = client.on_event(self._on_event)

    def _on_event(self, event):
        if event.get("type") == "NACK":
            self._nacks.append({"code": event.get("code"), "detail": event.get("detail")})

    def connect(self, timeout_s=1.0):
        """The first telemetry frame (the client did the HELLO handshake)."""
        self.client.telemetry(timeout=timeout_s)

    def arm(self):
        self.client.arm()
        self._t0 = self._next = self.clock.now_s()

    def disarm(self):
        try:
            self.client.disarm()
        except PupperError:
            pass

    def send(self, command):
        """Send a typed motion command (``JointPDCommand``, ``CartesianImpedanceCommand``)."""
        return self.client.send(command)

    def wait(self, seconds):
        clock = self.clock
        if self.lockstep:
            clock.sleep(seconds)
            return
        self._next += seconds
        now = clock.now_s()
        if self._next > now:
            clock.sleep(self._next - now)
        elif now - self._next > 0.1:  # far behind (a stall): do not try to catch up
            self._next = now

    def telemetry(self):
        return Sample.from_message(self.client.telemetry())

    @property
    def time_s(self):
        """Seconds on the transport's clock since the session armed (or opened)."""
        return self.clock.now_s() - self._t0

    @property
    def wall_s(self):
        emu = self.emulator
        return emu.wall_s if self.lockstep and emu is not None else self.time_s

    @property
    def energy_j(self):
        return getattr(self.transport, "energy_j", None)

    @property
    def energy_net_j(self):
        return getattr(self.transport, "energy_net_j", None)

    def plant_state(self):
        return self._ground_truth() if self._ground_truth is not None else None

    def link_stats(self):
        """Host side: frames decoded, CRC/malformed errors, TELEMETRY received and dropped
        (sequence gaps), frames sent, NACKs, FAULTs; ``firmware``: its rx counters."""
        s = self.client.stats
        return {"frames_rx": s.get("frames", 0), "crc_errors": s.get("crc_errors", 0),
                "malformed": s.get("malformed", 0), "frames_tx": s.get("frames_tx", 0),
                "telemetry_frames": s.get("telemetry_frames", 0),
                "telemetry_dropped": s.get("telemetry_dropped", 0),
                "nacks": s.get("nacks", 0), "faults": s.get("faults", 0),
                "firmware": s.get("firmware", {})}

    def faults(self):
        """FAULT reports: code, name, joint, value, tick."""
        return [{"code": f.get("code"), "name": f.get("fault"), "joint": f.get("joint"),
                 "value": f.get("value"), "tick": f.get("tick")} for f in self.client.faults]

    def nacks(self):
        """Every NACK received: code, detail."""
        return list(self._nacks)

    def close(self):
        self._remove_listener()
        if self._owns:
            self.client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def is_sim_port(port):
    return isinstance(port, str) and (port == "sim" or port.startswith("sim:"))


def sim_port_with(port, **options):
    """``port`` (a ``sim`` port) with ``options`` appended (None values left out)."""
    extra = ",".join("%s=%s" % (k, v) for k, v in options.items() if v is not None)
    if not extra:
        return port
    if port == "sim":
        return "sim:" + extra
    if port.startswith("sim://") and "?" not in port:
        return port + "?" + extra
    return port + ("" if port.endswith((":", "?", "&", ",")) else ",") + extra


def open_session(port="sim", realtime=False, firmware=None, seed=None, plant=None,
                 timeout_s=3.0):
    """A ``Session`` on ``port``: ``"sim"`` (options as in ``sim_hil.sdk_port``, e.g.
    ``"sim:seed=3,firmware=micropython"``) is the emulator in lockstep unless
    ``realtime``; other ports (``/dev/ttyACM0``, a pty, a pyserial URL) a robot.
    ``firmware``/``seed`` override the port's options; ``plant`` (lockstep only) replaces
    the emulator's plant (e.g. the Scramble scene). ``timeout_s``: the handshake's and each
    request's, on the transport's clock."""
    from host_sdk.client import Pupper

    if not is_sim_port(port):
        if plant is not None:
            raise LocomotionError("a custom plant needs the lockstep emulator (port 'sim')")
        return Session(Pupper.connect(port, timeout=timeout_s))
    port = sim_port_with(port, firmware=firmware, seed=seed,
                         clock=None if realtime else "lockstep")
    if realtime:
        if plant is not None:
            raise LocomotionError("a custom plant needs the lockstep emulator (no realtime)")
        return Session(Pupper.connect(port, timeout=timeout_s))
    kwargs = {} if plant is None else {"plant": plant}
    return Session(Pupper.connect(port, timeout=timeout_s, session_id=LOCKSTEP_SESSION_ID,
                                  energy_meter=True, **kwargs))
