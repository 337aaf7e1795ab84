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
"""
import atexit
import os
import random
import signal
import sys
import threading
import time
import traceback
import warnings
import weakref
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from protocol import schema, wire
from host_sdk import transport as _transport
from host_sdk.commands import COMMAND_TYPES, Config, persist_flag
from host_sdk.errors import (CommandRejected, ConnectionFailed, ConnectTimeout, InvalidCommand,
                             LinkLost, PupperError, Timeout, VersionMismatch, VersionWarning)

DEFAULT_TIMEOUT_S = 1.0
CLOSE_DISARM_TIMEOUT_S = 0.5
SIGNAL_DISARM_TIMEOUT_S = 0.3
DEFAULT_STREAM_MAXSIZE = 100_000


class Mode(IntEnum):
    """Control mode reported in TELEMETRY.mode (``Mode(3).name == "JOINT_PD"``)."""

    IDLE = schema.MODE_IDLE
    DAMPING = schema.MODE_DAMPING
    TORQUE = schema.MODE_TORQUE
    JOINT_PD = schema.MODE_JOINT_PD
    CARTESIAN_IMPEDANCE = schema.MODE_CARTESIAN_IMPEDANCE


_MODE_BY_VALUE = {m.value: m for m in Mode}
_STATE_BITS = schema.STATUS_ARMED | schema.STATUS_ESTOP
_LINK_FIELDS = ("rx_frames", "rx_crc_errors", "rx_malformed", "rx_oversize", "rx_unknown",
                "rx_rejected", "rx_seq_gaps")
_ID = {m.name: m.id for m in schema.MESSAGES}
_NAME_BY_ID = {m.id: m.name for m in schema.MESSAGES}
_ACKED = frozenset(schema.ACKED)
_COMMANDS = frozenset(schema.COMMANDS)


def status_names(status):
    """Names of the bits set in a TELEMETRY.status word, in STATUS_BITS order."""
    return [name for name, bit in schema.STATUS_BITS if status & bit]


def fault_names(status):
    """Names of the fault bits set (every bit except the ARMED/ESTOP state bits)."""
    return [name for name, bit in schema.STATUS_BITS if status & bit and not bit & _STATE_BITS]


def describe_silence(what, stats, frame_age_s, bytes_age_s, waiting_for="telemetry",
                     waited_s=None):
    """``what`` (e.g. "no telemetry for 1 s on '/dev/pts/0'") followed by what the link
    showed (age of the last frame and of the last byte, frames, CRC errors, sequence gaps)
    and what that means, for a Timeout. ``stats`` is ``Pupper.stats``; ages in seconds or
    None (never). ``waiting_for`` "telemetry" or "answer" (a request that got no reply
    within ``waited_s`` seconds, while frames may still have come)."""
    frames = stats.get("frames", 0)
    crc = stats.get("crc_errors", 0)
    gaps = stats.get("telemetry_dropped", 0)
    nbytes = stats.get("bytes_rx", 0)
    seen = "%d frames (%d telemetry), %d CRC errors, %d sequence gaps, %d bytes received" % (
        frames, stats.get("telemetry_frames", 0), crc, gaps, nbytes)
    if frame_age_s is None:
        last = "no frame received yet"
    else:
        last = "last frame %.2f s ago" % frame_age_s
    if bytes_age_s is not None and (frame_age_s is None or bytes_age_s + 0.05 < frame_age_s):
        last += ", last byte %.2f s ago" % bytes_age_s
        meaning = ("bytes arrive but do not decode into frames: a corrupting link, another "
                   "program or baud rate on the port, or a firmware of another protocol "
                   "version (check `pupper info`)")
    elif nbytes == 0:
        meaning = ("nothing has arrived on this port: is the firmware (or `pupper sim serve`) "
                   "running, and is this its port?")
    elif (waiting_for == "answer" and frame_age_s is not None and waited_s is not None
          and frame_age_s < waited_s):
        meaning = ("the firmware is sending but did not answer this request: it was lost "
                   "(see its rx counters in TELEMETRY.link) or the firmware is busy")
    else:
        meaning = ("the firmware or emulator stopped sending: is it still running, or is "
                   "its machine overloaded? (an overloaded emulator reports the ticks it "
                   "missed)")
    return "%s (%s; link since connect: %s): %s" % (what, last, seen, meaning)


def _seq_distance(a, b):
    """(a - b) modulo 2^16, as a signed value in -32768..32767."""
    d = (a - b) & 0xFFFF
    return d - 0x10000 if d >= 0x8000 else d


class Telemetry:
    """One TELEMETRY frame, typed.

    ``mode`` (``Mode``), ``seq`` (frame sequence number), ``tick`` (firmware tick),
    ``timestamp_us`` (firmware clock), ``status`` (bit word), ``faults`` (fault bit names),
    ``armed``, ``estop``, ``last_cmd_seq``; per joint numpy arrays ``q`` (rad), ``dq``
    (rad/s), ``current`` (A, joint side: direction sign applied), ``tau`` (Nm, commanded after safety); ``quat``
    (w, x, y, z), ``gyro`` (rad/s), ``accel`` (m/s^2); ``link`` (the firmware's rx_*
    counters), ``tick_us_max``; ``feedback`` (protocol 1.1, zeros from an older firmware:
    ``turn_ambiguous``, per CAN bus ``can_fb_received`` and ``can_fb_missing``); host side: ``rx_time`` (time.monotonic() at receipt),
    ``rx_wall_ns`` (time.time_ns()), ``age_s`` (seconds since receipt), ``dropped`` (frames
    missing, by sequence number, just before this one) and ``nonfinite`` (a NaN field's
    name, or None).
    """

    __slots__ = ("seq", "tick", "timestamp_us", "mode", "status", "last_cmd_seq", "q", "dq",
                 "current", "tau", "quat", "gyro", "accel", "link", "tick_us_max", "feedback",
                 "rx_time", "rx_wall_ns", "dropped", "nonfinite")

    def __init__(self, msg, rx_time, rx_wall_ns, dropped=0):
        self.seq = msg.seq
        self.tick = msg.tick
        self.timestamp_us = msg.timestamp_us
        self.mode = _MODE_BY_VALUE.get(msg.mode, msg.mode)
        self.status = msg.status
        self.last_cmd_seq = msg.last_cmd_seq
        self.q = _ro(msg.q)
        self.dq = _ro(msg.dq)
        self.current = _ro(msg.current)
        self.tau = _ro(msg.tau)
        self.quat = _ro(msg.quat)
        self.gyro = _ro(msg.gyro)
        self.accel = _ro(msg.accel)
        self.link = {k: getattr(msg, k) for k in _LINK_FIELDS}
        self.tick_us_max = msg.tick_us_max
        self.feedback = {"turn_ambiguous": msg.turn_ambiguous,
                         "can_fb_received": tuple(msg.can_fb_received),
                         "can_fb_missing": tuple(msg.can_fb_missing)}
        self.rx_time = rx_time
        self.rx_wall_ns = rx_wall_ns
        self.dropped = dropped
        self.nonfinite = msg.nonfinite

    @property
    def age_s(self):
        """Seconds since this frame was received (stale data must not look fresh)."""
        return time.monotonic() - self.rx_time

    @property
    def faults(self):
        return fault_names(self.status)

    @property
    def status_names(self):
        return status_names(self.status)

    @property
    def armed(self):
        return bool(self.status & schema.STATUS_ARMED)

    @property
    def estop(self):
        return bool(self.status & schema.STATUS_ESTOP)

    @property
    def mode_name(self):
        return self.mode.name if isinstance(self.mode, Mode) else "MODE_%d" % self.mode

    def as_dict(self):
        """JSON-friendly dict (lists, ints, floats, names) used by the logger."""
        d = {"seq": self.seq, "tick": self.tick, "timestamp_us": self.timestamp_us,
             "mode": int(self.mode), "mode_name": self.mode_name, "status": self.status,
             "faults": self.faults, "last_cmd_seq": self.last_cmd_seq,
             "q": self.q.tolist(), "dq": self.dq.tolist(), "current": self.current.tolist(),
             "tau": self.tau.tolist(), "quat": self.quat.tolist(), "gyro": self.gyro.tolist(),
             "accel": self.accel.tolist(), "tick_us_max": self.tick_us_max,
             "dropped": self.dropped, "rx_wall_ns": self.rx_wall_ns}
        d.update(self.link)
        return d

    def __repr__(self):
        return "<Telemetry seq=%d tick=%d mode=%s faults=%s age=%.3fs>" % (
            self.seq, self.tick, self.mode_name, self.faults, self.age_s)


def _ro(values):
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class PupperInfo:
    """What HELLO_ACK said, plus the host's side for comparison."""

    port: str
    firmware_version: str
    board: str
    protocol_major: int
    protocol_minor: int
    schema_hash: int
    joint_count: int
    session_id: int
    host_protocol_major: int = schema.PROTOCOL_MAJOR
    host_protocol_minor: int = schema.PROTOCOL_MINOR
    host_schema_hash: int = 0
    compatible: bool = True
    warning: str = ""

    @property
    def protocol_version(self):
        return "%d.%d" % (self.protocol_major, self.protocol_minor)

    @property
    def host_protocol_version(self):
        return "%d.%d" % (self.host_protocol_major, self.host_protocol_minor)

    def __str__(self):
        return ("firmware %s on %s, protocol %s (schema 0x%08X), %d joints; host protocol %s "
                "(schema 0x%08X)%s" % (
                    self.firmware_version, self.board, self.protocol_version, self.schema_hash,
                    self.joint_count, self.host_protocol_version, self.host_schema_hash,
                    "; " + self.warning if self.warning else ""))


