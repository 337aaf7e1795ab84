"""Board backends under CPython with fake hardware modules, and the import rule: only
firmware_py/boards/ imports machine / canio / usb_cdc (and their board-side friends)."""
import ast
import importlib
import math
import os
import struct
import sys
import types

import pytest

import firmware_py.core  # noqa: F401  (import the core with the real shim before faking)
from firmware_py import stdin_read

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FW = os.path.join(ROOT, "firmware_py")
HARDWARE = {"machine", "canio", "usb_cdc", "board", "busio", "storage", "pyb", "digitalio"}


def _read(path):
    with open(path) as f:
        return f.read()


def _imports(path):
    tree = ast.parse(_read(path), filename=path)
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_only_board_modules_import_hardware():
    offenders = []
    for dirpath, _dirs, files in os.walk(FW):
        for f in files:
            if not f.endswith(".py"):
                continue
            path = os.path.join(dirpath, f)
            rel = os.path.relpath(path, FW)
            hw = _imports(path) & HARDWARE
            if hw and not rel.startswith("boards" + os.sep):
                offenders.append((rel, sorted(hw)))
    assert not offenders, offenders
    assert _imports(os.path.join(FW, "boards", "micropython_teensy41.py")) >= {"machine"}
    assert _imports(os.path.join(FW, "boards", "circuitpython_teensy41.py")) >= {
        "canio", "usb_cdc", "board"}
    assert "machine" not in _imports(os.path.join(FW, "main.py"))


def test_board_modules_declare_their_targets():
    for name, target in (("micropython_teensy41", "micropython-teensy4"),
                         ("circuitpython_teensy41", "circuitpython")):
        first = _read(os.path.join(FW, "boards", name + ".py")).splitlines()[0]
        assert first.strip() == "# pupper-targets: " + target


# ---- MicroPython backend with a fake ``machine`` ----------------------------------------

class FakeCAN:
    """machine.CAN as ports/mimxrt/machine_can.c (MicroPython 6bde1b58a7) behaves:

    - receive: the FlexCAN legacy FIFO holds 6 frames; a 7th is lost and the driver's C
      interrupt counts it (``get_counters()[7]``) and clears the overflow flag; the
      "warning" flag (5 frames waiting) comes back as RECV_ERR_FULL in the errors word of
      the next ``recv``, which clears both flags. ``recv(list)`` fills the list and its
      memoryview in place.
    - irq(handler, trigger, hard): with IRQ_RX the handler runs once per frame as it
      arrives (the hardware interrupt preempts whatever runs; the driver's recv re-enables
      it, so it fires again while frames wait); with IRQ_STATE when the state gets worse.
    - send: never raises; None when the 25 transmit mailboxes are full. While bus-off
      nothing leaves the mailboxes (``wire()`` moves them out otherwise).
    - state(): ACTIVE .. BUS_OFF; restart(): cancels the queued frames, empties the FIFO,
      clears the counters; the state is the hardware's (it recovers by itself)."""

    STATE_ACTIVE, STATE_WARNING, STATE_PASSIVE, STATE_BUS_OFF = 1, 2, 3, 4
    IRQ_RX, IRQ_STATE = 1 << 1, 1 << 3
    RECV_ERR_FULL, RECV_ERR_OVERRUN = 1 << 0, 1 << 1
    FIFO_DEPTH = 6
    TX_QUEUE_LEN = 25
    instances = []

    def __init__(self, cid, bitrate):
        self.cid = cid
        self.bitrate = bitrate
        self.filters = "unset"
        self.fifo = []
        self.warning = False
        self.overflow = False
        self.hw_overruns = 0
        self.queue = []                   # frames in the transmit mailboxes
        self.wire_log = []                # frames that went out on the bus
        self.state_ = self.STATE_ACTIVE
        self.handler = None
        self.trigger = 0
        self.hard = None
        self.restarts = 0
        self.isr_runs = 0
        self.masked = False               # interrupts held off (a critical section)
        FakeCAN.instances.append(self)

    def set_filters(self, f):
        self.filters = f

    # -- the hardware side (what tests drive)
    def arrive(self, can_id, data, isr_overflow=True):
        """One frame from the bus. ``isr_overflow=False``: the driver's interrupt has not
        run for the overflow yet, so the next recv reports RECV_ERR_OVERRUN."""
        if len(self.fifo) >= self.FIFO_DEPTH:
            if isr_overflow:
                self.hw_overruns += 1
            else:
                self.overflow = True
            return
        self.fifo.append((can_id, bytes(data)))
        if len(self.fifo) >= 5:
            self.warning = True
        if not self.masked:
            self.isr()

    def isr(self):
        """The receive interrupt: pending while a frame waits, so it runs again after the
        handler returns for as long as the FIFO is not empty."""
        runs = 0
        while self.fifo and self.handler is not None and self.trigger & self.IRQ_RX:
            self.isr_runs += 1
            runs += 1
            assert runs <= 64, "the handler does not take frames"
            self.handler(self)

    def unmask(self):
        self.masked = False
        self.isr()

    def go_state(self, state):
        worse = state > self.state_
        self.state_ = state
        if worse and self.handler is not None and self.trigger & self.IRQ_STATE:
            self.handler(self)

    def wire(self):
        """The bus transmits the queued frames (not while bus-off)."""
        if self.state_ != self.STATE_BUS_OFF:
            self.wire_log.extend(self.queue)
            self.queue = []

    # -- the machine.CAN API
    def irq(self, handler=None, trigger=0, hard=False):
        if handler is not None or trigger:
            self.handler, self.trigger, self.hard = handler, trigger, hard
        return self                       # (the driver returns its irq object)

    def send(self, can_id, data, flags=0):
        if len(self.queue) >= self.TX_QUEUE_LEN:
            return None
        self.queue.append((can_id, bytes(data), flags))
        return len(self.queue) - 1

    def recv(self, arg=None):
        errs = (self.RECV_ERR_FULL if self.warning else 0) | (
            self.RECV_ERR_OVERRUN if self.overflow else 0)
        if not self.fifo:
            return None
        can_id, data = self.fifo.pop(0)
        self.warning = self.overflow = False
        mv = arg[1]
        mv[0:len(data)] = data
        arg[0] = can_id
        arg[2] = 0
        arg[3] = errs
        return arg

    def state(self):
        return self.state_

    def get_counters(self, lst=None):
        lst = lst if lst is not None else [0] * 8
        lst[5] = len(self.queue)
        lst[6] = int(bool(self.fifo))
        lst[7] = self.hw_overruns
        return lst

    def restart(self):
        self.restarts += 1
        self.queue = []
        self.fifo = []
        self.hw_overruns = 0


