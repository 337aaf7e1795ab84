"""Each C kernel (sim_hil._accel) equals its pure-Python reference (sim_hil.accel) on random
and edge inputs: frame lengths, C610 quantisation, the streamed bus window, the M2006 bank
step, the buffer writes. Plus the loader's contract (PUPPER_SIM_ACCEL, PUPPER_REQUIRE_ACCEL).
"""
import math
import os
import random
import shutil
import struct
import subprocess
import sys
import sysconfig

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sim_hil import accel, c610_virtual, canbus, m2006
from sim_hil.errors import SimError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
C = accel.native
PY = accel.reference
needs_c = pytest.mark.skipif(C is None, reason="C kernels not built: %s" % accel.NATIVE_ERROR)
floats_any = st.floats(allow_nan=True, allow_infinity=True)
finite = st.floats(allow_nan=False, allow_infinity=False)


def _same(a, b):
    """Equal, with floats compared bit for bit (NaN == NaN, 0.0 != -0.0), recursively."""
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is type(b) and struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, (list, tuple)):
        return (type(a) is type(b) and len(a) == len(b)
                and all(_same(x, y) for x, y in zip(a, b)))
    return type(a) is type(b) and a == b


def _outcome(fn, *args):
    try:
        return ("ok", fn(*args))
    except Exception as e:                  # the same exception type and message
        return ("raise", type(e).__name__, str(e))


# ---- loader ---------------------------------------------------------------------------

def test_backend_names_and_selection():
    assert accel.BACKEND in ("c", "python")
    assert accel.kernels("python") is accel.reference
    with pytest.raises(SimError, match="backend must be"):
        accel.kernels("fortran")
    if C is None:
        with pytest.raises(SimError, match="not available"):
            accel.kernels("c")
    else:
        assert accel.kernels("c").name == "c"


def test_a_stale_build_is_refused(monkeypatch):
    if C is None:
        pytest.skip("C kernels not built: %s" % accel.NATIVE_ERROR)
    from sim_hil import _accel
    assert _accel.SOURCE_SHA256 == accel._source_sha256()      # this build is current
    monkeypatch.setattr(accel, "_source_sha256", lambda: "0" * 64)
    ns, why = accel._load_native()
    assert ns is None and "stale" in why


def _probe(env):
    code = "from sim_hil import accel; print(accel.BACKEND)"
    e = dict(os.environ)
    e.update(env)
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=e, check=True,
                          capture_output=True, text=True).stdout.strip()


def test_env_var_selects_the_python_references():
    assert _probe({"PUPPER_SIM_ACCEL": "0"}) == "python"
    assert _probe({"PUPPER_SIM_ACCEL": "1"}) == ("c" if C is not None else "python")


def test_extension_built_when_required():
    """With PUPPER_REQUIRE_ACCEL=1 and a C compiler on PATH, the extension must be there."""
    if os.environ.get("PUPPER_REQUIRE_ACCEL") != "1":
        pytest.skip("PUPPER_REQUIRE_ACCEL is not 1")
    cc = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip("no C compiler (%s) on PATH" % cc)
    assert C is not None, "sim_hil._accel missing although %s is on PATH: %s" % (
        cc, accel.NATIVE_ERROR)


# ---- frame bits ---------------------------------------------------------------------

def test_frame_bits_known_values():
    """Independent values: an all-zero 8-byte frame at ID 0 stuffs to the maximum of the
    length formula's range; the C kernel's lengths lie in 111..135 (8 bytes)."""
    assert canbus.frame_bits_reference(0, bytes(8)) == PY.frame_bits(0, bytes(8))
    assert 111 <= PY.frame_bits(0x201, bytes(8)) <= 135
    if C is not None:
        assert C.frame_bits(0, bytes(8)) == canbus.frame_bits_reference(0, bytes(8))
        assert C.frame_bits(0x7FF, b"\xff" * 8) == canbus.frame_bits_reference(0x7FF, b"\xff" * 8)
        with pytest.raises(ValueError, match="can_id"):
            C.frame_bits(0x800, b"")
        with pytest.raises(ValueError, match="at most 8"):
            C.frame_bits(1, bytes(9))


@needs_c
@settings(max_examples=400)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
@example(0, bytes(8))
@example(0x7FF, b"\xff" * 8)
@example(0x555, b"\xaa\x55" * 4)
def test_frame_bits_equals_reference(can_id, data):
    n = C.frame_bits(can_id, data)
    assert n == PY.frame_bits(can_id, data) == canbus.frame_bits_reference(can_id, data)


