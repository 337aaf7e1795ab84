"""Portable firmware tick benchmark (MicroPython and CPython); prints one JSON line.

    micropython [-X heapsize=256K] benchmarks/_mp_firmware_bench.py REPO_ROOT [TICKS] [SCENARIO]

Scenario ``cart`` (default): 12-joint CARTESIAN_IMPEDANCE holding the default stance on a
``FakePlant`` (every tick: 12 feedback frames decoded and unwrapped, IMU + Mahony update,
control, safety, actuator inversion, 4 C610 frames encoded, one TELEMETRY frame encoded),
with a new CARTESIAN_IMPEDANCE_COMMAND decoded every 10th tick (a 100 Hz host, which
keeps the 50 ms watchdog fed). ``cart_cmd_every_tick``: the same with a command decoded
on every tick (a 1 kHz host). ``jpd_saturating``: JOINT_PD to random targets 0.5 rad around
the stance every 20 ticks with kp 6, kd 0.3 (the Gym env's random actions), so that legs
saturate and the per-leg current scaling runs (``saturated_tick_fraction`` in the output).
Only ``core.tick`` is timed; the fake plant runs outside.

The CAN buses are ``DriverBus``: the MicroPython board's CAN path
(``firmware_py.boards.micropython_teensy41.CanBus``) on a fake of the mimxrt
``machine.CAN`` driver (``DriverCan``): received frames go through the board's
``FrameRing`` (its receive interrupt modelled by the plant's delivery between ticks) and
reach the core by its batch read ``recv_into``; ``send`` copies the data into a transmit
mailbox and keeps nothing, so neither side allocates, as on the board. The IMU delivers
a sample every 4th tick (``BoardRateImu``: the board's MPU-6050 default, 250 Hz), so the
attitude estimate runs at 250 Hz as on the robot.

Output: per-tick median / p99 / max in microseconds (time.ticks_us under MicroPython,
perf_counter_ns under CPython) and, under MicroPython, heap bytes allocated per tick
(gc.mem_alloc deltas over ticks run with the collector disabled).
"""
import gc
import sys
import time

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

try:
    _ticks = time.ticks_us
    _diff = time.ticks_diff
    _MP = True
except AttributeError:
    _MP = False


class DriverCan:
    """``machine.CAN`` as the mimxrt driver behaves, in memory: ``recv(slot)`` fills the
    caller's ``[id, memoryview, flags, errors]`` in place from a 6-frame receive FIFO (None
    when empty); ``send(id, data, flags)`` puts the frame into a free one of ``MAILBOXES``
    transmit mailboxes and returns its index (None when all are busy). ``deliver`` (the
    bus side) queues a frame, ``transmitted`` hands the plant the mailboxes' frames."""

    FIFO = 6
    MAILBOXES = 4

    def __init__(self):
        self._fifo = [[0, bytearray(8), 0] for _ in range(self.FIFO)]
        self._head = 0
        self._count = 0
        self.overruns = 0
        self.mailboxes = [[0, None, False] for _ in range(self.MAILBOXES)]

    def deliver(self, can_id, data):
        if self._count == self.FIFO:
            self.overruns += 1
            return
        k = self._head + self._count
        if k >= self.FIFO:
            k -= self.FIFO
        e = self._fifo[k]
        e[0] = can_id
        buf = e[1]
        for i in range(8):
            buf[i] = data[i] if i < len(data) else 0
        e[2] = len(data)
        self._count += 1

    @micropython.native
    def recv(self, slot):
        if not self._count:
            return None
        e = self._fifo[self._head]
        slot[0] = e[0]
        mv = slot[1]
        src = e[1]
        for i in range(8):
            mv[i] = src[i]
        slot[2] = 0
        slot[3] = 0
        self._head = self._head + 1 if self._head + 1 < self.FIFO else 0
        self._count -= 1
        return slot

    @micropython.native
    def send(self, can_id, data, flags):
        mbs = self.mailboxes
        for k in range(self.MAILBOXES):
            mb = mbs[k]
            if not mb[2]:
                mb[0] = can_id
                mb[1] = data
                mb[2] = True
                return k
        return None

    def transmitted(self):
        """The frames in the mailboxes, which are free again. (The driver copies the data
        at ``send``, a few C instructions; this fake keeps the caller's buffer and copies
        here, between ticks, before the core fills it again.)"""
        out = []
        for mb in self.mailboxes:
            if mb[2]:
                out.append((mb[0], bytes(mb[1])))
                mb[2] = False
        return out


