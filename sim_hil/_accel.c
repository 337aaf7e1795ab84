/* Compiled kernels of the emulator plant's per-millisecond work (see sim_hil/accel.py).
 *
 * Each function here has a pure-Python reference of the same name and signature in
 * sim_hil/accel.py, and must equal it bit for bit: the same floating-point operations in the
 * same order (built with -ffp-contract=off, no -ffast-math), libm floor/fmod/exp, Python's
 * round() as nearbyint (half to even under the default rounding mode), Python's int % as a
 * floored modulo, and the same exceptions where Python would raise.  Policy (fault paths,
 * the general arbitration path, when to call what) stays in Python.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include <unistd.h>

#ifndef ACCEL_SOURCE_SHA256
#define ACCEL_SOURCE_SHA256 ""
#endif
#define COUNTS_PER_TURN 8192.0
#define MAX_STREAM_CMDS 64

/* ---- CAN frame length: CRC-15 + bit stuffing, table driven (byte at a time) ---------- */
static uint8_t T8[8 * 256];      /* (stuff count << 3) | new state, 8 bits from a state */
static uint8_t T7[8 * 128];      /* the same for 7 bits (the CRC's top 7 bits) */
static uint16_t CRC8[256];       /* CRC-15 register after 8 more bits */
static uint32_t HDR[2048 * 9];   /* header state per (ID, DLC): crc | count << 16 | state << 24 */
static double COUNTS_PER_OUTPUT_RAD, RPM_PER_OUTPUT_RAD_S, WINDUP_COUNTS_PER_A;
static PyObject *str_last_count;

static void stuff_step(int state, int value, int nbits, int *count_out, int *state_out)
{
    int last = (state >> 2) & 1, run = (state & 3) + 1, count = 0;
    for (int k = nbits - 1; k >= 0; k--) {
        int b = (value >> k) & 1;
        if (b == last) {
            run++;
        } else {
            last = b;
            run = 1;
        }
        if (run == 5) {
            count++;
            last = 1 - b;
            run = 1;
        }
    }
    *count_out = count;
    *state_out = 4 * last + run - 1;
}

static void build_tables(void)
{
    int c, ns;
    for (int s = 0; s < 8; s++) {
        for (int v = 0; v < 256; v++) {
            stuff_step(s, v, 8, &c, &ns);
            T8[(s << 8) | v] = (uint8_t)((c << 3) | ns);
        }
        for (int v = 0; v < 128; v++) {
            stuff_step(s, v, 7, &c, &ns);
            T7[(s << 7) | v] = (uint8_t)((c << 3) | ns);
        }
    }
    for (int t = 0; t < 256; t++) {
        int r = t << 7;
        for (int i = 0; i < 8; i++) {
            r = (r & 0x4000) ? ((r << 1) ^ 0x4599) : (r << 1);
            r &= 0x7FFF;
        }
        CRC8[t] = (uint16_t)r;
    }
    for (int id = 0; id < 2048; id++) {
        for (int dlc = 0; dlc <= 8; dlc++) {
            /* SOF (0), the 11 ID bits, RTR, IDE, r0 (0), the 4 DLC bits: 19 bits, first
             * bit highest */
            int hdr = (id << 7) | dlc, crc = 0;
            for (int k = 18; k >= 0; k--) {
                int nxt = ((hdr >> k) & 1) ^ ((crc >> 14) & 1);
                crc = (crc << 1) & 0x7FFF;
                if (nxt)
                    crc ^= 0x4599;
            }
            /* stuffing from "after a 1" (state 4: last 1, run 1): the SOF 0 starts a run */
            stuff_step(4, hdr, 19, &c, &ns);
            HDR[id * 9 + dlc] = (uint32_t)crc | ((uint32_t)c << 16) | ((uint32_t)ns << 24);
        }
    }
}

static long frame_bits_raw(long can_id, const unsigned char *data, Py_ssize_t len)
{
    uint32_t h = HDR[can_id * 9 + len];
    int crc = (int)(h & 0x7FFF), count = (int)((h >> 16) & 0xFF), s = (int)(h >> 24);
    for (Py_ssize_t i = 0; i < len; i++) {
        int b = data[i];
        crc = ((crc << 8) & 0x7FFF) ^ CRC8[((crc >> 7) ^ b) & 0xFF];
        int v = T8[(s << 8) | b];
        count += v >> 3;
        s = v & 7;
    }
    int v = T7[(s << 7) | (crc >> 8)];
    count += v >> 3;
    v = T8[((v & 7) << 8) | (crc & 0xFF)];
    count += v >> 3;
    return 19 + 8 * (long)len + 15 + count + 13;
}

static PyObject *py_frame_bits(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "frame_bits(can_id, data) takes 2 arguments");
        return NULL;
    }
    long can_id = PyLong_AsLong(args[0]);
    if (can_id == -1 && PyErr_Occurred())
        return NULL;
    if (can_id < 0 || can_id > 0x7FF) {
        PyErr_Format(PyExc_ValueError, "frame_bits: can_id must be 0..0x7FF, got %ld", can_id);
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0)
        return NULL;
    if (view.len > 8) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "frame_bits: data must be at most 8 bytes, got %zd",
                     view.len);
        return NULL;
    }
    long nb = frame_bits_raw(can_id, (const unsigned char *)view.buf, view.len);
    PyBuffer_Release(&view);
    return PyLong_FromLong(nb);
}

/* ---- C610 feedback quantisation ------------------------------------------------------ */
/* Python's round(x) for a float: nearbyint (half to even), the same errors. */
static int py_round_check(double x)
{
    if (isnan(x)) {
        PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
        return -1;
    }
    if (isinf(x)) {
        PyErr_SetString(PyExc_OverflowError, "cannot convert float infinity to integer");
        return -1;
    }
    return 0;
}

static double clamp16(double r)
{
    if (r > 32767.0 || r < -32768.0)
        r = r > 0 ? 32767.0 : -32768.0;
    return r;
}

/* count = floor(sign * (q + mount) * C + cur * W) % 8192 (W: gearbox wind-up); rpm = round(sign * dq * R) and mA =
 * round(cur * 1000) saturated to int16. */
static int quantise(double sign, double mount, double q, double dq, double cur, long *count,
                    long *rpm, long *ma)
{
    double x = sign * (q + mount) * COUNTS_PER_OUTPUT_RAD + cur * WINDUP_COUNTS_PER_A;
    if (py_round_check(x) < 0)
        return -1;
    double r = fmod(floor(x), COUNTS_PER_TURN);   /* exact for every finite double */
    if (r < 0.0)
        r += COUNTS_PER_TURN;
    *count = (long)r;
    double y = sign * dq * RPM_PER_OUTPUT_RAD_S;
    if (py_round_check(y) < 0)
        return -1;
    *rpm = (long)clamp16(nearbyint(y));
    double z = cur * 1000.0;
    if (py_round_check(z) < 0)
        return -1;
    *ma = (long)clamp16(nearbyint(z));
    return 0;
}

static inline int as_double(PyObject *o, double *out)
{
    if (PyFloat_CheckExact(o)) {
        *out = PyFloat_AS_DOUBLE(o);
        return 0;
    }
    double v = PyFloat_AsDouble(o);
    if (v == -1.0 && PyErr_Occurred())
        return -1;
    *out = v;
    return 0;
}

/* ---- instance attributes straight in the instance __dict__ (the fused step) ----------
 * The fused step reads and writes a few attributes of plain Python objects (CanBusTiming's
 * counters, the C610s' set-points, the bank, the IMU, the plant's clock) every millisecond.
 * When the object's type has generic attribute access and no data descriptor (property,
 * slot) for any of those names, ``o.name`` is the instance dict's entry, so the step uses
 * the dict directly; otherwise (ft_dict() NULL) PyObject_GetAttr/SetAttr. */
#define FT_MAX 48
typedef struct {
    PyObject *obj[FT_MAX];       /* owned */
    PyObject *dict[FT_MAX];      /* owned, or NULL: no direct access for this object */
    int n;
} FastTab;

/* The fused step's own feedback memo per motor (a cache like the plant's memo list, which it
 * leaves alone: an entry depends on its key only, so either cache gives the same frames). */
typedef struct {
    long long key;     /* -1: empty */
    long nb;
    PyObject *fr;      /* owned (can_id, data), or NULL */
} CMemo;

/* The fused step's command frame lengths per bus: the last frame of up to CMD_MEMO IDs (a
 * standing robot repeats ~90% of its command frames). */
#define CMD_MEMO 4
typedef struct {
    long id;           /* -1: empty */
    Py_ssize_t len;
    long nb;
    unsigned char data[8];
} CmdMemo;

static long cmd_frame_bits(CmdMemo *cm, long id, const unsigned char *data, Py_ssize_t len)
{
    if (cm == NULL)
        return frame_bits_raw(id, data, len);
    int slot = CMD_MEMO - 1;
    for (int i = 0; i < CMD_MEMO; i++) {
        if (cm[i].id == id) {
            if (cm[i].len == len && memcmp(cm[i].data, data, (size_t)len) == 0)
                return cm[i].nb;
            slot = i;
            break;
        }
        if (cm[i].id == -1) {
            slot = i;
            break;
        }
    }
    long nb = frame_bits_raw(id, data, len);
    cm[slot].id = id;
    cm[slot].len = len;
    cm[slot].nb = nb;
    memcpy(cm[slot].data, data, (size_t)len);
    return nb;
}

static PyObject *ft_dict(const FastTab *ft, PyObject *o)
{
    if (ft == NULL)
        return NULL;
    for (int i = 0; i < ft->n; i++)
        if (ft->obj[i] == o)
            return ft->dict[i];
    return NULL;
}

/* Adds o to the table with its dict if every name in names (NULL-terminated) is a plain
 * instance attribute of its type; 0 on success (also when it is not eligible), -1 on error. */
static int ft_add(FastTab *ft, PyObject *o, PyObject *const *names)
{
    for (int i = 0; i < ft->n; i++)
        if (ft->obj[i] == o)
            return 0;
    if (ft->n >= FT_MAX)
        return 0;
    PyTypeObject *tp = Py_TYPE(o);
    PyObject *dict = NULL;
    int ok = tp->tp_getattro == PyObject_GenericGetAttr
             && tp->tp_setattro == PyObject_GenericSetAttr && tp->tp_dictoffset != 0;
    for (int i = 0; ok && names[i] != NULL; i++) {
        PyObject *attr = _PyType_Lookup(tp, names[i]);
        if (attr != NULL && Py_TYPE(attr)->tp_descr_set != NULL)
            ok = 0;
    }
    if (ok) {
        dict = PyObject_GenericGetDict(o, NULL);
        if (dict == NULL)
            return -1;
        if (!PyDict_CheckExact(dict))
            Py_CLEAR(dict);
    }
    Py_INCREF(o);
    ft->obj[ft->n] = o;
    ft->dict[ft->n] = dict;
    ft->n++;
    return 0;
}

static void ft_clear(FastTab *ft)
{
    for (int i = 0; i < ft->n; i++) {
        Py_CLEAR(ft->obj[i]);
        Py_CLEAR(ft->dict[i]);
    }
    ft->n = 0;
}

/* o.name (new reference) */
static PyObject *fa_get(PyObject *dict, PyObject *o, PyObject *name)
{
    if (dict != NULL) {
        PyObject *v = PyDict_GetItemWithError(dict, name);
        if (v != NULL) {
            Py_INCREF(v);
            return v;
        }
        if (PyErr_Occurred())
            return NULL;
    }
    return PyObject_GetAttr(o, name);
}

/* o.name = v */
static int fa_set(PyObject *dict, PyObject *o, PyObject *name, PyObject *v)
{
    if (dict != NULL)
        return PyDict_SetItem(dict, name, v);
    return PyObject_SetAttr(o, name, v);
}

/* o.name = v (steals v) */
static int fa_set_new(PyObject *dict, PyObject *o, PyObject *name, PyObject *v)
{
    if (v == NULL)
        return -1;
    int rc = fa_set(dict, o, name, v);
    Py_DECREF(v);
    return rc;
}

/* Python ints of -INT_CACHE_LIM..INT_CACHE_LIM (set-points in mA, encoder counts), made once
 * and kept: the step stores these without allocating (an int's identity is not part of
 * the state). */
#define INT_CACHE_LIM 10240
static PyObject *int_cache[2 * INT_CACHE_LIM + 1];

static PyObject *cached_long(long v)      /* new reference */
{
    if (v < -INT_CACHE_LIM || v > INT_CACHE_LIM)
        return PyLong_FromLong(v);
    PyObject **slot = &int_cache[v + INT_CACHE_LIM];
    if (*slot == NULL && (*slot = PyLong_FromLong(v)) == NULL)
        return NULL;
    Py_INCREF(*slot);
    return *slot;
}

/* The floats ma * 1e-3 for ma in -INT_CACHE_LIM..INT_CACHE_LIM (a set-point in A), made once
 * and kept, like int_cache. */
static PyObject *amps_cache[2 * INT_CACHE_LIM + 1];

static PyObject *cached_amps(long ma)     /* new reference */
{
    if (ma < -INT_CACHE_LIM || ma > INT_CACHE_LIM)
        return PyFloat_FromDouble((double)ma * 1e-3);
    PyObject **slot = &amps_cache[ma + INT_CACHE_LIM];
    if (*slot == NULL && (*slot = PyFloat_FromDouble((double)ma * 1e-3)) == NULL)
        return NULL;
    Py_INCREF(*slot);
    return *slot;
}

/* o.name = value for a C long, skipped when o.name already is an int of that value */
static int fa_set_long_if_changed(PyObject *dict, PyObject *o, PyObject *name, long value)
{
    if (dict != NULL) {
        PyObject *v = PyDict_GetItemWithError(dict, name);
        if (v != NULL && PyLong_CheckExact(v)) {
            int overflow;
            long old = PyLong_AsLongAndOverflow(v, &overflow);
            if (!overflow && old == value && !(old == -1 && PyErr_Occurred()))
                return 0;
            PyErr_Clear();
        } else if (v == NULL && PyErr_Occurred()) {
            return -1;
        }
    }
    return fa_set_new(dict, o, name, cached_long(value));
}

static int add_attr(PyObject *o, PyObject *name, PyObject *value);

