"""Board backend for the emulator: the firmware core under the MicroPython unix port.

The emulator (``sim_hil.mp_firmware``) starts ``micropython`` with one end of a socket
pair as an inherited descriptor and calls ``main(fd)``. Everything the board would get from
hardware arrives over that descriptor in one compact binary message per 1 ms tick, and
everything the core sends goes back in one reply, so the emulator's clock (lockstep or
real time) is the only clock and a lockstep run stays deterministic.

Wire format: every message is ``type u8 | length u16 LE | payload``.

Emulator -> firmware:
  ``I`` INIT   has_store u8, board name (16 bytes, NUL padded), store bytes
  ``T`` TICK   now_us u64, n_can u8, flags u8 (bit 0: an IMU sample follows, bit 1:
               report this tick's duration to the core, TELEMETRY.tick_us_max),
               n_can x (bus u8, id u16, dlc u8, data 8),
               [6 float64: gyro xyz, accel xyz], host bytes (the rest; none when the
               host link is a descriptor of its own, see ``main(host_fd=...)``)
  ``Q`` QUIT
Firmware -> emulator:
  ``R`` READY
  ``D`` DONE   mode u8, status u32, tick_count u32, tick_us u32 (how long ``Core.tick``
               took, by ``time.ticks_us``), host_frames_dropped u32 (total, see
               ``FdHost``), n_can u8, n_can x (bus u8, id u16, dlc u8, data 8),
               host bytes (the rest)
  ``S`` STORE  bytes the core saved to its config store
  ``E`` ERROR  text (traceback), then the process exits

The interfaces given to ``Core`` are the firmware's usual ones (CAN ``send/recv``, host
``read/write``, IMU ``read(out)``, store ``load/save``). Portable: runs under MicroPython
(and CPython, for tests of the framing). This module and ``sim_hil`` are the only users.
"""
import struct
import sys

from firmware_py.boards._whole_frames import WholeFrameWriter

try:
    from time import ticks_diff, ticks_us
except ImportError:  # CPython (tests of the framing): the same microsecond clock
    from time import perf_counter_ns as _perf_counter_ns

    def ticks_us():
        return _perf_counter_ns() // 1000

    def ticks_diff(a, b):
        return a - b

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython
const = micropython.const

MSG_INIT = const(0x49)    # 'I'
MSG_TICK = const(0x54)    # 'T'
MSG_QUIT = const(0x51)    # 'Q'
MSG_READY = const(0x52)   # 'R'
MSG_DONE = const(0x44)    # 'D'
MSG_STORE = const(0x53)   # 'S'
MSG_ERROR = const(0x45)   # 'E'

HEADER_FMT = "<BH"
HEADER_SIZE = const(3)
TICK_FMT = "<QBB"
TICK_SIZE = const(10)
TICK_IMU = const(1)           # TICK flags
TICK_REPORT_US = const(2)
DONE_FMT = "<BIIIIB"
DONE_SIZE = const(18)
CAN_FMT = "<BHB8s"
CAN_SIZE = const(12)
IMU_FMT = "<6d"
IMU_SIZE = const(48)
BOARD_NAME_SIZE = const(16)
MAX_PAYLOAD = const(65535)
MAX_TX_FRAMES = const(32)      # CAN frames the core may queue in one tick (all buses)
MAX_HOST_OUT = const(16384)    # host bytes the core may write in one tick


class SimCanBus:
    """One CAN bus: ``recv`` pops frames delivered by the last TICK, ``send`` queues."""

    def __init__(self, board, index):
        self._board = board
        self.index = index
        self.rx = []
        self.rx_pos = 0

    def send(self, can_id, data):
        return self._board._queue_can(self.index, can_id, data)

    def recv(self):
        rx = self.rx
        pos = self.rx_pos
        if pos >= len(rx):
            return None
        self.rx_pos = pos + 1
        return rx[pos]


class SimHost:
    """Host byte stream: bytes from the last TICK, output collected for DONE."""

    def __init__(self, board):
        self._board = board
        self.pending = None

    def read(self):
        data = self.pending
        self.pending = None
        return data

    def write(self, data):
        self._board._queue_host(data)


class FdHost:
    """Host byte stream straight on a descriptor (the emulator's pty master, inherited and
    already non-blocking): ``read`` returns what is there or None; ``write`` goes through a
    ``WholeFrameWriter``, so frames the pty has no room for are dropped whole and counted
    (``frames_dropped``), as a USB CDC device drops data nobody reads, never cut."""

    def __init__(self, fd):
        self.f = open(fd, "r+b")
        self.buf = bytearray(4096)
        self.writer = WholeFrameWriter(self._sink, 4096)

    def _sink(self, data):
        try:
            n = self.f.write(data)
        except OSError:
            return 0
        return n or 0

    @property
    def frames_dropped(self):
        return self.writer.frames_dropped

    def read(self):
        self.writer.flush()
        try:
            n = self.f.readinto(self.buf)
        except OSError:
            return None
        if not n:
            return None
        return bytes(self.buf[:n])

    def write(self, data):
        self.writer.write(data)