class DriverBus:
    """The board's CAN bus interface over ``DriverCan``: the interrupt-fed ``FrameRing``
    for receive (``recv`` / ``recv_into`` are the ring's ``take`` / ``take_into``, as
    ``CanBus`` with ``rx_irq``), ``send`` with the board's bus-off check; ``inject`` and
    ``take_sent`` are the plant's side (``FakePlant``), ``inject`` running the interrupt
    handler for the delivered frame. ``send`` does the driver's part itself (a frame into
    a free mailbox), so a send costs one Python call as on the board, where
    ``machine.CAN.send`` is C."""

    def __init__(self):
        from firmware_py.boards._teensy41_common import FrameRing
        self.can = DriverCan()
        self.ring = FrameRing(self.can.recv, 64)
        self.recv = self.ring.take
        self.recv_into = self.ring.take_into
        self._state_alarm = False
        self._empty_seen = 0
        self._mailboxes = self.can.mailboxes

    @micropython.native
    def send(self, can_id, data):
        if self._state_alarm or self.ring.empty_interrupts != self._empty_seen:
            self._empty_seen = self.ring.empty_interrupts
        # (what the driver's C send does: the frame into a free mailbox, or None)
        mbs = self._mailboxes
        for k in range(4):
            mb = mbs[k]
            if not mb[2]:
                mb[0] = can_id
                mb[1] = data
                mb[2] = True
                return True
        return False

    def inject(self, can_id, data):
        self.can.deliver(can_id, data)
        self.ring.on_interrupt(self.can)

    def take_sent(self):
        return self.can.transmitted()


class BoardRateImu:
    """The IMU at the board's rate: the Teensy backends' ``Mpu6050`` (default
    ``every=4``) reads a new sample on every 4th call, 250 Hz, and returns False in between;
    the samples are ``FakeImu``'s."""

    EVERY = 4

    def __init__(self, imu):
        self.imu = imu
        self._left = 1

    @micropython.native
    def read(self, out):
        k = self._left - 1
        if k > 0:
            self._left = k
            return False
        self._left = self.EVERY
        return self.imu.read(out)


def build(scenario):
    from firmware_py import kinematics, robot
    from firmware_py.core import Core
    from firmware_py.interfaces import FakeHost, FakeImu, FakePlant, MemoryStore
    from protocol import schema, wire

    stance = robot.default_stance()
    q0 = []
    for leg in range(4):
        x, y, z = stance[leg]
        q0.extend(kinematics.leg_ik(leg, x, y, z))
    buses = [DriverBus(), DriverBus()]
    host = FakeHost(keep=False)
    imu = BoardRateImu(FakeImu(gyro=(0.01, -0.02, 0.005), accel=(0.1, -0.05, 9.8)))
    plant = FakePlant(buses, q0=q0)
    core = Core(buses, host, imu=imu, store=MemoryStore(), board="bench")
    cfg = core.config.copy()
    cfg.zero_offset = list(plant.mount)
    core.apply_config(cfg)
    r_ref = []
    for leg in range(4):
        r_ref.extend(stance[leg])
    seq = [1]

    def frame(name, **fields):
        seq[0] += 1
        return wire.encode(name, seq[0], **fields)

    cmds = []
    if scenario == "jpd_saturating":
        # the Gym env's random actions: q_ref = stance + 0.5 rad * uniform(-1, 1) per joint
        # (clipped to the joint limits), kp 6 Nm/rad, kd 0.3: most ticks saturate some legs
        x = 12345
        for k in range(16):
            q_ref = []
            for j in range(12):
                x = (x * 1103515245 + 12345) & 0x7FFFFFFF
                v = q0[j] + 0.5 * (2.0 * x / 2147483648.0 - 1.0)
                lo = robot.Q_MIN_RAD[j] + 0.05
                hi = robot.Q_MAX_RAD[j] - 0.05
                q_ref.append(lo if v < lo else (hi if v > hi else v))
            cmds.append(frame("JOINT_PD_COMMAND", q_ref=q_ref, dq_ref=[0.0] * 12,
                              kp=[6.0] * 12, kd=[0.3] * 12, tau_ff=[0.0] * 12))
    for k in range(16 if not cmds else 0):
        cmds.append(frame("CARTESIAN_IMPEDANCE_COMMAND", r_ref=r_ref, v_ref=[0.0] * 12,
                          f_ff=[0.0, 0.0, -2.0 + 0.01 * k] * 4,
                          kp=[400.0, 400.0, 600.0] * 4, kd=[10.0, 10.0, 12.0] * 4))
    hello = frame("HELLO", proto_major=schema.PROTOCOL_MAJOR,
                  proto_minor=schema.PROTOCOL_MINOR, session_id=1,
                  schema_hash=schema.schema_hash())
    return core, plant, host, cmds, hello, frame("ARM")


def _new_times(ticks):
    if _MP:
        import array
        return array.array("H", bytearray(2 * ticks))     # microseconds (< 65 ms)
    return [0] * ticks                                     # nanoseconds


