"""SLCAN (Lawicel) adapters on ptys: each emulated CAN bus as serial ports like a CANable's.

A CAN engineer's tools reach a bus through an adapter; the cheapest and most common ones
(CANable, CANtact, Lawicel CANUSB) speak SLCAN, an ASCII protocol over a USB serial port,
and python-can's ``slcan`` interface, slcand, SavvyCAN and others open any serial path.
``SlcanWire`` gives each emulated bus ``ports_per_bus`` ptys that behave as such adapters
on that bus: a frame one of them transmits is seen by the other open ports of its bus (not
echoed to itself, as on a wire), by the virtual C610s and, if one is on the wire, by the
emulator's own firmware; the C610s' feedback (and the firmware's commands) reach every open
port.

The protocol (what ``SlcanDevice`` answers; each command line ends with CR, ``\\r``):

=========  ====================================================================================
``O``      open the channel (join the bus); ``L``: open listen-only (receive, never transmit)
``C``      close the channel (always OK)
``Sn``     bitrate n = 0..8: 10k 20k 50k 100k 125k 250k 500k 750k 1M; 9: 83.3k (closed only)
``sXXYY``  bitrate from SJA1000 BTR0/BTR1 at 8 MHz (closed only)
``Zn``     timestamps off (0) / on (1): a received frame then ends with 4 hex digits, ms
           0..59999 (closed only)
``tIIILDD..``  transmit a standard data frame (ID 3 hex digits <= 7FF, L = 0..8 data bytes)
``TIIIIIIIILDD..``  extended data frame (ID 8 hex digits <= 1FFFFFFF); ``r``/``R``: remote
           frames (ID and L, no data). Open (not listen-only) only.
``V``      version: ``V0101``; ``N``: serial number ``N`` + 4 characters
``F``      status flags (open only): ``F00``, or bit 3 (data overrun) when frames to this
           port were dropped since the last ``F`` because its reader did not keep up
(empty)    a bare CR (python-can sends one for "no CAN FD data bitrate"): OK
=========  ====================================================================================

A command that succeeds is answered with CR, one that fails (unknown command, a malformed
frame, a bitrate or timestamp change while open, a frame while closed or listen-only, a
line longer than any command) with BEL (``\\a``), and nothing of it is applied: the
CANable 2 firmware's replies. CAN FD (``d``/``D``/``b``/``B``, ``Yn``), acceptance filters
(``M``/``m``) and the other vendor commands are answered with BEL: the emulated buses are
classic CAN at 1 Mbit/s. A port whose bitrate is not the bus's refuses ``O``/``L`` with BEL
(on a real bus such a node would only see error frames).

Received frames are written as python-can's ``slcan`` interface reads them (``t``, ``T``,
``r``, ``R`` lines ending with CR). A port whose reader stops (a pty holds a few kB) keeps
at most ``pending_limit`` bytes waiting; further lines are dropped whole and counted (a
CANable's USB buffer does the same), so a reader never sees a cut line. The emulator keeps
each slave open itself, so tools may open and close the port at will; pyserial flushes what
waits when a tool opens it.
"""
import collections
import errno
import os
import select
import threading
import time

from firmware_py.boards import _linux
from sim_hil import canbus
from sim_hil.errors import SimError

OK = b"\r"
ERROR = b"\a"
VERSION = b"V0101"
BITRATES_BPS = (10000, 20000, 50000, 100000, 125000, 250000, 500000, 750000, 1000000, 83300)
MAX_LINE = 30              # longest command: an extended frame of 8 bytes with a timestamp
SJA1000_CLOCK_HZ = 8000000
STATUS_DATA_OVERRUN = 0x08
_HEX = frozenset(b"0123456789ABCDEFabcdef")


class SlcanError(SimError):
    """A malformed SLCAN line (says which field and value)."""


class SlcanFrame:
    """One CAN frame as SLCAN carries it: ``can_id``, ``data`` (bytes; empty for a remote
    frame), ``extended`` (29-bit ID), ``remote`` and ``dlc`` (of a remote frame: the length
    it asks for)."""

    __slots__ = ("can_id", "data", "extended", "remote", "dlc")

    def __init__(self, can_id, data=b"", extended=False, remote=False, dlc=None):
        self.can_id = can_id
        self.data = bytes(data)
        self.extended = bool(extended)
        self.remote = bool(remote)
        self.dlc = len(self.data) if dlc is None else dlc

    def __eq__(self, other):
        return isinstance(other, SlcanFrame) and (
            self.can_id, self.data, self.extended, self.remote, self.dlc) == (
            other.can_id, other.data, other.extended, other.remote, other.dlc)

    def __repr__(self):
        return "SlcanFrame(0x%X, %r, extended=%r, remote=%r, dlc=%d)" % (
            self.can_id, self.data, self.extended, self.remote, self.dlc)


