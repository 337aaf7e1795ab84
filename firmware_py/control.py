"""The control laws, joint torques in SI units (portable, allocation-light).

Each law writes 12 joint torques (Nm) into a preallocated list ``tau``; inputs are the
measured joint state ``q`` (rad), ``dq`` (rad/s) and the targets of the last accepted
command (flat sequences of 12, index = 3 * leg + joint; Cartesian fields are 4 legs x
(x, y, z) in the body frame). Torque -> current, saturation and safety come after
(``actuator``, ``safety``).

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
_L1 = robot.UPPER_LEG_M
_L2 = robot.LOWER_LEG_M
_ORIGINS = robot.LEG_ORIGINS_M
_SD = tuple(side * robot.ABDUCTION_OFFSET_M for side in robot.LEG_SIDES)


def idle(tau):
    for j in range(12):
        tau[j] = 0.0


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


# CPython (the shim stands in for ``micropython``): the law with the joints written out
# (``firmware_py._cpython``, which MicroPython never compiles); MicroPython: the native loop.
if micropython.__name__ != "micropython":
    from firmware_py._cpython import joint_pd as _joint_pd_written_out

    _joint_pd_loop = joint_pd
    joint_pd = _joint_pd_written_out
    del _joint_pd_written_out


@micropython.native
def cartesian_prepare(r_ref, v_ref, f_ff, kp, kd, c0):
    """Once per accepted command: c0 = kp (r_ref - origin) + kd v_ref + f_ff per axis (the
    part of F that does not depend on the measured state), so the 1 kHz law makes fewer
    boxed floats."""
    for leg in range(4):
        o = _ORIGINS[leg]
        for k in range(3):
            j = 3 * leg + k
            c0[j] = kp[j] * (r_ref[j] - o[k]) + kd[j] * v_ref[j] + f_ff[j]


@micropython.native
def cartesian_impedance(q, dq, c0, kp, kd, tau):
    """CARTESIAN_IMPEDANCE torques from the prepared command (``cartesian_prepare``):

        F = kp (r_ref - r) + kd (v_ref - v) + f_ff = c0 - kp p - kd v
        tau = J^T F,   v = J dq

    with p = r - origin and J the foot position and Jacobian of ``kinematics.leg_fk_jac``
    (the same equations, fused and sign-folded so that no intermediate list is written
    and as few boxed floats as possible are made; the tests check this function against
    ``leg_fk_jac``). With xn = -x_p and zn = -z_p (foot in the hip's sagittal plane):

        J = [[ 0,  -zn,      -L2 c_hk   ],
             [-z,  -sa xn,   -sa L2 s_hk],
             [ y,   ca xn,    ca L2 s_hk]]
    """
    sin = _sin
    cos = _cos
    l1 = _L1
    l2 = _L2
    sds = _SD
    for leg in range(4):
        b = 3 * leg
        qa = q[b]
        qh = q[b + 1]
        sa = sin(qa)
        ca = cos(qa)
        hk = qh + q[b + 2]
        l2s = l2 * sin(hk)
        l2c = l2 * cos(hk)
        sd = sds[leg]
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
