# pupper-targets: micropython-teensy4
"""Board backend: Teensy 4.0/4.1 under MicroPython (mimxrt port).

The only firmware module (with the CircuitPython one) that imports board modules. It
provides the core's injected interfaces on the real hardware. ``machine.CAN`` is in no
MicroPython release for the mimxrt port yet: it needs a build of MicroPython master
(``ports/mimxrt/machine_can.c``, the source bundle in ``../shared/micropython/``).

- ``CanBus(controller)``: ``machine.CAN`` (the port-agnostic CAN API of current
  MicroPython). Controller ids on the Teensy 4.x: ``1`` = CAN1 (CTX1 pin 22, CRX1 pin 23),
  ``2`` = CAN2 (CTX2 pin 1, CRX2 pin 0), ``3`` = CAN3 (Teensy 4.1: CTX3 pin 31, CRX3
  pin 30). 1 Mbit/s, receive filter 0x200..0x20F (the C610 feedback ids).

  Receive: the FlexCAN receive FIFO holds 6 frames, what six C610s send in 1 ms, so a
  tick that runs late (a collection, a slow command) would lose frames. A hard interrupt
  handler (``CAN.irq(ring.on_interrupt, IRQ_RX | IRQ_STATE, hard=True)``) moves each
  frame as it arrives into a ``FrameRing`` of ``ring_frames`` preallocated slots (63
  frames: 10 ms of six C610s at 1 kHz); ``recv()`` (the ring's ``take``) hands them to
  the core oldest first. It costs about 2,000 instructions per frame more than polling
  (docs/firmware.md). Counted:
  ``rx_dropped`` (the ring was full), ``rx_overruns()`` (the hardware FIFO lost frames:
  the interrupt was held off for 6 frame times, e.g. during a flash write). With
  ``rx_irq=False`` (or a driver without ``irq``) ``recv`` drains the FIFO itself, and a
  tick later than 6 frames loses the rest (counted the same way).

  Transmit: ``send(id, data)`` returns False when ``CAN.send`` returns None (the driver
  never raises on bus-off). Then, and after a state interrupt (the handler called
  without a frame), ``state()`` is read: while the controller is bus-off ``send``
  refuses at once (``tx_errors``; no stale command is
  queued for when the bus comes back) and calls ``restart()`` at most every
  ``restart_interval_ms`` (it cancels the frames still queued; FlexCAN itself leaves
  bus-off after 128 x 11 recessive bits); otherwise the queue was full (``tx_full``).
- ``UsbSerialHost``: the USB CDC serial port (the REPL's VCP, the only CDC interface of
  the stock mimxrt build) as the host byte stream. Ctrl-C is disabled
  (``micropython.kbd_intr(-1)``: frames contain 0x03); ``pupper flash`` gets back to the
  REPL with the sequence ``EscapeSequence`` recognises (``\\r\\x03``, a pause, ``\\x03``):
  ``read`` then re-enables Ctrl-C and raises KeyboardInterrupt out of the loop. Reads
  take the bytes stdin has now into a preallocated buffer, up to ``max_read`` per call,
  with ``kernels.stdin_read_into`` (stdin has no count and no non-blocking block read:
  ``stdin.buffer.read`` blocks until it has all it was asked for): the C kernel makes
  one ``mp_hal_stdio_poll`` and one ``mp_hal_stdin_rx_chr`` per byte, the Python
  reference (a stock build) one ``select.poll`` and one 1-byte ``readinto``
  (docs/firmware.md gives the cost of both). Ctrl-C is not bypassed: on mimxrt the
  interrupt character is taken out in the USB receive callback, before the ring buffer
  either form reads. The UART host reads whole chunks. Writes go to ``sys.stdout.buffer`` only while ``select.poll``
  reports it writable (POLLOUT: at least one byte free in the 512 B transmit FIFO);
  otherwise the whole frame is skipped and counted in ``tx_dropped``. POLLOUT does not
  promise room for the whole frame: a host that keeps the port open without reading can
  still hold one write up to the driver's 500 ms timeout, after which the FIFO is full
  and every later frame is skipped without waiting.
- ``UartHost(uart_id=2, baudrate)``: the alternative over a hardware UART, off the CAN
  pins: UART(2) is LPUART4 on pins 8 (TX) / 7 (RX) (UART(1) is on pins 1/0, which are
  CAN2's). Reads ``any()`` + ``readinto(buf, any())`` whole chunks (asked for more
  than waits, the driver waits ``timeout_char``, at least 1 ms); frames are staged whole in a
  preallocated buffer and handed to the UART only when its previous transfer is done
  (POLLOUT), so a write never waits; a frame that does not fit the stage is skipped and
  counted in ``tx_dropped``.
- ``Mpu6050``: the IMU, an InvenSense MPU-6050 over ``machine.I2C`` (address 0x68; on the
  Teensy 4.x ``I2C(0)`` = SDA pin 18, SCL pin 19, 400 kHz): +/-500 deg/s, +/-4 g, 44 Hz
  digital low-pass, gyro bias averaged at start-up (keep the robot still while it boots).
  One 14-byte burst read takes about 0.4 ms at 400 kHz, so it reads every ``every``-th
  call (default 4: 250 Hz) and returns False in between; the estimator integrates with
  the elapsed time. ``axes``/``signs`` map sensor axes to the body frame
  (x forward, y left, z up).
- ``FileStore(path)``: the config store, a file on the board's filesystem written
  atomically: the new contents go to ``path + ".new"``, then ``os.rename`` replaces the
  old file (atomic on littlefs, the mimxrt default; on FAT the old file is removed first).
  The default path ``pupper/config.bin`` is the one ``pupper flash`` preserves.

``open_board(**options)`` builds all of them and returns a ``Board`` for
``firmware_py.main.run``. The MPU-6050 decoding, ``FileStore``, ``FrameRing``,
``EscapeSequence`` and ``Board`` are shared with the CircuitPython backend
(``firmware_py.boards._teensy41_common``).
"""
import select
import sys
import time