def check_peer(host_major, host_minor, host_hash, fw_major, fw_minor, fw_hash):
    """Compatibility of two protocol ends: returns ``(level, message)``, level one of
    ``"ok"``, ``"warn"`` (different minor: interoperable), ``"error"`` (different major,
    or same version but different schema). The rule is ``protocol.compat.check_peer``'s
    (the firmware applies the same one); the message names both versions and hashes."""
    both = ("host protocol %d.%d (schema 0x%08X), firmware protocol %d.%d (schema 0x%08X)"
            % (host_major, host_minor, host_hash, fw_major, fw_minor, fw_hash))
    try:
        from protocol import compat
    except ImportError:  # an older protocol package: the same rule, locally
        compat = None
    if compat is not None:
        code, reason = compat.check_peer(fw_major, fw_minor, fw_hash, host_major, host_minor,
                                         host_hash)
        failed = code != schema.ERR_OK
    else:
        failed = host_major != fw_major or (host_minor == fw_minor and host_hash != fw_hash)
        reason = ""
    if failed:
        if host_major != fw_major:
            kind = "incompatible protocol major version"
        else:
            kind = "same protocol version but different schemas (built from different tables)"
        return "error", "%s: %s%s" % (kind, both, ("; " + reason) if reason else "")
    if host_minor != fw_minor:
        return "warn", ("protocol minor versions differ (compatible; fields added by the "
                        "newer side are ignored by the older one): " + both)
    return "ok", both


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