/* o.name += inc for an int attribute (an int plus 0 is the same int: no write) */
static int fa_add_long(PyObject *dict, PyObject *o, PyObject *name, long inc)
{
    if (dict != NULL) {
        PyObject *v = PyDict_GetItemWithError(dict, name);
        if (v != NULL && PyLong_CheckExact(v)) {
            if (inc == 0)
                return 0;
            int overflow;
            long long old = PyLong_AsLongLongAndOverflow(v, &overflow);
            if (!overflow && old < (1LL << 62) && old > -(1LL << 62))
                return fa_set_new(dict, o, name, PyLong_FromLongLong(old + inc));
            PyErr_Clear();
        } else if (v == NULL && PyErr_Occurred()) {
            return -1;
        }
    }
    return add_attr(o, name, PyLong_FromLong(inc));
}

/* o.name += x for a float attribute (the same double addition as Python's) */
static int fa_add_double(PyObject *dict, PyObject *o, PyObject *name, double x)
{
    if (dict != NULL) {
        PyObject *v = PyDict_GetItemWithError(dict, name);
        if (v != NULL && PyFloat_CheckExact(v))
            return fa_set_new(dict, o, name, PyFloat_FromDouble(PyFloat_AS_DOUBLE(v) + x));
        if (v == NULL && PyErr_Occurred())
            return -1;
    }
    return add_attr(o, name, PyFloat_FromDouble(x));
}

/* o.name as a double */
static int fa_get_double(PyObject *dict, PyObject *o, PyObject *name, double *out)
{
    PyObject *v = fa_get(dict, o, name);
    if (v == NULL)
        return -1;
    int rc;
    if (PyFloat_CheckExact(v)) {
        *out = PyFloat_AS_DOUBLE(v);
        rc = 0;
    } else {
        rc = as_double(v, out);
    }
    Py_DECREF(v);
    return rc;
}

/* Python's float floor division a // b (floatobject.c's _float_div_mod), for b != 0 */
static double py_floordiv(double vx, double wx)
{
    double mod = fmod(vx, wx);
    double div = (vx - mod) / wx;
    double floordiv;
    if (mod) {
        if ((wx < 0) != (mod < 0))
            div -= 1.0;
    }
    if (div) {
        floordiv = floor(div);
        if (div - floordiv > 0.5)
            floordiv += 1.0;
    } else {
        floordiv = copysign(0.0, vx / wx);
    }
    return floordiv;
}

static PyObject *py_feedback_values(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    double v[5];
    long count, rpm, ma;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError,
                        "feedback_values(sign, mount_rad, q, dq, current_a) takes 5 arguments");
        return NULL;
    }
    for (int i = 0; i < 5; i++)
        if (as_double(args[i], &v[i]) < 0)
            return NULL;
    if (quantise(v[0], v[1], v[2], v[3], v[4], &count, &rpm, &ma) < 0)
        return NULL;
    return Py_BuildValue("(lll)", count, rpm, ma);
}

/* ---- command frames reaching the C610s (see accel.apply_commands) ---------------------- */
static PyObject *str_setpoint_ma, *str_commands;

/* Returns the number of unknown frames, or -1 with an exception set. */
static long apply_commands_impl(PyObject *commands, PyObject *routes, PyObject *u1s,
                                PyObject *tds, PyObject *extra, PyObject *dt_obj,
                                PyObject *max_ma_obj, const FastTab *ft,
                                PyObject *const *triples, Py_ssize_t n_triples)
{
    double dt;
    long max_ma = PyLong_AsLong(max_ma_obj);
    if (max_ma == -1 && PyErr_Occurred())
        return -1;
    if (as_double(dt_obj, &dt) < 0)
        return -1;
    if (!PyDict_Check(routes) || !PyList_Check(u1s) || !PyList_Check(tds)
        || !PyList_Check(extra)) {
        PyErr_SetString(PyExc_TypeError,
                        "apply_commands: routes must be a dict; u1s, tds, extra lists");
        return -1;
    }
    /* commands: a sequence of (can_id, data, at_s), or (commands NULL) the C array triples
     * of n_triples such triples */
    PyObject *seq = NULL;
    Py_ssize_t n = n_triples;
    PyObject **items = NULL;
    if (commands != NULL) {
        seq = PySequence_Fast(commands, "apply_commands: commands must be a sequence");
        if (seq == NULL)
            return -1;
        n = PySequence_Fast_GET_SIZE(seq);
        items = PySequence_Fast_ITEMS(seq);
    }
    long unknown = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f_id, *f_data, *f_at;
        if (seq != NULL) {
            PyObject *f = items[i];
            if (!PyTuple_Check(f) || PyTuple_GET_SIZE(f) != 3) {
                PyErr_SetString(PyExc_TypeError,
                                "apply_commands: (can_id, data, at_s) expected");
                goto fail;
            }
            f_id = PyTuple_GET_ITEM(f, 0);
            f_data = PyTuple_GET_ITEM(f, 1);
            f_at = PyTuple_GET_ITEM(f, 2);
        } else {
            f_id = triples[3 * i];
            f_data = triples[3 * i + 1];
            f_at = triples[3 * i + 2];
        }
        PyObject *targets = PyDict_GetItemWithError(routes, f_id);
        if (targets == NULL && PyErr_Occurred())
            goto fail;
        Py_ssize_t len = PyObject_Length(f_data);
        if (len < 0)
            goto fail;
        if (targets == NULL || len != 8) {
            unknown++;
            continue;
        }
        Py_buffer view;
        if (PyObject_GetBuffer(f_data, &view, PyBUF_SIMPLE) < 0)
            goto fail;
        const unsigned char *d = (const unsigned char *)view.buf;
        long vals[4];
        for (int j = 0; j < 4; j++) {
            long v = (d[2 * j] << 8) | d[2 * j + 1];
            vals[j] = v >= 0x8000 ? v - 0x10000 : v;
        }
        PyBuffer_Release(&view);
        PyObject *at = f_at;
        double atv;
        if (as_double(at, &atv) < 0)
            goto fail;
        if (atv < 0.0)
            at = PyFloat_FromDouble(0.0);
        else if (atv > dt)
            at = (Py_INCREF(dt_obj), dt_obj);
        else
            Py_INCREF(at);
        if (at == NULL)
            goto fail;
        PyObject *tl = PySequence_Fast(targets, "apply_commands: routes values must be sequences");
        if (tl == NULL) {
            Py_DECREF(at);
            goto fail;
        }
        Py_ssize_t nt = PySequence_Fast_GET_SIZE(tl);
        PyObject **ti = PySequence_Fast_ITEMS(tl);
        for (Py_ssize_t j = 0; j < nt; j++) {
            PyObject *tg = ti[j];
            if (!PyTuple_Check(tg) || PyTuple_GET_SIZE(tg) != 3)
                goto bad_target;
            Py_ssize_t k = PyLong_AsSsize_t(PyTuple_GET_ITEM(tg, 0));
            long slot = PyLong_AsLong(PyTuple_GET_ITEM(tg, 2));
            if (((k == -1 || slot == -1) && PyErr_Occurred()) || slot < 0 || slot > 3
                || k < 0 || k >= PyList_GET_SIZE(u1s) || k >= PyList_GET_SIZE(tds))
                goto bad_target;
            PyObject *c = PyTuple_GET_ITEM(tg, 1);
            long ma = vals[slot];
            if (ma > max_ma)
                ma = max_ma;
            else if (ma < -max_ma)
                ma = -max_ma;
            PyObject *cd = ft_dict(ft, c);
            if (cd != NULL) {
                /* c.setpoint_ma = ma (kept when equal); c.commands += 1 */
                if (fa_set_long_if_changed(cd, c, str_setpoint_ma, ma) < 0
                    || fa_add_long(cd, c, str_commands, 1) < 0)
                    goto target_fail;
            } else {
                PyObject *mao = PyLong_FromLong(ma);
                if (mao == NULL || PyObject_SetAttr(c, str_setpoint_ma, mao) < 0) {
                    Py_XDECREF(mao);
                    goto target_fail;
                }
                Py_DECREF(mao);
                PyObject *cnt = PyObject_GetAttr(c, str_commands);
                if (cnt == NULL)
                    goto target_fail;
                PyObject *one = PyLong_FromLong(1);
                PyObject *cnt1 = one ? PyNumber_InPlaceAdd(cnt, one) : NULL;
                Py_DECREF(cnt);
                Py_XDECREF(one);
                if (cnt1 == NULL || PyObject_SetAttr(c, str_commands, cnt1) < 0) {
                    Py_XDECREF(cnt1);
                    goto target_fail;
                }
                Py_DECREF(cnt1);
            }
            PyObject *amps = cached_amps(ma);
            if (amps == NULL)
                goto target_fail;
            if (PyList_GET_ITEM(u1s, k) == Py_None) {
                Py_INCREF(at);
                PyList_SetItem(tds, k, at);
                PyList_SetItem(u1s, k, amps);
            } else {
                PyObject *e = Py_BuildValue("(nON)", k, at, amps);
                if (e == NULL || PyList_Append(extra, e) < 0) {
                    Py_XDECREF(e);
                    goto target_fail;
                }
                Py_DECREF(e);
            }
            continue;
        bad_target:
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_TypeError, "apply_commands: bad route target");
        target_fail:
            Py_DECREF(tl);
            Py_DECREF(at);
            goto fail;
        }
        Py_DECREF(tl);
        Py_DECREF(at);
    }
    Py_XDECREF(seq);
    return unknown;
fail:
    Py_XDECREF(seq);
    return -1;
}

static PyObject *py_apply_commands(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "apply_commands takes 7 arguments");
        return NULL;
    }
    long unknown = apply_commands_impl(args[0], args[1], args[2], args[3], args[4], args[5],
                                       args[6], NULL, NULL, 0);
    return unknown < 0 ? NULL : PyLong_FromLong(unknown);
}

/* ---- one bus's millisecond, streamed (see accel.bus_stream) --------------------------- */
typedef struct {
    long id;
    long pos;
    long nb;
    PyObject *data;    /* borrowed from the sent list */
} Cmd;

static int list_double(PyObject *list, Py_ssize_t k, double *out)
{
    if (!PyList_Check(list) || k < 0 || k >= PyList_GET_SIZE(list)) {
        PyErr_SetString(PyExc_IndexError, "list index out of range");
        return -1;
    }
    return as_double(PyList_GET_ITEM(list, k), out);
}

/* Per-motor values read by index: a Python list (the kernels' Python signature) or a C
 * array (the fused step, straight from MuJoCo's buffers); the same IndexError/TypeError
 * where the list would raise. */
typedef struct {
    PyObject *list;
    const double *arr;
    Py_ssize_t n;
} Vec;

static int vec_get(const Vec *v, Py_ssize_t k, double *out)
{
    if (v->arr == NULL)
        return list_double(v->list, k, out);
    if (k < 0 || k >= v->n) {
        PyErr_SetString(PyExc_IndexError, "list index out of range");
        return -1;
    }
    *out = v->arr[k];
    return 0;
}

static PyObject *make_frame_tuple(long key_id, long pos, PyObject *id_obj, PyObject *data,
                                  PyObject *sink, PyObject *mailbox, long nb)
{
    /* (can_id << 32 | pos, can_id, data, sink, mailbox, nbits) */
    PyObject *key = PyLong_FromLongLong(((long long)key_id << 32) | pos);
    if (key == NULL)
        return NULL;
    return Py_BuildValue("(NOOOOl)", key, id_obj, data, sink, mailbox, nb);
}

/* Attribute helpers (CanBusTiming's state). */
static int get_double_attr(PyObject *o, PyObject *name, double *out)
{
    PyObject *v = PyObject_GetAttr(o, name);
    if (v == NULL)
        return -1;
    int rc = as_double(v, out);
    Py_DECREF(v);
    return rc;
}

/* o.name += value (steals value) */
static int add_attr(PyObject *o, PyObject *name, PyObject *value)
{
    if (value == NULL)
        return -1;
    PyObject *v = PyObject_GetAttr(o, name);
    if (v == NULL) {
        Py_DECREF(value);
        return -1;
    }
    PyObject *sum = PyNumber_InPlaceAdd(v, value);
    Py_DECREF(v);
    Py_DECREF(value);
    if (sum == NULL)
        return -1;
    int rc = PyObject_SetAttr(o, name, sum);
    Py_DECREF(sum);
    return rc;
}

static PyObject *s_window_start, *s_us_per_bit, *s_window_us, *s_drop_rate, *s_rng, *s_random,
    *s_free_us, *s_frames, *s_bits, *s_busy_us, *s_late_frames, *s_dropped_frames,
    *s_last_window_load, *s_peak_window_load, *s_t_us;

/* CanBusTiming._end_stream for a window that left nothing on the wire and nothing pending
 * (the same operations on the same Python objects), else the method itself. */
