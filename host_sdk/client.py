"""The Pupper client: one object per robot link, safe by default.

    from host_sdk import Pupper, JointPDCommand

    with Pupper.connect("/dev/ttyACM0") as robot:     # or "sim", or the emulator's pty
        print(robot.info)
        robot.arm()
        robot.send(JointPDCommand(q_ref=robot.telemetry().q, kp=3.0, kd=0.1))
        for frame in robot.stream(max_frames=1000):    # every TELEMETRY frame, in order
            ...
    # leaving the block disarms: the firmware goes to DAMPING, then IDLE

A background thread reads the port, decodes frames (``protocol.wire``) and dispatches them:
TELEMETRY to ``telemetry()``, streams and callbacks; ACK/NACK/PONG/CONFIG to the request
waiting for them. Acknowledged requests (``protocol.schema.ACKED``) block until ACK or NACK
or the timeout; motion commands are fire-and-forget unless ``send(..., wait=True)``, and a
NACK to one is raised by the next call (and kept in ``last_rejection``).

On a lockstep transport (the emulator in simulated time, ``"sim:clock=lockstep"``) there is
no thread: whoever waits reads, each read advancing the emulator, and timeouts count the
transport's clock; everything else is the same code.

Safety: the client disarms on ``close()``, at context-manager exit, at interpreter exit
(atexit, which also covers a script dying of an exception) and on SIGINT/SIGTERM (handlers
installed from the main thread, chained to the previous ones). A hard kill cannot be
caught; the firmware's command watchdog (50 ms by default) damps the robot then.

All methods are thread-safe.

This module holds the connection, the handshake and the send path; the receive path is
``host_sdk.client_receive``, the telemetry types ``host_sdk.telemetry``, the peer's
HELLO_ACK and timeout texts ``host_sdk.peer``, the exit hooks ``host_sdk.exit_safety``.
Their public names are importable from here as well.
"""
import random
import threading
import time
import warnings
from collections import deque

from protocol import schema, wire
from host_sdk import exit_safety
from host_sdk import transport as _transport
from host_sdk.client_receive import ClientReceivePath
from host_sdk.commands import COMMAND_TYPES, Config, persist_flag
from host_sdk.errors import (CommandRejected, ConnectionFailed, ConnectTimeout, InvalidCommand,
                             LinkLost, PupperError, Timeout, VersionWarning)
from host_sdk.exit_safety import SIGNAL_DISARM_TIMEOUT_S  # noqa: F401
from host_sdk.peer import (PupperInfo, check_peer, describe_silence,  # noqa: F401
                           hello_refusal, judge_hello)
from host_sdk.telemetry import (DEFAULT_STREAM_MAXSIZE, Mode, Telemetry,  # noqa: F401
                                TelemetryStream, fault_names, seq_distance, status_names)

DEFAULT_TIMEOUT_S = 1.0
CLOSE_DISARM_TIMEOUT_S = 0.5


class _Pending:
    """A request waiting for its answer."""

    __slots__ = ("name", "seq", "expect", "event", "reply", "error", "sent_at", "behind")

    def __init__(self, name, expect):
        self.name = name
        self.seq = None
        self.expect = expect
        self.event = threading.Event()
        self.reply = None
        self.error = None
        self.sent_at = 0.0
        self.behind = True

    def resolve(self, reply):
        self.reply = reply
        self.event.set()

    def fail(self, error):
        self.error = error
        self.event.set()


# ---- the client -----------------------------------------------------------------------

