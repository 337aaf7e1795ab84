"""The Teensy backends' shared part (firmware_py.boards._teensy41_common) under CPython and
MicroPython: MPU-6050 decoding, bias and axis mapping; the atomic file store; the CAN
frame ring (what a hard interrupt handler fills: no allocation, under MicroPython checked
with the heap locked); the flasher's escape sequence."""
import os
import struct
import sys

try:
    import micropython
    _heap_lock = getattr(micropython, "heap_lock", None)
    _heap_unlock = getattr(micropython, "heap_unlock", None)
except ImportError:
    _heap_lock = _heap_unlock = None

from firmware_py.boards import _teensy41_common as common

DEG = 3.141592653589793 / 180.0


class RegImu(common.Mpu6050Base):
    """The shared driver over a fake register file (no bus)."""

    def __init__(self, every=1, axes=(0, 1, 2), signs=(1, 1, 1)):
        self._init_state(0x68, every, axes, signs)
        self.sample = bytes(14)
        self.reads = []
        self.fail = False

    def _read_regs(self, addr, reg, buf):
        if self.fail:
            raise OSError(5)
        self.reads.append((addr, reg, len(buf)))
        buf[:] = self.sample


def _raw(ax, ay, az, gx, gy, gz):
    return struct.pack(">hhhhhhh", ax, ay, az, 0, gx, gy, gz)


def test_setup_matches_the_scaling():
    regs = {}
    for reg, val in common.Mpu6050Base.SETUP:
        regs[reg] = val
    assert common.Mpu6050Base.SETUP[0] == (0x6B, 0x00)      # wake first
    assert regs[0x1B] == 0x08 and regs[0x1C] == 0x08        # +/-500 deg/s, +/-4 g


def test_decode_scaling_and_decimation():
    imu = RegImu(every=3)
    # accel z = 8192 LSB = 1 g, accel y = -4096 = -g/2; gyro x = 655 LSB = 10 deg/s,
    # gyro z = -131 LSB = -2 deg/s
    imu.sample = _raw(0, -4096, 8192, 655, 0, -131)
    out = [0.0] * 6
    assert imu.read(out) is False and imu.read(out) is False and imu.reads == []
    assert imu.read(out) is True and imu.reads == [(0x68, 0x3B, 14)]
    assert abs(out[5] - 9.80665) < 1e-9 and abs(out[4] + 9.80665 / 2) < 1e-9
    assert abs(out[3]) < 1e-12
    assert abs(out[0] - 10.0 * DEG) < 1e-9 and abs(out[2] + 2.0 * DEG) < 1e-9
    # extremes of the int16 range
    imu.sample = _raw(-32768, 32767, 0, -32768, 32767, 0)
    imu.every = 1
    assert imu.read(out)
    assert abs(out[3] + 32768 * 9.80665 / 8192) < 1e-9
    assert abs(out[4] - 32767 * 9.80665 / 8192) < 1e-9
    assert abs(out[0] + 32768 / 65.5 * DEG) < 1e-9 and abs(out[1] - 32767 / 65.5 * DEG) < 1e-9


def test_bias_axes_signs_and_errors():
    imu = RegImu(axes=(1, 0, 2), signs=(1, -1, 1))
    imu.sample = _raw(100, 0, 8192, 655, 0, 0)
    imu.calibrate_gyro(4)
    assert abs(imu.bias[0] - 10.0 * DEG) < 1e-9 and imu.bias[1] == 0.0 and imu.bias[2] == 0.0
    imu.sample = _raw(100, 0, 8192, 1310, 0, 0)
    out = [0.0] * 6
    assert imu.read(out)
    # body x <- sensor y, body y <- -sensor x; the bias comes off the gyro only
    assert abs(out[0]) < 1e-12 and abs(out[1] + 10.0 * DEG) < 1e-9
    assert abs(out[3]) < 1e-12 and abs(out[4] + 100 * 9.80665 / 8192) < 1e-9
    assert abs(out[5] - 9.80665) < 1e-9
    imu.fail = True
    assert imu.read(out) is False and imu.errors == 1


def _rm(path):
    try:
        os.remove(path)
    except OSError:
        pass


def _scratch_base():
    """/tmp where there is one; else the current directory (a board whose only
    filesystem is the one the test runner mounts)."""
    try:
        os.stat("/tmp")
        return "/tmp"
    except OSError:
        return "."


