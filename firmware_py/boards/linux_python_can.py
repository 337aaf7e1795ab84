# pupper-targets: cpython
"""Board backend: the firmware core as a Linux process, its CAN buses on python-can.

``pupper firmware run --can IFACE:CHANNEL[,CHANNEL]`` opens this board and runs
``firmware_py.main.Loop`` on it: the same core as on the Teensy, at 1 kHz under CPython,
for a Pupper built around a Raspberry Pi with a CAN HAT (SocketCAN ``can0``/``can1``) or a
USB-CAN adapter (slcan, gs_usb, pcan, kvaser, ...), or against the emulator's buses. This
is the only firmware module that imports python-can (``can``).

- CAN: one ``can.Bus(interface=IFACE, channel=CHANNEL, bitrate=...)`` per channel; bus 0
  (front legs, ESC ids 1..6) is the first channel, bus 1 (rear legs) the second. With one
  channel only bus 0 exists (the rear joints then have no feedback and ARM is refused
  naming one). Non-standard frames (extended ids, remote, error frames) are counted and
  skipped. python-can's ``slcan`` interface reads its serial port one byte per system
  call, about 460 us per frame here, a sixth of what two C610 buses send; the board opens
  it as ``BulkReadSlcanBus``, python-can's slcan with only that read done in bulk.
- Host link: a pty (raw, mode 0600; ``host.path``, printed as ``serial: PATH``), frames the
  reader has no room for dropped whole (``WholeFrameWriter``), ``connected()`` from inotify
  (``_linux.PtyClientWatch``): the SDK opens it like ``/dev/ttyACM0``.
- Clock and pacing: ``now_us()`` is ``time.monotonic_ns`` in microseconds wrapping at 2^30
  (as ``time.ticks_us``); ``pace()`` waits for the next 1 ms slot (``_linux.SlotPacer``:
  sleep, then yield; lateness, periods and missed ticks recorded), which ``main.Loop``
  calls instead of its busy-wait.
- IMU: none (``imu="none"``: the attitude estimate then stays level and TELEMETRY says
  no IMU sample came), or an MPU-6050 on a Linux I2C bus (``imu="mpu6050:/dev/i2c-1"``,
  optionally ``:0x69`` for the address; a Pi's header pins 3/5): ``_teensy41_common.
  Mpu6050Base`` (set-up, scaling, gyro bias) over ``LinuxI2c``, which does each register
  read as one I2C_RDWR transaction (write the register, repeated start, read), read every
  4th tick like the Teensy's.
- Config store: a file (``_teensy41_common.FileStore``), default
  ``$XDG_CONFIG_HOME/pupper/firmware-config.bin``.
- ``can_log``: every frame received and sent, written by python-can's ``can.Logger``
  (format by extension: .asc, .blf, .csv, .log, .trc, ...) in a child process
  (``_linux.CanLog``, the emulator's too), so the tick only appends to a queue.
"""
import ctypes
import errno
import os
import sys
import time

import can

from firmware_py import robot
from firmware_py.boards import _linux
from firmware_py.boards._teensy41_common import (
    TICKS_MASK, Board, BoardError, FileStore, Mpu6050Base)
from firmware_py.boards._whole_frames import WholeFrameWriter

PERIOD_S = 1e-3
GIL_SWITCH_S = 200e-6          # see LinuxBoard.raise_priority
START_SETTLE_S = 0.5           # LinuxBoard.start: the longest wait for the buses' frames
DEFAULT_BITRATE = 1000000
IMU_KINDS = ("none", "mpu6050")
I2C_RDWR = 0x0707                 # linux/i2c-dev.h
I2C_M_RD = 0x0001                 # linux/i2c.h: i2c_msg.flags, a read


def default_store_path():
    """``$XDG_CONFIG_HOME/pupper/firmware-config.bin`` (``~/.config`` by default)."""
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"),
                                                             ".config")
    return os.path.join(base, "pupper", "firmware-config.bin")