def encode_frame(can_id, data=b"", extended=False, remote=False, dlc=None, timestamp_ms=None):
    """The SLCAN line (with its CR) of a frame; ``timestamp_ms`` (0..59999) appended when
    given. Raises ``SlcanError`` for an ID or length out of range."""
    id_max, width = (0x1FFFFFFF, 8) if extended else (0x7FF, 3)
    if not isinstance(can_id, int) or not 0 <= can_id <= id_max:
        raise SlcanError("can_id must be an int 0..0x%X, got %r" % (id_max, can_id))
    data = bytes(data)
    n = len(data) if dlc is None else dlc
    if not isinstance(n, int) or not 0 <= n <= 8 or (not remote and n != len(data)):
        raise SlcanError("dlc must be 0..8 and match the data (%d bytes), got %r"
                         % (len(data), n))
    if remote and data:
        raise SlcanError("a remote frame carries no data, got %d bytes" % len(data))
    kind = ("R" if extended else "r") if remote else ("T" if extended else "t")
    line = "%s%0*X%d%s" % (kind, width, can_id, n, data.hex().upper())
    if timestamp_ms is not None:
        if not isinstance(timestamp_ms, int) or not 0 <= timestamp_ms <= 59999:
            raise SlcanError("timestamp_ms must be an int 0..59999, got %r" % (timestamp_ms,))
        line += "%04X" % timestamp_ms
    return line.encode("ascii") + OK


def _hex_field(line, start, width, what):
    field = line[start:start + width]
    if len(field) != width or not all(c in _HEX for c in field):
        raise SlcanError("%s: expected %d hex digits, got %r" % (what, width, bytes(field)))
    return int(field, 16)


def parse_frame(line, timestamps=False):
    """The ``SlcanFrame`` of a ``t``/``T``/``r``/``R`` line (bytes, without its CR); with
    ``timestamps`` it must end with 4 hex digits (returned as a second value: ``(frame,
    timestamp_ms or None)``). Raises ``SlcanError`` naming the bad field."""
    line = bytes(line)
    if not line or line[:1] not in (b"t", b"T", b"r", b"R"):
        raise SlcanError("frame line must start with t, T, r or R, got %r" % (line[:1],))
    kind = line[:1]
    extended = kind in (b"T", b"R")
    remote = kind in (b"r", b"R")
    width = 8 if extended else 3
    can_id = _hex_field(line, 1, width, "can_id")
    if can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise SlcanError("can_id 0x%X out of range for a %s frame"
                         % (can_id, "extended" if extended else "standard"))
    p = 1 + width
    dlc_c = line[p:p + 1]
    if not dlc_c or dlc_c not in b"012345678":
        raise SlcanError("dlc: expected a digit 0..8, got %r" % (dlc_c,))
    dlc = int(dlc_c)
    p += 1
    data = b""
    if not remote:
        hexdata = line[p:p + 2 * dlc]
        if len(hexdata) != 2 * dlc or not all(c in _HEX for c in hexdata):
            raise SlcanError("data: expected %d hex digits for dlc %d, got %r"
                             % (2 * dlc, dlc, hexdata))
        data = bytes.fromhex(hexdata.decode("ascii"))
        p += 2 * dlc
    ts = None
    if timestamps:
        ts = _hex_field(line, p, 4, "timestamp")
        p += 4
    if p != len(line):
        raise SlcanError("%d unexpected byte(s) after the frame: %r" % (len(line) - p, line[p:]))
    frame = SlcanFrame(can_id, data, extended, remote, dlc)
    return (frame, ts) if timestamps else frame