static int end_stream(PyObject *tb, PyObject *t0_obj, PyObject *t1_obj, long pos,
                      PyObject *t_obj, long started, long n_bits, long n_late, long n_drop,
                      double busy, double upb, PyObject *flight, PyObject *rest,
                      PyObject *td)
{
    if (flight != NULL || (rest != NULL && PyList_GET_SIZE(rest) > 0)) {
        PyObject *rest_l = rest != NULL ? (Py_INCREF(rest), rest) : PyList_New(0);
        if (rest_l == NULL)
            return -1;
        PyObject *r = PyObject_CallMethod(tb, "_end_stream", "OOlOlllldOO", t0_obj, t1_obj,
                                          pos, t_obj, started, n_bits, n_late, n_drop, busy,
                                          flight ? flight : Py_None, rest_l);
        Py_DECREF(rest_l);
        Py_XDECREF(r);
        return r == NULL ? -1 : 0;
    }
    if (pos) {
        if (fa_set(td, tb, s_free_us, t_obj) < 0
            || fa_add_long(td, tb, s_frames, started) < 0
            || fa_add_long(td, tb, s_bits, n_bits) < 0
            || fa_add_double(td, tb, s_busy_us, (double)n_bits * upb) < 0
            || fa_add_long(td, tb, s_late_frames, n_late) < 0
            || fa_add_long(td, tb, s_dropped_frames, n_drop) < 0)
            return -1;
    }
    /* _close_window(t1, busy) */
    PyObject *ws = fa_get(td, tb, s_window_start);
    if (ws == NULL)
        return -1;
    int ws_float = PyFloat_CheckExact(ws);
    long long t1ll = 0, wsll = 0;
    int fast = td != NULL && PyLong_CheckExact(t1_obj) && (ws_float || PyLong_CheckExact(ws));
    if (fast) {
        int o1 = 0, o2 = 0;
        t1ll = PyLong_AsLongLongAndOverflow(t1_obj, &o1);
        if (!ws_float)
            wsll = PyLong_AsLongLongAndOverflow(ws, &o2);
        if (PyErr_Occurred())
            return Py_DECREF(ws), -1;
        const long long lim = 1LL << 52;
        fast = !o1 && !o2 && t1ll < lim && t1ll > -lim && wsll < lim && wsll > -lim;
    }
    if (fast) {
        /* span = t1 - ws: int - float is the int as a double minus the float; int - int is
         * exact (then the float division converts it to a double) */
        double spand = ws_float ? (double)t1ll - PyFloat_AS_DOUBLE(ws) : (double)(t1ll - wsll);
        Py_DECREF(ws);
        if (spand > 0.0) {
            double loadd = busy / spand;
            PyObject *load = PyFloat_FromDouble(loadd);
            if (load == NULL || PyDict_SetItem(td, s_last_window_load, load) < 0) {
                Py_XDECREF(load);
                return -1;
            }
            PyObject *peak = PyDict_GetItemWithError(td, s_peak_window_load);
            int gt;
            if (peak != NULL && PyFloat_CheckExact(peak))
                gt = loadd > PyFloat_AS_DOUBLE(peak);
            else if (peak != NULL)
                gt = PyObject_RichCompareBool(load, peak, Py_GT);
            else {
                Py_DECREF(load);
                if (!PyErr_Occurred())
                    PyErr_SetString(PyExc_AttributeError, "peak_window_load");
                return -1;
            }
            if (gt < 0 || (gt && PyDict_SetItem(td, s_peak_window_load, load) < 0)) {
                Py_DECREF(load);
                return -1;
            }
            Py_DECREF(load);
        }
    } else {
        PyObject *span = PyNumber_Subtract(t1_obj, ws);
        Py_DECREF(ws);
        if (span == NULL)
            return -1;
        double spand;
        if (as_double(span, &spand) < 0) {
            Py_DECREF(span);
            return -1;
        }
        if (spand > 0.0) {
            PyObject *busy_obj = PyFloat_FromDouble(busy);
            PyObject *load = busy_obj ? PyNumber_TrueDivide(busy_obj, span) : NULL;
            Py_XDECREF(busy_obj);
            if (load == NULL || fa_set(td, tb, s_last_window_load, load) < 0) {
                Py_XDECREF(load);
                Py_DECREF(span);
                return -1;
            }
            PyObject *peak = fa_get(td, tb, s_peak_window_load);
            int gt = peak ? PyObject_RichCompareBool(load, peak, Py_GT) : -1;
            Py_XDECREF(peak);
            if (gt < 0 || (gt && fa_set(td, tb, s_peak_window_load, load) < 0)) {
                Py_DECREF(load);
                Py_DECREF(span);
                return -1;
            }
            Py_DECREF(load);
        }
        Py_DECREF(span);
    }
    if (fa_set(td, tb, s_window_start, t1_obj) < 0 || fa_set(td, tb, s_t_us, t1_obj) < 0)
        return -1;
    return 0;
}

/* bus_stream(tb, t0, t1, sent, fb_min, plan, q, dq, cur, memo, cmd_sink, routes, u1s, tds,
 *            extra, dt_s, max_ma) */
/* Whether bus_stream streams these command frames (else it returns None, nothing changed):
 * at most MAX_STREAM_CMDS (int, bytes) pairs, IDs 0..0x7FF below fb_min, at most 8 bytes. */
static int stream_frames_ok(PyObject *const *items, Py_ssize_t n_cmd, long fb_min)
{
    if (n_cmd > MAX_STREAM_CMDS)
        return 0;
    for (Py_ssize_t i = 0; i < n_cmd; i++) {
        PyObject *f = items[i];
        if (!PyTuple_Check(f) || PyTuple_GET_SIZE(f) != 2 || !PyLong_CheckExact(PyTuple_GET_ITEM(f, 0))
            || !PyBytes_CheckExact(PyTuple_GET_ITEM(f, 1)))
            return 0;
        long id = PyLong_AsLong(PyTuple_GET_ITEM(f, 0));
        Py_ssize_t len = PyBytes_GET_SIZE(PyTuple_GET_ITEM(f, 1));
        if (id < 0 || id > 0x7FF || len > 8 || id >= fb_min) {
            PyErr_Clear();
            return 0;
        }
    }
    return 1;
}

/* Returns (to_fw, unknown), or with unknown_out the list to_fw (new reference; to_fw_reuse
 * itself, emptied first, when given) and the number of unknown frames in *unknown_out;
 * None when it does not apply. */
static PyObject *bus_stream_impl(PyObject *const *args, const Vec *q, const Vec *dq,
                                 const Vec *cur, const FastTab *ft, CMemo *cmemo,
                                 Py_ssize_t n_cmemo, PyObject *to_fw_reuse, long *unknown_out,
                                 CmdMemo *cmdmemo)
{
    PyObject *tb = args[0], *t0_obj = args[1], *t1_obj = args[2], *sent = args[3];
    PyObject *plan = args[5], *memo = args[9];
    PyObject *cmd_sink = args[10];
    PyObject *rng = NULL;
    double t0d, t1d, ws = 0.0, upb = 0.0, late_after = 0.0, drop = 0.0;
    long fb_min;
    if (as_double(t0_obj, &t0d) < 0 || as_double(t1_obj, &t1d) < 0)
        return NULL;
    fb_min = PyLong_AsLong(args[4]);
    if (fb_min == -1 && PyErr_Occurred())
        return NULL;
    if (!PyList_Check(plan) || !PyList_Check(memo)) {
        PyErr_SetString(PyExc_TypeError, "bus_stream: plan and memo must be lists");
        return NULL;
    }
    PyObject *sent_fast = PySequence_Fast(sent, "bus_stream: sent must be a sequence");
    if (sent_fast == NULL)
        return NULL;
    Py_ssize_t n_cmd = PySequence_Fast_GET_SIZE(sent_fast);
    PyObject **items = PySequence_Fast_ITEMS(sent_fast);
    Cmd cmds[MAX_STREAM_CMDS];
    if (n_cmd > MAX_STREAM_CMDS)
        goto cannot;
    /* Anything the streamed path does not cover goes back to the caller (None) before any
     * state has changed. */
    if (!stream_frames_ok(items, n_cmd, fb_min))
        goto cannot;
    for (Py_ssize_t i = 0; i < n_cmd; i++) {
        PyObject *f = items[i];
        if (!PyTuple_Check(f) || PyTuple_GET_SIZE(f) != 2 || !PyLong_CheckExact(PyTuple_GET_ITEM(f, 0))
            || !PyBytes_CheckExact(PyTuple_GET_ITEM(f, 1)))
            goto cannot;
        long id = PyLong_AsLong(PyTuple_GET_ITEM(f, 0));
        Py_ssize_t len = PyBytes_GET_SIZE(PyTuple_GET_ITEM(f, 1));
        if (id < 0 || id > 0x7FF || len > 8 || id >= fb_min) {
            PyErr_Clear();
            goto cannot;
        }
        cmds[i].id = id;
        cmds[i].pos = (long)i;
        cmds[i].data = PyTuple_GET_ITEM(f, 1);
        cmds[i].nb = cmd_frame_bits(cmdmemo, id,
                                    (const unsigned char *)PyBytes_AS_STRING(cmds[i].data), len);
    }
    /* arbitration order: by ID, then queue position (insertion sort is stable) */
    for (Py_ssize_t i = 1; i < n_cmd; i++) {
        Cmd c = cmds[i];
        Py_ssize_t j = i - 1;
        while (j >= 0 && cmds[j].id > c.id) {
            cmds[j + 1] = cmds[j];
            j--;
        }
        cmds[j + 1] = c;
    }

    /* the delivered command frames: (can_id, data, at_s) triples, at_s owned */
    PyObject *cmds_out[3 * MAX_STREAM_CMDS];
    Py_ssize_t n_out = 0;
    PyObject *to_fw, *rest = NULL;      /* the waiting frames' list, made when needed */
    if (to_fw_reuse != NULL && PyList_CheckExact(to_fw_reuse)) {
        to_fw = to_fw_reuse;
        Py_INCREF(to_fw);
        if (PyList_GET_SIZE(to_fw) > 0 && PyList_SetSlice(to_fw, 0, PyList_GET_SIZE(to_fw),
                                                          NULL) < 0) {
            Py_DECREF(to_fw);
            to_fw = NULL;
        }
    } else {
        to_fw = PyList_New(0);
    }
    PyObject *flight = NULL, *result = NULL;
    if (to_fw == NULL)
        goto fail;
    {
        /* CanBusTiming._stream_state(t0): late_after = t0 // window * window + window */
        PyObject *td = ft_dict(ft, tb);
        if (td != NULL) {
            double window = 0.0;
            PyObject *wo = PyDict_GetItemWithError(td, s_window_us);
            int wfloat = wo != NULL && PyFloat_CheckExact(wo);
            if (wfloat)
                window = PyFloat_AS_DOUBLE(wo);
            else if (PyErr_Occurred())
                goto fail;
            if (fa_get_double(td, tb, s_window_start, &ws) < 0
                || fa_get_double(td, tb, s_us_per_bit, &upb) < 0
                || fa_get_double(td, tb, s_drop_rate, &drop) < 0)
                goto fail;
            if (!wfloat || window == 0.0 || !PyLong_CheckExact(t0_obj)) {
                td = NULL;        /* Python's own arithmetic (and its errors) below */
            } else {
                double t0f = PyLong_AsDouble(t0_obj);
                if (t0f == -1.0 && PyErr_Occurred())
                    goto fail;
                late_after = py_floordiv(t0f, window) * window + window;
            }
        }
        PyObject *window = td != NULL ? NULL : PyObject_GetAttr(tb, s_window_us);
        PyObject *a = window ? PyNumber_FloorDivide(t0_obj, window) : NULL;
        PyObject *b = a ? PyNumber_Multiply(a, window) : NULL;
        PyObject *c = b ? PyNumber_Add(b, window) : NULL;
        if (td == NULL) {
            int rc = c ? as_double(c, &late_after) : -1;
            Py_XDECREF(window);
            Py_XDECREF(a);
            Py_XDECREF(b);
            Py_XDECREF(c);
            if (rc < 0 || get_double_attr(tb, s_window_start, &ws) < 0
                || get_double_attr(tb, s_us_per_bit, &upb) < 0
                || get_double_attr(tb, s_drop_rate, &drop) < 0)
                goto fail;
        }
        if (drop > 0.0) {
            PyObject *r = fa_get(ft_dict(ft, tb), tb, s_rng);
            rng = r ? PyObject_GetAttr(r, s_random) : NULL;
            Py_XDECREF(r);
            if (rng == NULL)
                goto fail;
        }
    }
    double t = t0d, busy = 0.0;
    int t_is_t0 = 1;             /* t is still the int t0 (nothing started yet) */
    long n_bits = 0, started = 0, n_late = 0, n_drop = 0, pos = (long)n_cmd;

#define T_OBJ() (t_is_t0 ? (Py_INCREF(t0_obj), t0_obj) : PyFloat_FromDouble(t))
    /* One frame through the bus; on delivery runs DELIVER. */
#define STREAM_FRAME(NB, MAKE_REST, MAKE_FLIGHT_ENTRY, DELIVER)                     \
    do {                                                                             \
        if (t >= t1d) {                                                              \
            PyObject *rf_ = MAKE_REST;                                               \
            if (rf_ == NULL || (rest == NULL && (rest = PyList_New(0)) == NULL)     \
                || PyList_Append(rest, rf_) < 0) {                                   \
                Py_XDECREF(rf_);                                                     \
                goto fail;                                                           \
            }                                                                        \
            Py_DECREF(rf_);                                                          \
            break;                                                                   \
        }                                                                            \
        double done_ = t + (double)(NB) * upb;                                       \
        n_bits += (NB);                                                              \
        started++;                                                                   \
        if (done_ > t1d) {                                                           \
            busy += t1d - (t > ws ? t : ws);                                         \
            PyObject *entry_ = MAKE_FLIGHT_ENTRY;                                    \
            PyObject *tobj_ = entry_ ? T_OBJ() : NULL;                               \
            Py_XDECREF(flight);                                                      \
            flight = tobj_ ? Py_BuildValue("(NdN)", tobj_, done_, entry_) : NULL;    \
            if (flight == NULL) {                                                    \
                if (!tobj_)                                                          \
                    Py_XDECREF(entry_);                                              \
                goto fail;                                                           \
            }                                                                        \
            t = done_;                                                               \
            t_is_t0 = 0;                                                             \
            break;                                                                   \
        }                                                                            \
        busy += done_ - (t > ws ? t : ws);                                           \
        t = done_;                                                                   \
        t_is_t0 = 0;                                                                 \
        if (done_ > late_after)                                                      \
            n_late++;                                                                \
        if (drop > 0.0) {                                                            \
            PyObject *r_ = PyObject_CallNoArgs(rng);                                 \
            if (r_ == NULL)                                                          \
                goto fail;                                                           \
            double rv_ = PyFloat_AsDouble(r_);                                       \
            Py_DECREF(r_);                                                           \
            if (rv_ == -1.0 && PyErr_Occurred())                                     \
                goto fail;                                                           \
            if (rv_ < drop) {                                                        \
                n_drop++;                                                            \
                break;                                                               \
            }                                                                        \
        }                                                                            \
        DELIVER;                                                                     \
    } while (0)

    for (Py_ssize_t i = 0; i < n_cmd; i++) {
        Cmd *c = &cmds[i];
        PyObject *id_obj = PyTuple_GET_ITEM(items[c->pos], 0);
        STREAM_FRAME(c->nb,
                     make_frame_tuple(c->id, c->pos, id_obj, c->data, cmd_sink, Py_None, c->nb),
                     Py_BuildValue("[OiOOOO]", t0_obj, -1, id_obj, c->data, cmd_sink, Py_None),
                     {
                         PyObject *at_ = PyFloat_FromDouble((done_ - t0d) * 1e-6);
                         if (at_ == NULL)
                             goto fail;
                         cmds_out[3 * n_out] = id_obj;
                         cmds_out[3 * n_out + 1] = c->data;
                         cmds_out[3 * n_out + 2] = at_;
                         n_out++;
                     });
    }

    Py_ssize_t n_plan = PyList_GET_SIZE(plan);
    for (Py_ssize_t i = 0; i < n_plan; i++) {
        PyObject *e = PyList_GET_ITEM(plan, i);
        if (!PyTuple_Check(e) || PyTuple_GET_SIZE(e) < 5) {
            PyErr_SetString(PyExc_TypeError, "bus_stream: bad plan entry");
            goto fail;
        }
        PyObject *k_obj = PyTuple_GET_ITEM(e, 0), *c610 = PyTuple_GET_ITEM(e, 1);
        PyObject *fid_obj = PyTuple_GET_ITEM(e, 2);
        Py_ssize_t k = PyLong_AsSsize_t(k_obj);
        long fid = PyLong_AsLong(fid_obj);
        double sign, mount, qk, dqk, ck;
        long count, rpm, ma;
        if ((k == -1 || fid == -1) && PyErr_Occurred())
            goto fail;
        if (fid < 0 || fid > 0x7FF) {
            PyErr_SetString(PyExc_ValueError, "bus_stream: feedback ID out of range");
            goto fail;
        }
        if (as_double(PyTuple_GET_ITEM(e, 3), &sign) < 0
            || as_double(PyTuple_GET_ITEM(e, 4), &mount) < 0
            || vec_get(q, k, &qk) < 0 || vec_get(dq, k, &dqk) < 0
            || vec_get(cur, k, &ck) < 0)
            goto fail;
        if (quantise(sign, mount, qk, dqk, ck, &count, &rpm, &ma) < 0)
            goto fail;
        PyObject *cd = ft_dict(ft, c610);
        if (cd != NULL) {
            if (fa_set_long_if_changed(cd, c610, str_last_count, count) < 0)
                goto fail;
        } else {
            PyObject *cnt = PyLong_FromLong(count);
            if (cnt == NULL)
                goto fail;
            int rc = PyObject_SetAttr(c610, str_last_count, cnt);
            Py_DECREF(cnt);
            if (rc < 0)
                goto fail;
        }
        long long key = ((long long)count << 32) | ((rpm & 0xFFFF) << 16) | (ma & 0xFFFF);
        PyObject *fr;
        long nb;
        if (cmemo != NULL) {
            if (k < 0 || k >= n_cmemo) {
                PyErr_SetString(PyExc_IndexError, "list index out of range");
                goto fail;
            }
            CMemo *cm = &cmemo[k];
            if (cm->fr == NULL || cm->key != key) {
                unsigned char b[8] = {(unsigned char)(count >> 8), (unsigned char)count,
                                      (unsigned char)(rpm >> 8), (unsigned char)rpm,
                                      (unsigned char)(ma >> 8), (unsigned char)ma, 0, 0};
                PyObject *data_o = PyBytes_FromStringAndSize((const char *)b, 8);
                PyObject *fr_new = data_o ? PyTuple_Pack(2, fid_obj, data_o) : NULL;
                Py_XDECREF(data_o);
                if (fr_new == NULL)
                    goto fail;
                Py_XSETREF(cm->fr, fr_new);
                cm->key = key;
                cm->nb = frame_bits_raw(fid, b, 8);
            }
            fr = cm->fr;
            nb = cm->nb;
            goto have_frame;
        }
        if (k >= PyList_GET_SIZE(memo)) {
            PyErr_SetString(PyExc_IndexError, "list index out of range");
            goto fail;
        }
        PyObject *m = PyList_GET_ITEM(memo, k);
        long long mkey = -2;
        if (PyTuple_Check(m) && PyTuple_GET_SIZE(m) == 3) {
            mkey = PyLong_AsLongLong(PyTuple_GET_ITEM(m, 0));
            if (mkey == -1 && PyErr_Occurred())
                goto fail;
        }
        if (mkey != key || !PyTuple_Check(m) || PyTuple_GET_SIZE(m) != 3) {
            unsigned char b[8];
            b[0] = (unsigned char)(count >> 8);
            b[1] = (unsigned char)count;
            b[2] = (unsigned char)(rpm >> 8);
            b[3] = (unsigned char)rpm;
            b[4] = (unsigned char)(ma >> 8);
            b[5] = (unsigned char)ma;
            b[6] = 0;
            b[7] = 0;
            long nbf = frame_bits_raw(fid, b, 8);
            /* (key, (fid, data), bits), built directly (the hot path when frames change) */
            PyObject *nm = PyTuple_New(3), *fr_new = PyTuple_New(2);
            PyObject *key_o = PyLong_FromLongLong(key);
            PyObject *data_o = PyBytes_FromStringAndSize((const char *)b, 8);
            PyObject *nb_o = PyLong_FromLong(nbf);
            if (nm == NULL || fr_new == NULL || key_o == NULL || data_o == NULL
                || nb_o == NULL) {
                Py_XDECREF(nm);
                Py_XDECREF(fr_new);
                Py_XDECREF(key_o);
                Py_XDECREF(data_o);
                Py_XDECREF(nb_o);
                goto fail;
            }
            Py_INCREF(fid_obj);
            PyTuple_SET_ITEM(fr_new, 0, fid_obj);
            PyTuple_SET_ITEM(fr_new, 1, data_o);
            PyTuple_SET_ITEM(nm, 0, key_o);
            PyTuple_SET_ITEM(nm, 1, fr_new);
            PyTuple_SET_ITEM(nm, 2, nb_o);
            PyList_SetItem(memo, k, nm);       /* steals nm, drops the old entry */
            m = nm;
        }
        fr = PyTuple_GET_ITEM(m, 1);
        nb = PyLong_AsLong(PyTuple_GET_ITEM(m, 2));
        if (nb == -1 && PyErr_Occurred())
            goto fail;
        if (!PyTuple_Check(fr) || PyTuple_GET_SIZE(fr) != 2) {
            PyErr_SetString(PyExc_TypeError, "bus_stream: bad memo entry");
            goto fail;
        }
    have_frame:;
        PyObject *fdata = PyTuple_GET_ITEM(fr, 1);
        STREAM_FRAME(nb,
                     make_frame_tuple(fid, pos, fid_obj, fdata, fr, k_obj, nb),
                     Py_BuildValue("[OiOOOO]", t0_obj, -1, fid_obj, fdata, fr, k_obj),
                     {
                         if (PyList_Append(to_fw, fr) < 0)
                             goto fail;
                     });
        pos++;
    }
#undef STREAM_FRAME
    {
        PyObject *t_obj = T_OBJ();
        if (t_obj == NULL)
            goto fail;
        int rc = end_stream(tb, t0_obj, t1_obj, pos, t_obj, started, n_bits, n_late, n_drop,
                            busy, upb, flight, rest, ft_dict(ft, tb));
        Py_DECREF(t_obj);
        if (rc < 0)
            goto fail;
    }
#undef T_OBJ
    {
        long unknown = 0;
        if (n_out > 0) {
            unknown = apply_commands_impl(NULL, args[11], args[12], args[13], args[14],
                                          args[15], args[16], ft, cmds_out, n_out);
            if (unknown < 0)
                goto fail;
        }
        if (unknown_out != NULL) {
            *unknown_out = unknown;
            result = to_fw;
            Py_INCREF(result);
        } else {
            result = Py_BuildValue("(Ol)", to_fw, unknown);
        }
    }
fail:
    for (Py_ssize_t i = 0; i < n_out; i++)
        Py_DECREF(cmds_out[3 * i + 2]);
    Py_XDECREF(to_fw);
    Py_XDECREF(rest);
    Py_XDECREF(flight);
    Py_XDECREF(rng);
    Py_DECREF(sent_fast);
    return result;
cannot:
    Py_DECREF(sent_fast);
    Py_RETURN_NONE;
}

