# pupper-targets: circuitpython
"""Board backend: Teensy 4.x under CircuitPython.

The only firmware module (with the MicroPython one) that imports CircuitPython's board
modules:

- ``CanBus(tx, rx)``: ``canio.CAN(tx=..., rx=..., baudrate=1000000)`` (canio is in the
  CircuitPython releases for the Teensy 4.1 since 9.2.4) with one ``Listener``
  (``can.listen(matches=[canio.Match(0x200, mask=0x7F0)], timeout=0)``: the C610
  feedback ids). Default pins: CAN1 = ``board.D22`` (CTX1) / ``board.D23`` (CRX1), CAN2 =
  ``board.D1`` (CTX2) / ``board.D0`` (CRX2).

  canio's failures are exceptions, each counted and turned into ``send`` -> False: a
  full transmit queue raises ValueError (``tx_full``), bus-off OSError(ENODEV)
  (``tx_errors``, then ``restart()`` at most every ``restart_interval_ms``: it blocks
  until the bus recovers or 100 ms pass, so it is not left to ``auto_restart=True``,
  which would block every send while bus-off), a failed transfer OSError(EIO)
  (``tx_errors``). One ``canio.Message`` per bus is reused for every send.

  ``recv`` asks ``Listener.in_waiting()`` first: ``receive()`` with timeout 0 busy-waits
  until the next millisecond tick when nothing is queued. canio has no interrupt for
  Python code and exposes only the 6-frame hardware FIFO, so a tick later than six
  frames loses frames and nothing reports it; ``rx_full_drains`` counts the drains that
  took 6 or more frames (the FIFO was full: frames may have been lost). Each
  ``receive()`` allocates a Message (canio's API).
- ``UsbCdcHost``: ``usb_cdc.data``, the second USB CDC interface (the console stays on
  the first), as the host byte stream: ``in_waiting`` + ``readinto`` a preallocated
  buffer; a frame is written only when it fits the transmit FIFO whole (``tx_fifo_bytes``
  (512 at USB high speed, TinyUSB's default) minus ``out_waiting``) with
  ``write_timeout = 0``, otherwise skipped and counted in ``tx_dropped``.
  ``connected()`` is ``usb_cdc.data.connected``: True while the host holds DTR (the
  port is open). The data interface must be enabled in ``boot.py``::

      import usb_cdc
      usb_cdc.enable(console=True, data=True)

- ``Mpu6050``: the same MPU-6050 IMU as the MicroPython backend over ``busio.I2C``
  (``board.SCL`` / ``board.SDA``, pins 19 / 18).
- ``FileStore``: a file on the CIRCUITPY drive, replaced atomically like the MicroPython
  one. The firmware can only write it after ``storage.remount("/", readonly=False)`` in
  ``boot.py`` (and then the host computer cannot write the drive); otherwise ``save``
  returns False and SET_CONFIG with persist=1 is NACKed.

The MPU-6050 decoding, ``FileStore`` and ``Board`` are shared with the MicroPython backend
(``firmware_py.boards._teensy41_common``).

CircuitPython has no native emitter: the image builder strips ``@micropython.native``;
the same code then runs as bytecode.
"""
import time

import board
import usb_cdc

from firmware_py.boards._teensy41_common import (  # noqa: F401  (re-exported)
    TICKS_MASK, Board, BoardError, FileStore, Mpu6050Base, elapsed)

try:
    import canio
except ImportError:          # reported by CanBus with the reason
    canio = None

_ENODEV = 19                 # canio's bus-off OSError (MP_ENODEV)
_FIFO_FRAMES = 6             # the FlexCAN receive FIFO


