/* The emulator's per-millisecond kernels in C (see sim_hil/kernels.py).
 *
 * Plain data in and out: numbers, (can_id, data) frames and flat float64 / int64 buffers;
 * never a Python object's attributes. Each kernel equals its Python reference bit for bit:
 * the same floating-point operations in the same order (built with -ffp-contract=off, no
 * -ffast-math), libm floor/fmod/exp, Python's round() as nearbyint (half to even), Python's
 * int % and float // as floored operations, and the errors Python would raise.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#ifndef KERNELS_SOURCE_SHA256
#define KERNELS_SOURCE_SHA256 ""
#endif
#define COUNTS_PER_TURN 8192.0
#define MAX_FRAMES 64            /* frames per bus and millisecond the kernel takes */
#define COMMAND_ID_LOW 0x200
#define COMMAND_ID_HIGH 0x1FF

static double COUNTS_PER_OUTPUT_RAD, RPM_PER_OUTPUT_RAD_S, WINDUP_COUNTS_PER_A;

/* ---- buffers ------------------------------------------------------------------------ */
/* A C-contiguous buffer of at least n items of kind 'd' (float64), 'q' (int64) or 'b'
 * (one byte each); 0, or -1 with TypeError/ValueError naming the argument. */
static int get_buffer(PyObject *obj, Py_buffer *view, char kind, Py_ssize_t n, int writable,
                      const char *name)
{
    int flags = PyBUF_FORMAT | PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    const char *f = view->format ? view->format : "B";
    f += (*f == '<' || *f == '=' || *f == '@');
    int ok = kind == 'b' ? view->itemsize == 1
                         : view->itemsize == 8 && (strcmp(f, kind == 'd' ? "d" : "q") == 0
                                                   || (kind == 'q' && strcmp(f, "l") == 0));
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s: need a buffer of %s, got format %s", name,
                     kind == 'd' ? "float64" : (kind == 'q' ? "int64" : "bytes"), f);
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len / view->itemsize < n) {
        PyErr_Format(PyExc_ValueError, "%s: need at least %zd values, got %zd", name, n,
                     view->len / view->itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static void release(Py_buffer *views, int n)
{
    while (n-- > 0)
        PyBuffer_Release(&views[n]);
}

/* ---- frame_bits: CRC-15 and bit stuffing, table driven (byte at a time) -------------- */
static uint8_t STUFF8[8 * 256];   /* (stuff count << 3) | new state, 8 bits from a state */
static uint8_t STUFF7[8 * 128];   /* the same for 7 bits (the CRC's top 7 bits) */
static uint16_t CRC8[256];        /* CRC-15 register after 8 more bits */
static uint32_t HEADER[2048 * 9]; /* per (ID, DLC): crc | stuff count << 16 | state << 24 */

static void stuff_step(int state, int value, int nbits, int *count_out, int *state_out)
{
    int last = (state >> 2) & 1, run = (state & 3) + 1, count = 0;
    for (int k = nbits - 1; k >= 0; k--) {
        int b = (value >> k) & 1;
        run = b == last ? run + 1 : 1;
        last = b;
        if (run == 5) {            /* a stuff bit: the complement, starting a new run */
            count++;
            last = 1 - b;
            run = 1;
        }
    }
    *count_out = count;
    *state_out = 4 * last + run - 1;
}

static int crc15_step(int crc, int value, int nbits)
{
    for (int k = nbits - 1; k >= 0; k--) {
        int nxt = ((value >> k) & 1) ^ ((crc >> 14) & 1);
        crc = (crc << 1) & 0x7FFF;
        if (nxt)
            crc ^= 0x4599;
    }
    return crc;
}

static void build_tables(void)
{
    int c, ns;
    for (int s = 0; s < 8; s++) {
        for (int v = 0; v < 256; v++) {
            stuff_step(s, v, 8, &c, &ns);
            STUFF8[(s << 8) | v] = (uint8_t)((c << 3) | ns);
        }
        for (int v = 0; v < 128; v++) {
            stuff_step(s, v, 7, &c, &ns);
            STUFF7[(s << 7) | v] = (uint8_t)((c << 3) | ns);
        }
    }
    for (int t = 0; t < 256; t++)
        CRC8[t] = (uint16_t)crc15_step(t << 7, 0, 8);
    for (int id = 0; id < 2048; id++) {
        for (int dlc = 0; dlc <= 8; dlc++) {
            int bits = (id << 7) | dlc;            /* SOF, ID, RTR, IDE, r0, DLC */
            stuff_step(4, bits, 19, &c, &ns);      /* "after a 1": the SOF starts a run */
            HEADER[id * 9 + dlc] = (uint32_t)crc15_step(0, bits, 19) | ((uint32_t)c << 16)
                                   | ((uint32_t)ns << 24);
        }
    }
}

static long frame_bits_raw(long can_id, const unsigned char *data, Py_ssize_t len)
{
    uint32_t h = HEADER[can_id * 9 + len];
    int crc = (int)(h & 0x7FFF), count = (int)((h >> 16) & 0xFF), s = (int)(h >> 24);
    for (Py_ssize_t i = 0; i < len; i++) {
        int b = data[i];
        crc = ((crc << 8) & 0x7FFF) ^ CRC8[((crc >> 7) ^ b) & 0xFF];
        int v = STUFF8[(s << 8) | b];
        count += v >> 3;
        s = v & 7;
    }
    int v = STUFF7[(s << 7) | (crc >> 8)];
    count += v >> 3;
    v = STUFF8[((v & 7) << 8) | (crc & 0xFF)];
    count += v >> 3;
    return 19 + 8 * (long)len + 15 + count + 13;
}

static PyObject *py_frame_bits(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "frame_bits(can_id, data) takes 2 arguments");
        return NULL;
    }
    long can_id = PyLong_Check(args[0]) ? PyLong_AsLong(args[0]) : -1;
    if (can_id == -1 && PyErr_Occurred())
        return NULL;
    if (!PyLong_Check(args[0]) || can_id < 0 || can_id > 0x7FF) {
        PyErr_SetString(PyExc_ValueError, "frame_bits: can_id must be 0..0x7FF");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0)
        return NULL;
    long nb = view.len <= 8 ? frame_bits_raw(can_id, view.buf, view.len) : -1;
    if (nb < 0)
        PyErr_Format(PyExc_ValueError, "frame_bits: data must be at most 8 bytes, got %zd",
                     view.len);
    PyBuffer_Release(&view);
    return nb < 0 ? NULL : PyLong_FromLong(nb);
}