def parse_can_spec(spec):
    """``"IFACE:CHANNEL[,CHANNEL]"`` -> (interface, [channels]); BoardError naming the bad
    part otherwise. The interface is any python-can interface name."""
    if not isinstance(spec, str) or ":" not in spec:
        raise BoardError("--can %r: expected IFACE:CHANNEL[,CHANNEL] (e.g. socketcan:can0,can1 "
                         "or slcan:/dev/ttyACM0,/dev/ttyACM1)" % (spec,))
    interface, _, rest = spec.partition(":")
    channels = [c.strip() for c in rest.split(",")]
    if not interface:
        raise BoardError("--can %r: the interface before ':' is empty" % (spec,))
    if not channels or any(not c for c in channels):
        raise BoardError("--can %r: empty channel name in %r" % (spec, rest))
    if len(channels) > robot.NUM_BUSES:
        raise BoardError("--can %r: %d channels, the robot has %d buses (front legs, rear "
                         "legs)" % (spec, len(channels), robot.NUM_BUSES))
    if len(set(channels)) != len(channels):
        raise BoardError("--can %r: the two buses need two different channels (ESC ids 1-6 "
                         "are on each)" % (spec,))
    if interface not in can.interfaces.VALID_INTERFACES:
        raise BoardError("--can %r: unknown python-can interface %r (known: %s)"
                         % (spec, interface, ", ".join(sorted(can.interfaces.VALID_INTERFACES))))
    return interface, channels


def _slcan_bulk_class():
    """python-can's slcan bus with its serial read done in bulk (see the module doc)."""
    from can.interfaces.slcan import slcanBus

    class BulkReadSlcanBus(slcanBus):
        """``slcanBus`` whose ``_read`` (the next reply or frame, up to its ``\\r`` or
        BEL) takes everything the port holds in one read instead of one byte per call,
        and whose receive goes on past a reply that is not a frame (the adapter's ``z``
        acknowledging each transmitted frame) while whole lines wait, instead of
        answering "nothing" with frames still buffered; parsing, commands and sending
        stay python-can's."""

        def discard_received(self):
            """Drop what waits in python-can's buffer and the serial port's input queue
            (python-can's ``flush``: a tcflush of the port)."""
            self.flush()

        def _recv_internal(self, timeout):
            while True:
                msg, filtered = slcanBus._recv_internal(self, timeout)
                if msg is not None or _message_end(self._buffer) < 0:
                    return msg, filtered
                timeout = 0

        def _read(self, timeout):
            buf = self._buffer
            port = self.serialPortOrig
            deadline = None
            while True:
                end = _message_end(buf)
                if end >= 0:
                    text = buf[:end + 1].decode()
                    del buf[:end + 1]
                    return text
                waiting = port.in_waiting
                if waiting:
                    buf.extend(port.read(waiting))
                    continue
                if deadline is None:
                    deadline = time.monotonic() + (timeout or 0.0)
                if timeout is not None and time.monotonic() >= deadline:
                    return None
                got = port.read(1)          # waits up to the port's own timeout
                if got:
                    buf.extend(got)
    return BulkReadSlcanBus


def _message_end(buf):
    """Index of the first ``\\r`` (OK) or BEL (error) in ``buf``, or -1."""
    cr = buf.find(b"\r")
    bel = buf.find(b"\x07")
    if bel >= 0 and (cr < 0 or bel < cr):
        return bel
    return cr


def open_can_bus(interface, channel, bitrate=DEFAULT_BITRATE, options=None):
    """One python-can bus (BoardError naming interface and channel if it will not open)."""
    kwargs = dict(options or {})
    if bitrate is not None:
        kwargs["bitrate"] = bitrate
    try:
        if interface == "slcan":
            kwargs.setdefault("timeout", 0)        # non-blocking reads of the serial port
            # python-can's configuration (~/.canrc, CAN_* variables) as can.Bus would read it
            cfg = can.util.load_config(config=dict(kwargs, interface="slcan", channel=channel))
            cfg.pop("interface", None)
            return _slcan_bulk_class()(**cfg)
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as e:
        raise BoardError("cannot open CAN %s:%s: %s" % (interface, channel, e))


class CanLog(_linux.CanLog):
    """Bus traffic to ``path`` with python-can's ``can.Logger`` (format by extension),
    written by a child process (``_linux.CanLog``, shared with the emulator):
    ``add(timestamp_s, bus, frames, is_rx)`` only queues the (can_id, data) frames.
    ``frames`` and ``error`` are known after ``close()``."""

    def __init__(self, path):
        try:
            _linux.CanLog.__init__(self, path)
        except _linux.CanLogError as e:
            raise BoardError(str(e))


