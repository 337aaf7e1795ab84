"""Control laws against hand-computed values; the fused Cartesian law against the
reference built on kinematics.leg_fk_jac."""
from _fw_fakes import assert_all_close, assert_close
from firmware_py import control, kinematics

Z = [0.0] * 12


def test_damping():
    tau = [9.0] * 12
    dq = [1.0, -2.0, 0.5] + [0.0] * 9
    control.damping(dq, 0.1, tau)
    assert_all_close(tau[0:3], [-0.1, 0.2, -0.05], 1e-12)
    assert tau[3:] == [0.0] * 9 or max(abs(x) for x in tau[3:]) == 0.0


def test_torque_passthrough():
    src = [0.1 * j - 0.5 for j in range(12)]
    tau = [0.0] * 12
    control.torque(src, tau)
    assert tau == src


def test_joint_pd_hand_values():
    q = [0.2] * 12
    dq = [1.0] * 12
    q_ref = [0.5] * 12
    dq_ref = [0.0] * 12
    kp = [2.0] * 12
    kd = [0.1] * 12
    ff = [0.05] * 12
    q[7] = -0.3
    dq_ref[7] = 2.0
    kp[7] = 4.0
    tau = [0.0] * 12
    control.joint_pd(q, dq, q_ref, dq_ref, kp, kd, ff, tau)
    # 2 * 0.3 + 0.1 * (0 - 1) + 0.05 = 0.55
    assert_close(tau[0], 0.55, 1e-12)
    # 4 * 0.8 + 0.1 * (2 - 1) + 0.05 = 3.35
    assert_close(tau[7], 3.35, 1e-12)


def _cart(q, dq, r_ref, v_ref, f_ff, kp, kd):
    c0 = [0.0] * 12
    control.cartesian_prepare(r_ref, v_ref, f_ff, kp, kd, control.ORIGINS, c0)
    tau = [0.0] * 12
    control.cartesian_impedance(q, dq, c0, kp, kd, control.GEOMETRY, tau)
    return tau


def test_cartesian_hand_values_straight_leg():
    # q = 0: the FL foot is at (0.1, 0.0865, -0.19); J = [[0, -0.19, -0.11],
    # [0.19, 0, 0], [0.0395, 0, 0]] (abduction arm = hip offset, hip arm 0.19, knee 0.11)
    q = list(Z)
    r_ref = list(Z)
    for leg in range(4):
        p = kinematics.leg_fk(leg, 0.0, 0.0, 0.0)
        r_ref[3 * leg:3 * leg + 3] = list(p)
    r_ref[3] += 0.01
    r_ref[5] += 0.02
    kp = [100.0, 100.0, 200.0] * 4
    kd = [10.0] * 12
    tau = _cart(q, Z, r_ref, Z, Z, kp, kd)
    # F = (1, 0, 4) N -> tau = J^T F = (0.0395 * 4, -0.19 * 1, -0.11 * 1)
    assert_all_close(tau[3:6], [0.158, -0.19, -0.11], 1e-12, "FL")
    for j in (0, 1, 2, 6, 7, 8, 9, 10, 11):
        assert abs(tau[j]) < 1e-12
    # hip velocity 1 rad/s: foot v = (-0.19, 0, 0); kd 10 -> F_x = 1.9, plus F_ff z = -3
    dq = list(Z)
    dq[4] = 1.0
    f_ff = list(Z)
    f_ff[5] = -3.0
    tau = _cart(q, dq, [r_ref[k] - (0.01 if k == 3 else 0.02 if k == 5 else 0.0)
                        for k in range(12)], Z, f_ff, kp, kd)
    assert_all_close(tau[3:6], [0.0395 * -3.0, -0.19 * 1.9, -0.11 * 1.9], 1e-12, "FL damping")


def test_cartesian_fused_equals_reference():
    q = [0.1, 0.8, -1.5, -0.2, 0.6, -1.2, 0.3, 1.1, -1.9, -0.05, 0.4, -0.9]
    dq = [0.5, -1.0, 2.0, -0.3, 0.7, -1.1, 0.0, 3.0, -2.5, 1.2, -0.4, 0.9]
    r_ref = [0.11, -0.1, -0.14, 0.11, 0.1, -0.15, -0.09, -0.1, -0.13, -0.1, 0.11, -0.14]
    v_ref = [0.1, 0.0, -0.2, 0.3, 0.1, 0.0, -0.2, 0.05, 0.1, 0.0, 0.0, 0.4]
    f_ff = [0.5, -0.2, -3.0, 0.0, 0.3, -2.5, 1.0, 0.0, -4.0, -0.5, 0.1, -2.0]
    kp = [300.0, 250.0, 500.0, 400.0, 400.0, 400.0, 100.0, 200.0, 300.0, 50.0, 60.0, 70.0]
    kd = [5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    fused = _cart(q, dq, r_ref, v_ref, f_ff, kp, kd)
    ref = [0.0] * 12
    control.cartesian_impedance_ref(q, dq, r_ref, v_ref, f_ff, kp, kd, ref, [0.0] * 12)
    assert_all_close(fused, ref, 1e-10, "fused vs leg_fk_jac reference")
    assert max(abs(x) for x in ref) > 0.5


def test_cartesian_reference_is_J_transpose_F():
    # independent check of the reference: tau . dq_test == F . (J dq_test) for any dq_test
    q = [0.2, 0.9, -1.7] * 4
    r_ref = [0.12, -0.09, -0.16] * 4
    kp = [200.0] * 12
    ref = [0.0] * 12
    control.cartesian_impedance_ref(q, Z, r_ref, Z, Z, kp, Z, ref, [0.0] * 12)
    leg = 0
    p = kinematics.leg_fk(leg, q[0], q[1], q[2])
    J = kinematics.leg_jacobian(leg, q[0], q[1], q[2])
    F = [200.0 * (r_ref[k] - p[k]) for k in range(3)]
    for t in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.3, -0.2, 0.9)):
        v = [sum(J[r][c] * t[c] for c in range(3)) for r in range(3)]
        power_f = sum(F[k] * v[k] for k in range(3))
        power_tau = sum(ref[c] * t[c] for c in range(3))
        assert_close(power_tau, power_f, 1e-10)


def test_limit_positions_spring_damper_and_mask():
    lo = [-1.0] * 12
    hi = [1.0] * 12
    q = [0.0] * 12
    dq = [0.0] * 12
    tau = [0.5] * 12
    assert control.limit_positions(q, dq, lo, hi, 5.0, 0.2, tau) == 0
    assert tau == [0.5] * 12
    q[1] = 1.1            # beyond q_max moving out: outward torque removed, spring + damper
    dq[1] = 2.0
    q[4] = -1.2           # beyond q_min moving back in: torque kept, no damping of the return
    dq[4] = 3.0
    tau[4] = -0.5         # outward (negative) torque removed
    q[7] = 1.05           # beyond q_max moving back: inward torque kept
    dq[7] = -1.0
    tau[7] = -0.3
    mask = control.limit_positions(q, dq, lo, hi, 5.0, 0.2, tau)
    assert mask == (1 << 1) | (1 << 4) | (1 << 7)
    assert_close(tau[1], 0.0 - 5.0 * 0.1 - 0.2 * 2.0, 1e-12)      # -0.9
    assert_close(tau[4], 0.0 + 5.0 * 0.2 - 0.0, 1e-12)            # 1.0
    assert_close(tau[7], -0.3 - 5.0 * 0.05 - 0.0, 1e-12)          # -0.55
    assert tau[0] == 0.5 and tau[11] == 0.5