class FakeI2C:
    def __init__(self, i2c_id, freq=400000):
        self.i2c_id = i2c_id
        self.freq = freq
        self.regs = {}
        self.sample = bytes(14)
        self.fail = False

    def writeto_mem(self, addr, reg, data):
        if self.fail:
            raise OSError(19)
        self.regs[reg] = bytes(data)

    def readfrom_mem_into(self, addr, reg, buf):
        if self.fail:
            raise OSError(5)
        assert addr == 0x68 and reg == 0x3B and len(buf) == 14
        buf[:] = self.sample


CLOCK_MS = [0]          # time.ticks_ms() of the fake MicroPython


@pytest.fixture
def mp_board(monkeypatch):
    machine = types.ModuleType("machine")
    machine.CAN = FakeCAN
    machine.I2C = FakeI2C
    machine.UART = None
    mp = types.ModuleType("micropython")
    mp.kbd_intr = lambda c: None
    mp.const = lambda x: x
    mp.native = lambda f: f
    mp.viper = lambda f: f
    monkeypatch.setitem(sys.modules, "machine", machine)
    monkeypatch.setitem(sys.modules, "micropython", mp)
    monkeypatch.setattr("time.sleep_ms", lambda ms: None, raising=False)
    monkeypatch.setattr("time.ticks_us", lambda: 123456789, raising=False)
    monkeypatch.setattr("time.ticks_ms", lambda: CLOCK_MS[0], raising=False)
    CLOCK_MS[0] = 5000
    sys.modules.pop("firmware_py.boards.micropython_teensy41", None)
    mod = importlib.import_module("firmware_py.boards.micropython_teensy41")
    yield mod
    sys.modules.pop("firmware_py.boards.micropython_teensy41", None)


def _feedback(esc_id, count):
    """A C610 feedback frame (angle ``count``, 0 rpm, 0 mA)."""
    return 0x200 + esc_id, struct.pack(">HhhH", count, 0, 0, 0)


def test_mp_can_bus_basics(mp_board):
    bus = mp_board.CanBus(1)
    can = FakeCAN.instances[-1]
    assert can.cid == 1 and can.bitrate == 1000000
    assert can.filters == ((0x200, 0x7F0, 0),)
    assert can.hard is True and can.trigger == FakeCAN.IRQ_RX | FakeCAN.IRQ_STATE
    assert bus.send(0x200, bytes(8)) is True and can.queue[-1] == (0x200, bytes(8), 0)
    assert bus.recv() is None
    can.arrive(0x203, b"\x1f\xff\xff\x9c\x01\xf4\x00\x00")
    fr = bus.recv()
    assert fr[0] == 0x203 and bytes(fr[1]) == b"\x1f\xff\xff\x9c\x01\xf4\x00\x00"
    assert bus.recv() is None
    # the core decodes it unchanged (reused buffer, list result)
    from firmware_py import c610
    m = c610.MotorArray()
    can.arrive(0x203, b"\x1f\xff\xff\x9c\x01\xf4\x00\x00")
    assert m.drain(1, bus, 8) == 1 and m.total[8] == 8191


def test_mp_full_transmit_queue(mp_board):
    bus = mp_board.CanBus(1)
    can = FakeCAN.instances[-1]
    for _ in range(FakeCAN.TX_QUEUE_LEN):
        assert bus.send(0x200, bytes(8))
    assert bus.send(0x1FF, bytes(8)) is False
    assert bus.tx_full == 1 and bus.tx_errors == 0 and can.restarts == 0
    can.wire()
    assert bus.send(0x1FF, bytes(8)) is True


