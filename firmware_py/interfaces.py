"""The hardware interfaces the firmware core is given, and small reference fakes (portable).

The core never imports board code; a board backend (``firmware_py.boards``), the emulator
(``sim_hil``) or a test hands it objects with these methods:

CAN bus (one object per physical bus; bus 0 = FR, FL with ESC ids 1..6, bus 1 = BR, BL):
    send(can_id, data) -> bool      queue one standard frame (8 data bytes); False when the
                                    transmit queue is full (the core latches CAN_TX_ERROR)
    recv() -> (can_id, data) | None the next received frame, non-blocking
    recv_into(frames, limit) -> n   optional batch read: at most ``limit`` frames, oldest
                                    first, removed from the queue, into ``frames[0:n]`` (a
                                    list of at least ``limit`` entries the core owns; what
                                    ``limit`` recv() calls would return). A frame may be
                                    the bus's own reused object (a receive slot), valid
                                    until the next recv/recv_into call: nothing is
                                    allocated per frame. Looked up once when the core is
                                    built; the boards, the emulator's ports and FakeBus
                                    have it

Host byte stream (USB CDC serial on the robot, a pty or an in-process pipe in the emulator):
    read() -> bytes | None          whatever arrived, non-blocking (None or b"" if nothing)
    write(data)                     send bytes (may raise; the core counts write errors).
                                    ``data`` is bytes-like and may be a memoryview of a
                                    buffer the core reuses next tick: copy what you keep
                                    (USB CDC, UART and os.write all copy)
    connected() -> bool | None      optional: is a host attached (USB CDC: DTR asserted;
                                    the emulator's pty: a client has it open)? None or no
                                    such method = unknown (ignored). The core asks every
                                    ``core.HOST_CHECK_TICKS`` (10) ticks and ends the
                                    session (disarming if armed) when the answer goes from
                                    True to False, so the next client must HELLO before
                                    ARM. Return False at least once after a disconnect even
                                    if a host is attached again by then. Cheap, never
                                    blocks, must not raise

IMU (optional):
    read(out) -> bool               fill out[0:3] gyro (rad/s) and out[3:6] accelerometer
                                    specific force (m/s^2), body frame (level and at rest
                                    (0, 0, +9.81)); False when no new sample

Config store (optional):
    load() -> bytes | None          the last saved blob, None if there is none
    save(data) -> bool              replace it atomically; False on failure

Clock: there is none inside the core; ``Core.tick(now_us)`` gets the time from the caller.

The fakes below implement these for tests and benchmarks: ``FakeBus``, ``FakeHost``,
``FakeImu``, ``MemoryStore`` and ``FakePlant`` (12 joints, each a rigid integrator driven
by the commanded current, answering with C610 feedback frames).
"""
import math

from firmware_py import c610, robot

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython


class FakeBus:
    """A CAN bus in memory: ``rx`` frames wait for the firmware (``inject``; ``recv`` or the
    batch read ``recv_into``), ``sent`` collects what it sends (``last`` keeps the latest
    data per CAN id; copies, for the tests to read). ``refuse = True`` makes ``send``
    report a full transmit queue."""

    def __init__(self):
        self.rx = []
        self._next = 0
        self.sent = []
        self.last = {}
        self.sends = 0
        self.refuse = False
        self.keep_sent = True

    @micropython.native
    def send(self, can_id, data):
        if self.refuse:
            return False
        data = bytes(data)
        self.sends += 1
        self.last[can_id] = data
        if self.keep_sent:
            self.sent.append((can_id, data))
        return True

    @micropython.native
    def recv(self):
        rx = self.rx
        k = self._next
        if k < len(rx):
            self._next = k + 1
            return rx[k]
        if k:
            self.rx = []
            self._next = 0
        return None

    @micropython.native
    def recv_into(self, frames, limit):
        rx = self.rx
        k = self._next
        n = len(rx) - k
        if n > limit:
            n = limit
        for i in range(n):
            frames[i] = rx[k + i]
        k += n
        if k >= len(rx):
            if k:
                self.rx = []
            k = 0
        self._next = k
        return n

    def pending(self):
        """Frames not received yet."""
        return len(self.rx) - self._next

    def inject(self, can_id, data):
        self.rx.append((can_id, bytes(data)))

    def take_sent(self):
        s = self.sent
        self.sent = []
        return s


class FakeHost:
    """The host byte stream in memory: ``feed(bytes)`` what the host sends; ``take()``
    returns (and clears) what the firmware wrote. ``keep = False`` only counts bytes.
    ``attached`` is what ``connected()`` answers (None: unknown, the default); ``checks``
    counts the calls."""

    def __init__(self, keep=True):
        self.inbox = []
        self.out = bytearray()
        self.keep = keep
        self.written = 0
        self.attached = None
        self.checks = 0

    def connected(self):
        self.checks += 1
        return self.attached

    def feed(self, data):
        self.inbox.append(bytes(data))

    @micropython.native
    def read(self):
        inbox = self.inbox
        if not inbox:
            return None
        if len(inbox) == 1:
            return inbox.pop()            # (no new list: a read allocates nothing)
        data = b"".join(inbox)
        inbox.clear()
        return data

    @micropython.native
    def write(self, data):
        self.written += len(data)
        if self.keep:
            self.out.extend(data)

    def take(self):
        data = bytes(self.out)
        self.out = bytearray()
        return data