def test_file_store_replaces_atomically():
    folder = "%s/pupper_board_common_%s" % (_scratch_base(), sys.implementation.name)
    path = folder + "/config.bin"
    _rm(path)
    _rm(path + ".new")
    st = common.FileStore(path)                 # creates the folder
    try:
        assert st.load() is None
        assert st.save(b"one") is True and st.load() == b"one"
        assert st.save(b"\x00two\xff") is True and st.load() == b"\x00two\xff"
        assert common.FileStore(path).load() == b"\x00two\xff"
        try:
            os.stat(path + ".new")
            leftover = True
        except OSError:
            leftover = False
        assert not leftover
        bad = common.FileStore(folder + "/missing/x/config.bin")
        assert bad.load() is None and bad.save(b"x") is False
    finally:
        _rm(path)
        _rm(path + ".new")
        try:
            os.rmdir(folder)
        except OSError:
            pass


def test_board_carries_the_interfaces_and_clock():
    b = common.Board(["b0", "b1"], "host", None, "store", "teensy-test", lambda: 42)
    assert b.buses == ["b0", "b1"] and b.host == "host" and b.imu is None
    assert b.store == "store" and b.name == "teensy-test" and b.now_us() == 42
    assert common.TICKS_MASK == (1 << 30) - 1
    assert issubclass(common.BoardError, Exception)


class DriverFifo:
    """machine.CAN.recv(list) over a list of (id, 8 data bytes, errors) frames: fills the
    caller's list and its memoryview in place (as the mimxrt driver does), allocating
    nothing per call, so fill() can run with the heap locked."""

    def __init__(self):
        self.frames = []
        self.k = 0

    def recv(self, slot):
        k = self.k
        if k >= len(self.frames):
            return None
        fr = self.frames[k]
        self.k = k + 1
        slot[0] = fr[0]
        mv = slot[1]
        d = fr[1]
        for i in range(8):
            mv[i] = d[i]
        slot[2] = 0
        slot[3] = fr[2]
        return slot


def _frames(n, first=0, errors=0):
    out = []
    for i in range(first, first + n):
        out.append((0x201 + i % 6, bytes([i & 0xFF, (i >> 8) & 0xFF, 1, 2, 3, 4, 5, 6]),
                    errors))
    return out


def _interrupts_locked(ring, n):
    """``n`` calls of the interrupt handler with the heap locked where MicroPython allows
    it (an allocation raises MemoryError there, as in a hard interrupt handler); plain
    calls on CPython."""
    handler = ring.on_interrupt                 # bound once, as CAN.irq holds it
    if _heap_lock is None:
        for _ in range(n):
            handler(None)
        return
    _heap_lock()
    try:
        for _ in range(n):
            handler(None)
    finally:
        _heap_unlock()


def _take_locked(ring):
    if _heap_lock is None:
        return ring.take()
    _heap_lock()
    try:
        fr = ring.take()
    finally:
        _heap_unlock()
    return fr


def test_ring_hands_frames_over_in_order_without_allocating():
    fifo = DriverFifo()
    ring = common.FrameRing(fifo.recv, 8)
    fifo.frames = _frames(5)
    _interrupts_locked(ring, 6)                 # 5 frames, then one without a frame
    assert ring.waiting() == 5 and ring.empty_interrupts == 1
    seen = []
    while True:
        fr = _take_locked(ring)
        if fr is None:
            break
        seen.append((fr[0], fr[1][0], fr[1][1]))
    assert seen == [(0x201 + i % 6, i, 0) for i in range(5)]
    assert ring.dropped == 0 and ring.overruns == 0 and ring.waiting() == 0
    # wraps around many times; data survives each pass
    total = 0
    for rnd in range(20):
        fifo.frames = _frames(7, first=100 * rnd)
        fifo.k = 0
        assert ring.fill() == 7
        k = 0
        while True:
            fr = ring.take()
            if fr is None:
                break
            assert fr[1][0] == (100 * rnd + k) & 0xFF
            k += 1
        assert k == 7
        total += k
    assert total == 140 and ring.dropped == 0


def _take_into_locked(ring, frames, limit):
    if _heap_lock is None:
        return ring.take_into(frames, limit)
    _heap_lock()
    try:
        k = ring.take_into(frames, limit)
    finally:
        _heap_unlock()
    return k