def test_mp_bus_off_detected_by_state_not_by_send(mp_board):
    """send() returns a mailbox index even while bus-off: the state interrupt and state()
    tell. No frame is queued while bus-off; restart() runs at most every 100 ms."""
    bus = mp_board.CanBus(1)
    can = FakeCAN.instances[-1]
    assert bus.send(0x200, b"\x11" * 8)
    can.go_state(FakeCAN.STATE_BUS_OFF)
    assert bus.send(0x200, b"\x22" * 8) is False
    assert bus.send(0x1FF, b"\x22" * 8) is False
    assert bus.tx_errors == 2 and bus.tx_full == 0
    assert can.restarts == 1 and can.queue == []      # the stale frame was cancelled
    CLOCK_MS[0] += 60
    assert bus.send(0x200, bytes(8)) is False and can.restarts == 1
    CLOCK_MS[0] += 50
    assert bus.send(0x200, bytes(8)) is False and can.restarts == 2
    assert bus.restarts == 2 and bus.tx_errors == 4
    can.go_state(FakeCAN.STATE_ACTIVE)                # the controller recovered
    assert bus.send(0x200, b"\x33" * 8) is True and can.queue == [(0x200, b"\x33" * 8, 0)]
    can.wire()
    assert can.wire_log == [(0x200, b"\x33" * 8, 0)]


def test_mp_bus_off_without_interrupts(mp_board):
    """rx_irq=False: the mailboxes fill while bus-off; the None then reads state()."""
    bus = mp_board.CanBus(2, rx_irq=False)
    can = FakeCAN.instances[-1]
    assert can.handler is None
    can.go_state(FakeCAN.STATE_BUS_OFF)
    sent = 0
    while bus.send(0x200, bytes(8)):
        sent += 1
    assert sent == FakeCAN.TX_QUEUE_LEN
    assert bus.tx_errors == 1 and bus.tx_full == 0 and can.restarts == 1 and can.queue == []
    assert bus.send(0x200, bytes(8)) is False and bus.tx_errors == 2   # still bus-off


def test_mp_late_tick_loses_no_frame(mp_board):
    """Six C610s keep sending while the core is busy for 5 ms (30 frames, the FIFO holds
    6): the interrupt moves each into the ring, and the next drain gets all of them."""
    from firmware_py import c610
    bus = mp_board.CanBus(1)
    can = FakeCAN.instances[-1]
    m = c610.MotorArray()
    for tick in range(5):
        for esc in range(1, 7):
            can.arrive(*_feedback(esc, 1000 + 100 * tick + esc))
    assert len(can.fifo) == 0 and can.isr_runs == 30
    assert m.drain(0, bus, 64) == 30
    assert [m.total[j] for j in range(6)] == [1000 + 400 + esc for esc in range(1, 7)]
    assert bus.rx_dropped == 0 and bus.rx_overruns() == 0
    # more than the ring holds (63 frames, ~10 ms): the excess is counted, not silent
    for k in range(70):
        can.arrive(*_feedback(1 + k % 6, k))
    assert m.drain(0, bus, 64) == 63 and bus.rx_dropped == 7


def test_mp_interrupt_held_off_then_every_waiting_frame_taken(mp_board):
    """Interrupts masked while 5 frames arrive (fewer than the FIFO holds): one interrupt
    per frame once unmasked, all in the ring, in order."""
    bus = mp_board.CanBus(1)
    can = FakeCAN.instances[-1]
    can.masked = True
    for k in range(5):
        can.arrive(*_feedback(1 + k, 10 + k))
    assert bus.recv() is None and len(can.fifo) == 5
    can.unmask()
    assert can.fifo == [] and can.isr_runs == 5
    got = []
    while True:
        fr = bus.recv()
        if fr is None:
            break
        got.append(((fr[1][0] << 8) | fr[1][1], fr[0]))
    assert got == [(10 + k, 0x201 + k) for k in range(5)]
    assert bus.rx_overruns() == 0 and bus.rx_dropped == 0
    # held off for 8 frames (e.g. a flash write): the hardware keeps 6, 2 are counted lost
    can.masked = True
    for k in range(8):
        can.arrive(*_feedback(1 + k % 6, k))
    can.unmask()
    n = 0
    while bus.recv() is not None:
        n += 1
    assert n == 6 and bus.rx_overruns() == 2 and bus.rx_dropped == 0


def test_mp_interrupt_during_a_drain(mp_board):
    """Frames arriving while the core decodes (between two recv calls) neither overwrite
    the frame in hand nor get lost."""
    bus = mp_board.CanBus(1)
    can = FakeCAN.instances[-1]
    can.arrive(*_feedback(1, 111))
    got = []
    for k in range(20):
        fr = bus.recv()
        if fr is None:
            break
        count_before = (fr[1][0] << 8) | fr[1][1]
        can.arrive(*_feedback(2, 200 + k))           # the ISR runs here
        assert ((fr[1][0] << 8) | fr[1][1]) == count_before
        got.append(count_before)
        if k == 5:
            break
    assert got == [111, 200, 201, 202, 203, 204]
    assert bus.ring.waiting() >= 1 and bus.rx_dropped == 0


