"""The tick's fused saturation path (``actuator.all_currents``) equals the reference
(``leg_currents`` leg by leg, itself ``current_for_torque`` + ``torque_scale_for_limit``)
bit for bit, on a grid of saturating and edge cases (portable: CPython and MicroPython)."""
import struct

from firmware_py import actuator as A

BAND = A.SIGN_BAND_RAD_S


def _bits(xs):
    return struct.pack("<%dd" % len(xs), *xs)


def _check(tau, dq, lim):
    tau_a = list(tau)
    out_a = [9.0] * 12
    scale = [9.0] * 4
    mask = A.all_currents(tau_a, dq, lim, A.MODEL, out_a, scale)
    tau_b = list(tau)
    out_b = [9.0] * 12
    want = 0
    scales = []
    for leg in range(4):
        a = A.leg_currents(tau_b, dq, lim, out_b, 3 * leg)
        scales.append(a)
        if a < 1.0:
            want |= 1 << leg
    assert mask == want, (tau, dq, lim, mask, want)
    assert _bits(scale) == _bits(scales), (tau, dq, lim, scale, scales)
    assert _bits(tau_a) == _bits(tau_b), (tau, dq, lim)
    assert _bits(out_a) == _bits(out_b), (tau, dq, lim, out_a, out_b)
    return mask


def test_grid_of_saturating_legs_matches_the_reference_bit_for_bit():
    torques = (-6.0, -3.1, -1.0, -0.0, 0.0, 0.3, 1.7, 4.0)
    speeds = (-40.0, -BAND, -0.049, -1e-3, 0.0, 2e-3, 0.03, BAND, 1.5, 25.0)
    limits = (0.1, 2.0, 4.0, 7.0)
    n = 0
    masks = 0
    for i in range(len(torques) * len(speeds)):
        t = torques[i % len(torques)]
        w = speeds[(i // len(torques)) % len(speeds)]
        tau = [t, torques[(i + 3) % len(torques)], torques[(i + 5) % len(torques)]] * 4
        dq = [w, speeds[(i + 1) % len(speeds)], speeds[(i + 7) % len(speeds)]] * 4
        for leg in range(4):          # each leg its own limits (a derated motor, ...)
            lim = [7.0] * 12
            lim[3 * leg] = limits[(i + leg) % 4]
            lim[3 * leg + 1] = limits[(i + 2 * leg) % 4]
            masks |= _check(tau, dq, lim)
            n += 1
    assert n == 320 and masks == 0xF


def test_saturation_by_friction_alone_keeps_scale_one_and_clamps():
    # zero torque at speed: the friction compensation alone exceeds a 0.1 A limit; nothing
    # can be scaled (scale 1), the currents are the inverse model's, clamped
    tau = [0.0] * 12
    dq = [25.0, -25.0, 0.0] * 4
    lim = [0.1] * 12
    out = [0.0] * 12
    scale = [0.0] * 4
    assert A.all_currents(tau, dq, lim, A.MODEL, out, scale) == 0
    assert scale == [1.0] * 4
    assert out[0] == 0.1 and out[1] == -0.1 and out[2] == 0.0
    _check(tau, dq, lim)
    # a torque in the direction of the friction current: scale 0 on that leg
    tau[0] = 0.001
    assert _check(tau, dq, lim) == 1
    assert A.all_currents(tau, dq, lim, A.MODEL, out, scale) == 1 and scale[0] == 0.0
    assert tau[0] == 0.0 and out[0] == 0.1


def test_scaled_leg_sits_on_the_limit():
    tau = [3.0, -2.0, 0.5] + [0.1] * 9
    dq = [0.0, 1.0, -1.0] + [0.0] * 9
    lim = [7.0] * 12
    out = [0.0] * 12
    scale = [0.0] * 4
    assert A.all_currents(tau, dq, lim, A.MODEL, out, scale) == 1
    assert 0.0 < scale[0] < 1.0 and scale[1:] == [1.0, 1.0, 1.0]
    assert abs(abs(out[0]) - 7.0) < 1e-9 and abs(out[1]) < 7.0 and abs(out[2]) < 7.0
    assert abs(tau[1] / tau[0] + 2.0 / 3.0) < 1e-12        # direction kept
