"""Motion-command validation: the quick accept test (all of a command's values against
their bounds in one pass, ``kernels.first_outside``) only ever lets through what the
exact per-element scans accept, and takes every valid command.

``Core.on_command`` answers a valid command (as the link decodes it: a
``link.DecodedCommand`` slot) from the one-pass bounds test and falls back to the exact
scans (which find and describe the first violation) otherwise. Pinned here
against a reference written from the rules (bounds, field order, NACK texts), on edge
values (exact bounds, the next float beyond, -0.0, NaN, inf) and random commands, in both
interpreters.
"""
import math

from _fw_fakes import Rig
from firmware_py import config as config_mod
from firmware_py import core as core_mod
from firmware_py import kernels, robot

ERR_OUT_OF_RANGE = 3
INF = float("inf")
NAN = float("nan")
JPD_FIELDS = ("q_ref", "dq_ref", "kp", "kd", "tau_ff")
CART_FIELDS = ("r_ref", "v_ref", "f_ff", "kp", "kd")


class Fields:
    """A command's fields as tuples, for the reference rules."""

    def __init__(self, msg_id, **fields):
        self.msg_id = msg_id
        for k in fields:
            setattr(self, k, tuple(fields[k]))


def _slot(core, msg_id, **fields):
    """The link's spare slot of message ``msg_id`` holding ``fields`` (as the decoder
    leaves a frame for on_command; NaN and values no float32 holds reach it here, as they
    cannot through the link)."""
    m = core.link.commands[msg_id].spare
    for k in fields:
        view = getattr(m, k)
        v = fields[k]
        assert len(v) == len(view), k
        for i in range(len(v)):
            view[i] = v[i]
    return m


def _quick_accepts(core, m):
    """The one-pass bounds test of on_command says "valid"."""
    lo, hi = {0x10: (core_mod._TORQUE_LO, core_mod._TORQUE_HI),
              0x11: (core._jpd_lo, core._jpd_hi),
              0x12: (core._cart_lo, core._cart_hi)}[m.msg_id]
    return kernels.first_outside(m.values, lo, hi, m.nvalues) < 0


class Lcg:
    def __init__(self, seed):
        self.x = seed

    def u(self):
        self.x = (self.x * 1103515245 + 12345) & 0x7FFFFFFF
        return self.x / 2147483648.0

    def pick(self, seq):
        return seq[int(self.u() * len(seq)) % len(seq)]


def _fmt(v):
    return config_mod.fmt_value(v)


def _scan(name, v, lo, hi, lo_txt="", hi_txt=""):
    """Reference: NACK of the first element outside [lo_i, hi_i] (NaN is outside nothing)."""
    for i in range(12):
        a = lo[i] if isinstance(lo, (list, tuple)) else lo
        b = hi[i] if isinstance(hi, (list, tuple)) else hi
        x = v[i]
        if x < a:
            return ERR_OUT_OF_RANGE, ("%s[%d]=%s < %s%s" % (name, i, _fmt(x), lo_txt, _fmt(a)))[:32]
        if x > b:
            return ERR_OUT_OF_RANGE, ("%s[%d]=%s > %s%s" % (name, i, _fmt(x), hi_txt, _fmt(b)))[:32]
    return None


# q_ref within four rotor counts (2 pi / (8192 * 36) rad each) beyond a joint limit is
# accepted and clamped to the limit; farther out it is refused
Q_TOL = 4 * 2 * math.pi / (8192 * 36)


def _scan_q(m, cfg):
    """Reference for q_ref: NACK of the first element beyond a limit by more than Q_TOL
    (the NACK names the limit itself)."""
    for i in range(12):
        x = m.q_ref[i]
        if x < cfg.q_min[i] - Q_TOL:
            return ERR_OUT_OF_RANGE, ("q_ref[%d]=%s < q_min %s" % (
                i, _fmt(x), _fmt(cfg.q_min[i])))[:32]
        if x > cfg.q_max[i] + Q_TOL:
            return ERR_OUT_OF_RANGE, ("q_ref[%d]=%s > q_max %s" % (
                i, _fmt(x), _fmt(cfg.q_max[i])))[:32]
    return None


def ref_q_applied(cfg, m):
    """The q_ref target an accepted JOINT_PD puts in force: clamped to the limits."""
    return [min(max(m.q_ref[i], cfg.q_min[i]), cfg.q_max[i]) for i in range(12)]


