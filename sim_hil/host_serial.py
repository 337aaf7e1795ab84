"""The firmware's host link inside the emulator: a real pty, or a fast in-process queue.

Both links give the firmware the host byte-stream interface (``read() -> bytes or None``,
``write(data)``, non-blocking) as ``link.firmware``; the SDK side is either the pty's slave
path (open it with pyserial exactly like ``/dev/ttyACM0``) or, for the queue link, a
pyserial-compatible object ``link.host``.

Serial faults sit in the link, one ``SerialFaults`` per direction (``link.to_firmware``,
``link.to_host``): seeded byte corruption at a rate, and blocking the direction altogether
(the "host stopped sending" fault). Every corrupted byte and every hit frame is counted, so
a test can check the receiver's error counters against what was injected.
"""
import collections
import errno
import math
import os
import random
import threading
import time

from firmware_py.boards import _linux
from firmware_py.boards._whole_frames import WholeFrameWriter, frame_end
from sim_hil.errors import SimError

_FLAG = 0x7E
_ESC = 0x7D


class LinkError(SimError):
    """Root of the errors raised by the emulator's serial links."""


class SerialFaults:
    """Seeded corruption (and blocking) of one direction of a byte stream.

    ``rate`` is the probability that a byte is corrupted. ``mode``:

    - ``"frame"`` (default): only bytes inside a frame that are neither a flag (0x7E), an
      escape (0x7D) nor the byte after an escape are hit, and never turned into one. Frame
      boundaries survive, so each hit frame costs its receiver exactly one CRC error:
      ``frames_corrupted`` is what the receiver's ``crc_errors`` must count.
    - ``"raw"``: any byte, XORed with any non-zero value (flags can vanish or appear, so
      frames can merge or split; only ``bytes_corrupted`` is exact).

    ``blocked`` drops everything (counted in ``bytes_blocked``). Positions to corrupt are
    drawn from a geometric distribution, so the cost is per hit, not per byte, and the
    same seed and the same chunking give the same corruption.
    """

    MODES = ("frame", "raw")

    def __init__(self, rate=0.0, seed=0, mode="frame"):
        self._rng = random.Random(seed)
        self.bytes_seen = 0
        self.bytes_corrupted = 0
        self.frames_corrupted = 0
        self.bytes_blocked = 0
        self.blocked = False
        self._skip = 0
        self._after_escape = False
        self._segment_hit = False
        self.rate = 0.0
        self.mode = "frame"
        self.set(rate, mode)

    def set(self, rate, mode=None, seed=None):
        """Change the corruption ``rate`` (0..1) and optionally ``mode`` and ``seed``."""
        rate = float(rate)
        if not 0.0 <= rate <= 1.0 or rate != rate:
            raise LinkError("SerialFaults: rate must be in [0, 1], got %r" % (rate,))
        if mode is not None:
            if mode not in self.MODES:
                raise LinkError("SerialFaults: mode must be one of %s, got %r" % (
                    "/".join(self.MODES), mode))
            self.mode = mode
        if seed is not None:
            self._rng = random.Random(seed)
        self.rate = rate
        self._skip = self._draw_skip()
        # Frame mode starts corrupting only after the next flag, so a rate switched on
        # mid-frame (or mid escape pair) never breaks the one-hit-one-CRC-error rule.
        self._synced = False
        self._after_escape = False
        self._segment_hit = True

    def _draw_skip(self):
        """Number of eligible bytes to pass before the next corruption."""
        p = self.rate
        if p <= 0.0:
            return -1
        if p >= 1.0:
            return 0
        u = self._rng.random()
        return int(math.log(1.0 - u) / math.log(1.0 - p))

    def stats(self):
        """Counters as a dict."""
        return {"bytes_seen": self.bytes_seen, "bytes_corrupted": self.bytes_corrupted,
                "frames_corrupted": self.frames_corrupted, "bytes_blocked": self.bytes_blocked,
                "rate": self.rate, "mode": self.mode, "blocked": self.blocked}

    def apply(self, data):
        """Return ``data`` as it arrives at the far end (maybe corrupted, maybe b"")."""
        if self.blocked:
            self.bytes_blocked += len(data)
            return b""
        n = len(data)
        self.bytes_seen += n
        if self._skip < 0:
            return data
        if self.mode == "raw":
            return self._apply_raw(data)
        return self._apply_frame(data)

    def _apply_raw(self, data):
        n = len(data)
        pos = self._skip
        if pos >= n:
            self._skip -= n
            return data
        buf = bytearray(data)
        rng = self._rng
        while pos < n:
            buf[pos] ^= rng.randrange(1, 256)
            self.bytes_corrupted += 1
            pos += 1 + self._draw_skip()
        self._skip = pos - n
        return bytes(buf)

    def _apply_frame(self, data):
        buf = None
        rng = self._rng
        n = len(data)
        k = 0
        if not self._synced:
            k = data.find(b"\x7e")
            if k < 0:
                return data
            self._synced = True
        skip = self._skip
        while k < n:
            b = data[k]
            if b == _FLAG:
                self._segment_hit = False
                self._after_escape = False
            elif self._after_escape:
                self._after_escape = False
            elif b == _ESC:
                self._after_escape = True
            elif skip > 0:
                skip -= 1
            else:
                if buf is None:
                    buf = bytearray(data)
                while True:
                    v = b ^ rng.randrange(1, 256)
                    if v != _FLAG and v != _ESC:
                        break
                buf[k] = v
                self.bytes_corrupted += 1
                if not self._segment_hit:
                    self._segment_hit = True
                    self.frames_corrupted += 1
                skip = self._draw_skip()
            k += 1
        self._skip = skip
        return data if buf is None else bytes(buf)