class Pupper(ClientReceivePath):
    """A connection to one Pupper firmware (real board or emulator). Use ``connect``."""

    def __init__(self, port, timeout=DEFAULT_TIMEOUT_S, session_id=None,
                 baudrate=_transport.DEFAULT_BAUDRATE, disarm_on_close=True,
                 handle_signals=True, check_version=True, **transport_options):
        if not (isinstance(timeout, (int, float)) and timeout > 0):
            raise InvalidCommand("timeout = %r: must be a positive number of seconds"
                                 % (timeout,), field="timeout", value=timeout)
        if session_id is None:
            session_id = random.SystemRandom().randrange(1, 1 << 32)
        elif not (isinstance(session_id, int) and 0 <= session_id < (1 << 32)):
            raise InvalidCommand("session_id = %r: must be an int in 0..2^32-1" % (session_id,),
                                 field="session_id", value=session_id)
        self.port = port if isinstance(port, str) else getattr(port, "port", repr(port))
        self._port_arg = port
        self.timeout = float(timeout)
        self.session_id = session_id
        self.disarm_on_close = disarm_on_close
        self.check_version = check_version
        self._baudrate = baudrate
        self._transport_options = transport_options
        self._lock = threading.RLock()          # state
        self._cond = threading.Condition(self._lock)
        self._wlock = threading.RLock()         # seq allocation + writes (RLock: signals)
        self._conn_lock = threading.RLock()     # connect / reconnect / close
        self._decoder = wire.Decoder()
        self._tx_seq = 0
        self._pending = {}
        self._cmd_waiters = {}
        self._hello = None
        self._latest = None
        self._frames_seen = 0
        self._rx_last_seq = None
        self._rx_bytes_at = None                # time.monotonic() of the last bytes read
        self._rx_frame_at = None                # ... and of the last valid frame
        self._rejections = deque(maxlen=64)
        self.last_rejection = None
        self._streams = []
        self._callbacks = []
        self._event_callbacks = []
        self._command_callbacks = []
        self._faults = deque(maxlen=256)
        self._config = None
        self._counts = {"frames_tx": 0, "bytes_tx": 0, "telemetry_frames": 0,
                        "telemetry_dropped": 0, "seq_resets": 0, "acks": 0, "nacks": 0,
                        "faults": 0, "timeouts": 0, "unsolicited": 0, "reconnects": 0,
                        "stream_overflow": 0, "callback_errors": 0,
                        "session_renewals": 0, "stale_rejections": 0}
        self._callback_error_reported = False
        self._closed = False
        self._link_error = None
        self._reader = None
        self._reading = False
        self._gen = 0
        self._transport = None
        self._clock = _transport.WALL_CLOCK
        self._lockstep = False
        self.info = None
        self._open()
        try:
            self._handshake()
        except BaseException:
            self._shutdown(disarm=False)
            raise
        if not self._lockstep:   # a lockstep emulator ends with this process and must not
            exit_safety.register(self, handle_signals)   # be stepped from a signal handler

    @classmethod
    def connect(cls, port="sim", timeout=DEFAULT_TIMEOUT_S, session_id=None, **kwargs):
        """Open ``port`` and perform the HELLO handshake; returns a connected ``Pupper``.

        ``port``: a serial path (``/dev/ttyACM0``, the emulator's ``/dev/pts/N``), a pyserial
        URL, ``"sim"`` (in-process emulator) or an open ``Transport``. ``timeout``: seconds
        to wait for the handshake and for each acknowledged request. ``session_id``: the
        HELLO session id (random by default). Keywords: ``baudrate``, ``disarm_on_close``
        (True), ``handle_signals`` (True: disarm on SIGINT/SIGTERM), ``check_version``
        (True: raise ``VersionMismatch`` on incompatible firmware; False: only report it in
        ``info``), and transport options.

        Raises ``ConnectionFailed`` (cannot open), ``ConnectTimeout`` (no HELLO_ACK) or
        ``VersionMismatch``; warns ``VersionWarning`` on a minor-version difference.
        """
        return cls(port, timeout=timeout, session_id=session_id, **kwargs)

    # ---- context manager / lifetime ---------------------------------------------------

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        state = "closed" if self._closed else ("link lost" if self._link_error else "open")
        return "<Pupper %r %s>" % (self.port, state)

    @property
    def closed(self):
        return self._closed

    @property
    def connected(self):
        """True while open and the link works."""
        return not self._closed and self._link_error is None

    def close(self, disarm=None):
        """Disarm (firmware to DAMPING, then IDLE), stop the reader and close the port.
        Idempotent; never raises for a dead link."""
        if disarm is None:
            disarm = self.disarm_on_close
        self._shutdown(disarm=disarm)

    def _shutdown(self, disarm):
        with self._conn_lock:
            if self._closed:
                return
            if disarm and self._link_error is None and self._reading:
                self._safe_disarm(CLOSE_DISARM_TIMEOUT_S)
            self._closed = True
            self._stop_reader()
            self._fail_all(ConnectionFailed("client closed"))
            for s in list(self._streams):
                s._wake()
            exit_safety.unregister(self)

    def _safe_disarm(self, timeout_s):
        """Best-effort DISARM that never raises (exit paths, signal handlers)."""
        if self._closed or self._link_error is not None:
            return False
        try:
            self._request("DISARM", {}, timeout=timeout_s, check_rejections=False)
            return True
        except PupperError:
            return False

    # ---- opening, reader thread, handshake --------------------------------------------

    def _open(self):
        self._transport = _transport.open_port(self._port_arg, baudrate=self._baudrate,
                                               **self._transport_options)
        self._transport.reset_input()
        self._clock = self._transport.clock
        self._lockstep = bool(self._transport.lockstep)
        self._decoder.reset()
        self._rx_last_seq = None
        self._link_error = None
        self._gen += 1
        self._reading = True
        if self._lockstep:      # the waiting caller reads (``_receive_once``)
            return
        self._reader = threading.Thread(target=self._read_loop, args=(self._transport, self._gen),
                                        name="pupper-reader %s" % self.port, daemon=True)
        self._reader.start()

    def _stop_reader(self):
        """Stop the reader thread and close the transport (which unblocks its read)."""
        self._gen += 1
        self._reading = False
        if self._transport is not None:
            self._transport.close()
        r = self._reader
        if r is not None and r is not threading.current_thread():
            r.join(2.0)
        self._reader = None

    def _handshake(self):
        timeout = self.timeout
        hello = _Pending("HELLO", ("HELLO_ACK",))
        with self._lock:
            self._hello = hello
        clock = self._clock
        deadline = clock.now_s() + timeout
        interval = max(0.05, min(0.25, timeout / 4.0))
        hello_seqs = []
        try:
            while True:
                with self._wlock:
                    seq = self._alloc_seq()
                    hello_seqs.append(seq)
                    with self._lock:
                        self._pending[seq] = hello
                    self._write("HELLO", seq, {
                        "proto_major": schema.PROTOCOL_MAJOR,
                        "proto_minor": schema.PROTOCOL_MINOR,
                        "session_id": self.session_id, "schema_hash": schema.schema_hash()})
                remaining = deadline - clock.now_s()
                if self._await(hello.event, max(0.0, min(interval, remaining))):
                    break
                if self._link_error is not None:
                    raise LinkLost("link lost during handshake on %r: %s"
                                   % (self.port, self._link_error))
                if clock.now_s() >= deadline:
                    raise ConnectTimeout(
                        "no HELLO_ACK from %r within %.3g s (is the firmware running, is this "
                        "the right port?)" % (self.port, timeout), request="HELLO",
                        timeout_s=timeout)
        finally:
            with self._lock:
                self._hello = None
                for s in hello_seqs:
                    self._pending.pop(s, None)
        if hello.error is not None:
            raise hello.error
        self.info = self._check_hello(hello.reply)

    def _check_hello(self, ack):
        info, level, message = judge_hello(ack, self.port)
        self._emit_event({"type": "HELLO_ACK", "firmware_version": info.firmware_version,
                          "board": info.board, "protocol": info.protocol_version,
                          "schema_hash": info.schema_hash, "result": ack.result,
                          "compatible": info.compatible, "warning": info.warning})
        if level == "error" and self.check_version:
            raise hello_refusal(ack, info, self.port, message)
        if level == "warn" and self.check_version:
            warnings.warn(message, VersionWarning, stacklevel=5)
        return info

    def reconnect(self, timeout=None, retry_s=5.0):
        """Reopen the port and redo the handshake (after a USB re-enumeration, a board reset
        or a lost link). Retries opening for up to ``retry_s`` seconds. Pending requests fail
        with ``LinkLost``; streams and callbacks stay subscribed. The firmware comes back
        disarmed: call ``arm()`` again."""
        with self._conn_lock:
            if self._closed:
                raise ConnectionFailed("client is closed; use Pupper.connect()")
            self._stop_reader()
            self._fail_all(LinkLost("reconnecting"))
            with self._lock:
                self._latest = None
            deadline = retry_s
            end = time.monotonic() + deadline
            while True:
                try:
                    self._transport = None
                    self._open()
                    break
                except _transport.TransportError:
                    raise
                except ConnectionFailed:
                    if time.monotonic() >= end:
                        raise
                    time.sleep(0.05)
            old_timeout = self.timeout
            if timeout is not None:
                self.timeout = float(timeout)
            try:
                self._handshake()
            finally:
                self.timeout = old_timeout
            self._count("reconnects")
            self._emit_event({"type": "RECONNECTED", "port": self.port})
            return self.info


    # ---- send path --------------------------------------------------------------------

    def _alloc_seq(self):
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFFFF
        return seq

    def _write(self, name, seq, fields):
        """Encode and write one frame (caller holds _wlock)."""
        frame = wire.encode(name, seq, **fields)
        t = self._transport
        try:
            t.write(frame)
        except LinkLost as e:
            self._on_link_lost(e)
            raise
        except Exception as e:
            lost = LinkLost("write to %r failed: %s" % (self.port, e))
            self._on_link_lost(lost)
            raise lost from e
        counts = self._counts
        counts["frames_tx"] += 1
        counts["bytes_tx"] += len(frame)
        if self._command_callbacks:
            wall = time.time_ns()
            for cb in list(self._command_callbacks):
                try:
                    cb(name, seq, fields, wall)
                except Exception:
                    self._callback_failed()

    def _ensure_usable(self):
        if self._closed:
            raise ConnectionFailed("client for %r is closed" % self.port)
        if self._link_error is not None:
            raise LinkLost("link lost on %r: %s; call reconnect()" % (self.port,
                                                                     self._link_error))

    def _raise_pending_rejection(self):
        with self._lock:
            if not self._rejections:
                return
            err = self._rejections.popleft()
            self._rejections.clear()
        raise err

    def _request(self, name, fields, expect=("ACK",), timeout=None, check_rejections=True):
        self._ensure_usable()
        if check_rejections:
            self._raise_pending_rejection()
        if timeout is None:
            timeout = self.timeout
        p = _Pending(name, expect)
        with self._wlock:
            seq = self._alloc_seq()
            p.seq = seq
            with self._lock:
                self._pending[seq] = p
            try:
                self._write(name, seq, fields)
            except BaseException:
                with self._lock:
                    self._pending.pop(seq, None)
                raise
            p.sent_at = time.monotonic()
        self._wait_for_answer(p, self._pending, timeout, "no answer to %s" % name)
        return p.reply

    def _wait_for_answer(self, p, waiting, timeout, what):
        """Wait for ``p`` to be answered (it is registered in ``waiting`` under its seq);
        raise its error, or Timeout naming ``what`` after ``timeout`` seconds."""
        if not self._await(p.event, timeout):
            with self._lock:
                waiting.pop(p.seq, None)
            self._count("timeouts")
            raise Timeout(self._silence("%s (seq %d) from %r within %.3g s" % (
                what, p.seq, self.port, timeout), timeout), request=p.name, timeout_s=timeout)
        if p.error is not None:
            raise p.error

    def arm(self, timeout=None):
        """Allow control modes; waits for ACK. CommandRejected if refused (e.g. e-stop).

        ARM needs a session: the firmware ends it on DISARM, on its watchdog, when the link
        is silent longer than the watchdog and when the port is closed. A refusal for
        that ("no session ...") makes the client redo the HELLO handshake and send ARM
        once more (``stats["session_renewals"]`` counts it), so a script can disarm, wait
        and arm again.

        Motion commands the firmware refused as "not armed" before this ARM took effect
        (streamed while disarmed, or still in flight when the watchdog tripped) are
        answered by the ARM itself: arm() drops those refusals instead of raising them
        (``stats["stale_rejections"]`` counts them). Any other pending refusal is raised."""
        self._drop_not_armed_rejections()
        try:
            self._request("ARM", {}, timeout=timeout)
        except CommandRejected as e:
            if e.code != schema.ERR_WRONG_STATE or not (e.detail or "").startswith(
                    "no session"):
                raise
            with self._conn_lock:
                self._ensure_usable()
                self._handshake()
            self._count("session_renewals")
            self._drop_not_armed_rejections()
            self._request("ARM", {}, timeout=timeout)
        # the firmware answers in order: a NACK that arrived before this ACK was for a
        # frame sent before the ARM
        self._drop_not_armed_rejections()

    def _drop_not_armed_rejections(self):
        with self._lock:
            stale = [e for e in self._rejections if e.code == schema.ERR_WRONG_STATE
                     and e.request in schema.COMMANDS and e.detail == "not armed"]
            for e in stale:
                self._rejections.remove(e)
            self._counts["stale_rejections"] += len(stale)

    def disarm(self, timeout=None):
        """Leave control: the firmware damps the joints, then goes IDLE. Waits for ACK."""
        self._request("DISARM", {}, timeout=timeout, check_rejections=False)

    def estop(self, timeout=None):
        """Zero current from the firmware's next tick, latched until ``clear_estop()`` and
        ``arm()``. Sent before anything else queued; waits for ACK."""
        self._request("ESTOP", {}, timeout=timeout, check_rejections=False)

    def clear_estop(self, timeout=None):
        """Release the e-stop latch (the robot stays disarmed until ``arm()``)."""
        self._request("CLEAR_ESTOP", {}, timeout=timeout)

    def ping(self, timeout=None):
        """Round trip time in seconds of a PING/PONG exchange."""
        nonce = random.getrandbits(32)
        t0 = time.perf_counter()
        reply = self._request("PING", {"nonce": nonce}, expect=("PONG",), timeout=timeout)
        rtt = time.perf_counter() - t0
        if reply.nonce != nonce:
            raise ConnectionFailed("PONG nonce 0x%08X does not match PING nonce 0x%08X"
                                   % (reply.nonce, nonce))
        return rtt

    def get_config(self, timeout=None):
        """The configuration in force on the firmware, as a ``Config``."""
        reply = self._request("GET_CONFIG", {}, expect=("CONFIG",), timeout=timeout)
        return Config.from_fields(reply.as_dict())

    def set_config(self, config=None, persist=False, timeout=None, **fields):
        """Replace the firmware configuration; waits for ACK (NACK -> CommandRejected, the
        old configuration stays). Give a ``Config``, or field keywords applied to the
        current one (read with ``get_config``), or both. ``persist`` also saves it on the
        board (True/False; anything else raises ``InvalidCommand``). Returns the ``Config``
        sent."""
        persist_flag(persist)
        if config is None:
            if not fields:
                raise InvalidCommand("set_config needs a Config or field keywords",
                                     field="config", value=None)
            config = self.get_config(timeout=timeout)
        elif isinstance(config, dict):
            config = Config(**config)
        elif not isinstance(config, Config):
            raise InvalidCommand("set_config: config = %r is not a Config" % (config,),
                                 field="config", value=config)
        if fields:
            config = config.replace(**fields)
        name, wire_fields = config.to_wire(persist=persist)
        self._request(name, wire_fields, expect=("ACK", "CONFIG"), timeout=timeout)
        return config

    def send(self, command, wait=False, timeout=None):
        """Send a motion command (``TorqueCommand``, ``JointPDCommand`` or
        ``CartesianImpedanceCommand``); returns its sequence number.

        Fire-and-forget by default: a NACK is raised as ``CommandRejected`` by the next
        call and stored in ``last_rejection``. With ``wait=True`` blocks until TELEMETRY
        shows the firmware accepted it (``last_cmd_seq``) or raises ``CommandRejected`` /
        ``Timeout``. Keep sending faster than the firmware watchdog (50 ms by default).
        """
        if not isinstance(command, COMMAND_TYPES):
            raise InvalidCommand("send() takes a TorqueCommand, JointPDCommand or "
                                 "CartesianImpedanceCommand, got %r" % (command,),
                                 field="command", value=command)
        self._ensure_usable()
        self._raise_pending_rejection()
        name, fields = command.to_wire()
        p = None
        with self._wlock:
            seq = self._alloc_seq()
            if wait:
                p = _Pending(name, ("TELEMETRY",))
                p.seq = seq
                with self._lock:
                    latest = self._latest
                    p.behind = latest is None or seq_distance(latest.last_cmd_seq, seq) < 0
                    self._cmd_waiters[seq] = p
            try:
                self._write(name, seq, fields)
            except BaseException:
                if p is not None:
                    with self._lock:
                        self._cmd_waiters.pop(seq, None)
                raise
        if p is None:
            return seq
        if timeout is None:
            timeout = self.timeout
        self._wait_for_answer(p, self._cmd_waiters, timeout,
                              "no TELEMETRY confirming %s" % name)
        return seq


connect = Pupper.connect