def ref_jpd(cfg, m):
    return (_scan_q(m, cfg)
            or _scan("dq_ref", m.dq_ref, -robot.MAX_OUTPUT_SPEED_RAD_S, robot.MAX_OUTPUT_SPEED_RAD_S)
            or _scan("kp", m.kp, 0.0, cfg.kp_max)
            or _scan("kd", m.kd, 0.0, cfg.kd_max)
            or _scan("tau_ff", m.tau_ff, -4.0, 4.0))


def ref_cart(cfg, m):
    for leg in range(4):
        o = robot.LEG_ORIGINS_M[leg]
        b = 3 * leg
        d2 = ((m.r_ref[b] - o[0]) ** 2 + (m.r_ref[b + 1] - o[1]) ** 2
              + (m.r_ref[b + 2] - o[2]) ** 2)
        if d2 > 0.25 * 0.25:
            return ERR_OUT_OF_RANGE, "r_ref[%d]: reach %.3g m > 0.25" % (b, math.sqrt(d2))
    return (_scan("v_ref", m.v_ref, -10.0, 10.0)
            or _scan("f_ff", m.f_ff, -100.0, 100.0)
            or _scan("kp", m.kp, 0.0, cfg.cart_kp_max)
            or _scan("kd", m.kd, 0.0, cfg.cart_kd_max))


def _cut(r):
    return None if r is None else (r[0], r[1][:32])


def _armed():
    r = Rig()
    r.start()
    return r.core


def _next_up(x):
    """A float just above x (not exactly representable steps: close enough to test)."""
    return x + max(abs(x), 1.0) * 1e-12


def _edges(lo, hi):
    return (lo, hi, 0.5 * (lo + hi), _next_up(hi), lo - max(abs(lo), 1.0) * 1e-12, -0.0,
            hi * 3.0 + 1.0, NAN)


def _q_edges(lo, hi):
    """Joint limit edges: the plain ones, and around the clamp tolerance on both sides."""
    return _edges(lo, hi) + (lo - 0.5 * Q_TOL, hi + 0.5 * Q_TOL, lo - Q_TOL, hi + Q_TOL,
                             lo - Q_TOL * (1 + 1e-9), hi + Q_TOL * (1 + 1e-9),
                             lo - 2 * Q_TOL, hi + 2 * Q_TOL)


def _valid_jpd(cfg, rng):
    q = [cfg.q_min[j] + (cfg.q_max[j] - cfg.q_min[j]) * rng.u() for j in range(12)]
    return {"q_ref": q, "dq_ref": [20.0 * (rng.u() - 0.5) for _ in range(12)],
            "kp": [cfg.kp_max * rng.u() for _ in range(12)],
            "kd": [cfg.kd_max * rng.u() for _ in range(12)],
            "tau_ff": [8.0 * (rng.u() - 0.5) for _ in range(12)]}


def _valid_cart(cfg, rng):
    r = []
    for leg in range(4):
        o = robot.LEG_ORIGINS_M[leg]
        r.extend((o[0] + 0.1 * (rng.u() - 0.5), o[1] + 0.1 * (rng.u() - 0.5),
                  o[2] - 0.1 - 0.08 * rng.u()))
    return {"r_ref": r, "v_ref": [20.0 * (rng.u() - 0.5) for _ in range(12)],
            "f_ff": [200.0 * (rng.u() - 0.5) for _ in range(12)],
            "kp": [cfg.cart_kp_max * rng.u() for _ in range(12)],
            "kd": [cfg.cart_kd_max * rng.u() for _ in range(12)]}


def _check(core, mid, fields, ref, names, expect_mode):
    f = Fields(mid, **fields)
    m = _slot(core, mid, **fields)
    before = core.mode
    want = _cut(ref(core.config, f))
    got = core.on_command(m)
    if want is None:
        assert got == (0, ""), (names, fields, got)
        assert core.mode == expect_mode
        assert core.safety.cmd_age_us == 0
        if mid == 0x11 and not any(x != x for x in f.q_ref):   # (NaN: never from a link)
            applied = list(core._p_q)
            assert applied == ref_q_applied(core.config, f), (fields, applied)
    else:
        assert (got[0], got[1][:32]) == want, (fields, got, want)
        assert core.mode == before
    return want is None


