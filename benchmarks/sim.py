"""Emulator speed: lockstep real-time factor, real-time lateness, MicroPython in the loop.

    python -m benchmarks.sim [--json FILE] [--seconds S] [--repeats N] [--profile]

Measures (each a median of ``--repeats`` runs in this one process; a noisy VM, so compare
ratios from one run, not absolute times across machines):

- lockstep real-time factor (simulated s / wall s) with MuJoCo + 12 virtual C610s + the
  CPython firmware core, over python-can virtual buses (target >= 5x) and over the direct
  in-process CAN path (target >= 20x), while the robot stands and holds under JOINT_PD,
  and (direct CAN) while it trots forward with the host's trot planner (legs moving, every
  frame new); each a ``StandController`` script on ``host_sdk.Pupper`` over the lockstep
  transport as users run it, and a per-tick split into host (the script and the client),
  firmware tick and plant step;
- real-time mode (1 kHz against the wall clock): tick lateness median/p99/max and missed
  ticks, idle and with the SDK client commanding JOINT_PD at 100 Hz through the pty, next
  to an empty loop on the same schedule (what the machine alone does);
- the firmware under the MicroPython unix port in lockstep (target >= 1x);
- the project's MuJoCo model stepped alone (``mj_step`` of the standing robot, no CAN, no
  firmware): the emulator's physical limit. Each lockstep run is preceded by one of these,
  and each case reports the median of its runs' ratios to it (the gate: ratios hold on a
  shared machine where absolute speeds do not).

``--profile`` adds a cProfile of one direct lockstep run (top functions by own time).
"""
import argparse
import json
import statistics
import sys
import time

TARGETS = {"lockstep_virtual_rtf": 5.0, "lockstep_direct_rtf": 20.0,
           "lockstep_direct_trot_rtf": 20.0,
           "lockstep_micropython_rtf": 1.0}
# Lowest ratio of each case's real-time factor to MuJoCo's alone (issue 14's gate).
RATIO_TARGETS = {"lockstep_direct": 0.20, "lockstep_virtual": 0.06,
                 "lockstep_micropython": 0.05}


def _percentile(sorted_vals, p):
    if not sorted_vals:
        return None
    k = min(len(sorted_vals) - 1, max(0, int(round(p / 100.0 * len(sorted_vals) + 0.5)) - 1))
    return sorted_vals[k]


def mujoco_alone_rtf(seconds):
    """Real-time factor of the emulator's MuJoCo model (the standing robot, 1 ms steps)
    stepped alone by ``mujoco.mj_step``: what no emulator of this model can exceed."""
    import mujoco

    from sim_hil import physics
    robot_physics = physics.RobotPhysics("standing")
    model, data = robot_physics.model, robot_physics.data
    n = int(round(seconds * 1000))
    step = mujoco.mj_step
    t0 = time.perf_counter()
    for _ in range(n):
        step(model, data)
    return n * 1e-3 / (time.perf_counter() - t0)


def _stand_emulator(can, firmware, seed=0):
    from sim_hil.runner import Emulator
    return Emulator(scene="flat", seed=seed, can=can, firmware=firmware, link="queue",
                    initial="lying")


def _controller(scenario):
    """``stand``: stand up (0.5 s) and hold; ``trot``: stand up, hold 0.2 s, then trot
    forward at 0.3 m/s with the trot planner on the host (``pupper sim run``'s scenario)."""
    from sim_hil.scripts import StandController
    if scenario == "stand":
        return StandController(stand_s=0.5)
    if scenario == "trot":
        from host_sdk.cli_cmds.sim import TrotAfterStand
        return StandController(stand_s=0.5, hold_s=0.2, after=TrotAfterStand(vx=0.3))
    raise ValueError("scenario must be stand or trot, got %r" % (scenario,))


