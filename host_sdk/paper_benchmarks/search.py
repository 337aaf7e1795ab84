"""Parameter search over gaits for the Sprint (or the Scramble), on every core.

    from host_sdk.paper_benchmarks.search import search
    report = search(trials=40, workers=None)        # None: os.cpu_count()
    report["best"]["gait"]                          # a GaitParams dict (save as JSON)

Each trial is one full Sprint in its own emulator (firmware in the loop, lockstep) in a
worker process (``concurrent.futures.ProcessPoolExecutor``; or Ray tasks with
``backend="ray"`` when ``ray`` is importable, e.g. to sweep on a cluster). The search is a
simple, reproducible (seeded) two-stage one: the first half of the trials samples the
space uniformly (plus the base gait itself), the rest are Gaussian perturbations of the
best gait so far with a width shrinking from 20 % to 5 % of each range, issued in batches
of ``workers`` so every core stays busy.

Fitness: a finished run scores its speed (m/s); a failed one scores ``covered/distance - 1``
(in [-1, 0)), so any finish beats any failure and among failures the longer run wins. With
``seeds`` > 1 every trial runs on that many emulator seeds and counts as its worst run (a
gait that only works for one seed is not robust).

The space (``SPACE``): forward command, swing and overlap times, step height, body height,
the stance's forward shift (where the feet stand relative to the centre of mass), the
JOINT_PD gains (one kp/kd for all joints) and the heading-hold and line-hold gains.
``space`` may narrow or widen it.
"""
import math
import os
import random
import time

from host_sdk.paper_benchmarks.common import BenchmarkError, machine_info
from host_sdk.locomotion import GaitParams

# name: (low, high); "kp"/"kd" set every joint's JOINT_PD gain.
SPACE = {
    "vx_m_s": (0.4, 1.4),
    "swing_s": (0.07, 0.2),
    "overlap_s": (0.0, 0.08),
    "z_clearance_m": (0.02, 0.08),
    "body_height_m": (0.10, 0.16),
    "stance_x_shift_m": (-0.03, 0.01),
    "kp": (4.0, 20.0),
    "kd": (0.1, 1.0),
    "heading_kp_per_s": (0.5, 4.0),
    "lateral_kp_per_s": (0.0, 2.0),
}
# The Scramble: slower commands allowed.
SCRAMBLE_SPACE = dict(SPACE, vx_m_s=(0.3, 1.0))
BENCHMARKS = ("sprint", "scramble")
BACKENDS = ("process", "ray")


def apply_params(base, params):
    """``base`` GaitParams with search ``params`` applied: max_vx follows the command,
    swing and overlap times snap to whole 10 ms controller ticks."""
    changes = {}
    for k, v in params.items():
        if k == "kp":
            changes["kp_nm_per_rad"] = (float(v),) * 3
        elif k == "kd":
            changes["kd_nm_s_per_rad"] = (float(v),) * 3
        elif k in ("swing_s", "overlap_s"):
            # the planner runs whole 10 ms ticks: snap, so the saved gait is what ran
            changes[k] = max(0.01 if k == "swing_s" else 0.0, round(float(v) * 100.0) / 100.0)
        else:
            changes[k] = float(v)
    if "vx_m_s" in changes:
        changes["max_vx_m_s"] = max(base.max_vx_m_s, abs(changes["vx_m_s"]))
    return base.replace(**changes)


def _one_run(gait, benchmark, distance_m, seed, firmware, timeout_s):
    if benchmark == "scramble":
        from host_sdk.paper_benchmarks.scramble import run_scramble as run
    else:
        from host_sdk.paper_benchmarks.sprint import run_sprint as run
    result, _ = run(gait=gait, distance_m=distance_m, seed=seed, firmware=firmware,
                    timeout_s=timeout_s)
    m = result["metrics"]
    return {"seed": seed, "time_s": result["time_s"], "failed": result["failed"],
            "failure_reason": result["failure_reason"], "covered_m": result["covered_m"],
            "speed_m_s": (distance_m / result["time_s"]) if result["time_s"] else None,
            "cost_of_transport": m.get("cost_of_transport"),
            "lateral_drift_m": (m.get("lateral_drift") or {}).get("final_m")}


