"""Trot planner equivalence harness: the same randomised runs through two trees, every output
compared bit for bit.

    python tests/planner_equiv_compare.py --base /tmp/base_s3 [--steps 4000] [--seeds 3]
        [--mask-clamped]

``--base`` is a checkout of the reference tree (``git worktree add /tmp/base HEAD`` before
changing the planner). Each tree runs in its own subprocess (``sys.path`` = that tree first)
and writes one text line per event: every ``TrotPlanner.step`` output (all fields of
``PlannerOutput``, floats as ``float.hex``, container types kept), ``joint_targets`` of the
new output, of ``None`` (the latest) and of an older output, ``cartesian_targets``, the
planner's public state (tick, time, body height, level feet, last output), the outputs of
``reset`` and ``run``, ``clip``, and every exception (type, message, ``leg``/``target``).
The streams must be identical; the first difference is printed. With ``--mask-clamped``
the foot positions and joint angles of clamped legs (out of reach or beyond the joint
limits) are compared numerically instead and the largest difference printed, for a change
of how targets are moved onto the workspace.

Configurations: the defaults at 0.01 s and 0.001 s, the gait JSONs in ``gaits/`` (reference,
tuned Sprint, tuned Scramble) through ``GaitParams.planner_config``, every named gait
(trot, pace, bound, walk, pronk, stand, from_frequency), random gait tables and durations,
random alpha/beta/clearance/limits/stance, a perturbed geometry (origins, sides, leg
lengths, joint limits; a tree whose planner takes the leg dimensions from
``firmware_py.robot`` refuses it, written as one exception line), the perturbed joint
limits and speed bound alone, and strict configs (``clamp_unreachable=False``) driven out of
reach. Commands: random, changing at random intervals (new objects, equal-valued new
objects, the same object again, ``body_height`` None, values beyond the limits, zero and
non-zero tilt), with random ``reset(tick, body_height_m)`` calls in between.
"""
import argparse
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


# ---- serialisation ------------------------------------------------------------------------
def ser(x):
    """A canonical string of ``x``: floats as hex, ints, bools, None, tuples/lists (tagged)."""
    t = type(x)
    if t is float:
        return x.hex()
    if t is bool:
        return "T" if x else "F"
    if t is int:
        return "i%d" % x
    if x is None:
        return "N"
    if t is tuple or t is list or (isinstance(x, tuple) and hasattr(x, "_fields")):
        tag = {tuple: "t", list: "l"}.get(t, t.__name__)
        return tag + "(" + ",".join(ser(v) for v in x) + ")"
    name = t.__name__
    if name == "MotionCommand":
        return "MC(" + ",".join(ser(getattr(x, f)) for f in
                                ("vx", "vy", "yaw_rate", "body_height", "pitch", "roll")) + ")"
    if name == "PlannerOutput":
        return "PO(" + ",".join(ser(getattr(x, f)) for f in
                                ("tick", "time_s", "contacts", "foot_positions",
                                 "foot_velocities", "joint_angles", "clamped",
                                 "body_height_m", "command")) + ")"
    raise TypeError("cannot serialise %r (%s)" % (x, name))


#: Set by ``--mask-clamped`` (environment PLANNER_EQUIV_MASK=1 in the workers): the foot
#: positions and joint angles of clamped legs leave the exact stream and go to "CL" lines
#: of their own, which ``main`` compares numerically (see ``_clamped_lines``).
MASK = os.environ.get("PLANNER_EQUIV_MASK") == "1"
_clamped = []


def _masked(values, clamped, per_leg):
    """``values`` (per-leg tuples, or 3 floats per leg) with clamped legs' entries as "C";
    the removed floats are queued for a CL line."""
    out = []
    for leg in range(4):
        part = values[leg] if per_leg else values[3 * leg:3 * leg + 3]
        if clamped[leg]:
            _clamped.append(("pos" if per_leg else "q",) + tuple(part))
            out.append("C")
        else:
            out.append(ser(tuple(part)))
    return "m(" + ",".join(out) + ")"