def test_the_bounds_follow_the_schema_layout_and_the_config():
    core = _armed()
    cfg = core.config
    jpd = core.link.commands[0x11].spare
    assert jpd.nvalues == 60 and len(core._jpd_lo) == 60
    for j in range(12):
        assert core._jpd_lo[j] == cfg.q_min[j] and core._jpd_hi[j] == cfg.q_max[j]
        assert core._jpd_lo[24 + j] == 0.0 and core._jpd_hi[24 + j] == cfg.kp_max
        assert core._cart_hi[48 + j] == cfg.cart_kd_max
        o = robot.LEG_ORIGINS_M[j // 3]
        assert core._cart_lo[j] == o[j % 3] - core_mod.REACH_BOX_HALF_M[j % 3]
    # every field view is its part of ``values``, in schema order
    jpd.kd[4] = 1.25
    assert jpd.values[36 + 4] == 1.25


def test_valid_random_commands_take_the_quick_path_and_are_accepted():
    core = _armed()
    cfg = core.config
    rng = Lcg(7)
    for _ in range(150):
        f = _valid_jpd(cfg, rng)
        assert _quick_accepts(core, _slot(core, 0x11, **f))
        assert _check(core, 0x11, f, ref_jpd, JPD_FIELDS, 3)
        c = _valid_cart(cfg, rng)
        assert _quick_accepts(core, _slot(core, 0x12, **c))
        assert _check(core, 0x12, c, ref_cart, CART_FIELDS, 4)
        t = [8.0 * (rng.u() - 0.5) for _ in range(12)]
        assert _quick_accepts(core, _slot(core, 0x10, tau=t))
        assert _check(core, 0x10, {"tau": t}, lambda cfg, m: _scan("tau", m.tau, -4.0, 4.0),
                      ("tau",), 2)


def test_edge_values_in_every_element_match_the_exact_rules():
    core = _armed()
    cfg = core.config
    rng = Lcg(11)
    n_ok = 0
    n_bad = 0
    jpd_bounds = (lambda j: (cfg.q_min[j], cfg.q_max[j]),
                  lambda j: (-robot.MAX_OUTPUT_SPEED_RAD_S, robot.MAX_OUTPUT_SPEED_RAD_S),
                  lambda j: (0.0, cfg.kp_max), lambda j: (0.0, cfg.kd_max),
                  lambda j: (-4.0, 4.0))
    for k in range(5):
        for j in range(12):
            lo, hi = jpd_bounds[k](j)
            for x in (_q_edges if k == 0 else _edges)(lo, hi):
                f = _valid_jpd(cfg, rng)
                f[JPD_FIELDS[k]][j] = x
                if rng.u() < 0.3:              # sometimes a second violation further on
                    k2 = rng.pick((0, 1, 2, 3, 4))
                    f[JPD_FIELDS[k2]][rng.pick(range(12))] = -1e6
                if _check(core, 0x11, f, ref_jpd, JPD_FIELDS, 3):
                    n_ok += 1
                else:
                    n_bad += 1
    cart_bounds = (None, (-10.0, 10.0), (-100.0, 100.0), (0.0, cfg.cart_kp_max),
                   (0.0, cfg.cart_kd_max))
    for k in range(1, 5):
        for j in range(12):
            lo, hi = cart_bounds[k]
            for x in _edges(lo, hi):
                c = _valid_cart(cfg, rng)
                c[CART_FIELDS[k]][j] = x
                if _check(core, 0x12, c, ref_cart, CART_FIELDS, 4):
                    n_ok += 1
                else:
                    n_bad += 1
    for x in _edges(-4.0, 4.0):
        t = [0.1] * 12
        t[rng.pick(range(12))] = x
        _check(core, 0x10, {"tau": t}, lambda cfg, m: _scan("tau", m.tau, -4.0, 4.0),
               ("tau",), 2)
    assert n_ok > 300 and n_bad > 300, (n_ok, n_bad)


def test_reach_near_and_beyond_the_sphere_and_the_quick_box():
    core = _armed()
    cfg = core.config
    rng = Lcg(5)
    half = core_mod.REACH_BOX_HALF_M
    assert half[0] ** 2 + half[1] ** 2 + half[2] ** 2 < 0.25 ** 2
    seen = [0, 0]
    for n in range(400):
        c = _valid_cart(cfg, rng)
        leg = n % 4
        o = robot.LEG_ORIGINS_M[leg]
        # a direction and a radius around the sphere (0.25 m) or the box's corner
        d = [rng.u() - 0.5, rng.u() - 0.5, rng.u() - 0.5]
        s = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2) or 1.0
        rad = rng.pick((0.2499999999, 0.25, 0.2500000001, 0.26, 0.1, 0.246, 1e3))
        corner = rng.u() < 0.25
        for k in range(3):
            if corner:                          # on the box's corners (quick test's edge)
                c["r_ref"][3 * leg + k] = o[k] + (half[k] if d[k] > 0 else -half[k])
            else:
                c["r_ref"][3 * leg + k] = o[k] + rad * d[k] / s
        if rng.u() < 0.1:
            c["r_ref"][3 * leg + n % 3] = NAN
        if _check(core, 0x12, c, ref_cart, CART_FIELDS, 4):
            seen[0] += 1
        else:
            seen[1] += 1
    assert seen[0] > 50 and seen[1] > 50, seen


