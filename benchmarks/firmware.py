"""Firmware tick cost: full 12-joint CARTESIAN_IMPEDANCE ticks under MicroPython and CPython.

    python -m benchmarks.firmware [--json FILE] [--ticks N] [--repeats R]
    python -m benchmarks.firmware --target qemu-m7 [--json FILE] [--ticks N]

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

``--target qemu-m7`` runs the same driver on an emulated Cortex-M7 instead: the qemu image
(``host_sdk.mpbuild``, ports/qemu BOARD=MPS2_AN500, double floats, 768 KiB heap like the
Teensy 4.1's) with the firmware and this driver frozen in, built from ``--micropython-src``
(default: $PUPPER_MICROPYTHON_SRC or ../shared/micropython/micropython-src.tar.gz) or
reused when its inputs are unchanged, under ``qemu-system-arm -icount shift=0``: one
instruction is one ns of virtual time, so ``time.ticks_us()`` counts thousands of executed
instructions, exactly and on any host. Reported per scenario: median / p99 instructions
per tick, bytes allocated per tick (collector disabled), collections per 1000 ticks (the
collector run between ticks with the 768 KiB heap, as ``firmware_py.main`` does), the
instructions of one ``gc.collect()`` with the firmware's live heap, and an estimated
Teensy 4.1 time: instructions x cycles-per-instruction / 600 MHz, with the CPI taken from
MicroPython's published pystone time on the PYBv1.0 (STM32F405, Cortex-M4: about 2.44
cycles per instruction) scaled by 0.63-0.70 for an STM32 Cortex-M7 (the midpoint, 0.665,
for the point estimate; the range spans 0.63x to 1.0x, the latter if the M7 gained nothing).
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

from host_sdk.paper_benchmarks.common import cpu_model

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


# Cortex-M7 conversion (see the module docstring and docs/benchmarks.md)
PYBV10_CYCLES_PER_INSN = 2.44       # MicroPython pystone on PYBv1.0 (STM32F405, 168 MHz)
M7_CPI_FACTOR = (0.63, 0.70)        # an STM32 Cortex-M7 needs 0.63-0.70x the M4's cycles
TEENSY41_HZ = 600e6
QEMU_SCENARIOS = ("cart", "cart_cmd_every_tick", "jpd_saturating")


def teensy41_us(insns):
    """(point estimate, low, high) microseconds on a 600 MHz Teensy 4.1 for ``insns``."""
    mid = PYBV10_CYCLES_PER_INSN * sum(M7_CPI_FACTOR) / 2.0
    lo = PYBV10_CYCLES_PER_INSN * M7_CPI_FACTOR[0]
    hi = PYBV10_CYCLES_PER_INSN
    return tuple(insns * cpi / TEENSY41_HZ * 1e6 for cpi in (mid, lo, hi))


def qemu_scenario(image_dir, ticks, scenario):
    """Run the frozen driver on a fresh qemu board; the driver's result with instruction
    counts (1 virtual microsecond = 1000 instructions under -icount shift=0)."""
    from host_sdk import mpbuild
    with mpbuild.QemuBoard(image_dir, icount=True) as board:
        out = board.exec("import _mp_firmware_bench as b, json\n"
                         "print(json.dumps(b.run(%d, %r)))\n" % (ticks, scenario))
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    if not lines:
        raise SystemExit("no result from the qemu board for %s:\n%s" % (scenario, out))
    r = json.loads(lines[-1])
    res = {"scenario": scenario, "ticks": ticks,
           "tick_insns_median": int(r["median_us"] * 1000),
           "tick_insns_p99": int(r["p99_us"] * 1000),
           "tick_insns_max": int(r["max_us"] * 1000),
           "alloc_bytes_per_tick": r["heap_bytes_per_tick"],
           "collections_per_1000_ticks": 1000.0 * r["idle_collections"] / ticks,
           # the firmware's own share: one collection per free heap's worth of what the
           # ticks allocate (the measured count above includes the fake plant's garbage,
           # which the plant makes between ticks, ~4 KB per tick)
           "firmware_collections_per_1000_ticks": round(
               1000.0 * r["heap_bytes_per_tick"] / r["heap_free_after_collect"], 3),
           "gc_collect_insns": int(r["gc_collect_us"] * 1000),
           "heap_live_bytes": r["heap_live_bytes"],
           "heap_free_after_collect": r["heap_free_after_collect"],
           "auto_gc_tick_insns_p99": int(r["auto_gc_p99_us"] * 1000),
           "auto_gc_tick_insns_max": int(r["auto_gc_max_us"] * 1000),
           "saturated_tick_fraction": r["saturated_tick_fraction"],
           # ticks whose clock read went backwards (counted as 0; they were stored
           # modulo 2^16 as a 65 ms tick before)
           "clock_backwards_ticks": r.get("clock_backwards", 0),
           "mode_ok": r["mode_ok"]}
    for key in ("median", "p99"):
        mid, lo, hi = teensy41_us(res["tick_insns_" + key])
        res["est_teensy41_us_" + key] = round(mid, 1)
        res["est_teensy41_us_%s_range" % key] = [round(lo, 1), round(hi, 1)]
    mid, lo, hi = teensy41_us(res["gc_collect_insns"])
    res["est_teensy41_gc_collect_us"] = round(mid, 1)
    res["est_teensy41_gc_collect_us_range"] = [round(lo, 1), round(hi, 1)]
    return res


def run_qemu(args):
    from host_sdk import mpbuild
    src = args.micropython_src or mpbuild.default_bundle(ROOT)
    variant = ""
    if args.make_var or args.cflags:     # a build variant: its own cached image
        import hashlib
        variant = "-" + hashlib.sha256(json.dumps([args.make_var, args.cflags]).encode()
                                       ).hexdigest()[:10]
    image = args.image_dir or (os.path.join(ROOT, "build", "firmware", "qemu-m7-image")
                               if not variant else
                               os.path.join(mpbuild.default_cache_dir(), "images",
                                            "qemu-m7-image" + variant))
    info = mpbuild.ensure_image("qemu-m7-image", src, image, source_root=ROOT,
                                extra_make_vars=args.make_var, extra_cflags=args.cflags,
                                log=lambda m: print(m, file=sys.stderr))
    result = {"target": "qemu-m7",
              "machine": "qemu-system-arm -machine %s -icount shift=0 (Cortex-M7, %s)"
                         % (mpbuild.QEMU_MACHINE, " ".join(info["make_options"])),
              "micropython_commit": info["micropython"]["commit"],
              "image_input_key": info["input_key"], "cflags": info.get("cflags", ""),
              "ticks": args.ticks,
              "date": time.strftime("%Y-%m-%d", time.gmtime()),
              "teensy41_estimate": {
                  "clock_hz": TEENSY41_HZ,
                  "cycles_per_insn": PYBV10_CYCLES_PER_INSN * sum(M7_CPI_FACTOR) / 2.0,
                  "cycles_per_insn_range": [PYBV10_CYCLES_PER_INSN * M7_CPI_FACTOR[0],
                                            PYBV10_CYCLES_PER_INSN],
                  "source": "MicroPython's published pystone time on the PYBv1.0 (STM32F405, "
                            "168 MHz) implies %.2f cycles/instruction; an STM32 Cortex-M7 "
                            "needs %.2f-%.2fx of that (midpoint used; range 0.63x-1.0x)"
                            % ((PYBV10_CYCLES_PER_INSN,) + M7_CPI_FACTOR)},
              "scenarios": {}}
    print("qemu-m7: %s" % result["machine"])
    print("Teensy 4.1 estimate: insns x %.2f cycles/insn / 600 MHz (%s)"
          % (result["teensy41_estimate"]["cycles_per_insn"],
             result["teensy41_estimate"]["source"]))
    for scenario in QEMU_SCENARIOS:
        r = qemu_scenario(image, args.ticks, scenario)
        result["scenarios"][scenario] = r
        print("scenario %s (%s)" % (scenario, SCENARIOS[scenario]))
        print("  tick: median %d insns, p99 %d insns (Teensy 4.1 est. %.0f us [%.0f-%.0f], "
              "p99 %.0f us)" % (r["tick_insns_median"], r["tick_insns_p99"],
                                r["est_teensy41_us_median"], r["est_teensy41_us_median_range"][0],
                                r["est_teensy41_us_median_range"][1], r["est_teensy41_us_p99"]))
        print("  heap: %.0f B allocated/tick, %.1f collections/1000 ticks (the firmware's "
              "share %.2f), gc.collect() %d insns (est. %.0f us) with %d B live%s"
              % (r["alloc_bytes_per_tick"], r["collections_per_1000_ticks"],
                 r["firmware_collections_per_1000_ticks"],
                 r["gc_collect_insns"], r["est_teensy41_gc_collect_us"], r["heap_live_bytes"],
                 ", saturated %.0f%%" % (100 * r["saturated_tick_fraction"])
                 if r["saturated_tick_fraction"] else ""))
    cart = result["scenarios"]["cart"]
    for key in ("tick_insns_median", "tick_insns_p99", "alloc_bytes_per_tick",
                "est_teensy41_us_median", "est_teensy41_us_p99", "collections_per_1000_ticks",
                "gc_collect_insns"):
        result[key] = cart[key]
    result["cmd_every_tick_insns_median"] = \
        result["scenarios"]["cart_cmd_every_tick"]["tick_insns_median"]
    result["jpd_saturating_insns_median"] = \
        result["scenarios"]["jpd_saturating"]["tick_insns_median"]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2, sort_keys=True)
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--target", choices=("unix", "qemu-m7"), default="unix",
                    help="unix: the micropython unix port and CPython on this host (default); "
                         "qemu-m7: the emulated Cortex-M7 (instruction counts)")
    ap.add_argument("--micropython-src", default=None, metavar="SRC",
                    help="qemu-m7: MicroPython source tree or tarball (default: "
                         "$PUPPER_MICROPYTHON_SRC or ../shared/micropython/micropython-src.tar.gz)")
    ap.add_argument("--image-dir", default=None, metavar="DIR",
                    help="qemu-m7: where the image is built or reused (default: "
                         "build/firmware/qemu-m7-image; variants in the cache)")
    ap.add_argument("--make-var", action="append", default=[], metavar="NAME=VALUE",
                    help="qemu-m7: extra make variable for the image "
                         "(e.g. MICROPY_FLOAT_IMPL=float)")
    ap.add_argument("--cflags", default="", metavar="FLAGS",
                    help="qemu-m7: extra C flags for the image (write --cflags=FLAGS, e.g. "
                         "--cflags=-DMICROPY_OBJ_REPR=MICROPY_OBJ_REPR_C)")
    ap.add_argument("--ticks", type=int, default=None,
                    help="ticks per pass (default: 3000; qemu-m7: 2000)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--micropython", default=os.environ.get("PUPPER_MICROPYTHON", "micropython"))
    ap.add_argument("--rt", choices=("auto", "on", "off"), default="auto",
                    help="run MicroPython under SCHED_FIFO via chrt (auto: when permitted)")
    args = ap.parse_args(argv)
    if args.target == "qemu-m7":
        args.ticks = args.ticks or 2000
        return run_qemu(args)
    args.ticks = args.ticks or 3000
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