def btr_bitrate_bps(btr0, btr1, clock_hz=SJA1000_CLOCK_HZ):
    """Bitrate of SJA1000 bus timing registers (BRP in BTR0 bits 0-5, TSEG1 in BTR1 bits
    0-3, TSEG2 in bits 4-6) at the 8 MHz CAN clock of a 16 MHz SJA1000 (python-can's
    ``BitTiming`` convention): clock / ((BRP+1) (3 + TSEG1 + TSEG2))."""
    brp = btr0 & 0x3F
    tseg1 = btr1 & 0x0F
    tseg2 = (btr1 >> 4) & 0x07
    return clock_hz / ((brp + 1.0) * (3 + tseg1 + tseg2))


class SlcanDevice:
    """The command interpreter of one SLCAN adapter (no I/O): ``handle(line)`` ->
    ``(reply, frame or None)``; ``receive_line(frame fields)`` -> the line for a frame
    from the bus, or None when the channel is closed. ``bus_bitrate_bps``: the bus the
    adapter sits on (``O`` is refused at another bitrate)."""

    def __init__(self, bus_bitrate_bps=1000000, serial_number="0000"):
        self.bus_bitrate_bps = bus_bitrate_bps
        self.serial_number = serial_number
        self.bitrate_bps = bus_bitrate_bps
        self.is_open = False
        self.listen_only = False
        self.timestamps = False
        self.status = 0
        self.errors = 0           # lines answered with BEL

    def _error(self):
        self.errors += 1
        return ERROR, None

    def handle(self, line):
        """Apply one command line (bytes without its CR)."""
        line = bytes(line)
        if not line:
            return OK, None
        c = line[:1]
        if c in b"tTrR":
            if not self.is_open or self.listen_only:
                return self._error()
            try:
                frame = parse_frame(line)
            except SlcanError:
                return self._error()
            return OK, frame
        if c in (b"O", b"L"):
            if len(line) != 1 or self.is_open or self.bitrate_bps != self.bus_bitrate_bps:
                return self._error()
            self.is_open = True
            self.listen_only = c == b"L"
            return OK, None
        if c == b"C":
            if len(line) != 1:
                return self._error()
            self.is_open = False
            self.listen_only = False
            return OK, None
        if c == b"S":
            if self.is_open or len(line) != 2 or line[1:2] not in b"0123456789":
                return self._error()
            self.bitrate_bps = BITRATES_BPS[int(line[1:2])]
            return OK, None
        if c == b"s":
            if self.is_open or len(line) != 5:
                return self._error()
            try:
                btr0 = _hex_field(line, 1, 2, "BTR0")
                btr1 = _hex_field(line, 3, 2, "BTR1")
            except SlcanError:
                return self._error()
            self.bitrate_bps = int(round(btr_bitrate_bps(btr0, btr1)))
            return OK, None
        if c == b"Z":
            if self.is_open or len(line) != 2 or line[1:2] not in b"01":
                return self._error()
            self.timestamps = line[1:2] == b"1"
            return OK, None
        if c == b"V" and len(line) == 1:
            return VERSION + OK, None
        if c == b"N" and len(line) == 1:
            return b"N" + self.serial_number.encode("ascii") + OK, None
        if c == b"F" and len(line) == 1:
            if not self.is_open:
                return self._error()
            flags, self.status = self.status, 0
            return b"F%02X" % flags + OK, None
        return self._error()

    def receive_line(self, can_id, data, extended=False, remote=False, dlc=None,
                     now_s=None):
        """The line this adapter writes for a frame seen on the bus (None if closed)."""
        if not self.is_open:
            return None
        ts = None
        if self.timestamps:
            ts = int((time.time() if now_s is None else now_s) * 1000.0) % 60000
        return encode_frame(can_id, data, extended, remote, dlc, ts)


class LineSplitter:
    """Command lines out of a byte stream: ``feed(data)`` -> list of lines (bytes without
    CR; LF ignored) and, for a line longer than ``MAX_LINE``, ``None`` once (answered with
    BEL; its bytes up to the next CR are discarded)."""

    def __init__(self, max_line=MAX_LINE):
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False

    def feed(self, data):
        return self._split(bytes(data).replace(b"\n", b""))

    def _split(self, data):
        out = []
        buf = self._buf
        start = 0
        while True:
            k = data.find(b"\r", start)
            chunk = data[start:] if k < 0 else data[start:k]
            if not self._discarding:
                if len(buf) + len(chunk) > self.max_line:
                    self._discarding = True
                    buf.clear()
                    out.append(None)
                else:
                    buf += chunk
            if k < 0:
                return out
            if self._discarding:
                self._discarding = False
            else:
                out.append(bytes(buf))
            buf.clear()
            start = k + 1


