"""Byte transports under the client: a small base class and one backend per kind.

Like python-can's interfaces, backends are looked up by name in a table and imported only
when used. A port string selects one:

- a path (``/dev/ttyACM0``, ``/dev/pts/5``, ``COM3``) or a pyserial URL (``socket://h:p``,
  ``rfc2217://...``, ``spy://...``, ``loop://``): the ``serial`` backend
  (``serial.serial_for_url``);
- ``loopback://NAME``: an in-process byte pipe to a peer created with
  ``loopback_listen(NAME, on_connect)`` (tests, in-process emulators);
- ``sim`` (or ``sim:OPTIONS``): the emulator. Its backend is registered by
  ``sim_hil.sdk_port``, imported on first use, so this package never imports the emulator.

Two kinds of peer: one that runs on its own (a board, the real-time emulator), whose bytes
the client reads on a background thread, and one that runs only when read (``lockstep =
True``: the emulator stepped in simulated time). A lockstep transport's ``read`` returns
what is waiting or, when nothing is, advances the peer one step first; its ``clock``
counts the peer's time, so the client waits in the calling thread and its timeouts are
in that time (see ``Transport``).

Third parties add a kind with ``register_transport(scheme, factory)``; ``factory(port, *,
baudrate, timeout_s, **options)`` returns a ``Transport`` (or an object with the same
methods). A factory may also be given as ``"module:attribute"`` text, imported lazily.
"""
import importlib
import threading
import time
from collections import deque

from host_sdk.errors import ConnectionFailed, LinkLost, TransportError
from host_sdk.extensions import ExtensionMissing, resolve

DEFAULT_BAUDRATE = 2_000_000   # ignored by USB CDC and ptys; matters for real UARTs
DEFAULT_READ_TIMEOUT_S = 0.02  # how long read() blocks: bounds the reader thread's latency


class WallClock:
    """The clock of a peer that runs on its own: monotonic seconds and ``time.sleep``."""

    @staticmethod
    def now_s():
        return time.monotonic()

    @staticmethod
    def sleep(seconds):
        if seconds > 0:
            time.sleep(seconds)


WALL_CLOCK = WallClock()


class Transport:
    """A bidirectional byte stream.

    ``read(max_bytes)`` returns what arrived (blocking at most ``timeout_s``; ``b""`` when
    nothing did); ``write(data)`` sends all of ``data``; ``close()`` is idempotent. Both
    raise ``LinkLost`` when the device went away. ``port`` is the string it was opened with.

    ``clock`` (``now_s()``, ``sleep(seconds)``) is the peer's time; ``lockstep`` says the
    peer advances only inside ``read`` (which then never waits: it steps the peer when
    nothing is waiting) and ``clock.sleep``; ``in_waiting`` is the number of bytes that
    ``read`` would return without advancing it.
    """

    port = None
    clock = WALL_CLOCK
    lockstep = False
    in_waiting = 0

    def read(self, max_bytes=65536):
        raise NotImplementedError

    def write(self, data):
        raise NotImplementedError

    def close(self):
        pass

    def reset_input(self):
        """Discard bytes received but not yet read."""

    @property
    def is_open(self):
        return True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return "<%s %r>" % (type(self).__name__, self.port)


class SerialTransport(Transport):
    """A serial port or pyserial URL through ``serial.serial_for_url``.

    Works for USB CDC (``/dev/ttyACM0``), the emulator's pty, and every pyserial URL.
    """

    def __init__(self, port, baudrate=DEFAULT_BAUDRATE, timeout_s=DEFAULT_READ_TIMEOUT_S,
                 **options):
        import serial  # pyserial; imported here so `pupper --help` stays fast

        self.port = port
        self._serial_mod = serial
        try:
            self._ser = serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s,
                                              write_timeout=options.pop("write_timeout_s", 2.0),
                                              **options)
        except (serial.SerialException, OSError, ValueError) as e:
            raise ConnectionFailed("cannot open port %r: %s" % (port, e)) from e

    def read(self, max_bytes=65536):
        ser = self._ser
        try:
            n = ser.in_waiting
            if n:
                return ser.read(min(n, max_bytes))
            data = ser.read(1)
            if data:
                n = ser.in_waiting
                if n:
                    data += ser.read(min(n, max_bytes - 1))
            return data
        except (self._serial_mod.SerialException, OSError, TypeError, AttributeError) as e:
            # TypeError/AttributeError: pyserial's posix backend after a concurrent close.
            raise LinkLost("port %r: %s" % (self.port, e)) from e

    def write(self, data):
        try:
            self._ser.write(data)
        except (self._serial_mod.SerialException, OSError, TypeError, AttributeError) as e:
            raise LinkLost("port %r: %s" % (self.port, e)) from e

    def reset_input(self):
        try:
            self._ser.reset_input_buffer()
        except (self._serial_mod.SerialException, OSError, AttributeError):
            pass

    def close(self):
        try:
            self._ser.close()
        except (self._serial_mod.SerialException, OSError):
            pass

    @property
    def is_open(self):
        return bool(self._ser.is_open)