/* ---- bank_advance: the M2006 current loops (see kernels.bank_advance) --------------- */
enum { P_H, P_TAU, P_E, P_G, P_KT, P_GEAR, P_FC, P_FL, P_STICK, P_STICTION, P_R, P_KEMF,
       P_WFREE, P_VLIM, P_INVR, P_ILIM, N_PARAMS };

static void bank_loop(const double *P, double *state, double *out, const char *enabled,
                      const double *signs, const double *speeds, Py_ssize_t n)
{
    double *u0s = state, *i0s = state + n, *tds = state + 2 * n, *u1s = state + 3 * n;
    double *seg_end = state + 4 * n, *seg_mean = state + 5 * n;
    const double h = P[P_H], tau = P[P_TAU], E = P[P_E], G = P[P_G];
    for (Py_ssize_t k = 0; k < n; k++) {
        double sgn = signs[k], w = sgn * speeds[k], u0 = u0s[k], d0 = i0s[k] - u0;
        double i_end, mean;
        if (!isnan(seg_end[k])) {
            i_end = seg_end[k];
            mean = seg_mean[k];
            seg_end[k] = seg_mean[k] = NAN;
        } else if (isnan(u1s[k])) {
            i_end = u0 + d0 * E;
            mean = u0 + d0 * G;
        } else {
            double td = tds[k], u1 = u1s[k];
            double r = exp((td - h) * (1.0 / tau));
            double dd = u0 - u1;
            i_end = u1 + dd * r + d0 * E;
            mean = u1 + d0 * G + dd * (td + tau - tau * r) * (1.0 / h);
            u0s[k] = u1;
            u1s[k] = NAN;
            tds[k] = 0.0;
        }
        double emf = w * P[P_KEMF];
        if (w > P[P_WFREE] || w < -P[P_WFREE]) {   /* Python's min(a, b): a unless b < a */
            double hi = (P[P_VLIM] - emf) * P[P_INVR], lo = (-P[P_VLIM] - emf) * P[P_INVR];
            hi = P[P_ILIM] < hi ? P[P_ILIM] : hi;
            lo = -P[P_ILIM] > lo ? -P[P_ILIM] : lo;
            i_end = i_end > hi ? hi : (i_end < lo ? lo : i_end);
            mean = mean > hi ? hi : (mean < lo ? lo : mean);
        }
        if (!enabled[k])
            i_end = mean = 0.0;
        i0s[k] = i_end;
        double tau_m = P[P_KT] * mean;
        double t_out = P[P_GEAR] * tau_m;
        double level = P[P_FC] + P[P_FL] * (tau_m >= 0.0 ? tau_m : -tau_m);
        if (-P[P_STICK] < w && w < P[P_STICK])
            level *= P[P_STICTION];
        out[k] = mean;
        out[n + k] = t_out;
        out[2 * n + k] = level;
        out[3 * n + k] = mean * (P[P_R] * mean + emf);
        out[4 * n + k] = sgn * t_out;
    }
}

