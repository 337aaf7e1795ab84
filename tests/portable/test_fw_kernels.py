"""The C kernels (``pupper_kernels``, compiled into the qemu Cortex-M7 and Teensy images)
equal their Python references (``firmware_py.kernels``' sources) bit for bit, on many
random inputs: ordinary values, branch edges (zero, signed zero, the actuator's sign band,
joint limits, the C610 range), huge values, infinities and NaN, with the same exceptions
where the reference raises. Runs wherever the C module is importable (the images: their
portable test run); skipped elsewhere (CPython, the unix port, a stock MicroPython)."""
import math
import struct
from array import array

from firmware_py import actuator, c610, command_decoding, control, estimator, kernels, packing, safety

N = 400                     # random cases per kernel
NATIVE = kernels.native
try:
    import pytest
    pytestmark = pytest.mark.skipif(NATIVE is None, reason="no pupper_kernels C module")
except ImportError:          # MicroPython: the tests below return at once without it
    pass

INF = float("inf")
NAN = float("nan")
HUGE = float("1e300")        # (from a string: a frozen image's float32 constant table
TINY = float("5e-324")       # cannot hold these literals)


class Rng:
    """Deterministic 31-bit LCG (portable: no ``random`` needed)."""

    def __init__(self, seed):
        self.x = seed

    def u(self):
        self.x = (self.x * 1103515245 + 12345) & 0x7FFFFFFF
        return self.x / 2147483648.0

    def uniform(self, lo, hi):
        return lo + (hi - lo) * self.u()

    def pick(self, seq):
        return seq[int(self.u() * len(seq)) % len(seq)]

    def value(self, lo, hi, specials, p_special=0.15):
        if self.u() < p_special:
            return self.pick(specials)
        return self.uniform(lo, hi)

    def vec(self, n, lo, hi, specials=(0.0, -0.0), p_special=0.15):
        return [self.value(lo, hi, specials, p_special) for _ in range(n)]


def _bits(x):
    if x != x:
        return "nan"
    return struct.pack("<d", x)


def _same(a, b, what):
    assert len(a) == len(b), what
    for i in range(len(a)):
        assert _bits(a[i]) == _bits(b[i]), "%s[%d]: C %r != reference %r" % (what, i, a[i], b[i])


def _run(fn, args):
    """(result, exception type name) of fn(*args)."""
    try:
        return fn(*args), None
    except Exception as e:
        return None, type(e).__name__


def _d(values):
    return array("d", values)


def _compare(name, ref, make_args, outputs, cases=N, seed=1):
    """For ``cases`` argument sets (``make_args(rng)`` -> list; the indices ``outputs`` are
    written by the kernel: each side gets its own copy), the C kernel and the reference
    return the same value (or raise the same exception) and write the same bits."""
    c_fn = getattr(NATIVE, name)
    rng = Rng(seed)
    for case in range(cases):
        args = make_args(rng)
        a_ref = list(args)
        a_c = list(args)
        for k in outputs:
            a_ref[k] = _d(args[k])
            a_c[k] = _d(args[k])
        r_ref, e_ref = _run(ref, a_ref)
        r_c, e_c = _run(c_fn, a_c)
        what = "%s case %d" % (name, case)
        assert e_c == e_ref, "%s: C raised %r, reference %r" % (what, e_c, e_ref)
        if e_ref is not None:
            continue
        assert r_c == r_ref, "%s: C returned %r, reference %r" % (what, r_c, r_ref)
        for k in outputs:
            _same(a_c[k], a_ref[k], "%s arg %d" % (what, k))


_ANGLE_SPECIALS = (0.0, -0.0, math.pi, -math.pi / 2, 1e-300, 50.0)
_ANY = (0.0, -0.0, INF, -INF, NAN, HUGE, -HUGE, TINY)


