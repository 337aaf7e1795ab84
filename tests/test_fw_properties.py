"""Property tests of the firmware core (CPython only: hypothesis)."""
import math
import os
import sys

from hypothesis import given, settings
from hypothesis import strategies as st

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "portable"))

from _fw_fakes import Rig, stance_r  # noqa: E402
from firmware_py import actuator, c610  # noqa: E402
from firmware_py import config as C  # noqa: E402
from protocol import schema  # noqa: E402

speeds = st.floats(min_value=actuator.SIGN_BAND_RAD_S, max_value=60.0)
torques = st.floats(min_value=-3.2, max_value=3.2).filter(lambda t: abs(t) > 1e-3)


@given(speeds, st.booleans(), torques)
def test_inversion_matches_paper_model(w, neg, tau):
    w = -w if neg else w
    i = actuator.current_for_torque(tau, w)
    assert abs(actuator.torque_from_current(i, w, band=0) - tau) <= 0.01 * abs(tau)


@given(st.floats(-60, 60), st.floats(-10, 10))
def test_firmware_model_round_trip(w, i):
    tau = actuator.torque_from_current(i, w)
    assert abs(actuator.current_for_torque(tau, w) - i) < 1e-9


@given(st.lists(st.floats(-5, 5), min_size=3, max_size=3),
       st.lists(st.floats(-40, 40), min_size=3, max_size=3),
       st.floats(0.5, 10.0))
def test_leg_scaling_keeps_direction(tau3, dq3, lim):
    tau = tau3 + [0.0] * 9
    orig = list(tau)
    dq = dq3 + [0.0] * 9
    out = [0.0] * 12
    a = actuator.leg_currents(tau, dq, [lim] * 12, out, 0)
    assert 0.0 <= a <= 1.0
    for j in range(3):
        assert abs(tau[j] - a * orig[j]) < 1e-12
        assert abs(out[j]) <= lim + 1e-9


_COUNTS_PER_RAD = 8192 * 36 / (2 * math.pi)          # rotor counts per output radian


def _move(x, w, a, dt, w_max):
    """Position and speed after ``dt`` at acceleration ``a`` from (x, w), the speed clipped
    at +/-w_max (counts, counts/us, counts/us^2, us)."""
    w1 = w + a * dt
    if -w_max <= w1 <= w_max or a == 0:
        return x + (w + w1) / 2 * dt, w1
    w1 = w_max if w1 > 0 else -w_max
    t1 = (w1 - w) / a
    return x + (w + w1) / 2 * t1 + w1 * (dt - t1), w1


@settings(max_examples=300, deadline=None)
@given(st.floats(0, 8191), st.floats(-60, 60),
       st.lists(st.tuples(st.integers(1000, 8500), st.floats(0, 1), st.floats(-5000, 5000),
                          st.floats(-5000, 5000)), max_size=60))
def test_turn_count_follows_any_motion_within_the_bounds(x0, w0, gaps):
    """A rotor under any acceleration up to the bound (5000 rad/s^2 at the output: here two
    constant accelerations per gap, the bound's worst case being one full each way) with
    speeds within +/-60 rad/s, seen through frames (floor count, rounded rpm) at gaps of
    1..8.5 ms: wherever the firmware keeps the turn count it equals the true count, and it
    declares the turn lost exactly where the bound's uncertainty reaches half a turn."""
    k = _COUNTS_PER_RAD * 1e-6               # counts/us per rad/s
    w_max = 60.0 * k
    m = c610.MotorArray()
    x = x0                                   # rotor position, counts
    w = w0 * k
    t = 0
    rpm = lambda w: int(round(w * 60e6 / 8192))   # noqa: E731
    m.now_us = t
    m.feed(0, 0x201, c610.pack_feedback(int(math.floor(x)) % 8192, rpm(w), 0))
    for dt, frac, a1, a2 in gaps:
        t1 = int(dt * frac)
        x, w = _move(x, w, a1 * k * 1e-6, t1, w_max)
        x, w = _move(x, w, a2 * k * 1e-6, dt - t1, w_max)
        t += dt
        m.now_us = t
        r0 = m.last_rpm[0]
        m.feed(0, 0x201, c610.pack_feedback(int(math.floor(x)) % 8192, rpm(w), 0))
        u = dt * dt // 17044 + max(abs(r0), abs(rpm(w))) * 1000 // 7324 + 2
        if dt > 1500 and u >= 4096:
            assert m.turn_lost == 1
            break
        assert m.turn_lost == 0
        assert m.total[0] == int(math.floor(x)), (t, m.total[0], x)