static PyObject *py_bank_advance(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError,
                        "bank_advance(params, state, outputs, enabled, signs, speeds) takes 6 "
                        "arguments");
        return NULL;
    }
    Py_buffer v[6];
    Py_ssize_t n = PyObject_Size(args[3]);
    if (n < 0)
        return NULL;
    static const char kinds[7] = "dddbdd";
    static const char *names[6] = {"bank_advance params", "bank_advance state",
        "bank_advance outputs", "bank_advance enabled", "bank_advance signs",
        "bank_advance speeds"};
    Py_ssize_t sizes[6] = {N_PARAMS, 6 * n, 5 * n, n, n, n};
    for (int i = 0; i < 6; i++) {
        if (get_buffer(args[i], &v[i], kinds[i], sizes[i], i == 1 || i == 2, names[i]) < 0) {
            release(v, i);
            return NULL;
        }
    }
    bank_loop((const double *)v[0].buf, (double *)v[1].buf, (double *)v[2].buf,
              (const char *)v[3].buf, (const double *)v[4].buf, (const double *)v[5].buf, n);
    release(v, 6);
    Py_RETURN_NONE;
}

/* ---- the C610 feedback -------------------------------------------------------------- */
/* Python's error for round()/floor() of a NaN or an infinity. */
static int check_finite(double x)
{
    if (isnan(x))
        PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
    else if (isinf(x))
        PyErr_SetString(PyExc_OverflowError, "cannot convert float infinity to integer");
    return isfinite(x) ? 0 : -1;
}

static double saturate16(double r)
{
    return r > 32767.0 ? 32767.0 : (r < -32768.0 ? -32768.0 : r);
}

/* The rotor encoder count a C610 reports for joint angle q (physical convention):
 * floor(sign * (q + mount) * counts per output rad) mod 8192 (VirtualC610.feedback). */
static int encoder_count(double sign, double mount, double q, double current_a, long *count)
{
    /* the rotor: the output angle plus the gearbox wind-up under the motor's torque */
    double x = sign * (q + mount) * COUNTS_PER_OUTPUT_RAD + current_a * WINDUP_COUNTS_PER_A;
    if (check_finite(x) < 0)
        return -1;
    double r = fmod(floor(x), COUNTS_PER_TURN);   /* exact for every finite double */
    if (r < 0.0)
        r += COUNTS_PER_TURN;
    *count = (long)r;
    return 0;
}

/* Rotor speed (rpm) and current (mA), rounded half to even and saturated to int16. */
static int speed_and_current(double sign, double dq, double current_a, long *rpm, long *ma)
{
    double y = sign * dq * RPM_PER_OUTPUT_RAD_S;
    if (check_finite(y) < 0)
        return -1;
    *rpm = (long)saturate16(nearbyint(y));
    double z = current_a * 1000.0;
    if (check_finite(z) < 0)
        return -1;
    *ma = (long)saturate16(nearbyint(z));
    return 0;
}