# ---- C610 quantisation --------------------------------------------------------------

EDGE_Q = [0.0, -0.0, 1e-300, -1e-300, 2 * math.pi / 36 * 1.0, -2 * math.pi / 36,
          1e300, -1e300, 1e17, -1e17, math.nan, math.inf, -math.inf]


@needs_c
@settings(max_examples=500)
@given(st.sampled_from([1, -1]), finite, st.one_of(finite, st.sampled_from(EDGE_Q)),
       floats_any, floats_any)
@example(1, 0.0, -1e-12, 0.0, 0.0)                  # count near the wrap: 8191
@example(-1, 0.0, 2 * math.pi / 36 * (1 - 1e-15), 0.0, 0.0)
@example(1, 0.0, 0.0, 32767.5 / (36 * 60 / (2 * math.pi)), 32.7675)   # halves: to even
@example(1, 0.0, 0.0, -32768.5 / (36 * 60 / (2 * math.pi)), -32.7685)
@example(1, 0.0, 0.0, 1e9, 1e9)                   # clamped rpm and mA
@example(-1, 0.0, 0.0, 1e9, -1e9)
@example(1, 0.0, 0.0, 0.0, 0.0025)                # 2.5 mA -> 2 (half to even)
@example(1, 0.0, 0.0, 0.0, 0.0035)
@example(1, 0.0, math.nan, 0.0, 0.0)
@example(1, 0.0, 0.0, math.inf, 0.0)
@example(1, 0.0, 0.0, 0.0, -math.inf)
@example(1, 1e308, 1e308, 0.0, 0.0)               # the product overflows to inf
def test_feedback_values_equals_reference(sign, mount, q, dq, cur):
    a = _outcome(C.feedback_values, sign, mount, q, dq, cur)
    b = _outcome(PY.feedback_values, sign, mount, q, dq, cur)
    assert a == b
    if a[0] == "ok":
        count, rpm, ma = a[1]
        assert 0 <= count < 8192 and -32768 <= rpm <= 32767 and -32768 <= ma <= 32767


def test_feedback_values_matches_the_c610():
    """The reference is VirtualC610.feedback's quantisation (and an independent value)."""
    c = c610_virtual.VirtualC610(3, -1, 0.25)
    rnd = random.Random(2)
    for _ in range(300):
        q, dq, cur = rnd.uniform(-4, 4), rnd.uniform(-60, 60), rnd.uniform(-12, 12)
        fid, data = c.feedback(q, dq, cur)
        assert struct.unpack(">HhhH", data)[:3] == PY.feedback_values(-1, 0.25, q, dq, cur)
    # q = one output revolution / 72 = half a rotor turn: count 4096, plus 1 A of gearbox
    # wind-up (36 * 0.0069 / 2000 rad = 5.83 counts): 4101; 1 rad/s -> 344 rpm
    assert PY.feedback_values(1, 0.0, 2 * math.pi / 72, 1.0, 1.0) == (4101, 344, 1000)


# ---- bus stream ---------------------------------------------------------------------

class _C610Stub:
    def __init__(self):
        self._last_count = None


def _plan(rnd, n_motors):
    ids = sorted(rnd.sample(range(0x201, 0x209), rnd.randrange(0, 7)))
    plan = []
    for fid in ids:
        k = rnd.randrange(n_motors)
        plan.append((k, _C610Stub(), fid, rnd.choice((1, -1)), rnd.uniform(-3, 3),
                     fid << 32, canbus.frame_header(fid, 8)))
    return plan


class _Rng:
    def __init__(self, seed):
        self.r = random.Random(seed)
        self.calls = 0

    def __call__(self):
        self.calls += 1
        return self.r.random()


class _Ctl:
    def __init__(self):
        self.setpoint_ma = 0
        self.commands = 0