static PyObject *py_bus_stream(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 17) {
        PyErr_SetString(PyExc_TypeError, "bus_stream takes 17 arguments");
        return NULL;
    }
    Vec q = {args[6], NULL, 0}, dq = {args[7], NULL, 0}, cur = {args[8], NULL, 0};
    return bus_stream_impl(args, &q, &dq, &cur, NULL, NULL, 0, NULL, NULL, NULL);
}

/* ---- M2006 bank: one step of n current loops (see accel.bank_advance) ----------------- */
enum { P_H, P_TAU, P_E, P_G, P_KT, P_GEAR, P_FC, P_FL, P_STICK, P_STICTION, P_R, P_KEMF,
       P_WFREE, P_VLIM, P_INVR, P_ILIM, N_PARAMS };

/* bank_advance with the signs and speeds as Vecs of n values (args[5], args[6] unused). */
/* prev: NULL, or 6 lists (entries may be NULL) of the previous step's outputs: a value equal
 * bit for bit to the previous one at its index is that same float object (no allocation; a
 * standing robot repeats most of them). */
static PyObject *bank_advance_impl(PyObject *const *args, const Vec *signs, const Vec *speeds,
                                   Py_ssize_t n, PyObject *const *prev, PyObject **lists_out)
{
    PyObject *u0s = args[0], *i0s = args[1], *tds = args[2], *u1s = args[3];
    PyObject *enabled = args[4], *multi = args[7];
    PyObject *params = args[8];
    double P[N_PARAMS];
    if (!PyList_Check(u0s) || !PyList_Check(i0s) || !PyList_Check(tds) || !PyList_Check(u1s)
        || !PyList_Check(enabled)) {
        PyErr_SetString(PyExc_TypeError, "bank_advance: the per-motor values must be lists");
        return NULL;
    }
    if (multi != Py_None && !PyDict_Check(multi)) {
        PyErr_SetString(PyExc_TypeError, "bank_advance: multi must be a dict or None");
        return NULL;
    }
    if (!PyTuple_Check(params) || PyTuple_GET_SIZE(params) != N_PARAMS) {
        PyErr_Format(PyExc_TypeError, "bank_advance: params must be a tuple of %d floats",
                     (int)N_PARAMS);
        return NULL;
    }
    for (int i = 0; i < N_PARAMS; i++)
        if (as_double(PyTuple_GET_ITEM(params, i), &P[i]) < 0)
            return NULL;
    const double h = P[P_H], tau = P[P_TAU], E = P[P_E], G = P[P_G];
    const double inv_tau = 1.0 / tau, inv_h = 1.0 / h;
    if (PyList_GET_SIZE(u0s) < n || PyList_GET_SIZE(i0s) < n || PyList_GET_SIZE(tds) < n
        || PyList_GET_SIZE(u1s) < n || PyList_GET_SIZE(enabled) < n) {
        PyErr_SetString(PyExc_IndexError, "list index out of range");
        return NULL;
    }
    PyObject *out[6];
    for (int j = 0; j < 6; j++) {
        out[j] = PyList_New(n);
        if (out[j] == NULL) {
            for (int i = 0; i < j; i++)
                Py_DECREF(out[i]);
            return NULL;
        }
    }
    double td_last = 0.0, r = 0.0;
    int have_last = 0;
    PyObject *zero = NULL;
    for (Py_ssize_t k = 0; k < n; k++) {
        double sgn, speed, u0, i0, i_end, mean;
        if (vec_get(signs, k, &sgn) < 0 || vec_get(speeds, k, &speed) < 0
            || as_double(PyList_GET_ITEM(u0s, k), &u0) < 0
            || as_double(PyList_GET_ITEM(i0s, k), &i0) < 0)
            goto fail;
        double w = sgn * speed;
        double d0 = i0 - u0;
        PyObject *u1o = PyList_GET_ITEM(u1s, k);
        PyObject *mk = NULL;
        if (multi != Py_None) {
            PyObject *ko = PyLong_FromSsize_t(k);
            if (ko == NULL)
                goto fail;
            mk = PyDict_GetItemWithError(multi, ko);
            Py_DECREF(ko);
            if (mk == NULL && PyErr_Occurred())
                goto fail;
        }
        if (mk != NULL) {
            if (!PyTuple_Check(mk) || PyTuple_GET_SIZE(mk) != 2) {
                PyErr_SetString(PyExc_TypeError, "bank_advance: multi values must be pairs");
                goto fail;
            }
            if (as_double(PyTuple_GET_ITEM(mk, 0), &i_end) < 0
                || as_double(PyTuple_GET_ITEM(mk, 1), &mean) < 0)
                goto fail;
        } else if (u1o == Py_None) {
            i_end = u0 + d0 * E;
            mean = u0 + d0 * G;
        } else {
            double td, u1;
            if (as_double(PyList_GET_ITEM(tds, k), &td) < 0 || as_double(u1o, &u1) < 0)
                goto fail;
            if (!have_last || td != td_last) {
                r = exp((td - h) * inv_tau);
                td_last = td;
                have_last = 1;
            }
            double dd = u0 - u1;
            i_end = u1 + dd * r + d0 * E;
            mean = u1 + d0 * G + dd * (td + tau - tau * r) * inv_h;
            Py_INCREF(u1o);
            PyList_SetItem(u0s, k, u1o);
            Py_INCREF(Py_None);
            PyList_SetItem(u1s, k, Py_None);
            if (zero == NULL && (zero = PyFloat_FromDouble(0.0)) == NULL)
                goto fail;
            Py_INCREF(zero);
            PyList_SetItem(tds, k, zero);
        }
        double emf = w * P[P_KEMF];
        if (w > P[P_WFREE] || w < -P[P_WFREE]) {
            double hi = (P[P_VLIM] - emf) * P[P_INVR];
            if (hi > P[P_ILIM])
                hi = P[P_ILIM];
            double lo = (-P[P_VLIM] - emf) * P[P_INVR];
            if (lo < -P[P_ILIM])
                lo = -P[P_ILIM];
            i_end = i_end > hi ? hi : (i_end < lo ? lo : i_end);
            mean = mean > hi ? hi : (mean < lo ? lo : mean);
        }
        PyObject *en_o = PyList_GET_ITEM(enabled, k);
        int en = en_o == Py_True ? 1 : (en_o == Py_False ? 0 : PyObject_IsTrue(en_o));
        if (en < 0)
            goto fail;
        if (!en) {
            i_end = 0.0;
            mean = 0.0;
        }
        double tau_m = P[P_KT] * mean;
        double t_out = P[P_GEAR] * tau_m;
        double level = P[P_FC] + P[P_FL] * (tau_m >= 0.0 ? tau_m : -tau_m);
        if (-P[P_STICK] < w && w < P[P_STICK])
            level *= P[P_STICTION];
        double vals[6] = {i_end, mean, t_out, level, mean * (P[P_R] * mean + emf), sgn * t_out};
        for (int j = 0; j < 6; j++) {
            PyObject *f = NULL;
            if (prev != NULL && prev[j] != NULL && PyList_CheckExact(prev[j])
                && k < PyList_GET_SIZE(prev[j])) {
                PyObject *old = PyList_GET_ITEM(prev[j], k);
                if (PyFloat_CheckExact(old)) {
                    double ov = PyFloat_AS_DOUBLE(old);
                    if (memcmp(&ov, &vals[j], sizeof(double)) == 0) {
                        Py_INCREF(old);
                        f = old;
                    }
                }
            }
            if (f == NULL && (f = PyFloat_FromDouble(vals[j])) == NULL)
                goto fail;
            PyList_SET_ITEM(out[j], k, f);
        }
    }
    Py_XDECREF(zero);
    if (lists_out != NULL) {      /* the six lists (owned) in lists_out; returns True */
        for (int j = 0; j < 6; j++)
            lists_out[j] = out[j];
        Py_RETURN_TRUE;
    }
    return Py_BuildValue("(NNNNNN)", out[0], out[1], out[2], out[3], out[4], out[5]);
fail:
    Py_XDECREF(zero);
    for (int j = 0; j < 6; j++)
        Py_DECREF(out[j]);
    return NULL;
}

