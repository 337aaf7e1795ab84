"""``pupper characterize``: the paper's actuator dynamometer experiments, with figures."""
import os
import sys

NAME = "characterize"
HELP = ("actuator characterisation: torque vs current at several speeds, friction-model fit "
        "(R^2, coefficients) and the torque Bode plot (emulator dyno or a robot with a "
        "leg lifted)")


def _floats(text):
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError("expected comma-separated numbers, got %r" % (text,))
    if not vals:
        raise ValueError("expected at least one number, got %r" % (text,))
    return vals


def add_arguments(parser):
    parser.add_argument("--port", default=os.environ.get("PUPPER_PORT", "sim"),
                        help="'sim' (or sim://?firmware=micropython&seed=N) for the "
                             "emulator's dyno in lockstep; otherwise a robot's serial port "
                             "(one leg lifted, see docs/characterization.md) "
                             "(default: $PUPPER_PORT or 'sim'; now %(default)s)")
    parser.add_argument("--method", choices=("dyno", "leg"),
                        help="dyno: the emulator's dyno scene (the default for sim ports); "
                             "leg: a lifted leg's knee against a known load over the SDK (the "
                             "default for other ports; on the emulator use "
                             "--port sim:initial=suspended)")
    parser.add_argument("--json", metavar="FILE", help="write the full report as JSON")
    parser.add_argument("--plot-dir", metavar="DIR", default=".",
                        help="where to save actuator_torque_current.png and actuator_bode.png "
                             "(default: %(default)s)")
    parser.add_argument("--no-plots", action="store_true", help="do not write PNGs")
    parser.add_argument("--quick", action="store_true",
                        help="reduced sweep (4 speeds x 4 currents, 5 frequencies)")
    parser.add_argument("--speeds", metavar="W,...",
                        help="output speeds in rad/s, e.g. --speeds=-30,-10,0,10,30 (the "
                             "default; write = before a list that starts with -)")
    parser.add_argument("--currents", metavar="I,...",
                        help="currents in A (default -10..10 step 1)")
    parser.add_argument("--freqs", metavar="F,...",
                        help="Bode frequencies in Hz (default 1..40, 17 points)")
    parser.add_argument("--bode-speed", type=float, default=2.0, metavar="W",
                        help="shaft speed during the sine sweep, rad/s (default %(default)s)")
    parser.add_argument("--firmware", choices=("cpython", "micropython"),
                        help="emulator: firmware runtime (overrides the port string)")
    parser.add_argument("--seed", type=int, help="emulator: seed (overrides the port string)")
    robot = parser.add_argument_group("real robot (one leg lifted)")
    robot.add_argument("--leg", default="FR", choices=("FR", "FL", "BR", "BL"),
                       help="the lifted leg whose knee is characterised (default FR)")
    robot.add_argument("--load-mass-kg", type=float, default=0.0,
                       help="known mass hung at the foot, kg (default 0: the lower leg only)")
    robot.add_argument("--timeout", type=float, default=3.0, metavar="S",
                       help="handshake/answer timeout, s (default %(default)s)")


def _progress(what, k, n):
    if sys.stderr.isatty():
        sys.stderr.write("\r%s: %d/%d " % (what, k, n))
        if k == n:
            sys.stderr.write("\n")
        sys.stderr.flush()


def run(args):
    import json

    from host_sdk import characterize as ch
    from host_sdk.errors import PupperError

    try:
        speeds = _floats(args.speeds) if args.speeds else (
            ch.QUICK_SPEEDS_RAD_S if args.quick else ch.DEFAULT_SPEEDS_RAD_S)
        currents = _floats(args.currents) if args.currents else (
            ch.QUICK_CURRENTS_A if args.quick else ch.DEFAULT_CURRENTS_A)
        freqs = _floats(args.freqs) if args.freqs else (
            ch.QUICK_FREQS_HZ if args.quick else ch.DEFAULT_FREQS_HZ)
    except ValueError as e:
        sys.stderr.write("pupper characterize: error: %s\n" % e)
        return 2
    try:
        is_sim = args.port == "sim" or args.port.startswith("sim:")
        method = args.method or ("dyno" if is_sim else "leg")
        if method == "dyno" and not is_sim:
            raise ValueError("--method dyno needs the emulator (--port sim); a robot is "
                             "characterised with --method leg")
        if method == "dyno":
            from host_sdk import extensions
            opts = extensions.load("parse_sim_port")(args.port)
            firmware = args.firmware or opts.get("firmware", "cpython")
            seed = args.seed if args.seed is not None else int(opts.get("seed", 0))
            sim_dyno = extensions.load("SimDyno")
            with sim_dyno(firmware=firmware, seed=seed, can=opts.get("can", "direct")) as rig:
                report = ch.characterize(rig, speeds, currents, freqs,
                                         bode_speed_rad_s=args.bode_speed,
                                         progress=_progress)
        else:
            sys.stderr.write("pupper characterize: robot on %s: its body must be held on a "
                             "stand with leg %s hanging free (%.3g kg at its foot); the knee "
                             "will sweep %.1f..%.1f rad\n" % (
                                 args.port, args.leg, args.load_mass_kg,
                                 ch.LEG_KNEE_RANGE_RAD[0], ch.LEG_KNEE_RANGE_RAD[1]))
            report = ch.characterize_leg(args.port, leg=args.leg,
                                         load_mass_kg=args.load_mass_kg,
                                         quick=args.quick, timeout_s=args.timeout,
                                         progress=_progress,
                                         speeds_rad_s=speeds if args.speeds else None)
    except (PupperError, ValueError) as e:
        sys.stderr.write("pupper characterize: error: %s\n" % e)
        return 1
    print(ch.summary_text(report))
    if not args.no_plots:
        os.makedirs(args.plot_dir, exist_ok=True)
        paths = ch.save_figures(report, args.plot_dir)
        report["figures"] = paths
        for p in paths:
            print("figure: %s" % p)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(ch.jsonable(report), f, indent=1)
        print("report: %s" % args.json)
    return 0