def test_mp_polling_counts_only_overruns(mp_board):
    """Without interrupts the FIFO's 6 frames are all a late tick finds: the lost ones
    are counted as overruns; RECV_ERR_FULL ("nearly full", nothing lost) is not."""
    from firmware_py import c610
    bus = mp_board.CanBus(1, rx_irq=False)
    can = FakeCAN.instances[-1]
    m = c610.MotorArray()
    for esc in range(1, 6):                          # 5 waiting: the warning flag
        can.arrive(*_feedback(esc, esc))
    assert m.drain(0, bus, 64) == 5 and bus.rx_overruns() == 0
    for k in range(10):                               # 4 lost in the hardware
        can.arrive(*_feedback(1 + k % 6, k))
    assert m.drain(0, bus, 64) == 6 and bus.rx_overruns() == 4
    for k in range(7):                                # overflow seen by recv first
        can.arrive(*_feedback(1 + k % 6, k), isr_overflow=False)
    assert m.drain(0, bus, 64) == 6 and bus.rx_overruns() == 5
    # restart() clears the driver's counter: the backend keeps the total
    can.go_state(FakeCAN.STATE_BUS_OFF)
    while bus.send(0x200, bytes(8)):
        pass
    assert can.restarts == 1 and bus.rx_overruns() == 5


def test_mp_uart_off_the_can_pins(mp_board, monkeypatch):
    """Teensy 4.1 under MicroPython (boards/TEENSY41: MICROPY_HW_UART_INDEX and
    pins.csv): UART(n) -> LPUART -> (TX pin, RX pin). The default must avoid CAN1
    (22/23), CAN2 (1/0) and CAN3 (31/30)."""
    uart_pins = {1: (1, 0), 2: (8, 7), 3: (14, 15), 4: (17, 16), 5: (20, 21),
                 6: (24, 25), 7: (29, 28), 8: (35, 34)}
    can_pins = {22, 23, 1, 0, 31, 30}
    opened = []

    class FakeUART:
        def __init__(self, uart_id, baudrate, **kw):
            opened.append((uart_id, baudrate, kw))

    monkeypatch.setattr(sys.modules["machine"], "UART", FakeUART)
    monkeypatch.setattr(mp_board, "select", FakeSelect)
    mp_board.open_board(host="uart", imu=False)
    uart_id = opened[-1][0]
    assert not set(uart_pins[uart_id]) & can_pins, uart_pins[uart_id]
    assert set(uart_pins[1]) & can_pins                 # the old default collided


# ---- MicroPython host streams: fake stdin/stdout/UART with the drivers' rules -----------

class FakeSelect:
    """select.poll over the fakes' ``ready(flags)``."""
    POLLIN, POLLOUT = 1, 4

    class _Poll:
        def __init__(self):
            self.entries = []

        def register(self, obj, flags):
            self.entries.append((obj, flags))

        def ipoll(self, timeout=-1):
            assert timeout == 0, "a poll that may wait"
            for obj, flags in self.entries:
                if obj.ready(flags):
                    yield (obj, flags)

    @classmethod
    def poll(cls):
        return cls._Poll()


class UsbCdcFifo:
    """The mimxrt USB CDC (shared/tinyusb/mp_usbd_cdc.c) as stdio sees it: POLLOUT while
    at least one byte of the 512 B transmit FIFO is free; a write that does not fit waits
    for the host (here: records the would-be block and writes what fits); stdin: POLLIN
    while a byte waits, ``readinto`` blocks until the buffer is full."""

    def __init__(self, size=512):
        self.size = size
        self.tx = bytearray()
        self.blocked = 0
        self.rx = bytearray()
        self.reads = 0

    def ready(self, flags):
        if flags & FakeSelect.POLLIN:
            return bool(self.rx)
        return len(self.tx) < self.size

    def write(self, data):
        data = bytes(data)
        room = self.size - len(self.tx)
        if len(data) > room:
            self.blocked += 1
            data = data[:room]
        self.tx.extend(data)
        return len(data)

    def readinto(self, buf):
        assert len(self.rx) >= len(buf), "stdin.buffer.readinto would block"
        self.reads += 1
        n = len(buf)
        buf[:] = self.rx[:n]
        del self.rx[:n]
        return n


@pytest.fixture
def usb(mp_board, monkeypatch):
    port = UsbCdcFifo()
    stdin = types.SimpleNamespace(buffer=port, ready=port.ready)
    stdout = types.SimpleNamespace(buffer=port, ready=port.ready)
    fake_sys = types.SimpleNamespace(stdin=stdin, stdout=stdout)
    monkeypatch.setattr(mp_board, "sys", fake_sys)
    monkeypatch.setattr(mp_board, "select", FakeSelect)
    # the reads go through the kernel's Python reference (CPython has no pupper_kernels)
    assert mp_board.stdin_read_into is stdin_read.stdin_read_into
    monkeypatch.setattr(stdin_read, "sys", fake_sys)
    monkeypatch.setattr(stdin_read, "select", FakeSelect)
    calls = []
    monkeypatch.setattr(sys.modules["micropython"], "kbd_intr", calls.append)
    host = mp_board.UsbSerialHost()
    return host, port, calls


def test_mp_usb_write_never_blocks_and_skips_whole_frames(usb):
    host, port, _ = usb
    frame = bytes(range(1, 256)) + bytes(31)             # 286 B, a TELEMETRY frame
    host.write(frame)
    assert bytes(port.tx) == frame and host.tx_dropped == 0
    port.tx.extend(bytes(port.size - len(port.tx)))      # the host stopped reading
    host.write(frame)
    assert port.blocked == 0 and host.tx_dropped == 1
    assert len(port.tx) == port.size                     # nothing of it went out
    del port.tx[:]                                       # the host reads again
    host.write(frame)
    assert bytes(port.tx) == frame and host.tx_dropped == 1


