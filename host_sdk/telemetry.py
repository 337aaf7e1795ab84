"""Telemetry as the SDK hands it out: the typed ``Telemetry`` frame, the ``Mode`` enum, status
and fault bit names, and ``TelemetryStream`` (every frame, in order, to one consumer)."""
import threading
import time
from collections import deque
from enum import IntEnum

import numpy as np

from protocol import schema
from host_sdk.errors import LinkLost, Timeout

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


def status_names(status):
    """Names of the bits set in a TELEMETRY.status word, in STATUS_BITS order."""
    return [name for name, bit in schema.STATUS_BITS if status & bit]


def fault_names(status):
    """Names of the fault bits set (every bit except the ARMED/ESTOP state bits)."""
    return [name for name, bit in schema.STATUS_BITS if status & bit and not bit & _STATE_BITS]


def seq_distance(a, b):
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
        self.q = _read_only_array(msg.q)
        self.dq = _read_only_array(msg.dq)
        self.current = _read_only_array(msg.current)
        self.tau = _read_only_array(msg.tau)
        self.quat = _read_only_array(msg.quat)
        self.gyro = _read_only_array(msg.gyro)
        self.accel = _read_only_array(msg.accel)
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


def _read_only_array(values):
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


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