def ser_out(o):
    """``ser`` of a PlannerOutput, clamped legs masked when MASK."""
    if not MASK:
        return ser(o)
    return "PO(" + ",".join((ser(o.tick), ser(o.time_s), ser(o.contacts),
                             _masked(o.foot_positions, o.clamped, True),
                             ser(o.foot_velocities),
                             _masked(o.joint_angles, o.clamped, False), ser(o.clamped),
                             ser(o.body_height_m), ser(o.command))) + ")"


def ser_targets(t, o):
    """``ser`` of joint or Cartesian targets of output ``o``, clamped legs masked when MASK."""
    if not MASK:
        return ser(t)
    first = _masked(t[0], o.clamped, type(t).__name__ == "CartesianTargets")
    return type(t).__name__ + "(" + first + "," + ser(t[1]) + ")"


def _writer(lines):
    """A line writer that puts queued CL lines right after the line that masked them."""
    def w(line):
        lines.append(line)
        while _clamped:
            kind, *values = _clamped.pop(0)
            lines.append("CL %s %s" % (kind, " ".join(repr(v) for v in values)))
    return w


def ser_exc(e):
    return "EXC %s %s leg=%s target=%s" % (type(e).__name__, e, ser(getattr(e, "leg", None)),
                                          ser(getattr(e, "target", None)))


# ---- configurations -----------------------------------------------------------------------
def _configs(rng, seed):
    """(label, PlannerConfig factory, strict?) list; factories run inside the worker tree."""
    from host_sdk.locomotion import GaitParams
    from host_sdk.planner import GaitConfig, PlannerConfig, RobotGeometry
    from host_sdk.planner import config as pc
    out = [("default", PlannerConfig()), ("dt0.001", PlannerConfig(dt_s=0.001))]
    for name in ("reference.json", "sprint_tuned.json", "scramble_tuned.json"):
        path = os.path.join(ROOT, "gaits", name)
        out.append((name, GaitParams.load(path).planner_config()))
    gaits = (GaitConfig.trot(), GaitConfig.pace(), GaitConfig.bound(), GaitConfig.walk(),
             GaitConfig.pronk(), GaitConfig.stand(), GaitConfig.trot(0.0, 0.09),
             GaitConfig.from_frequency("trot", 3.1, 0.55),
             GaitConfig.from_frequency("walk", 1.3, 0.8))
    for gi, g in enumerate(gaits):
        out.append(("gait%d-%s" % (gi, g.name),
                    PlannerConfig(gait=g, dt_s=rng.choice([0.01, 0.005]))))
    # random gait tables (every leg touches down at least once)
    for k in range(3):
        n = rng.randint(1, 6)
        rows = []
        for leg in range(4):
            row = [rng.randint(0, 1) for _ in range(n)]
            row[rng.randrange(n)] = 1
            rows.append(tuple(row))
        durs = [rng.choice([0.0, 0.02, 0.03, 0.05, 0.1, 0.13]) for _ in range(n)]
        for leg in range(4):                   # a stance phase of > 0 s per leg
            if not any(rows[leg][p] and durs[p] > 0 for p in range(n)):
                p = rows[leg].index(1)
                durs[p] = 0.04
        out.append(("rand-gait%d" % k,
                    PlannerConfig(gait=GaitConfig(tuple(rows), tuple(durs), "rand"),
                                  dt_s=rng.choice([0.01, 0.002]))))
    # random gains / limits / stance
    for k in range(3):
        stance = tuple((x + rng.uniform(-0.03, 0.03), y + rng.uniform(-0.02, 0.02), z)
                       for x, y, z in PlannerConfig().default_stance_m)
        out.append(("rand-params%d" % k, PlannerConfig(
            dt_s=rng.choice([0.01, 0.004, 0.02]), z_clearance_m=rng.uniform(0.0, 0.15),
            alpha=rng.uniform(0, 1), beta=rng.uniform(0, 1), default_stance_m=stance,
            body_height_m=rng.uniform(0.11, 0.16), max_vx_m_s=rng.uniform(0.0, 1.2),
            max_vy_m_s=rng.uniform(0.0, 0.8), max_yaw_rate_rad_s=rng.uniform(0.0, 3.0),
            max_pitch_rad=rng.uniform(0.0, 0.6), max_roll_rad=rng.uniform(0.0, 0.6),
            stance_z_time_constant_s=rng.uniform(0.005, 0.05),
            gait=GaitConfig.trot(rng.choice([0.0, rng.uniform(0.02, 0.08)]),
                                 rng.uniform(0.05, 0.2)))))
    # perturbed geometry (clamping happens often: tight joint limits, long/short legs)
    g0 = RobotGeometry()
    for k in range(2):
        kw = dict(
            leg_origins_m=tuple(tuple(v + rng.uniform(-0.01, 0.01) for v in o)
                                for o in g0.leg_origins_m),
            leg_sides=tuple(rng.choice([-1, 1]) if k else s for s in g0.leg_sides),
            abduction_offset_m=g0.abduction_offset_m * rng.uniform(0.5, 1.5),
            upper_leg_m=g0.upper_leg_m * rng.uniform(0.8, 1.2),
            lower_leg_m=g0.lower_leg_m * rng.uniform(0.8, 1.2),
            q_min_rad=tuple(v * rng.uniform(0.3, 1.0) for v in g0.q_min_rad),
            q_max_rad=tuple(v * rng.uniform(0.3, 1.0) for v in g0.q_max_rad),
            max_joint_speed_rad_s=rng.uniform(2.0, 30.0))
        # A tree whose planner takes the leg dimensions from the robot description refuses
        # the perturbed ones (written as an exception line); the limits alone still vary.
        for label, args in (("geometry%d" % k, kw),
                            ("limits%d" % k, {n: kw[n] for n in ("q_min_rad", "q_max_rad",
                                                                 "max_joint_speed_rad_s")})):
            try:
                out.append((label, PlannerConfig(geometry=RobotGeometry(**args),
                                                 z_clearance_m=0.12, max_pitch_rad=0.5,
                                                 max_roll_rad=0.5)))
            except Exception as e:               # noqa: BLE001
                out.append((label, e))
    # strict configs: unreachable targets raise
    out.append(("strict", PlannerConfig(clamp_unreachable=False)))
    geo = RobotGeometry(q_min_rad=tuple(0.6 * v for v in g0.q_min_rad),
                        q_max_rad=tuple(0.6 * v for v in g0.q_max_rad))
    out.append(("strict-tight", PlannerConfig(clamp_unreachable=False, geometry=geo,
                                              z_clearance_m=0.15, max_pitch_rad=0.7,
                                              max_roll_rad=0.7, max_vx_m_s=1.5)))
    assert pc.NUM_LEGS == 4
    return out