class PythonCanBus:
    """The core's CAN interface on one python-can bus (``index``: 0 front, 1 rear).

    ``send`` fills one reused ``can.Message`` (python-can's interfaces encode or copy the
    message before ``send`` returns) and returns False when the interface refuses it
    (``can.CanError``: transmit buffer full, bus-off, adapter gone; counted in
    ``tx_errors``). ``recv``/``recv_many`` never block; frames the core cannot use
    (extended ids, remote and error frames) are counted in ``ignored`` and skipped."""

    def __init__(self, bus, index, log=None):
        self.bus = bus
        self.index = index
        self.log = log
        self._msg = can.Message(arbitration_id=0, is_extended_id=False, dlc=8,
                                data=bytes(8), channel=index)
        self.tx_frames = 0
        self.tx_errors = 0
        self.rx_frames = 0
        self.ignored = 0
        self.discarded = 0

    def send(self, can_id, data):
        m = self._msg
        m.arbitration_id = can_id
        m.data = bytes(data)
        m.dlc = len(m.data)
        m.timestamp = time.time()
        try:
            self.bus.send(m, timeout=0)
        except can.CanError:
            self.tx_errors += 1
            return False
        self.tx_frames += 1
        if self.log is not None:
            self.log.add(m.timestamp, self.index, ((can_id, m.data),), False)
        return True

    def recv(self):
        recv = self.bus.recv
        while True:
            msg = recv(timeout=0)
            if msg is None:
                return None
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                self.ignored += 1
                continue
            self.rx_frames += 1
            frame = (msg.arbitration_id, bytes(msg.data))
            if self.log is not None:
                self.log.add(msg.timestamp, self.index, (frame,), True)
            return frame

    def discard_received(self, flush=True, limit=1000000):
        """Drop every frame received so far (what queued in the interface and the
        kernel while the process started, up to ``limit``; with ``flush`` the slcan bus's
        serial input queue first, at once and uncounted); returns how many frames were
        read and dropped."""
        discard = getattr(self.bus, "discard_received", None) if flush else None
        if discard is not None:
            discard()
        n = 0
        recv = self.bus.recv
        while n < limit and recv(timeout=0) is not None:
            n += 1
        self.discarded += n
        return n

    def recv_many(self, limit):
        out = []
        recv = self.recv
        while len(out) < limit:
            frame = recv()
            if frame is None:
                break
            out.append(frame)
        return out

    def stats(self):
        return {"tx_frames": self.tx_frames, "tx_errors": self.tx_errors,
                "rx_frames": self.rx_frames, "ignored": self.ignored,
                "discarded": self.discarded}

    def close(self):
        try:
            self.bus.shutdown()
        except Exception:
            pass


class PtyHost:
    """The host byte stream on a new pty: the core owns the master, a client (the SDK)
    opens ``path``. The slave is raw, mode 0600, and stays open here, so clients can come
    and go; output the pty cannot take is dropped a whole frame at a time
    (``frames_dropped``); ``connected()`` follows clients through inotify (None where it
    cannot)."""

    def __init__(self, pending_limit=4096):
        self._master, self._slave, self.path = _linux.open_raw_pty()
        self._writer = WholeFrameWriter(self._sink, pending_limit)
        self.watch = _linux.PtyClientWatch(self.path)
        self.connected = self.watch.connected if self.watch.available else None
        self.bytes_in = 0
        self.bytes_out = 0

    def _sink(self, data):
        return _linux.write_pty_master(self._master, data)

    @property
    def frames_dropped(self):
        return self._writer.frames_dropped

    def read(self):
        if self._master is None:
            return None
        self._writer.flush()
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EIO):
                return None
            raise
        self.bytes_in += len(data)
        return data or None

    def write(self, data):
        if self._master is None or not data:
            return
        self.bytes_out += len(data)
        self._writer.write(data)

    def close(self):
        if getattr(self, "watch", None) is not None:
            self.watch.close()
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None


def lag_report(stats, previous_missed=0):
    """``_linux.lag_report`` worded for this loop (the firmware, on the wall clock)."""
    return _linux.lag_report(stats, previous_missed, who="the firmware")


class _I2cMsg(ctypes.Structure):
    _fields_ = [("addr", ctypes.c_uint16), ("flags", ctypes.c_uint16),
                ("len", ctypes.c_uint16), ("buf", ctypes.c_void_p)]


class _I2cRdwr(ctypes.Structure):
    _fields_ = [("msgs", ctypes.POINTER(_I2cMsg)), ("nmsgs", ctypes.c_uint32)]


