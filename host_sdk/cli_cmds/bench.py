"""``pupper bench``: the paper's benchmarks (Sprint, Scramble) in the emulator or on a robot.

- ``pupper bench sprint``: from rest, 5 m as fast as possible; score = 5 m / time.
  ``--search`` runs the parallel gait search instead and writes the best gait JSON.
- ``pupper bench scramble``: the two-obstacle course; score = time to complete.

More ``bench`` subcommands can be added by modules ``host_sdk/cli_cmds/_bench_NAME.py``
defining ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int`` (e.g. a
performance suite), without editing this file.
"""
import importlib
import math
import pkgutil
import sys

NAME = "bench"
HELP = "benchmarks: sprint (5 m dash, parallel gait search) and scramble (obstacle course)"


def _common(p, distance, timeout):
    p.add_argument("--port", default="sim",
                   help="'sim' (emulator, firmware in the loop, lockstep; 'sim:seed=3,"
                        "firmware=micropython' for options) or a robot's serial port "
                        "(default: %(default)s)")
    p.add_argument("--gait", metavar="FILE",
                   help="gait parameters JSON (GaitParams fields: planner overrides, gains, "
                        "command speed; e.g. gaits/sprint_tuned.json)")
    p.add_argument("--mode", choices=("joint_pd", "cartesian"), default=None,
                   help="firmware mode for the planner's targets (default: the gait's)")
    p.add_argument("--json", metavar="FILE", help="write the result (score, time, failure, "
                   "metrics) as JSON")
    p.add_argument("--plot", metavar="FILE", help="write PNG plots (speed, power, path)")
    p.add_argument("--distance", type=float, default=distance, metavar="M",
                   help="course length, m (default: %(default)s)")
    p.add_argument("--timeout", type=float, default=timeout, metavar="S",
                   help="fail when not finished after S seconds (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="emulator seed (default: 0)")
    p.add_argument("--firmware", choices=("cpython", "micropython"), default="cpython",
                   help="emulator firmware (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress display")


def _search_args(p, default_out):
    p.add_argument("--search", action="store_true",
                   help="run the parallel gait search instead of one run; writes the best "
                        "gait to --out and the trials to --json")
    p.add_argument("--workers", type=int, default=None,
                   help="search worker processes (default: all cores)")
    p.add_argument("--trials", type=int, default=32, help="search trials (default: 32)")
    p.add_argument("--backend", choices=("process", "ray"), default="process",
                   help="search backend: concurrent.futures processes, or Ray tasks "
                        "(needs 'ray') (default: %(default)s)")
    p.add_argument("--seeds", type=int, default=1,
                   help="search: run every trial on this many emulator seeds and score its "
                        "worst run (robust gaits; default: %(default)s)")
    p.add_argument("--search-seed", type=int, default=0,
                   help="seed of the search's random choices (default: 0)")
    p.add_argument("--out", metavar="FILE", default=default_out,
                   help="best gait JSON of a search (default: %(default)s)")


def _extra_modules():
    from host_sdk import cli_cmds
    mods = []
    for info in pkgutil.iter_modules(cli_cmds.__path__):
        if info.name.startswith("_bench_"):
            mods.append(importlib.import_module("host_sdk.cli_cmds." + info.name))
    return mods


def add_arguments(parser):
    sub = parser.add_subparsers(dest="bench_command", metavar="BENCHMARK")
    sub.required = True
    sp = sub.add_parser(
        "sprint", help="5 m from rest as fast as possible; score = 5 m / time (m/s)",
        description="Sprint (the paper's benchmark): the robot stands up, then starts at "
                    "rest and trots 5 m forward; score = 5 m / time. Fails on a fall (body "
                    "below 0.07 m or tilt beyond 45 deg), leaving the 1 m lane (|y| > 0.5 m), "
                    "a firmware fault or the timeout. Offline metrics: cost of transport "
                    "(motor electrical energy / (m g d)), orientation error, lateral drift.")
    _common(sp, 5.0, 30.0)
    _search_args(sp, "sprint_gait.json")
    sp.set_defaults(_bench_run=_run_sprint)
    sc = sub.add_parser(
        "scramble", help="the two-obstacle course; score = time to complete (s)",
        description="Scramble (the paper's benchmark): two boxes across the lane (0.03 m "
                    "and 0.04 m high, 0.30 m long, at x = 1.0 m and 2.2 m), finish at 3.5 m; "
                    "score = time. Same failures and metrics as the Sprint (see "
                    "docs/benchmarks.md).")
    _common(sc, 3.5, 60.0)
    _search_args(sc, "scramble_gait.json")
    sc.set_defaults(_bench_run=_run_scramble)
    for mod in _extra_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_bench_run=mod.run)


def run(args):
    return args._bench_run(args)


def _load_gait(args):
    from host_sdk.locomotion import GaitParams
    return GaitParams.load(args.gait) if args.gait else GaitParams()