class SimImu:
    """IMU: the sample carried by the last TICK, once."""

    def __init__(self):
        self.sample = [0.0] * 6
        self.fresh = False

    def read(self, out):
        if not self.fresh:
            return False
        s = self.sample
        for i in range(6):
            out[i] = s[i]
        self.fresh = False
        return True


class SimStore:
    """Config store: loaded from INIT, saves sent to the emulator as STORE messages."""

    def __init__(self, board, data):
        self._board = board
        self.data = data

    def load(self):
        return self.data

    def save(self, data):
        data = bytes(data)
        self.data = data
        self._board.send(MSG_STORE, data)
        return True


class Board:
    """The emulator-facing side: message I/O over one stream and the interface objects."""

    def __init__(self, stream, num_buses=2, host_fd=None):
        self.stream = stream
        self.buses = [SimCanBus(self, i) for i in range(num_buses)]
        self.relay_host = host_fd is None
        self.host = SimHost(self) if host_fd is None else FdHost(host_fd)
        self.imu = SimImu()
        self.store = None
        self.report_tick_us = False   # the last TICK's flag: report the tick's duration
        self.board_name = "unix-sim"
        self._hdr = bytearray(HEADER_SIZE)
        self._tx = bytearray(DONE_SIZE + MAX_TX_FRAMES * CAN_SIZE)
        self._n_tx = 0
        self._host_out = bytearray()
        self._rx = bytearray(MAX_PAYLOAD)
        self._rx_mv = memoryview(self._rx)

    # ---- message I/O -----------------------------------------------------------------
    def _read_exact(self, mv, n):
        got = 0
        stream = self.stream
        while got < n:
            k = stream.readinto(mv[got:n])
            if not k:
                return False
            got += k
        return True

    def recv(self):
        """Next message as (type, length) with the payload in ``self._rx``; None at EOF."""
        hdr = self._hdr
        if not self._read_exact(memoryview(hdr), HEADER_SIZE):
            return None
        mtype, n = struct.unpack(HEADER_FMT, hdr)
        if n and not self._read_exact(self._rx_mv, n):
            return None
        return mtype, n

    def send(self, mtype, payload=b""):
        n = len(payload)
        if n > MAX_PAYLOAD:
            raise ValueError("unix_sim: payload of %d bytes, at most %d" % (n, MAX_PAYLOAD))
        self.stream.write(struct.pack(HEADER_FMT, mtype, n))
        if n:
            self.stream.write(payload)

    # ---- interface callbacks --------------------------------------------------------
    def _queue_can(self, bus, can_id, data):
        k = self._n_tx
        if k >= MAX_TX_FRAMES:
            return False
        n = len(data)
        if n > 8:
            return False
        struct.pack_into(CAN_FMT, self._tx, DONE_SIZE + k * CAN_SIZE, bus, can_id, n, bytes(data))
        self._n_tx = k + 1
        return True

    def _queue_host(self, data):
        if len(self._host_out) + len(data) <= MAX_HOST_OUT:
            self._host_out.extend(data)

    # ---- per message ----------------------------------------------------------------
    def apply_init(self, n):
        rx = self._rx
        has_store = rx[0]
        name = bytes(rx[1:1 + BOARD_NAME_SIZE])
        k = name.find(b"\x00")
        if k >= 0:
            name = name[:k]
        self.board_name = name.decode()
        data = bytes(rx[1 + BOARD_NAME_SIZE:n]) if has_store else None
        self.store = SimStore(self, data)

    def apply_tick(self, n):
        """Load a TICK's inputs into the interfaces; returns now_us."""
        rx = self._rx
        now_us, n_can, flags = struct.unpack_from(TICK_FMT, rx, 0)
        self.report_tick_us = bool(flags & TICK_REPORT_US)
        pos = TICK_SIZE
        for bus in self.buses:
            bus.rx = []
            bus.rx_pos = 0
        buses = self.buses
        for _ in range(n_can):
            b, can_id, dlc, data = struct.unpack_from(CAN_FMT, rx, pos)
            pos += CAN_SIZE
            if b < len(buses):
                buses[b].rx.append((can_id, data[:dlc]))
        if flags & TICK_IMU:
            vals = struct.unpack_from(IMU_FMT, rx, pos)
            pos += IMU_SIZE
            s = self.imu.sample
            for i in range(6):
                s[i] = vals[i]
            self.imu.fresh = True
        if self.relay_host:
            self.host.pending = bytes(rx[pos:n]) if pos < n else None
        self._n_tx = 0
        self._host_out = bytearray()
        return now_us

    def host_frames_dropped(self):
        """Frames the host link dropped whole (direct descriptor only; 0 when relayed)."""
        return 0 if self.relay_host else self.host.frames_dropped

    def send_done(self, mode, status, tick_count, tick_us=0):
        k = self._n_tx
        if tick_us < 0:
            tick_us = 0
        struct.pack_into(DONE_FMT, self._tx, 0, mode & 0xFF, status & 0xFFFFFFFF,
                         tick_count & 0xFFFFFFFF, tick_us & 0xFFFFFFFF,
                         self.host_frames_dropped() & 0xFFFFFFFF, k)
        head = memoryview(self._tx)[:DONE_SIZE + k * CAN_SIZE]
        out = self._host_out
        n = len(head) + len(out)
        self.stream.write(struct.pack(HEADER_FMT, MSG_DONE, n))
        self.stream.write(head)
        if out:
            self.stream.write(out)