/* ---- bus_millisecond: one idle bus's millisecond (see kernels.bus_millisecond) -------- */
/* clock: the CanBusTiming's state (sim_hil.canbus.CLOCK_FIELDS) */
enum { C_US_PER_BIT, C_WINDOW_US, C_DROP_RATE, C_FREE_US, C_WINDOW_START, C_T_US, C_BUSY_US,
       C_PEAK_LOAD, C_LAST_LOAD, C_FRAMES, C_BITS, C_LATE, C_DROPPED, C_OVERWRITTEN, N_CLOCK };

typedef struct {
    long id, bits;
    const unsigned char *data;
    Py_ssize_t len;
} Frame;

/* Python's float floor division (float.__floordiv__). */
static double floordiv(double vx, double wx)
{
    double mod = fmod(vx, wx), div = (vx - mod) / wx;
    div -= (mod && ((wx < 0) != (mod < 0))) ? 1.0 : 0.0;
    double fl = floor(div);
    return !div ? copysign(0.0, vx / wx) : (div - fl > 0.5 ? fl + 1.0 : fl);
}

/* The firmware's frames [(can_id, data)] into cmd[]; 1, or 0 when the kernel does not apply
 * (not such tuples, too many, an ID at or above the first feedback ID). */
static int read_sent(PyObject *sent, Frame *cmd, Py_ssize_t *n_cmd, long fb_min)
{
    PyObject *seq = PySequence_Fast(sent, "bus_millisecond: sent must be a sequence");
    if (seq == NULL)
        return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    int ok = n <= MAX_FRAMES;
    for (Py_ssize_t i = 0; ok && i < n; i++) {
        PyObject *f = PySequence_Fast_GET_ITEM(seq, i);
        ok = PyTuple_CheckExact(f) && PyTuple_GET_SIZE(f) == 2
             && PyLong_CheckExact(PyTuple_GET_ITEM(f, 0))
             && PyBytes_CheckExact(PyTuple_GET_ITEM(f, 1));
        if (!ok)
            break;
        long id = PyLong_AsLong(PyTuple_GET_ITEM(f, 0));
        Py_ssize_t len = PyBytes_GET_SIZE(PyTuple_GET_ITEM(f, 1));
        ok = id >= 0 && id < fb_min && id <= 0x7FF && len <= 8;
        if (ok) {
            const unsigned char *d = (const unsigned char *)PyBytes_AS_STRING(
                PyTuple_GET_ITEM(f, 1));
            cmd[i] = (Frame){id, frame_bits_raw(id, d, len), d, len};
        }
    }
    PyErr_Clear();             /* (an ID too large for a long: not ok) */
    Py_DECREF(seq);            /* the frames stay alive in ``sent`` */
    *n_cmd = n;
    return ok;
}

/* Arbitration order of the commands: by ID, then queue position (a stable insertion sort). */
static void sort_commands(Frame *cmd, Py_ssize_t n)
{
    for (Py_ssize_t i = 1; i < n; i++) {
        Frame f = cmd[i];
        Py_ssize_t j = i;
        while (j > 0 && cmd[j - 1].id > f.id) {
            cmd[j] = cmd[j - 1];
            j--;
        }
        cmd[j] = f;
    }
}

typedef struct {
    const long *layout;          /* n_ctl, then per controller: k, feedback ID, command ID, slot */
    const double *motors;        /* dt_s, max mA, then per motor: sign, mount */
    const double *q, *dq;
    long *registers;             /* per motor: set-point mA, commands, last count */
    double *bank;                /* M2006Bank.state */
    Py_ssize_t n_motors;
} Bus;

/* 1 when every command may go to its controllers (no second set-point this step for any
 * motor, which the bank integrates by segments: the Python path), else 0. */
static int commands_fit(const Bus *bus, const Frame *cmd, Py_ssize_t n_cmd)
{
    const long n_ctl = bus->layout[0];
    const double *u1s = bus->bank + 3 * bus->n_motors;
    char seen[MAX_FRAMES] = {0};
    for (Py_ssize_t i = 0; i < n_cmd; i++) {
        if (cmd[i].len != 8 || (cmd[i].id != COMMAND_ID_LOW && cmd[i].id != COMMAND_ID_HIGH))
            continue;
        for (long c = 0; c < n_ctl; c++) {
            const long *e = bus->layout + 1 + 4 * c;
            if (e[2] != cmd[i].id)
                continue;
            if (seen[c] || !isnan(u1s[e[0]]))
                return 0;
            seen[c] = 1;
        }
    }
    return 1;
}