static PyObject *py_bank_advance(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "bank_advance takes 9 arguments");
        return NULL;
    }
    if (!PyList_Check(args[5]) || !PyList_Check(args[6])) {
        PyErr_SetString(PyExc_TypeError, "bank_advance: the per-motor values must be lists");
        return NULL;
    }
    Vec signs = {args[5], NULL, 0}, speeds = {args[6], NULL, 0};
    Py_ssize_t n = PyList_GET_SIZE(args[5]);
    if (PyList_GET_SIZE(args[6]) < n)
        n = PyList_GET_SIZE(args[6]);
    return bank_advance_impl(args, &signs, &speeds, n, NULL, NULL);
}

/* ---- put_f64(buffer, values): buffer[:] = values for a contiguous float64 buffer ------- */
static PyObject *py_put_f64(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "put_f64(buffer, values) takes 2 arguments");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_WRITABLE | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    if (view.itemsize != 8 || view.format == NULL || strcmp(view.format, "d") != 0) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_TypeError, "put_f64: the buffer must hold float64 ('d')");
        return NULL;
    }
    PyObject *seq = PySequence_Fast(args[1], "put_f64: values must be a sequence");
    if (seq == NULL) {
        PyBuffer_Release(&view);
        return NULL;
    }
    Py_ssize_t n = view.len / 8;
    if (PySequence_Fast_GET_SIZE(seq) != n) {
        PyErr_Format(PyExc_ValueError, "put_f64: %zd values for a buffer of %zd",
                     PySequence_Fast_GET_SIZE(seq), n);
        goto fail;
    }
    PyObject **it = PySequence_Fast_ITEMS(seq);
    double *dst = (double *)view.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        double v;
        if (PyFloat_CheckExact(it[i])) {
            v = PyFloat_AS_DOUBLE(it[i]);
        } else if (as_double(it[i], &v) < 0) {
            goto fail;
        }
        dst[i] = v;
    }
    Py_DECREF(seq);
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
fail:
    Py_DECREF(seq);
    PyBuffer_Release(&view);
    return NULL;
}

/* ---- the physics worker: MuJoCo's mj_step on the second core ------------------------------ */
/* One thread and one request slot, no Python in it: a request is a call of the C function
 * mj_step(m, d) of the libmujoco the mujoco package loaded (its address, and the raw mjModel*
 * and mjData*, come from Python: ctypes and MjModel._address / MjData._address).
 *
 * The slot is one atomic word, generation << 2 | state (FREE, POSTED, RUNNING). Posting writes
 * the request and publishes POSTED with the next generation. Whoever moves POSTED to RUNNING
 * (a compare-and-swap) runs the request and publishes FREE: the worker, or the thread that
 * needs the result (join) when the worker has not picked it up yet. So on a machine whose other
 * core is busy the step simply runs in the caller, as it would without the worker; a join only
 * waits for a step the worker is running. When the joiner had to run (or wait over 100 us
 * for) 16 of the last 64 steps (not counting those posted while the worker was still waking
 * from its sleep), the next
 * 256 steps run in the caller without the worker, 512 if the window after that is as bad,
 * and so on up to 8192. Between requests the worker spins (a lockstep run
 * posts one every few tens of microseconds), yielding its CPU every 20 us, and after 200 us
 * without a request it sleeps on a condition variable.
 *
 * The worker only touches the mjData of the request it runs; every reader of that plant's
 * physics joins first (Plant, RobotPhysics and SimImu do; see sim_hil/plant.py). */
typedef void (*pw_step_fn)(const void *m, void *d);

#define PW_FREE 0ULL
#define PW_POSTED 1ULL
#define PW_RUNNING 2ULL
#define PW_SPIN_NS 200000LL      /* the worker sleeps after 200 us without a request */
#define PW_NICE_NS 20000LL       /* a spinning thread yields its CPU every 20 us */
#define PW_STALL_NS 100000LL     /* a join waiting this long for the worker: contention */

static struct {
    pthread_mutex_t mu;
    pthread_cond_t cv;
    atomic_ullong word;          /* generation << 2 | state */
    atomic_int sleeping;
    pw_step_fn fn;               /* the request: written while FREE, read by its runner */
    const void *m;
    void *d;
    int started;                 /* the thread exists (in this process) */
    int atfork;                  /* the fork handlers are registered */
    /* contention (the posting thread's, under the GIL): of the last PW_WINDOW requests, how
     * many the joiner ran itself because the worker had not started them; at PW_STEALS or
     * more, steps run in the caller for a while (the worker sleeps): PW_BACKOFF_MIN steps,
     * doubling while the windows after it stay bad, up to PW_BACKOFF_MAX */
    unsigned window_posts, window_steals;
    int woke;                    /* the last post had to wake the worker */
    unsigned long backoff_left, backoff_len;
    unsigned long long posts, steals, stalls, backoffs;   /* totals (stats()) */
} PW = {PTHREAD_MUTEX_INITIALIZER, PTHREAD_COND_INITIALIZER};

#define PW_WINDOW 64
#define PW_STEALS 16
#define PW_BACKOFF_MIN 256       /* steps in the caller after a bad window; doubling on each */
#define PW_BACKOFF_MAX 8192      /* bad window that follows a backoff, up to this */

static long long pw_now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static inline void pw_relax(void)
{
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#elif defined(__aarch64__)
    __asm__ __volatile__("yield");
#endif
}

/* Run the posted request of word w if this thread wins it; 1 if it ran it, 0 if not. */
static int pw_try_run(unsigned long long w)
{
    if ((w & 3ULL) != PW_POSTED)
        return 0;
    unsigned long long gen = w >> 2;
    if (!atomic_compare_exchange_strong(&PW.word, &w, (gen << 2) | PW_RUNNING))
        return 0;
    PW.fn(PW.m, PW.d);
    atomic_store(&PW.word, (gen << 2) | PW_FREE);
    return 1;
}

static void *pw_main(void *arg)
{
    (void)arg;
    for (;;) {
        long long idle_since = pw_now_ns(), nice_at = idle_since + PW_NICE_NS;
        int k = 0;
        for (;;) {
            unsigned long long w = atomic_load(&PW.word);
            if ((w & 3ULL) == PW_POSTED) {
                pw_try_run(w);
                break;
            }
            pw_relax();
            if (++k == 128) {
                k = 0;
                long long now = pw_now_ns();
                if (now - idle_since > PW_SPIN_NS) {
                    pthread_mutex_lock(&PW.mu);
                    atomic_store(&PW.sleeping, 1);
                    while ((atomic_load(&PW.word) & 3ULL) != PW_POSTED)
                        pthread_cond_wait(&PW.cv, &PW.mu);
                    atomic_store(&PW.sleeping, 0);
                    pthread_mutex_unlock(&PW.mu);
                    idle_since = pw_now_ns();
                    nice_at = idle_since + PW_NICE_NS;
                } else if (now > nice_at) {
                    sched_yield();
                    nice_at = now + PW_NICE_NS;
                }
            }
        }
    }
    return NULL;
}

/* Until the request of generation gen (or any, gen == 0) is no longer in the slot: run it
 * here if nobody has started it, else wait for its runner. */
static int pw_finish(unsigned long long gen)
{
    long long t0 = 0;
    int k = 0, stalled = 0;
    for (;;) {
        unsigned long long w = atomic_load(&PW.word);
        if ((gen != 0 && (w >> 2) != gen) || (w & 3ULL) == PW_FREE)
            return 0;
        if ((w & 3ULL) == PW_POSTED) {
            if (pw_try_run(w)) {
                PW.steals++;
                if (!PW.woke)        /* (a worker waking from its sleep is not contention) */
                    PW.window_steals++;
                return 1;
            }
            continue;
        }
        pw_relax();                  /* RUNNING: the worker has it */
        if (++k == 64) {
            k = 0;
            long long now = pw_now_ns();
            if (t0 == 0) {
                t0 = now;
            } else if (now - t0 > PW_NICE_NS) {
                sched_yield();       /* the worker may have been descheduled */
                if (!stalled && now - t0 > PW_STALL_NS) {
                    stalled = 1;     /* a step several times its length: contention too */
                    PW.stalls++;
                    PW.window_steals++;
                }
            }
        }
    }
}

/* The step runs in the caller now (the machine's other CPU is busy: see PW_STEALS)? */
static int pw_backing_off(void)
{
    if (PW.backoff_left == 0)
        return 0;
    PW.backoff_left--;
    return 1;
}

/* fork(): nothing in the slot while the parent forks (the child's copy of the mjData is
 * whole), and the child, which has no worker thread, starts its own when it needs one. */
static void pw_prepare(void) { pw_finish(0); }
static void pw_child(void)
{
    pthread_mutex_init(&PW.mu, NULL);
    pthread_cond_init(&PW.cv, NULL);
    atomic_store(&PW.sleeping, 0);
    PW.started = 0;
}

static int pw_start(void)
{
    if (PW.started)
        return 0;
    if (!PW.atfork) {
        if (pthread_atfork(pw_prepare, NULL, pw_child) != 0) {
            PyErr_SetString(PyExc_OSError, "physics worker: pthread_atfork failed");
            return -1;
        }
        PW.atfork = 1;
    }
    pthread_t th;
    pthread_attr_t attr;
    pthread_attr_init(&attr);
    pthread_attr_setdetachstate(&attr, PTHREAD_CREATE_DETACHED);
    int rc = pthread_create(&th, &attr, pw_main, NULL);
    pthread_attr_destroy(&attr);
    if (rc != 0) {
        PyErr_Format(PyExc_OSError, "physics worker: pthread_create failed (%d)", rc);
        return -1;
    }
    PW.started = 1;
    return 0;
}

/* Post mj_step(m, d); returns its generation (> 0), or 0 with an exception set. */
static unsigned long long pw_post(pw_step_fn fn, const void *m, void *d)
{
    if (pw_start() < 0)
        return 0;
    pw_finish(0);                /* one request at a time (another plant's, if any) */
    if (++PW.window_posts == PW_WINDOW) {
        if (PW.window_steals >= PW_STEALS) {
            /* a stall (this VM's vCPU descheduled a moment) costs a short backoff; steals
             * window after window (another process owns the other CPU) a longer one */
            if (PW.backoff_len < PW_BACKOFF_MIN)
                PW.backoff_len = PW_BACKOFF_MIN;
            PW.backoff_left = PW.backoff_len;
            if (PW.backoff_len < PW_BACKOFF_MAX)
                PW.backoff_len *= 2;
            PW.backoffs++;
        } else {
            PW.backoff_len = PW_BACKOFF_MIN;
        }
        PW.window_posts = PW.window_steals = 0;
    }
    PW.posts++;
    unsigned long long gen = (atomic_load(&PW.word) >> 2) + 1;
    PW.fn = fn;
    PW.m = m;
    PW.d = d;
    atomic_store(&PW.word, (gen << 2) | PW_POSTED);
    PW.woke = atomic_load(&PW.sleeping);
    if (PW.woke) {
        pthread_mutex_lock(&PW.mu);
        pthread_cond_signal(&PW.cv);
        pthread_mutex_unlock(&PW.mu);
    }
    return gen;
}

/* ---- the fused millisecond of a robot plant on direct CAN (see accel.direct_step) ----- */
#define DS_MAX_MOTORS 64
#define DS_MAX_BUSES 8

typedef struct {
    PyObject_HEAD
    PyObject *plant, *bank, *imu, *mj_step, *model, *data, *ports, *timings, *fb_min, *bus_fb,
        *memo, *cmd_sink, *routes, *dt_s, *max_ma, *signs, *step_us;
    Py_buffer q, dq, ctrl, fric, imu_view;
    int n_views;                  /* buffers held (released at dealloc) */
    Py_ssize_t n, n_bus;
    double sign_d[DS_MAX_MOTORS];
    FastTab ft;                   /* the objects whose attributes the step reads and writes */
    CMemo cmemo[DS_MAX_MOTORS];   /* its feedback memo */
    PyObject *to_fw[DS_MAX_BUSES];  /* per bus, the reused list of frames to deliver */
    PyObject *prev_joint;         /* the bank's joint torques of the last fused step, or NULL */
    CmdMemo cmdm[DS_MAX_BUSES][CMD_MEMO];   /* per bus, its command frames' lengths */
    pw_step_fn step_fn;           /* libmujoco's mj_step, or NULL: no asynchronous step */
    const void *m_raw;            /* the raw mjModel* and mjData* */
    void *d_raw;
    int async_on;                 /* post mj_step to the worker (set_async) */
    unsigned long long pending;   /* generation of this plant's step in the slot, or 0 */
} DirectStep;

static PyObject *s_pending, *s_in_flight, *s_tx, *s_rx, *s_rx_capacity, *s_rx_overflow,
    *s_clear, *s_extend, *s_popleft, *s_current_a, *s_mean_current_a, *s_drive_torque_nm,
    *s_friction_level_nm, *s_power_w, *s_setpoint_a, *s_td, *s_u1, *s_extra, *s_enabled,
    *s_params, *s_advance, *s_unknown_frames, *s_steps, *s_failed, *s_noise, *s_update_list,
    *s_sample, *s_orientation_wxyz, *s_samples, *s_new;