class _Counters:
    """Byte and frame counters of one link. Firmware output the host side has no room for
    is dropped a whole frame at a time (``frames_to_host_dropped``, and its bytes in
    ``bytes_to_host_dropped``), as a USB CDC device does: the host sees sequence gaps,
    never a cut frame."""

    def __init__(self):
        self.bytes_to_firmware = 0
        self.bytes_to_host = 0
        self.bytes_to_host_dropped = 0
        self.frames_to_host_dropped = 0

    def as_dict(self):
        return {"bytes_to_firmware": self.bytes_to_firmware,
                "bytes_to_host": self.bytes_to_host,
                "bytes_to_host_dropped": self.bytes_to_host_dropped,
                "frames_to_host_dropped": self.frames_to_host_dropped}


class Link:
    """Common part of both links: the two ``SerialFaults`` and counters."""

    kind = "link"

    def __init__(self, seed=0):
        self.to_firmware = SerialFaults(seed=seed * 2 + 1)
        self.to_host = SerialFaults(seed=seed * 2 + 2)
        self.counters = _Counters()

    def stats(self):
        """Counters of both directions and their fault injectors, as a dict."""
        d = self.counters.as_dict()
        d["kind"] = self.kind
        d["to_firmware_faults"] = self.to_firmware.stats()
        d["to_host_faults"] = self.to_host.stats()
        return d


class _FirmwareSide:
    """The firmware's host byte-stream interface on a link (non-blocking): ``read`` and
    ``write`` go to the link's ``_fw_read`` / ``_fw_write`` (pty master or queue)."""

    def __init__(self, link):
        self._link = link
        # the link's own bound methods: one Python call less per read/write in the tick
        self.read = link._fw_read
        self.write = link._fw_write