def _int_attr(obj, name):
    v = getattr(obj, name, 0)
    try:
        return int(v)
    except Exception:
        return 0


def _error_text(e):
    try:
        import io
        buf = io.StringIO()
        if hasattr(sys, "print_exception"):
            sys.print_exception(e, buf)
        else:
            import traceback
            traceback.print_exception(type(e), e, e.__traceback__, file=buf)
        return buf.getvalue()
    except Exception:
        return "%s: %s" % (type(e).__name__, e)


def _report(board, e):
    """Send an ERROR with the traceback, and print it (the emulator's log keeps stdout)."""
    text = _error_text(e)
    print(text)
    try:
        board.send(MSG_ERROR, text.encode())
    except Exception:
        pass


def serve(stream, core_factory=None, host_fd=None):
    """Run the board loop on ``stream`` until QUIT or EOF; returns an exit status.

    ``core_factory(buses, host, imu, store, board)`` builds the core (default:
    ``firmware_py.core.Core``). ``host_fd``: the host link is that descriptor (the pty)
    instead of bytes relayed in TICK/DONE.
    """
    board = Board(stream, host_fd=host_fd)
    core = None
    report_tick_us = None
    while True:
        msg = board.recv()
        if msg is None:
            return 0
        mtype, n = msg
        if mtype == MSG_TICK and core is not None:
            now_us = board.apply_tick(n)
            try:
                t0 = ticks_us()
                core.tick(now_us)
                tick_us = ticks_diff(ticks_us(), t0)
                if board.report_tick_us and report_tick_us is not None:
                    report_tick_us(tick_us)
            except Exception as e:  # the core must not raise; report it if it does
                _report(board, e)
                return 3
            board.send_done(_int_attr(core, "mode"), _int_attr(core, "status"),
                            _int_attr(core, "tick_count"), tick_us)
        elif mtype == MSG_INIT:
            board.apply_init(n)
            try:
                if core_factory is None:
                    from firmware_py.core import Core
                    core_factory = Core
                core = core_factory(board.buses, board.host, imu=board.imu,
                                    store=board.store, board=board.board_name)
                # the board loop times each tick (TELEMETRY.tick_us_max), as main.Loop does
                report_tick_us = getattr(core, "report_tick_us", None)
            except Exception as e:
                _report(board, e)
                return 2
            board.send(MSG_READY)
        elif mtype == MSG_QUIT:
            return 0
        else:
            board.send(MSG_ERROR, ("unix_sim: unexpected message type %d" % mtype).encode())
            return 4


def _load_factory(spec):
    """``"package.module:Name"`` -> that attribute (the core class to build)."""
    mod_name, attr = spec.split(":")
    mod = __import__(mod_name)
    for part in mod_name.split(".")[1:]:
        mod = getattr(mod, part)
    return getattr(mod, attr)


def main(fd, core_spec=None, host_fd=None):
    """Entry point under ``micropython``: serve on inherited descriptor ``fd``.

    ``core_spec`` ("module:Class") picks another core class (default firmware_py.core:Core);
    ``host_fd`` (inherited, non-blocking) makes the host link that descriptor.
    """
    stream = open(fd, "r+b")
    try:
        factory = None
        if core_spec:
            try:
                factory = _load_factory(core_spec)
            except Exception as e:
                _report(Board(stream), e)
                return 2
        return serve(stream, factory, host_fd)
    finally:
        try:
            stream.close()
        except Exception:
            pass