def test_mp_usb_read_and_the_flash_escape(usb):
    host, port, calls = usb
    assert calls == [-1]                                  # Ctrl-C off: frames hold 0x03
    assert host.read() is None
    data = b"\x7e\x03\x03\x0d\x03\x00" + bytes(range(1, 200)) + b"\x7e"
    port.rx.extend(data)
    assert host.read() == data and port.rx == bytearray()
    port.rx.extend(bytes(700))                            # capped at max_read per call
    assert len(host.read()) == 512 and len(host.read()) == 188
    # pupper flash: "\r\x03", 50 ms, "\x03" -> Ctrl-C back on, KeyboardInterrupt
    port.rx.extend(b"\r\x03")
    assert host.read() == b"\r\x03"
    CLOCK_MS[0] += 50
    port.rx.extend(b"\x03")
    with pytest.raises(KeyboardInterrupt):
        host.read()
    assert calls == [-1, 3]


def test_stdin_read_into_takes_what_waits_without_blocking(usb):
    """The kernel's reference (what a stock build runs; the C form makes the same calls):
    at most max_n and len(buf) bytes, in order, one 1-byte readinto each (the fake
    asserts none would block), 0 when nothing waits."""
    _, port, _ = usb
    buf = bytearray(8)
    assert stdin_read.stdin_read_into(buf, 8) == 0 and port.reads == 0
    port.rx.extend(b"\x7eabc\x03\r\x00")
    assert stdin_read.stdin_read_into(buf, 3) == 3 and bytes(buf[:3]) == b"\x7eab"
    assert port.reads == 3 and port.rx == bytearray(b"c\x03\r\x00")
    assert stdin_read.stdin_read_into(buf, 100) == 4 and bytes(buf[:4]) == b"c\x03\r\x00"
    assert stdin_read.stdin_read_into(buf, 8) == 0 and port.reads == 7
    port.rx.extend(bytes(range(20)))
    assert stdin_read.stdin_read_into(buf, 100) == 8 and bytes(buf) == bytes(range(8))
    assert stdin_read.stdin_read_into(buf, -1) == 0 and len(port.rx) == 12


class FakeUartDriver:
    """machine.UART on mimxrt (ports/mimxrt/machine_uart.c): ``write`` of at most txbuf
    bytes copies and returns at once when the previous transfer is done, otherwise waits
    for it (recorded); POLLOUT only while idle; ``any`` / ``readinto`` never wait."""

    def __init__(self, uart_id, baudrate, timeout=None, rxbuf=None, txbuf=None):
        self.uart_id, self.baudrate, self.timeout, self.txbuf = uart_id, baudrate, timeout, txbuf
        self.busy = False
        self.blocked = 0
        self.out = bytearray()
        self.rx = bytearray()
        self.writes = 0
        self.waited = 0

    def ready(self, flags):
        return not self.busy

    def write(self, data, nbytes=None):
        data = bytes(data) if nbytes is None else bytes(data)[:nbytes]
        assert len(data) <= self.txbuf
        if self.busy:
            self.blocked += 1
        self.out.extend(data)
        self.busy = True
        self.writes += 1
        return len(data)

    def any(self):
        return len(self.rx)

    def readinto(self, buf, nbytes=None):
        """Waits timeout_char (>= 1 ms, recorded) when fewer than asked for come."""
        want = len(buf) if nbytes is None else nbytes
        n = min(want, len(self.rx))
        if n < want:
            self.waited += 1
        buf[:n] = self.rx[:n]
        del self.rx[:n]
        return n


def test_mp_uart_host_whole_frames_never_waiting(mp_board, monkeypatch):
    monkeypatch.setattr(sys.modules["machine"], "UART", FakeUartDriver)
    monkeypatch.setattr(mp_board, "select", FakeSelect)
    host = mp_board.UartHost()
    uart = host.uart
    assert uart.uart_id == 2 and uart.timeout == 0
    host.write(b"\x7eack\x7e")                          # idle: out at once
    host.write(b"\x7etelemetry\x7e")                    # busy: staged, not waiting
    assert bytes(uart.out) == b"\x7eack\x7e" and uart.blocked == 0
    uart.busy = False                                     # transfer done
    assert host.read() is None                            # read() flushes the stage
    assert bytes(uart.out) == b"\x7eack\x7e\x7etelemetry\x7e" and uart.writes == 2
    host.write(bytes(1000))                               # stage 1024: fits
    host.write(bytes(100))                                # does not: skipped whole
    assert host.tx_dropped == 1 and uart.blocked == 0
    uart.busy = False
    host.write(b"\x7ex\x7e")
    assert len(uart.out) == 3 + 2 + 9 + 2 + 1000 + 3 and uart.blocked == 0
    uart.rx.extend(b"\x7eabc\x7e")
    assert host.read() == b"\x7eabc\x7e" and uart.waited == 0
    uart.rx.extend(bytes(1500))                           # more than the buffer: two reads
    assert len(host.read()) == 1024 and len(host.read()) == 476 and host.read() is None
    assert uart.waited == 0