def _stream_case(seed):
    rnd = random.Random(seed)
    n = 12
    plan = _plan(rnd, n)
    fb_min = plan[0][2] if plan else 0x800
    sent = []
    for _ in range(rnd.choice((0, 1, 2, 2, 3, 5, 9))):
        hi = fb_min - 1 if rnd.random() < 0.9 else 0x7FF
        sent.append((rnd.choice((0x200, 0x1FF, rnd.randrange(0, max(1, hi + 1)))),
                     bytes(rnd.randrange(256) for _ in range(rnd.choice((8, 8, 8, 0, 3))))))
    scale = rnd.choice((1.0, 1.0, 10.0, 1e6))
    q = [rnd.uniform(-1, 1) * scale for _ in range(n)]
    dq = [rnd.uniform(-80, 80) for _ in range(n)]
    cur = [rnd.uniform(-40, 40) for _ in range(n)]
    if rnd.random() < 0.1:
        q[rnd.randrange(n)] = rnd.choice((math.nan, math.inf))
    t0 = rnd.randrange(0, 10 ** 7) * 1000
    bus = dict(bitrate=rnd.choice((1e6, 1e6, 5e5, 125e3, 2e6)),
               ws=t0 + rnd.choice((0, 0, 0, -13.5, 13.5)),   # (may lie after t0)
               drop=rnd.choice((0.0, 0.0, 0.1, 1.0)), seed=seed,
               peak=rnd.choice((0.0, 0.5, 2.0)))
    u1s = [None if rnd.random() < 0.8 else rnd.uniform(-10, 10) for _ in range(n)]
    return t0, sent, fb_min, plan, q, dq, cur, bus, u1s


def _run_stream(kern, case, repeat=2):
    t0, sent, fb_min, plan, q, dq, cur, bus, u1s = case
    plan = [(e[0], _C610Stub()) + e[2:] for e in plan]
    memo = [(-1, None, 0)] * len(q)
    tb = canbus.CanBusTiming(0, bitrate_bps=bus["bitrate"], seed=bus["seed"])
    tb.set_drop_rate(bus["drop"])
    tb._window_start = bus["ws"]
    tb._t_us = bus["ws"]
    tb.peak_window_load = bus["peak"]
    ctls = [_Ctl() for _ in range(12)]
    routes = {0x200: [(k, ctls[k], k % 4) for k in range(4)],
              0x1FF: [(k, ctls[k], k % 4) for k in range(4, 8)]}
    u1s = list(u1s)
    tds = [0.0] * len(q)
    extra = []
    outs = []
    for r in range(repeat):                 # again: memo filled, the bus state moved on
        outs.append(_outcome(kern.bus_stream, tb, t0 + 1000 * r, t0 + 1000 * (r + 1),
                             list(sent), fb_min, plan, q, dq, cur, memo, "command", routes,
                             u1s, tds, extra, 1e-3, 10000))
        outs.append(tb.stats())
        outs.append((tb._free_us, tb._window_start, tb._t_us, tb._in_flight,
                     [e[:5] for e in tb._pending], sorted(tb._mailboxes),
                     tb._rng.getstate()))
        if tb._pending or tb._in_flight is not None:
            break
    return (outs, [e[1]._last_count for e in plan], memo, u1s, tds, extra,
            [(c.setpoint_ma, c.commands) for c in ctls])


@needs_c
@settings(max_examples=300)
@given(st.integers(0, 2 ** 32))
def test_bus_stream_equals_reference(seed):
    case = _stream_case(seed)
    a = _run_stream(C, case)
    b = _run_stream(PY, case)
    assert _same(a, b), (a, b)


def test_bus_stream_declines_what_it_does_not_cover():
    """None (and nothing touched) for a command ID at/above the feedback IDs, a non-bytes
    payload, or too many frames."""
    for kern in [PY] + ([C] if C is not None else []):
        plan = [(0, _C610Stub(), 0x201, 1, 0.0, 0x201 << 32, canbus.frame_header(0x201, 8))]
        memo = [(-1, None, 0)]
        tb = canbus.CanBusTiming(0)
        before = tb.stats()
        for sent in ([(0x201, bytes(8))], [(0x200, bytearray(8))], [(0x200, bytes(8))] * 65,
                     [(0x200, bytes(9))]):
            assert kern.bus_stream(tb, 0, 1000, sent, 0x201, plan, [0.0], [0.0], [0.0], memo,
                                   "command", {}, [None], [0.0], [], 1e-3, 10000) is None
        assert memo == [(-1, None, 0)] and plan[0][1]._last_count is None
        assert tb.stats() == before