def test_ring_take_into_hands_over_batches_and_holds_them_until_the_next_call():
    fifo = DriverFifo()
    ring = common.FrameRing(fifo.recv, 8)
    got = [None] * 8
    assert _take_into_locked(ring, got, 8) == 0
    fifo.frames = _frames(7)
    assert ring.fill() == 7 and ring.waiting() == 7
    assert _take_into_locked(ring, got, 4) == 4
    assert [(f[0], f[1][0]) for f in got[:4]] == [(0x201 + i % 6, i) for i in range(4)]
    assert ring.waiting() == 3
    # the held slots are the consumer's: a full driver FIFO cannot overwrite them
    fifo.frames = _frames(10, first=50)
    fifo.k = 0
    assert ring.fill() == 10 and ring.dropped == 10
    assert [f[1][0] for f in got[:4]] == [0, 1, 2, 3]
    assert _take_into_locked(ring, got, 8) == 3              # releases the four
    assert [f[1][0] for f in got[:3]] == [4, 5, 6]
    fifo.frames = _frames(6, first=100)
    fifo.k = 0
    assert ring.fill() == 6 and ring.dropped == 12           # 7 usable slots, 3 held
    assert _take_into_locked(ring, got, 8) == 4 and ring.waiting() == 0
    assert [f[1][0] for f in got[:4]] == [100, 101, 102, 103]
    assert ring.take() is None and _take_into_locked(ring, got, 8) == 0
    # take and take_into mixed, many times around the ring: order and data kept
    seen = []
    for rnd in range(30):
        fifo.frames = _frames(5, first=10 * rnd)
        fifo.k = 0
        ring.fill()
        fr = ring.take()
        seen.append(fr[1][0])
        k = _take_into_locked(ring, got, 3)
        seen.extend(f[1][0] for f in got[:k])
        k = _take_into_locked(ring, got, 8)
        seen.extend(f[1][0] for f in got[:k])
    assert seen == [(10 * r + i) & 0xFF for r in range(30) for i in range(5)]


def test_ring_full_drops_new_frames_and_never_touches_the_held_slot():
    fifo = DriverFifo()
    ring = common.FrameRing(fifo.recv, 4)       # 3 frames fit, the held one included
    fifo.frames = _frames(2)
    ring.fill()
    held = ring.take()                          # the consumer decodes frame 0 ...
    assert held[1][0] == 0
    fifo.frames = _frames(10, first=2)          # ... while the interrupt brings 10 more
    fifo.k = 0
    _interrupts_locked(ring, 10)
    assert held[1][0] == 0 and held[0] == 0x201     # untouched
    # 3 slots besides the spare: the held frame 0, frames 1 and 2; 3..11 dropped
    assert ring.dropped == 9 and ring.waiting() == 2 and ring.empty_interrupts == 0
    got = []
    while True:
        fr = ring.take()
        if fr is None:
            break
        got.append(fr[1][0])
    assert got == [1, 2]


def test_ring_counts_overruns_not_nearly_full():
    fifo = DriverFifo()
    ring = common.FrameRing(fifo.recv, 16, overrun_flag=2)
    fifo.frames = _frames(3, errors=1) + _frames(2, errors=2) + _frames(1, errors=3)
    assert ring.fill() == 6
    assert ring.overruns == 3 and ring.dropped == 0
    try:
        common.FrameRing(fifo.recv, 1)
        raise AssertionError("a 1-slot ring was accepted")
    except ValueError as e:
        assert "slots=1" in str(e)


def test_escape_sequence_is_the_flashers_and_nothing_else():
    esc = common.EscapeSequence(min_gap_ms=20, max_gap_ms=500)
    cr_c = bytearray(b"\r\x03")
    c = bytearray(b"\x03")
    assert not esc.feed(cr_c, 2, 1000)
    assert esc.feed(c, 1, 1050)                 # flash.py: 50 ms apart
    # too quick (bytes of one burst), too late, or anything read in between: no
    assert not esc.feed(cr_c, 2, 2000) and not esc.feed(c, 1, 2005)
    assert not esc.feed(cr_c, 2, 3000) and not esc.feed(c, 1, 3600)
    frame = bytearray(b"\x7e\x05\x03\x03\x7e")
    assert not esc.feed(cr_c, 2, 4000) and not esc.feed(frame, 5, 4030)
    assert not esc.feed(c, 1, 4060)
    # a lone Ctrl-C, or Ctrl-C inside a frame, never
    assert not esc.feed(c, 1, 5000) and not esc.feed(c, 1, 5100)
    # the millisecond counter wraps at 2^30
    assert not esc.feed(cr_c, 2, common.TICKS_MASK - 10) and esc.feed(c, 1, 30)
    assert common.elapsed(5, common.TICKS_MASK) == 6
