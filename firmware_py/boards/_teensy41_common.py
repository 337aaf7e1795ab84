# pupper-targets: micropython-teensy4, circuitpython
"""What the two Teensy 4.x backends share (``micropython_teensy41``,
``circuitpython_teensy41``), free of board runtime imports: each backend stays the only
importer of its runtime (machine / canio, usb_cdc, board, busio).

- ``BoardError``, ``TICKS_MASK`` (``now_us`` wraps at 2^30), ``elapsed(now, then)``;
- ``FrameRing``: received CAN frames between a driver and the core, filled by an
  interrupt handler (MicroPython ``machine.CAN.irq``) or by the consumer itself;
- ``EscapeSequence``: recognises ``pupper flash``'s interrupt on a byte stream that
  carries binary frames (where a lone Ctrl-C cannot be allowed to stop the firmware);
- ``Mpu6050Base``: the MPU-6050 set-up table, sample decoding (+/-500 deg/s, +/-4 g), gyro
  bias, axis mapping and the decimated ``read(out)``. A backend subclass writes ``SETUP``
  over its I2C API and provides ``_read_regs(addr, reg, buf)`` (fill ``buf`` from
  consecutive registers starting at ``reg``: MicroPython's ``I2C.readfrom_mem_into``);
- ``FileStore(path)``: the config store, a file replaced atomically;
- ``Board``: what ``firmware_py.main.run`` needs.
"""
import os

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

TICKS_MASK = 0x3FFFFFFF


class BoardError(Exception):
    """The hardware is missing or refuses its configuration."""


def elapsed(now, then):
    """``now - then`` for counters that wrap at 2^30 (``time.ticks_ms``/``ticks_us``)."""
    return (now - then) & TICKS_MASK


class FrameRing:
    """Received CAN frames in a single-producer / single-consumer ring of ``slots``
    preallocated ``[id, data, flags, errors]`` lists (``data`` a memoryview of 8 bytes),
    the form ``machine.CAN.recv(list)`` fills in place, so neither side allocates.

    The producer takes frames from ``recv(slot)`` (the driver; None when it has none):
    ``on_interrupt(can)`` is a hard interrupt handler that moves one frame per interrupt
    (an interrupt without a frame is counted in ``empty_interrupts``: for machine.CAN it
    was a state change); ``fill()`` moves all there are (a consumer without interrupts).
    ``take()`` (the consumer) returns the oldest frame or None; ``take_into(frames,
    limit)`` puts up to ``limit`` of the oldest into the caller's list in one call (the
    core's batch read, ``recv_into``). Each side writes only its own index, so the
    producer may run between any two bytecodes of the consumer. The slots ``take`` /
    ``take_into`` handed out stay the consumer's until its next call (the core decodes
    them before asking again), so an interrupt never overwrites them. With the ring
    full (``slots - 1`` frames waiting, the held ones included) the driver's frame goes to
    a spare slot and is counted in ``dropped``; frames the driver flags with
    ``overrun_flag`` in their errors word (``machine.CAN.RECV_ERR_OVERRUN``: its hardware
    FIFO lost frames before this one) are counted in ``overruns``. Other error bits
    (``RECV_ERR_FULL``: the FIFO was nearly full, nothing lost) are not errors."""

    def __init__(self, recv, slots=64, overrun_flag=2):
        if slots < 2:
            raise ValueError("FrameRing slots=%d: need at least 2" % slots)
        self._recv = recv
        self._slots = [[0, memoryview(bytearray(8)), 0, 0] for _ in range(slots)]
        self._spare = [0, memoryview(bytearray(8)), 0, 0]
        self._n = slots
        self._head = 0            # next slot the producer writes (written by it only)
        self._tail = 0            # next slot take() returns (written by the consumer only)
        self._held = 0            # slots from _tail on that take/take_into handed out
        self._overrun_flag = overrun_flag
        self.dropped = 0
        self.overruns = 0
        self.empty_interrupts = 0

    @micropython.native
    def push(self):
        """Move one frame from the driver into the ring; its slot, or None if none came."""
        h = self._head
        nxt = h + 1
        if nxt == self._n:
            nxt = 0
        if nxt == self._tail:                 # full: keep the driver's FIFO moving
            fr = self._recv(self._spare)
            if fr is None:
                return None
            self.dropped += 1
        else:
            fr = self._recv(self._slots[h])
            if fr is None:
                return None
            self._head = nxt
        if fr[3] & self._overrun_flag:
            self.overruns += 1
        return fr

    @micropython.native
    def on_interrupt(self, can):
        """Hard interrupt handler (allocates nothing): one frame per interrupt."""
        if self.push() is None:
            self.empty_interrupts += 1

    def fill(self):
        """Move every frame the driver has; returns how many came."""
        got = 0
        while self.push() is not None:
            got += 1
        return got

    @micropython.native
    def take(self):
        """The oldest waiting frame (a slot list) or None; releases the ones handed out
        last."""
        t = self._tail + self._held
        if t >= self._n:
            t -= self._n
        self._tail = t
        self._held = 0
        if t == self._head:
            return None
        self._held = 1
        return self._slots[t]

    @micropython.native
    def take_into(self, frames, limit):
        """Up to ``limit`` of the oldest waiting frames (slot lists) into ``frames[0:k]``;
        returns k. Releases the slots handed out last; these stay held until the next
        call. Allocates nothing."""
        n = self._n
        t = self._tail + self._held
        if t >= n:
            t -= n
        self._tail = t
        d = self._head - t
        if d < 0:
            d += n
        if d > limit:
            d = limit
        slots = self._slots
        for i in range(d):
            frames[i] = slots[t]
            t += 1
            if t == n:
                t = 0
        self._held = d
        return d

    def waiting(self):
        """Frames moved in and not taken yet (those held by the consumer not counted)."""
        d = self._head - self._tail
        if d < 0:
            d += self._n
        return d - self._held


