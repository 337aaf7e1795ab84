"""Speed of the Gymnasium environment ``Pupper-v0`` (firmware in the loop, lockstep).

    python -m benchmarks.gym [--json FILE] [--steps N] [--repeats R] [--period S]

Measures, per case a median of ``--repeats`` runs of ``--steps`` env steps in this process
(a noisy VM: compare numbers from one run):

- env steps per second and real-time factor (simulated s / wall s) with zero actions
  (standing) and with uniform random actions, CPython firmware core, direct CAN;
- where the time goes per 1 ms tick: firmware tick, plant step (CAN timing, motors,
  MuJoCo), and the env's own per-step work (command frame, decoding, observation, reward);
- reset time (a new seeded emulator, HELLO, ARM, settle);
- the same with the MicroPython firmware (one run, fewer steps);
- aggregate throughput of one env per core in subprocesses (``AsyncVectorEnv``).

Target: at least 10x real time (``TARGET_RTF``).
"""
import argparse
import json
import statistics
import sys
import time

TARGET_RTF = 10.0


def _run(env, steps, policy, rng):
    env.reset(seed=int(rng.integers(0, 1 << 30)))
    emu = env.emu
    fw = emu.firmware
    plant = emu.plant
    perf = time.perf_counter
    # Time the firmware and the plant per tick by wrapping the emulator's own step.
    t_fw = [0.0]
    t_plant = [0.0]
    tick = fw.tick
    pstep = plant.step

    def timed_tick(now_us):
        a = perf()
        tick(now_us)
        t_fw[0] += perf() - a

    def timed_step():
        a = perf()
        pstep()
        t_plant[0] += perf() - a
    fw.tick = timed_tick
    plant.step = timed_step
    resets = 0
    t0 = perf()
    for _ in range(steps):
        a = policy(rng)
        obs, r, term, trunc, info = env.step(a)
        if term:
            fw.tick = tick
            plant.step = pstep
            env.reset(seed=int(rng.integers(0, 1 << 30)))
            resets += 1
            emu = env.emu
            fw, plant = emu.firmware, emu.plant
            tick, pstep = fw.tick, plant.step
            fw.tick = timed_tick
            plant.step = timed_step
    wall = perf() - t0
    fw.tick = tick
    plant.step = pstep
    ticks = steps * env.ticks_per_step
    sim_s = steps * env.control_period_s
    return {"steps": steps, "wall_s": wall, "sim_s": sim_s, "rtf": sim_s / wall,
            "steps_per_s": steps / wall, "resets_during_run": resets,
            "firmware_us_per_tick": 1e6 * t_fw[0] / ticks,
            "plant_us_per_tick": 1e6 * t_plant[0] / ticks,
            "other_us_per_tick": 1e6 * (wall - t_fw[0] - t_plant[0]) / ticks}