def test_control_laws_equal_their_references():
    if NATIVE is None:
        return
    _compare("damping", control.damping,
             lambda r: [r.vec(12, -60.0, 60.0, _ANY), r.value(0.0, 3.0, (0.0, 2.5)),
                        [0.0] * 12], (2,))
    _compare("torque", control.torque, lambda r: [r.vec(12, -4.0, 4.0, _ANY), [0.0] * 12],
             (1,))
    _compare("joint_pd", control.joint_pd,
             lambda r: [r.vec(12, -3.0, 3.0, _ANY), r.vec(12, -60.0, 60.0, _ANY),
                        tuple(r.vec(12, -3.0, 3.0)), tuple(r.vec(12, -60.0, 60.0)),
                        tuple(r.vec(12, 0.0, 60.0)), tuple(r.vec(12, 0.0, 5.0)),
                        tuple(r.vec(12, -4.0, 4.0)), [0.0] * 12], (7,))
    _compare("cartesian_prepare", control.cartesian_prepare,
             lambda r: [tuple(r.vec(12, -0.25, 0.25, _ANY)), tuple(r.vec(12, -10.0, 10.0)),
                        tuple(r.vec(12, -100.0, 100.0)), tuple(r.vec(12, 0.0, 5000.0)),
                        tuple(r.vec(12, 0.0, 250.0)), control.ORIGINS, [0.0] * 12], (6,))


def test_cartesian_impedance_equals_its_reference():
    if NATIVE is None:
        return
    # joint angles over several turns (sin/cos far from 0), with inf (math domain error)
    _compare("cartesian_impedance", control.cartesian_impedance,
             lambda r: [r.vec(12, -7.0, 7.0, _ANGLE_SPECIALS + (INF, NAN), 0.05),
                        r.vec(12, -60.0, 60.0, _ANY, 0.05), tuple(r.vec(12, -500.0, 500.0)),
                        tuple(r.vec(12, 0.0, 5000.0)), tuple(r.vec(12, 0.0, 250.0)),
                        control.GEOMETRY, [0.0] * 12], (6,), cases=2 * N)


def test_limit_positions_equals_its_reference():
    if NATIVE is None:
        return

    def args(r):
        lo = r.vec(12, -2.0, 0.0, (-1.309, -0.785))
        hi = r.vec(12, 0.0, 2.0, (4.451, 0.785))
        inside = r.u() < 0.3        # often every joint inside: the common case
        q = [r.value(lo[j], hi[j], (lo[j], hi[j])) if inside else
             r.value(-3.0, 3.0, (lo[j], hi[j], NAN, INF, -INF)) for j in range(12)]
        return [q, r.vec(12, -60.0, 60.0, _ANY), lo, hi, 5.0, 0.2,
                r.vec(12, -4.0, 4.0, _ANY)]
    _compare("limit_positions", control.limit_positions, args, (6,), cases=2 * N)


def test_all_currents_equals_its_reference():
    if NATIVE is None:
        return
    band = actuator.SIGN_BAND_RAD_S
    dq_specials = (0.0, -0.0, band, -band, 0.5 * band, -0.999 * band, 60.0, INF, NAN)

    def args(r):
        scale = r.pick((1.0, 3.0, 10.0))       # from unsaturated to mostly saturated
        return [r.vec(12, -scale, scale, (0.0, -0.0, 8.0, -8.0, NAN, INF, HUGE)),
                r.vec(12, -2.0 * band, 2.0 * band, dq_specials) if r.u() < 0.5
                else r.vec(12, -60.0, 60.0, dq_specials),
                r.vec(12, 0.1, 10.0, (0.1, 4.0, 7.0, 10.0)), actuator.MODEL,
                [0.0] * 12, [0.0] * 4]
    _compare("all_currents", actuator.all_currents, args, (0, 4, 5), cases=3 * N)


