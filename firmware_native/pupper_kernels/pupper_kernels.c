// pupper_kernels: the float-heavy inner loops of the firmware tick in C, for MicroPython
// images (USER_C_MODULES). Each function computes exactly what its Python reference
// computes (named in its comment; firmware_py.kernels picks this module when it is
// importable), with the same double-precision operations in the same order, so results
// are equal bit for bit (the build turns off fused multiply-add: -ffp-contract=off).
//
// Arguments are flat sequences of floats: a list or tuple (read with mp_obj_get_float) or
// an array('d') / array('f') (read in place). Results go into preallocated arrays
// (array('d') / array('f'): written in place, no allocation) or lists (a new float object
// per element: works, but allocates). Functions return None or a small int bit mask, so
// the caller's Python code needs to touch no float.

#include <math.h>
#include <string.h>

#include "py/mphal.h"
#include "py/obj.h"
#include "py/objarray.h"
#include "py/runtime.h"
#include "py/smallint.h"
#include "py/stream.h"

#if !MICROPY_PY_BUILTINS_FLOAT || MICROPY_FLOAT_IMPL != MICROPY_FLOAT_IMPL_DOUBLE
#error "pupper_kernels needs double-precision floats (MICROPY_FLOAT_IMPL_DOUBLE)"
#endif

#define NJ 12

// ---- argument access ---------------------------------------------------------------

// n floats of sequence o into dst; raises naming the argument when o is not one.
static void load(mp_obj_t o, size_t n, double *dst, const char *name) {
    if (mp_obj_is_type(o, &mp_type_list) || mp_obj_is_type(o, &mp_type_tuple)) {
        size_t len;
        mp_obj_t *items;
        mp_obj_get_array(o, &len, &items);
        if (len < n) {
            goto bad;
        }
        for (size_t i = 0; i < n; i++) {
            mp_obj_t x = items[i];
            // a float object read directly (the common case), anything else as float()
            dst[i] = mp_obj_is_float(x) ? mp_obj_float_get(x) : mp_obj_get_float(x);
        }
        return;
    }
    mp_buffer_info_t buf;
    if (mp_get_buffer(o, &buf, MP_BUFFER_READ)) {
        if (buf.typecode == 'd' && buf.len >= n * sizeof(double)) {
            memcpy(dst, buf.buf, n * sizeof(double));
            return;
        }
        if (buf.typecode == 'f' && buf.len >= n * sizeof(float)) {
            const float *f = buf.buf;
            for (size_t i = 0; i < n; i++) {
                dst[i] = f[i];
            }
            return;
        }
    }
bad:
    mp_raise_msg_varg(&mp_type_TypeError,
        MP_ERROR_TEXT("%s: expected %d floats (list, tuple, array('d') or array('f'))"),
        name, (int)n);
}

// A writable destination of n floats: an array('d'), array('f') or list (checked before
// any result is computed, so a bad argument changes nothing).
typedef struct {
    double *d;
    float *f;
    mp_obj_t *items;
} dest_t;

static void dest(mp_obj_t o, size_t n, dest_t *out, const char *name) {
    out->d = NULL;
    out->f = NULL;
    out->items = NULL;
    if (mp_obj_is_type(o, &mp_type_list)) {
        size_t len;
        mp_obj_get_array(o, &len, &out->items);
        if (len >= n) {
            return;
        }
    } else {
        mp_buffer_info_t buf;
        if (mp_get_buffer(o, &buf, MP_BUFFER_WRITE)) {
            if (buf.typecode == 'd' && buf.len >= n * sizeof(double)) {
                out->d = buf.buf;
                return;
            }
            if (buf.typecode == 'f' && buf.len >= n * sizeof(float)) {
                out->f = buf.buf;
                return;
            }
        }
    }
    mp_raise_msg_varg(&mp_type_TypeError,
        MP_ERROR_TEXT("%s: expected a writable list, array('d') or array('f') of %d floats"),
        name, (int)n);
}

static void store(const dest_t *o, size_t n, const double *src) {
    if (o->d != NULL) {
        memcpy(o->d, src, n * sizeof(double));
    } else if (o->f != NULL) {
        for (size_t i = 0; i < n; i++) {
            o->f[i] = (float)src[i];
        }
    } else {
        for (size_t i = 0; i < n; i++) {
            o->items[i] = mp_obj_new_float(src[i]);
        }
    }
}

// math.sin / math.cos as MicroPython computes them: a domain error for +/-inf.
static double checked(double y, double x) {
    if (isnan(y) && !isnan(x)) {
        mp_raise_ValueError(MP_ERROR_TEXT("math domain error"));
    }
    return y;
}

static double divide(double a, double b) {
    if (b == 0.0) {
        mp_raise_msg(&mp_type_ZeroDivisionError, MP_ERROR_TEXT("divide by zero"));
    }
    return a / b;
}

// ---- control laws (firmware_py.control) --------------------------------------------

