"""``pupper teleop``: stand up, then drive the trot planner by keyboard or gamepad."""
import math
import sys

NAME = "teleop"
HELP = ("stand up, then drive the trot planner live from the keyboard (terminal, works over "
        "SSH) or a PS4 gamepad (evdev), with a dead-man rule")


GAMEPAD_HELP = ("L1 on/off R1 trot L-stick move R-stick turn/pitch D-pad height/roll "
                "PS/Esc quit")


def _view_module():
    """``host_sdk.view`` (the live Foxglove view) or None when it is not there."""
    try:
        import host_sdk.view as view
    except ImportError:
        return None
    return view


def add_arguments(parser):
    from host_sdk.cli_cmds._sdk_common import add_gait_arguments, add_session_arguments

    add_session_arguments(parser, "serial path (/dev/ttyACM0, the emulator's /dev/pts/N), "
                          "pyserial URL, or 'sim' / 'sim:OPTIONS': the emulator in this "
                          "process, in lockstep kept at the wall clock (default: "
                          "$PUPPER_PORT or 'sim')")
    parser.add_argument("--input", choices=("keyboard", "gamepad"), default="keyboard",
                        help="keyboard in this terminal, or a gamepad over evdev (needs the "
                             "'gamepad' extra) (default: %(default)s)")
    add_gait_arguments(parser)
    parser.add_argument("--gamepad", metavar="DEVICE", default=None,
                        help="evdev device (/dev/input/eventN; default: the first DualShock 4 "
                             "or gamepad found)")
    parser.add_argument("--gamepad-map", metavar="FILE", default=None,
                        help="JSON override of the gamepad mapping (docs/teleop.md)")
    parser.add_argument("--replay", metavar="FILE", default=None,
                        help="with --input gamepad: replay a recorded evdev event stream "
                             "(JSON, as tests/fixtures/ps4_drive.json) instead of a device")
    parser.add_argument("--deadman-s", type=float, default=0.5, metavar="S",
                        help="no input for this long -> velocity ramps to zero and the robot "
                             "stands (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=None, metavar="S",
                        help="end after S seconds (default: until Esc / Ctrl-C)")
    parser.add_argument("--summary", metavar="FILE", help="write a JSON summary at exit "
                        "(distance travelled, time per phase, faults, link, event log)")
    parser.add_argument("--quiet", action="store_true", help="no status line")
    view = _view_module()
    if view is not None:
        view.add_view_arguments(parser)
    else:
        parser.add_argument("--view", action="store_true",
                            help="serve the live 3D view to Foxglove (needs host_sdk.view and "
                                 "the foxglove extra)")


def _make_source(args, settings):
    """The input backend(s) for ``args`` (the caller closes them)."""
    from host_sdk.teleop.control import CombinedInput
    from host_sdk.teleop.keyboard import KeyboardInput

    if args.input == "keyboard":
        return KeyboardInput(settings), True
    from host_sdk.teleop import gamepad
    mapping = gamepad.GamepadMap.load(args.gamepad_map) if args.gamepad_map else None
    if args.replay:
        pad = gamepad.ReplayGamepad(settings, gamepad.load_recording(args.replay), mapping,
                                    quit_after_s=None)
    else:
        pad = gamepad.GamepadInput(settings, args.gamepad, mapping)
    if sys.stdin.isatty():   # Esc / Ctrl-C in the terminal still quit
        return CombinedInput([pad, KeyboardInput(settings, quit_only=True)]), False
    return pad, False


def run(args):
    from host_sdk.cli_cmds._sdk_common import DEFAULT_PORT, fail
    from host_sdk.errors import PupperError
    from host_sdk.locomotion import GaitParams
    from host_sdk.teleop.control import TeleopSettings

    port = args.port or DEFAULT_PORT
    if not (math.isfinite(args.deadman_s) and args.deadman_s > 0):
        return fail(NAME, "--deadman-s must be a positive number, got %r" % args.deadman_s)
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        return fail(NAME, "--seconds must be a positive number, got %r" % args.seconds)
    if args.replay and args.input != "gamepad":
        return fail(NAME, "--replay needs --input gamepad")
    view = None
    if getattr(args, "view", False):
        mod = _view_module()
        if mod is None:
            return fail(NAME, "--view needs the live view (host_sdk.view, with the foxglove "
                              "extra: pip install 'pupper[dev]'), which is not installed")
    source = None
    summary = None
    code = 0
    import signal

    def on_term(signum, frame):   # unwind: disarm, restore the terminal
        raise SystemExit(128 + signum)

    try:
        previous_term = signal.signal(signal.SIGTERM, on_term)
    except (ValueError, OSError):
        previous_term = None
    try:
        gait = GaitParams.load(args.gait) if args.gait else GaitParams()
        settings = TeleopSettings.from_planner(gait.planner_config(),
                                               deadman_s=args.deadman_s)
        source, start_active = _make_source(args, settings)
        mod = _view_module()
        if mod is not None:
            view = mod.open_view_from_args(args)
        summary, code = _drive(args, port, gait, settings, source, start_active, view)
    except PupperError as e:
        code = fail(NAME, e)
    except ImportError as e:
        code = fail(NAME, e)
    finally:
        if source is not None:
            source.close()
        if view is not None:
            view.close()
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    if summary is not None:
        _report(args, summary)
    return code


def _drive(args, port, gait, settings, source, start_active, view):
    """Open the session and run the teleop loop; (summary, exit code). The robot is
    disarmed (damped, then idle) at the end, as the SDK does at exit."""
    from host_sdk.locomotion import open_session
    from host_sdk.teleop.drive import StatusLine, TeleopDriver

    status = StatusLine(enabled=not args.quiet)
    with open_session(port, realtime=args.realtime, firmware=args.firmware,
                      seed=args.seed, timeout_s=args.timeout) as session:
        driver = TeleopDriver(session, source, mode=args.mode, gait=gait,
                              settings=settings, start_active=start_active,
                              status=status, view=view, pace=session.lockstep,
                              max_seconds=args.seconds,
                              help_line=None if args.input == "keyboard" else GAMEPAD_HELP)
        interrupted = None
        try:
            summary = driver.run()
        except (KeyboardInterrupt, SystemExit) as e:
            interrupted = 130 if isinstance(e, KeyboardInterrupt) else e.code
            driver._event("interrupted (%s)" % ("SIGINT" if interrupted == 130
                                                else "SIGTERM"))
            summary = driver.summary()
        finally:
            session.disarm()
    code = interrupted if interrupted is not None else 1 if summary.get("fault") else 0
    return summary, code


def _report(args, summary):
    from host_sdk.paper_benchmarks.common import write_json

    d = summary.get("distance")
    if d:
        print("teleop %.1f s: %+.3f m forward, %+.3f m sideways, path %.3f m (%s)" % (
            summary["seconds"], d["forward_m"], d["lateral_m"], d["path_m"], d["source"]))
    if summary.get("fault"):
        print("FAULT: %s" % summary["fault"])
    if args.summary:
        write_json(args.summary, summary)
        print("summary: %s" % args.summary)
