"""Scripted firmware scenarios for the equivalence harness (portable: CPython and MicroPython).

``run(seed, ticks, sink)`` drives a ``firmware_py.core.Core`` open loop from a seeded
script - random C610 feedback (rotor steps across the unwrap boundary, speeds inside and
outside the actuator model's sign band, currents beyond the over-current and thermal
limits, silent motors, unknown and short frames), random IMU samples (some missing, some
NaN), refused CAN sends, and host frames: HELLO, ARM/DISARM, ESTOP/CLEAR_ESTOP,
SET_CONFIG (current limit, telemetry decimation), PING, GET_CONFIG, garbage bytes, and
TORQUE / JOINT_PD / CARTESIAN_IMPEDANCE commands including saturating, out-of-range and
non-finite ones - and feeds ``sink(bytes)`` everything the firmware produced, tick by
tick: every CAN frame sent (bus, id, data), every byte written to the host, and the exact
float64 bits of ``current_cmd``, ``tau`` and the per-leg scale, with mode and status.

The same seed gives the same inputs on any tree, so two firmware trees behave alike
exactly when their sink streams are equal (``tests/test_fw_equivalence.py`` compares a
tree with a base worktree, and pins digests of the streams).
"""
import struct

from firmware_py import kinematics, robot
from firmware_py.core import Core
from firmware_py.interfaces import MemoryStore
from firmware_py import config as config_mod
from protocol import schema, wire

_M32 = 0xFFFFFFFF


class Rng:
    """xorshift32: the same numbers under every Python (no ``random`` module needed)."""

    def __init__(self, seed):
        self.x = (seed * 2654435761 + 12345) & _M32 or 1

    def u32(self):
        x = self.x
        x ^= (x << 13) & _M32
        x ^= x >> 17
        x ^= (x << 5) & _M32
        self.x = x
        return x

    def uniform(self, lo, hi):
        return lo + (hi - lo) * (self.u32() / 4294967296.0)

    def below(self, n):
        return self.u32() % n

    def chance(self, p):
        return self.u32() < p * 4294967296.0


class ScriptBus:
    """A CAN bus whose received frames are set per tick; sends go to the sink."""

    def __init__(self, index, sink):
        self.index = index
        self.sink = sink
        self.rx = []
        self.k = 0
        self.refuse = False

    def recv(self):
        k = self.k
        if k < len(self.rx):
            self.k = k + 1
            return self.rx[k]
        return None

    def send(self, can_id, data):
        self.sink(struct.pack("<BBH", 1, self.index, can_id) + bytes(data))
        return not self.refuse


class ScriptBusMany(ScriptBus):
    """The same bus with the optional batch read ``recv_into(frames, limit)``."""

    def recv_into(self, frames, limit):
        k = self.k
        n = min(limit, len(self.rx) - k)
        for i in range(n):
            frames[i] = self.rx[k + i]
        self.k = k + n
        return n


class ScriptHost:
    def __init__(self, sink):
        self.sink = sink
        self.pending = None

    def read(self):
        d = self.pending
        self.pending = None
        return d

    def write(self, data):
        self.sink(b"\x02" + bytes(data))


class ScriptImu:
    def __init__(self):
        self.sample = None

    def read(self, out):
        s = self.sample
        if s is None:
            return False
        for i in range(6):
            out[i] = s[i]
        return True


def _stance_q():
    st = robot.default_stance()
    q = []
    for leg in range(4):
        q.extend(kinematics.leg_ik(leg, st[leg][0], st[leg][1], st[leg][2]))
    return q


class _Host:
    """Host frames of the script (encoded with protocol.wire)."""

    def __init__(self, rng):
        self.rng = rng
        self.seq = 0

    def frame(self, name, **fields):
        self.seq = (self.seq + 1) & 0xFFFF
        if self.rng.chance(0.02):
            self.seq = (self.seq + 1 + self.rng.below(5)) & 0xFFFF      # a gap
        return wire.encode(name, self.seq, **fields)


def _vec(rng, lo, hi, n=12):
    return [rng.uniform(lo, hi) for _ in range(n)]