def _random_command(rng, cfg, MotionCommand):
    def val(limit):
        r = rng.random()
        if r < 0.15:
            return 0.0
        if r < 0.25:
            return rng.choice([-1.0, 1.0]) * limit * rng.uniform(1.0, 3.0)   # beyond the limit
        if r < 0.3:
            return rng.choice([-limit, limit])
        return rng.uniform(-limit, limit)
    tilt = rng.random() < 0.5
    h = None if rng.random() < 0.3 else rng.uniform(0.05, 0.25)
    return MotionCommand(vx=val(cfg.max_vx_m_s + 0.1), vy=val(cfg.max_vy_m_s + 0.1),
                         yaw_rate=val(cfg.max_yaw_rate_rad_s + 0.2), body_height=h,
                         pitch=val(cfg.max_pitch_rad + 0.05) if tilt else 0.0,
                         roll=val(cfg.max_roll_rad + 0.05) if tilt and rng.random() < 0.7
                         else 0.0)


class _Odd:
    """Not a number (a fixed repr, unlike object())."""

    def __repr__(self):
        return "<odd>"


def _command_cases(rng, MotionCommand, w, n):
    """MotionCommand construction from odd values: the stored fields (types included) or
    the exception."""
    import numpy as np
    odd = [0.0, -0.0, 1.0, -1.0, 0, 1, -3, True, False, None, "1.0", b"1", float("inf"),
           float("-inf"), float("nan"), 1e308, -1e308, 1.7e308, 5e-324, np.float64(0.25),
           np.float32(0.5), np.int64(2), np.float64("nan"), [1.0], _Odd()]
    fields = ("vx", "vy", "yaw_rate", "body_height", "pitch", "roll")
    for _ in range(n):
        kw = {}
        for f in fields:
            r = rng.random()
            if r < 0.4:
                continue
            kw[f] = rng.choice(odd) if r < 0.48 else rng.uniform(-2.0, 2.0)
        try:
            w("cmd %s" % ser(MotionCommand(**kw)))
        except Exception as e:                   # noqa: BLE001
            w(ser_exc(e) + " field=%s" % getattr(e, "field", None))


