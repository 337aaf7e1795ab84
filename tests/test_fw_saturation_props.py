"""Hypothesis: the tick's fused saturation path (``actuator.all_currents``) equals the
reference ``leg_currents`` (``current_for_torque`` + ``torque_scale_for_limit``) bit for bit,
with inputs concentrated where the paths branch: zero and signed-zero torques, speeds at and
inside the sign band, limits low enough that friction compensation alone exceeds them."""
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
    tau_a, out_a, scale = list(tau), [0.0] * 12, [0.0] * 4
    mask = actuator.all_currents(tau_a, dq, lim, out_a, scale)
    tau_b, out_b = list(tau), [0.0] * 12
    want, scales = 0, []
    for leg in range(4):
        a = actuator.leg_currents(tau_b, dq, lim, out_b, 3 * leg)
        scales.append(a)
        want |= (a < 1.0) << leg
    assert mask == want
    assert _bits(scale) == _bits(scales)
    assert _bits(tau_a) == _bits(tau_b)
    assert _bits(out_a) == _bits(out_b)
    for j in range(12):
        assert abs(out_a[j]) <= lim[j]


@settings(max_examples=300)
@given(st.lists(st.one_of(st.floats(-12.0, 12.0), st.floats(allow_nan=True),
                          st.sampled_from([0.0005, -0.0005, 10.0, -10.0, 9.9995])),
                min_size=12, max_size=12),
       st.lists(st.sampled_from([1, -1]), min_size=12, max_size=12), st.integers(0, 1))
def test_unrolled_command_frames_equal_the_loop_form(cur, signs, bus):
    from firmware_py import c610
    m = c610.MotorArray(signs=signs)
    assert m.command_frames(bus, cur) == m._command_frames_loop(bus, cur)