// damping(dq, kd, tau): tau = -kd * dq (control.damping)
static mp_obj_t pk_damping(mp_obj_t dq_in, mp_obj_t kd_in, mp_obj_t tau_in) {
    double dq[NJ], tau[NJ];
    dest_t out;
    load(dq_in, NJ, dq, "dq");
    double kd = mp_obj_get_float(kd_in);
    dest(tau_in, NJ, &out, "tau");
    for (int j = 0; j < NJ; j++) {
        tau[j] = -kd * dq[j];
    }
    store(&out, NJ, tau);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_3(pk_damping_obj, pk_damping);

// torque(tau_cmd, tau): tau = tau_cmd (control.torque)
static mp_obj_t pk_torque(mp_obj_t cmd_in, mp_obj_t tau_in) {
    double tau[NJ];
    dest_t out;
    load(cmd_in, NJ, tau, "tau_cmd");
    dest(tau_in, NJ, &out, "tau");
    store(&out, NJ, tau);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_2(pk_torque_obj, pk_torque);

// joint_pd(q, dq, q_ref, dq_ref, kp, kd, tau_ff, tau) (control.joint_pd)
static mp_obj_t pk_joint_pd(size_t n_args, const mp_obj_t *args) {
    double q[NJ], dq[NJ], qr[NJ], dqr[NJ], kp[NJ], kd[NJ], ff[NJ], tau[NJ];
    dest_t out;
    load(args[0], NJ, q, "q");
    load(args[1], NJ, dq, "dq");
    load(args[2], NJ, qr, "q_ref");
    load(args[3], NJ, dqr, "dq_ref");
    load(args[4], NJ, kp, "kp");
    load(args[5], NJ, kd, "kd");
    load(args[6], NJ, ff, "tau_ff");
    dest(args[7], NJ, &out, "tau");
    for (int j = 0; j < NJ; j++) {
        tau[j] = kp[j] * (qr[j] - q[j]) + kd[j] * (dqr[j] - dq[j]) + ff[j];
    }
    store(&out, NJ, tau);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_joint_pd_obj, 8, 8, pk_joint_pd);

// cartesian_prepare(r_ref, v_ref, f_ff, kp, kd, origins, c0) (control.cartesian_prepare)
static mp_obj_t pk_cartesian_prepare(size_t n_args, const mp_obj_t *args) {
    double rr[NJ], v[NJ], ff[NJ], kp[NJ], kd[NJ], o[NJ], c0[NJ];
    dest_t out;
    load(args[0], NJ, rr, "r_ref");
    load(args[1], NJ, v, "v_ref");
    load(args[2], NJ, ff, "f_ff");
    load(args[3], NJ, kp, "kp");
    load(args[4], NJ, kd, "kd");
    load(args[5], NJ, o, "origins");
    dest(args[6], NJ, &out, "c0");
    for (int j = 0; j < NJ; j++) {
        c0[j] = kp[j] * (rr[j] - o[j]) + kd[j] * v[j] + ff[j];
    }
    store(&out, NJ, c0);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_cartesian_prepare_obj, 7, 7, pk_cartesian_prepare);

// cartesian_impedance(q, dq, c0, kp, kd, geometry, tau) (control.cartesian_impedance);
// geometry = (upper leg, lower leg, side offset of legs 0..3)
static mp_obj_t pk_cartesian_impedance(size_t n_args, const mp_obj_t *args) {
    double q[NJ], dq[NJ], c0[NJ], kp[NJ], kd[NJ], g[6], tau[NJ];
    dest_t out;
    load(args[0], NJ, q, "q");
    load(args[1], NJ, dq, "dq");
    load(args[2], NJ, c0, "c0");
    load(args[3], NJ, kp, "kp");
    load(args[4], NJ, kd, "kd");
    load(args[5], 6, g, "geometry");
    dest(args[6], NJ, &out, "tau");
    double l1 = g[0];
    double l2 = g[1];
    for (int leg = 0; leg < 4; leg++) {
        int b = 3 * leg;
        double qa = q[b];
        double qh = q[b + 1];
        double sa = checked(sin(qa), qa);
        double ca = checked(cos(qa), qa);
        double hk = qh + q[b + 2];
        double l2s = l2 * checked(sin(hk), hk);
        double l2c = l2 * checked(cos(hk), hk);
        double sd = g[2 + leg];
        double xn = l1 * checked(sin(qh), qh) + l2s;
        double zn = l1 * checked(cos(qh), qh) + l2c;
        double y = sd * ca + zn * sa;
        double z = sd * sa - zn * ca;
        double sxn = sa * xn;
        double cxn = ca * xn;
        double sl = sa * l2s;
        double cl = ca * l2s;
        double d0 = dq[b];
        double d1 = dq[b + 1];
        double d2 = dq[b + 2];
        double vxn = zn * d1 + l2c * d2;
        double vyn = z * d0 + sxn * d1 + sl * d2;
        double vz = y * d0 + cxn * d1 + cl * d2;
        double fx = c0[b] + kp[b] * xn + kd[b] * vxn;
        double fy = c0[b + 1] - kp[b + 1] * y + kd[b + 1] * vyn;
        double fz = c0[b + 2] - kp[b + 2] * z - kd[b + 2] * vz;
        tau[b] = y * fz - z * fy;
        tau[b + 1] = cxn * fz - zn * fx - sxn * fy;
        tau[b + 2] = cl * fz - l2c * fx - sl * fy;
    }
    store(&out, NJ, tau);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_cartesian_impedance_obj, 7, 7, pk_cartesian_impedance);

// limit_positions(q, dq, q_min, q_max, stiffness, damping, tau) -> mask of the joints
// beyond a limit (control.limit_positions)
static mp_obj_t pk_limit_positions(size_t n_args, const mp_obj_t *args) {
    double q[NJ], dq[NJ], lo[NJ], hi[NJ], tau[NJ];
    dest_t out;
    load(args[0], NJ, q, "q");
    load(args[2], NJ, lo, "q_min");
    load(args[3], NJ, hi, "q_max");
    double k = mp_obj_get_float(args[4]);
    double c = mp_obj_get_float(args[5]);
    dest(args[6], NJ, &out, "tau");
    int mask = 0;
    for (int j = 0; j < NJ; j++) {
        double x = q[j];
        if (x > hi[j]) {
            mask |= 1 << j;
        } else if (x < lo[j]) {
            mask |= 1 << j;
        }
    }
    if (mask == 0) {
        return MP_OBJ_NEW_SMALL_INT(0);      // (tau unchanged: not read, not written)
    }
    load(args[1], NJ, dq, "dq");
    load(args[6], NJ, tau, "tau");
    for (int j = 0; j < NJ; j++) {
        double x = q[j];
        if (x > hi[j]) {
            double t = tau[j];
            if (t > 0.0) {
                t = 0.0;
            }
            double v = dq[j];
            if (v < 0.0) {
                v = 0.0;
            }
            tau[j] = t - k * (x - hi[j]) - c * v;
        } else if (x < lo[j]) {
            double t = tau[j];
            if (t < 0.0) {
                t = 0.0;
            }
            double v = dq[j];
            if (v > 0.0) {
                v = 0.0;
            }
            tau[j] = t + k * (lo[j] - x) - c * v;
        }
    }
    store(&out, NJ, tau);
    return MP_OBJ_NEW_SMALL_INT(mask);
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_limit_positions_obj, 7, 7, pk_limit_positions);

// ---- actuator model (firmware_py.actuator) -----------------------------------------

// model = (inv_band, C, B, K, L, band, -band, K - L, K + L), actuator.MODEL
typedef struct {
    double inv_band, c_nm, b_nm, k, el, band, nband, kml, kpl;
} model_t;

// current_for_torque's arithmetic (the three speed cases, as all_currents writes them)
static double current_of(const model_t *m, double t, double w) {
    double g;
    if (w >= m->band) {
        g = t + m->c_nm + m->b_nm * w;
        return g >= 0.0 ? g / m->kml : g / m->kpl;
    }
    if (w <= m->nband) {
        g = t - m->c_nm + m->b_nm * w;
        return g >= 0.0 ? g / m->kpl : g / m->kml;
    }
    double s = w * m->inv_band;
    g = t + m->c_nm * s + m->b_nm * w;
    if (g >= 0.0) {
        return g / (m->k - m->el * s);
    }
    return g / (m->k + m->el * s);
}

// all_currents(tau, dq, i_lim, model, i_out, scale) -> mask of saturated legs
// (actuator.all_currents)
static mp_obj_t pk_all_currents(size_t n_args, const mp_obj_t *args) {
    double tau[NJ], dq[NJ], lim[NJ], cur[NJ], scale[4], p[9];
    dest_t tau_out, cur_out, scale_out;
    load(args[0], NJ, tau, "tau");
    load(args[1], NJ, dq, "dq");
    load(args[2], NJ, lim, "i_lim");
    load(args[3], 9, p, "model");
    dest(args[0], NJ, &tau_out, "tau");
    dest(args[4], NJ, &cur_out, "i_out");
    dest(args[5], 4, &scale_out, "scale");
    model_t m = {p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8]};
    int over = 0;
    for (int j = 0; j < NJ; j++) {
        double i = current_of(&m, tau[j], dq[j]);
        cur[j] = i;
        if (i > lim[j] || i < -lim[j]) {
            over |= 1 << (j / 3);
        }
    }
    int sat = 0;
    for (int leg = 0; leg < 4; leg++) {
        scale[leg] = 1.0;
        if (!((over >> leg) & 1)) {
            continue;
        }
        int b = 3 * leg;
        double a = 1.0;
        for (int j = b; j < b + 3; j++) {
            double t = tau[j];
            if (t == 0.0 || isnan(t)) {
                continue;
            }
            double w = dq[j];
            double f, dp, dn, x;
            if (w >= m.band) {
                f = m.c_nm + m.b_nm * w;
                dp = m.kml;
                dn = m.kpl;
            } else if (w <= m.nband) {
                f = -m.c_nm + m.b_nm * w;
                dp = m.kpl;
                dn = m.kml;
            } else {
                double s = w * m.inv_band;
                f = m.c_nm * s + m.b_nm * w;
                dp = m.k - m.el * s;
                dn = m.k + m.el * s;
            }
            if (t > 0.0) {
                x = lim[j] * dp;
                if ((t + f) <= x) {
                    continue;
                }
                x = (x - f) / t;
            } else {
                x = lim[j] * dn;
                if ((t + f) >= -x) {
                    continue;
                }
                x = (x + f) / -t;
            }
            if (x < a) {
                a = x >= 0.0 ? x : 0.0;
            }
        }
        scale[leg] = a;
        if (a < 1.0) {
            sat |= 1 << leg;
            for (int j = b; j < b + 3; j++) {
                double t = tau[j] * a;
                tau[j] = t;
                double i = current_of(&m, t, dq[j]);
                if (i > lim[j]) {
                    i = lim[j];
                } else if (i < -lim[j]) {
                    i = -lim[j];
                }
                cur[j] = i;
            }
        } else {
            for (int j = b; j < b + 3; j++) {
                if (cur[j] > lim[j]) {
                    cur[j] = lim[j];
                } else if (cur[j] < -lim[j]) {
                    cur[j] = -lim[j];
                }
            }
        }
    }
    if (sat) {
        store(&tau_out, NJ, tau);
    }
    store(&cur_out, NJ, cur);
    store(&scale_out, 4, scale);
    return MP_OBJ_NEW_SMALL_INT(sat);
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_all_currents_obj, 6, 6, pk_all_currents);

// ---- C610 command frames (firmware_py.c610) ----------------------------------------

static int setpoint(double v) {
    if (v >= 0.0) {
        return v < 10000.0 ? (int)(v + 0.5) : 10000;
    }
    return v > -10000.0 ? -(int)(0.5 - v) : -10000;
}

static void put16(uint8_t *p, int s) {
    p[0] = (uint8_t)((s >> 8) & 0xFF);
    p[1] = (uint8_t)(s & 0xFF);
}

// command_frames_into(current_a, k_ma, bus, lo, hi): the 8 data bytes of the 0x200 and
// 0x1FF frames of CAN bus ``bus`` into the bytearrays lo and hi (c610.command_frames_into)
static mp_obj_t pk_command_frames_into(size_t n_args, const mp_obj_t *args) {
    double cur[NJ], km[NJ];
    load(args[0], NJ, cur, "current_a");
    load(args[1], NJ, km, "k_ma");
    mp_int_t bus = mp_obj_get_int(args[2]);
    if (bus < 0 || bus > 1) {
        mp_raise_msg_varg(&mp_type_ValueError, MP_ERROR_TEXT("bus %d not in 0..1"), (int)bus);
    }
    mp_buffer_info_t lo, hi;
    mp_get_buffer_raise(args[3], &lo, MP_BUFFER_WRITE);
    mp_get_buffer_raise(args[4], &hi, MP_BUFFER_WRITE);
    if (lo.len < 8 || hi.len < 8) {
        mp_raise_ValueError(MP_ERROR_TEXT("lo, hi: expected writable buffers of 8 bytes"));
    }
    int b = 6 * bus;
    uint8_t *pl = lo.buf;
    uint8_t *ph = hi.buf;
    for (int k = 0; k < 4; k++) {
        put16(pl + 2 * k, setpoint(cur[b + k] * km[b + k]));
    }
    put16(ph, setpoint(cur[b + 4] * km[b + 4]));
    put16(ph + 2, setpoint(cur[b + 5] * km[b + 5]));
    put16(ph + 4, 0);
    put16(ph + 6, 0);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_command_frames_into_obj, 5, 5, pk_command_frames_into);

// ---- attitude estimator (firmware_py.estimator) ------------------------------------

static double clamp_bias(double x, double bm) {
    return x > bm ? bm : (x < -bm ? -bm : x);
}

// attitude_update(q, bias, imu, kp, ki, dt, limits) (estimator.attitude_update);
// limits = (a_min^2, a_max^2, e_integrate_max^2, bias_max), estimator.LIMITS
static mp_obj_t pk_attitude_update(size_t n_args, const mp_obj_t *args) {
    double q[4], b[3], s[6], lim[4];
    dest_t q_out, b_out;
    load(args[0], 4, q, "q");
    load(args[1], 3, b, "bias");
    load(args[2], 6, s, "imu");
    double kp = mp_obj_get_float(args[3]);
    double ki = mp_obj_get_float(args[4]);
    double dt = mp_obj_get_float(args[5]);
    load(args[6], 4, lim, "limits");
    dest(args[0], 4, &q_out, "q");
    dest(args[1], 3, &b_out, "bias");
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    double gx = s[0], gy = s[1], gz = s[2], ax = s[3], ay = s[4], az = s[5];
    double a2 = ax * ax + ay * ay + az * az;
    bool bias_changed = false;
    if (lim[0] < a2 && a2 < lim[1]) {
        double inv = 1.0 / sqrt(a2);
        ax *= inv;
        ay *= inv;
        az *= inv;
        double vx = 2.0 * (qx * qz - qw * qy);
        double vy = 2.0 * (qw * qx + qy * qz);
        double vz = qw * qw - qx * qx - qy * qy + qz * qz;
        double ex = ay * vz - az * vy;
        double ey = az * vx - ax * vz;
        double ez = ax * vy - ay * vx;
        if (ki > 0.0 && ex * ex + ey * ey + ez * ez < lim[2]) {
            double k = ki * dt;
            b[0] = clamp_bias(b[0] - k * ex, lim[3]);
            b[1] = clamp_bias(b[1] - k * ey, lim[3]);
            b[2] = clamp_bias(b[2] - k * ez, lim[3]);
            bias_changed = true;
        }
        gx += kp * ex - b[0];
        gy += kp * ey - b[1];
        gz += kp * ez - b[2];
    } else {
        gx -= b[0];
        gy -= b[1];
        gz -= b[2];
    }
    double h = 0.5 * dt;
    gx *= h;
    gy *= h;
    gz *= h;
    double nw = qw - qx * gx - qy * gy - qz * gz;
    double nx = qx + qw * gx + qy * gz - qz * gy;
    double ny = qy + qw * gy - qx * gz + qz * gx;
    double nz = qz + qw * gz + qx * gy - qy * gx;
    double inv = divide(1.0, sqrt(nw * nw + nx * nx + ny * ny + nz * nz));
    q[0] = nw * inv;
    q[1] = nx * inv;
    q[2] = ny * inv;
    q[3] = nz * inv;
    if (bias_changed) {
        store(&b_out, 3, b);
    }
    store(&q_out, 4, q);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_attitude_update_obj, 7, 7, pk_attitude_update);

// ---- C610 feedback (firmware_py.c610) ----------------------------------------------

static void put(const dest_t *o, size_t i, double v) {
    if (o->d != NULL) {
        o->d[i] = v;
    } else if (o->f != NULL) {
        o->f[i] = (float)v;
    } else {
        o->items[i] = mp_obj_new_float(v);
    }
}

// joint_state(mask, total, rpm, ma, k_q, k_dq, k_i, zero, windup, q, dq, current): for the
// joints in mask, current = ma k_i, q = total k_q - zero - current windup, dq = rpm k_dq
// (c610.joint_state)
static void joint_state_into(mp_int_t mask, const mp_obj_t *args, double windup,
    const mp_obj_t *out) {
    double total[NJ], rpm[NJ], ma[NJ], kq[NJ], kdq[NJ], ki[NJ], zero[NJ];
    load(args[0], NJ, total, "total");
    load(args[1], NJ, rpm, "rpm");
    load(args[2], NJ, ma, "ma");
    load(args[3], NJ, kq, "k_q");
    load(args[4], NJ, kdq, "k_dq");
    load(args[5], NJ, ki, "k_i");
    load(args[6], NJ, zero, "zero");
    dest_t q, dq, cur;
    dest(out[0], NJ, &q, "q");
    dest(out[1], NJ, &dq, "dq");
    dest(out[2], NJ, &cur, "current");
    for (size_t j = 0; j < NJ; j++) {
        if ((mask >> j) & 1) {
            double c = ma[j] * ki[j];
            put(&cur, j, c);
            put(&q, j, total[j] * kq[j] - zero[j] - c * windup);
            put(&dq, j, rpm[j] * kdq[j]);
        }
    }
}

static mp_obj_t pk_joint_state(size_t n_args, const mp_obj_t *args) {
    joint_state_into(mp_obj_get_int(args[0]), args + 1, mp_obj_get_float(args[8]), args + 9);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_joint_state_obj, 12, 12, pk_joint_state);

// decode_feedback(m, bus, frames, n): c610.decode_feedback, the same integer arithmetic
// (Python's floor division and arithmetic shifts on 64-bit values) on the MotorArray m's
// lists (m._decode_lists: the 12 per-joint int lists, k_q, k_dq, k_i, q, dq, current), in
// place; results are written back as ints (small ints where they fit, as Python's).

static mp_obj_t *int_list(mp_obj_t o, size_t n, const char *name) {
    size_t len = 0;
    mp_obj_t *items = NULL;
    if (mp_obj_is_type(o, &mp_type_list)) {
        mp_obj_get_array(o, &len, &items);
    }
    if (len < n) {
        mp_raise_msg_varg(&mp_type_TypeError, MP_ERROR_TEXT("%s: expected a list of %d ints"),
            name, (int)n);
    }
    return items;
}

static inline int64_t iv(mp_obj_t o) {
    return mp_obj_is_small_int(o) ? MP_OBJ_SMALL_INT_VALUE(o) : (int64_t)mp_obj_get_ll(o);
}

static inline mp_obj_t ov(int64_t v) {
    if (v >= MP_SMALL_INT_MIN && v <= MP_SMALL_INT_MAX) {
        return MP_OBJ_NEW_SMALL_INT((mp_int_t)v);
    }
    return mp_obj_new_int_from_ll(v);           // (a big int, as Python's would be)
}

static inline int64_t floordiv(int64_t a, int64_t b) {         // b > 0
    int64_t q = a / b;
    return (a % b != 0 && a < 0) ? q - 1 : q;
}

static int64_t int_attr(mp_obj_t m, qstr attr) {
    return iv(mp_load_attr(m, attr));
}

static void set_int_attr(mp_obj_t m, qstr attr, int64_t v) {
    mp_store_attr(m, attr, ov(v));
}

static mp_obj_t pk_decode_feedback(size_t n_args, const mp_obj_t *args) {
    mp_obj_t m = args[0];
    mp_int_t bus = mp_obj_get_int(args[1]);
    mp_int_t n = mp_obj_get_int(args[3]);
    size_t nframes;
    mp_obj_t *frames;
    mp_obj_get_array(args[2], &nframes, &frames);
    if (n < 0 || (size_t)n > nframes) {
        mp_raise_msg_varg(&mp_type_ValueError, MP_ERROR_TEXT("n %d: %d frames"), (int)n,
            (int)nframes);
    }
    // the MotorArray's per-joint lists, fixed at its construction (``_decode_lists``)
    size_t nl;
    mp_obj_t *lists;
    mp_obj_get_array(mp_load_attr(m, MP_QSTR__decode_lists), &nl, &lists);
    if (nl != 18) {
        mp_raise_ValueError(MP_ERROR_TEXT("_decode_lists: expected 18 sequences"));
    }
    mp_obj_t *seen = int_list(lists[0], NJ, "seen");
    mp_obj_t *last = int_list(lists[1], NJ, "last");
    mp_obj_t *tot = int_list(lists[2], NJ, "total");
    mp_obj_t *t_last = int_list(lists[3], NJ, "last_us");
    mp_obj_t *r_last = int_list(lists[4], NJ, "last_rpm");
    mp_obj_t *still = int_list(lists[5], NJ, "still_us");
    mp_obj_t *blo = int_list(lists[6], NJ, "band_lo");
    mp_obj_t *bhi = int_list(lists[7], NJ, "band_hi");
    mp_obj_t *inc = int_list(lists[8], NJ, "inconsistent_us");
    mp_obj_t *ma_last = int_list(lists[9], NJ, "last_ma");
    mp_obj_t *lost_us = int_list(lists[10], NJ, "lost_us");
    mp_obj_t *stuck_us = int_list(lists[11], NJ, "stuck_us");
    int64_t now = int_attr(m, MP_QSTR_now_us);
    int64_t lost_new = int_attr(m, MP_QSTR_lost_new);
    int64_t turn_lost = int_attr(m, MP_QSTR_turn_lost);
    int64_t stuck = int_attr(m, MP_QSTR_stuck);
    int64_t ambiguous = int_attr(m, MP_QSTR_turn_ambiguous);
    const int64_t lost_new0 = lost_new, turn_lost0 = turn_lost, stuck0 = stuck;
    const int64_t ambiguous0 = ambiguous;
    int64_t base = (int64_t)bus * 6;
    mp_int_t updated = 0;
    int64_t bad = 0;
    int64_t missed = 0;
    for (mp_int_t i = 0; i < n; i++) {
        size_t flen;
        mp_obj_t *fr;
        mp_obj_get_array(frames[i], &flen, &fr);
        if (flen < 2) {
            mp_raise_ValueError(MP_ERROR_TEXT("frame: expected (can_id, data)"));
        }
        mp_buffer_info_t data;
        mp_get_buffer_raise(fr[1], &data, MP_BUFFER_READ);
        const uint8_t *d = data.buf;
        int64_t k = iv(fr[0]) - 0x201;
        if (k < 0 || k >= 6 || data.len < 6 || base + k >= 12) {
            bad += 1;
            continue;
        }
        size_t j = (size_t)(base + k);
        int64_t count = ((int64_t)d[0] << 8) | d[1];
        int64_t rpm = ((int64_t)d[2] << 8) | d[3];
        if (rpm >= 0x8000) {
            rpm -= 0x10000;
        }
        int64_t ma = ((int64_t)d[4] << 8) | d[5];
        if (ma >= 0x8000) {
            ma -= 0x10000;
        }
        int64_t total;
        if (iv(seen[j])) {
            int64_t tl = iv(t_last[j]);
            int64_t dt = (now - tl) & 0x3FFFFFFF;
            int64_t r0 = iv(r_last[j]);
            int64_t c0 = iv(last[j]);
            int64_t dp = dt < 16000 ? dt : 16000;
            int64_t p = floordiv(((rpm + r0) >> 1) * dp, 7324);
            int64_t e = ((count - c0 - p + 4096) & 8191) - 4096;
            total = iv(tot[j]) + p + e;
            if (dt > 1500) {
                int64_t a = rpm >= 0 ? rpm : -rpm;
                int64_t b = r0 >= 0 ? r0 : -r0;
                if (b > a) {
                    a = b;
                }
                int64_t u = dt * dt / 17044 + a * 1000 / 7324 + 2;       // (all >= 0)
                if (dt >= 16000 || u >= 4096) {
                    lost_new |= (int64_t)1 << j;
                    turn_lost |= (int64_t)1 << j;
                    lost_us[j] = ov(dt < 100000000 ? dt : 100000000);
                } else if (e > u || e < -u) {
                    ambiguous += 1;
                }
                missed += (dt + 500) / 1000 - 1;
            } else if (dt < 500) {
                missed -= 1;
            }
            if (count == c0) {
                int64_t c = iv(inc[j]);
                int64_t st = iv(still[j]);
                if (st == tl || ma != iv(ma_last[j])) {
                    int64_t h = ma >= 0 ? ma : -ma;
                    int64_t w = 400 + ((h * 569) >> 10);
                    if (st == tl) {
                        blo[j] = ov(ma - w);
                        bhi[j] = ov(ma + w);
                        inc[j] = ov(-1);
                        c = -1;
                    } else {
                        int64_t lo = ma - w;
                        if (lo > iv(blo[j])) {
                            blo[j] = ov(lo);
                        }
                        int64_t hi = ma + w;
                        if (hi < iv(bhi[j])) {
                            bhi[j] = ov(hi);
                        }
                        if (c == -1 && iv(blo[j]) > iv(bhi[j])) {
                            inc[j] = ov(now);
                            c = now;
                        }
                    }
                }
                if (c >= 0 || rpm >= 300 || rpm <= -300) {
                    int64_t sv = (now - st) & 0x3FFFFFFF;
                    if (sv >= 10000 && (rpm >= 300 || rpm <= -300
                                        || (c >= 0 && ((now - c) & 0x3FFFFFFF) >= 10000))) {
                        stuck |= (int64_t)1 << j;
                        stuck_us[j] = ov(sv);
                        lost_new |= (int64_t)1 << j;
                        turn_lost |= (int64_t)1 << j;
                        lost_us[j] = ov(sv);
                        still[j] = ov(now);
                    }
                }
            } else {
                still[j] = ov(now);
            }
        } else {
            total = count;
            seen[j] = MP_OBJ_NEW_SMALL_INT(1);
            still[j] = ov(now);
        }
        tot[j] = ov(total);
        last[j] = ov(count);
        t_last[j] = ov(now);
        r_last[j] = ov(rpm);
        ma_last[j] = ov(ma);
        updated |= (mp_int_t)1 << j;
    }
    // (the four event fields change rarely: stored only then)
    if (lost_new != lost_new0) {
        set_int_attr(m, MP_QSTR_lost_new, lost_new);
    }
    if (turn_lost != turn_lost0) {
        set_int_attr(m, MP_QSTR_turn_lost, turn_lost);
    }
    if (stuck != stuck0) {
        set_int_attr(m, MP_QSTR_stuck, stuck);
    }
    if (ambiguous != ambiguous0) {
        set_int_attr(m, MP_QSTR_turn_ambiguous, ambiguous);
    }
    if (updated) {
        mp_obj_t js[7] = {
            lists[2], lists[4], lists[9], lists[12], lists[13], lists[14],
            mp_load_attr(m, MP_QSTR_zero_offset),
        };
        joint_state_into(updated, js,
            mp_obj_get_float(mp_load_attr(m, MP_QSTR_windup_rad_per_a)), lists + 15);
    }
    set_int_attr(m, MP_QSTR_fresh, int_attr(m, MP_QSTR_fresh) | updated);
    set_int_attr(m, MP_QSTR_frames, int_attr(m, MP_QSTR_frames) + n);
    if (bad) {
        set_int_attr(m, MP_QSTR_unknown_frames, int_attr(m, MP_QSTR_unknown_frames) + bad);
    }
    if (bus < 2) {
        mp_obj_t *received = int_list(mp_load_attr(m, MP_QSTR_fb_received), 2,
            "fb_received");
        received[bus] = ov(iv(received[bus]) + n - bad);
        if (missed) {
            mp_obj_t *missing = int_list(mp_load_attr(m, MP_QSTR_fb_missing), 2,
                "fb_missing");
            int64_t t = iv(missing[bus]) + missed;
            missing[bus] = ov(t > 0 ? t : 0);
        }
    }
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_decode_feedback_obj, 4, 4, pk_decode_feedback);

// ---- safety monitors (firmware_py.safety) ------------------------------------------

// n bounds: a number (every element) or a sequence of per-element bounds
static void bounds(mp_obj_t o, size_t n, double *dst, const char *name) {
    if (mp_obj_is_float(o) || mp_obj_is_int(o)) {
        double v = mp_obj_get_float(o);
        for (size_t i = 0; i < n; i++) {
            dst[i] = v;
        }
    } else {
        load(o, n, dst, name);
    }
}

// outside_band(x, lo, hi, n): bit mask of the i < n whose x[i] is not within [lo, hi]
// (NaN is outside); lo, hi: numbers or per-element sequences (safety.outside_band)
static mp_obj_t pk_outside_band(size_t n_args, const mp_obj_t *args) {
    mp_int_t n = mp_obj_get_int(args[3]);
    if (n < 0 || n > 30) {
        mp_raise_msg_varg(&mp_type_ValueError, MP_ERROR_TEXT("n %d not in 0..30"), (int)n);
    }
    double x[30], lo[30], hi[30];
    load(args[0], (size_t)n, x, "x");
    bounds(args[1], (size_t)n, lo, "lo");
    bounds(args[2], (size_t)n, hi, "hi");
    mp_int_t mask = 0;
    for (mp_int_t i = 0; i < n; i++) {
        if (!(lo[i] <= x[i] && x[i] <= hi[i])) {
            mask |= (mp_int_t)1 << i;
        }
    }
    return MP_OBJ_NEW_SMALL_INT(mask);
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_outside_band_obj, 4, 4, pk_outside_band);

// thermal_update(cur, i2t, k, trip, release): per joint i2t += (cur^2 - i2t) k in place;
// returns the mask of joints with i2t > trip, plus those with i2t < release shifted by 12
// (safety.thermal_update)
static mp_obj_t pk_thermal_update(size_t n_args, const mp_obj_t *args) {
    double cur[NJ], x2[NJ];
    load(args[0], NJ, cur, "cur");
    load(args[1], NJ, x2, "i2t");
    dest_t out;
    dest(args[1], NJ, &out, "i2t");
    double k = mp_obj_get_float(args[2]);
    double trip = mp_obj_get_float(args[3]);
    double release = mp_obj_get_float(args[4]);
    mp_int_t above = 0, below = 0;
    for (size_t j = 0; j < NJ; j++) {
        double c = cur[j];
        double x = x2[j] + (c * c - x2[j]) * k;
        x2[j] = x;
        if (x > trip) {
            above |= (mp_int_t)1 << j;
        }
        if (x < release) {
            below |= (mp_int_t)1 << j;
        }
    }
    store(&out, NJ, x2);
    return MP_OBJ_NEW_SMALL_INT(above | (below << NJ));
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_thermal_update_obj, 5, 5, pk_thermal_update);

// ---- telemetry ---------------------------------------------------------------------

// pack_fields_into(buf, plan, sources): packing.pack_fields_into. plan: an array('H') of
// (offset, type, count, source, start) per field (packing.field_plan); the values of a
// field are sources[source][start:start + count]: floats from a list, tuple, array('d')
// or array('f') (written as float32 or float64), integers from a list or tuple (written
// modulo 2^bits, little-endian: the low bytes of the two's complement, as the reference's
// mask). The plan is checked before any byte is written; a source that is not one of
// these raises TypeError (the caller then sends nothing).
#define PLAN_STRIDE 5
#define FIELD_MAX 64

static int field_width(unsigned code) {
    switch (code) {
        case 'B': case 'b': return 1;
        case 'H': case 'h': return 2;
        case 'I': case 'i': case 'f': return 4;
        case 'd': return 8;
        default: return 0;
    }
}

static uint32_t low_bits(mp_obj_t o) {
    if (mp_obj_is_small_int(o)) {
        return (uint32_t)MP_OBJ_SMALL_INT_VALUE(o);
    }
    if (mp_obj_is_exact_type(o, &mp_type_int)) {
        return (uint32_t)mp_obj_int_get_truncated(o);
    }
    return (uint32_t)mp_obj_get_int(o);          // a bool, or TypeError
}

// o[start:start + n] as doubles: a list or tuple of numbers, an array('d') or array('f')
static void float_slice(mp_obj_t o, size_t start, size_t n, double *dst) {
    if (mp_obj_is_type(o, &mp_type_list) || mp_obj_is_type(o, &mp_type_tuple)) {
        size_t len;
        mp_obj_t *items;
        mp_obj_get_array(o, &len, &items);
        if (len >= start + n) {
            for (size_t i = 0; i < n; i++) {
                mp_obj_t x = items[start + i];
                dst[i] = mp_obj_is_float(x) ? mp_obj_float_get(x) : mp_obj_get_float(x);
            }
            return;
        }
    } else {
        mp_buffer_info_t buf;
        if (mp_get_buffer(o, &buf, MP_BUFFER_READ)) {
            if (buf.typecode == 'd' && buf.len >= (start + n) * sizeof(double)) {
                memcpy(dst, (const double *)buf.buf + start, n * sizeof(double));
                return;
            }
            if (buf.typecode == 'f' && buf.len >= (start + n) * sizeof(float)) {
                const float *f = (const float *)buf.buf + start;
                for (size_t i = 0; i < n; i++) {
                    dst[i] = f[i];
                }
                return;
            }
        }
    }
    mp_raise_msg_varg(&mp_type_TypeError,
        MP_ERROR_TEXT("sources: expected %d floats (list, tuple, array('d') or array('f'))"),
        (int)(start + n));
}

// packs the fields into buf; returns the end of the plan's last field (the body length)
static size_t pack_fields(const mp_buffer_info_t *bufp, mp_obj_t plan_in, mp_obj_t sources_in) {
    mp_buffer_info_t buf = *bufp, plan;
    mp_get_buffer_raise(plan_in, &plan, MP_BUFFER_READ);
    if (plan.typecode != 'H' || plan.len % (PLAN_STRIDE * 2) != 0) {
        mp_raise_TypeError(MP_ERROR_TEXT("plan: expected an array('H') of 5 entries per field"));
    }
    size_t n_src;
    mp_obj_t *src;
    mp_obj_get_array(sources_in, &n_src, &src);
    const uint16_t *p = plan.buf;
    size_t n_fields = plan.len / (PLAN_STRIDE * 2);
    size_t end = 0;
    for (size_t k = 0; k < n_fields; k++, p += PLAN_STRIDE) {
        int w = field_width(p[1]);
        if (w == 0 || p[2] > FIELD_MAX || (size_t)p[0] + (size_t)w * p[2] > buf.len
            || p[3] >= n_src) {
            mp_raise_msg_varg(&mp_type_ValueError,
                MP_ERROR_TEXT("plan field %d: offset %d type %d count %d source %d do not fit"),
                (int)k, (int)p[0], (int)p[1], (int)p[2], (int)p[3]);
        }
        if ((size_t)p[0] + (size_t)w * p[2] > end) {
            end = (size_t)p[0] + (size_t)w * p[2];
        }
    }
    uint8_t *out = buf.buf;
    p = plan.buf;
    for (size_t k = 0; k < n_fields; k++, p += PLAN_STRIDE) {
        unsigned code = p[1];
        size_t count = p[2], start = p[4];
        mp_obj_t o = src[p[3]];
        uint8_t *d = out + p[0];
        if (code == 'f' || code == 'd') {
            double v[FIELD_MAX];
            float_slice(o, start, count, v);
            for (size_t i = 0; i < count; i++) {
                if (code == 'f') {
                    union { float f; uint32_t u; } bits;
                    bits.f = (float)v[i];
                    for (int b = 0; b < 4; b++) {
                        *d++ = (uint8_t)(bits.u >> (8 * b));
                    }
                } else {
                    union { double f; uint64_t u; } bits;
                    bits.f = v[i];
                    for (int b = 0; b < 8; b++) {
                        *d++ = (uint8_t)(bits.u >> (8 * b));
                    }
                }
            }
        } else {
            size_t len;
            mp_obj_t *items;
            mp_obj_get_array(o, &len, &items);
            if (len < start + count) {
                mp_raise_msg_varg(&mp_type_ValueError,
                    MP_ERROR_TEXT("plan field %d: source of %d values, needs %d"), (int)k,
                    (int)len, (int)(start + count));
            }
            int w = field_width(code);
            for (size_t i = 0; i < count; i++) {
                uint32_t u = low_bits(items[start + i]);
                for (int b = 0; b < w; b++) {
                    *d++ = (uint8_t)(u >> (8 * b));
                }
            }
        }
    }
    return end;
}

static mp_obj_t pk_pack_fields_into(mp_obj_t buf_in, mp_obj_t plan_in, mp_obj_t sources_in) {
    mp_buffer_info_t buf;
    mp_get_buffer_raise(buf_in, &buf, MP_BUFFER_WRITE);
    pack_fields(&buf, plan_in, sources_in);
    return mp_const_none;
}
static MP_DEFINE_CONST_FUN_OBJ_3(pk_pack_fields_into_obj, pk_pack_fields_into);

// CRC-32 (IEEE 802.3, reflected 0xEDB88320) a byte at a time, as binascii.crc32
static uint32_t crc32_table[256];

static void crc32_init(void) {
    for (uint32_t i = 0; i < 256; i++) {
        uint32_t c = i;
        for (int k = 0; k < 8; k++) {
            c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
        }
        crc32_table[i] = c;
    }
}

// frame_into(raw, plan, sources, out): packing.frame_into. The fields into raw (as
// pack_fields_into), the CRC-32 of raw[0:n] (n: the end of the plan) as little-endian
// u32 at raw[n:n + 4], and the frame into out: 0x7E, raw[0:n + 4] byte-stuffed (RFC 1662),
// 0x7E. Returns the frame length. Sizes are checked before anything is written.
static mp_obj_t pk_frame_into(size_t n_args, const mp_obj_t *args) {
    mp_buffer_info_t raw, out;
    mp_get_buffer_raise(args[0], &raw, MP_BUFFER_WRITE);
    mp_get_buffer_raise(args[3], &out, MP_BUFFER_WRITE);
    if (raw.len < 4) {
        mp_raise_ValueError(MP_ERROR_TEXT("raw: too small for a frame"));
    }
    mp_buffer_info_t body = raw;
    body.len -= 4;                                  // (room for the CRC after the fields)
    if (out.len < 2 * raw.len + 2) {
        mp_raise_msg_varg(&mp_type_ValueError,
            MP_ERROR_TEXT("out holds %d bytes, needs %d (2 len(raw) + 2)"), (int)out.len,
            (int)(2 * raw.len + 2));
    }
    size_t n = pack_fields(&body, args[1], args[2]);
    if (crc32_table[1] == 0) {
        crc32_init();
    }
    uint8_t *r = raw.buf;
    uint32_t crc = 0xffffffff;
    for (size_t i = 0; i < n; i++) {
        crc = crc32_table[(crc ^ r[i]) & 0xff] ^ (crc >> 8);
    }
    crc ^= 0xffffffff;
    r[n] = (uint8_t)(crc & 0xFF);
    r[n + 1] = (uint8_t)((crc >> 8) & 0xFF);
    r[n + 2] = (uint8_t)((crc >> 16) & 0xFF);
    r[n + 3] = (uint8_t)(crc >> 24);
    uint8_t *d = out.buf;
    size_t j = 1;
    d[0] = 0x7E;
    for (size_t i = 0; i < n + 4; i++) {
        uint8_t c = r[i];
        if (c == 0x7E || c == 0x7D) {
            d[j] = 0x7D;
            d[j + 1] = c ^ 0x20;
            j += 2;
        } else {
            d[j++] = c;
        }
    }
    d[j] = 0x7E;
    return MP_OBJ_NEW_SMALL_INT(j + 1);
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_frame_into_obj, 4, 4, pk_frame_into);

/* ---- command decoding ---- */
// Host frames in (protocol.framing, firmware_py.command_decoding): a whole frame unstuffed
// and CRC-checked into a reused buffer, its float32 fields into the preallocated arrays of
// a motion command, and the accept bounds of all of its values in one pass.

#define FRAME_FLAG 0x7E
#define FRAME_ESCAPE 0x7D
#define FRAME_OVERHEAD 7                // msg_id u8, seq u16, CRC-32
#define FRAME_CRC_RESIDUE 0x2144DF1Cu

// CRC-32 (IEEE 802.3, reflected 0xEDB88320) a byte at a time: the same CRC as
// crc32_nibble's loop, in half the steps (a command frame is checked every tick)
static const uint32_t crc32_byte[256] = {
    0x00000000, 0x77073096, 0xee0e612c, 0x990951ba, 0x076dc419, 0x706af48f,
    0xe963a535, 0x9e6495a3, 0x0edb8832, 0x79dcb8a4, 0xe0d5e91e, 0x97d2d988,
    0x09b64c2b, 0x7eb17cbd, 0xe7b82d07, 0x90bf1d91, 0x1db71064, 0x6ab020f2,
    0xf3b97148, 0x84be41de, 0x1adad47d, 0x6ddde4eb, 0xf4d4b551, 0x83d385c7,
    0x136c9856, 0x646ba8c0, 0xfd62f97a, 0x8a65c9ec, 0x14015c4f, 0x63066cd9,
    0xfa0f3d63, 0x8d080df5, 0x3b6e20c8, 0x4c69105e, 0xd56041e4, 0xa2677172,
    0x3c03e4d1, 0x4b04d447, 0xd20d85fd, 0xa50ab56b, 0x35b5a8fa, 0x42b2986c,
    0xdbbbc9d6, 0xacbcf940, 0x32d86ce3, 0x45df5c75, 0xdcd60dcf, 0xabd13d59,
    0x26d930ac, 0x51de003a, 0xc8d75180, 0xbfd06116, 0x21b4f4b5, 0x56b3c423,
    0xcfba9599, 0xb8bda50f, 0x2802b89e, 0x5f058808, 0xc60cd9b2, 0xb10be924,
    0x2f6f7c87, 0x58684c11, 0xc1611dab, 0xb6662d3d, 0x76dc4190, 0x01db7106,
    0x98d220bc, 0xefd5102a, 0x71b18589, 0x06b6b51f, 0x9fbfe4a5, 0xe8b8d433,
    0x7807c9a2, 0x0f00f934, 0x9609a88e, 0xe10e9818, 0x7f6a0dbb, 0x086d3d2d,
    0x91646c97, 0xe6635c01, 0x6b6b51f4, 0x1c6c6162, 0x856530d8, 0xf262004e,
    0x6c0695ed, 0x1b01a57b, 0x8208f4c1, 0xf50fc457, 0x65b0d9c6, 0x12b7e950,
    0x8bbeb8ea, 0xfcb9887c, 0x62dd1ddf, 0x15da2d49, 0x8cd37cf3, 0xfbd44c65,
    0x4db26158, 0x3ab551ce, 0xa3bc0074, 0xd4bb30e2, 0x4adfa541, 0x3dd895d7,
    0xa4d1c46d, 0xd3d6f4fb, 0x4369e96a, 0x346ed9fc, 0xad678846, 0xda60b8d0,
    0x44042d73, 0x33031de5, 0xaa0a4c5f, 0xdd0d7cc9, 0x5005713c, 0x270241aa,
    0xbe0b1010, 0xc90c2086, 0x5768b525, 0x206f85b3, 0xb966d409, 0xce61e49f,
    0x5edef90e, 0x29d9c998, 0xb0d09822, 0xc7d7a8b4, 0x59b33d17, 0x2eb40d81,
    0xb7bd5c3b, 0xc0ba6cad, 0xedb88320, 0x9abfb3b6, 0x03b6e20c, 0x74b1d29a,
    0xead54739, 0x9dd277af, 0x04db2615, 0x73dc1683, 0xe3630b12, 0x94643b84,
    0x0d6d6a3e, 0x7a6a5aa8, 0xe40ecf0b, 0x9309ff9d, 0x0a00ae27, 0x7d079eb1,
    0xf00f9344, 0x8708a3d2, 0x1e01f268, 0x6906c2fe, 0xf762575d, 0x806567cb,
    0x196c3671, 0x6e6b06e7, 0xfed41b76, 0x89d32be0, 0x10da7a5a, 0x67dd4acc,
    0xf9b9df6f, 0x8ebeeff9, 0x17b7be43, 0x60b08ed5, 0xd6d6a3e8, 0xa1d1937e,
    0x38d8c2c4, 0x4fdff252, 0xd1bb67f1, 0xa6bc5767, 0x3fb506dd, 0x48b2364b,
    0xd80d2bda, 0xaf0a1b4c, 0x36034af6, 0x41047a60, 0xdf60efc3, 0xa867df55,
    0x316e8eef, 0x4669be79, 0xcb61b38c, 0xbc66831a, 0x256fd2a0, 0x5268e236,
    0xcc0c7795, 0xbb0b4703, 0x220216b9, 0x5505262f, 0xc5ba3bbe, 0xb2bd0b28,
    0x2bb45a92, 0x5cb36a04, 0xc2d7ffa7, 0xb5d0cf31, 0x2cd99e8b, 0x5bdeae1d,
    0x9b64c2b0, 0xec63f226, 0x756aa39c, 0x026d930a, 0x9c0906a9, 0xeb0e363f,
    0x72076785, 0x05005713, 0x95bf4a82, 0xe2b87a14, 0x7bb12bae, 0x0cb61b38,
    0x92d28e9b, 0xe5d5be0d, 0x7cdcefb7, 0x0bdbdf21, 0x86d3d2d4, 0xf1d4e242,
    0x68ddb3f8, 0x1fda836e, 0x81be16cd, 0xf6b9265b, 0x6fb077e1, 0x18b74777,
    0x88085ae6, 0xff0f6a70, 0x66063bca, 0x11010b5c, 0x8f659eff, 0xf862ae69,
    0x616bffd3, 0x166ccf45, 0xa00ae278, 0xd70dd2ee, 0x4e048354, 0x3903b3c2,
    0xa7672661, 0xd06016f7, 0x4969474d, 0x3e6e77db, 0xaed16a4a, 0xd9d65adc,
    0x40df0b66, 0x37d83bf0, 0xa9bcae53, 0xdebb9ec5, 0x47b2cf7f, 0x30b5ffe9,
    0xbdbdf21c, 0xcabac28a, 0x53b39330, 0x24b4a3a6, 0xbad03605, 0xcdd70693,
    0x54de5729, 0x23d967bf, 0xb3667a2e, 0xc4614ab8, 0x5d681b02, 0x2a6f2b94,
    0xb40bbe37, 0xc30c8ea1, 0x5a05df1b, 0x2d02ef8d,
};

// unstuff_frame_into(src, n, dst): if src[0:n] is exactly one frame (0x7E, a body with
// valid byte stuffing and no 0x7E, 0x7E) whose unstuffed body fits dst, is at least
// msg_id + seq + CRC long and has a good CRC-32: the body into dst, returns its length;
// otherwise -1 and dst's contents are unspecified (framing.unstuff_frame_into)
static mp_obj_t pk_unstuff_frame_into(mp_obj_t src_in, mp_obj_t n_in, mp_obj_t dst_in) {
    mp_buffer_info_t src, dst;
    mp_get_buffer_raise(src_in, &src, MP_BUFFER_READ);
    mp_get_buffer_raise(dst_in, &dst, MP_BUFFER_WRITE);
    mp_int_t n = mp_obj_get_int(n_in);
    if (n < 0 || (size_t)n > src.len) {
        mp_raise_msg_varg(&mp_type_ValueError, MP_ERROR_TEXT("n %d: src holds %d bytes"),
            (int)n, (int)src.len);
    }
    const uint8_t *s = src.buf;
    uint8_t *d = dst.buf;
    if (n < FRAME_OVERHEAD + 2 || s[0] != FRAME_FLAG || s[n - 1] != FRAME_FLAG) {
        return MP_OBJ_NEW_SMALL_INT(-1);
    }
    size_t m = 0;
    uint32_t crc = 0xffffffff;
    for (mp_int_t i = 1; i < n - 1; i++) {
        uint8_t c = s[i];
        if (c == FRAME_FLAG) {
            return MP_OBJ_NEW_SMALL_INT(-1);
        }
        if (c == FRAME_ESCAPE) {
            i++;
            if (i >= n - 1 || (s[i] != 0x5E && s[i] != 0x5D)) {
                return MP_OBJ_NEW_SMALL_INT(-1);
            }
            c = s[i] ^ 0x20;
        }
        if (m >= dst.len) {
            return MP_OBJ_NEW_SMALL_INT(-1);
        }
        d[m++] = c;
        crc = crc32_byte[(crc ^ c) & 0xff] ^ (crc >> 8);
    }
    if (m < FRAME_OVERHEAD || (crc ^ 0xffffffff) != FRAME_CRC_RESIDUE) {
        return MP_OBJ_NEW_SMALL_INT(-1);
    }
    return MP_OBJ_NEW_SMALL_INT(m);
}
static MP_DEFINE_CONST_FUN_OBJ_3(pk_unstuff_frame_into_obj, pk_unstuff_frame_into);

#define COMMAND_VALUES_MAX 64

// unpack_f32le_into(buf, offset, dst, n): the n little-endian float32 at buf[offset:] into
// dst[0:n] (as struct "<f" reads them); returns the index of the first NaN/inf, or -1
// (command_decoding.unpack_f32le_into)
static mp_obj_t pk_unpack_f32le_into(size_t n_args, const mp_obj_t *args) {
    mp_buffer_info_t buf;
    mp_get_buffer_raise(args[0], &buf, MP_BUFFER_READ);
    mp_int_t offset = mp_obj_get_int(args[1]);
    mp_int_t n = mp_obj_get_int(args[3]);
    if (n < 0 || n > COMMAND_VALUES_MAX) {
        mp_raise_msg_varg(&mp_type_ValueError, MP_ERROR_TEXT("n %d not in 0..%d"), (int)n,
            COMMAND_VALUES_MAX);
    }
    if (offset < 0 || (size_t)offset + 4 * (size_t)n > buf.len) {
        mp_raise_msg_varg(&mp_type_ValueError,
            MP_ERROR_TEXT("offset %d: %d float32 do not fit in %d bytes"), (int)offset, (int)n,
            (int)buf.len);
    }
    dest_t out;
    dest(args[2], (size_t)n, &out, "dst");
    double local[COMMAND_VALUES_MAX];
    double *v = out.d != NULL ? out.d : local;     // (an array('d'): written in place)
    const uint8_t *p = (const uint8_t *)buf.buf + offset;
    mp_int_t first = -1;
    for (mp_int_t i = 0; i < n; i++) {
        union {
            float f;
            uint32_t u;
        } bits;
        bits.u = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16)
            | ((uint32_t)p[3] << 24);
        p += 4;
        v[i] = (double)bits.f;
        if (first < 0 && (bits.u & 0x7F800000u) == 0x7F800000u) {
            first = i;
        }
    }
    if (v == local) {
        store(&out, (size_t)n, v);
    }
    return MP_OBJ_NEW_SMALL_INT(first);
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_unpack_f32le_into_obj, 4, 4, pk_unpack_f32le_into);