def _check(args):
    for name in ("distance", "timeout"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError("--%s must be a positive number, got %r" % (name, v))
    if getattr(args, "search", False):
        if args.trials < 1:
            raise ValueError("--trials must be >= 1, got %r" % args.trials)
        if args.seeds < 1:
            raise ValueError("--seeds must be >= 1, got %r" % args.seeds)
        if args.workers is not None and args.workers < 1:
            raise ValueError("--workers must be >= 1, got %r" % args.workers)
        if not args.port.startswith("sim"):
            raise ValueError("--search runs in the emulator only (--port sim), got %r"
                             % args.port)


def _print_result(r):
    m = r.get("metrics") or {}
    o = (m.get("orientation_error") or {})
    o = o.get("truth") or o.get("imu") or {}
    drift = m.get("lateral_drift") or {}
    if r["failed"]:
        print("%s: FAILED after %.2f m: %s" % (r["benchmark"], r["covered_m"],
                                              r["failure_reason"]))
    elif r["benchmark"] == "sprint":
        print("sprint: score %.3f m/s (%.2f m in %.2f s)" % (r["score_m_s"], r["distance_m"],
                                                          r["time_s"]))
    else:
        print("scramble: score %.2f s (%.2f m, %.3f m/s average)" % (
            r["score_s"], r["distance_m"], r["distance_m"] / r["score_s"]))
    cot = m.get("cost_of_transport")
    print("metrics: cost of transport %s, mean power %s W, peak %s W; orientation RMS roll "
          "%.3f pitch %.3f yaw %.3f rad; lateral drift %+.3f m (max %.3f m)" % (
              "%.2f" % cot if cot is not None else "n/a",
              "%.1f" % m["mean_power_w"] if m.get("mean_power_w") is not None else "n/a",
              "%.0f" % m["peak_power_w"] if m.get("peak_power_w") is not None else "n/a",
              o.get("roll_rms_rad", float("nan")), o.get("pitch_rms_rad", float("nan")),
              o.get("yaw_rms_rad", float("nan")), drift.get("final_m") or 0.0,
              drift.get("max_abs_m") or 0.0))
    emu = r.get("emulator")
    if emu:
        print("emulator: %s firmware, %.1f s simulated in %.1f s (%.1fx real time)" % (
            emu["firmware"], emu["sim_seconds"], emu["wall_seconds"],
            emu["real_time_factor"] or 0.0))


def _run_one(args, name):
    from host_sdk.paper_benchmarks.common import write_json
    from host_sdk.cli_cmds._sdk_common import fail
    from host_sdk.errors import PupperError
    from host_sdk.locomotion import ProgressLine

    try:
        _check(args)
        gait = _load_gait(args)
        if args.search:
            return _run_search(args, name, gait)
        progress = ProgressLine(label="%s " % name, enabled=not args.quiet)
        kw = dict(gait=gait, distance_m=args.distance, port=args.port, seed=args.seed,
                  firmware=args.firmware, timeout_s=args.timeout, progress=progress,
                  mode=args.mode)
        if name == "sprint":
            from host_sdk.paper_benchmarks.sprint import run_sprint
            result, traj = run_sprint(**kw)
            obstacles = ()
        else:
            from host_sdk.paper_benchmarks.scramble import run_scramble
            result, traj = run_scramble(**kw)
            obstacles = result["course"]["obstacles"]
        progress.done()
    except (PupperError, ValueError) as e:
        return fail("bench " + name, e)
    _print_result(result)
    if args.json:
        write_json(args.json, result)
        print("result: %s" % args.json)
    if args.plot:
        from host_sdk.paper_benchmarks.plots import plot_benchmark
        plot_benchmark(traj, result, args.plot, obstacles=obstacles,
                       lane_half_width_m=result["rules"]["lane_half_width_m"])
        print("plot: %s" % args.plot)
    return 1 if result["failed"] else 0


def _run_search(args, name, gait):
    from host_sdk.paper_benchmarks.common import write_json
    from host_sdk.paper_benchmarks.search import apply_params, search
    from host_sdk.locomotion import GaitParams
    from host_sdk.locomotion import is_sim_port
    from host_sdk import extensions

    if not is_sim_port(args.port):
        raise ValueError("--search runs in the emulator only (--port sim)")
    seed = extensions.load("parse_sim_port")(args.port).get("seed", args.seed)
    out = sys.stderr

    def progress(done, total, trial, best):
        if args.quiet:
            return
        res = ("%.3f m/s" % trial["score_m_s"]) if not trial["failed"] else (
            "failed (%s)" % trial["failure_reason"])
        out.write("[%d/%d] %s: %s | best %s\n" % (
            done, total, " ".join("%s=%.3g" % kv for kv in sorted(trial["params"].items())),
            res, ("%.3f m/s" % best["score_m_s"]) if best["score_m_s"] else "none finished"))
        out.flush()

    report = search(trials=args.trials, workers=args.workers, base_gait=gait,
                    distance_m=args.distance, seed=seed, search_seed=args.search_seed,
                    firmware=args.firmware, timeout_s=args.timeout, backend=args.backend,
                    progress=progress, benchmark=name, seeds=args.seeds)
    best = report["best"]
    base = report["base"]
    unit = "m/s average"
    print("%s search: %d trials x %d seed(s) (%d finished) on %d %s workers in %.0f s" % (
        name, report["n_trials"], report["seeds"], report["n_finished"], report["workers"],
        report["backend"], report["wall_s"]))
    print("base gait: %s" % (("%.3f %s" % (base["score_m_s"], unit)) if not base["failed"]
                             else "failed (%s)" % base["failure_reason"]))
    if best["failed"]:
        print("no trial finished; best got %.2f m (%s)" % (best["covered_m"],
                                                          best["failure_reason"]))
    else:
        print("best: %.3f %s (time %.2f s) with %s" % (
            best["score_m_s"], unit, best["time_s"],
            " ".join("%s=%.4g" % kv for kv in sorted(best["params"].items()))))
        tuned = apply_params(gait, best["params"]).replace(
            name="%s-tuned (search seed %d, %d trials)" % (name, args.search_seed,
                                                          report["n_trials"]))
        GaitParams.save(tuned, args.out)
        print("best gait: %s" % args.out)
    if args.json:
        write_json(args.json, report)
        print("search report: %s" % args.json)
    return 0 if not best["failed"] else 1


def _run_sprint(args):
    return _run_one(args, "sprint")


def _run_scramble(args):
    return _run_one(args, "scramble")