def _worker(seed, steps, out_path):
    import random

    from host_sdk.planner import MotionCommand, TrotPlanner
    rng = random.Random(seed)
    lines = []
    w = _writer(lines)
    _command_cases(rng, MotionCommand, w, steps)
    for label, cfg in _configs(rng, seed):
        w("CONFIG %s" % label)
        if isinstance(cfg, Exception):
            w(ser_exc(cfg))
            continue
        rng = random.Random("%d %s" % (seed, label))   # each config's run on its own
        p = TrotPlanner(cfg)
        w("init %s %s" % (ser_out(p.last_output), ser_targets(p.joint_targets(),
                                                               p.last_output)))
        cmd = _random_command(rng, cfg, MotionCommand)
        history = []
        for k in range(steps):
            r = rng.random()
            if r < 0.03:
                cmd = _random_command(rng, cfg, MotionCommand)
            elif r < 0.04:                       # equal value, new object
                cmd = MotionCommand(cmd.vx, cmd.vy, cmd.yaw_rate, cmd.body_height, cmd.pitch,
                                    cmd.roll)
            elif r < 0.05:
                cmd = cmd.mirrored()
            elif r < 0.052:
                try:
                    h = None if rng.random() < 0.5 else rng.uniform(0.05, 0.25)
                    p.reset(tick=rng.randrange(-50, 10 ** 6), body_height_m=h)
                    w("reset %s" % ser_out(p.last_output))
                except Exception as e:           # noqa: BLE001
                    w(ser_exc(e))
            elif r < 0.053:
                w("clip %s" % ser(p.clip(cmd)))
            try:
                if r > 0.995:
                    outs = p.run(cmd, rng.randint(0, 5))
                    w("run " + ";".join(ser_out(o) for o in outs))
                    out = p.last_output
                else:
                    out = p.step(cmd)
                    w("step %s" % ser_out(out))
            except Exception as e:               # noqa: BLE001
                w(ser_exc(e))
                w("state %d %s %s" % (p.tick, ser(p.body_height_m), ser(p.feet_level)))
                if rng.random() < 0.5:
                    p.reset(body_height_m=None)
                cmd = _random_command(rng, cfg, MotionCommand)
                continue
            w("jt %s" % ser_targets(p.joint_targets(out), out))
            if rng.random() < 0.1:
                w("jt-last %s" % ser_targets(p.joint_targets(), p.last_output))
                w("ct %s" % ser_targets(p.cartesian_targets(out), out))
                w("ct-last %s" % ser_targets(p.cartesian_targets(), p.last_output))
            if history and rng.random() < 0.05:
                old = history[rng.randrange(len(history))]
                w("jt-old %s" % ser_targets(p.joint_targets(old), old))
            if rng.random() < 0.02:
                history.append(out)
            if rng.random() < 0.02:
                w("state %d %s %s %s %s" % (p.tick, ser(p.time_s), ser(p.body_height_m),
                                            ser(p.feet_level), ser(p.last_output is out)))
    with open(out_path, "w") as f:
        f.write("\n".join(lines))
        f.write("\n")


def _run_tree(tree, seed, steps, out_path, mask):
    env = dict(os.environ)
    env["PYTHONPATH"] = tree
    env["PLANNER_EQUIV_MASK"] = "1" if mask else "0"
    code = ("import sys; sys.path.insert(0, %r); sys.path.insert(1, %r); "
            "import planner_equiv_compare as m; "
            "assert m.__file__ and True; "
            "import host_sdk.planner as hp; "
            "assert hp.__file__.startswith(%r), hp.__file__; "
            "m._worker(%d, %d, %r)" % (tree, HERE, os.path.realpath(tree), seed, steps,
                                       out_path))
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tree, env=env)


