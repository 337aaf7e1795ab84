# pupper-targets: cpython
"""CPython-only forms of the firmware tick's hot paths (never in a board image).

Each computes exactly what its portable form computes (the form MicroPython runs, natively
compiled there), bit for bit, in a shape CPython's interpreter runs faster: the joints
written out (constant indices, no loops), a straight-line common-case test in front of a
loop, a precompiled struct, a cheaper call. The module owning the portable form swaps its
CPython form in at import when it runs under CPython (keeping the portable one as
``_<name>_loop`` / ``_<name>_index``); MicroPython neither imports nor compiles this module,
so its heap and module layout stay as they are. The tests pin every pair.

- ``command_frames``: ``c610.MotorArray.command_frames``;
- ``joint_pd``: ``control.joint_pd``;
- ``limit_positions``: ``safety.Safety.limit_positions``;
- ``written_out_all_currents()``: ``actuator.all_currents``, generated.
"""
import math
import struct

_S_CMD = struct.Struct(">hhhh")
_floor = math.floor


def command_frames(self, bus, current_a):
    """``MotorArray.command_frames``: the same frames; ``math.floor`` of the positive
    ``v + 0.5`` / ``0.5 - v`` (equal to ``int`` of it, and a cheaper call), and the
    precompiled pack."""
    b = bus * 6
    km = self.k_ma
    fl = _floor
    v = current_a[b] * km[b]
    s0 = ((fl(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-fl(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 1] * km[b + 1]
    s1 = ((fl(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-fl(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 2] * km[b + 2]
    s2 = ((fl(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-fl(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 3] * km[b + 3]
    s3 = ((fl(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-fl(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 4] * km[b + 4]
    s4 = ((fl(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-fl(0.5 - v) if v > -10000.0 else -10000))
    v = current_a[b + 5] * km[b + 5]
    s5 = ((fl(v + 0.5) if v < 10000.0 else 10000) if v >= 0.0
          else (-fl(0.5 - v) if v > -10000.0 else -10000))
    pack = _S_CMD.pack
    return pack(s0, s1, s2, s3), pack(s4, s5, 0, 0)


def joint_pd(q, dq, q_ref, dq_ref, kp, kd, tau_ff, tau):
    """``control.joint_pd`` with the joints written out."""
    tau[0] = kp[0] * (q_ref[0] - q[0]) + kd[0] * (dq_ref[0] - dq[0]) + tau_ff[0]
    tau[1] = kp[1] * (q_ref[1] - q[1]) + kd[1] * (dq_ref[1] - dq[1]) + tau_ff[1]
    tau[2] = kp[2] * (q_ref[2] - q[2]) + kd[2] * (dq_ref[2] - dq[2]) + tau_ff[2]
    tau[3] = kp[3] * (q_ref[3] - q[3]) + kd[3] * (dq_ref[3] - dq[3]) + tau_ff[3]
    tau[4] = kp[4] * (q_ref[4] - q[4]) + kd[4] * (dq_ref[4] - dq[4]) + tau_ff[4]
    tau[5] = kp[5] * (q_ref[5] - q[5]) + kd[5] * (dq_ref[5] - dq[5]) + tau_ff[5]
    tau[6] = kp[6] * (q_ref[6] - q[6]) + kd[6] * (dq_ref[6] - dq[6]) + tau_ff[6]
    tau[7] = kp[7] * (q_ref[7] - q[7]) + kd[7] * (dq_ref[7] - dq[7]) + tau_ff[7]
    tau[8] = kp[8] * (q_ref[8] - q[8]) + kd[8] * (dq_ref[8] - dq[8]) + tau_ff[8]
    tau[9] = kp[9] * (q_ref[9] - q[9]) + kd[9] * (dq_ref[9] - dq[9]) + tau_ff[9]
    tau[10] = kp[10] * (q_ref[10] - q[10]) + kd[10] * (dq_ref[10] - dq[10]) + tau_ff[10]
    tau[11] = kp[11] * (q_ref[11] - q[11]) + kd[11] * (dq_ref[11] - dq[11]) + tau_ff[11]


def limit_positions(self, q, dq, tau):
    """``Safety.limit_positions``: a straight-line test that every joint is within its
    limits (the common case: nothing to do) in front of the loop (``_limit_positions_loop``),
    which runs only otherwise; a NaN fails the test, and the loop then leaves it alone, as
    it would have."""
    cfg = self.config
    lo = cfg.q_min
    hi = cfg.q_max
    if (lo[0] <= q[0] <= hi[0] and lo[1] <= q[1] <= hi[1] and lo[2] <= q[2] <= hi[2]
            and lo[3] <= q[3] <= hi[3] and lo[4] <= q[4] <= hi[4] and lo[5] <= q[5] <= hi[5]
            and lo[6] <= q[6] <= hi[6] and lo[7] <= q[7] <= hi[7] and lo[8] <= q[8] <= hi[8]
            and lo[9] <= q[9] <= hi[9] and lo[10] <= q[10] <= hi[10]
            and lo[11] <= q[11] <= hi[11]):
        return
    self._limit_positions_loop(q, dq, tau)


# ``actuator.all_currents`` written out: the loop form's statements per joint, with constant
# indices (the scan takes f and the one divisor the torque's sign needs, as the loop form's
# t > 0 / t < 0 branches use them; NaN and signed zeros take the same ways).
_AC_FIRST = """
    w = dq[%(j)d]
    if w >= band:
        g = tau[%(j)d] + c_nm + b_nm * w
        i = g / kml if g >= 0.0 else g / kpl
    elif w <= nband:
        g = tau[%(j)d] - c_nm + b_nm * w
        i = g / kpl if g >= 0.0 else g / kml
    else:
        s = w * inv_band
        g = tau[%(j)d] + c_nm * s + b_nm * w
        if g >= 0.0:
            i = g / (k - el * s)
        else:
            i = g / (k + el * s)
    i_out[%(j)d] = i
    m = i_lim[%(j)d]
    if i > m or i < -m:
        over |= %(bit)d
"""
_AC_SCAN = """
        t = tau[%(j)d]
        if t > 0.0:
            w = dq[%(j)d]
            if w >= band:
                f = c_nm + b_nm * w
                x = i_lim[%(j)d] * kml
            elif w <= nband:
                f = -c_nm + b_nm * w
                x = i_lim[%(j)d] * kpl
            else:
                s = w * inv_band
                f = c_nm * s + b_nm * w
                x = i_lim[%(j)d] * (k - el * s)
            if (t + f) > x:
                x = (x - f) / t
                if x < a:
                    a = x if x >= 0.0 else 0.0
        elif t < 0.0:
            w = dq[%(j)d]
            if w >= band:
                f = c_nm + b_nm * w
                x = i_lim[%(j)d] * kpl
            elif w <= nband:
                f = -c_nm + b_nm * w
                x = i_lim[%(j)d] * kml
            else:
                s = w * inv_band
                f = c_nm * s + b_nm * w
                x = i_lim[%(j)d] * (k + el * s)
            if (t + f) < -x:
                x = (x + f) / -t
                if x < a:
                    a = x if x >= 0.0 else 0.0
"""
_AC_SCALED = """
            t = tau[%(j)d] * a
            tau[%(j)d] = t
            w = dq[%(j)d]
            if w >= band:
                g = t + c_nm + b_nm * w
                i = g / kml if g >= 0.0 else g / kpl
            elif w <= nband:
                g = t - c_nm + b_nm * w
                i = g / kpl if g >= 0.0 else g / kml
            else:
                s = w * inv_band
                g = t + c_nm * s + b_nm * w
                if g >= 0.0:
                    i = g / (k - el * s)
                else:
                    i = g / (k + el * s)
            m = i_lim[%(j)d]
            if i > m:
                i = m
            elif i < -m:
                i = -m
            i_out[%(j)d] = i
"""
_AC_CLAMP = """
            i = i_out[%(j)d]
            m = i_lim[%(j)d]
            if i > m:
                i_out[%(j)d] = m
            elif i < -m:
                i_out[%(j)d] = -m
"""


def written_out_all_currents():
    """A new ``all_currents(tau, dq, i_lim, i_out, scale)`` generated from the templates
    above with ``firmware_py.actuator``'s constants (called from there at import)."""
    from firmware_py import actuator as A
    src = ["def all_currents(tau, dq, i_lim, i_out, scale):\n"
           "    inv_band = _INV_BAND\n    c_nm = C_NM\n    b_nm = B_NM_S\n"
           "    k = K_NM_PER_A\n    el = L_NM_PER_A\n    band = SIGN_BAND_RAD_S\n"
           "    nband = _NEG_BAND\n    kml = _K_MINUS_L\n    kpl = _K_PLUS_L\n"
           "    over = 0\n"]
    for j in range(12):
        src.append(_AC_FIRST % {"j": j, "bit": 1 << (j // 3)})
    src.append("    if not over:\n" + "".join("        scale[%d] = 1.0\n" % leg
                                               for leg in range(4))
               + "        return 0\n    sat = 0\n")
    for leg in range(4):
        js = range(3 * leg, 3 * leg + 3)
        src.append("    if not over & %d:\n        scale[%d] = 1.0\n    else:\n"
                   "        a = 1.0\n" % (1 << leg, leg))
        src.extend(_AC_SCAN % {"j": j} for j in js)
        src.append("        scale[%d] = a\n        if a < 1.0:\n            sat |= %d\n"
                   % (leg, 1 << leg))
        src.extend(_AC_SCALED % {"j": j} for j in js)
        src.append("        else:\n")
        src.extend(_AC_CLAMP % {"j": j} for j in js)
    src.append("    return sat\n")
    g = {"__name__": A.__name__}
    for name in ("_INV_BAND", "C_NM", "B_NM_S", "K_NM_PER_A", "L_NM_PER_A", "SIGN_BAND_RAD_S",
                 "_NEG_BAND", "_K_MINUS_L", "_K_PLUS_L"):
        g[name] = getattr(A, name)
    exec("".join(src), g)
    f = g["all_currents"]
    f.__doc__ = A._all_currents_loop.__doc__
    return f