static void ds_dealloc(DirectStep *self)
{
    if (self->pending)           /* the worker must be done with this mjData */
        pw_finish(self->pending);
    Py_buffer *views[5] = {&self->q, &self->dq, &self->ctrl, &self->fric, &self->imu_view};
    for (int i = 0; i < self->n_views; i++)
        PyBuffer_Release(views[i]);
    ft_clear(&self->ft);
    for (int k = 0; k < DS_MAX_MOTORS; k++)
        Py_CLEAR(self->cmemo[k].fr);
    for (int b = 0; b < DS_MAX_BUSES; b++)
        Py_CLEAR(self->to_fw[b]);
    Py_CLEAR(self->prev_joint);
    PyObject **refs[] = {&self->plant, &self->bank, &self->imu, &self->mj_step, &self->model,
                         &self->data, &self->ports, &self->timings, &self->fb_min,
                         &self->bus_fb, &self->memo, &self->cmd_sink, &self->routes,
                         &self->dt_s, &self->max_ma, &self->signs, &self->step_us};
    for (size_t i = 0; i < sizeof(refs) / sizeof(refs[0]); i++)
        Py_CLEAR(*refs[i]);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Owned references of one run, released together. */
#define DS_OWN_MAX 96
typedef struct {
    PyObject *o[DS_OWN_MAX];
    int n;
} Owned;

static PyObject *own(Owned *w, PyObject *o)
{
    if (o != NULL) {
        if (w->n >= DS_OWN_MAX) {
            Py_DECREF(o);
            PyErr_SetString(PyExc_SystemError, "direct_step: too many temporaries");
            return NULL;
        }
        w->o[w->n++] = o;
    }
    return o;
}

static void own_release(Owned *w)
{
    while (w->n > 0)
        Py_DECREF(w->o[--w->n]);
}

static int put_doubles(Py_buffer *view, PyObject *list, const char *what)
{
    Py_ssize_t n = view->len / 8;
    if (!PyList_Check(list) || PyList_GET_SIZE(list) != n) {
        PyErr_Format(PyExc_ValueError, "direct_step: %s must be a list of %zd floats", what, n);
        return -1;
    }
    double *dst = (double *)view->buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *it = PyList_GET_ITEM(list, i);
        double v;
        if (PyFloat_CheckExact(it))
            v = PyFloat_AS_DOUBLE(it);
        else if (as_double(it, &v) < 0)
            return -1;
        dst[i] = v;
    }
    return 0;
}

static PyObject *float_list(const double *v, Py_ssize_t n)
{
    PyObject *l = PyList_New(n);
    if (l == NULL)
        return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(l);
            return NULL;
        }
        PyList_SET_ITEM(l, i, f);
    }
    return l;
}

/* What the IMU sample after a step is: IMU_PLAIN (the plain copy of the sensors), IMU_NOISY
 * (SimImu.update_list draws noise), IMU_NONE (the IMU has failed), or -1 on error. */
enum { IMU_NONE = 0, IMU_PLAIN = 1, IMU_NOISY = 2 };

static int ds_imu_kind(DirectStep *self)
{
    PyObject *imu_o = self->imu;
    PyObject *id = ft_dict(&self->ft, imu_o);
    PyObject *failed = fa_get(id, imu_o, s_failed);
    if (failed == NULL)
        return -1;
    int is_failed = PyObject_IsTrue(failed);
    Py_DECREF(failed);
    if (is_failed)
        return is_failed < 0 ? -1 : IMU_NONE;
    PyObject *noise = fa_get(id, imu_o, s_noise);
    if (noise == NULL)
        return -1;
    int noisy = PyObject_IsTrue(noise);
    Py_DECREF(noise);
    if (noisy < 0)
        return -1;
    return noisy ? IMU_NOISY : IMU_PLAIN;
}

/* The plain IMU sample from the sensors (SimImu.update_list without noise): sample,
 * orientation_wxyz, samples += 1, _new. */
static int ds_imu_copy(DirectStep *self)
{
    double imu[10];
    PyObject *imu_o = self->imu;
    PyObject *id = ft_dict(&self->ft, imu_o);
    memcpy(imu, self->imu_view.buf, sizeof(imu));
    PyObject *sample = float_list(imu, 6);
    PyObject *quat = Py_BuildValue("(dddd)", imu[6], imu[7], imu[8], imu[9]);
    int rc = 0;
    if (sample == NULL || quat == NULL
        || fa_set(id, imu_o, s_sample, sample) < 0
        || fa_set(id, imu_o, s_orientation_wxyz, quat) < 0
        || fa_add_long(id, imu_o, s_samples, 1) < 0
        || fa_set(id, imu_o, s_new, Py_True) < 0)
        rc = -1;
    Py_XDECREF(sample);
    Py_XDECREF(quat);
    return rc;
}

/* Plant._sample_imu after the step: SimImu.update_list(imu_sample_list()). */
static int ds_imu(DirectStep *self)
{
    int kind = ds_imu_kind(self);
    if (kind == IMU_PLAIN)
        return ds_imu_copy(self);
    if (kind == IMU_NOISY) {
        double imu[10];
        memcpy(imu, self->imu_view.buf, sizeof(imu));
        PyObject *v = float_list(imu, 10);
        PyObject *r = v ? PyObject_CallMethodOneArg(self->imu, s_update_list, v) : NULL;
        Py_XDECREF(v);
        if (r == NULL)
            return -1;
        Py_DECREF(r);
        return 0;
    }
    return kind;          /* IMU_NONE (0) or -1 */
}

/* Wait for this plant's step in flight, then make its IMU sample (the plain copy). */
static int ds_join(DirectStep *self)
{
    unsigned long long t = self->pending;
    if (t == 0)
        return 0;
    pw_finish(t);
    self->pending = 0;
    return ds_imu_copy(self);
}

/* run(t0_us) -> True after the whole millisecond (Plant.step's work), False when it does not
 * apply (a bus not idle at t0, or command frames bus_stream does not stream): then nothing
 * has changed and the caller takes the Python path. */
static PyObject *ds_run(DirectStep *self, PyObject *t0_obj)
{
    Owned w;
    w.n = 0;
    const FastTab *ft = &self->ft;
    PyObject *sent[DS_MAX_BUSES], *txs[DS_MAX_BUSES];
    double qa[DS_MAX_MOTORS], dqa[DS_MAX_MOTORS];
    const Py_ssize_t n = self->n, n_bus = self->n_bus;
    double t0d;
    if (!PyLong_CheckExact(t0_obj)) {
        PyErr_SetString(PyExc_TypeError, "direct_step.run: t0_us must be an int");
        return NULL;
    }
    if (as_double(t0_obj, &t0d) < 0)
        return NULL;
    if (self->pending && ds_join(self) < 0)      /* the last step, if still in flight */
        return NULL;
    /* 1. does the fused step apply? (no state changes before this is settled) */
    for (Py_ssize_t b = 0; b < n_bus; b++) {
        PyObject *tb = PyList_GET_ITEM(self->timings, b);
        PyObject *td = ft_dict(ft, tb);
        PyObject *pend = own(&w, fa_get(td, tb, s_pending));
        if (pend == NULL)
            goto fail;
        int busy = PyList_CheckExact(pend) ? PyList_GET_SIZE(pend) > 0 : PyObject_IsTrue(pend);
        if (busy < 0)
            goto fail;
        PyObject *fl = own(&w, fa_get(td, tb, s_in_flight));
        if (fl == NULL)
            goto fail;
        double free_us;
        if (fa_get_double(td, tb, s_free_us, &free_us) < 0)
            goto fail;
        if (busy || fl != Py_None || free_us > t0d)
            goto decline;
        PyObject *port_b = PyList_GET_ITEM(self->ports, b);
        PyObject *tx = own(&w, fa_get(ft_dict(ft, port_b), port_b, s_tx));
        if (tx == NULL)
            goto fail;
        Py_ssize_t len = PyObject_Size(tx);
        if (len < 0)
            goto fail;
        txs[b] = tx;
        if (len == 0) {
            sent[b] = NULL;
            continue;
        }
        /* a list (DirectPort.tx) is streamed as it is and emptied after its bus's window;
         * another sequence is copied and cleared first */
        PyObject *lst = PyList_CheckExact(tx) ? tx : own(&w, PySequence_List(tx));
        if (lst == NULL)
            goto fail;
        long fb_min = PyLong_AsLong(PyList_GET_ITEM(self->fb_min, b));
        if (fb_min == -1 && PyErr_Occurred())
            goto fail;
        if (!stream_frames_ok(PySequence_Fast_ITEMS(lst), PyList_GET_SIZE(lst), fb_min))
            goto decline;
        sent[b] = lst;
    }
    /* 2. the state at t0 */
    memcpy(qa, self->q.buf, (size_t)n * sizeof(double));
    memcpy(dqa, self->dq.buf, (size_t)n * sizeof(double));
    PyObject *bank = self->bank;
    PyObject *bd = ft_dict(ft, bank);
    PyObject *cur = own(&w, fa_get(bd, bank, s_current_a));
    PyObject *u1s = own(&w, fa_get(bd, bank, s_u1));
    PyObject *tds = own(&w, fa_get(bd, bank, s_td));
    PyObject *extra = own(&w, fa_get(bd, bank, s_extra));
    PyObject *t1_obj = own(&w, PyNumber_Add(t0_obj, self->step_us));
    if (cur == NULL || u1s == NULL || tds == NULL || extra == NULL || t1_obj == NULL)
        goto fail;
    Vec qv = {NULL, qa, n}, dqv = {NULL, dqa, n}, curv = {cur, NULL, 0};
    /* 3. each bus's millisecond (bus_stream), the feedback into the firmware's rx queue */
    for (Py_ssize_t b = 0; b < n_bus; b++) {
        PyObject *port = PyList_GET_ITEM(self->ports, b);
        PyObject *empty = NULL;
        if (sent[b] != NULL && sent[b] != txs[b]) {
            PyObject *r = PyObject_CallMethodNoArgs(txs[b], s_clear);
            if (r == NULL)
                goto fail;
            Py_DECREF(r);
        } else if (sent[b] == NULL) {
            empty = own(&w, PyTuple_New(0));
            if (empty == NULL)
                goto fail;
        }
        PyObject *args[17] = {PyList_GET_ITEM(self->timings, b), t0_obj, t1_obj,
                              sent[b] != NULL ? sent[b] : empty,
                              PyList_GET_ITEM(self->fb_min, b), PyList_GET_ITEM(self->bus_fb, b),
                              NULL, NULL, NULL, self->memo, self->cmd_sink,
                              PyList_GET_ITEM(self->routes, b), u1s, tds, extra, self->dt_s,
                              self->max_ma};
        long unknown = 0;
        PyObject *to_fw = own(&w, bus_stream_impl(args, &qv, &dqv, &curv, ft, self->cmemo, n,
                                                  self->to_fw[b], &unknown, self->cmdm[b]));
        if (to_fw == NULL)
            goto fail;
        if (to_fw == Py_None) {
            PyErr_SetString(PyExc_SystemError, "direct_step: bus_stream declined a checked bus");
            goto fail;
        }
        if (sent[b] != NULL && sent[b] == txs[b]
            && PyList_SetSlice(txs[b], 0, PY_SSIZE_T_MAX, NULL) < 0)
            goto fail;
        if (unknown && fa_add_long(ft_dict(ft, self->plant), self->plant, s_unknown_frames,
                                   unknown) < 0)
            goto fail;
        if (PyList_GET_SIZE(to_fw) > 0) {
            /* DirectTransport.deliver_many */
            PyObject *pd = ft_dict(ft, port);
            PyObject *rx = own(&w, fa_get(pd, port, s_rx));
            if (rx == NULL)
                goto fail;
            PyObject *r = PyObject_CallMethodOneArg(rx, s_extend, to_fw);
            if (r == NULL)
                goto fail;
            Py_DECREF(r);
            /* the reused list lets go of the frames now (the rx queue holds them) */
            if (PyList_SetSlice(to_fw, 0, PyList_GET_SIZE(to_fw), NULL) < 0)
                goto fail;
            Py_ssize_t len = PyObject_Size(rx);
            if (len < 0)
                goto fail;
            PyObject *cap_o = own(&w, fa_get(pd, port, s_rx_capacity));
            if (cap_o == NULL)
                goto fail;
            Py_ssize_t cap = PyLong_AsSsize_t(cap_o);
            if (cap == -1 && PyErr_Occurred())
                goto fail;
            Py_ssize_t over = len - cap;
            if (over > 0) {
                for (Py_ssize_t i = 0; i < over; i++) {
                    r = PyObject_CallMethodNoArgs(rx, s_popleft);
                    if (r == NULL)
                        goto fail;
                    Py_DECREF(r);
                }
                if (fa_add_long(pd, port, s_rx_overflow, (long)over) < 0)
                    goto fail;
            }
        }
    }
    /* 4. the M2006 bank (M2006Bank._advance with joint-side speeds and the signs) */
    PyObject *joint, *level;
    if (PyList_GET_SIZE(extra) > 0) {
        PyObject *dq_l = own(&w, float_list(dqa, n));
        if (dq_l == NULL)
            goto fail;
        joint = own(&w, PyObject_CallMethodObjArgs(bank, s_advance, dq_l, self->signs, NULL));
        level = joint ? own(&w, PyObject_GetAttr(bank, s_friction_level_nm)) : NULL;
        if (joint == NULL || level == NULL)
            goto fail;
    } else {
        PyObject *bargs[9] = {own(&w, fa_get(bd, bank, s_setpoint_a)), cur, tds, u1s,
                              own(&w, fa_get(bd, bank, s_enabled)), NULL, NULL, Py_None,
                              own(&w, fa_get(bd, bank, s_params))};
        if (bargs[0] == NULL || bargs[4] == NULL || bargs[8] == NULL)
            goto fail;
        Vec sv = {NULL, self->sign_d, n};
        PyObject *prev[6] = {cur, own(&w, fa_get(bd, bank, s_mean_current_a)),
                             own(&w, fa_get(bd, bank, s_drive_torque_nm)),
                             own(&w, fa_get(bd, bank, s_friction_level_nm)),
                             own(&w, fa_get(bd, bank, s_power_w)), self->prev_joint};
        if (prev[1] == NULL || prev[2] == NULL || prev[3] == NULL || prev[4] == NULL)
            goto fail;
        PyObject *out[6];
        PyObject *ok = bank_advance_impl(bargs, &sv, &dqv, n, prev, out);
        if (ok == NULL)
            goto fail;
        Py_DECREF(ok);
        int lost = 0;
        for (int j = 0; j < 6; j++)
            if (own(&w, out[j]) == NULL)    /* (then released and an error set) */
                lost = 1;
        if (lost)
            goto fail;
        Py_INCREF(out[5]);
        Py_XSETREF(self->prev_joint, out[5]);
        if (fa_set(bd, bank, s_current_a, out[0]) < 0
            || fa_set(bd, bank, s_mean_current_a, out[1]) < 0
            || fa_set(bd, bank, s_drive_torque_nm, out[2]) < 0
            || fa_set(bd, bank, s_friction_level_nm, out[3]) < 0
            || fa_set(bd, bank, s_power_w, out[4]) < 0)
            goto fail;
        level = out[3];
        joint = out[5];
    }
    /* 5. RobotPhysics.step: ctrl and dof_frictionloss, then mj_step */
    if (put_doubles(&self->ctrl, joint, "the joint torques") < 0
        || put_doubles(&self->fric, level, "the friction levels") < 0)
        goto fail;
    {
        /* asynchronous when enabled and the IMU sample that follows is the plain copy (IMU
         * not failed, no noise): that copy is then made when the step is joined */
        int plain = 0;
        if (self->async_on && !pw_backing_off()) {
            int kind = ds_imu_kind(self);
            if (kind < 0)
                goto fail;
            plain = kind == IMU_PLAIN;
        }
        if (plain) {
            unsigned long long ticket = pw_post(self->step_fn, self->m_raw, self->d_raw);
            if (ticket != 0) {
                self->pending = ticket;
                /* 6. the plant's clock */
                PyObject *pd = ft_dict(ft, self->plant);
                if (fa_set(pd, self->plant, s_t_us, t1_obj) < 0
                    || fa_add_long(pd, self->plant, s_steps, 1) < 0)
                    goto fail;
                own_release(&w);
                Py_RETURN_TRUE;
            }
            /* no worker thread (it could not be started): this plant steps synchronously */
            PyErr_Clear();
            self->async_on = 0;
        }
        PyObject *margs[2] = {self->model, self->data};
        PyObject *r = PyObject_Vectorcall(self->mj_step, margs, 2, NULL);
        if (r == NULL)
            goto fail;
        Py_DECREF(r);
    }
    /* 6. the plant's clock */
    {
        PyObject *pd = ft_dict(ft, self->plant);
        if (fa_set(pd, self->plant, s_t_us, t1_obj) < 0
            || fa_add_long(pd, self->plant, s_steps, 1) < 0)
            goto fail;
    }
    /* 7. Plant._sample_imu: SimImu.update_list(imu_sample_list()) */
    if (ds_imu(self) < 0)
        goto fail;
    own_release(&w);
    Py_RETURN_TRUE;
decline:
    own_release(&w);
    Py_RETURN_FALSE;
fail:
    own_release(&w);
    return NULL;
}