class EscapeSequence:
    """``pupper flash``'s way back to the REPL on a stream that carries binary frames.

    The firmware disables the Ctrl-C interrupt (``micropython.kbd_intr(-1)``): protocol
    frames carry any byte value (0x7E only as their flag), so a 0x03 must not stop it. The flasher
    (``host_sdk/flash.py``) writes ``b"\\r\\x03"``, waits 50 ms, writes ``b"\\x03"``,
    then ``b"\\r\\x01"`` (raw REPL). ``feed(buf, n, now_ms)`` gets each non-empty read
    (``buf[0:n]``) and returns True when a read of exactly ``\\r\\x03`` is followed,
    ``min_gap_ms``..``max_gap_ms`` later and with nothing else read in between, by a read
    of exactly ``\\x03``. A protocol stream cannot produce that: every frame ends with
    its 0x7E flag and the SDK writes whole frames, so no read without a flag is left
    without the rest of its frame for 20 ms."""

    def __init__(self, min_gap_ms=20, max_gap_ms=500):
        self.min_gap_ms = min_gap_ms
        self.max_gap_ms = max_gap_ms
        self._armed = False
        self._at_ms = 0

    def feed(self, buf, n, now_ms):
        if self._armed:
            self._armed = False
            if n == 1 and buf[0] == 3:
                gap = elapsed(now_ms, self._at_ms)
                if self.min_gap_ms <= gap <= self.max_gap_ms:
                    return True
        if n == 2 and buf[0] == 13 and buf[1] == 3:
            self._armed = True
            self._at_ms = now_ms
        return False


class Mpu6050Base:
    """InvenSense MPU-6050 as the core's IMU interface (``read(out)``), minus the bus."""

    ADDR = 0x68
    ACCEL_LSB_PER_G = 8192.0          # +/-4 g
    GYRO_LSB_PER_DPS = 65.5           # +/-500 deg/s
    G = 9.80665
    # (register, value) in order; the scaling above depends on the last two.
    SETUP = ((0x6B, 0x00),            # wake, internal oscillator
             (0x6B, 0x01),            # clock from the x gyro PLL
             (0x1A, 0x03),            # DLPF 44 Hz
             (0x19, 0x00),            # sample rate 1 kHz
             (0x1B, 0x08),            # gyro +/-500 deg/s
             (0x1C, 0x08))            # accel +/-4 g

    def _init_state(self, addr, every, axes, signs):
        self.addr = addr
        self.every = every
        self.axes = axes
        self.signs = signs
        self._n = 0
        self._raw = bytearray(14)
        self._v = [0.0] * 6
        self.bias = [0.0, 0.0, 0.0]
        self.errors = 0

    def _pause(self):
        """Called between gyro calibration samples (a backend may wait here)."""

    def _sample(self):
        self._read_regs(self.addr, 0x3B, self._raw)
        r = self._raw
        v = self._v
        ka = self.G / self.ACCEL_LSB_PER_G
        kg = 3.141592653589793 / 180.0 / self.GYRO_LSB_PER_DPS
        for k in range(3):
            a = (r[2 * k] << 8) | r[2 * k + 1]
            if a >= 0x8000:
                a -= 0x10000
            g = (r[8 + 2 * k] << 8) | r[9 + 2 * k]
            if g >= 0x8000:
                g -= 0x10000
            v[k] = g * kg
            v[3 + k] = a * ka

    def calibrate_gyro(self, n):
        s = [0.0, 0.0, 0.0]
        for _ in range(n):
            self._sample()
            for k in range(3):
                s[k] += self._v[k]
            self._pause()
        self.bias = [x / n for x in s]

    def read(self, out):
        self._n += 1
        if self._n < self.every:
            return False
        self._n = 0
        try:
            self._sample()
        except OSError:
            self.errors += 1
            return False
        v = self._v
        ax = self.axes
        sg = self.signs
        b = self.bias
        for k in range(3):
            s = ax[k]
            out[k] = sg[k] * (v[s] - b[s])
            out[3 + k] = sg[k] * v[3 + s]
        return True


class FileStore:
    """Config store in a file, replaced atomically (write ``.new``, then rename)."""

    def __init__(self, path="pupper/config.bin"):
        self.path = path
        folder = path.rsplit("/", 1)[0] if "/" in path else ""
        if folder:
            try:
                os.mkdir(folder)
            except OSError:
                pass

    def load(self):
        try:
            with open(self.path, "rb") as f:
                return f.read()
        except OSError:
            return None

    def save(self, data):
        tmp = self.path + ".new"
        try:
            with open(tmp, "wb") as f:
                f.write(data)
            try:
                os.rename(tmp, self.path)
            except OSError:          # FAT cannot rename over an existing file
                os.remove(self.path)
                os.rename(tmp, self.path)
            return True
        except OSError:
            return False


class Board:
    """What ``firmware_py.main.run`` needs: the interfaces, a name and the clock
    (``now_us()``: microseconds wrapping at 2^30)."""

    def __init__(self, buses, host, imu, store, name, now_us):
        self.buses = buses
        self.host = host
        self.imu = imu
        self.store = store
        self.name = name
        self.now_us = now_us