def test_command_frames_equal_their_reference():
    if NATIVE is None:
        return
    specials = (0.0, -0.0, 0.0005, -0.0005, 0.0015, -0.0025, 9.9995, -9.9995, 10.0,
                -10.0, 9.9994999, 20.0, INF, -INF, NAN)
    c_fn = NATIVE.command_frames_into
    rng = Rng(7)
    for case in range(N):
        cur = rng.vec(12, -12.0, 12.0, specials, 0.3)
        k_ma = [rng.pick((1000.0, -1000.0)) for _ in range(12)]
        bus = case & 1
        want = (bytearray(8), bytearray(8))
        got = (bytearray(8), bytearray(8))
        c610.command_frames_into(cur, k_ma, bus, want[0], want[1])
        c_fn(_d(cur), k_ma, bus, got[0], got[1])
        assert got == want, "case %d: %r != %r for %r" % (case, got, want, cur)
    for bad in (-1, 2):
        assert _run(c_fn, ([0.0] * 12, [1000.0] * 12, bad, bytearray(8), bytearray(8)))[1] \
            == _run(c610.command_frames_into,
                    ([0.0] * 12, [1000.0] * 12, bad, bytearray(8), bytearray(8)))[1] \
            == "ValueError"


def test_attitude_update_equals_its_reference():
    if NATIVE is None:
        return
    g = estimator.G

    def args(r):
        w = r.uniform(-1.0, 1.0)
        x = r.uniform(-1.0, 1.0)
        y = r.uniform(-1.0, 1.0)
        z = r.uniform(-1.0, 1.0)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        q = [w / n, x / n, y / n, z / n]
        if r.u() < 0.02:
            q = [0.0, 0.0, 0.0, 0.0]              # 1 / 0: ZeroDivisionError in both
        level = r.u() < 0.5                        # near 1 g (correction) or anything
        acc = [r.uniform(-0.3, 0.3) * g, r.uniform(-0.3, 0.3) * g, r.uniform(0.8, 1.2) * g]
        if not level:
            acc = r.vec(3, -2.0 * g, 2.0 * g, (0.0, NAN, INF, HUGE), 0.1)
        imu = r.vec(3, -10.0, 10.0, (0.0, 1e-9, NAN), 0.05) + acc
        ki = r.pick((0.0, estimator.KI_DEFAULT, 5.0))
        return [q, r.vec(3, -0.25, 0.25, (0.2, -0.2, 0.0)), imu,
                r.pick((estimator.KP_DEFAULT, 0.0, 10.0)), ki,
                r.pick((0.001, 0.002, 0.05, r.uniform(0.0, 0.05))), estimator.LIMITS]
    _compare("attitude_update", estimator.attitude_update, args, (0, 1), cases=2 * N)


def test_c_kernels_take_lists_tuples_and_float32_arrays():
    """The C kernels read any sequence of floats and write arrays or lists alike (the
    tests above use double arrays): list, tuple, array('f') in, list out."""
    if NATIVE is None:
        return
    rng = Rng(3)
    q = rng.vec(12, -2.0, 2.0)
    dq = rng.vec(12, -20.0, 20.0)
    qr = rng.vec(12, -2.0, 2.0)
    gains = rng.vec(12, 0.0, 10.0)
    want = _d([0.0] * 12)
    control.joint_pd(q, dq, qr, dq, gains, gains, qr, want)
    out = [0.0] * 12
    NATIVE.joint_pd(tuple(q), _d(dq), qr, tuple(dq), _d(gains), gains, _d(qr), out)
    _same(out, want, "list output")
    f32 = array("f", q)
    ref32 = _d([0.0] * 12)
    control.joint_pd([float(x) for x in f32], dq, qr, dq, gains, gains, qr, ref32)
    out32 = array("f", [0.0] * 12)
    NATIVE.joint_pd(f32, dq, qr, dq, gains, gains, qr, out32)
    for j in range(12):
        assert out32[j] == array("f", [ref32[j]])[0]


def test_c_kernels_refuse_bad_arguments_and_change_nothing():
    """A short or non-float argument raises TypeError naming it, before any output is
    written."""
    if NATIVE is None:
        return
    tau = _d([7.0] * 12)
    for bad_args, field in (
            (([0.0] * 11, [0.0] * 12, [0.0] * 12, [0.0] * 12, [0.0] * 12, [0.0] * 12,
              [0.0] * 12, tau), "q"),
            (([0.0] * 12, [0.0] * 12, [0.0] * 12, [0.0] * 12, bytearray(96), [0.0] * 12,
              [0.0] * 12, tau), "kp"),
            (([0.0] * 12, [0.0] * 12, [0.0] * 12, [0.0] * 12, [0.0] * 12, [0.0] * 12,
              [0.0] * 12, (0.0,) * 12), "tau")):
        try:
            NATIVE.joint_pd(*bad_args)
            raise AssertionError("no error for a bad %s" % field)
        except TypeError as e:
            assert str(e).startswith(field + ":"), str(e)
        assert list(tau) == [7.0] * 12