/* A command frame reaching its controllers at_s into the step (VirtualC610.apply_setpoint_ma
 * and M2006Bank.set_command); 1 if nobody here takes it (unknown ID or length), else 0. */
static int deliver_command(const Bus *bus, const Frame *f, double at_s)
{
    if (f->len != 8 || (f->id != COMMAND_ID_LOW && f->id != COMMAND_ID_HIGH))
        return 1;
    const double dt_s = bus->motors[0], max_ma = bus->motors[1];
    const Py_ssize_t n = bus->n_motors;
    at_s = at_s < 0.0 ? 0.0 : (at_s > dt_s ? dt_s : at_s);
    for (long c = 0; c < bus->layout[0]; c++) {
        const long *e = bus->layout + 1 + 4 * c;
        if (e[2] != f->id)
            continue;
        long k = e[0], o = 2 * e[3];
        long ma = (long)(int16_t)((f->data[o] << 8) | f->data[o + 1]);
        ma = ma > (long)max_ma ? (long)max_ma : (ma < -(long)max_ma ? -(long)max_ma : ma);
        bus->registers[3 * k] = ma;
        bus->registers[3 * k + 1] += 1;
        bus->bank[2 * n + k] = at_s;
        bus->bank[3 * n + k] = (double)ma * 1e-3;
    }
    return 0;
}

/* The feedback frames of the bus's controllers into fb[] (data in fb_data), their counts
 * into counts[]; -1 with Python's error for a non-finite state. */
static int feedback_frames(const Bus *bus, Frame *fb, unsigned char (*fb_data)[8], long *counts)
{
    const double *current = bus->bank + bus->n_motors;
    for (long c = 0; c < bus->layout[0]; c++) {
        const long *e = bus->layout + 1 + 4 * c;
        long k = e[0], count, rpm, ma;
        double sign = bus->motors[2 + 2 * k], mount = bus->motors[3 + 2 * k];
        if (encoder_count(sign, mount, bus->q[k], current[k], &count) < 0
            || speed_and_current(sign, bus->dq[k], current[k], &rpm, &ma) < 0)
            return -1;
        unsigned char *d = fb_data[c];     /* ">HhhH": count, rpm, mA, 0 */
        const long words[4] = {count, rpm, ma, 0};
        for (int w = 0; w < 4; w++) {
            d[2 * w] = (unsigned char)((words[w] >> 8) & 0xFF);
            d[2 * w + 1] = (unsigned char)(words[w] & 0xFF);
        }
        counts[c] = count;
        fb[c] = (Frame){e[1], frame_bits_raw(e[1], d, 8), d, 8};
    }
    return 0;
}

/* The frames of [t0, t1) on the wire in order (commands, then feedback): the bus state and
 * statistics as CanBusTiming.run_until leaves them; the commands delivered; the feedback
 * appended to to_fw. -1 on a Python error. */