def test_bus_stream_reference_against_transmit_window():
    """The streamed window equals CanBusTiming.transmit_window on the same frames."""
    rnd = random.Random(7)
    for trial in range(60):
        plan = _plan(rnd, 12)
        if not plan:
            continue
        n_cmd = rnd.randrange(0, 4)
        sent = [(rnd.randrange(0x100, plan[0][2]), bytes(rnd.randrange(256) for _ in range(8)))
                for _ in range(n_cmd)]
        q = [rnd.uniform(-2, 2) for _ in range(12)]
        dq = [rnd.uniform(-9, 9) for _ in range(12)]
        cur = [rnd.uniform(-9, 9) for _ in range(12)]
        rate = rnd.choice((1e6, 5e5))
        ta = canbus.CanBusTiming(0, bitrate_bps=rate, seed=trial)
        tb = canbus.CanBusTiming(0, bitrate_bps=rate, seed=trial)
        drop = rnd.choice((0.0, 0.2))
        ta.set_drop_rate(drop)
        tb.set_drop_rate(drop)
        memo = [(-1, None, 0)] * 12
        routes = {i: [(0, _Ctl(), 0)] for i, _ in sent}
        u1s, tds, extra = [None] * 12, [0.0] * 12, []
        to_fw, unknown = PY.bus_stream(ta, 0, 1000, sent, plan[0][2], plan, q, dq, cur, memo,
                                       "command", routes, u1s, tds, extra, 1e-3, 10000)
        frames = [((i << 32) | p, i, d, "command", None, canbus.frame_bits(i, d))
                  for p, (i, d) in enumerate(sent)]
        for p, e in enumerate(plan):
            k = e[0]
            cnt, rpm, ma = PY.feedback_values(e[3], e[4], q[k], dq[k], cur[k])
            data = struct.pack(">HhhH", cnt, rpm, ma, 0)
            frames.append(((e[2] << 32) | (n_cmd + p), e[2], data, (e[2], data), k,
                           canbus.frame_bits(e[2], data)))
        out = tb.transmit_window(0, 1000, frames)
        cmds = [(i, d, td * 1e-6) for td, i, d, s in out if s == "command"]
        u1r, tdr, extrar = [None] * 12, [0.0] * 12, []
        assert unknown == PY.apply_commands(cmds, routes, u1r, tdr, extrar, 1e-3, 10000) == 0
        assert (u1s, tds, extra) == (u1r, tdr, extrar)
        assert [s for td, i, d, s in out if s != "command"] == to_fw
        assert ta.stats() == tb.stats()
        assert (ta._free_us, ta._in_flight, [e[2:] for e in ta._pending]) == \
            (tb._free_us, tb._in_flight, [e[2:] for e in tb._pending])


# ---- M2006 bank ---------------------------------------------------------------------

def _bank_case(seed):
    rnd = random.Random(seed)
    n = rnd.choice((1, 3, 12))
    bank = m2006.M2006Bank(n)
    edges = (m2006.STICK_SPEED_RAD_S, -m2006.STICK_SPEED_RAD_S,
             m2006._VOLTAGE_FREE_SPEED_RAD_S, -m2006._VOLTAGE_FREE_SPEED_RAD_S)
    speeds = [rnd.choice((rnd.uniform(-70, 70), rnd.uniform(-3e-3, 3e-3), 0.0, -0.0,
                          45.0, -44.0, rnd.choice(edges))) for _ in range(n)]
    signs = [rnd.choice((1.0, -1.0)) for _ in range(n)]
    u0s = [rnd.uniform(-10, 10) for _ in range(n)]
    i0s = [rnd.uniform(-12, 12) for _ in range(n)]
    frame_times = [rnd.choice((0.0, 1e-3, rnd.uniform(0, 1e-3))) for _ in range(3)]
    tds = [0.0] * n
    u1s = [None] * n
    for k in range(n):
        if rnd.random() < 0.7:
            tds[k] = rnd.choice(frame_times)
            u1s[k] = rnd.uniform(-10, 10)
    enabled = [rnd.random() < 0.9 for _ in range(n)]
    multi = None
    if rnd.random() < 0.2:
        multi = {k: (rnd.uniform(-10, 10), rnd.uniform(-10, 10))
                 for k in rnd.sample(range(n), rnd.randrange(1, n + 1))}
    if rnd.random() < 0.05:
        speeds[0] = rnd.choice((math.nan, math.inf, -math.inf))
    if rnd.random() < 0.05:
        u0s[-1] = math.nan
    return (u0s, i0s, tds, u1s, enabled, signs, speeds, multi, bank.params)


