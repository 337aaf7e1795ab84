"""DJI M2006 P36 torque <-> current model (the paper's dynamometer fit), portable.

Output side, omega in rad/s, i in A (joint-side current, sign as the joint torque)::

    tau_m   = 0.0069 Nm/A * i                                (rotor)
    tau_f   = -0.021 sgn(w) - 0.0045 w - 10.0 sgn(w) |tau_m|
    tau_out = 36 tau_m + tau_f  =  K i - L s |i| - C s - B w      (s = sgn(w))

with K = 36 * 0.0069 = 0.2484 Nm/A and L = 10 * 0.0069 = 0.069 Nm/A. Because K > L the
model is strictly increasing in i for any w, so it inverts in closed form:

    g = tau + C s + B w ;  i = g / (K - L s)  if g >= 0  else  g / (K + L s)

Behaviour near zero velocity (stiction): the firmware uses a *smooth* sign
``s = clamp(w / SIGN_BAND_RAD_S, -1, 1)`` in both directions of the model. Outside the
band (|w| >= 0.05 rad/s, about 17 rotor rpm, six steps of the C610's 1 rpm resolution)
it is exactly the paper's model; inside it the Coulomb and load-dependent friction
compensation fades linearly to zero, so at rest the current is just tau / K. The firmware
therefore never injects a friction-compensation current against a standstill (which would
chatter with the sign of velocity noise); the price is the paper's stiction error at zero
velocity (up to 28 % of the torque), which static friction absorbs. The viscous term
B w is compensated everywhere.
"""
from firmware_py import robot

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

K_NM_PER_A = robot.GEAR_RATIO * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A          # 0.2484
L_NM_PER_A = robot.FRICTION_LOAD_DEPENDENT * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A  # 0.069
C_NM = robot.FRICTION_COULOMB_NM                                             # 0.021
B_NM_S = robot.FRICTION_VISCOUS_NM_S_PER_RAD                                 # 0.0045
SIGN_BAND_RAD_S = 0.05
_INV_BAND = 1.0 / SIGN_BAND_RAD_S
_NEG_BAND = -SIGN_BAND_RAD_S
_K_MINUS_L = K_NM_PER_A - L_NM_PER_A
_K_PLUS_L = K_NM_PER_A + L_NM_PER_A

# Current equivalent of the 1.0 Nm continuous rating (friction ignored): about 4.03 A.
CONTINUOUS_CURRENT_A = robot.CONTINUOUS_TORQUE_NM / K_NM_PER_A


def sign(w, band=SIGN_BAND_RAD_S):
    """Smooth sign of ``w``: w / band clamped to [-1, 1]; ``band <= 0`` gives the hard sign."""
    if band <= 0.0:
        if w > 0.0:
            return 1.0
        if w < 0.0:
            return -1.0
        return 0.0
    s = w / band
    if s > 1.0:
        return 1.0
    if s < -1.0:
        return -1.0
    return s


def torque_from_current(i, w, band=SIGN_BAND_RAD_S):
    """Output torque (Nm) for current ``i`` (A) at output speed ``w`` (rad/s).

    ``band=0`` is the paper's model with the hard sign; the default is the firmware's
    model (smooth sign), of which ``current_for_torque`` is the exact inverse.
    """
    s = sign(w, band)
    return K_NM_PER_A * i - L_NM_PER_A * s * abs(i) - C_NM * s - B_NM_S * w


@micropython.native
def current_for_torque(tau, w):
    """Current (A) producing output torque ``tau`` (Nm) at output speed ``w`` (rad/s)."""
    s = w * _INV_BAND
    if s > 1.0:
        s = 1.0
    elif s < -1.0:
        s = -1.0
    g = tau + C_NM * s + B_NM_S * w
    if g >= 0.0:
        return g / (K_NM_PER_A - L_NM_PER_A * s)
    return g / (K_NM_PER_A + L_NM_PER_A * s)


@micropython.native
def torque_scale_for_limit(tau, w, i_max):
    """Largest a in [0, 1] with |current_for_torque(a * tau, w)| <= i_max.

    Used to scale a whole leg's torques together (keeping the direction of the leg's
    torque vector, hence of its foot force) when one of its motors would saturate.
    """
    s = w * _INV_BAND
    if s > 1.0:
        s = 1.0
    elif s < -1.0:
        s = -1.0
    f = C_NM * s + B_NM_S * w
    if tau > 0.0:
        if (tau + f) <= i_max * (K_NM_PER_A - L_NM_PER_A * s):
            return 1.0
        a = (i_max * (K_NM_PER_A - L_NM_PER_A * s) - f) / tau
    elif tau < 0.0:
        if (tau + f) >= -i_max * (K_NM_PER_A + L_NM_PER_A * s):
            return 1.0
        a = (i_max * (K_NM_PER_A + L_NM_PER_A * s) + f) / -tau
    else:
        return 1.0
    if a < 0.0:
        return 0.0
    if a > 1.0:
        return 1.0
    return a