static int transmit(const Bus *bus, double *clock, double t0, double t1, const Frame *cmd,
                    Py_ssize_t n_cmd, const Frame *fb, long n_fb, PyObject *to_fw,
                    long *unknown)
{
    const double upb = clock[C_US_PER_BIT], ws = clock[C_WINDOW_START];
    const double window = clock[C_WINDOW_US];
    const double late_after = floordiv(t0, window) * window + window;
    double t = t0, busy = 0.0;
    long n_bits = 0, n_late = 0;
    for (Py_ssize_t i = 0; i < n_cmd + n_fb; i++) {
        const Frame *f = i < n_cmd ? &cmd[i] : &fb[i - n_cmd];
        double done = t + (double)f->bits * upb;
        n_bits += f->bits;
        busy += done - (t > ws ? t : ws);
        t = done;
        if (done > late_after)
            n_late++;
        if (i < n_cmd) {
            *unknown += deliver_command(bus, f, (done - t0) * 1e-6);
            continue;
        }
        PyObject *fr = Py_BuildValue("(ly#)", f->id, (const char *)f->data, f->len);
        if (fr == NULL)
            return -1;
        int err = PyList_Append(to_fw, fr);
        Py_DECREF(fr);
        if (err < 0)
            return -1;
    }
    if (n_cmd + n_fb > 0) {
        clock[C_FREE_US] = t;
        clock[C_FRAMES] += (double)(n_cmd + n_fb);
        clock[C_BITS] += (double)n_bits;
        clock[C_BUSY_US] += (double)n_bits * upb;
        clock[C_LATE] += (double)n_late;
    }
    double span = t1 - ws;       /* CanBusTiming._close_window */
    if (span > 0.0) {
        clock[C_LAST_LOAD] = busy / span;
        if (clock[C_LAST_LOAD] > clock[C_PEAK_LOAD])
            clock[C_PEAK_LOAD] = clock[C_LAST_LOAD];
    }
    clock[C_WINDOW_START] = clock[C_T_US] = t1;
    return 0;
}

/* The kernel on checked buffers: NULL with an error, Py_None when it does not apply (nothing
 * changed), else (to_fw, unknown). */
static PyObject *bus_run(const Bus *bus, double *clock, double t0, double t1, PyObject *sent)
{
    Frame cmd[MAX_FRAMES], fb[MAX_FRAMES];
    unsigned char fb_data[MAX_FRAMES][8];
    long counts[MAX_FRAMES];
    Py_ssize_t n_cmd = 0;
    const long n_ctl = bus->layout[0];
    if (n_ctl > MAX_FRAMES || clock[C_DROP_RATE] > 0.0 || clock[C_FREE_US] > t0)
        Py_RETURN_NONE;
    long fb_min = n_ctl ? bus->layout[2] : 0x800;
    for (long c = 0; c < n_ctl; c++) {
        const long *e = bus->layout + 1 + 4 * c;
        if (e[0] < 0 || e[0] >= bus->n_motors || e[3] < 0 || e[3] > 3
            || e[1] < 0 || e[1] > 0x7FF || (c > 0 && e[1] <= e[-3])) {
            PyErr_SetString(PyExc_ValueError, "bus_millisecond: bad layout");
            return NULL;
        }
    }
    int ok = read_sent(sent, cmd, &n_cmd, fb_min);
    if (ok < 0)
        return NULL;
    if (!ok || !commands_fit(bus, cmd, n_cmd))
        Py_RETURN_NONE;
    sort_commands(cmd, n_cmd);
    if (feedback_frames(bus, fb, fb_data, counts) < 0)
        return NULL;
    double t = t0;               /* as transmit() will advance it */
    for (Py_ssize_t i = 0; i < n_cmd + n_ctl; i++)
        t = t + (double)(i < n_cmd ? cmd[i].bits : fb[i - n_cmd].bits) * clock[C_US_PER_BIT];
    if (t > t1)
        Py_RETURN_NONE;          /* a frame would still be on the wire at t1 */
    PyObject *to_fw = PyList_New(0);
    if (to_fw == NULL)
        return NULL;
    long unknown = 0;
    for (long c = 0; c < n_ctl; c++)
        bus->registers[3 * bus->layout[1 + 4 * c] + 2] = counts[c];
    if (transmit(bus, clock, t0, t1, cmd, n_cmd, fb, n_ctl, to_fw, &unknown) < 0) {
        Py_DECREF(to_fw);
        return NULL;
    }
    return Py_BuildValue("(Nl)", to_fw, unknown);
}