def _command(rng, h, cfg, stance_r):
    """One motion command: mostly valid (many saturating), some out of range."""
    kind = rng.below(3)
    bad = rng.chance(0.08)
    if kind == 0:
        tau = _vec(rng, -4.0, 4.0)
        if bad:
            tau[rng.below(12)] = 4.5
        return h.frame("TORQUE_COMMAND", tau=tau)
    if kind == 1:
        q_ref = [rng.uniform(cfg.q_min[j], cfg.q_max[j]) for j in range(12)]
        kp = _vec(rng, 0.0, 20.0)
        kd = _vec(rng, 0.0, 2.0)
        if bad:
            kp[rng.below(12)] = 25.0
        if rng.chance(0.3):                 # the Gym env's gains: kp 6, kd 0.3
            kp = [6.0] * 12
            kd = [0.3] * 12
        return h.frame("JOINT_PD_COMMAND", q_ref=q_ref, dq_ref=_vec(rng, -2.0, 2.0),
                       kp=kp, kd=kd, tau_ff=_vec(rng, -0.5, 0.5))
    r_ref = [stance_r[j] + rng.uniform(-0.04, 0.04) for j in range(12)]
    if bad:
        r_ref[2] = -0.6
    return h.frame("CARTESIAN_IMPEDANCE_COMMAND", r_ref=r_ref, v_ref=_vec(rng, -0.5, 0.5),
                   f_ff=_vec(rng, -10.0, 10.0), kp=_vec(rng, 0.0, 5000.0),
                   kd=_vec(rng, 0.0, 250.0))


def _set_config(rng, h, cfg):
    fields = {}
    for f in schema.BY_NAME["SET_CONFIG"].fields:
        if f.name != "persist":
            fields[f.name] = getattr(cfg, f.name)
    fields["persist"] = 1 if rng.chance(0.5) else 0
    fields["current_limit_a"] = rng.uniform(1.0, 10.0)
    fields["telemetry_decimation"] = 1 + rng.below(4)
    fields["watchdog_timeout_ms"] = 30 + rng.below(100)
    fields["feedback_timeout_ms"] = 5 + rng.below(20)
    if rng.chance(0.2):
        fields["damping_kd"] = rng.uniform(0.0, 1.0)
    # a re-homing too (accepted while disarmed): new offsets clear lost turn counts (no
    # random draw, so the script's other inputs stay as they were)
    fields["zero_offset"] = [z + 0.001 for z in cfg.zero_offset]
    return h.frame("SET_CONFIG", **fields)


def _host_bytes(rng, h, cfg, stance_r, tick, safety_state):
    """Host bytes for this tick (or None); a disarmed robot is re-armed now and then."""
    if tick == 3:
        return h.frame("HELLO", proto_major=schema.PROTOCOL_MAJOR,
                       proto_minor=schema.PROTOCOL_MINOR, session_id=7,
                       schema_hash=schema.schema_hash())
    if tick == 20:
        return h.frame("ARM")
    if tick < 20:
        return None
    out = b""
    if safety_state.estop and rng.chance(0.05):
        out += h.frame("CLEAR_ESTOP")
    if not safety_state.armed and rng.chance(0.03):
        if not getattr(safety_state, "session", True):   # (ARM needs a HELLO after an end)
            out += h.frame("HELLO", proto_major=schema.PROTOCOL_MAJOR,
                           proto_minor=schema.PROTOCOL_MINOR, session_id=9,
                           schema_hash=schema.schema_hash())
        out += h.frame("ARM")
    if rng.chance(0.45):
        out += _command(rng, h, cfg, stance_r)
    r = rng.below(1000)
    if r < 6:
        out += h.frame("ARM")
    elif r < 8:
        out += h.frame("DISARM")
    elif r < 10:
        out += h.frame("ESTOP")
    elif r < 14:
        out += h.frame("CLEAR_ESTOP")
    elif r < 18:
        out += _set_config(rng, h, cfg)
    elif r < 20:
        out += h.frame("PING", nonce=rng.u32())
    elif r < 22:
        out += h.frame("GET_CONFIG")
    elif r < 24:
        b = bytearray(_command(rng, h, cfg, stance_r))
        b[3 + rng.below(len(b) - 6)] ^= 0x40          # a corrupted frame
        out += bytes(b)
    elif r < 26:
        f = bytearray(h.frame("TORQUE_COMMAND", tau=[0.1] * 12))
        out += bytes(f[: 5 + rng.below(20)])          # a cut frame
    elif r < 28:
        out += bytes([rng.below(256) for _ in range(1 + rng.below(12))])
    elif r < 30:
        out += h.frame("HELLO", proto_major=schema.PROTOCOL_MAJOR,
                       proto_minor=schema.PROTOCOL_MINOR, session_id=8,
                       schema_hash=schema.schema_hash())
    elif r < 34:
        nan = float("nan")
        out += h.frame("TORQUE_COMMAND", tau=[0.2] * 11 + [nan])
    return out or None