def _run_bank(kern, case):
    args = [list(a) if isinstance(a, list) else a for a in case]
    out = _outcome(kern.bank_advance, *args)
    return out, args[:4]


@needs_c
@settings(max_examples=400)
@given(st.integers(0, 2 ** 32))
def test_bank_advance_equals_reference(seed):
    case = _bank_case(seed)
    a = _run_bank(C, case)
    b = _run_bank(PY, case)
    assert _same(a, b), (a, b)


def test_bank_reference_is_the_physics():
    """Independent check of the reference: a step with no new set-point decays the error
    by exp(-h/tau); at standstill the friction level is the breakaway torque."""
    bank = m2006.M2006Bank(1)
    bank.set_state(0, 2.0, 5.0)
    bank.advance([0.0])
    assert bank.current_a[0] == pytest.approx(5.0 - 3.0 * math.exp(-1e-3 / 9.3e-3), rel=1e-14)
    tau_m = m2006.KT_NM_PER_A * bank.mean_current_a[0]
    assert bank.friction_level_nm[0] == pytest.approx(
        float(m2006.breakaway_torque_nm(tau_m)), rel=1e-14)


# ---- buffers ------------------------------------------------------------------------

@needs_c
@given(st.lists(floats_any, min_size=1, max_size=20))
def test_put_f64_equals_numpy_assignment(values):
    a = np.full(len(values) + 4, 7.0)
    b = a.copy()
    C.put_f64(a[2:2 + len(values)], values)
    PY.put_f64(b[2:2 + len(values)], values)
    assert a.tobytes() == b.tobytes()


@needs_c
def test_put_f64_refuses_bad_buffers():
    with pytest.raises(ValueError):
        C.put_f64(np.zeros(3), [1.0, 2.0])
    with pytest.raises(TypeError):
        C.put_f64(np.zeros(3, dtype=np.float32), [1.0, 2.0, 3.0])
    with pytest.raises((TypeError, ValueError, BufferError)):
        C.put_f64(np.zeros(6)[::2], [1.0, 2.0, 3.0])
    ro = np.zeros(2)
    ro.flags.writeable = False
    with pytest.raises((TypeError, ValueError, BufferError)):
        C.put_f64(ro, [1.0, 2.0])
    a = np.zeros(2)
    C.put_f64(a, [1, 2.5])                  # ints convert as numpy does
    assert a.tolist() == [1.0, 2.5]


# ---- command frames -----------------------------------------------------------------

def _command_case(seed):
    rnd = random.Random(seed)
    ctls = [_Ctl() for _ in range(12)]
    routes = {}
    for fid in (0x200, 0x1FF):
        routes[fid] = [(k, ctls[k], rnd.randrange(4))
                       for k in rnd.sample(range(12), rnd.randrange(0, 5))]
    commands = []
    for _ in range(rnd.randrange(0, 7)):
        fid = rnd.choice((0x200, 0x1FF, 0x1FF, 0x300))
        n = rnd.choice((8, 8, 8, 2))
        vals = [rnd.choice((rnd.randrange(-32768, 32768), 10000, -10000, 10001, -10001,
                            32767, -32768, 0)) for _ in range(4)]
        data = struct.pack(">hhhh", *vals)[:n]
        at = rnd.choice((rnd.uniform(0, 1e-3), -1e-6, 2e-3, 0.0, 1e-3))
        commands.append((fid, data, at))
    u1s = [None if rnd.random() < 0.7 else rnd.uniform(-10, 10) for _ in range(12)]
    tds = [0.0] * 12
    return commands, routes, ctls, u1s, tds


def _run_commands(kern, seed):
    commands, routes, ctls, u1s, tds = _command_case(seed)
    extra = [(0, 0.5e-3, 1.0)]
    out = _outcome(kern.apply_commands, commands, routes, u1s, tds, extra, 1e-3, 10000)
    return out, u1s, tds, extra, [(c.setpoint_ma, c.commands) for c in ctls]


@needs_c
@settings(max_examples=300)
@given(st.integers(0, 2 ** 32))
def test_apply_commands_equals_reference(seed):
    a = _run_commands(C, seed)
    b = _run_commands(PY, seed)
    assert _same(a, b), (a, b)