static PyObject *ds_join_py(DirectStep *self, PyObject *unused)
{
    if (self->pending && ds_join(self) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *ds_set_async(DirectStep *self, PyObject *on_obj)
{
    int on = PyObject_IsTrue(on_obj);
    if (on < 0)
        return NULL;
    if (on && self->step_fn == NULL) {
        PyErr_SetString(PyExc_ValueError,
                        "direct_step.set_async: built without the mj_step address");
        return NULL;
    }
    int prev = self->async_on;
    if (!on && self->pending && ds_join(self) < 0)
        return NULL;
    self->async_on = on;
    return PyBool_FromLong(prev);
}

static PyObject *ds_get_pending(DirectStep *self, void *closure)
{
    return PyBool_FromLong(self->pending != 0);
}

static PyObject *ds_get_async_capable(DirectStep *self, void *closure)
{
    return PyBool_FromLong(self->step_fn != NULL);
}

static PyGetSetDef ds_getset[] = {
    {"pending", (getter)ds_get_pending, NULL,
     "True while this plant's last mj_step is still running on the worker.", NULL},
    {"async_capable", (getter)ds_get_async_capable, NULL,
     "True if built with the mj_step address (set_async can be turned on).", NULL},
    {NULL, NULL, NULL, NULL, NULL}};

static PyMethodDef ds_methods[] = {
    {"run", (PyCFunction)ds_run, METH_O,
     "run(t0_us) -> True after the plant's whole millisecond, False (nothing changed) when "
     "the fused step does not apply."},
    {"join", (PyCFunction)ds_join_py, METH_NOARGS,
     "join(): wait for the step in flight, if any, and make its IMU sample."},
    {"set_async", (PyCFunction)ds_set_async, METH_O,
     "set_async(on) -> previous: post mj_step to the physics worker (on) or run it in the "
     "call (off; joins first)."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject DirectStepType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "sim_hil._accel.DirectStep",
    .tp_basicsize = sizeof(DirectStep),
    .tp_dealloc = (destructor)ds_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The fused millisecond of a robot plant on direct CAN (accel.direct_step).",
    .tp_methods = ds_methods,
    .tp_getset = ds_getset,
};

/* The fast table of a DirectStep: the bank, each bus's timing and every C610 of the plans,
 * each with the names the step uses.  The plant, the IMU and the ports stay out: Python code
 * reads them every tick (Plant.step, the firmware's send/recv/read), and a materialised
 * instance dict would slow those reads down more than the step gains. */
static int ds_fast_table(DirectStep *ds)
{
    PyObject *bank_names[] = {s_current_a, s_u1, s_td, s_extra, s_setpoint_a, s_enabled,
                              s_params, s_mean_current_a, s_drive_torque_nm,
                              s_friction_level_nm, s_power_w, NULL};
    PyObject *timing_names[] = {s_pending, s_in_flight, s_free_us, s_window_us, s_window_start,
                                s_us_per_bit, s_drop_rate, s_rng, s_frames, s_bits, s_busy_us,
                                s_late_frames, s_dropped_frames, s_last_window_load,
                                s_peak_window_load, s_t_us, NULL};
    PyObject *c610_names[] = {str_last_count, str_setpoint_ma, str_commands, NULL};
    if (ft_add(&ds->ft, ds->bank, bank_names) < 0)
        return -1;
    for (Py_ssize_t b = 0; b < ds->n_bus; b++) {
        if (ft_add(&ds->ft, PyList_GET_ITEM(ds->timings, b), timing_names) < 0)
            return -1;
        PyObject *plan = PyList_GET_ITEM(ds->bus_fb, b);
        if (!PyList_Check(plan))
            continue;
        for (Py_ssize_t i = 0; i < PyList_GET_SIZE(plan); i++) {
            PyObject *e = PyList_GET_ITEM(plan, i);
            if (PyTuple_Check(e) && PyTuple_GET_SIZE(e) >= 2
                && ft_add(&ds->ft, PyTuple_GET_ITEM(e, 1), c610_names) < 0)
                return -1;
        }
    }
    return 0;
}

static int get_view(PyObject *o, Py_buffer *view, int writable, Py_ssize_t n, const char *what)
{
    if (PyObject_GetBuffer(o, view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_FORMAT
                                        | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0
        || view->len != n * 8) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "direct_step: %s must be %zd contiguous float64", what, n);
        return -1;
    }
    return 0;
}

/* direct_step(plant, q, dq, ctrl, frictionloss, imu_view, mj_step, model, data, imu, bank,
 *             ports, timings, fb_min, bus_fb, memo, cmd_sink, routes, dt_s, max_ma, signs,
 *             step_us) -> DirectStep */
static PyObject *py_direct_step(PyObject *self_mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 22 && nargs != 25) {
        PyErr_SetString(PyExc_TypeError, "direct_step takes 22 or 25 arguments");
        return NULL;
    }
    /* optional: the addresses of libmujoco's mj_step and of the raw mjModel / mjData (the
     * asynchronous step; 0: none) */
    void *addr[3] = {NULL, NULL, NULL};
    for (int i = 0; nargs == 25 && i < 3; i++) {
        addr[i] = PyLong_AsVoidPtr(args[22 + i]);
        if (addr[i] == NULL && PyErr_Occurred())
            return NULL;
    }
    if ((addr[0] == NULL) != (addr[1] == NULL) || (addr[0] == NULL) != (addr[2] == NULL)) {
        PyErr_SetString(PyExc_ValueError,
                        "direct_step: mj_step, model and data addresses: all or none");
        return NULL;
    }
    PyObject *signs = args[20];
    if (!PyList_Check(signs) || PyList_GET_SIZE(signs) < 1
        || PyList_GET_SIZE(signs) > DS_MAX_MOTORS) {
        PyErr_Format(PyExc_ValueError, "direct_step: signs must be a list of 1..%d floats",
                     DS_MAX_MOTORS);
        return NULL;
    }
    Py_ssize_t n = PyList_GET_SIZE(signs);
    PyObject *lists[5] = {args[11], args[12], args[13], args[14], args[17]};
    for (int i = 0; i < 5; i++) {
        if (!PyList_Check(lists[i]) || PyList_GET_SIZE(lists[i]) != PyList_GET_SIZE(args[11])) {
            PyErr_SetString(PyExc_ValueError,
                            "direct_step: ports, timings, fb_min, bus_fb and routes must be "
                            "lists of one entry per bus");
            return NULL;
        }
    }
    if (PyList_GET_SIZE(args[11]) > DS_MAX_BUSES) {
        PyErr_Format(PyExc_ValueError, "direct_step: at most %d buses", DS_MAX_BUSES);
        return NULL;
    }
    if (!PyList_Check(args[15])) {
        PyErr_SetString(PyExc_TypeError, "direct_step: memo must be a list");
        return NULL;
    }
    if (!PyCallable_Check(args[6])) {
        PyErr_SetString(PyExc_TypeError, "direct_step: mj_step must be callable");
        return NULL;
    }
    DirectStep *ds = PyObject_New(DirectStep, &DirectStepType);
    if (ds == NULL)
        return NULL;
    ds->n_views = 0;
    ds->ft.n = 0;
    for (int k = 0; k < DS_MAX_MOTORS; k++) {
        ds->cmemo[k].key = -1;
        ds->cmemo[k].nb = 0;
        ds->cmemo[k].fr = NULL;
    }
    for (int b = 0; b < DS_MAX_BUSES; b++)
        ds->to_fw[b] = NULL;
    ds->prev_joint = NULL;
    ds->step_fn = (pw_step_fn)addr[0];
    ds->m_raw = addr[1];
    ds->d_raw = addr[2];
    ds->async_on = 0;
    ds->pending = 0;
    for (int b = 0; b < DS_MAX_BUSES; b++)
        for (int i = 0; i < CMD_MEMO; i++)
            ds->cmdm[b][i].id = -1;
    PyObject **refs[] = {&ds->plant, &ds->bank, &ds->imu, &ds->mj_step, &ds->model, &ds->data,
                         &ds->ports, &ds->timings, &ds->fb_min, &ds->bus_fb, &ds->memo,
                         &ds->cmd_sink, &ds->routes, &ds->dt_s, &ds->max_ma, &ds->signs,
                         &ds->step_us};
    const int idx[] = {0, 10, 9, 6, 7, 8, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21};
    for (size_t i = 0; i < sizeof(refs) / sizeof(refs[0]); i++) {
        Py_INCREF(args[idx[i]]);
        *refs[i] = args[idx[i]];
    }
    ds->n = n;
    ds->n_bus = PyList_GET_SIZE(args[11]);
    ds->ft.n = 0;
    if (ds_fast_table(ds) < 0)
        goto fail;
    for (Py_ssize_t b = 0; b < ds->n_bus; b++)
        if ((ds->to_fw[b] = PyList_New(0)) == NULL)
            goto fail;
    for (Py_ssize_t k = 0; k < n; k++)
        if (as_double(PyList_GET_ITEM(signs, k), &ds->sign_d[k]) < 0)
            goto fail;
    if (get_view(args[1], &ds->q, 0, n, "q") < 0)
        goto fail;
    ds->n_views++;
    if (get_view(args[2], &ds->dq, 0, n, "dq") < 0)
        goto fail;
    ds->n_views++;
    if (get_view(args[3], &ds->ctrl, 1, n, "ctrl") < 0)
        goto fail;
    ds->n_views++;
    if (get_view(args[4], &ds->fric, 1, n, "frictionloss") < 0)
        goto fail;
    ds->n_views++;
    if (get_view(args[5], &ds->imu_view, 0, 10, "imu_view") < 0)
        goto fail;
    ds->n_views++;
    return (PyObject *)ds;
fail:
    Py_DECREF(ds);
    return NULL;
}

/* ---- the lockstep host's TELEMETRY frame check ------------------------------------------- */
/* CRC-32 (IEEE 802.3, reflected, as zlib/binascii.crc32), table built at import. */
static uint32_t CRC32_TAB[256];

static void build_crc32_table(void)
{
    for (uint32_t i = 0; i < 256; i++) {
        uint32_t c = i;
        for (int k = 0; k < 8; k++)
            c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
        CRC32_TAB[i] = c;
    }
}

static uint32_t crc32_raw(const unsigned char *p, Py_ssize_t n)
{
    uint32_t c = 0xFFFFFFFFu;
    for (Py_ssize_t i = 0; i < n; i++)
        c = CRC32_TAB[(c ^ p[i]) & 0xFF] ^ (c >> 8);
    return c ^ 0xFFFFFFFFu;
}

#define FB_MAX_BODY 4096

/* frame_body(data, body_len, max_stuffed, crc_residue, f32_start, f32_end) -> None or
 * (body, finite); see sim_hil.accel.frame_body. */
static PyObject *py_frame_body(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "frame_body takes 6 arguments");
        return NULL;
    }
    if (!PyBytes_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError, "frame_body: data must be bytes");
        return NULL;
    }
    Py_ssize_t body_len = PyLong_AsSsize_t(args[1]);
    Py_ssize_t max_stuffed = PyLong_AsSsize_t(args[2]);
    long long residue = PyLong_AsLongLong(args[3]);
    Py_ssize_t f0 = PyLong_AsSsize_t(args[4]), f1 = PyLong_AsSsize_t(args[5]);
    if ((body_len == -1 || max_stuffed == -1 || residue == -1 || f0 == -1 || f1 == -1)
        && PyErr_Occurred())
        return NULL;
    if (body_len < 0 || body_len > FB_MAX_BODY || f0 < 0 || f1 < f0 || f1 > body_len
        || (f1 - f0) % 4 != 0) {
        PyErr_Format(PyExc_ValueError,
                     "frame_body: need 0 <= f32_start <= f32_end <= body_len <= %d and whole "
                     "float32 fields, got body_len=%zd f32=[%zd, %zd)", FB_MAX_BODY, body_len,
                     f0, f1);
        return NULL;
    }
    const unsigned char *d = (const unsigned char *)PyBytes_AS_STRING(args[0]);
    const Py_ssize_t n = PyBytes_GET_SIZE(args[0]);
    /* one whole frame: a flag, no flag inside, a flag at the end, not oversize */
    if (n < 3 || d[0] != 0x7E || d[n - 1] != 0x7E || n - 2 > max_stuffed)
        Py_RETURN_NONE;
    if (memchr(d + 1, 0x7E, (size_t)(n - 2)) != NULL)
        Py_RETURN_NONE;
    const unsigned char *seg = d + 1;
    const Py_ssize_t m = n - 2;
    PyObject *body;
    if (memchr(seg, 0x7D, (size_t)m) == NULL) {
        if (m != body_len)
            Py_RETURN_NONE;
        body = PyBytes_FromStringAndSize((const char *)seg, m);
        if (body == NULL)
            return NULL;
    } else {
        /* framing.unstuff: every escape followed by 0x5D or 0x5E, else not a frame */
        unsigned char buf[FB_MAX_BODY];
        Py_ssize_t k = 0;
        for (Py_ssize_t i = 0; i < m; i++) {
            unsigned char c = seg[i];
            if (c == 0x7D) {
                if (i + 1 >= m || (seg[i + 1] != 0x5D && seg[i + 1] != 0x5E))
                    Py_RETURN_NONE;
                c = seg[++i] ^ 0x20;
            }
            if (k >= body_len)
                Py_RETURN_NONE;          /* longer than a TELEMETRY body */
            buf[k++] = c;
        }
        if (k != body_len)
            Py_RETURN_NONE;
        body = PyBytes_FromStringAndSize((const char *)buf, k);
        if (body == NULL)
            return NULL;
    }
    const unsigned char *b = (const unsigned char *)PyBytes_AS_STRING(body);
    if ((long long)crc32_raw(b, body_len) != residue) {
        Py_DECREF(body);
        Py_RETURN_NONE;
    }
    /* NaN or infinity: a float32 (little-endian) whose exponent bits are all ones */
    int finite = 1;
    for (Py_ssize_t o = f0; o < f1; o += 4) {
        if ((b[o + 3] & 0x7F) == 0x7F && (b[o + 2] & 0x80)) {
            finite = 0;
            break;
        }
    }
    PyObject *res = PyTuple_New(2);
    if (res == NULL) {
        Py_DECREF(body);
        return NULL;
    }
    PyTuple_SET_ITEM(res, 0, body);
    PyObject *fin = finite ? Py_True : Py_False;
    Py_INCREF(fin);
    PyTuple_SET_ITEM(res, 1, fin);
    return res;
}

