"""``pupper demo``: the emulator with the firmware in the loop stands up and trots forward.

No robot needed: the emulated Pupper (MuJoCo, M2006 actuators, C610s on two CAN buses)
runs in lockstep with the real firmware core (CPython, or the MicroPython unix port), the
trot planner drives it through the protocol, and a PNG shows what happened.
"""
import math
import time

NAME = "demo"
HELP = "emulated Pupper, firmware in the loop: stand up, trot forward, report and plot"


def add_arguments(parser):
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="seconds of trotting after the stand-up (default: %(default)s)")
    parser.add_argument("--firmware", choices=("cpython", "micropython"), default="cpython",
                        help="firmware in the loop: the core in this process, or the same "
                             "core under the MicroPython unix port (default: %(default)s)")
    parser.add_argument("--vx", type=float, default=0.5,
                        help="forward speed command, m/s (default: %(default)s)")
    parser.add_argument("--mode", choices=("joint_pd", "cartesian"), default="joint_pd",
                        help="firmware mode the planner's targets use (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="emulator seed (default: 0)")
    parser.add_argument("--plot", metavar="FILE", default="demo.png",
                        help="PNG of the body trajectory, height and joint currents "
                             "(default: %(default)s; '' for none)")
    parser.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


def run(args):
    from host_sdk.paper_benchmarks.common import write_json
    from host_sdk.cli_cmds._sdk_common import fail
    from host_sdk.cli_cmds.trot import print_link, summary
    from host_sdk.errors import PupperError
    from host_sdk.locomotion import ProgressLine, open_session, run_trot

    if not (math.isfinite(args.seconds) and args.seconds > 0):
        return fail(NAME, "--seconds must be a positive number, got %r" % args.seconds)
    if not math.isfinite(args.vx):
        return fail(NAME, "--vx must be a finite number, got %r" % args.vx)
    t0 = time.perf_counter()
    try:
        progress = ProgressLine(enabled=not args.quiet)
        with open_session("sim", firmware=args.firmware, seed=args.seed) as session:
            startup = time.perf_counter() - t0
            traj = run_trot(session, vx=args.vx, seconds=args.seconds, mode=args.mode,
                            progress=progress)
            emu = session.emulator
            sim_s, emu_wall = emu.sim_time_s, emu.wall_s
            can = emu.plant.can_stats()
        progress.done()
    except PupperError as e:
        return fail(NAME, e)
    s = summary(traj)
    wall = time.perf_counter() - t0
    print("pupper demo: emulated Pupper, %s firmware in the loop, lockstep, seed %d" % (
        args.firmware, args.seed))
    print("stood up in %.1f s, trotted %.2f s at vx %.2f m/s (%s)" % (
        traj.trot_start_s or 0.0, s["trot_seconds"], args.vx, args.mode))
    print("distance: %.3f m forward, %+.3f m sideways; average speed %.3f m/s" % (
        s["forward_distance_m"], s["lateral_m"], s["average_speed_m_s"]))
    print_link(s["link"])
    print("CAN: %s" % "; ".join("bus %d %d frames, load %.0f %%, %d late, %d dropped" % (
        c.get("bus", i), c.get("frames", 0), 100.0 * c.get("load", 0.0),
        c.get("late_frames", 0), c.get("dropped_frames", 0)) for i, c in enumerate(can)))
    print("simulated %.1f s in %.1f s (%.1fx real time; %.1f s total with start-up %.1f s)" % (
        sim_s, emu_wall, sim_s / emu_wall if emu_wall > 0 else 0.0, wall, startup))
    if s["failed"]:
        print("FAILED: %s" % s["failure_reason"])
    if args.plot:
        from host_sdk.paper_benchmarks.plots import plot_demo
        plot_demo(traj, args.plot, title="pupper demo: %.2f m in %.1f s (%.2f m/s), %s "
                  "firmware" % (s["forward_distance_m"], s["trot_seconds"],
                                s["average_speed_m_s"], args.firmware))
        print("plot: %s" % args.plot)
    if args.json:
        write_json(args.json, dict(s, firmware=args.firmware, seed=args.seed, vx=args.vx,
                                   sim_seconds=sim_s, wall_seconds=wall, can=can))
        print("report: %s" % args.json)
    return 0 if (not s["failed"] and s["forward_distance_m"] > 0) else 1