def _ticks_ms():
    return (time.monotonic_ns() // 1000000) & TICKS_MASK


class CanBus:
    """One canio controller as the core's bus interface (``send`` / ``recv``)."""

    def __init__(self, tx, rx, baudrate=1000000, restart_interval_ms=1000):
        if canio is None:
            raise BoardError("this CircuitPython build has no canio module (the Teensy 4.1 "
                             "builds have it since CircuitPython 9.2.4: update, or use "
                             "MicroPython with machine.CAN)")
        self.can = canio.CAN(tx=tx, rx=rx, baudrate=baudrate, auto_restart=False)
        self.listener = self.can.listen(matches=[canio.Match(0x200, mask=0x7F0)], timeout=0)
        self._msg = canio.Message(id=0x200, data=bytes(8))
        self._frame = [0, b""]            # recv's result, reused: [id, data]
        self._drained = 0                 # frames taken since recv last returned None
        self.restart_interval_ms = restart_interval_ms
        self._restart_ms = 0
        self.tx_full = 0
        self.tx_errors = 0
        self.bus_off = 0
        self.restarts = 0
        self.rx_errors = 0
        self.rx_full_drains = 0

    def send(self, can_id, data):
        msg = self._msg
        msg.id = can_id
        msg.data = data
        try:
            self.can.send(msg)
            return True
        except ValueError:                # every transmit buffer busy
            self.tx_full += 1
        except OSError as e:
            self.tx_errors += 1
            if e.args and e.args[0] == _ENODEV:
                self.bus_off += 1
                self._restart()
        return False

    def _restart(self):
        now = _ticks_ms()
        if self.restarts and elapsed(now, self._restart_ms) < self.restart_interval_ms:
            return
        self._restart_ms = now
        self.restarts += 1
        self.can.restart()                # waits up to 100 ms for the bus to recover

    def recv(self):
        lst = self.listener
        m = None
        if lst.in_waiting():
            try:
                m = lst.receive()
            except OSError:               # EIO: the FIFO read failed
                self.rx_errors += 1
        if m is None:
            if self._drained >= _FIFO_FRAMES:
                self.rx_full_drains += 1
            self._drained = 0
            return None
        self._drained += 1
        f = self._frame
        f[0] = m.id
        f[1] = m.data
        return f


class UsbCdcHost:
    """``usb_cdc.data`` as the host byte stream (whole frames or none; see above)."""

    def __init__(self, max_read=512, tx_fifo_bytes=512):
        port = usb_cdc.data
        if port is None:
            raise BoardError("usb_cdc.data is disabled: add usb_cdc.enable(console=True, "
                             "data=True) to boot.py")
        port.timeout = 0
        port.write_timeout = 0
        self.port = port
        self.tx_fifo_bytes = tx_fifo_bytes
        self._buf = bytearray(max_read)
        self._mv = memoryview(self._buf)
        self.tx_dropped = 0

    def read(self):
        port = self.port
        n = port.in_waiting
        if not n:
            return None
        if n > len(self._buf):
            n = len(self._buf)
        n = port.readinto(self._buf, n)
        if not n:
            return None
        return bytes(self._mv[0:n])

    def write(self, data):
        port = self.port
        if len(data) > self.tx_fifo_bytes - port.out_waiting:
            self.tx_dropped += 1
            return
        port.write(data)

    def connected(self):
        """True while the host holds DTR on the data port (the port is open)."""
        return self.port.connected


class Mpu6050(Mpu6050Base):
    """MPU-6050 over busio.I2C; same set-up, scaling and axis mapping as the MicroPython one."""

    def __init__(self, i2c=None, addr=0x68, every=4, axes=(0, 1, 2), signs=(1, 1, 1),
                 calibrate_samples=200):
        import busio
        self.i2c = i2c if i2c is not None else busio.I2C(board.SCL, board.SDA, frequency=400000)
        self._init_state(addr, every, axes, signs)
        self._reg = bytearray(1)
        for reg, val in self.SETUP:
            self._write(reg, val)
            time.sleep(0.01)
        if calibrate_samples:
            self.calibrate_gyro(calibrate_samples)

    def _write(self, reg, val):
        while not self.i2c.try_lock():
            pass
        try:
            self.i2c.writeto(self.addr, bytes((reg, val)))
        except OSError as e:
            raise BoardError("MPU-6050 not answering at 0x%02x: %s" % (self.addr, e))
        finally:
            self.i2c.unlock()

    def _read_regs(self, addr, reg, buf):
        while not self.i2c.try_lock():
            pass
        try:
            self._reg[0] = reg
            self.i2c.writeto_then_readfrom(addr, self._reg, buf)
        finally:
            self.i2c.unlock()


def now_us():
    """Microseconds, wrapping at 2^30 (from ``time.monotonic_ns``)."""
    return (time.monotonic_ns() // 1000) & TICKS_MASK


def open_board(can_pins=None, imu=True, config_path="pupper/config.bin"):
    """Build the board; ``can_pins`` is a sequence of (tx, rx) pin pairs, one per bus."""
    if can_pins is None:
        can_pins = ((board.D22, board.D23), (board.D1, board.D0))
    buses = [CanBus(tx, rx) for tx, rx in can_pins]
    sensor = None
    if imu:
        try:
            sensor = Mpu6050()
        except (BoardError, OSError, ValueError) as e:
            print("pupper: no IMU: %s" % e)
    return Board(buses, UsbCdcHost(), sensor, FileStore(config_path), "teensy4-circuitpython",
                 now_us)