class _Pipe:
    """One direction of a loopback link: a byte queue with a condition variable."""

    def __init__(self):
        self.buf = deque()
        self.cond = threading.Condition()
        self.closed = False


class LoopbackTransport(Transport):
    """One end of an in-process byte link; see ``loopback_pair``."""

    def __init__(self, rx, tx, port="loopback", timeout_s=DEFAULT_READ_TIMEOUT_S):
        self._rx = rx
        self._tx = tx
        self.port = port
        self.timeout_s = timeout_s

    def read(self, max_bytes=65536):
        rx = self._rx
        with rx.cond:
            if not rx.buf and not rx.closed:
                rx.cond.wait(self.timeout_s)
            if not rx.buf:
                if rx.closed:
                    raise LinkLost("loopback %r closed" % self.port)
                return b""
            out = bytearray()
            while rx.buf and len(out) < max_bytes:
                chunk = rx.buf.popleft()
                room = max_bytes - len(out)
                if len(chunk) > room:
                    rx.buf.appendleft(chunk[room:])
                    chunk = chunk[:room]
                out += chunk
            return bytes(out)

    def write(self, data):
        tx = self._tx
        with tx.cond:
            if tx.closed:
                raise LinkLost("loopback %r closed" % self.port)
            tx.buf.append(bytes(data))
            tx.cond.notify_all()

    def reset_input(self):
        with self._rx.cond:
            self._rx.buf.clear()

    def close(self):
        for p in (self._rx, self._tx):
            with p.cond:
                p.closed = True
                p.cond.notify_all()

    @property
    def is_open(self):
        return not (self._rx.closed or self._tx.closed)


def loopback_pair(port="loopback", timeout_s=DEFAULT_READ_TIMEOUT_S):
    """Two connected ``LoopbackTransport`` ends: bytes written to one are read from the other."""
    a, b = _Pipe(), _Pipe()
    return (LoopbackTransport(a, b, port, timeout_s), LoopbackTransport(b, a, port, timeout_s))


_LOOPBACK_LISTENERS = {}
_LOCK = threading.Lock()


def loopback_listen(name, on_connect):
    """Serve ``loopback://name``: each open calls ``on_connect(device_end)`` with the peer
    end of a fresh pair (e.g. a fake firmware thread). Returns a function that stops it."""
    with _LOCK:
        _LOOPBACK_LISTENERS[name] = on_connect

    def stop():
        with _LOCK:
            if _LOOPBACK_LISTENERS.get(name) is on_connect:
                del _LOOPBACK_LISTENERS[name]
    return stop


def _open_loopback(port, baudrate=None, timeout_s=DEFAULT_READ_TIMEOUT_S, **options):
    name = port.split("://", 1)[1] if "://" in port else ""
    with _LOCK:
        on_connect = _LOOPBACK_LISTENERS.get(name)
    if on_connect is None:
        raise ConnectionFailed("nothing listens on %r (use loopback_listen(%r, ...))"
                               % (port, name))
    host_end, device_end = loopback_pair(port, timeout_s)
    on_connect(device_end)
    return host_end


def _open_serial(port, baudrate=DEFAULT_BAUDRATE, timeout_s=DEFAULT_READ_TIMEOUT_S, **options):
    return SerialTransport(port, baudrate=baudrate, timeout_s=timeout_s, **options)