def test_apply_commands_reference_values():
    """Independent values: 0x200 slot 1 carries -12000 mA -> clamped -10000 -> -10 A at
    the frame's arrival; an unknown ID is counted."""
    c = _Ctl()
    u1s, tds, extra = [None], [0.0], []
    data = struct.pack(">hhhh", 5, -12000, 7, 8)
    n = PY.apply_commands([(0x200, data, 3e-4), (0x300, data, 1e-4)], {0x200: [(0, c, 1)]},
                          u1s, tds, extra, 1e-3, 10000)
    assert (n, u1s, tds, extra, c.setpoint_ma, c.commands) == (1, [-10.0], [3e-4], [], -10000, 1)
    PY.apply_commands([(0x200, data, 5e-3)], {0x200: [(0, c, 0)]}, u1s, tds, extra, 1e-3, 10000)
    assert extra == [(0, 1e-3, 0.005)] and c.commands == 2 and c.setpoint_ma == 5


# ---- python-can: the reusable tx message's copy -------------------------------------

@settings(max_examples=200)
@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans(), st.booleans(),
       st.one_of(st.none(), st.text(max_size=5), st.integers(0, 9)),
       st.floats(allow_nan=False), st.booleans())
def test_tx_message_copy_equals_python_cans(can_id, data, remote, extended, channel, ts,
                                            rx):
    """The virtual bus deep-copies a sender's Message into each receiver's queue; the tx
    message's own __deepcopy__ gives the same plain can.Message as python-can's."""
    import copy

    import can
    m = canbus._tx_message(can)
    m.arbitration_id = can_id
    m.data = data
    m.dlc = len(data)
    m.is_remote_frame = remote
    m.is_extended_id = extended
    m.channel = channel
    m.timestamp = ts
    m.is_rx = rx
    a = copy.deepcopy(m)
    b = can.Message.__deepcopy__(m, {})
    assert type(a) is can.Message and type(b) is can.Message
    for name in can.Message.__slots__:
        if name != "__weakref__":
            va, vb = getattr(a, name), getattr(b, name)
            assert type(va) is type(vb) and va == vb, name
    assert a.data is not m.data and type(a.data) is bytearray


def test_virtual_transport_delivers_python_can_messages():
    t = canbus.VirtualTransport(1)
    try:
        t.deliver_many(0, [(0x201, bytes(range(8))), (0x202, b"\x01\x02")])
        port = t.firmware_buses[0]
        msg = port.bus.recv(timeout=1.0)
        import can
        assert type(msg) is can.Message and msg.arbitration_id == 0x201
        assert msg.data == bytearray(range(8)) and msg.dlc == 8 and msg.is_rx
        assert port.recv() == (0x202, b"\x01\x02")
        assert port.recv() is None
    finally:
        t.close()


def test_direct_step_refuses_bad_construction():
    """accel.direct_step checks its buffers and per-bus lists (clear errors, no crash)."""
    from sim_hil import accel
    if accel.native is None:
        pytest.skip("C kernels not built: %s" % accel.NATIVE_ERROR)
    import numpy as np
    from sim_hil.plant import Plant, _CMD, _MAX_MA, STEP_US
    p = Plant(initial="standing")
    r = p.physics

    def args(**over):
        a = dict(plant=p, q=r.q, dq=r.dq, ctrl=r._ctrl, fric=r._frictionloss,
                 imu=r._imu_view, mj_step=len, model=r.model, data=r.data, simu=p.imu,
                 bank=p._bank, ports=list(p.firmware_buses), timings=p._timing,
                 fb_min=p._fb_min, bus_fb=p._bus_fb, memo=p._fb_memo, sink=_CMD,
                 routes=p._routes, dt=p._bank.dt_s, max_ma=_MAX_MA, signs=p._sign_l,
                 step=STEP_US)
        a.update(over)
        return list(a.values())
    accel.native.direct_step(*args())            # the plant's own arguments are accepted
    for over, exc, text in (
            ({"q": np.zeros(12, dtype=np.float32)}, ValueError, "q must be 12"),
            ({"ctrl": np.zeros(11)}, ValueError, "ctrl must be 12"),
            ({"imu": np.zeros(9)}, ValueError, "imu_view must be 10"),
            ({"timings": p._timing[:1]}, ValueError, "one entry per bus"),
            ({"signs": []}, ValueError, "signs must be a list"),
            ({"mj_step": 3}, TypeError, "mj_step must be callable")):
        with pytest.raises(exc, match=text):
            accel.native.direct_step(*args(**over))
    with pytest.raises(TypeError, match="22 or 25 arguments"):
        accel.native.direct_step(*args()[:-1])
    p.close()