def test_mp_mpu6050_scaling_bias_axes(mp_board):
    imu = mp_board.Mpu6050(0, calibrate_samples=0, every=2)
    i2c = imu.i2c
    assert i2c.regs[0x1B] == b"\x08" and i2c.regs[0x1C] == b"\x08" and i2c.regs[0x1A] == b"\x03"
    # accel z = 8192 LSB = 1 g; gyro x = 655 LSB = 10 deg/s; gyro z = -131 LSB = -2 deg/s
    i2c.sample = struct.pack(">hhhhhhh", 0, -4096, 8192, 0, 655, 0, -131)
    out = [0.0] * 6
    assert imu.read(out) is False            # every 2nd call
    assert imu.read(out) is True
    assert abs(out[5] - 9.80665) < 1e-9 and abs(out[4] + 9.80665 / 2) < 1e-9
    assert abs(out[0] - math.radians(10.0)) < 1e-9 and abs(out[2] + math.radians(2.0)) < 1e-9
    # bias from a still calibration is subtracted from the gyro only
    imu2 = mp_board.Mpu6050(0, calibrate_samples=5, every=1, axes=(1, 0, 2), signs=(1, -1, 1))
    imu2.i2c.sample = struct.pack(">hhhhhhh", 100, 0, 8192, 0, 655, 0, 0)
    imu2.calibrate_gyro(3)
    imu2.i2c.sample = struct.pack(">hhhhhhh", 100, 0, 8192, 0, 655 + 655, 0, 0)
    assert imu2.read(out)
    # body x <- sensor y, body y <- -sensor x
    assert abs(out[1] + math.radians(10.0)) < 1e-9 and abs(out[0]) < 1e-12
    assert abs(out[4] + 100 * 9.80665 / 8192) < 1e-9
    imu2.i2c.fail = True
    assert imu2.read(out) is False and imu2.errors == 1


def test_mp_mpu6050_absent_raises_board_error(mp_board, monkeypatch):
    class Dead(FakeI2C):
        def writeto_mem(self, *a):
            raise OSError(19)
    monkeypatch.setattr(sys.modules["machine"], "I2C", Dead)
    with pytest.raises(mp_board.BoardError, match="0x68"):
        mp_board.Mpu6050(0)


def test_file_store_atomic_replace(mp_board, tmp_path, monkeypatch):
    path = str(tmp_path / "pupper" / "config.bin")
    st = mp_board.FileStore(path)
    assert st.load() is None
    assert st.save(b"one") and st.load() == b"one"
    assert st.save(b"two") and st.load() == b"two"
    assert not os.path.exists(path + ".new")
    # FAT: rename onto an existing file fails -> remove, then rename
    real = os.rename

    def fat_rename(a, b):
        if os.path.exists(b):
            raise OSError(17, "exists")
        real(a, b)
    monkeypatch.setattr(os, "rename", fat_rename)
    assert st.save(b"three") and st.load() == b"three"
    # an unwritable place: False, never an exception
    bad = mp_board.FileStore(str(tmp_path / "missing-dir" / "x" / "config.bin"))
    assert bad.save(b"x") is False


def test_mp_open_board_without_imu(mp_board, monkeypatch):
    class Dead(FakeI2C):
        def writeto_mem(self, *a):
            raise OSError(19)
    monkeypatch.setattr(sys.modules["machine"], "I2C", Dead)

    class FakeSerial:
        def __init__(self, *a, **k):
            pass
    monkeypatch.setattr(mp_board, "UsbSerialHost", FakeSerial)
    b = mp_board.open_board(config_path="pupper/config.bin")
    assert len(b.buses) == 2 and b.imu is None and b.name == "teensy4-micropython"
    assert b.now_us() == 123456789 & 0x3FFFFFFF


# ---- CircuitPython backend with fake canio / usb_cdc / board ------------------------------

class FakeCanio:
    """canio as CircuitPython's mimxrt10xx port (common-hal/canio) behaves: ``send``
    raises ValueError when every transmit buffer is busy, OSError(ENODEV) while bus-off,
    OSError(EIO) when the transfer fails; ``restart()`` waits (up to 100 ms) for the bus to
    recover, and ``auto_restart=True`` does so before every send; the listener's
    ``in_waiting()`` is 1 while the 6-frame FIFO holds a frame, and ``receive()`` with
    timeout 0 on an empty FIFO spins until the next millisecond tick (counted in
    ``spins``); each ``receive`` makes a new Message."""

    class BusState:
        ERROR_ACTIVE, ERROR_WARNING, ERROR_PASSIVE, BUS_OFF = 0, 1, 2, 3

    class Match:
        def __init__(self, id, mask=None, extended=False):
            self.id, self.mask = id, mask

    class Message:
        def __init__(self, id, data):
            self.id, self.data = id, bytes(data)

    class Listener:
        def __init__(self, timeout):
            self.fifo = []
            self.timeout = timeout
            self.spins = 0
            self.fail_next = False

        def in_waiting(self):
            return 1 if self.fifo else 0

        def receive(self):
            if not self.fifo:
                self.spins += 1              # busy-waits until the ms tick, then None
                return None
            if self.fail_next:
                self.fail_next = False
                raise OSError(5, "EIO")
            m = self.fifo.pop(0)
            return FakeCanio.Message(m[0], m[1])

    class CAN:
        TX_BUFFERS = 8

        def __init__(self, tx, rx, baudrate=250000, auto_restart=False):
            self.tx, self.rx, self.baudrate, self.auto_restart = tx, rx, baudrate, auto_restart
            self.pending = []
            self.wire_log = []
            self.state = FakeCanio.BusState.ERROR_ACTIVE
            self.fail_next = False
            self.restarts = 0
            self.blocked_ms = 0

        def listen(self, matches=None, timeout=10):
            self.matches = matches
            self.listener = FakeCanio.Listener(timeout)
            return self.listener

        def arrive(self, can_id, data):
            if len(self.listener.fifo) < 6:
                self.listener.fifo.append((can_id, bytes(data)))

        def restart(self):
            self.restarts += 1
            if self.state == FakeCanio.BusState.BUS_OFF:
                self.blocked_ms += 100       # the bus did not come back within 100 ms

        def send(self, msg):
            if self.auto_restart:
                self.restart()
            if self.state == FakeCanio.BusState.BUS_OFF:
                raise OSError(19, "ENODEV")
            if len(self.pending) >= self.TX_BUFFERS:
                raise ValueError("Unable to send CAN Message: all Tx message buffers are busy")
            if self.fail_next:
                self.fail_next = False
                raise OSError(5, "EIO")
            self.pending.append((msg.id, bytes(msg.data)))

        def wire(self):
            self.wire_log.extend(self.pending)
            self.pending = []