import machine
import micropython

from firmware_py.boards._teensy41_common import (  # noqa: F401  (re-exported)
    TICKS_MASK, Board, BoardError, EscapeSequence, FileStore, FrameRing, Mpu6050Base,
    elapsed)
from firmware_py.kernels import stdin_read_into

# machine.CAN constants (extmod/machine_can_port.h), used when a driver lacks the names
_STATE_BUS_OFF = 4
_IRQ_RX = 1 << 1
_IRQ_STATE = 1 << 3
_RECV_ERR_OVERRUN = 1 << 1


class CanBus:
    """One CAN controller as the core's bus interface (``send`` / ``recv``)."""

    def __init__(self, controller, bitrate=1000000, ring_frames=64, rx_irq=True,
                 restart_interval_ms=100):
        if not hasattr(machine, "CAN"):
            raise BoardError("this MicroPython build has no machine.CAN (no release has it "
                             "on the mimxrt port yet: build MicroPython master with the "
                             "mimxrt machine.CAN driver, see docs/flashing.md)")
        can = machine.CAN(controller, bitrate)
        can.set_filters(((0x200, 0x7F0, 0),))
        self.can = can
        self._bus_off_state = getattr(can, "STATE_BUS_OFF", _STATE_BUS_OFF)
        # can.recv bound once here: the interrupt handler must not allocate
        self.ring = FrameRing(can.recv, ring_frames,
                              getattr(can, "RECV_ERR_OVERRUN", _RECV_ERR_OVERRUN))
        self._counters = [0] * 8          # get_counters(list) fills it in place
        self._overruns_before_restart = 0
        self.restart_interval_ms = restart_interval_ms
        self._restart_ms = 0
        self._state_alarm = False         # bus-off seen: read state() on every send
        self._empty_seen = 0              # ring.empty_interrupts (state changes) seen
        self.tx_full = 0
        self.tx_errors = 0
        self.restarts = 0
        self.irq = False
        if rx_irq and hasattr(can, "irq"):
            # one frame per interrupt: the driver's recv re-enables the receive interrupt,
            # which fires again while frames wait; an interrupt without a frame is a state
            # change (send() then reads state())
            can.irq(handler=self.ring.on_interrupt, hard=True,
                    trigger=getattr(can, "IRQ_RX", _IRQ_RX) | getattr(can, "IRQ_STATE",
                                                                      _IRQ_STATE))
            self.irq = True
            self.recv = self.ring.take    # the core's recv() is the ring's take(),
            self.recv_into = self.ring.take_into      # its batch read take_into()

    @property
    def rx_dropped(self):
        """Frames lost because the ring was full (the core did not drain for ~10 ms)."""
        return self.ring.dropped

    def rx_overruns(self):
        """Hardware FIFO overruns: the driver's own count (``get_counters()[7]``, kept by
        its interrupt) plus frames ``recv`` flagged ``RECV_ERR_OVERRUN``."""
        c = self.can.get_counters(self._counters)
        return self._overruns_before_restart + c[7] + self.ring.overruns

    def send(self, can_id, data):
        if self._state_alarm or self.ring.empty_interrupts != self._empty_seen:
            self._empty_seen = self.ring.empty_interrupts
            if self._bus_off():
                return False
        if self.can.send(can_id, data, 0) is not None:
            return True
        if not self._bus_off():
            self.tx_full += 1
        return False

    def _bus_off(self):
        """Read the controller state; while bus-off count the refused frame and restart
        (rate-limited). Returns True while bus-off."""
        if self.can.state() != self._bus_off_state:
            self._state_alarm = False
            return False
        self._state_alarm = True          # keep checking until it recovers
        self.tx_errors += 1
        now = time.ticks_ms()
        if not self.restarts or elapsed(now, self._restart_ms) >= self.restart_interval_ms:
            self._restart_ms = now
            self.restarts += 1
            # restart() cancels the queued frames and clears the driver's counters
            self._overruns_before_restart += self.can.get_counters(self._counters)[7]
            self.can.restart()
        return True

    def recv(self):
        """The next frame, [id, data (memoryview, reused), flags, errors], or None. With
        the interrupt, an instance attribute replaces this with the ring's take()."""
        ring = self.ring
        fr = ring.take()
        if fr is None and ring.fill():
            fr = ring.take()
        return fr

    def recv_into(self, frames, limit):
        """The core's batch read (``interfaces``): the frames waiting in the driver's FIFO,
        moved through the ring, into ``frames``; returns their number. With the interrupt,
        an instance attribute replaces this with the ring's take_into()."""
        ring = self.ring
        ring.fill()
        return ring.take_into(frames, limit)


