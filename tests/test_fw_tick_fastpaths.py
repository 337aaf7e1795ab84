"""Hypothesis: the tick's fused saturation path (``actuator.all_currents``) equals the
reference ``leg_currents`` (``current_for_torque`` + ``torque_scale_for_limit``) bit for
bit, with inputs concentrated where the paths branch: zero and signed-zero torques, speeds
at and inside the sign band, limits low enough that friction compensation alone exceeds
them. The command frames equal their loop form; the batch feedback decode equals the
one-frame path; the one-pass accept test is exactly the bounds."""
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import actuator

BAND = actuator.SIGN_BAND_RAD_S
_tau = st.one_of(st.floats(-8.0, 8.0, allow_nan=False), st.sampled_from([0.0, -0.0]),
                 st.floats(-0.05, 0.05))
_dq = st.one_of(st.floats(-60.0, 60.0), st.floats(-2 * BAND, 2 * BAND),
                st.sampled_from([0.0, -0.0, BAND, -BAND]))
_lim = st.one_of(st.floats(0.1, 10.0), st.sampled_from([0.1, 4.0, 7.0]))


def _bits(xs):
    return struct.pack("<%dd" % len(xs), *xs)


@settings(max_examples=600)
@given(st.lists(_tau, min_size=12, max_size=12), st.lists(_dq, min_size=12, max_size=12),
       st.lists(_lim, min_size=12, max_size=12))
def test_fused_saturation_path_equals_leg_currents_bit_for_bit(tau, dq, lim):
    tau_b, out_b = list(tau), [0.0] * 12
    want, scales = 0, []
    for leg in range(4):
        a = actuator.leg_currents(tau_b, dq, lim, out_b, 3 * leg)
        scales.append(a)
        want |= (a < 1.0) << leg
    tau_a, out_a, scale = list(tau), [0.0] * 12, [0.0] * 4
    mask = actuator.all_currents(tau_a, dq, lim, actuator.MODEL, out_a, scale)
    assert mask == want
    assert _bits(scale) == _bits(scales)
    assert _bits(tau_a) == _bits(tau_b)
    assert _bits(out_a) == _bits(out_b)
    for j in range(12):
        assert abs(out_a[j]) <= lim[j]


@settings(max_examples=300)
@given(st.lists(st.one_of(st.floats(-12.0, 12.0), st.floats(allow_nan=True),
                          st.sampled_from([0.0005, -0.0005, 10.0, -10.0, 9.9995, 0.0, -0.0,
                                           0.0015, -0.0025, 9.9994999, -9.9995])),
                min_size=12, max_size=12),
       st.lists(st.sampled_from([1, -1]), min_size=12, max_size=12), st.integers(0, 1))
def test_command_frames_equal_the_loop_form(cur, signs, bus):
    import os
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "portable"))
    try:
        from test_fw_tickpaths import command_frames_loop
    finally:
        sys.path.pop(0)
    from firmware_py import c610
    m = c610.MotorArray(signs=signs)
    want = command_frames_loop(m, bus, cur)
    assert m.command_frames(bus, cur) == want


_can_ids = st.one_of(st.integers(0x201, 0x206), st.integers(0x1F0, 0x210))
_payload = st.one_of(st.binary(min_size=0, max_size=8),
                     st.binary(min_size=8, max_size=8).map(bytearray),
                     st.lists(st.integers(0, 255), min_size=0, max_size=8))


@settings(max_examples=300)
@given(bus=st.integers(0, 1),
       batches=st.lists(st.lists(st.tuples(_can_ids, _payload), max_size=10), max_size=6),
       offsets=st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12))
def test_apply_frames_equals_drain(bus, batches, offsets):
    """The batch path (a bus's ``recv_into``) decodes exactly as ``drain`` (one recv at a
    time): one decoder behind both, frames timed by ``now_us``."""
    from firmware_py import c610

    class Frames:
        def __init__(self, fr):
            self.fr = list(fr)

        def recv(self):
            return self.fr.pop(0) if self.fr else None

    ms = [c610.MotorArray(zero_offset=list(offsets)) for _ in range(2)]
    for k, frames in enumerate(batches):
        for m in ms:
            m.now_us = 3000 * k
        n = [ms[0].drain(bus, Frames(frames), 64), ms[1].apply_frames(bus, frames, len(frames))]
        assert n == [len(frames)] * 2
        st0 = [(m.q, m.dq, m.current, m.total, m.last, m.seen, m.frames, m.fresh,
                m.unknown_frames, m.turn_lost, m.stuck, m.turn_ambiguous, m.fb_received,
                m.fb_missing) for m in ms]
        assert st0[0] == st0[1]