class FakeDataPort:
    """usb_cdc.data (CircuitPython usb_cdc.Serial): ``in_waiting``, ``readinto`` (timeout
    0: what is there), ``out_waiting`` (bytes in the 512 B transmit FIFO), ``write`` with
    write_timeout 0 writing only what fits (a partial frame!), ``connected`` (DTR)."""

    def __init__(self, fifo=512):
        self.fifo = fifo
        self.inbox = bytearray()
        self.out = bytearray()
        self.timeout = None
        self.write_timeout = None
        self.connected = True
        self.reads = []

    @property
    def in_waiting(self):
        return len(self.inbox)

    @property
    def out_waiting(self):
        return len(self.out)

    def read(self, n=-1):
        raise AssertionError("read() allocates: use readinto")

    def readinto(self, buf, nbytes=None):
        assert self.timeout == 0
        n = min(len(buf) if nbytes is None else nbytes, len(self.inbox))
        buf[:n] = self.inbox[:n]
        del self.inbox[:n]
        self.reads.append(n)
        return n

    def write(self, data):
        assert self.write_timeout == 0, "a write that may wait"
        room = self.fifo - len(self.out)
        data = bytes(data)[:room]
        self.out.extend(data)
        return len(data)


@pytest.fixture
def cp_board(monkeypatch):
    canio = types.ModuleType("canio")
    canio.CAN, canio.Match, canio.Message = FakeCanio.CAN, FakeCanio.Match, FakeCanio.Message
    canio.BusState = FakeCanio.BusState
    usb_cdc = types.ModuleType("usb_cdc")
    usb_cdc.data = FakeDataPort()
    board = types.ModuleType("board")
    for name in ("D0", "D1", "D22", "D23", "SCL", "SDA"):
        setattr(board, name, name)
    for name, mod in (("canio", canio), ("usb_cdc", usb_cdc), ("board", board)):
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.setattr("time.monotonic_ns", lambda: CLOCK_MS[0] * 1000000)
    CLOCK_MS[0] = 5000
    sys.modules.pop("firmware_py.boards.circuitpython_teensy41", None)
    mod = importlib.import_module("firmware_py.boards.circuitpython_teensy41")
    yield mod
    sys.modules.pop("firmware_py.boards.circuitpython_teensy41", None)


def test_cp_can_send_and_its_exceptions(cp_board):
    bus = cp_board.CanBus("D22", "D23")
    can = bus.can
    assert can.baudrate == 1000000 and can.auto_restart is False
    assert can.listener.timeout == 0 and can.matches[0].id == 0x200
    assert can.matches[0].mask == 0x7F0
    assert bus.send(0x200, b"\x01" * 8) and can.pending[-1] == (0x200, b"\x01" * 8)
    for _ in range(FakeCanio.CAN.TX_BUFFERS - 1):
        assert bus.send(0x1FF, bytes(8))
    assert bus.send(0x1FF, bytes(8)) is False and bus.tx_full == 1          # ValueError
    can.wire()
    can.fail_next = True
    assert bus.send(0x200, bytes(8)) is False and bus.tx_errors == 1        # EIO
    assert can.restarts == 0
    can.state = FakeCanio.BusState.BUS_OFF
    assert bus.send(0x200, bytes(8)) is False                               # ENODEV
    assert bus.bus_off == 1 and bus.tx_errors == 2 and can.restarts == 1
    for _ in range(50):                       # 50 more ticks' sends within the second
        assert bus.send(0x200, bytes(8)) is False
    assert can.restarts == 1 and can.blocked_ms == 100   # not 100 ms on every send
    CLOCK_MS[0] += 1000
    assert bus.send(0x200, bytes(8)) is False and can.restarts == 2
    can.state = FakeCanio.BusState.ERROR_ACTIVE
    assert bus.send(0x200, b"\x05" * 8) and can.pending[-1] == (0x200, b"\x05" * 8)