# ---- frame_body: the lockstep host's check of one whole frame ------------------------------

_T = None


def _tele_codec():
    global _T
    if _T is None:
        from protocol import wire
        _T = wire.codec("TELEMETRY")
    return _T


def _frame_body_args(body_len):
    from protocol import framing
    return body_len, framing.MAX_STUFFED, framing.CRC_RESIDUE, 18, 250


def _independent_frame_body(data, body_len, f32):
    """The test written from the framing rules, byte by byte (not with the library's calls)."""
    if len(data) < 3 or data[0] != 0x7E or data[-1] != 0x7E or 0x7E in data[1:-1]:
        return None
    seg = data[1:-1]
    if len(seg) > 1038:              # framing.MAX_STUFFED (checked against it below)
        return None
    out = bytearray()
    i = 0
    while i < len(seg):
        c = seg[i]
        if c == 0x7D:
            if i + 1 == len(seg) or seg[i + 1] not in (0x5D, 0x5E):
                return None
            i += 1
            c = seg[i] ^ 0x20
        out.append(c)
        i += 1
    if len(out) != body_len:
        return None
    crc = 0xFFFFFFFF
    for byte in out[:-4]:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    if (crc ^ 0xFFFFFFFF) != int.from_bytes(out[-4:], "little"):
        return None
    finite = all(((out[o + 3] & 0x7F) != 0x7F or not out[o + 2] & 0x80)
                 for o in range(f32[0], f32[1], 4))
    return bytes(out), finite


def _tele_frame(rnd, nonfinite=None):
    c = _tele_codec()
    from protocol import wire
    vals = [rnd.randrange(0, 200) for _ in range(c.nvalues)]
    for i in range(5, 63):
        vals[i] = rnd.choice([rnd.uniform(-3.0, 3.0), 1.9882965087890625, 0.0, -1e30,
                              float.fromhex("0x1.fcfa7e0000000p+0")])
    if nonfinite is not None:
        vals[5 + nonfinite[0]] = nonfinite[1]
    return wire.encode_values(c, rnd.randrange(0, 65536), vals)


@st.composite
def _frames(draw):
    rnd = random.Random(draw(st.integers(0, 2 ** 32)))
    nf = draw(st.one_of(st.none(), st.tuples(st.integers(0, 57),
                                               st.sampled_from([math.nan, math.inf, -math.inf]))))
    f = bytearray(_tele_frame(rnd, nf))
    for _ in range(draw(st.integers(0, 3))):
        if not f:
            break
        kind = draw(st.integers(0, 5))
        pos = draw(st.integers(0, len(f) - 1))
        if kind == 0:
            f[pos] ^= 1 << draw(st.integers(0, 7))
        elif kind == 1:
            f[pos] = draw(st.sampled_from([0x7D, 0x7E, 0x5D, 0x5E]))
        elif kind == 2:
            del f[pos]
        elif kind == 3:
            f.insert(pos, draw(st.integers(0, 255)))
        elif kind == 4:
            f = f[:pos] + f[-1:]
        else:
            f = f + bytes(draw(st.binary(max_size=4)))
    return bytes(f)


def test_frame_body_reference_accepts_and_refuses_by_the_rules():
    from protocol import framing
    assert framing.MAX_STUFFED == 1038
    rnd = random.Random(1)
    n = _tele_codec().size + framing.OVERHEAD
    good = _tele_frame(rnd)
    body, finite = accel.reference.frame_body(good, *_frame_body_args(n))
    assert finite is True and len(body) == n and framing.check(body)
    assert accel.reference.frame_body(good[:-1], *_frame_body_args(n)) is None
    assert accel.reference.frame_body(good + good, *_frame_body_args(n)) is None
    assert accel.reference.frame_body(good, *_frame_body_args(n + 1)) is None
    bad = bytearray(good)
    bad[30] ^= 4
    assert accel.reference.frame_body(bytes(bad), *_frame_body_args(n)) is None
    nan = _tele_frame(rnd, (57, math.nan))
    assert accel.reference.frame_body(nan, *_frame_body_args(n))[1] is False
    with pytest.raises(ValueError, match="f32"):
        accel.reference.frame_body(good, n, framing.MAX_STUFFED, framing.CRC_RESIDUE, 18, 19)