class SlcanPort:
    """One emulated adapter: a raw pty (``path`` for the tool, 0600) and its
    ``SlcanDevice``. ``write(data, lines)`` queues whole lines for the tool (see the module
    docstring for what happens when it does not read)."""

    def __init__(self, bus, index, bus_bitrate_bps=1000000, pending_limit=4096):
        self.bus = bus
        self.index = index
        self._master, self._slave, self.path = _linux.open_raw_pty()
        self.device = SlcanDevice(bus_bitrate_bps, serial_number="PU%d%d" % (bus, index))
        self.splitter = LineSplitter()
        self.pending_limit = int(pending_limit)
        self._pending = bytearray()
        self._lock = threading.Lock()
        self.frames_from_tool = 0       # frames this port transmitted onto the bus
        self.frames_to_tool = 0         # frames written for the tool
        self.lines_dropped = 0          # lines to the tool dropped whole (reader too slow)

    def fileno(self):
        return self._master

    def _write_master(self, data):
        return _linux.write_pty_master(self._master, data)

    def write(self, data, lines=1):
        """Write ``data`` (``lines`` whole lines) for the tool, or queue it behind what
        waits; drop it whole if the queue would exceed ``pending_limit``."""
        with self._lock:
            pending = self._pending
            if pending:
                k = self._write_master(pending)
                del pending[:k]
            if not pending:
                k = self._write_master(data)
                if k < len(data):
                    pending += data[k:]     # (one batch may pass the limit once)
            elif len(pending) + len(data) <= self.pending_limit:
                pending += data
            else:
                self.lines_dropped += lines
                self.device.status |= STATUS_DATA_OVERRUN
                return False
            return True

    def flush(self):
        """Send what waits, as far as the pty takes it."""
        with self._lock:
            if self._pending:
                k = self._write_master(self._pending)
                del self._pending[:k]

    def read(self):
        """Bytes the tool wrote (b"" if none)."""
        try:
            return os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EIO):
                return b""
            raise

    def stats(self):
        d = self.device
        return {"path": self.path, "open": d.is_open, "listen_only": d.listen_only,
                "bitrate_bps": d.bitrate_bps, "timestamps": d.timestamps,
                "frames_from_tool": self.frames_from_tool, "frames_to_tool": self.frames_to_tool,
                "lines_dropped": self.lines_dropped, "error_replies": d.errors}

    def close(self):
        for fd in (getattr(self, "_master", None), getattr(self, "_slave", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None


class SlcanWire:
    """The emulated buses as SLCAN ptys: a plant transport (``take_sent``, ``deliver``,
    ``deliver_many``, ``firmware_buses``, ``port_stats``, ``close``; see
    ``sim_hil.canbus``). ``ports[bus]`` are the bus's ``SlcanPort``s (``paths(bus)``).

    ``with_firmware``: the emulator's own firmware is one more node on each bus (its
    ``firmware_buses`` are ``canbus.DirectPort``s): it sees the ports' frames and the
    feedback, and the ports see its commands. Without it (the default) the motors are
    driven by whatever transmits on the ports: an external firmware
    (``pupper firmware run --can slcan:...``) or a tool.

    A thread serves the ptys: it answers commands, and passes each frame a port transmits
    at once to the bus's other open ports; standard data frames also go to the motors
    (and the firmware) at the plant's next millisecond. Extended and remote frames reach
    the other ports only (a C610 ignores them): ``frames_not_for_motors``.
    """

    kind = "slcan"

    def __init__(self, n_buses=2, ports_per_bus=2, with_firmware=False,
                 bitrate_bps=1000000, pending_limit=4096):
        if not isinstance(ports_per_bus, int) or ports_per_bus < 1:
            raise SlcanError("ports_per_bus must be an int >= 1, got %r" % (ports_per_bus,))
        self.ports = []
        self._wake_r = self._wake_w = None
        self._thread = None
        try:
            for b in range(n_buses):
                self.ports.append([SlcanPort(b, k, bitrate_bps, pending_limit)
                                   for k in range(ports_per_bus)])
            self._wake_r, self._wake_w = os.pipe()
        except BaseException:
            self.close()
            raise
        self._inbox = [collections.deque() for _ in range(n_buses)]
        self._direct = canbus.DirectTransport(n_buses) if with_firmware else None
        self.firmware_buses = list(self._direct.firmware_buses) if with_firmware else []
        self.frames_not_for_motors = [0] * n_buses
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="pupper-slcan", daemon=True)
        self._thread.start()

    def native_thread_ids(self):
        """The serving thread's id, for the emulator to give it its real-time priority."""
        t = self._thread
        return [t.native_id] if t is not None and t.native_id is not None else []

    def paths(self, bus):
        """The pty paths of bus ``bus``'s ports."""
        return [p.path for p in self.ports[bus]]

    # ---- the plant's side -------------------------------------------------------------
    def take_sent(self, bus):
        """Frames that reached the motors since the last call: the ports' (and the
        firmware's, which are passed on to the ports here)."""
        inbox = self._inbox[bus]
        out = []
        while inbox:
            out.append(inbox.popleft())
        direct = self._direct
        if direct is not None:
            fw = direct.take_sent(bus)
            if out:
                direct.deliver_many(bus, out)
            if fw:
                self._to_ports(bus, fw)
                out.extend(fw)
        return out

    def deliver(self, bus, can_id, data):
        self.deliver_many(bus, ((can_id, data),))

    def deliver_many(self, bus, frames):
        """The motors' frames onto the bus: to the firmware (if any) and every open port."""
        if self._direct is not None:
            self._direct.deliver_many(bus, frames)
        self._to_ports(bus, frames)

    def _to_ports(self, bus, frames, exclude=None):
        plain = None
        now = None
        for port in self.ports[bus]:
            dev = port.device
            if port is exclude or not dev.is_open:
                continue
            if dev.timestamps:
                if now is None:
                    now = time.time()
                data = b"".join([dev.receive_line(f[0], f[1], now_s=now) for f in frames])
            else:
                if plain is None:
                    plain = b"".join([encode_frame(f[0], f[1]) for f in frames])
                data = plain
            if port.write(data, len(frames)):
                port.frames_to_tool += len(frames)

    # ---- the ports' side --------------------------------------------------------------
    def _serve(self):
        poll = select.poll()
        by_fd = {}
        for bus_ports in self.ports:
            for p in bus_ports:
                by_fd[p.fileno()] = p
                poll.register(p.fileno(), select.POLLIN)
        poll.register(self._wake_r, select.POLLIN)
        while True:
            waiting = any(p._pending for p in by_fd.values())
            events = poll.poll(5 if waiting else 200)
            for fd, _ in events:
                if fd == self._wake_r:
                    return
                port = by_fd[fd]
                data = port.read()
                if data:
                    self._commands(port, data)
            if waiting:
                for p in by_fd.values():
                    p.flush()

    def _commands(self, port, data):
        for line in port.splitter.feed(data):
            if line is None:
                port.device.errors += 1
                port.write(ERROR)
                continue
            reply, frame = port.device.handle(line)
            port.write(reply)
            if frame is not None:
                self._transmit(port, frame)

    def _transmit(self, port, frame):
        """A frame ``port`` put on its bus: to the other open ports at once, and to the
        motors (and firmware) if it is a standard data frame."""
        bus = port.bus
        port.frames_from_tool += 1
        line = encode_frame(frame.can_id, frame.data, frame.extended, frame.remote, frame.dlc)
        now = None
        for other in self.ports[bus]:
            dev = other.device
            if other is port or not dev.is_open:
                continue
            if dev.timestamps:
                if now is None:
                    now = time.time()
                out = dev.receive_line(frame.can_id, frame.data, frame.extended, frame.remote,
                                       frame.dlc, now_s=now)
            else:
                out = line
            if other.write(out):
                other.frames_to_tool += 1
        if frame.extended or frame.remote:
            self.frames_not_for_motors[bus] += 1
        else:
            self._inbox[bus].append((frame.can_id, frame.data))

    # ---- reporting / lifetime ---------------------------------------------------------
    def port_stats(self, bus):
        d = {"slcan_ports": [p.stats() for p in self.ports[bus]],
             "frames_not_for_motors": self.frames_not_for_motors[bus]}
        if self._direct is not None:
            d.update(self._direct.port_stats(bus))
        return d

    def close(self):
        if getattr(self, "_closed", False):
            return
        self._closed = True
        if self._wake_w is not None:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(2.0)
        for bus_ports in self.ports:
            for p in bus_ports:
                p.close()
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._wake_r = self._wake_w = None