class LinuxI2c:
    """A Linux I2C bus (``/dev/i2c-N``, i2c-dev) with the two calls of MicroPython's
    ``machine.I2C`` that ``Mpu6050Base`` uses. Each call is one I2C_RDWR ioctl (a
    register write, or a register write, repeated start and read). ``ioctl`` is
    ``fcntl.ioctl`` (replaceable: tests)."""

    def __init__(self, path, ioctl=None):
        import fcntl
        self.path = path
        self._ioctl = ioctl or fcntl.ioctl
        try:
            self.fd = os.open(path, os.O_RDWR)
        except OSError as e:
            raise BoardError("--imu: cannot open %s: %s" % (path, e))
        self._wbuf = ctypes.create_string_buffer(9)
        self._rbuf = ctypes.create_string_buffer(32)
        self._msgs = (_I2cMsg * 2)()
        self._rdwr = _I2cRdwr(self._msgs, 0)

    def _transfer(self, addr, out, n_read):
        w = self._wbuf
        ctypes.memmove(w, bytes(out), len(out))
        m = self._msgs
        m[0].addr, m[0].flags, m[0].len, m[0].buf = addr, 0, len(out), ctypes.addressof(w)
        count = 1
        if n_read:
            m[1].addr, m[1].flags, m[1].len = addr, I2C_M_RD, n_read
            m[1].buf = ctypes.addressof(self._rbuf)
            count = 2
        self._rdwr.nmsgs = count
        self._ioctl(self.fd, I2C_RDWR, self._rdwr)

    def writeto_mem(self, addr, reg, data):
        self._transfer(addr, bytes((reg,)) + bytes(data), 0)

    def readfrom_mem_into(self, addr, reg, buf):
        n = len(buf)
        self._transfer(addr, bytes((reg,)), n)
        buf[:] = self._rbuf.raw[:n]

    def close(self):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class LinuxMpu6050(Mpu6050Base):
    """InvenSense MPU-6050 on a ``LinuxI2c`` bus as the core's IMU (``read(out)``)."""

    def __init__(self, i2c, addr=0x68, every=4, axes=(0, 1, 2), signs=(1, 1, 1),
                 calibrate_samples=200):
        self.i2c = i2c
        self._read_regs = i2c.readfrom_mem_into
        self._init_state(addr, every, axes, signs)
        try:
            for reg, val in self.SETUP:
                i2c.writeto_mem(addr, reg, bytes((val,)))
                if reg == 0x6B and val == 0x00:
                    time.sleep(0.05)          # let it wake before the clock switch
        except OSError as e:
            raise BoardError("MPU-6050 not answering at 0x%02x on %s: %s"
                             % (addr, i2c.path, e))
        if calibrate_samples:
            self.calibrate_gyro(calibrate_samples)

    def _pause(self):
        time.sleep(0.002)


def parse_imu_spec(spec):
    """``"none"`` -> None; ``"mpu6050:/dev/i2c-N[:ADDR]"`` -> (path, addr)."""
    if spec == "none":
        return None
    kind, _, rest = spec.partition(":")
    if kind not in IMU_KINDS:
        raise BoardError("--imu %r: expected none or mpu6050:/dev/i2c-N[:ADDR]" % (spec,))
    path, _, addr = rest.partition(":")
    if not path:
        raise BoardError("--imu %r: mpu6050 needs the I2C device, e.g. mpu6050:/dev/i2c-1"
                         % (spec,))
    try:
        address = int(addr, 0) if addr else Mpu6050Base.ADDR
    except ValueError:
        raise BoardError("--imu %r: address %r is not a number (e.g. 0x68)" % (spec, addr))
    if not 0x08 <= address <= 0x77:
        raise BoardError("--imu %r: I2C address 0x%02x outside 0x08..0x77" % (spec, address))
    return path, address


def open_imu(spec, ioctl=None):
    """The IMU of ``spec`` (``parse_imu_spec``), set up and gyro-calibrated, or None."""
    parsed = parse_imu_spec(spec)
    if parsed is None:
        return None
    path, address = parsed
    i2c = LinuxI2c(path, ioctl)
    try:
        return LinuxMpu6050(i2c, address)
    except BaseException:
        i2c.close()
        raise