# scheme -> factory, or "module:attribute" text resolved on first use.
_REGISTRY = {
    "serial": "host_sdk.transport:_open_serial",
    "loopback": "host_sdk.transport:_open_loopback",
}
# Modules that register a scheme when imported (kept out of this package's imports).
_PROVIDERS = {
    "sim": "sim_hil.sdk_port",
}


def register_transport(scheme, factory):
    """Make ``open_port("SCHEME")`` / ``"SCHEME:..."`` / ``"SCHEME://..."`` use ``factory``.

    ``factory(port, *, baudrate, timeout_s, **options) -> Transport`` (or
    ``"module:attribute"`` text). Registering a scheme again replaces it.
    """
    if not scheme or not isinstance(scheme, str):
        raise TransportError("transport scheme must be a non-empty string, got %r" % (scheme,))
    if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
        raise TransportError("transport factory for %r must be callable or 'module:attr', "
                             "got %r" % (scheme, factory))
    with _LOCK:
        _REGISTRY[scheme] = factory


def unregister_transport(scheme):
    """Remove ``scheme`` from the table (no error if absent)."""
    with _LOCK:
        _REGISTRY.pop(scheme, None)


def registered_transports():
    """Sorted scheme names currently registered (not counting lazy providers)."""
    with _LOCK:
        return sorted(_REGISTRY)


def _resolve(factory):
    if callable(factory):
        return factory
    try:
        return resolve(factory, "transport factory")
    except ExtensionMissing as e:
        raise TransportError(str(e)) from e


def scheme_of(port):
    """The backend name a port string selects (see the module docstring)."""
    if "://" in port:
        scheme = port.split("://", 1)[0]
        with _LOCK:
            known = scheme in _REGISTRY or scheme in _PROVIDERS
        return scheme if known and scheme != "serial" else "serial"
    head = port.split(":", 1)[0]
    with _LOCK:
        known = head in _REGISTRY or head in _PROVIDERS
    if known and (port == head or not port.startswith("/")):
        return head
    return "serial"


def _factory_for(scheme):
    with _LOCK:
        factory = _REGISTRY.get(scheme)
        provider = _PROVIDERS.get(scheme)
    if factory is None and provider is not None:
        try:
            importlib.import_module(provider)
        except ModuleNotFoundError as e:
            if e.name and (provider == e.name or provider.startswith(e.name + ".")):
                raise TransportError(
                    "port %r needs the module %s, which is not available (%s). The %r "
                    "transport is provided by the emulator package; install the full "
                    "'pupper' distribution or use a serial path such as /dev/ttyACM0."
                    % (scheme, provider, e, scheme)) from e
            raise
        with _LOCK:
            factory = _REGISTRY.get(scheme)
        if factory is None:
            raise TransportError("%s was imported but did not register the %r transport"
                                 % (provider, scheme))
    if factory is None:
        raise TransportError("unknown transport %r (registered: %s)"
                             % (scheme, ", ".join(registered_transports())))
    return _resolve(factory)


def open_port(port, baudrate=DEFAULT_BAUDRATE, timeout_s=DEFAULT_READ_TIMEOUT_S, **options):
    """Open ``port`` (string as in the module docstring, or an already open ``Transport``,
    returned unchanged) and return a ``Transport``. Raises ``ConnectionFailed``."""
    if not isinstance(port, str):
        if hasattr(port, "read") and hasattr(port, "write"):
            return port
        raise TransportError("port must be a string or a Transport, got %r" % (port,))
    scheme = scheme_of(port)
    factory = _factory_for(scheme)
    try:
        t = factory(port, baudrate=baudrate, timeout_s=timeout_s, **options)
    except ConnectionFailed:
        raise
    except Exception as e:  # a backend's own failure: keep the cause, name the port
        raise TransportError("cannot open %r with the %r transport: %s: %s" % (
            port, scheme, type(e).__name__, e)) from e
    if not hasattr(t, "port") or t.port is None:
        try:
            t.port = port
        except AttributeError:
            pass
    return t


def open_port_retry(port, deadline_s, **kwargs):
    """``open_port`` retried until ``deadline_s`` seconds have passed (a USB device
    re-enumerating takes a moment to reappear); the last error is raised."""
    end = time.monotonic() + deadline_s
    while True:
        try:
            return open_port(port, **kwargs)
        except TransportError:
            raise
        except ConnectionFailed:
            if time.monotonic() >= end:
                raise
            time.sleep(0.05)