@st.composite
def configs(draw):
    c = C.Config()
    c.watchdog_timeout_ms = draw(st.integers(5, 5000))
    c.damping_timeout_ms = draw(st.integers(0, 60000))
    c.feedback_timeout_ms = draw(st.integers(2, 1000))
    c.telemetry_decimation = draw(st.integers(1, 1000))
    c.current_limit_a = draw(st.floats(0.1, 10.0))
    lo = draw(st.lists(st.floats(-6.0, 0.0), min_size=12, max_size=12))
    c.q_min = lo
    c.q_max = [x + draw(st.floats(0.01, 6.0)) for x in lo]
    c.kp_max = draw(st.floats(0, 100))
    c.zero_offset = draw(st.lists(st.floats(-100, 100), min_size=12, max_size=12))
    return c


@given(configs())
def test_config_store_round_trip(c):
    assert c.check() is None
    back = C.unpack(c.pack())
    for name in C.FIELD_NAMES:
        a = getattr(c, name)
        b = getattr(back, name)
        if isinstance(a, list):
            for x, y in zip(a, b):
                assert abs(x - y) <= 1e-6 * (1 + abs(x))
        else:
            assert abs(a - b) <= 1e-6 * (1 + abs(a))


@given(st.sampled_from(C.FIELD_NAMES), st.floats(allow_nan=True, allow_infinity=True))
def test_config_errors_name_the_field(name, v):
    c = C.Config()
    cur = getattr(c, name)
    if isinstance(cur, list):
        cur[5] = v
        where = "%s[5]" % name
    else:
        setattr(c, name, v if isinstance(cur, float) else int(v) if math.isfinite(v) else v)
        where = name
    e = c.check()
    if e is not None:
        if name == "q_max" and e.field == "q_min[5]":      # the pair check names both
            assert "q_max" in str(e)
        else:
            assert e.field.startswith(name) and where.split("[")[0] in str(e)


@settings(max_examples=40)
@given(st.binary(max_size=2000))
def test_core_survives_any_host_bytes(data):
    r = Rig()
    r.run(2)
    r.send_raw(data)
    r.run(2)
    assert r.core.errors == 0


command = st.one_of(
    st.tuples(st.just("T"), st.lists(st.one_of(st.floats(-6, 6), st.just(math.nan)),
                                     min_size=12, max_size=12)),
    st.tuples(st.just("P"), st.lists(st.floats(-3, 3), min_size=12, max_size=12)),
    st.tuples(st.just("C"), st.floats(-0.05, 0.05)),
    st.tuples(st.sampled_from(["ARM", "DISARM", "ESTOP", "CLEAR_ESTOP", "WAIT"]), st.none()),
)


@settings(max_examples=40)
@given(st.lists(command, max_size=25))
def test_random_sessions_respect_limits(cmds):
    r = Rig()
    r.run(3)
    r.hello()
    for kind, arg in cmds:
        if kind == "T":
            r.torque(arg)
        elif kind == "P":
            r.jpd(arg, kp=5.0, kd=0.1)
        elif kind == "C":
            r.cart([x + arg for x in stance_r()])
        elif kind == "WAIT":
            r.run(60)
        else:
            r.send(kind)
        r.run(1)
        sp = r.sent_setpoints()
        lim_ma = r.core.config.current_limit_a * 1000 + 1
        assert all(abs(x) <= lim_ma for x in sp), sp
        s = r.core.status
        if s & schema.STATUS_ESTOP or r.core.mode == schema.MODE_IDLE:
            assert sp == [0] * 12, (kind, sp)
        if not s & schema.STATUS_ARMED:
            assert r.core.mode in (schema.MODE_IDLE, schema.MODE_DAMPING)
    assert r.core.errors == 0


_tau = st.floats(-6, 6, allow_nan=False)
_dq = st.one_of(st.floats(-60, 60), st.floats(-0.06, 0.06), st.just(0.0))


@given(st.lists(_tau, min_size=12, max_size=12), st.lists(_dq, min_size=12, max_size=12),
       st.lists(st.floats(0.5, 10.0), min_size=12, max_size=12))
def test_all_currents_equals_leg_currents_per_leg(tau, dq, lims):
    """The tick's one-pass ``all_currents`` (its own inline copy of the inverse model) gives
    exactly what ``leg_currents`` gives leg by leg: currents, scaled torques, scales, mask."""
    tau_a, out_a, scale = list(tau), [0.0] * 12, [0.0] * 4
    mask = actuator.all_currents(tau_a, dq, lims, actuator.MODEL, out_a, scale)
    tau_b, out_b = list(tau), [0.0] * 12
    want_mask = 0
    for leg in range(4):
        a = actuator.leg_currents(tau_b, dq, lims, out_b, 3 * leg)
        assert scale[leg] == a
        if a < 1.0:
            want_mask |= 1 << leg
    assert mask == want_mask
    assert tau_a == tau_b and out_a == out_b
    # and on legs that needed no scaling the currents are the paper's inverted model,
    # clamped to the limit (friction compensation alone can exceed it at zero torque)
    for j in range(12):
        if not (mask >> (j // 3)) & 1:
            i = actuator.current_for_torque(tau[j], dq[j])
            assert out_a[j] == max(-lims[j], min(lims[j], i))