// n floats of sequence o: a pointer into an array('d') (no copy), else loaded into buf
static const double *doubles(mp_obj_t o, size_t n, double *buf, const char *name) {
    if (!mp_obj_is_type(o, &mp_type_list) && !mp_obj_is_type(o, &mp_type_tuple)) {
        mp_buffer_info_t info;
        if (mp_get_buffer(o, &info, MP_BUFFER_READ) && info.typecode == 'd'
            && info.len >= n * sizeof(double)) {
            return info.buf;
        }
    }
    load(o, n, buf, name);
    return buf;
}

// first_outside(x, lo, hi, n): the index of the first i < n whose x[i] is not within
// [lo[i], hi[i]] (NaN is outside), or -1 (command_decoding.first_outside)
static mp_obj_t pk_first_outside(size_t n_args, const mp_obj_t *args) {
    mp_int_t n = mp_obj_get_int(args[3]);
    if (n < 0 || n > COMMAND_VALUES_MAX) {
        mp_raise_msg_varg(&mp_type_ValueError, MP_ERROR_TEXT("n %d not in 0..%d"), (int)n,
            COMMAND_VALUES_MAX);
    }
    double xb[COMMAND_VALUES_MAX], lob[COMMAND_VALUES_MAX], hib[COMMAND_VALUES_MAX];
    const double *x = doubles(args[0], (size_t)n, xb, "x");
    const double *lo = doubles(args[1], (size_t)n, lob, "lo");
    const double *hi = doubles(args[2], (size_t)n, hib, "hi");
    for (mp_int_t i = 0; i < n; i++) {
        if (!(lo[i] <= x[i] && x[i] <= hi[i])) {
            return MP_OBJ_NEW_SMALL_INT(i);
        }
    }
    return MP_OBJ_NEW_SMALL_INT(-1);
}
static MP_DEFINE_CONST_FUN_OBJ_VAR_BETWEEN(pk_first_outside_obj, 4, 4, pk_first_outside);