class PtyLink(Link):
    """A real pseudo-terminal: the firmware owns the master, the SDK opens ``path``.

    The slave is set raw and chmod 0600 (the current user only; nothing listens on the
    network). The emulator keeps its own slave descriptor open, so clients can come and go
    without the master seeing EIO. Firmware output that the pty cannot take right now
    (the kernel holds a few kB) waits in a small buffer (``pending_limit`` bytes) and
    beyond it is dropped a whole frame at a time and counted (``frames_to_host_dropped``),
    as a USB CDC device drops data nobody reads: a frame the pty took only part of is
    completed first (``firmware_py.boards._whole_frames.WholeFrameWriter``), so a slow
    reader sees sequence gaps but never a cut frame (no CRC error). The buffer is small on
    purpose: a client that connects later flushes the kernel's copy and then sees at most
    ``pending_limit`` bytes of old telemetry, not seconds of it.
    """

    kind = "pty"

    def __init__(self, seed=0, pending_limit=4096):
        Link.__init__(self, seed)
        self._master, self._slave, self.path = _linux.open_raw_pty()
        self._closed = False
        self._writer = WholeFrameWriter(self._write_master, pending_limit)
        self.firmware = _FirmwareSide(self)

    def fileno(self):
        """The master descriptor (for select/poll in a server loop)."""
        return self._master

    def _write_master(self, data):
        """The writer's sink: what the pty master takes now (0 when full or no reader)."""
        return _linux.write_pty_master(self._master, data)

    def _fw_read(self):
        if self._closed:
            return None
        self._writer.flush()
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return None
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EIO):
                return None
            raise
        if not data:
            return None
        self.counters.bytes_to_firmware += len(data)
        data = self.to_firmware.apply(data)
        return data or None

    def _fw_write(self, data):
        if self._closed or not data:
            return
        data = self.to_host.apply(bytes(data))
        if not data:
            return
        counters = self.counters
        counters.bytes_to_host += len(data)
        writer = self._writer
        if writer.write(data):
            counters.frames_to_host_dropped = writer.frames_dropped
            counters.bytes_to_host_dropped = writer.bytes_dropped

    def close(self):
        """Close both descriptors (the slave path disappears)."""
        self._closed = True
        for fd in (getattr(self, "_master", None), getattr(self, "_slave", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None


class QueueSerial:
    """pyserial-compatible SDK end of a ``QueueLink`` (the subset a client uses).

    ``read(size)`` waits up to ``timeout`` seconds (None: forever, 0: not at all) for at
    least one byte, as pyserial does for a port with a timeout; ``write`` hands bytes to the
    firmware side at once.
    """

    def __init__(self, link, timeout=None):
        self._link = link
        self.timeout = timeout
        self.write_timeout = None
        self.port = "queue://"
        self.name = self.port
        self.baudrate = 115200
        self.is_open = True

    @property
    def in_waiting(self):
        with self._link._lock:
            return len(self._link._to_host)

    def read_available(self):
        """Every byte waiting now (b"" if none), never blocking: one lock instead of
        ``in_waiting`` + ``read`` (the lockstep host's per-tick path)."""
        link = self._link
        if not self.is_open:
            raise LinkError("QueueSerial: read on a closed port")
        if not link._to_host:
            return b""
        with link._lock:
            data = bytes(link._to_host)
            link._to_host.clear()
        return data

    def read(self, size=1):
        link = self._link
        if not self.is_open:
            raise LinkError("QueueSerial: read on a closed port")
        with link._cond:
            if not link._to_host and self.timeout != 0:
                deadline = None if self.timeout is None else time.monotonic() + self.timeout
                link._waiting += 1
                try:
                    while not link._to_host and self.is_open:
                        if deadline is None:
                            link._cond.wait(0.1)
                        else:
                            left = deadline - time.monotonic()
                            if left <= 0:
                                break
                            link._cond.wait(left)
                finally:
                    link._waiting -= 1
            buf = link._to_host
            n = min(size, len(buf))
            data = bytes(buf[:n])
            del buf[:n]
            return data

    def read_all(self):
        return self.read(self.in_waiting or 0) if self.in_waiting else b""

    def write(self, data):
        if not self.is_open:
            raise LinkError("QueueSerial: write on a closed port")
        data = bytes(data)
        with self._link._lock:
            self._link._to_fw.append(data)
        return len(data)

    def flush(self):
        pass

    def reset_input_buffer(self):
        with self._link._cond:
            del self._link._to_host[:]

    def reset_output_buffer(self):
        pass

    def reset_input(self):
        """``host_sdk.transport.Transport`` spelling of ``reset_input_buffer``."""
        self.reset_input_buffer()

    def fileno(self):
        raise LinkError("QueueSerial has no file descriptor; use the pty link for that")

    def close(self):
        self.is_open = False
        with self._link._cond:
            self._link._cond.notify_all()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class QueueLink(Link):
    """In-process link: two byte queues, no system calls (for lockstep and fast tests).

    ``link.firmware`` is the firmware's host stream, ``link.host`` a ``QueueSerial``
    (read timeout ``timeout`` s). Thread-safe, so it also works with the real-time runner,
    and ``link.host`` can be handed to ``Pupper.connect`` directly as its transport.
    """

    kind = "queue"

    def __init__(self, seed=0, timeout=0.02, host_buffer_limit=1 << 20):
        Link.__init__(self, seed)
        # the queues' lock, taken directly on the hot paths (a C-level ``with``; the
        # Condition's own ``with`` is a Python method around it); readers wait on _cond
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._to_fw = collections.deque()
        self._to_host = bytearray()
        self._waiting = 0         # readers blocked in QueueSerial.read (under _cond)
        self._limit = host_buffer_limit
        self.path = None
        self.firmware = _FirmwareSide(self)
        self.host = QueueSerial(self, timeout=timeout)

    def _fw_read(self):
        q = self._to_fw
        if not q:
            return None
        with self._lock:
            if len(q) == 1:
                data = q.popleft()
            else:
                data = b"".join(q)
                q.clear()
        self.counters.bytes_to_firmware += len(data)
        data = self.to_firmware.apply(data)
        return data or None

    def _fw_write(self, data):
        if not data:
            return
        data = self.to_host.apply(data if type(data) is bytes else bytes(data))
        if not data:
            return
        self.counters.bytes_to_host += len(data)
        with self._lock:
            room = self._limit - len(self._to_host)
            if room < len(data):
                data = self._whole_frames_within(data, room)
            self._to_host += data
            if self._waiting:
                self._cond.notify_all()

    def _whole_frames_within(self, data, room):
        """The frames of ``data``, in order, that fit ``room`` bytes; the others are dropped
        whole and counted (the queue's share of the USB CDC rule, see ``_Counters``)."""
        kept = bytearray()
        counters = self.counters
        start = 0
        while start < len(data):
            end = frame_end(data, start)
            if len(kept) + end - start <= room:
                kept += data[start:end]
            else:
                counters.frames_to_host_dropped += 1
                counters.bytes_to_host_dropped += end - start
            start = end
        return bytes(kept)

    def close(self):
        self.host.close()


def make_link(kind, seed=0):
    """``"pty"`` -> PtyLink, ``"queue"`` -> QueueLink."""
    if kind == "pty":
        return PtyLink(seed=seed)
    if kind == "queue":
        return QueueLink(seed=seed)
    raise LinkError("link: kind must be 'pty' or 'queue', got %r" % (kind,))