@settings(max_examples=600)
@given(_frames())
def test_frame_body_reference_equals_the_independent_rules(data):
    from protocol import framing
    n = _tele_codec().size + framing.OVERHEAD
    assert accel.reference.frame_body(data, *_frame_body_args(n)) == \
        _independent_frame_body(data, n, (18, 250))


@needs_c
@settings(max_examples=1500)
@given(_frames(), st.sampled_from([0, 1, -1]))
@example(b"\x7e\x7e", 0)
@example(b"\x7e\x7d\x7e", 0)
@example(b"\x7e" + b"\x7d\x5d" * 2000 + b"\x7e", 0)
def test_frame_body_c_equals_reference(data, dlen):
    from protocol import framing
    n = _tele_codec().size + framing.OVERHEAD + dlen
    args = _frame_body_args(n)
    assert _outcome(C.frame_body, data, *args) == _outcome(accel.reference.frame_body, data,
                                                            *args)


@needs_c
def test_frame_body_c_refuses_bad_arguments_like_the_reference():
    from protocol import framing
    good = _tele_frame(random.Random(2))
    n = _tele_codec().size + framing.OVERHEAD
    for args in ((n, framing.MAX_STUFFED, framing.CRC_RESIDUE, 18, 19),
                 (n, framing.MAX_STUFFED, framing.CRC_RESIDUE, 0, n + 4),
                 (5000, framing.MAX_STUFFED, framing.CRC_RESIDUE, 18, 250)):
        with pytest.raises(ValueError):
            C.frame_body(good, *args)
        with pytest.raises(ValueError):
            accel.reference.frame_body(good, *args)
    with pytest.raises(TypeError):
        C.frame_body(bytearray(good), *_frame_body_args(n))


# ---- port_sender: the firmware's send on a direct port ---------------------------------------

_ids = st.one_of(st.integers(-5, 0x805), st.sampled_from([True, False, 2 ** 70, -2 ** 70, 3.0,
                                                          "1", None]))
_datas = st.one_of(st.binary(max_size=10), st.binary(max_size=10).map(bytearray),
                   st.binary(max_size=10).map(memoryview), st.sampled_from([[1, 2], "ab", None,
                                                                            7]))


def _send_outcome(send, port, can_id, data):
    try:
        r = ("ok", send(can_id, data))
    except Exception as e:
        r = ("raise", type(e).__name__, str(e))
    return r, [(i, bytes(d), type(d).__name__) for i, d in port.tx], port.tx_rejected


@needs_c
@settings(max_examples=500)
@given(st.lists(st.tuples(_ids, _datas, st.integers(0, 9)), min_size=1, max_size=12),
       st.integers(0, 4))
def test_port_sender_equals_directport_send(calls, capacity):
    ref = canbus.DirectPort(tx_capacity=capacity)
    got = canbus.DirectPort(tx_capacity=capacity)
    fast = C.port_sender(got, got.send)
    for can_id, data, event in calls:
        if event == 0:                    # the plant takes the queue (a new list)
            ref.tx, got.tx = [], []
        elif event == 1:                  # the capacity changes
            ref.tx_capacity = got.tx_capacity = capacity + 1
        assert _send_outcome(fast, got, can_id, data) == _send_outcome(ref.send, ref, can_id,
                                                                       data)


@needs_c
def test_port_sender_is_installed_on_the_plants_direct_ports_and_refuses_odd_ports():
    from sim_hil.plant import Plant
    prev = accel.set_backend("c")
    try:
        p = Plant(initial="standing")
    finally:
        accel.set_backend(prev)
    try:
        assert all(type(b.send).__name__ == "PortSender" for b in p.firmware_buses)
        assert p.firmware_buses[0].send(0x200, bytes(8)) is True
        assert p.firmware_buses[0].tx == [(0x200, bytes(8))]
    finally:
        p.close()

    class Slotted:
        __slots__ = ("tx", "tx_capacity")
    with pytest.raises(TypeError, match="plain instance attributes"):
        C.port_sender(Slotted(), print)

    class Prop(canbus.DirectPort):
        @property
        def tx_capacity(self):
            return 1

        @tx_capacity.setter
        def tx_capacity(self, v):
            pass
    with pytest.raises(TypeError, match="plain instance attributes"):
        C.port_sender(Prop(), print)
    assert accel.reference.port_sender(None, print) is print