def test_kernels_module_uses_the_c_module():
    if NATIVE is None:
        return
    assert kernels.NATIVE
    for name in ("damping", "torque", "joint_pd", "cartesian_prepare", "cartesian_impedance",
                 "limit_positions", "all_currents", "command_frames_into", "attitude_update",
                 "unstuff_frame_into", "unpack_f32le_into", "first_outside"):
        assert getattr(kernels, name) is getattr(NATIVE, name), name


def test_pack_fields_into_equals_its_reference():
    """Random plans (every wire type, counts, offsets, list / tuple / array sources, start
    offsets) over float32 edges and integers past their width, both signs."""
    if NATIVE is None:
        return
    # float32 edges (from strings, like HUGE): the largest float32, just past it (rounds
    # to inf), a tie between two float32, the smallest subnormal and below half of it
    specials = (0.0, -0.0, INF, -INF, NAN, HUGE, -HUGE, TINY, float("3.4028235e38"),
                float("3.4028236e38"), float("1.0000000596046448"), float("1e-45"),
                float("7e-46"))
    widths = {"B": 1, "b": 1, "H": 2, "h": 2, "I": 4, "i": 4, "f": 4, "d": 8}
    codes = "BbHhIifd"
    int_specials = (0, -1, 1 << 31, (1 << 32) - 1, 1 << 32, (1 << 40) + 0x7E, -(1 << 31) - 1,
                    0x3FFFFFFF, 0x40000000, 255, 256, -128, -129, 32767, 65535, 65536)
    c_fn = NATIVE.pack_fields_into
    rng = Rng(11)
    for case in range(N):
        ints = [rng.pick(int_specials) if rng.u() < 0.4 else int(rng.uniform(-3e9, 3e9))
                for _ in range(20)]
        floats = rng.vec(20, -1e6, 1e6, specials, 0.3)
        kind = case % 3
        fsrc = _d(floats) if kind == 1 else (tuple(floats) if kind == 2 else floats)
        sources = [ints, fsrc, tuple(ints)]
        plan = array("H")
        off = int(rng.u() * 4)
        for _ in range(1 + int(rng.u() * 8)):
            code = rng.pick(codes)
            count = 1 + int(rng.u() * 12)
            start = int(rng.u() * (20 - count))
            src = 1 if code in "fd" else rng.pick((0, 2))
            for v in (off, ord(code), count, src, start):
                plan.append(v)
            off += widths[code] * count
        want = bytearray(b"\xa5" * (off + 3))
        got = bytearray(want)
        packing.pack_fields_into(want, plan, sources)
        c_fn(got, plan, sources)
        assert got == want, "case %d: %r != %r for %r" % (case, got, want, list(plan))
    # a plan past the buffer, an unknown type, a source index out of range: refused
    # before anything is written
    for entry in ((0, ord("f"), 12, 1, 0), (0, ord("s"), 1, 0, 0), (0, ord("B"), 1, 5, 0)):
        buf = bytearray(47)
        plan = array("H", (0, ord("B"), 1, 0, 0) + entry)
        assert _run(c_fn, (buf, plan, [[1], [1.0] * 12]))[1] == "ValueError"
        assert buf == bytearray(47)