class TelemetryStream:
    """Iterator over every TELEMETRY frame received after it was created.

    Ends after ``max_frames`` frames or ``seconds`` seconds, or when the client closes;
    raises ``Timeout`` if no frame arrives within ``timeout`` seconds and ``LinkLost`` if the
    link dies. ``dropped`` counts frames missing by sequence number; ``overflow`` frames this
    consumer lost because it fell ``maxsize`` frames behind. Use as a context manager (or
    call ``close()``) to unsubscribe early.
    """

    def __init__(self, client, max_frames=None, seconds=None, timeout=None,
                 maxsize=DEFAULT_STREAM_MAXSIZE):
        self._client = client
        self._buf = deque()
        self._cond = threading.Condition()
        self._maxsize = maxsize
        self._remaining = max_frames
        self._clock = client._clock
        self._end = None if seconds is None else self._clock.now_s() + seconds
        self._timeout = client.timeout if timeout is None else timeout
        self._closed = False
        self.frames = 0
        self.dropped = 0
        self.overflow = 0

    def _push(self, frame):
        with self._cond:
            if len(self._buf) >= self._maxsize:
                self.overflow += 1
                self._client._count("stream_overflow")
                return
            self._buf.append(frame)
            self._cond.notify()

    def _wake(self):
        with self._cond:
            self._cond.notify_all()

    def __iter__(self):
        return self

    def __next__(self):
        if self._closed or (self._remaining is not None and self._remaining <= 0):
            self.close()
            raise StopIteration
        with self._cond:
            while not self._buf:
                now = self._clock.now_s()
                if self._end is not None and now >= self._end:
                    break
                client = self._client
                if client._closed:
                    break
                if client._link_error is not None:
                    raise LinkLost("%s; call reconnect()" % client._link_error)
                wait = self._timeout
                if self._end is not None:
                    wait = min(wait, self._end - now)
                arrived = (self._read_until_frame(wait) if client._lockstep
                           else self._cond.wait(wait))
                if not arrived and not self._buf:
                    if self._end is not None and self._clock.now_s() >= self._end:
                        break
                    if not client._closed and client._link_error is None:
                        raise Timeout(client._silence("no telemetry for %.3g s on %r" % (
                            self._timeout, client.port)), request="TELEMETRY",
                            timeout_s=self._timeout)
            if not self._buf:
                self.close()
                raise StopIteration
            frame = self._buf.popleft()
        self.frames += 1
        self.dropped += frame.dropped
        if self._remaining is not None:
            self._remaining -= 1
        return frame

    def _read_until_frame(self, seconds):
        """Lockstep transport: read (advancing the emulator) until a frame is here or
        ``seconds`` of its clock have passed; whether one is."""
        client = self._client
        end = self._clock.now_s() + seconds
        while not self._buf and self._clock.now_s() < end:
            if not (client._reading and client._receive_once()):
                break
        return bool(self._buf)

    def close(self):
        if not self._closed:
            self._closed = True
            self._client._unsubscribe(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---- process-wide exit safety ---------------------------------------------------------

_LIVE = weakref.WeakSet()
_HOOK_LOCK = threading.Lock()
_ATEXIT_INSTALLED = False
_PREVIOUS_HANDLERS = {}


def _close_all_at_exit():
    for client in list(_LIVE):
        try:
            client.close()
        except Exception:
            pass


def _disarm_all(timeout_s):
    for client in list(_LIVE):
        try:
            client._safe_disarm(timeout_s)
        except Exception:
            pass


def _signal_handler(signum, frame):
    _disarm_all(SIGNAL_DISARM_TIMEOUT_S)
    prev = _PREVIOUS_HANDLERS.get(signum)
    if callable(prev):
        prev(signum, frame)
    elif prev == signal.SIG_IGN:
        return
    else:  # SIG_DFL (or None: set from C): do what the default would have done
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


def _install_exit_hooks(handle_signals):
    global _ATEXIT_INSTALLED
    with _HOOK_LOCK:
        if not _ATEXIT_INSTALLED:
            atexit.register(_close_all_at_exit)
            _ATEXIT_INSTALLED = True
        if not handle_signals or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                current = signal.getsignal(sig)
            except (ValueError, OSError):
                continue
            if current is _signal_handler:
                continue
            try:
                signal.signal(sig, _signal_handler)
            except (ValueError, OSError):
                continue
            _PREVIOUS_HANDLERS[sig] = current


# ---- the client -----------------------------------------------------------------------

class Pupper:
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
            _LIVE.add(self)      # be stepped from inside a signal handler
            _install_exit_hooks(handle_signals)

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
            _LIVE.discard(self)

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
        host_hash = schema.schema_hash()
        level, message = check_peer(schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR, host_hash,
                                    ack.proto_major, ack.proto_minor, ack.schema_hash)
        if ack.result != schema.ERR_OK and level == "ok":
            level = "error"
            message = "firmware refused the session (%s): %s" % (
                _code_name(ack.result), message)
        if ack.joint_count != schema.NUM_JOINTS and level != "error":
            level, message = "error", "firmware reports %d joints, the host expects %d" % (
                ack.joint_count, schema.NUM_JOINTS)
        info = PupperInfo(port=self.port, firmware_version=ack.firmware_version,
                          board=ack.board, protocol_major=ack.proto_major,
                          protocol_minor=ack.proto_minor, schema_hash=ack.schema_hash,
                          joint_count=ack.joint_count, session_id=ack.session_id,
                          host_schema_hash=host_hash, compatible=(level != "error"),
                          warning="" if level == "ok" else message)
        self._emit_event({"type": "HELLO_ACK", "firmware_version": info.firmware_version,
                          "board": info.board, "protocol": info.protocol_version,
                          "schema_hash": info.schema_hash, "result": ack.result,
                          "compatible": info.compatible, "warning": info.warning})
        if level == "error" and self.check_version:
            if ack.result not in (schema.ERR_OK, schema.ERR_VERSION_MISMATCH) and \
                    ack.proto_major == schema.PROTOCOL_MAJOR and \
                    ack.schema_hash == host_hash:
                raise ConnectionFailed("firmware %s refused the session on %r: %s" % (
                    info.firmware_version, self.port, _code_name(ack.result)))
            raise VersionMismatch(
                "cannot talk to firmware %s on %r: %s" % (info.firmware_version, self.port,
                                                          message),
                host_version=(schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR),
                firmware_version=(ack.proto_major, ack.proto_minor), host_hash=host_hash,
                firmware_hash=ack.schema_hash, firmware_release=info.firmware_version)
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

    def _read_loop(self, t, gen):
        while gen == self._gen and self._receive_once(t, gen):
            pass

    def _receive_once(self, t=None, gen=None):
        """Read the transport once and dispatch what it brought; False once the link is
        lost. The reader thread's loop, and on a lockstep transport the waiting caller's
        step (each read there advances the emulator when nothing is waiting)."""
        if t is None:
            t, gen = self._transport, self._gen
        try:
            data = t.read(65536)
        except Exception as e:  # LinkLost, or anything a backend throws
            if gen == self._gen:
                self._on_link_lost(e)
            return False
        if not data or gen != self._gen:
            return True
        now = time.monotonic()
        self._rx_bytes_at = now
        msgs = self._decoder.feed(data)
        if not msgs:
            return True
        self._rx_frame_at = now
        wall = time.time_ns()
        for m in msgs:
            try:
                self._dispatch(m, now, wall)
            except Exception:  # never let one frame kill the reader
                self._count("callback_errors")
                traceback.print_exc()
        return True

    def _await(self, event, timeout):
        """``event.wait(timeout)``; on a lockstep transport, read (advancing the emulator)
        until the event is set or ``timeout`` seconds of its clock have passed."""
        if not self._lockstep:
            return event.wait(timeout)
        end = self._clock.now_s() + timeout
        while not event.is_set():
            if self._clock.now_s() >= end or not (self._reading and self._receive_once()):
                return event.is_set()
        return True

    def _wait_for_frames(self, seconds):
        """Let frames arrive for up to ``seconds`` (caller holds ``_lock``): a wait on the
        condition the reader thread notifies, or on a lockstep transport one read."""
        if self._lockstep:
            if self._reading:
                self._receive_once()
        else:
            self._cond.wait(seconds)

    def _take_waiting(self):
        """On a lockstep transport: dispatch the bytes already waiting (what the emulator
        sent while its clock slept), without advancing it."""
        if self._lockstep:
            while self._reading and self._transport.in_waiting and self._receive_once():
                pass

    @property
    def transport(self):
        """The open ``Transport`` (e.g. the ``sim`` transport's ``emulator``)."""
        return self._transport

    def _on_link_lost(self, error):
        with self._lock:
            self._link_error = error
            self._cond.notify_all()
        self._fail_all(LinkLost("link lost on %r: %s; call reconnect()" % (self.port, error)))
        for s in list(self._streams):
            s._wake()
        self._emit_event({"type": "LINK_LOST", "port": self.port, "error": str(error)})

    def _fail_all(self, error):
        with self._lock:
            pend = list(self._pending.values()) + list(self._cmd_waiters.values())
            self._pending.clear()
            self._cmd_waiters.clear()
            if self._hello is not None:
                pend.append(self._hello)
        for p in pend:
            p.fail(error)

    # ---- receive path -----------------------------------------------------------------

    def _dispatch(self, m, now, wall):
        gap = 0
        last = self._rx_last_seq
        if last is not None:
            d = _seq_distance(m.seq, last)
            if d > 1:
                gap = d - 1
            elif d <= 0:
                self._counts["seq_resets"] += 1
        self._rx_last_seq = m.seq
        name = m.name
        if name == "TELEMETRY":
            self._on_telemetry(m, now, wall, gap)
            return
        if gap:
            self._counts["telemetry_dropped"] += gap
        if name == "ACK":
            self._counts["acks"] += 1
            self._resolve(m.ack_seq, "ACK", m)
        elif name == "NACK":
            self._on_nack(m, wall)
        elif name in ("PONG", "CONFIG"):
            if name == "CONFIG":
                self._config = m
            self._resolve(m.ack_seq, name, m)
        elif name == "HELLO_ACK":
            with self._lock:
                hello = self._hello
            if hello is not None and m.session_id == self.session_id:
                hello.resolve(m)
        elif name == "FAULT":
            self._counts["faults"] += 1
            fname = (schema.STATUS_BITS[m.code][0] if 0 <= m.code < len(schema.STATUS_BITS)
                     else "CODE_%d" % m.code)
            ev = {"type": "FAULT", "fault": fname, "code": m.code, "joint": m.joint,
                  "value": m.value, "tick": m.tick, "rx_wall_ns": wall}
            self._faults.append(ev)
            self._emit_event(ev)

    def _resolve(self, ack_seq, kind, m):
        with self._lock:
            p = self._pending.get(ack_seq)
            if p is None or kind not in p.expect:
                self._counts["unsolicited"] += 1
                return
            del self._pending[ack_seq]
        p.resolve(m)

    def _on_nack(self, m, wall):
        self._counts["nacks"] += 1
        req = _NAME_BY_ID.get(m.msg_id, "message 0x%02X" % m.msg_id)
        code_name = _code_name(m.code)
        err = CommandRejected("%s (seq %d) rejected by the firmware: %s%s" % (
            req, m.ack_seq, code_name, (": " + m.detail) if m.detail else ""),
            code=m.code, code_name=code_name, detail=m.detail, seq=m.ack_seq, request=req)
        self._emit_event({"type": "NACK", "request": req, "seq": m.ack_seq, "code": m.code,
                          "code_name": code_name, "detail": m.detail, "rx_wall_ns": wall})
        with self._lock:
            p = self._pending.pop(m.ack_seq, None)
            if p is None:
                p = self._cmd_waiters.pop(m.ack_seq, None)
            if p is None:
                self.last_rejection = err
                self._rejections.append(err)
        if p is not None:
            with self._lock:
                self.last_rejection = err
            p.fail(err)

    def _on_telemetry(self, m, now, wall, gap):
        frame = Telemetry(m, now, wall, gap)
        counts = self._counts
        counts["telemetry_frames"] += 1
        if gap:
            counts["telemetry_dropped"] += gap
        with self._lock:
            self._latest = frame
            self._frames_seen += 1
            if self._cmd_waiters:
                done = []
                for seq, p in self._cmd_waiters.items():
                    d = _seq_distance(m.last_cmd_seq, seq)
                    if d == 0 or (d > 0 and p.behind):
                        done.append(seq)
                    elif d < 0:
                        p.behind = True
                for seq in done:
                    self._cmd_waiters.pop(seq).resolve(frame)
            self._cond.notify_all()
            streams = list(self._streams)
            callbacks = list(self._callbacks)
        for s in streams:
            s._push(frame)
        for cb in callbacks:
            try:
                cb(frame)
            except Exception:
                self._callback_failed()

    def _callback_failed(self):
        self._count("callback_errors")
        if not self._callback_error_reported:
            self._callback_error_reported = True
            sys.stderr.write("pupper: exception in a callback (reported once):\n")
            traceback.print_exc()

    def _emit_event(self, event):
        event.setdefault("rx_wall_ns", time.time_ns())
        for cb in list(self._event_callbacks):
            try:
                cb(event)
            except Exception:
                self._callback_failed()

    def _count(self, key, n=1):
        with self._lock:
            self._counts[key] += n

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
        if not self._await(p.event, timeout):
            with self._lock:
                self._pending.pop(seq, None)
            self._count("timeouts")
            raise Timeout(self._silence("no answer to %s (seq %d) from %r within %.3g s" % (
                name, seq, self.port, timeout), timeout), request=name, timeout_s=timeout)
        if p.error is not None:
            raise p.error
        return p.reply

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
                    p.behind = latest is None or _seq_distance(latest.last_cmd_seq, seq) < 0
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
        if not self._await(p.event, timeout):
            with self._lock:
                self._cmd_waiters.pop(seq, None)
            self._count("timeouts")
            raise Timeout(self._silence(
                "no TELEMETRY confirming %s (seq %d) from %r within %.3g s" % (
                    name, seq, self.port, timeout), timeout), request=name, timeout_s=timeout)
        if p.error is not None:
            raise p.error
        return seq

    # ---- telemetry --------------------------------------------------------------------

    def telemetry(self, wait=False, timeout=None):
        """The latest TELEMETRY frame as a ``Telemetry`` (check ``age_s``). Waits up to
        ``timeout`` seconds for the first frame, or for a newer one with ``wait=True``."""
        if timeout is None:
            timeout = self.timeout
        with self._lock:
            seen = self._frames_seen
            self._take_waiting()
            if self._latest is not None and not wait:
                return self._latest
            clock = self._clock
            end = clock.now_s() + timeout
            while self._latest is None or (wait and self._frames_seen == seen):
                self._ensure_usable()
                left = end - clock.now_s()
                if left <= 0:
                    raise Timeout(self._silence("no telemetry from %r within %.3g s" % (
                        self.port, timeout)), request="TELEMETRY", timeout_s=timeout)
                self._wait_for_frames(left)
            return self._latest

    def wait_for(self, predicate, timeout=None):
        """Wait for a TELEMETRY frame for which ``predicate(frame)`` is true; returns it."""
        if timeout is None:
            timeout = self.timeout
        end = self._clock.now_s() + timeout
        with self.stream(timeout=timeout) as s:
            latest = self._latest
            if latest is not None and predicate(latest):
                return latest
            for frame in s:
                if predicate(frame):
                    return frame
                if self._clock.now_s() >= end:
                    break
        raise Timeout(self._silence("no telemetry frame satisfying the condition within "
                                    "%.3g s" % timeout), request="TELEMETRY",
                      timeout_s=timeout)

    def _silence(self, what, answer_timeout_s=None):
        """The text of a Timeout: ``what`` plus what the link showed and what it means
        (``describe_silence``); ``answer_timeout_s``: a request waited that long for its
        reply (None: telemetry was waited for)."""
        now = time.monotonic()
        frame_at, bytes_at = self._rx_frame_at, self._rx_bytes_at
        return describe_silence(what, self.stats,
                                None if frame_at is None else now - frame_at,
                                None if bytes_at is None else now - bytes_at,
                                "telemetry" if answer_timeout_s is None else "answer",
                                answer_timeout_s)

    def stream(self, max_frames=None, seconds=None, timeout=None,
               maxsize=DEFAULT_STREAM_MAXSIZE):
        """A ``TelemetryStream`` of every frame from now on (see its docstring)."""
        s = TelemetryStream(self, max_frames=max_frames, seconds=seconds, timeout=timeout,
                            maxsize=maxsize)
        with self._lock:
            self._streams.append(s)
        return s

    def _unsubscribe(self, s):
        with self._lock:
            if s in self._streams:
                self._streams.remove(s)

    def on_telemetry(self, callback):
        """Call ``callback(frame)`` for every TELEMETRY frame, from the reader thread (keep
        it short). Returns a function that removes the callback."""
        with self._lock:
            self._callbacks.append(callback)
        return lambda: self._remove(self._callbacks, callback)

    def on_event(self, callback):
        """Call ``callback(event_dict)`` for NACK, FAULT, HELLO_ACK, LINK_LOST and
        RECONNECTED events. Returns a remover."""
        with self._lock:
            self._event_callbacks.append(callback)
        return lambda: self._remove(self._event_callbacks, callback)

    def on_command(self, callback):
        """Call ``callback(name, seq, fields, wall_ns)`` for every frame this client sends
        (used by ``host_sdk.log.Recorder``). Returns a remover."""
        with self._lock:
            self._command_callbacks.append(callback)
        return lambda: self._remove(self._command_callbacks, callback)

    def _remove(self, lst, callback):
        with self._lock:
            if callback in lst:
                lst.remove(callback)

    @property
    def faults(self):
        """FAULT messages received (latest last), as event dicts."""
        return list(self._faults)

    @property
    def stats(self):
        """Link statistics: decoder counters (``frames``, ``crc_errors``, ``malformed``,
        ``oversize``, ``unknown``, ``nonfinite``, ``bytes_rx``), ``telemetry_frames``,
        ``telemetry_dropped`` (missing by sequence number), ``frames_tx``, ``bytes_tx``,
        ``acks``, ``nacks``, ``faults``, ``timeouts``, ``reconnects``, ``seq_resets``,
        ``stream_overflow``, ``callback_errors``, ``session_renewals`` (HELLOs redone by
        ``arm``), ``stale_rejections`` ("not armed" refusals dropped by ``arm``), and ``firmware`` (the firmware's own rx
        counters from the latest telemetry)."""
        d = dict(self._decoder.stats)
        d["bytes_rx"] = d.pop("bytes")
        d["decoder_dropped"] = self._decoder.dropped()
        with self._lock:
            d.update(self._counts)
            latest = self._latest
        d["firmware"] = dict(latest.link) if latest is not None else {}
        return d


def _code_name(code):
    return schema.ERROR_NAMES[code] if 0 <= code < len(schema.ERROR_NAMES) else "ERROR_%d" % code


connect = Pupper.connect