def _blocks(a, b):
    """``(label, base lines, new lines)`` per CONFIG block (the preamble labelled "commands")."""
    def split(lines):
        out = {}
        label = "commands"
        for line in lines:
            if line.startswith("CONFIG "):
                label = line[7:]
            out.setdefault(label, []).append(line)
        return out
    sa = split(a)
    sb = split(b)
    return [(label, sa.get(label, []), sb.get(label, [])) for label in
            list(sa) + [k for k in sb if k not in sa]]


def _clamped_lines(a, b, worst):
    """Both streams without their CL lines (which are compared numerically into ``worst``);
    a CL line left unmatched stays in, so the exact comparison reports it."""
    ca = [line for line in a if line.startswith("CL ")]
    cb = [line for line in b if line.startswith("CL ")]
    if len(ca) != len(cb):
        return a, b
    for x, y in zip(ca, cb):
        kind_a, *va = x.split()[1:]
        kind_b, *vb = y.split()[1:]
        if kind_a != kind_b or len(va) != len(vb):
            return a, b
        d = max(abs(float(p) - float(q)) for p, q in zip(va, vb))
        slot = 0 if kind_a == "pos" else 1
        worst[slot] = max(worst[slot], d)
        worst[2] += 1
    return ([line for line in a if not line.startswith("CL ")],
            [line for line in b if not line.startswith("CL ")])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="reference tree")
    ap.add_argument("--new", default=ROOT, help="tree under test (default: this one)")
    ap.add_argument("--steps", type=int, default=4000, help="steps per config and seed")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--mask-clamped", action="store_true",
                    help="compare clamped legs' foot positions and joint angles numerically "
                         "(max |difference|), everything else bit for bit")
    args = ap.parse_args(argv)
    ok = True
    total = 0
    worst = [0.0, 0.0, 0]          # max |dp| (m), max |dq| (rad), clamped values compared
    with tempfile.TemporaryDirectory() as d:
        for seed in range(args.seeds):
            paths = []
            for name, tree in (("base", args.base), ("new", args.new)):
                path = os.path.join(d, "%s_%d.txt" % (name, seed))
                _run_tree(os.path.realpath(tree), seed, args.steps, path, args.mask_clamped)
                paths.append(path)
            with open(paths[0]) as f:
                a = f.read().split("\n")
            with open(paths[1]) as f:
                b = f.read().split("\n")
            total += len(a)
            n_steps = sum(1 for line in a if line.startswith("step "))
            n_exc = sum(1 for line in a if line.startswith("EXC "))
            n_cl = sum(1 for line in a if line.startswith("step ") and "T" in line[5:])
            differing = []
            for label, xa, xb in _blocks(a, b):
                if args.mask_clamped:
                    xa, xb = _clamped_lines(xa, xb, worst)
                if xa == xb:
                    continue
                differing.append(label)
                for i, (x, y) in enumerate(zip(xa, xb)):
                    if x != y:
                        print("seed %d, config %s: FIRST DIFFERENCE at its line %d\n base: %s\n"
                              " new:  %s" % (seed, label, i, x[:300], y[:300]))
                        break
                else:
                    print("seed %d, config %s: lengths differ: %d vs %d"
                          % (seed, label, len(xa), len(xb)))
            if differing:
                ok = False
                print("seed %d: %d configs differ: %s" % (seed, len(differing),
                                                          ", ".join(differing)))
            else:
                print("seed %d: identical (%d lines, %d steps, %d exceptions, %d steps with a "
                      "clamped leg)" % (seed, len(a), n_steps, n_exc, n_cl))
    if args.mask_clamped:
        print("clamped legs: %d foot positions / joint angle triples compared, max |dp| %.3g m, "
              "max |dq| %.3g rad" % (worst[2], worst[0], worst[1]))
    print("EQUIVALENT (%d lines)" % total if ok else "DIFFERENT")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
