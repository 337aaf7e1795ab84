"""The control laws, joint torques in SI units (portable, allocation-light).

Each law writes 12 joint torques (Nm) into a preallocated ``tau`` (the core's array('d'));
inputs are the measured joint state ``q`` (rad), ``dq`` (rad/s) and the targets of the last
accepted command (flat sequences of 12, index = 3 * leg + joint; Cartesian fields are 4
legs x (x, y, z) in the body frame). Torque -> current, saturation and safety come after
(``actuator``, ``safety``). These functions are the Python references of the tick's
kernels (``firmware_py.kernels``: a board image runs them in C, bit for bit the same).

- IDLE: no torque (and the core sends zero current without the actuator model).
- DAMPING: tau = -damping_kd * dq.
- TORQUE: tau = tau_cmd.
- JOINT_PD: tau = kp (q_ref - q) + kd (dq_ref - dq) + tau_ff.
- CARTESIAN_IMPEDANCE: per leg, r and v = J dq from forward kinematics of the measured
  joints (the equations of ``kinematics.leg_fk_jac``), F = Kp (r_ref - r) +
  Kd (v_ref - v) + F_ff per axis, tau = J^T F.
"""
import math

from firmware_py import kinematics, robot

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

MODE_IDLE = 0
MODE_DAMPING = 1
MODE_TORQUE = 2
MODE_JOINT_PD = 3
MODE_CARTESIAN_IMPEDANCE = 4

_fk_jac = kinematics.leg_fk_jac
_sin = math.sin
_cos = math.cos

# The geometry the kernels take as arguments (from the one robot description):
# ORIGINS: the abduction origin of each leg, flat (x, y, z) * 4; GEOMETRY: upper and lower
# leg length and the signed abduction offset of legs 0..3.
ORIGINS = tuple(o[k] for o in robot.LEG_ORIGINS_M for k in range(3))
GEOMETRY = (robot.UPPER_LEG_M, robot.LOWER_LEG_M) + tuple(
    side * robot.ABDUCTION_OFFSET_M for side in robot.LEG_SIDES)


@micropython.native
def damping(dq, kd, tau):
    for j in range(12):
        tau[j] = -kd * dq[j]


@micropython.native
def torque(tau_cmd, tau):
    for j in range(12):
        tau[j] = tau_cmd[j]


@micropython.native
def joint_pd(q, dq, q_ref, dq_ref, kp, kd, tau_ff, tau):
    for j in range(12):
        tau[j] = kp[j] * (q_ref[j] - q[j]) + kd[j] * (dq_ref[j] - dq[j]) + tau_ff[j]


@micropython.native
def cartesian_prepare(r_ref, v_ref, f_ff, kp, kd, origins, c0):
    """Once per accepted command: c0 = kp (r_ref - origin) + kd v_ref + f_ff per axis (the
    part of F that does not depend on the measured state); ``origins``: ``ORIGINS``."""
    for j in range(12):
        c0[j] = kp[j] * (r_ref[j] - origins[j]) + kd[j] * v_ref[j] + f_ff[j]


@micropython.native
def cartesian_impedance(q, dq, c0, kp, kd, geometry, tau):
    """CARTESIAN_IMPEDANCE torques from the prepared command (``cartesian_prepare``):

        F = kp (r_ref - r) + kd (v_ref - v) + f_ff = c0 - kp p - kd v
        tau = J^T F,   v = J dq

    with p = r - origin and J the foot position and Jacobian of ``kinematics.leg_fk_jac``
    (the same equations, fused and sign-folded so that no intermediate list is written;
    the tests check this function against ``leg_fk_jac``); ``geometry``: ``GEOMETRY``.
    With xn = -x_p and zn = -z_p (foot in the hip's sagittal plane):

        J = [[ 0,  -zn,      -L2 c_hk   ],
             [-z,  -sa xn,   -sa L2 s_hk],
             [ y,   ca xn,    ca L2 s_hk]]
    """
    sin = _sin
    cos = _cos
    l1 = geometry[0]
    l2 = geometry[1]
    for leg in range(4):
        b = 3 * leg
        qa = q[b]
        qh = q[b + 1]
        sa = sin(qa)
        ca = cos(qa)
        hk = qh + q[b + 2]
        l2s = l2 * sin(hk)
        l2c = l2 * cos(hk)
        sd = geometry[2 + leg]
        xn = l1 * sin(qh) + l2s
        zn = l1 * cos(qh) + l2c
        y = sd * ca + zn * sa
        z = sd * sa - zn * ca
        sxn = sa * xn
        cxn = ca * xn
        sl = sa * l2s
        cl = ca * l2s
        d0 = dq[b]
        d1 = dq[b + 1]
        d2 = dq[b + 2]
        vxn = zn * d1 + l2c * d2                 # -v_x
        vyn = z * d0 + sxn * d1 + sl * d2        # -v_y
        vz = y * d0 + cxn * d1 + cl * d2
        fx = c0[b] + kp[b] * xn + kd[b] * vxn
        fy = c0[b + 1] - kp[b + 1] * y + kd[b + 1] * vyn
        fz = c0[b + 2] - kp[b + 2] * z - kd[b + 2] * vz
        tau[b] = y * fz - z * fy
        tau[b + 1] = cxn * fz - zn * fx - sxn * fy
        tau[b + 2] = cl * fz - l2c * fx - sl * fy


@micropython.native
def limit_positions(q, dq, q_min, q_max, stiffness, damping, tau):
    """Position limits in the active modes: beyond a limit the outward torque is removed
    and a restoring spring-damper (``stiffness`` Nm/rad, ``damping`` Nm s/rad) added.
    Returns the bit mask of the joints beyond a limit (0: tau untouched), which the caller
    latches as POSITION_LIMIT."""
    mask = 0
    for j in range(12):
        x = q[j]
        hi = q_max[j]
        if x > hi:
            t = tau[j]
            if t > 0.0:
                t = 0.0
            v = dq[j]
            if v < 0.0:
                v = 0.0
            tau[j] = t - stiffness * (x - hi) - damping * v
            mask |= 1 << j
        else:
            lo = q_min[j]
            if x < lo:
                t = tau[j]
                if t < 0.0:
                    t = 0.0
                v = dq[j]
                if v > 0.0:
                    v = 0.0
                tau[j] = t + stiffness * (lo - x) - damping * v
                mask |= 1 << j
    return mask


def cartesian_impedance_ref(q, dq, r_ref, v_ref, f_ff, kp, kd, tau, fk):
    """Reference form of the same law straight from ``kinematics.leg_fk_jac`` (``fk``: a
    scratch list of 12); slower, used by tests and as documentation."""
    for leg in range(4):
        b = 3 * leg
        _fk_jac(leg, q[b], q[b + 1], q[b + 2], fk)
        v = [0.0, 0.0, 0.0]
        for r in range(3):
            v[r] = fk[3 + 3 * r] * dq[b] + fk[4 + 3 * r] * dq[b + 1] + fk[5 + 3 * r] * dq[b + 2]
        f = [0.0, 0.0, 0.0]
        for r in range(3):
            f[r] = (kp[b + r] * (r_ref[b + r] - fk[r]) + kd[b + r] * (v_ref[b + r] - v[r])
                    + f_ff[b + r])
        for c in range(3):
            tau[b + c] = fk[3 + c] * f[0] + fk[6 + c] * f[1] + fk[9 + c] * f[2]
