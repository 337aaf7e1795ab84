"""Firmware tick cost: full 12-joint CARTESIAN_IMPEDANCE ticks under MicroPython and CPython.

    python -m benchmarks.firmware [--json FILE] [--ticks N] [--repeats R]

Each tick: 12 C610 feedback frames decoded and unwrapped, IMU + Mahony update, the
Cartesian impedance law, safety monitors, torque -> current, 4 C610 command frames and
one TELEMETRY frame encoded (``benchmarks/_mp_firmware_bench.py``, a portable script run
in a ``micropython`` subprocess and in this CPython process). Prints median / p99 / max
microseconds per tick and, under MicroPython, heap bytes allocated per tick
(``gc.mem_alloc`` deltas). MicroPython runs with the default heap and with
``-X heapsize=256K`` (falling back to the smallest of 320K/384K/512K that fits when the
64-bit unix port's live set does not fit in 256K). Two GC regimes are reported:
``idle`` (the collector runs between ticks whenever free heap drops below a reserve, as
``firmware_py.main.run`` does on the board: the tick numbers) and ``auto_gc`` (the
collector triggers inside whichever tick exhausts the heap). Targets (MicroPython, idle
regime): median <= 60 us, p99 <= 150 us. A noisy VM: compare numbers from one run; with
``--repeats`` the run with the lowest median is kept; scenario ``jpd_saturating`` times the
tick with legs saturating (the Gym env's random actions); ``--rt auto`` (default) runs the
MicroPython process under SCHED_FIFO when permitted (recorded in the output).
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

from host_sdk.bench.common import cpu_model

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "benchmarks", "_mp_firmware_bench.py")
TARGETS = {"micropython_median_us": 60.0, "micropython_p99_us": 150.0}
SMALL_HEAPS = ("256K", "320K", "384K", "512K")
SCENARIOS = {
    "cart": "command decoded every 10th tick",
    "cart_cmd_every_tick": "command decoded every tick",
    "jpd_saturating": "Gym-like random JOINT_PD targets every 20th tick, legs saturating",
}


def rt_prefix(mode):
    """Command prefix running the MicroPython subprocess under SCHED_FIFO (``chrt -f 50``)
    when ``mode`` is "on", or "auto" and this user may; [] otherwise. A real-time class
    keeps the VM's other tenants from preempting a 60 us tick (what a dedicated
    microcontroller core would see); the results record which was used."""
    if mode == "off":
        return []
    chrt = shutil.which("chrt")
    if chrt:
        try:
            if subprocess.run([chrt, "-f", "50", "true"], capture_output=True,
                              timeout=10).returncode == 0:
                return [chrt, "-f", "50"]
        except (OSError, subprocess.SubprocessError):
            pass
    if mode == "on":
        raise SystemExit("--rt on: cannot run under SCHED_FIFO (chrt -f 50) here")
    return []


_PREFIX = []


def _mp(heap, ticks, scenario, exe):
    cmd = list(_PREFIX) + [exe]
    if heap:
        cmd += ["-X", "heapsize=%s" % heap]
    cmd += [SCRIPT, ROOT, str(ticks), scenario]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=tempfile.gettempdir(),
                       timeout=600)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        err = (p.stderr or p.stdout).strip().splitlines()
        return None, (err[-1] if err else "exit %d" % p.returncode)
    return json.loads(lines[-1]), None


def _best(runs):
    runs = [r for r in runs if r]
    return min(runs, key=lambda r: r["median_us"]) if runs else None


def run_micropython(ticks, repeats, scenario, exe):
    out = {}
    best = _best([_mp(None, ticks, scenario, exe)[0] for _ in range(repeats)])
    out["default_heap"] = best
    tried = {}
    for heap in SMALL_HEAPS:
        runs = []
        err = None
        for _ in range(repeats):
            r, err = _mp(heap, ticks, scenario, exe)
            if r is None:
                break
            runs.append(r)
        if runs:
            r = _best(runs)
            r["heapsize"] = heap
            out["small_heap"] = r
            break
        tried[heap] = err
    if tried:
        out["small_heap_failed"] = tried
    return out


def run_cpython(ticks, repeats, scenario):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    try:
        import _mp_firmware_bench as bench
    finally:
        sys.path.pop(0)
    return _best([bench.run(ticks, scenario) for _ in range(repeats)])


def _fmt(r):
    if not r:
        return "n/a"
    s = "median %6.1f us  p99 %6.1f us  max %7.1f us" % (r["median_us"], r["p99_us"], r["max_us"])
    if r.get("saturated_tick_fraction"):
        s += "  saturated %3.0f%%" % (100.0 * r["saturated_tick_fraction"])
    if r.get("heap_bytes_per_tick") is not None:
        s += "  heap %6.0f B/tick" % r["heap_bytes_per_tick"]
    if r.get("auto_gc_p99_us") is not None:
        s += "  | auto-GC: median %.1f p99 %.1f us" % (r["auto_gc_median_us"], r["auto_gc_p99_us"])
    if r.get("gc_collect_us") is not None:
        s += "  | gc.collect %.0f us, live %d B" % (r["gc_collect_us"], r["heap_live_bytes"])
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--micropython", default=os.environ.get("PUPPER_MICROPYTHON", "micropython"))
    ap.add_argument("--rt", choices=("auto", "on", "off"), default="auto",
                    help="run MicroPython under SCHED_FIFO via chrt (auto: when permitted)")
    args = ap.parse_args(argv)
    exe = shutil.which(args.micropython)
    global _PREFIX
    _PREFIX = rt_prefix(args.rt) if exe else []
    result = {"machine": {"cpus": os.cpu_count(), "platform": sys.platform,
                          "python": sys.version.split()[0]},
              "targets": TARGETS, "ticks": args.ticks,
              "micropython_scheduler": "SCHED_FIFO 50 (chrt)" if _PREFIX else "default"}
    cpu = cpu_model()
    if cpu is not None:
        result["machine"]["cpu"] = cpu
    print("MicroPython scheduler: %s" % result["micropython_scheduler"])
    for scenario in ("cart", "cart_cmd_every_tick", "jpd_saturating"):
        res = {"cpython": run_cpython(args.ticks, args.repeats, scenario)}
        if exe:
            res["micropython"] = run_micropython(args.ticks, args.repeats, scenario, exe)
        result[scenario] = res
        print("scenario %s (%s)" % (scenario, SCENARIOS[scenario]))
        print("  CPython %-10s %s" % ("", _fmt(res["cpython"])))
        if exe:
            mp = res["micropython"]
            print("  MicroPython default heap %s" % _fmt(mp.get("default_heap")))
            sm = mp.get("small_heap")
            if sm:
                print("  MicroPython heap %-8s %s" % (sm["heapsize"], _fmt(sm)))
            for heap, err in sorted(mp.get("small_heap_failed", {}).items()):
                print("  MicroPython heap %-8s does not fit: %s" % (heap, err))
        else:
            print("  MicroPython: %r not found" % args.micropython)
    mp = result["cart"].get("micropython", {})
    verdicts = {}
    for key in ("default_heap", "small_heap"):
        r = mp.get(key)
        if not r:
            continue
        ok_med = r["median_us"] <= TARGETS["micropython_median_us"]
        ok_p99 = r["p99_us"] <= TARGETS["micropython_p99_us"]
        verdicts[key] = ok_med and ok_p99
        print("targets (MicroPython, cart, %s heap): median %.1f <= 60 us %s, p99 %.1f <= 150 us %s"
              % (r.get("heapsize", "default"), r["median_us"], "ok" if ok_med else "MISSED",
                 r["p99_us"], "ok" if ok_p99 else "MISSED"))
    if verdicts:
        result["within_targets"] = verdicts
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2, sort_keys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