class _Motors:
    """Open-loop C610 feedback script: rotor counts, speeds, currents per joint."""

    def __init__(self, rng, zero_offset, q0):
        self.rng = rng
        self.count = []
        for j in range(12):
            theta = robot.DIRECTION_SIGNS[j] * (q0[j] + zero_offset[j])
            self.count.append(int(theta * 36.0 / 6.283185307179586 * 8192.0))
        self.silent = [0] * 12          # ticks left without a frame
        self.hot = [0] * 12             # ticks left reporting an over-limit current
        self.drift = [0] * 12           # counts per tick (a joint moving steadily)

    def frames(self, bus, out):
        rng = self.rng
        for k in range(6):
            j = 6 * bus + k
            if self.silent[j]:
                self.silent[j] -= 1
                continue
            if rng.chance(0.0002):
                self.silent[j] = 5 + rng.below(30)
            r = rng.below(100)
            if r < 40:
                rpm = rng.below(41) - 20            # inside the sign band (|w| < 0.05)
            elif r < 45:
                rpm = 0
            else:
                rpm = rng.below(6001) - 3000
            if rng.chance(0.003):
                self.drift[j] = rng.below(121) - 60 if rng.chance(0.7) else 0
            step = rng.below(401) - 200 + self.drift[j]
            if rng.chance(0.01):
                step = rng.below(8192) - 4096   # a long jump (unwrap either way)
            self.count[j] += step
            if self.hot[j]:
                self.hot[j] -= 1
                ma = 9500 if rng.chance(0.5) else -9500
            else:
                if rng.chance(0.0001):
                    self.hot[j] = 5 + rng.below(12)
                ma = rng.below(12001) - 6000
            data = struct.pack(">Hhhh", self.count[j] % 8192, rpm, ma, 0)
            out.append((0x201 + k, data))
        if rng.chance(0.01):
            out.append((0x201 + 6 + rng.below(4), b"\x00" * 8))    # not one of ours
        if rng.chance(0.005):
            out.append((0x201 + rng.below(6), b"\x01\x02\x03"))    # too short
        if rng.chance(0.05) and len(out) > 1:                      # out of order
            a = rng.below(len(out))
            b = rng.below(len(out))
            out[a], out[b] = out[b], out[a]


def run(seed, ticks, sink, recv_into=False):
    """Run scenario ``seed`` for ``ticks`` ticks, feeding ``sink(bytes)`` every output;
    ``recv_into``: the buses offer the batch read (the outputs must not change)."""
    rng = Rng(seed)
    cfg = config_mod.Config()
    q0 = _stance_q()
    cfg.zero_offset = [rng.uniform(-0.5, 0.5) for _ in range(12)]
    cfg.validate()
    store = MemoryStore(cfg.pack())
    cls = ScriptBusMany if recv_into else ScriptBus
    buses = [cls(0, sink), cls(1, sink)]
    host = ScriptHost(sink)
    imu = ScriptImu()
    core = Core(buses, host, imu=imu, store=store, board="equiv")
    motors = _Motors(rng, cfg.zero_offset, q0)
    h = _Host(rng)
    stance_r = []
    for p in robot.default_stance():
        stance_r.extend(p)
    now = rng.below(1 << 30)
    pack_state = struct.pack
    quiet = 0
    for t in range(ticks):
        for b in range(2):
            bus = buses[b]
            bus.rx = []
            bus.k = 0
            motors.frames(b, bus.rx)
            bus.refuse = rng.chance(0.003)
        r = rng.below(100)
        if r < 3:
            imu.sample = None
        elif r < 4:
            imu.sample = (float("nan"), 0.0, 0.0, 0.0, 0.0, 9.8)
        else:
            imu.sample = (rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0),
                          rng.uniform(-3.0, 3.0), rng.uniform(-3.0, 3.0), rng.uniform(5.0, 14.0))
        if quiet:                              # the host stalls (watchdog)
            quiet -= 1
            host.pending = None
        else:
            host.pending = _host_bytes(rng, h, core.config, stance_r, t, core.safety)
            if t > 20 and rng.chance(0.002):
                quiet = 40 + rng.below(150)
        if rng.chance(0.01):
            store.fail = not store.fail
        if rng.chance(0.002):                  # a motor's I^2t state past the trip point
            core.safety.i2t[rng.below(12)] = 20.0
        core.tick(now)
        now = (now + 1000 + (rng.below(200) if rng.chance(0.01) else 0)) & 0x3FFFFFFF
        sink(pack_state("<BIHH", 3, core.tick_count, core.mode, core.status))
        sink(pack_state("<12d", *core.current_cmd))
        sink(pack_state("<12d", *core.tau))
        sink(pack_state("<4d", *core._scale))
        for b in range(2):
            bus = buses[b]
            sink(pack_state("<BBB", 4, b, len(bus.rx) - bus.k))
    sink(pack_state("<BII", 5, core.errors, core.link.rejected))
    return core


def digest(seed, ticks, recv_into=False):
    """SHA-256 hex digest of scenario ``seed``'s output stream."""
    import hashlib
    import binascii
    h = hashlib.sha256()
    run(seed, ticks, h.update, recv_into)
    return binascii.hexlify(h.digest()).decode()