// ---- host stream -------------------------------------------------------------------

// stdin_read_into(buf, max_n): the bytes stdin has now into buf[0:n], at most max_n (and
// len(buf)), without waiting; returns n (stdin_read.stdin_read_into). The same two calls
// per byte as sys.stdin's poll and buffer.readinto make (the port's HAL: on mimxrt the
// USB CDC ring buffer, which the receive callback fills after taking out the interrupt
// character; on the qemu board its UART), without the interpreter in between.
static mp_obj_t pk_stdin_read_into(mp_obj_t buf_in, mp_obj_t max_n_in) {
    mp_buffer_info_t info;
    mp_get_buffer_raise(buf_in, &info, MP_BUFFER_WRITE);
    mp_int_t cap = mp_obj_get_int(max_n_in);
    if (cap > (mp_int_t)info.len) {
        cap = (mp_int_t)info.len;
    }
    byte *out = info.buf;
    mp_int_t n = 0;
    while (n < cap && (mp_hal_stdio_poll(MP_STREAM_POLL_RD) & MP_STREAM_POLL_RD)) {
        out[n++] = (byte)mp_hal_stdin_rx_chr();
    }
    return MP_OBJ_NEW_SMALL_INT(n);
}
static MP_DEFINE_CONST_FUN_OBJ_2(pk_stdin_read_into_obj, pk_stdin_read_into);