@micropython.native
def leg_currents(tau, dq, i_lim, i_out, b):
    """Currents of one leg (joints b, b+1, b+2): torque -> current through the inverted
    model, with the three torques scaled together when any current would exceed its
    limit ``i_lim[j]``. Writes ``i_out`` and the scaled torques back into ``tau``;
    returns the scale (1.0 when not saturated). A final clamp guards rounding."""
    inv_band = _INV_BAND
    c_nm = C_NM
    b_nm = B_NM_S
    k = K_NM_PER_A
    el = L_NM_PER_A
    sat = False
    for j in range(b, b + 3):
        w = dq[j]
        if w >= SIGN_BAND_RAD_S:
            g = tau[j] + c_nm + b_nm * w
            i = g / _K_MINUS_L if g >= 0.0 else g / _K_PLUS_L
        elif w <= -SIGN_BAND_RAD_S:
            g = tau[j] - c_nm + b_nm * w
            i = g / _K_PLUS_L if g >= 0.0 else g / _K_MINUS_L
        else:
            s = w * inv_band
            g = tau[j] + c_nm * s + b_nm * w
            if g >= 0.0:
                i = g / (k - el * s)
            else:
                i = g / (k + el * s)
        i_out[j] = i
        m = i_lim[j]
        if i > m or i < -m:
            sat = True
    if not sat:
        return 1.0
    a = 1.0
    for j in range(b, b + 3):
        t = tau[j]
        if t != 0.0:
            x = torque_scale_for_limit(t, dq[j], i_lim[j])
            if x < a:
                a = x
    for j in range(b, b + 3):
        t = tau[j] * a
        tau[j] = t
        i = current_for_torque(t, dq[j])
        m = i_lim[j]
        if i > m:
            i = m
        elif i < -m:
            i = -m
        i_out[j] = i
    return a


# The model's constants as the tick's kernel (``all_currents``) takes them.
MODEL = (_INV_BAND, C_NM, B_NM_S, K_NM_PER_A, L_NM_PER_A, SIGN_BAND_RAD_S, _NEG_BAND,
         _K_MINUS_L, _K_PLUS_L)


@micropython.native
def all_currents(tau, dq, i_lim, model, i_out, scale):
    """``leg_currents`` for the four legs; ``scale[leg]`` receives each leg's factor.
    Returns a bit mask of the saturated legs (scale < 1). ``model``: ``MODEL``.

    One pass over the 12 joints does the unsaturated case (the same arithmetic as
    ``leg_currents``); a leg with a current beyond its limit is then scaled here with
    ``leg_currents``' own arithmetic, inlined: the factor of ``torque_scale_for_limit`` per
    joint (the same operations in the same order), and, when the factor is below 1, the
    scaled torques' currents as ``current_for_torque`` computes them, clamped. A factor of
    exactly 1 leaves the torques as they are (t * 1.0 == t), so their currents are the
    first pass's, only clamped. The tests pin this to ``leg_currents`` bit for bit."""
    inv_band = model[0]
    c_nm = model[1]
    b_nm = model[2]
    k = model[3]
    el = model[4]
    band = model[5]
    nband = model[6]
    kml = model[7]
    kpl = model[8]
    over = 0
    for j in range(12):
        w = dq[j]
        if w >= band:
            g = tau[j] + c_nm + b_nm * w
            i = g / kml if g >= 0.0 else g / kpl
        elif w <= nband:
            g = tau[j] - c_nm + b_nm * w
            i = g / kpl if g >= 0.0 else g / kml
        else:
            s = w * inv_band
            g = tau[j] + c_nm * s + b_nm * w
            if g >= 0.0:
                i = g / (k - el * s)
            else:
                i = g / (k + el * s)
        i_out[j] = i
        m = i_lim[j]
        if i > m or i < -m:
            over |= 1 << (j // 3)
    if not over:
        scale[0] = 1.0
        scale[1] = 1.0
        scale[2] = 1.0
        scale[3] = 1.0
        return 0
    sat = 0
    for leg in range(4):
        if not (over >> leg) & 1:
            scale[leg] = 1.0
            continue
        b = 3 * leg
        a = 1.0
        for j in range(b, b + 3):
            t = tau[j]
            if t != 0.0:                      # (torque_scale_for_limit, inlined)
                w = dq[j]
                if w >= band:                 # s = 1: c_nm * s == c_nm, k - el * s == kml
                    f = c_nm + b_nm * w
                    dp = kml
                    dn = kpl
                elif w <= nband:              # s = -1: c_nm * s == -c_nm, k - el * s == kpl
                    f = -c_nm + b_nm * w
                    dp = kpl
                    dn = kml
                else:
                    s = w * inv_band
                    f = c_nm * s + b_nm * w
                    dp = k - el * s
                    dn = k + el * s
                if t > 0.0:
                    x = i_lim[j] * dp
                    if (t + f) <= x:
                        continue
                    x = (x - f) / t
                elif t < 0.0:
                    x = i_lim[j] * dn
                    if (t + f) >= -x:
                        continue
                    x = (x + f) / -t
                else:
                    continue
                if x < a:
                    a = x if x >= 0.0 else 0.0
        scale[leg] = a
        if a < 1.0:
            sat |= 1 << leg
            for j in range(b, b + 3):
                t = tau[j] * a
                tau[j] = t
                w = dq[j]                     # (current_for_torque, as in the first pass)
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
                m = i_lim[j]
                if i > m:
                    i = m
                elif i < -m:
                    i = -m
                i_out[j] = i
        else:
            for j in range(b, b + 3):
                i = i_out[j]
                m = i_lim[j]
                if i > m:
                    i_out[j] = m
                elif i < -m:
                    i_out[j] = -m
    return sat