def _split_run(robot, ctl, end_tick):
    """``ctl`` on ``robot`` until emulator tick ``end_tick``, in a loop that does what
    ``StandController.run`` and ``Emulator.step`` do (without the emulator's lock, tick-time
    and mode bookkeeping), timing three parts: host (the script's action and the client
    taking the frames that arrived, spread over the ticks until its next action), the
    firmware tick and the plant step. The ARM request, which blocks on the emulator
    stepping itself, is done first and not timed."""
    from sim_hil.runner import TICK_US
    emu = robot.transport.emulator
    fw, plant, clock = emu.firmware, emu.plant, emu.clock
    perf = time.perf_counter
    t_host, t_fw, t_plant = [], [], []
    ctl.step(robot, emu.ticks)
    while emu.ticks < end_tick:
        wake = min(emu.ticks + ctl.idle_ticks(emu.ticks), end_tick)
        ticks = wake - emu.ticks
        while emu.ticks < wake:
            a = perf()
            fw.tick(clock.now_us)
            b = perf()
            plant.step()
            c = perf()
            clock.now_us += TICK_US
            emu.ticks += 1
            t_fw.append(b - a)
            t_plant.append(c - b)
        a = perf()
        robot.telemetry()
        if emu.ticks < end_tick:
            ctl.step(robot, emu.ticks)
        t_host.extend([(perf() - a) / ticks] * ticks)
    return t_host, t_fw, t_plant