class FakeImu:
    """Returns ``gyro`` and ``accel`` (settable lists) on every read; ``silent`` = no sample."""

    def __init__(self, gyro=(0.0, 0.0, 0.0), accel=(0.0, 0.0, 9.80665)):
        self.gyro = list(gyro)
        self.accel = list(accel)
        self.silent = False
        self.reads = 0

    @micropython.native
    def read(self, out):
        self.reads += 1
        if self.silent:
            return False
        g = self.gyro
        a = self.accel
        out[0] = g[0]
        out[1] = g[1]
        out[2] = g[2]
        out[3] = a[0]
        out[4] = a[1]
        out[5] = a[2]
        return True


class MemoryStore:
    """Config store in memory; ``fail = True`` makes ``save`` fail."""

    def __init__(self, data=None):
        self.data = data
        self.fail = False
        self.saves = 0

    def load(self):
        return self.data

    def save(self, data):
        if self.fail:
            return False
        self.data = bytes(data)
        self.saves += 1
        return True


class FakePlant:
    """12 independent joints answering like C610s on two ``FakeBus`` objects.

    Each joint is a rigid body of ``inertia`` (kg m^2) with viscous ``damping`` (Nm s/rad)
    driven by K * i, where i is its latest current set-point (joint side, no lag, no
    friction; the rotor count carries the gearbox wind-up of i); ``step(dt)`` reads the
    command frames sent since the last step, integrates and queues one feedback frame per
    (non-silenced) motor. ``q`` and ``dq`` are the
    physical joint state; ``mount`` the offsets (zero_offset for the firmware) chosen so
    that each motor starts 0.3 of a rotor turn into its first turn (the emulator's rule).
    ``external`` adds a torque per joint (Nm); ``current_offset_ma`` is added to the
    reported current (a faulty ESC); ``rpm_override`` replaces the reported speed.
    """

    K = 36 * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A

    def __init__(self, buses, q0=None, inertia=0.002, damping=0.02,
                 signs=robot.DIRECTION_SIGNS):
        self.buses = buses
        self.signs = tuple(signs)
        self.q = list(q0) if q0 is not None else [0.0] * 12
        self.dq = [0.0] * 12
        self.inertia = inertia
        self.damping = damping
        self.setpoint_ma = [0] * 12
        self.external = [0.0] * 12
        self.silent = [False] * 12
        self.frames_seen = 0
        theta0 = 0.3 * 2.0 * math.pi / 36.0
        self.mount = [self.signs[j] * theta0 - self.q[j] for j in range(12)]
        self.rpm_override = [None] * 12
        self.current_offset_ma = [0] * 12

    def apply_commands(self):
        for b in range(len(self.buses)):
            for can_id, data in self.buses[b].take_sent():
                self.frames_seen += 1
                if can_id == c610.CMD_ID_LOW:
                    first = 0
                    n = 4
                elif can_id == c610.CMD_ID_HIGH:
                    first = 4
                    n = 2
                else:
                    continue
                for k in range(n):
                    v = (data[2 * k] << 8) | data[2 * k + 1]
                    if v >= 0x8000:
                        v -= 0x10000
                    self.setpoint_ma[b * 6 + first + k] = v

    def joint_current(self, j):
        """Joint-side current (A) of joint j from its set-point."""
        return self.signs[j] * self.setpoint_ma[j] * 0.001

    def rotor_count(self, j):
        """The rotor's count: its output angle plus the gearbox wind-up of the current it
        drives (``c610.WINDUP_RAD_PER_A``; not of the faulty ESC's reported offset)."""
        theta = self.signs[j] * (self.q[j] + self.mount[j])
        theta += self.setpoint_ma[j] * 0.001 * c610.WINDUP_RAD_PER_A
        return int(math.floor(theta * 36.0 / (2.0 * math.pi) * 8192.0)) % 8192

    def feedback(self, j):
        rpm = self.rpm_override[j]
        if rpm is None:
            rpm = int(round(self.signs[j] * self.dq[j] * 36.0 * 60.0 / (2.0 * math.pi)))
        ma = self.setpoint_ma[j] + self.current_offset_ma[j]
        return c610.pack_feedback(self.rotor_count(j), rpm, ma)

    def step(self, dt=0.001):
        self.apply_commands()
        for j in range(12):
            t = self.K * self.joint_current(j) - self.damping * self.dq[j] + self.external[j]
            self.dq[j] += t / self.inertia * dt
            self.q[j] += self.dq[j] * dt
        for j in range(12):
            if not self.silent[j]:
                self.buses[robot.joint_bus(j)].inject(0x200 + robot.joint_esc_id(j),
                                                      self.feedback(j))