def measure(firmware="cpython", steps=500, repeats=3, period_s=0.02, policy="zero", seed=0):
    import numpy as np
    from sim_hil.gym_env import PupperEnv
    rng = np.random.default_rng(seed)
    env = PupperEnv(control_period_s=period_s, firmware=firmware)
    if policy == "zero":
        def pol(r):
            return np.zeros(12, dtype=np.float32)
    else:
        def pol(r):
            return r.uniform(-1.0, 1.0, 12).astype(np.float32)
    try:
        runs = [_run(env, steps, pol, rng) for _ in range(repeats)]
    finally:
        env.close()
    med = sorted(runs, key=lambda r: r["rtf"])[len(runs) // 2]
    return {"firmware": firmware, "policy": policy, "control_period_s": period_s,
            "steps": steps, "rtf_runs": [r["rtf"] for r in runs], "rtf_median": med["rtf"],
            "steps_per_s_median": med["steps_per_s"], "median_run": med}


def measure_reset(n=5, firmware="cpython"):
    from sim_hil.gym_env import PupperEnv
    env = PupperEnv(firmware=firmware)
    times = []
    try:
        for k in range(n):
            t0 = time.perf_counter()
            env.reset(seed=k)
            times.append(time.perf_counter() - t0)
    finally:
        env.close()
    return {"median_s": statistics.median(times), "max_s": max(times), "n": n}


def measure_vector(n_envs=None, steps=200, period_s=0.02, seed=0):
    """Aggregate throughput of ``n_envs`` environments in subprocesses (AsyncVectorEnv, one
    per core by default), zero actions: total simulated seconds / wall second."""
    import os
    import gymnasium as gym
    import numpy as np
    import sim_hil.gym_env  # noqa: F401  (registers Pupper-v0)
    n = n_envs or os.cpu_count() or 1
    envs = gym.vector.AsyncVectorEnv(
        [lambda: gym.make("Pupper-v0", control_period_s=period_s) for _ in range(n)])
    try:
        envs.reset(seed=seed)
        a = np.zeros((n, 12), dtype=np.float32)
        t0 = time.perf_counter()
        for _ in range(steps):
            envs.step(a)
        wall = time.perf_counter() - t0
    finally:
        envs.close()
    return {"n_envs": n, "steps_per_env": steps, "wall_s": wall,
            "aggregate_rtf": n * steps * period_s / wall,
            "aggregate_steps_per_s": n * steps / wall}


def _fmt(r):
    m = r["median_run"]
    return ("  %-11s %-6s RTF %5.1fx (runs %s)  %6.0f steps/s   per tick: firmware %5.1f us, "
            "plant %5.1f us, env %5.1f us" % (
                r["firmware"], r["policy"], r["rtf_median"],
                ", ".join("%.1f" % x for x in r["rtf_runs"]), r["steps_per_s_median"],
                m["firmware_us_per_tick"], m["plant_us_per_tick"], m["other_us_per_tick"]))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.gym",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--steps", type=int, default=500, help="env steps per run (default 500)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per case (default 3)")
    ap.add_argument("--period", type=float, default=0.02,
                    help="control period, s (default 0.02 = 20 ticks)")
    ap.add_argument("--skip-micropython", action="store_true")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        ap.error("--steps and --repeats must be >= 1")
    results = {"python": sys.version.split()[0], "target_rtf": TARGET_RTF}
    print("Pupper-v0, control period %.3f s (%d ticks per step):"
          % (args.period, int(round(args.period * 1000))))
    for policy in ("zero", "random"):
        r = measure("cpython", args.steps, args.repeats, args.period, policy)
        results["cpython_%s" % policy] = r
        print(_fmt(r))
    if not args.skip_micropython:
        r = measure("micropython", max(50, args.steps // 5), 1, args.period, "zero")
        results["micropython_zero"] = r
        print(_fmt(r))
    try:
        results["vector"] = measure_vector(steps=max(50, args.steps // 2), period_s=args.period)
        v = results["vector"]
        print("  vector env x%d (AsyncVectorEnv, subprocesses): aggregate RTF %.1fx, %.0f steps/s"
              % (v["n_envs"], v["aggregate_rtf"], v["aggregate_steps_per_s"]))
    except Exception as e:  # report, keep the rest
        results["vector"] = {"error": repr(e)}
        print("  vector env: error %r" % (e,))
    results["reset"] = measure_reset()
    print("  reset (new seeded emulator, HELLO, ARM, settle 0.3 s): median %.3f s, max %.3f s"
          % (results["reset"]["median_s"], results["reset"]["max_s"]))
    best = results["cpython_zero"]["rtf_median"]
    results["target_met"] = best >= TARGET_RTF
    rnd = results["cpython_random"]["rtf_median"]
    results["target_met_random"] = rnd >= TARGET_RTF
    print("target >= %.0fx real time (standing, CPython): %.1fx %s; random actions: %.1fx %s"
          % (TARGET_RTF, best, "met" if results["target_met"] else "MISSED", rnd,
             "met" if results["target_met_random"] else "missed"))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