static PyObject *py_bus_millisecond(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "bus_millisecond(t0_us, t1_us, sent, clock, layout, "
                        "motors, q, dq, registers, bank) takes 10 arguments");
        return NULL;
    }
    double t0 = PyFloat_AsDouble(args[0]), t1 = PyFloat_AsDouble(args[1]);
    if ((t0 == -1.0 || t1 == -1.0) && PyErr_Occurred())
        return NULL;
    Py_buffer v[7];
    Py_ssize_t n_motors = (PyObject_Size(args[5]) - 2) / 2;
    if (n_motors < 0) {
        PyErr_SetString(PyExc_ValueError, "bus_millisecond: motors needs 2 + 2n values");
        return NULL;
    }
    static const char kinds[8] = "dqdddqd";
    static const char *names[7] = {"bus_millisecond clock", "bus_millisecond layout",
        "bus_millisecond motors", "bus_millisecond q", "bus_millisecond dq",
        "bus_millisecond registers", "bus_millisecond bank"};
    Py_ssize_t sizes[7] = {N_CLOCK, 1, 2 + 2 * n_motors, n_motors, n_motors, 3 * n_motors,
                           6 * n_motors};
    for (int i = 0; i < 7; i++) {      /* clock, registers and bank are written */
        if (get_buffer(args[3 + i], &v[i], kinds[i], sizes[i], i == 0 || i >= 5, names[i]) < 0)
            return release(v, i), NULL;
    }
    Bus bus = {(const long *)v[1].buf, (const double *)v[2].buf, (const double *)v[3].buf,
               (const double *)v[4].buf, (long *)v[5].buf, (double *)v[6].buf, n_motors};
    PyObject *res = NULL;
    if (v[1].len / 8 < 1 + 4 * bus.layout[0])
        PyErr_SetString(PyExc_ValueError, "bus_millisecond: layout shorter than its count");
    else
        res = bus_run(&bus, (double *)v[0].buf, t0, t1, args[2]);
    release(v, 7);
    return res;
}

/* ---- module ------------------------------------------------------------------------- */
static PyMethodDef methods[] = {
    {"frame_bits", (PyCFunction)(void (*)(void))py_frame_bits, METH_FASTCALL,
     "frame_bits(can_id, data) -> bits on the wire of a standard data frame (0..8 bytes)."},
    {"bank_advance", (PyCFunction)(void (*)(void))py_bank_advance, METH_FASTCALL,
     "bank_advance(params, state, outputs, enabled, signs, speeds): one step of the M2006 "
     "current loops (see sim_hil.kernels.bank_advance)."},
    {"bus_millisecond", (PyCFunction)(void (*)(void))py_bus_millisecond, METH_FASTCALL,
     "bus_millisecond(t0_us, t1_us, sent, clock, layout, motors, q, dq, registers, bank) -> "
     "None or (feedback frames, unknown): one idle bus's millisecond (see sim_hil.kernels)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moduledef = {PyModuleDef_HEAD_INIT, "sim_hil._kernels",
                                       "The emulator's per-millisecond kernels.", -1, methods};

PyMODINIT_FUNC PyInit__kernels(void)
{
    /* The same constants as sim_hil.c610_virtual, computed the same way. */
    const double two_pi = 2.0 * 3.141592653589793;
    COUNTS_PER_OUTPUT_RAD = 36.0 * 8192 / two_pi;
    RPM_PER_OUTPUT_RAD_S = 36.0 * 60.0 / two_pi;
    /* (robot.MOTOR_TORQUE_CONSTANT_NM_PER_A, robot.GEARBOX_STIFFNESS_NM_PER_RAD) */
    WINDUP_COUNTS_PER_A = COUNTS_PER_OUTPUT_RAD * 36.0 * 0.0069 / 2000.0;
    build_tables();
    PyObject *m = PyModule_Create(&moduledef);
    /* kernels.py checks these against sim_hil.c610_virtual before using this module */
    if (m == NULL || PyModule_AddObject(m, "COUNTS_PER_OUTPUT_RAD",
                           PyFloat_FromDouble(COUNTS_PER_OUTPUT_RAD)) < 0
        || PyModule_AddObject(m, "RPM_PER_OUTPUT_RAD_S",
                              PyFloat_FromDouble(RPM_PER_OUTPUT_RAD_S)) < 0
        || PyModule_AddObject(m, "WINDUP_COUNTS_PER_A",
                              PyFloat_FromDouble(WINDUP_COUNTS_PER_A)) < 0
        || PyModule_AddStringConstant(m, "SOURCE_SHA256", KERNELS_SOURCE_SHA256) < 0) {
        Py_XDECREF(m);
        return NULL;
    }
    return m;
}