def lockstep_once(can, firmware, seconds, breakdown=True, scenario="stand"):
    """One lockstep run of ``scenario`` (see ``_controller``) on ``host_sdk.Pupper`` over the
    lockstep transport, from the client's handshake to ``seconds`` of simulated time;
    returns the real-time factor of the script's run and, with ``breakdown``, the per-tick
    split (``_split_run``). Without ``breakdown`` it is ``StandController.run``, what
    ``pupper sim run`` does."""
    from sim_hil.sdk_port import lockstep_client
    robot = lockstep_client(_stand_emulator(can, firmware))
    try:
        emu = robot.transport.emulator
        ctl = _controller(scenario)
        start = emu.ticks
        end = int(round(seconds * 1000))
        perf = time.perf_counter
        t0 = perf()
        if breakdown:
            t_host, t_fw, t_plant = _split_run(robot, ctl, end)
        else:
            ctl.run(robot, seconds - emu.sim_time_s)
        wall = perf() - t0
        sim_s = (emu.ticks - start) * 1e-3
        out = {"sim_s": sim_s, "wall_s": wall, "rtf": sim_s / wall,
               "phase": ctl.phase, "mode": emu.mode_name, "scenario": scenario,
               "base_x_m": float(emu.plant.state().base_pos[0])}
        if breakdown:
            for name, vals in (("host", t_host), ("firmware", t_fw), ("plant", t_plant)):
                vals.sort()
                out[name + "_median_us"] = vals[len(vals) // 2] * 1e6
                out[name + "_p99_us"] = _percentile(vals, 99) * 1e6
                out[name + "_mean_us"] = sum(vals) / len(vals) * 1e6
            # noise-robust estimate: 1 ms over the sum of the per-part medians (a shared VM's
            # stalls inflate the wall time of a whole run, rarely the median tick)
            out["rtf_from_medians"] = 1000.0 / (out["host_median_us"] + out["firmware_median_us"]
                                                + out["plant_median_us"])
        return out
    finally:
        robot.close()


def lockstep(can, firmware, seconds, repeats, scenario="stand"):
    """``repeats`` runs of the script on the client (the real-time factor users get), each after
    one of MuJoCo alone, then ``repeats`` instrumented runs for the per-tick split."""
    runs, mujoco_rtfs = [], []
    for _ in range(repeats):
        mujoco_rtfs.append(mujoco_alone_rtf(seconds))
        runs.append(lockstep_once(can, firmware, seconds, breakdown=False, scenario=scenario))
    split = [lockstep_once(can, firmware, seconds, scenario=scenario) for _ in range(repeats)]
    rtfs = [r["rtf"] for r in runs]
    best = sorted(split, key=lambda r: r["rtf"])[len(split) // 2]
    res = {"can": can, "firmware": firmware, "scenario": scenario,
           "rtf_median": statistics.median(rtfs), "rtf_runs": rtfs,
           "median_run": best, "mujoco_rtf_runs": mujoco_rtfs,
           "mujoco_rtf_median": statistics.median(mujoco_rtfs),
           "ratio_to_mujoco": statistics.median(r / m for r, m in zip(rtfs, mujoco_rtfs)),
           "rtf_from_medians": statistics.median(r["rtf_from_medians"] for r in split)}
    return res


def realtime(seconds, with_client):
    """Real-time mode lateness, idle or with the SDK client commanding over the pty."""
    from sim_hil.runner import Emulator, standing_pose
    emu = Emulator(scene="flat", seed=0, can="direct", firmware="cpython", link="pty",
                   initial="standing")
    client_info = None
    try:
        emu.start()
        if with_client:
            from host_sdk import JointPDCommand, Pupper
            with Pupper.connect(emu.serial_path, handle_signals=False) as robot:
                robot.arm()
                cmd = JointPDCommand(q_ref=standing_pose(), kp=6.0, kd=0.3)
                end = time.monotonic() + seconds
                sent = 0
                while time.monotonic() < end:
                    robot.send(cmd)
                    sent += 1
                    time.sleep(0.01)
                tele = robot.telemetry()
                client_info = {"commands_sent": sent, "mode": str(tele.mode_name),
                               "link": robot.link_stats() if hasattr(robot, "link_stats")
                               else None}
        else:
            time.sleep(seconds)
        stats = emu.stop()
    finally:
        emu.close()
    stats["with_client"] = with_client
    if client_info is not None:
        stats["client"] = client_info
    return stats


def realtime_baseline(seconds):
    """The real-time loop's schedule (``SlotPacer`` at the emulator's 1 kHz) with no work
    at all: what the machine itself does to a real-time loop (VM stalls, other processes),
    for comparison."""
    from firmware_py.boards._linux import SlotPacer
    from sim_hil.runner import TICK_S
    pacer = SlotPacer(TICK_S)
    t0 = pacer.start()
    while pacer.wait() - t0 < seconds:
        pass
    out = pacer.lateness.summary()
    out["missed_ticks"] = pacer.missed
    return out


def profile_direct(seconds):
    import cProfile
    import io
    import pstats
    from sim_hil.scripts import StandController
    from sim_hil.sdk_port import lockstep_client
    with lockstep_client(_stand_emulator("direct", "cpython")) as robot:
        ctl = StandController(stand_s=0.5)
        pr = cProfile.Profile()
        pr.enable()
        ctl.run(robot, seconds - robot.transport.emulator.sim_time_s)
        pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(25)
    return buf.getvalue()


def _fmt_lockstep(r):
    m = r["median_run"]
    return ("  %-5s %-8s %-11s RTF %5.1fx (runs %s) = %.3f of MuJoCo alone (%.1fx)   per "
            "tick: host %5.1f us, firmware %6.1f us, plant %6.1f us (medians)" % (
                r.get("scenario", "stand"), r["can"], r["firmware"], r["rtf_median"],
                ", ".join("%.1f" % x for x in r["rtf_runs"]),
                r["ratio_to_mujoco"], r["mujoco_rtf_median"],
                m["host_median_us"], m["firmware_median_us"], m["plant_median_us"]))


def _budget_lines(results):
    """Per target: the time per tick it allows and where the measured median tick goes."""
    out = []
    for key, target in TARGETS.items():
        r = results.get(key.replace("_rtf", ""))
        if r is None:
            continue
        m = r["median_run"]
        parts = [(name, m[name + "_median_us"]) for name in ("host", "firmware", "plant")]
        total = sum(v for _, v in parts)
        allowed = 1000.0 / target
        r["budget_us"] = {"allowed": allowed, "median_tick": total}
        r["budget_us"].update(parts)
        over = total - allowed
        out.append("%-26s %5.0f us allowed; median tick %5.0f us = %s%s" % (
            key, allowed, total, " + ".join("%s %.0f" % p for p in parts),
            ("  (%.0f us over)" % over) if over > 0 else ""))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sim", description=__doc__.split(
        "\n\n")[0])
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--seconds", type=float, default=3.0,
                    help="simulated seconds per lockstep run (default: %(default)s)")
    ap.add_argument("--rt-seconds", type=float, default=3.0,
                    help="wall seconds per real-time run (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=5, help="runs per case (default: 5)")
    ap.add_argument("--skip-micropython", action="store_true")
    ap.add_argument("--skip-realtime", action="store_true",
                    help="only the lockstep cases (the gate)")
    ap.add_argument("--profile", action="store_true",
                    help="print a cProfile of a direct lockstep run")
    args = ap.parse_args(argv)

    results = {"python": sys.version.split()[0]}
    print("lockstep (stand: stand up and hold, JOINT_PD at 200 Hz; trot: stand up, then the "
          "trot planner at 0.3 m/s, JOINT_PD at 100 Hz; CPython core):")
    for can in ("virtual", "direct"):
        r = lockstep(can, "cpython", args.seconds, args.repeats)
        results["lockstep_%s" % can] = r
        print(_fmt_lockstep(r))
    r = lockstep("direct", "cpython", args.seconds, args.repeats, scenario="trot")
    results["lockstep_direct_trot"] = r
    print(_fmt_lockstep(r))
    if not args.skip_micropython:
        r = lockstep("direct", "micropython", args.seconds, args.repeats)
        results["lockstep_micropython"] = r
        print(_fmt_lockstep(r))
    for with_client in (() if args.skip_realtime else (None, False, True)):
        if with_client is None:
            print("real time (1 kHz, wall clock):")
            _print_realtime_baseline(results, args.rt_seconds)
        else:
            _print_realtime(results, args.rt_seconds, with_client)
    _print_targets(results)
    if args.profile:
        text = profile_direct(args.seconds)
        results["profile_direct"] = text
        print(text)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
            f.write("\n")
    return 0


def _print_realtime_baseline(results, seconds):
    base = realtime_baseline(seconds)
    results["realtime_empty_loop"] = base
    print("  %-12s lateness median %6.1f us  p99 %7.1f us  max %8.1f us  missed %d of %d "
          "ticks" % ("empty loop", base["median_us"], base["p99_us"], base["max_us"],
                     base["missed_ticks"], base["ticks"]))


def _print_realtime(results, seconds, with_client):
    try:
        r = realtime(seconds, with_client)
    except Exception as e:  # report, keep going: the other numbers still count
        r = {"error": repr(e), "with_client": with_client}
    results["realtime_client" if with_client else "realtime_idle"] = r
    if "error" in r:
        print("  %-12s error: %s" % ("client" if with_client else "idle", r["error"]))
    else:
        print("  %-12s lateness median %6.1f us  p99 %7.1f us  max %8.1f us  missed %d of "
              "%d ticks" % ("client" if with_client else "idle", r["median_us"],
                            r["p99_us"], r["max_us"], r["missed_ticks"], r["ticks"]))


def _print_targets(results):
    checks = {}
    for key, target in TARGETS.items():
        r = results.get(key.replace("_rtf", ""))
        if r is None:
            continue
        checks[key] = {"value": r["rtf_median"], "target": target,
                       "met": r["rtf_median"] >= target}
    results["targets"] = checks
    print("targets:")
    for key, c in checks.items():
        print("  %-26s %6.1fx  (target >= %.0fx)  %s" % (
            key, c["value"], c["target"], "met" if c["met"] else "MISSED"))
    ratios = {}
    for key, target in RATIO_TARGETS.items():
        r = results.get(key)
        if r is not None:
            ratios[key] = {"value": r["ratio_to_mujoco"], "target": target,
                           "met": r["ratio_to_mujoco"] >= target}
            print("  %-26s %6.3f of MuJoCo alone (target >= %.2f)  %s" % (
                key + "_ratio", r["ratio_to_mujoco"], target,
                "met" if ratios[key]["met"] else "MISSED"))
    results["ratio_targets"] = ratios
    budget = _budget_lines(results)
    if budget:
        print("per-tick budget (medians; a target of Nx leaves "
              "1000/N us per simulated ms):")
        for line in budget:
            print("  " + line)


if __name__ == "__main__":
    sys.exit(main())