def test_cp_recv_never_spins_and_reports_a_full_fifo(cp_board):
    from firmware_py import c610
    bus = cp_board.CanBus("D22", "D23")
    lst = bus.listener
    assert bus.recv() is None and lst.spins == 0
    bus.can.arrive(0x205, bytes(8))
    fr = bus.recv()
    assert fr[0] == 0x205 and bytes(fr[1]) == bytes(8)
    assert bus.recv() is None and lst.spins == 0
    # a late tick: 10 frames came, the FIFO kept 6 (canio reports no loss): counted
    m = c610.MotorArray()
    for k in range(10):
        bus.can.arrive(*_feedback(1 + k % 6, k))
    assert m.drain(0, bus, 64) == 6 and bus.rx_full_drains == 1 and lst.spins == 0
    bus.can.arrive(*_feedback(1, 5))
    assert m.drain(0, bus, 64) == 1 and bus.rx_full_drains == 1
    bus.can.arrive(*_feedback(1, 6))
    lst.fail_next = True
    assert bus.recv() is None and bus.rx_errors == 1                        # EIO


def test_cp_host_blocks_and_whole_frames(cp_board):
    port = sys.modules["usb_cdc"].data
    host = cp_board.UsbCdcHost()
    assert port.timeout == 0 and port.write_timeout == 0
    assert host.read() is None and port.reads == []
    port.inbox.extend(b"\x7eabc")
    assert host.read() == b"\x7eabc" and host.read() is None and port.reads == [4]
    port.inbox.extend(bytes(600))
    assert len(host.read()) == 512 and len(host.read()) == 88
    frame = bytes(range(1, 256)) + bytes(31)             # 286 B
    host.write(frame)
    assert bytes(port.out) == frame
    host.write(frame)                                    # 226 B free: skipped whole
    assert bytes(port.out) == frame and host.tx_dropped == 1
    del port.out[:]
    host.write(frame)
    host.write(b"\x7eack\x7e")
    assert bytes(port.out) == frame + b"\x7eack\x7e" and host.tx_dropped == 1


def test_cp_host_connected_is_dtr(cp_board):
    port = sys.modules["usb_cdc"].data
    host = cp_board.UsbCdcHost()
    assert host.connected() is True
    port.connected = False
    assert host.connected() is False


def test_cp_missing_canio_and_data_port(cp_board, monkeypatch):
    monkeypatch.setattr(cp_board, "canio", None)
    with pytest.raises(cp_board.BoardError, match="9.2.4"):
        cp_board.CanBus("D22", "D23")
    monkeypatch.setattr(sys.modules["usb_cdc"], "data", None)
    with pytest.raises(cp_board.BoardError, match="boot.py"):
        cp_board.UsbCdcHost()


def test_escape_ends_the_loop_with_zero_current():
    """The host stream raises KeyboardInterrupt (the flash escape) inside a tick, before
    that tick's command frames: run() sends zero current on every bus, then re-raises."""
    from firmware_py import c610, main
    from firmware_py.boards._teensy41_common import Board
    from firmware_py.interfaces import FakeBus, FakeHost

    class EscapingHost(FakeHost):
        def __init__(self):
            FakeHost.__init__(self, keep=False)
            self.reads = 0

        def read(self):
            self.reads += 1
            if self.reads == 3:
                raise KeyboardInterrupt("pupper flash")
            return None

    buses = [FakeBus(), FakeBus()]
    t = [0]

    def now_us():
        t[0] += 1000
        return t[0]
    board = Board(buses, EscapingHost(), None, None, "test", now_us)
    with pytest.raises(KeyboardInterrupt):
        main.run(board=board, period_us=1000, max_ticks=10)
    zero = c610.pack_command(0, 0, 0, 0)
    for bus in buses:
        # two whole ticks (0x200 + 0x1FF each), then the stop frames
        assert [i for i, _ in bus.sent] == [0x200, 0x1FF] * 3
        assert bus.sent[-2:] == [(0x200, zero), (0x1FF, zero)]


@pytest.mark.parametrize("irq", [True, False])
def test_mp_batch_read_hands_over_the_ring_slots_in_order(mp_board, irq):
    """recv_into (the core's batch read) gives what recv would, oldest first, into the
    core's list; frames arriving while the batch is decoded leave it intact; the core
    decodes through it (MotorArray.apply_frames)."""
    bus = mp_board.CanBus(1, rx_irq=irq)
    can = FakeCAN.instances[-1]
    frames = [None] * 64
    assert bus.recv_into(frames, 64) == 0
    for k in range(5):
        can.arrive(*_feedback(1 + k, 40 + k))
    n = bus.recv_into(frames, 64)
    assert n == 5 and [(f[0], (f[1][0] << 8) | f[1][1]) for f in frames[:5]] == [
        (0x201 + k, 40 + k) for k in range(5)]
    for k in range(5):                      # arrivals after the batch was handed over
        can.arrive(*_feedback(6, 90 + k))
    assert [(f[1][0] << 8) | f[1][1] for f in frames[:5]] == [40 + k for k in range(5)]
    assert bus.recv_into(frames, 3) == 3 and bus.recv_into(frames, 64) == 2
    assert [(f[1][0] << 8) | f[1][1] for f in frames[:2]] == [93, 94]
    from firmware_py import c610
    m = c610.MotorArray()
    can.arrive(0x203, b"\x1f\xff\xff\x9c\x01\xf4\x00\x00")
    assert m.apply_frames(1, frames, bus.recv_into(frames, 64)) == 1 and m.total[8] == 8191