def _now_us():
    return (time.monotonic_ns() // 1000) & TICKS_MASK


class LinuxBoard(Board):
    """``Board`` (buses, host, imu, store, name, now_us) plus ``pace()`` for
    ``main.Loop``, ``realtime_stats()`` / ``lag_stats()``, ``priority`` (what
    ``raise_priority`` got, once asked) and ``close()``."""

    def __init__(self, buses, host, store, name, log=None, pacer=None, imu=None):
        Board.__init__(self, buses, host, imu, store, name, _now_us)
        self.log = log
        self.pacer = pacer if pacer is not None else _linux.SlotPacer(PERIOD_S)
        self.pace = self.pacer.wait
        self.priority = None

    def start(self, settle_s=START_SETTLE_S):
        """Called by ``main.Loop`` once, right before the first tick: drop the frames
        that queued since the buses opened, then wait (at most ``settle_s``) until every
        bus delivers frames again, drop those too, and start the slot clock (slot 0 is
        the first tick).

        The set-up after the open (the host pty, the core, the priority, the collector)
        lets hundreds of feedback frames queue per bus, kilobytes in the kernel's tty
        buffers for slcan. The first ticks would decode that stale backlog 64 frames a
        tick, and a serial port hands a backlog over in bursts of its 4 kB line buffer
        with pauses of several ms between them, which the turn count takes for feedback
        gaps (TURN_COUNT_LOST at tick 11 on every joint). After the drop the first frames
        of a tty take a while to come through again; waiting for them starts the core on
        a flowing stream instead of counting that wait as feedback lost. A bus that stays
        silent (no motors powered) does not hold up the start beyond ``settle_s``."""
        for bus in self.buses:
            bus.discard_received()
        deadline = time.monotonic() + settle_s
        quiet = list(self.buses)
        while quiet and time.monotonic() < deadline:
            quiet = [bus for bus in quiet if not bus.discard_received(flush=False)]
            if quiet:
                time.sleep(0.0005)
        for bus in self.buses:
            bus.discard_received(flush=False)
        self.pacer.start()

    def raise_priority(self, thread_ids=()):
        """Ask for SCHED_FIFO (else a lower nice value) for the calling thread, the CAN
        log's feeder thread and ``thread_ids`` (native ids of other threads of this
        process: a thread left at normal priority that holds the GIL while other
        processes run would stall the 1 kHz thread, a priority inversion). Also shorten
        the interpreter's GIL switch interval to ``GIL_SWITCH_S`` (process-wide), so that
        another thread holds up a tick by at most that, not 5 ms."""
        targets = [0] + list(thread_ids)
        feeder = getattr(self.log, "_thread", None)
        if feeder is not None and feeder.native_id is not None:
            targets.append(feeder.native_id)
        self.priority = _linux.raise_priority(targets)
        sys.setswitchinterval(GIL_SWITCH_S)
        return self.priority

    def lag_stats(self):
        """Ticks and missed ticks only (cheap: for a warning while running)."""
        return {"ticks": self.pacer.lateness.count, "missed_ticks": self.pacer.missed}

    def realtime_stats(self):
        """Tick lateness and period (median, p99, max in us), missed ticks, priority, CAN
        and host link counters."""
        p = self.pacer
        d = p.lateness.summary()
        period = p.periods.summary()
        d["period_median_us"] = period["median_us"]
        d["period_p99_us"] = period["p99_us"]
        d["period_max_us"] = period["max_us"]
        d["missed_ticks"] = p.missed
        d["priority"] = self.priority
        d["frames_to_host_dropped"] = self.host.frames_dropped
        d["can"] = [b.stats() for b in self.buses]
        return d

    def close(self):
        for bus in self.buses:
            bus.close()
        self.host.close()
        if self.log is not None:
            self.log.close()
        if self.imu is not None:
            self.imu.i2c.close()


def open_board(can_spec, bitrate=DEFAULT_BITRATE, imu="none", store_path=None, can_log=None,
               can_options=None):
    """Open the buses of ``can_spec`` (``"IFACE:CHANNEL[,CHANNEL]"``), a pty host link,
    the config store file and the optional CAN log; BoardError naming what failed."""
    interface, channels = parse_can_spec(can_spec)
    parse_imu_spec(imu)
    if bitrate is not None and (not isinstance(bitrate, int) or bitrate <= 0):
        raise BoardError("--bitrate %r: expected a positive integer (bit/s)" % (bitrate,))
    path = store_path or default_store_path()
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        raise BoardError("config store %r: %s" % (path, e))
    sensor = open_imu(imu)
    log = None
    buses = []
    host = None
    try:
        log = CanLog(can_log) if can_log else None
        for k, ch in enumerate(channels):
            buses.append(PythonCanBus(open_can_bus(interface, ch, bitrate, can_options), k, log))
        host = PtyHost()
    except BaseException:
        for b in buses:
            b.close()
        if log is not None:
            log.close()
        if sensor is not None:
            sensor.i2c.close()
        raise
    name = ("linux-" + interface)[:16]
    return LinuxBoard(buses, host, FileStore(path), name, log, imu=sensor)