def _ready(poller):
    """True if the one stream registered with ``poller`` is ready now (no waiting)."""
    for _ in poller.ipoll(0):
        return True
    return False


class UsbSerialHost:
    """The USB CDC serial port (REPL VCP) as the host byte stream."""

    def __init__(self, max_read=512):
        micropython.kbd_intr(-1)
        self._out = sys.stdout.buffer
        self._poll_out = select.poll()
        self._poll_out.register(sys.stdout, select.POLLOUT)
        self._buf = bytearray(max_read)
        self._mv = memoryview(self._buf)
        self.escape = EscapeSequence()
        self.tx_dropped = 0

    def read(self):
        n = stdin_read_into(self._buf, len(self._buf))
        if n == 0:
            return None
        if self.escape.feed(self._buf, n, time.ticks_ms()):
            micropython.kbd_intr(3)
            raise KeyboardInterrupt("pupper flash: back to the REPL")
        return bytes(self._mv[0:n])

    def write(self, data):
        if not _ready(self._poll_out):
            self.tx_dropped += 1
            return
        self._out.write(data)


class UartHost:
    """A hardware UART as the host byte stream: whole chunks in, whole frames out, never
    waiting (see the module docstring)."""

    def __init__(self, uart_id=2, baudrate=2000000, max_read=1024, stage_bytes=1024):
        self.uart = machine.UART(uart_id, baudrate, timeout=0, rxbuf=4096, txbuf=stage_bytes)
        self._buf = bytearray(max_read)
        self._mv = memoryview(self._buf)
        self._stage = bytearray(stage_bytes)
        self._stage_mv = memoryview(self._stage)
        self._staged = 0
        self._poll_out = select.poll()
        self._poll_out.register(self.uart, select.POLLOUT)
        self.tx_dropped = 0

    def _flush(self):
        n = self._staged
        if n and _ready(self._poll_out):
            self.uart.write(self._stage, n)   # the first n bytes; fits txbuf: no wait
            self._staged = 0

    def read(self):
        self._flush()
        n = self.uart.any()
        if not n:
            return None
        if n > len(self._buf):
            n = len(self._buf)
        # exactly what waits: asked for more, the driver waits timeout_char (>= 1 ms)
        n = self.uart.readinto(self._buf, n)
        if not n:
            return None
        return bytes(self._mv[0:n])

    def write(self, data):
        n = len(data)
        k = self._staged
        if k + n > len(self._stage):
            self.tx_dropped += 1
        else:
            self._stage_mv[k:k + n] = data
            self._staged = k + n
        self._flush()