_inside = st.lists(st.lists(st.floats(0.0, 1.0), min_size=12, max_size=12), min_size=5,
                   max_size=5)
_probe = st.one_of(st.floats(allow_nan=True), st.sampled_from(
    [0.0, -0.0, 4.0, -4.0, 10.0, -10.0, 100.0, 4.000001, -4.000001, 30.0, 1e300]))


def _within(v, lo, hi):
    return all(lo(i) <= v[i] <= hi(i) for i in range(12))


def _core(kpm, kdm):
    from firmware_py import core
    from firmware_py.interfaces import FakeBus, FakeHost
    c = core.Core([FakeBus(), FakeBus()], FakeHost())
    cfg = c.config.copy()
    cfg.kp_max = cfg.cart_kp_max = kpm
    cfg.kd_max = cfg.cart_kd_max = kdm
    c.apply_config(cfg)
    return c


@settings(max_examples=300, deadline=None)
@given(_inside, st.lists(st.tuples(st.integers(0, 4), st.integers(0, 11), _probe),
                         max_size=3),
       st.floats(0.0, 60.0), st.floats(0.0, 5.0))
def test_the_one_pass_accept_test_is_exactly_the_bounds(u, probes, kpm, kdm):
    """The quick accept test of ``Core.on_command`` (``kernels.first_outside`` over a decoded
    command's values and the bounds built from the config) passes exactly when every
    element lies within its bounds (not for NaN): valid commands with up to three elements
    replaced by probe values (bounds, just beyond, NaN, inf, random floats)."""
    from firmware_py import core, kernels, robot
    c = _core(kpm, kdm)
    cfg = c.config
    vmax = robot.MAX_OUTPUT_SPEED_RAD_S
    org, half = robot.LEG_ORIGINS_M, core.REACH_BOX_HALF_M
    jpd = [(lambda i: cfg.q_min[i], lambda i: cfg.q_max[i]), (lambda i: -vmax, lambda i: vmax),
           (lambda i: 0.0, lambda i: kpm), (lambda i: 0.0, lambda i: kdm),
           (lambda i: -4.0, lambda i: 4.0)]
    cart = [(lambda i: org[i // 3][i % 3] - half[i % 3],
             lambda i: org[i // 3][i % 3] + half[i % 3]),
            (lambda i: -10.0, lambda i: 10.0), (lambda i: -100.0, lambda i: 100.0),
            (lambda i: 0.0, lambda i: kpm), (lambda i: 0.0, lambda i: kdm)]
    for bounds, mid, lo_hi in ((jpd, 0x11, (c._jpd_lo, c._jpd_hi)),
                               (cart, 0x12, (c._cart_lo, c._cart_hi))):
        # inside: lo + u * (hi - lo), clamped against rounding
        v = [[min(max(lo(i) + x * (hi(i) - lo(i)), lo(i)), hi(i)) for i, x in enumerate(r)]
             for r, (lo, hi) in zip(u, bounds)]
        for k, j, x in probes:
            v[k][j] = x
        want = all(_within(r, lo, hi) for r, (lo, hi) in zip(v, bounds))
        slot = c.link.commands[mid].spare
        for k in range(5):
            view = slot.fields[k]
            for j in range(12):
                view[j] = v[k][j]
        assert (kernels.first_outside(slot.values, lo_hi[0], lo_hi[1], 60) < 0) is want
        if mid == 0x11:
            t = c.link.commands[0x10].spare
            for j in range(12):
                t.tau[j] = v[4][j]
            assert (kernels.first_outside(t.values, core._TORQUE_LO, core._TORQUE_HI, 12)
                    < 0) is _within(v[4], *bounds[4])