def _quantiles_us(times, n):
    """Median, p99 and max of integer microsecond samples without sorting a copy (a small
    MicroPython heap cannot hold one): a counting pass per quantile."""
    mx = 0
    for t in times:
        if t > mx:
            mx = t
    out = []
    for rank in (n // 2, min(n - 1, (99 * n) // 100)):
        lo = 0
        hi = mx
        while lo < hi:                     # smallest v with count(t <= v) > rank
            mid = (lo + hi) // 2
            c = 0
            for t in times:
                if t <= mid:
                    c += 1
            if c > rank:
                hi = mid
            else:
                lo = mid + 1
        out.append(float(lo))
    return out[0], out[1], float(mx)


def _timed_pass(core, plant, host, cmds, every, ticks, now, idle_gc, reserve, times):
    """``ticks`` timed ticks; with ``idle_gc`` the collector runs between ticks (untimed)
    whenever less than ``reserve`` bytes are free, as ``firmware_py.main.run`` does."""
    collections = 0
    backwards = 0
    saturated = 0
    scale = core._scale
    gc.collect()
    for i in range(ticks):
        if i % every == 0:
            host.feed(cmds[i % 16])
        if _MP:
            t0 = _ticks()
            core.tick(now)
            d = _diff(_ticks(), t0)
            if d < 0:        # the qemu board's ticks_us read backwards (a timer read race)
                backwards += 1
                d = 0
            times[i] = d if d < 65535 else 65535
        else:
            t0 = time.perf_counter_ns()
            core.tick(now)
            times[i] = time.perf_counter_ns() - t0
        if scale[0] < 1.0 or scale[1] < 1.0 or scale[2] < 1.0 or scale[3] < 1.0:
            saturated += 1
        plant.step()
        now += 1000
        if idle_gc and gc.mem_free() < reserve:
            gc.collect()
            collections += 1
    if _MP:
        med, p99, mx = _quantiles_us(times, ticks)
    else:
        vals = sorted(times)
        med = vals[ticks // 2] / 1000.0
        p99 = vals[min(ticks - 1, (99 * ticks) // 100)] / 1000.0
        mx = vals[-1] / 1000.0
    return now, {"median_us": med, "p99_us": p99, "max_us": mx, "idle_collections": collections,
                 "saturated_tick_fraction": saturated / ticks, "clock_backwards": backwards}


def run(ticks=3000, scenario="cart"):
    # the big buffers first: a small heap fragments once the modules are loaded
    times_a = _new_times(ticks)
    core, plant, host, cmds, hello, arm = build(scenario)
    every = 1 if scenario == "cart_cmd_every_tick" else (20 if scenario == "jpd_saturating"
                                                         else 10)
    want_mode = 3 if scenario == "jpd_saturating" else 4
    now = 0
    # warm up: feedback flowing, session, armed, first command
    for i in range(5):
        core.tick(now)
        plant.step()
        now += 1000
    host.feed(hello)
    host.feed(arm)
    core.tick(now)
    plant.step()
    now += 1000
    host.feed(cmds[0])
    for i in range(50):
        if i % every == 0:
            host.feed(cmds[i % 16])
        core.tick(now)
        plant.step()
        now += 1000
    if core.mode != want_mode:
        raise RuntimeError("benchmark core not in mode %d: mode %d status 0x%x %r" % (
            want_mode, core.mode, core.status, core.last_error))
    alloc = None
    reserve = 0
    if _MP:
        n = 200
        total = 0
        worst = 0
        gc.collect()
        for i in range(n):
            if i % every == 0:
                host.feed(cmds[i % 16])
            gc.collect()
            gc.disable()
            a = gc.mem_alloc()
            core.tick(now)
            d = gc.mem_alloc() - a
            gc.enable()
            plant.step()
            now += 1000
            total += d
            if d > worst:
                worst = d
        alloc = total / n
        reserve = worst + worst // 2 + 2048
    out = {"scenario": scenario, "ticks": ticks, "heap_bytes_per_tick": alloc,
           "implementation": sys.implementation.name}
    now, idle = _timed_pass(core, plant, host, cmds, every, ticks, now, _MP, reserve,
                            times_a)
    out.update(idle)
    if _MP:
        now, auto = _timed_pass(core, plant, host, cmds, every, ticks, now, False, 0,
                                times_a)
        out["auto_gc_median_us"] = auto["median_us"]
        out["auto_gc_p99_us"] = auto["p99_us"]
        out["auto_gc_max_us"] = auto["max_us"]
        gc.collect()
        t0 = _ticks()
        for i in range(10):
            gc.collect()
        out["gc_collect_us"] = _diff(_ticks(), t0) / 10.0
        out["heap_free_after_collect"] = gc.mem_free()
        out["heap_live_bytes"] = gc.mem_alloc()
    out["mode_ok"] = core.mode == want_mode and core.errors == 0
    out["status"] = core.status
    return out


def main(argv):
    if len(argv) > 1:
        sys.path.insert(0, argv[1])
    ticks = int(argv[2]) if len(argv) > 2 else 3000
    scenario = argv[3] if len(argv) > 3 else "cart"
    import json
    print(json.dumps(run(ticks, scenario)))
    return 0


if __name__ == "__main__":
    main(sys.argv)