def test_joint_state_equals_its_reference():
    if NATIVE is None:
        return
    specials = (0, 1, -1, 8191, 8192, -8192, 32767, -32768, 1 << 29, -(1 << 29), 1 << 40)
    rng = Rng(17)

    def ints(n, lo, hi):
        return [rng.pick(specials) if rng.u() < 0.2 else int(rng.uniform(lo, hi))
                for _ in range(n)]

    def args(r):
        signs = [r.pick((1.0, -1.0)) for _ in range(12)]
        return [int(r.u() * 4096), ints(12, -300000, 300000), ints(12, -9000, 9000),
                ints(12, -10000, 10000), [s * c610.RAD_PER_COUNT for s in signs],
                [s * c610.RAD_S_PER_RPM for s in signs], [s * 0.001 for s in signs],
                r.vec(12, -4.0, 4.0, (0.0, -0.0, INF, NAN)),
                r.pick((c610.WINDUP_RAD_PER_A, 0.0, -1e-3, 0.37, INF)), r.vec(12, -9.0, 9.0),
                r.vec(12, -9.0, 9.0), r.vec(12, -9.0, 9.0)]
    _compare("joint_state", c610.joint_state, args, (9, 10, 11))


def test_outside_band_equals_its_reference():
    if NATIVE is None:
        return
    lim = 7.5
    specials = (lim, -lim, 7.500000000000001, -7.500000000000001, 0.0, -0.0, INF, -INF, NAN)
    c_fn = NATIVE.outside_band
    rng = Rng(19)
    for case in range(N):
        x = rng.vec(12, -9.0, 9.0, specials, 0.3)
        if case % 2:
            x = _d(x)
        n = 12 if case % 3 else int(rng.u() * 13)
        want = safety.outside_band(x, -lim, lim, n)
        assert c_fn(x, -lim, lim, n) == want, "case %d: %r" % (case, x)
        # per-element bounds (a list, an array, mixed with a number)
        lo = rng.vec(12, -9.0, 0.0, (-lim, 0.0, -0.0, NAN))
        hi = _d(rng.vec(12, 0.0, 9.0, (lim, 0.0, INF)))
        for bound_lo, bound_hi in ((lo, hi), (lo, lim), (-lim, hi)):
            want = safety.outside_band(x, bound_lo, bound_hi, n)
            assert c_fn(x, bound_lo, bound_hi, n) == want, "case %d: %r" % (case, x)
    assert c_fn([NAN] * 12, -lim, lim, 12) == 0xFFF
    assert c_fn([1.0] * 12, 0, 2, 12) == 0 == safety.outside_band([1.0] * 12, 0, 2, 12)


def test_thermal_update_equals_its_reference():
    if NATIVE is None:
        return
    trip = safety.THERMAL_TRIP_A2
    release = safety._THERMAL_RELEASE_A2

    def args(r):
        i2t = r.vec(12, 0.0, 1.2 * trip, (0.0, trip, release, trip * 0.9999, INF, NAN), 0.2)
        cur = r.vec(12, -12.0, 12.0, (0.0, -0.0, 10.0, INF, NAN), 0.1)
        return [cur, i2t, r.pick((8e-3 / safety.THERMAL_TAU_S, 0.5, 0.0)), trip, release]
    _compare("thermal_update", safety.thermal_update, args, (1,))