/* ---- the firmware's CAN send on a direct port ----------------------------------------------- */
/* port_sender(port, slow) -> a callable for port.send: DirectPort.send's common case (an int
 * ID 0..0x7FF, bytes of at most 8, room in port.tx: append (can_id, data), True) in C, and
 * everything else (checks that copy or refuse, a full queue) by slow(can_id, data), the
 * Python method itself. port.tx and port.tx_capacity are looked up on every call. */
typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    PyObject *port, *slow, *dict;     /* dict: the port's instance dict */
} PortSender;

static PyObject *s_tx_capacity;

static void psend_dealloc(PortSender *self)
{
    Py_CLEAR(self->port);
    Py_CLEAR(self->slow);
    Py_CLEAR(self->dict);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *psend_vectorcall(PyObject *callable, PyObject *const *args, size_t nargsf,
                                  PyObject *kwnames)
{
    PortSender *self = (PortSender *)callable;
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (nargs == 2 && kwnames == NULL && PyLong_CheckExact(args[0])
        && PyBytes_CheckExact(args[1]) && PyBytes_GET_SIZE(args[1]) <= 8) {
        long id = PyLong_AsLong(args[0]);
        if (id >= 0 && id <= 0x7FF) {
            PyObject *d = self->dict;
            PyObject *tx = PyDict_GetItemWithError(d, s_tx);
            PyObject *cap = tx != NULL ? PyDict_GetItemWithError(d, s_tx_capacity) : NULL;
            if (tx != NULL && cap != NULL && PyList_CheckExact(tx) && PyLong_CheckExact(cap)) {
                Py_ssize_t c = PyLong_AsSsize_t(cap);
                if (c == -1 && PyErr_Occurred())
                    return NULL;
                if (PyList_GET_SIZE(tx) < c) {
                    PyObject *fr = PyTuple_Pack(2, args[0], args[1]);
                    if (fr == NULL)
                        return NULL;
                    int rc = PyList_Append(tx, fr);
                    Py_DECREF(fr);
                    if (rc < 0)
                        return NULL;
                    Py_RETURN_TRUE;
                }
            }
            if (PyErr_Occurred())
                return NULL;
        } else if (id == -1 && PyErr_Occurred()) {
            PyErr_Clear();           /* (the slow path words the error) */
        }
    }
    return PyObject_Vectorcall(self->slow, args, nargsf, kwnames);
}

static PyObject *psend_call(PyObject *self, PyObject *args, PyObject *kw)
{
    return PyVectorcall_Call(self, args, kw);
}

static PyTypeObject PortSenderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "sim_hil._accel.PortSender",
    .tp_basicsize = sizeof(PortSender),
    .tp_dealloc = (destructor)psend_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_vectorcall_offset = offsetof(PortSender, vectorcall),
    .tp_call = psend_call,
    .tp_doc = "DirectPort.send's common case in C (see sim_hil.accel.port_sender).",
};

static PyObject *py_port_sender(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2 || !PyCallable_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError, "port_sender(port, slow): slow must be callable");
        return NULL;
    }
    /* tx and tx_capacity must be plain instance attributes (read from the instance dict) */
    PyTypeObject *tp = Py_TYPE(args[0]);
    PyObject *names[2] = {s_tx, s_tx_capacity};
    int ok = tp->tp_getattro == PyObject_GenericGetAttr
             && tp->tp_setattro == PyObject_GenericSetAttr && tp->tp_dictoffset != 0;
    for (int i = 0; ok && i < 2; i++) {
        PyObject *attr = _PyType_Lookup(tp, names[i]);
        if (attr != NULL && Py_TYPE(attr)->tp_descr_set != NULL)
            ok = 0;
    }
    if (!ok) {
        PyErr_SetString(PyExc_TypeError,
                        "port_sender: tx and tx_capacity must be plain instance attributes");
        return NULL;
    }
    PyObject *dict = PyObject_GenericGetDict(args[0], NULL);
    if (dict == NULL)
        return NULL;
    if (!PyDict_CheckExact(dict)) {
        Py_DECREF(dict);
        PyErr_SetString(PyExc_TypeError, "port_sender: the port's __dict__ is not a dict");
        return NULL;
    }
    PortSender *ps = PyObject_New(PortSender, &PortSenderType);
    if (ps == NULL) {
        Py_DECREF(dict);
        return NULL;
    }
    ps->dict = dict;
    ps->vectorcall = psend_vectorcall;
    Py_INCREF(args[0]);
    ps->port = args[0];
    Py_INCREF(args[1]);
    ps->slow = args[1];
    return (PyObject *)ps;
}

static PyObject *py_async_stats(PyObject *self, PyObject *unused)
{
    return Py_BuildValue("{s:K,s:K,s:K,s:K,s:k,s:i}", "posts", PW.posts, "steals", PW.steals,
                         "stalls", PW.stalls, "backoffs", PW.backoffs, "backoff_left",
                         PW.backoff_left, "worker", PW.started);
}

static PyObject *py_async_reset(PyObject *self, PyObject *unused)
{
    pw_finish(0);
    PW.window_posts = PW.window_steals = 0;
    PW.backoff_left = 0;
    PW.backoff_len = PW_BACKOFF_MIN;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"frame_bits", (PyCFunction)(void (*)(void))py_frame_bits, METH_FASTCALL,
     "frame_bits(can_id, data) -> bits on the wire of a standard data frame (0..8 bytes)."},
    {"feedback_values", (PyCFunction)(void (*)(void))py_feedback_values, METH_FASTCALL,
     "feedback_values(sign, mount_rad, q, dq, current_a) -> (count, rpm, mA) of a C610."},
    {"bus_stream", (PyCFunction)(void (*)(void))py_bus_stream, METH_FASTCALL,
     "One bus's millisecond streamed in arbitration order (see sim_hil.accel.bus_stream)."},
    {"apply_commands", (PyCFunction)(void (*)(void))py_apply_commands, METH_FASTCALL,
     "Command frames reaching the C610s (see sim_hil.accel.apply_commands)."},
    {"bank_advance", (PyCFunction)(void (*)(void))py_bank_advance, METH_FASTCALL,
     "One step of the M2006 current loops (see sim_hil.accel.bank_advance)."},
    {"put_f64", (PyCFunction)(void (*)(void))py_put_f64, METH_FASTCALL,
     "put_f64(buffer, values): buffer[:] = values for a C-contiguous float64 buffer."},
    {"direct_step", (PyCFunction)(void (*)(void))py_direct_step, METH_FASTCALL,
     "The fused millisecond of a robot plant on direct CAN (see sim_hil.accel.direct_step)."},
    {"port_sender", (PyCFunction)(void (*)(void))py_port_sender, METH_FASTCALL,
     "port_sender(port, slow) -> DirectPort.send's common case in C, else slow(can_id, data) "
     "(see sim_hil.accel.port_sender)."},
    {"async_stats", (PyCFunction)py_async_stats, METH_NOARGS,
     "async_stats() -> the physics worker's counters: posts, steals (run by the joiner), "
     "stalls (a join waited over 100 us), backoffs, backoff_left, worker (the thread "
     "exists)."},
    {"async_reset", (PyCFunction)py_async_reset, METH_NOARGS,
     "async_reset(): forget the contention window and any backoff (for tests)."},
    {"frame_body", (PyCFunction)(void (*)(void))py_frame_body, METH_FASTCALL,
     "frame_body(data, body_len, max_stuffed, crc_residue, f32_start, f32_end) -> None or "
     "(body, finite) (see sim_hil.accel.frame_body)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moduledef = {PyModuleDef_HEAD_INIT, "sim_hil._accel",
                                       "Compiled kernels of the emulator plant.", -1, methods};

PyMODINIT_FUNC PyInit__accel(void)
{
    /* The same constants as sim_hil.c610_virtual, computed the same way. */
    const double two_pi = 2.0 * 3.141592653589793;
    COUNTS_PER_OUTPUT_RAD = 36.0 * 8192 / two_pi;
    RPM_PER_OUTPUT_RAD_S = 36.0 * 60.0 / two_pi;
    /* (robot.MOTOR_TORQUE_CONSTANT_NM_PER_A, robot.GEARBOX_STIFFNESS_NM_PER_RAD) */
    WINDUP_COUNTS_PER_A = COUNTS_PER_OUTPUT_RAD * 36.0 * 0.0069 / 2000.0;
    build_tables();
    build_crc32_table();
    str_last_count = PyUnicode_InternFromString("_last_count");
    str_setpoint_ma = PyUnicode_InternFromString("setpoint_ma");
#define INTERN(var, text)                                   \
    if ((var = PyUnicode_InternFromString(text)) == NULL)   \
        return NULL;
    INTERN(s_window_start, "_window_start");
    INTERN(s_us_per_bit, "us_per_bit");
    INTERN(s_window_us, "window_us");
    INTERN(s_drop_rate, "drop_rate");
    INTERN(s_rng, "_rng");
    INTERN(s_random, "random");
    INTERN(s_free_us, "_free_us");
    INTERN(s_frames, "frames");
    INTERN(s_bits, "bits");
    INTERN(s_busy_us, "busy_us");
    INTERN(s_late_frames, "late_frames");
    INTERN(s_dropped_frames, "dropped_frames");
    INTERN(s_last_window_load, "last_window_load");
    INTERN(s_peak_window_load, "peak_window_load");
    INTERN(s_t_us, "_t_us");
    INTERN(s_pending, "_pending");
    INTERN(s_in_flight, "_in_flight");
    INTERN(s_tx, "tx");
    INTERN(s_rx, "rx");
    INTERN(s_rx_capacity, "rx_capacity");
    INTERN(s_tx_capacity, "tx_capacity");
    INTERN(s_rx_overflow, "rx_overflow");
    INTERN(s_clear, "clear");
    INTERN(s_extend, "extend");
    INTERN(s_popleft, "popleft");
    INTERN(s_current_a, "current_a");
    INTERN(s_mean_current_a, "mean_current_a");
    INTERN(s_drive_torque_nm, "drive_torque_nm");
    INTERN(s_friction_level_nm, "friction_level_nm");
    INTERN(s_power_w, "power_w");
    INTERN(s_setpoint_a, "setpoint_a");
    INTERN(s_td, "_td");
    INTERN(s_u1, "_u1");
    INTERN(s_extra, "_extra");
    INTERN(s_enabled, "enabled");
    INTERN(s_params, "_params");
    INTERN(s_advance, "_advance");
    INTERN(s_unknown_frames, "unknown_frames");
    INTERN(s_steps, "steps");
    INTERN(s_failed, "failed");
    INTERN(s_noise, "noise");
    INTERN(s_update_list, "update_list");
    INTERN(s_sample, "sample");
    INTERN(s_orientation_wxyz, "orientation_wxyz");
    INTERN(s_samples, "samples");
    INTERN(s_new, "_new");
#undef INTERN
    str_commands = PyUnicode_InternFromString("commands");
    if (str_last_count == NULL || str_setpoint_ma == NULL || str_commands == NULL)
        return NULL;
    if (PyType_Ready(&DirectStepType) < 0 || PyType_Ready(&PortSenderType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (m == NULL)
        return NULL;
    /* accel.py checks these against sim_hil.c610_virtual before using this module */
    if (PyModule_AddObject(m, "COUNTS_PER_OUTPUT_RAD",
                           PyFloat_FromDouble(COUNTS_PER_OUTPUT_RAD)) < 0
        || PyModule_AddObject(m, "RPM_PER_OUTPUT_RAD_S",
                              PyFloat_FromDouble(RPM_PER_OUTPUT_RAD_S)) < 0
        || PyModule_AddObject(m, "WINDUP_COUNTS_PER_A",
                              PyFloat_FromDouble(WINDUP_COUNTS_PER_A)) < 0
        || PyModule_AddIntConstant(m, "COUNTS_PER_TURN", (long)COUNTS_PER_TURN) < 0
        || PyModule_AddIntConstant(m, "MAX_STREAM_CMDS", MAX_STREAM_CMDS) < 0
        || PyModule_AddStringConstant(m, "SOURCE_SHA256", ACCEL_SOURCE_SHA256) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