// ---- the module --------------------------------------------------------------------

static const mp_rom_map_elem_t pk_globals_table[] = {
    { MP_ROM_QSTR(MP_QSTR___name__), MP_ROM_QSTR(MP_QSTR_pupper_kernels) },
    { MP_ROM_QSTR(MP_QSTR_damping), MP_ROM_PTR(&pk_damping_obj) },
    { MP_ROM_QSTR(MP_QSTR_torque), MP_ROM_PTR(&pk_torque_obj) },
    { MP_ROM_QSTR(MP_QSTR_joint_pd), MP_ROM_PTR(&pk_joint_pd_obj) },
    { MP_ROM_QSTR(MP_QSTR_cartesian_prepare), MP_ROM_PTR(&pk_cartesian_prepare_obj) },
    { MP_ROM_QSTR(MP_QSTR_cartesian_impedance), MP_ROM_PTR(&pk_cartesian_impedance_obj) },
    { MP_ROM_QSTR(MP_QSTR_limit_positions), MP_ROM_PTR(&pk_limit_positions_obj) },
    { MP_ROM_QSTR(MP_QSTR_all_currents), MP_ROM_PTR(&pk_all_currents_obj) },
    { MP_ROM_QSTR(MP_QSTR_command_frames_into), MP_ROM_PTR(&pk_command_frames_into_obj) },
    { MP_ROM_QSTR(MP_QSTR_attitude_update), MP_ROM_PTR(&pk_attitude_update_obj) },
    { MP_ROM_QSTR(MP_QSTR_joint_state), MP_ROM_PTR(&pk_joint_state_obj) },
    { MP_ROM_QSTR(MP_QSTR_decode_feedback), MP_ROM_PTR(&pk_decode_feedback_obj) },
    { MP_ROM_QSTR(MP_QSTR_outside_band), MP_ROM_PTR(&pk_outside_band_obj) },
    { MP_ROM_QSTR(MP_QSTR_thermal_update), MP_ROM_PTR(&pk_thermal_update_obj) },
    { MP_ROM_QSTR(MP_QSTR_unstuff_frame_into), MP_ROM_PTR(&pk_unstuff_frame_into_obj) },
    { MP_ROM_QSTR(MP_QSTR_unpack_f32le_into), MP_ROM_PTR(&pk_unpack_f32le_into_obj) },
    { MP_ROM_QSTR(MP_QSTR_first_outside), MP_ROM_PTR(&pk_first_outside_obj) },
    { MP_ROM_QSTR(MP_QSTR_stdin_read_into), MP_ROM_PTR(&pk_stdin_read_into_obj) },
    { MP_ROM_QSTR(MP_QSTR_pack_fields_into), MP_ROM_PTR(&pk_pack_fields_into_obj) },
    { MP_ROM_QSTR(MP_QSTR_frame_into), MP_ROM_PTR(&pk_frame_into_obj) },
};
static MP_DEFINE_CONST_DICT(pk_globals, pk_globals_table);

const mp_obj_module_t pupper_kernels_module = {
    .base = { &mp_type_module },
    .globals = (mp_obj_dict_t *)&pk_globals,
};

MP_REGISTER_MODULE(MP_QSTR_pupper_kernels, pupper_kernels_module);