def evaluate(params, base_gait, distance_m=5.0, seed=0, firmware="cpython", timeout_s=30.0,
             benchmark="sprint", seeds=1):
    """One trial (top level, so worker processes can run it): a Sprint or a Scramble with
    ``base_gait`` (a GaitParams dict) changed by ``params``, on ``seeds`` emulator seeds
    (seed, seed + 1, ...; the seed changes the motors' mounting offsets and the CAN timing
    jitter). The trial counts as its worst run: failed if any run failed, ``score_m_s`` the
    slowest run's average speed (for both benchmarks), ``fitness`` the lowest. Returns a
    JSON-friendly dict (never raises for a bad gait: an invalid combination is a failed
    trial with the reason); ``runs`` has every run."""
    t0 = time.perf_counter()
    runs = []
    try:
        gait = apply_params(GaitParams.from_dict(base_gait), params)
        for k in range(max(1, int(seeds))):
            runs.append(_one_run(gait, benchmark, distance_m, seed + k, firmware, timeout_s))
            runs[-1]["fitness"] = fitness(dict(runs[-1], score_m_s=runs[-1]["speed_m_s"]),
                                          distance_m)
            if runs[-1]["failed"]:
                break   # the trial already counts as failed: do not spend more time on it
        worst = min(runs, key=lambda r: r["fitness"])
        reason = worst["failure_reason"]
        if worst["failed"] and len(runs) > 1:
            reason = "seed %d: %s" % (worst["seed"], reason)
        out = {"params": dict(params), "score_m_s": worst["speed_m_s"],
               "time_s": worst["time_s"], "failed": worst["failed"],
               "failure_reason": reason, "covered_m": worst["covered_m"],
               "cost_of_transport": worst["cost_of_transport"],
               "lateral_drift_m": worst["lateral_drift_m"], "gait": gait.to_dict(),
               "runs": runs}
    except Exception as e:  # a gait the planner refuses, or an emulator error: a failed trial
        out = {"params": dict(params), "score_m_s": None, "time_s": None, "failed": True,
               "failure_reason": "error: %s: %s" % (type(e).__name__, e), "covered_m": 0.0,
               "cost_of_transport": None, "lateral_drift_m": None, "gait": None,
               "runs": runs}
    out["fitness"] = fitness(out, distance_m)
    out["wall_s"] = time.perf_counter() - t0
    return out


def fitness(trial, distance_m):
    if not trial["failed"] and trial["score_m_s"]:
        return float(trial["score_m_s"])
    covered = trial.get("covered_m") or 0.0
    return max(0.0, min(1.0, covered / distance_m)) - 1.0


def _check_space(space):
    out = {}
    for k, v in space.items():
        if k not in SPACE and k not in GaitParams.field_names():
            raise BenchmarkError("search space: unknown parameter %r (known: %s)" % (
                k, ", ".join(sorted(set(SPACE) | set(GaitParams.field_names())))))
        try:
            lo, hi = float(v[0]), float(v[1])
        except (TypeError, ValueError, IndexError):
            raise BenchmarkError("search space: %s = %r must be (low, high)" % (k, v)) from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise BenchmarkError("search space: %s = %r needs finite low <= high" % (k, v))
        out[k] = (lo, hi)
    return out


def _base_params(base, space):
    p = {}
    for k in space:
        if k == "kp":
            p[k] = base.kp_nm_per_rad[1]
        elif k == "kd":
            p[k] = base.kd_nm_s_per_rad[1]
        else:
            p[k] = getattr(base, k)
    lo_hi = {k: space[k] for k in p}
    return {k: min(max(v, lo_hi[k][0]), lo_hi[k][1]) for k, v in p.items()}