class Mpu6050(Mpu6050Base):
    """InvenSense MPU-6050 over ``machine.I2C`` as the core's IMU interface (``read(out)``)."""

    def __init__(self, i2c_id=0, freq=400000, addr=0x68, every=4, axes=(0, 1, 2),
                 signs=(1, 1, 1), calibrate_samples=200):
        self.i2c = machine.I2C(i2c_id, freq=freq)
        self._read_regs = self.i2c.readfrom_mem_into
        self._init_state(addr, every, axes, signs)
        try:
            w = self.i2c.writeto_mem
            for reg, val in self.SETUP:
                w(addr, reg, bytes((val,)))
                if reg == 0x6B and val == 0x00:
                    time.sleep_ms(50)     # let it wake before the clock switch
        except OSError as e:
            raise BoardError("MPU-6050 not answering at 0x%02x on I2C(%d): %s" % (addr, i2c_id, e))
        if calibrate_samples:
            self.calibrate_gyro(calibrate_samples)

    def _pause(self):
        time.sleep_ms(2)


def now_us():
    """Microseconds, wrapping at 2^30 (``time.ticks_us``)."""
    return time.ticks_us() & TICKS_MASK


def open_board(can_ids=(1, 2), host="usb", uart_id=2, baudrate=2000000, imu=True,
               i2c_id=0, imu_every=4, imu_axes=(0, 1, 2), imu_signs=(1, 1, 1),
               config_path="pupper/config.bin", can_rx_irq=True):
    """Build the Teensy 4.x board. An absent IMU is reported and left out (the core then
    runs without attitude: quaternion stays at identity, no IMU_ERROR). ``can_rx_irq``:
    receive CAN frames by interrupt (lossless, ~2,000 more instructions per frame than
    polling; see ``CanBus``)."""
    buses = [CanBus(i, rx_irq=can_rx_irq) for i in can_ids]
    link = UsbSerialHost() if host == "usb" else UartHost(uart_id, baudrate)
    sensor = None
    if imu:
        try:
            sensor = Mpu6050(i2c_id, every=imu_every, axes=imu_axes, signs=imu_signs)
        except BoardError as e:
            print("pupper: no IMU: %s" % e)
    return Board(buses, link, sensor, FileStore(config_path), "teensy4-micropython", now_us)