def test_frame_into_equals_its_reference():
    """Whole frames (fields, CRC-32, stuffing) on random plans whose bytes are often flag
    and escape bytes; a too small ``out`` is refused by both."""
    if NATIVE is None:
        return
    from protocol import framing
    rng = Rng(23)
    for case in range(N // 4):
        nf = 1 + int(rng.u() * 60)
        ints = [rng.pick((0x7E, 0x7D, 0x7E7D, 0x7D7E7D7E, int(rng.u() * 2 ** 31)))
                for _ in range(nf)]
        plan = array("H")
        off = 0
        for k in range(nf):
            code = rng.pick("BHI")
            for v in (off, ord(code), 1, 0, k):
                plan.append(v)
            off += {"B": 1, "H": 2, "I": 4}[code]
        outs = []
        for fn in (NATIVE.frame_into, packing.frame_into):
            raw = bytearray(off + 4)
            out = bytearray(2 * len(raw) + 2)
            m = fn(raw, plan, [ints], out)
            outs.append(bytes(out[:m]))
        assert outs[0] == outs[1], "case %d" % case
        body = bytearray(off)
        packing.pack_fields_into(body, plan, [ints])
        assert outs[0] == framing.seal(bytes(body)), "case %d" % case
    plan = array("H", (0, ord("I"), 1, 0, 0))
    for fn in (NATIVE.frame_into, packing.frame_into):
        assert _run(fn, (bytearray(8), plan, [[1]], bytearray(17)))[1] == "ValueError"


_MOTOR_LISTS = ("seen", "last", "total", "last_us", "last_rpm", "still_us", "band_lo",
                "band_hi", "inconsistent_us", "last_ma", "lost_us", "stuck_us",
                "fb_received", "fb_missing")
_MOTOR_INTS = ("lost_new", "turn_lost", "stuck", "turn_ambiguous", "frames", "unknown_frames",
               "fresh", "now_us")


def _same_motors(a, b, what):
    for name in _MOTOR_LISTS:
        assert list(getattr(a, name)) == list(getattr(b, name)), "%s: %s %r != %r" % (
            what, name, list(getattr(a, name)), list(getattr(b, name)))
    for name in _MOTOR_INTS:
        assert getattr(a, name) == getattr(b, name), "%s: %s %r != %r" % (
            what, name, getattr(a, name), getattr(b, name))
    for name in ("q", "dq", "current"):
        _same(getattr(a, name), getattr(b, name), "%s: %s" % (what, name))


def test_decode_feedback_equals_its_reference():
    """Random feedback streams on both buses (moving and standing rotors, current ramps,
    speed readings past the stuck threshold, gaps up to 20 ms, late and doubled frames,
    unknown ids, short frames, the clock wrapping at 2^30): the C decoder and the
    reference leave every counter, band, mask and float of the MotorArray equal."""
    if NATIVE is None:
        return
    ref = c610.MotorArray()
    ref._decode_feedback = c610.decode_feedback
    ref._joint_state = c610.joint_state
    nat = c610.MotorArray()
    assert nat._decode_feedback is NATIVE.decode_feedback
    rng = Rng(29)
    zero = rng.vec(12, -1.0, 1.0)
    for arr in (ref, nat):
        arr.rehome(list(zero))
    counts = [int(rng.u() * 8192) for _ in range(12)]
    rpms = [0] * 12
    mas = [int(rng.uniform(-3000, 3000)) for _ in range(12)]
    modes = [0] * 12
    now = (1 << 30) - 40000                 # wraps after about 40 steps
    for step in range(700):
        r = rng.u()
        now += 1000 if r < 0.8 else rng.pick((0, 300, 1600, 3000, 5000, 9000, 20000))
        now &= 0x3FFFFFFF
        for arr in (ref, nat):
            arr.now_us = now
        for bus in (0, 1):
            frames = []
            for k in range(6):
                j = 6 * bus + k
                if rng.u() < 0.05:
                    modes[j] = int(rng.u() * 3)     # 0 moving, 1 standing, 2 standing + fast rpm
                if rng.u() < 0.08:
                    continue                         # a lost frame
                if modes[j] == 0:
                    rpms[j] = int(rng.uniform(-9000, 9000)) if rng.u() < 0.2 else rpms[j]
                    counts[j] = (counts[j] + rpms[j] // 7 + int(rng.uniform(-50, 50))) % 8192
                else:
                    rpms[j] = rng.pick((0, 5, -5, 299, -299)) if modes[j] == 1 else \
                        rng.pick((300, -300, 1200))
                r = rng.u()
                if r < 0.6:
                    mas[j] += int(rng.uniform(-60, 60))
                elif r < 0.8:
                    mas[j] += int(rng.uniform(-2500, 2500))   # (else: the same current)
                mas[j] = max(-32768, min(32767, mas[j]))
                frames.append((0x201 + k, c610.pack_feedback(counts[j], rpms[j], mas[j])))
                if rng.u() < 0.03:                   # the same motor twice in one tick
                    frames.append((0x201 + k, c610.pack_feedback(counts[j], rpms[j], mas[j])))
            if rng.u() < 0.05:
                frames.append((0x207, bytes(8)))     # not a motor of ours
            if rng.u() < 0.03:
                frames.append((0x203, b"\x01\x02\x03"))   # too short
            for arr in (ref, nat):
                arr.apply_frames(bus, list(frames), len(frames))
            _same_motors(nat, ref, "step %d bus %d" % (step, bus))
        if step % 50 == 49:
            for arr in (ref, nat):
                arr.lost_new = 0
                arr.stuck = 0
                arr.take_fresh()
    assert ref.turn_lost and ref.stuck_us != [0] * 12 and ref.fb_missing[0] > 0
    assert ref.turn_ambiguous >= 0 and ref.unknown_frames > 0


def test_decode_feedback_turn_prediction_edges_equal_the_reference():
    """Two frames per joint, the second after a gap, with the count placed at the edges of
    the turn prediction: the predicted displacement p (floored, negative speeds included)
    plus or minus the bound u and one count either side, and half a turn away. The C
    decoder and the reference agree on every unwrapped count and ambiguity."""
    if NATIVE is None:
        return
    rng = Rng(31)
    for case in range(N // 2):
        ref = c610.MotorArray()
        ref._decode_feedback = c610.decode_feedback
        ref._joint_state = c610.joint_state
        nat = c610.MotorArray()
        t0 = int(rng.u() * (1 << 30))
        dt = rng.pick((1501, 1600, 2500, 4000, 6000, 8000, 12000, 15999, 16000))
        frames0 = []
        frames1 = []
        for k in range(6):
            r0 = int(rng.uniform(-9000, 9000))
            rpm = r0 + int(rng.uniform(-400, 400))
            c0 = int(rng.u() * 8192)
            p = ((rpm + r0) >> 1) * min(dt, 16000) // 7324
            u = dt * dt // 17044 + max(abs(rpm), abs(r0)) * 1000 // 7324 + 2
            d = rng.pick((u - 1, u, u + 1, -u - 1, -u, -u + 1, 4095, 4096, -4096, -4097, 0))
            frames0.append((0x201 + k, c610.pack_feedback(c0, r0, 0)))
            frames1.append((0x201 + k, c610.pack_feedback((c0 + p + d) % 8192, rpm, 0)))
        for arr in (ref, nat):
            arr.now_us = t0
            arr.apply_frames(0, frames0, len(frames0))
            arr.now_us = (t0 + dt) & 0x3FFFFFFF
            arr.apply_frames(0, frames1, len(frames1))
        _same_motors(nat, ref, "case %d" % case)


# ---- command decoding ----

def test_unstuff_frame_into_equals_its_reference():
    """Whole frames (bodies full of 0x7E / 0x7D), and the same corrupted: a flipped bit,
    cut short, an inner flag, a bad or trailing escape, a destination too small, garbage;
    the C kernel and protocol.framing's reference agree on the length and the body."""
    if NATIVE is None:
        return
    from protocol import framing
    c_fn = NATIVE.unstuff_frame_into
    rng = Rng(29)
    n_ok = 0
    for case in range(N):
        size = int(rng.u() * 300)
        body = bytes(rng.pick((0x7E, 0x7D, 0x5E, 0x5D, 0x20, int(rng.u() * 256)))
                     for _ in range(size))
        frame = bytearray(framing.seal(body))
        kind = case % 8
        if kind == 1:
            k = 1 + int(rng.u() * (len(frame) - 2))
            frame[k] ^= 1 << int(rng.u() * 8)
        elif kind == 2:
            frame = frame[:int(rng.u() * len(frame))] + b"\x7e"
        elif kind == 3:
            frame[1 + int(rng.u() * (len(frame) - 2))] = 0x7E
        elif kind == 4:
            k = 1 + int(rng.u() * (len(frame) - 2))
            frame[k:k] = rng.pick((b"\x7d\x00", b"\x7d\x7d", b"\x7d"))
        elif kind == 5:
            frame = frame[:-1] + b"\x7d\x7e"
        elif kind == 6:
            frame = bytearray(int(rng.u() * 256) for _ in range(size + 2))
            frame[0] = 0x7E
        n = len(frame) if rng.u() < 0.8 else int(rng.u() * (len(frame) + 1))
        cap = framing.MAX_BODY if kind != 7 else size + 4 - int(rng.u() * 3)
        got = bytearray(b"\xa5" * cap)
        want = bytearray(b"\xa5" * cap)
        src = bytes(frame) if case % 2 else frame
        m = c_fn(src, n, got)
        assert m == framing.unstuff_frame_into(src, n, want), "case %d: %r" % (case, frame)
        if m >= 0:
            assert got[:m] == want[:m], "case %d" % case
            if kind in (0, 7) and n == len(frame):
                assert bytes(got[:m]) == body + struct.pack("<I", framing.crc32(body))
            n_ok += 1
        elif kind == 0 and n == len(frame):
            raise AssertionError("case %d: an intact frame refused" % case)
    assert n_ok > N // 10, n_ok
    for fn in (c_fn, framing.unstuff_frame_into):
        assert _run(fn, (b"\x7e\x7e", 3, bytearray(8)))[1] == "ValueError"
        assert fn(b"", 0, bytearray(8)) == -1


def test_unpack_f32le_into_equals_its_reference():
    """Random float32 words (NaN, inf, subnormals, signed zeros) into array('d'),
    array('f') and lists; the same values, bit for bit, and the same first non-finite."""
    if NATIVE is None:
        return
    c_fn = NATIVE.unpack_f32le_into
    words = (0x7F800000, 0xFF800000, 0x7FC00000, 0x7F800001, 0xFFFFFFFF, 0x00000001,
             0x80000000, 0x00000000, 0x7F7FFFFF, 0x3F800000)
    rng = Rng(31)
    for case in range(N):
        n = int(rng.u() * 61)
        offset = int(rng.u() * 5)
        raw = bytearray(int(rng.u() * 256) for _ in range(offset))
        for i in range(n + 1):
            if rng.u() < 0.1:
                w = rng.pick(words)
            else:
                w = (int(rng.u() * 2) << 31) | (int(100 + rng.u() * 55) << 23) | int(
                    rng.u() * (1 << 23))
            raw += struct.pack("<I", w)
        kind = case % 3
        if kind == 0:
            a, b = _d([0.5] * n), _d([0.5] * n)
        elif kind == 1:
            a, b = array("f", [0.5] * n), array("f", [0.5] * n)
        else:
            a, b = [0.5] * n, [0.5] * n
        src = bytes(raw) if case % 2 else raw
        r_c = c_fn(src, offset, a, n)
        r_ref = command_decoding.unpack_f32le_into(src, offset, b, n)
        assert r_c == r_ref, "case %d: C %r, reference %r" % (case, r_c, r_ref)
        _same(a, b, "case %d" % case)
    for fn in (c_fn, command_decoding.unpack_f32le_into):
        assert _run(fn, (bytes(47), 0, _d([0.0] * 12), 12))[1] == "ValueError"


def test_first_outside_equals_its_reference():
    if NATIVE is None:
        return
    c_fn = NATIVE.first_outside
    rng = Rng(37)
    for case in range(N):
        n = int(rng.u() * 61)
        lo = rng.vec(n, -9.0, 0.0, (-7.5, 0.0, -0.0, -INF))
        hi = rng.vec(n, 0.0, 9.0, (7.5, 0.0, INF))
        x = []
        for i in range(n):
            r = rng.u()
            if r < 0.9:
                x.append(lo[i] + (hi[i] - lo[i]) * rng.u())
            else:
                x.append(rng.pick((lo[i], hi[i], NAN, INF, -INF, hi[i] + 1e-9,
                                   lo[i] - 1e-9, -0.0)))
        if case % 2:
            x, lo = _d(x), _d(lo)
        want = command_decoding.first_outside(x, lo, hi, n)
        assert c_fn(x, lo, hi, n) == want, "case %d: %r" % (case, x)
    assert c_fn([NAN] * 3, [0.0] * 3, [1.0] * 3, 3) == 0
    assert c_fn([0.5, 1.0, 2.0], [0.0] * 3, [1.0] * 3, 3) == 2
    assert c_fn([0.5, 1.0, 2.0], [0.0] * 3, [1.0] * 3, 2) == -1