def test_a_lowered_gain_cap_is_enforced_by_the_quick_path_too():
    core = _armed()
    rng = Lcg(3)
    f = _valid_jpd(core.config, rng)
    f["kp"] = [5.0] * 12
    assert _check(core, 0x11, f, ref_jpd, JPD_FIELDS, 3)
    cfg = core.config.copy()
    cfg.kp_max = 4.0
    core.apply_config(cfg)
    assert not _check(core, 0x11, f, ref_jpd, JPD_FIELDS, 3)
    got = core.on_command(_slot(core, 0x11, **f))
    assert got == (ERR_OUT_OF_RANGE, "kp[0]=5 > 4"), got
    c = _valid_cart(core.config, rng)
    c["kd"] = [50.0] * 12
    c["kd"][7] = 100.0
    assert _check(core, 0x12, c, ref_cart, CART_FIELDS, 4)
    cfg = core.config.copy()
    cfg.cart_kd_max = 99.5
    core.apply_config(cfg)
    assert core.on_command(_slot(core, 0x12, **c)) == (ERR_OUT_OF_RANGE, "kd[7]=100 > 99.5")


def test_q_ref_at_the_hard_stop_is_clamped_and_beyond_the_tolerance_refused():
    # "hold the pose you read" with the knees on their stops: telemetry reads the knee
    # 7.5e-6 rad past -2.88 (float32 of the measured angle)
    core = _armed()
    assert robot.Q_LIMIT_TOLERANCE_RAD == Q_TOL == core_mod.Q_LIMIT_TOLERANCE_RAD
    cfg = core.config
    rng = Lcg(21)
    f = _valid_jpd(cfg, rng)
    q = list(f["q_ref"])
    for leg in range(4):
        q[3 * leg + 2] = -2.88000750541687
    q[1] = cfg.q_max[1] + 0.9 * Q_TOL
    f["q_ref"] = q
    assert core.on_command(_slot(core, 0x11, **f)) == (0, "")
    applied = list(core._p_q)
    want = list(q)
    for leg in range(4):
        want[3 * leg + 2] = cfg.q_min[3 * leg + 2]      # -2.88 (as stored: float32)
    want[1] = cfg.q_max[1]
    assert applied == want, applied
    assert core.mode == 3
    # beyond the tolerance: refused as before, the clamped target stays in force
    g = dict(f)
    g["q_ref"] = list(q)
    g["q_ref"][5] = cfg.q_min[5] - 1.01 * Q_TOL
    got = core.on_command(_slot(core, 0x11, **g))
    assert got == (ERR_OUT_OF_RANGE, "q_ref[5]=-2.88009 < q_min -2.88"), got
    assert list(core._p_q) == want
    # a clamped command refused for another field writes nothing (the buffer in force
    # is the one a new clamp would write into)
    h = dict(f)
    h["q_ref"] = [cfg.q_min[j] - 0.5 * Q_TOL for j in range(12)]
    h["kd"] = [cfg.kd_max * 2] * 12
    assert core.on_command(_slot(core, 0x11, **h))[0] == ERR_OUT_OF_RANGE
    assert list(core._p_q) == want
    # a lowered limit is the one clamped to
    cfg2 = core.config.copy()
    cfg2.q_min[2] = -2.0
    core.apply_config(cfg2)
    k = dict(f)
    k["q_ref"] = list(f["q_ref"])
    k["q_ref"][2] = -2.0 - 0.5 * Q_TOL
    assert core.on_command(_slot(core, 0x11, **k)) == (0, "")
    assert core._p_q[2] == -2.0 and core._p_q[5] == cfg.q_min[5]


def test_a_refused_command_keeps_the_previous_one():
    core = _armed()
    rng = Lcg(9)
    f = _valid_jpd(core.config, rng)
    assert _check(core, 0x11, f, ref_jpd, JPD_FIELDS, 3)
    kept = core._p_q
    g = _valid_jpd(core.config, rng)
    g["tau_ff"][11] = 4.5
    assert core.on_command(_slot(core, 0x11, **g)) == (ERR_OUT_OF_RANGE, "tau_ff[11]=4.5 > 4")
    assert core._p_q is kept and core.mode == 3
    core.safety.disarm()
    assert core.on_command(_slot(core, 0x11, **f)) == (2, "not armed")