class _Runner:
    """Submits trials to a process pool or Ray and yields finished ones."""

    def __init__(self, backend, workers):
        self.backend = backend
        self.workers = workers
        if backend == "ray":
            try:
                import ray
            except ImportError as e:
                raise BenchmarkError("--backend ray needs the 'ray' package (pip install "
                                     "ray); or use the default process backend") from e
            self._ray = ray
            if not ray.is_initialized():
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
            self._remote = ray.remote(evaluate)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor
            ctx = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
            self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)

    def run_batch(self, jobs):
        """Run ``jobs`` (list of evaluate kwargs) and return their results in order."""
        if self.backend == "ray":
            refs = [self._remote.remote(**j) for j in jobs]
            return self._ray.get(refs)
        futs = [self._pool.submit(evaluate, **j) for j in jobs]
        return [f.result() for f in futs]

    def close(self):
        if self.backend != "ray":
            self._pool.shutdown(wait=True, cancel_futures=True)


def search(trials=32, workers=None, base_gait=None, space=None, distance_m=5.0, seed=0,
           search_seed=0, firmware="cpython", timeout_s=30.0, backend="process",
           progress=None, benchmark="sprint", seeds=1):
    """Run the search (see the module docstring); returns the report dict with ``best``
    (the best trial, its ``gait`` a GaitParams dict), ``base`` (the base gait's trial),
    ``trials`` (all, in order) and timing. ``progress(done, total, trial, best)`` after
    each trial."""
    if benchmark not in BENCHMARKS:
        raise BenchmarkError("benchmark must be one of %s, got %r" % ("/".join(BENCHMARKS),
                                                                      benchmark))
    if backend not in BACKENDS:
        raise BenchmarkError("backend must be one of %s, got %r" % ("/".join(BACKENDS),
                                                                    backend))
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise BenchmarkError("trials must be a positive integer, got %r" % (trials,))
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise BenchmarkError("workers must be a positive integer, got %r" % (workers,))
    base = GaitParams() if base_gait is None else base_gait
    if space is None:
        space = SCRAMBLE_SPACE if benchmark == "scramble" else SPACE
    space = _check_space(space)
    rng = random.Random(search_seed)
    common = {"base_gait": base.to_dict(), "distance_m": distance_m, "seed": seed,
              "firmware": firmware, "timeout_s": timeout_s, "benchmark": benchmark,
              "seeds": seeds}
    results = []
    best = None
    t0 = time.perf_counter()
    n_init = max(1, min(trials, max(workers, trials // 2)))
    runner = _Runner(backend, min(workers, trials))
    try:
        pending = [_base_params(base, space)]
        while len(pending) < n_init:
            pending.append({k: rng.uniform(lo, hi) for k, (lo, hi) in space.items()})
        while len(results) < trials:
            if not pending:
                frac = len(results) / max(1, trials - 1)
                width = 0.2 - 0.15 * frac
                for _ in range(min(workers, trials - len(results))):
                    centre = best["params"]
                    p = {}
                    for k, (lo, hi) in space.items():
                        v = centre.get(k, 0.5 * (lo + hi)) + rng.gauss(0.0, width * (hi - lo))
                        p[k] = min(max(v, lo), hi)
                    pending.append(p)
            batch = pending[:workers]
            pending = pending[workers:]
            for r in runner.run_batch([dict(common, params=p) for p in batch]):
                r["index"] = len(results)
                results.append(r)
                if best is None or r["fitness"] > best["fitness"]:
                    best = r
                if progress is not None:
                    progress(len(results), trials, r, best)
    finally:
        runner.close()
    wall = time.perf_counter() - t0
    ok = [r for r in results if not r["failed"]]
    return {"benchmark": benchmark + "-search", "trials": results, "best": best,
            "base": results[0], "n_trials": len(results), "n_finished": len(ok),
            "workers": workers, "backend": backend, "space": {k: list(v) for k, v in
                                                              space.items()},
            "distance_m": distance_m, "seed": seed, "seeds": seeds,
            "search_seed": search_seed,
            "firmware": firmware, "wall_s": wall,
            "trial_wall_s_median": sorted(r["wall_s"] for r in results)[len(results) // 2],
            "machine": machine_info()}
