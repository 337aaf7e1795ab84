"""Shared bits of the SDK subcommands (``info``, ``monitor``, ``log``, ``calibrate``, ...);
not a command."""
import os
import sys

DEFAULT_PORT = os.environ.get("PUPPER_PORT", "sim")

PORT_HELP = ("serial path (/dev/ttyACM0, the emulator's /dev/pts/N), pyserial URL, or 'sim' "
             "for the in-process emulator (default: $PUPPER_PORT or 'sim'; now %(default)s)")


def add_port_arguments(parser, port_help=PORT_HELP):
    """``--port`` (default $PUPPER_PORT or 'sim') and ``--timeout`` (s, default 3)."""
    parser.add_argument("--port", default=DEFAULT_PORT, help=port_help)
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="seconds to wait for the handshake and for answers "
                             "(default: %(default)s)")


def add_session_arguments(parser, port_help):
    """The options of a command that drives the robot through ``open_session`` (``trot``,
    ``teleop``): ``--port`` (default None: $PUPPER_PORT or 'sim'), ``--realtime``,
    ``--firmware``, ``--seed``, ``--timeout``."""
    parser.add_argument("--port", default=None, help=port_help)
    parser.add_argument("--realtime", action="store_true",
                        help="with --port sim: run the emulator in real time behind its pty "
                             "and drive it through the SDK client (the real robot's path)")
    parser.add_argument("--firmware", choices=("cpython", "micropython"), default=None,
                        help="emulator firmware (default: the port's, cpython)")
    parser.add_argument("--seed", type=int, default=None, help="emulator seed")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="handshake timeout on a serial port (default: %(default)s)")


def add_gait_arguments(parser):
    """``--mode`` (joint_pd | cartesian; default: the gait's) and ``--gait FILE``."""
    parser.add_argument("--mode", choices=("joint_pd", "cartesian"), default=None,
                        help="firmware mode for the planner's targets: joint targets through "
                             "IK (JOINT_PD) or foot targets (CARTESIAN_IMPEDANCE) (default: "
                             "the gait's, joint_pd)")
    parser.add_argument("--gait", metavar="FILE", help="gait parameters JSON (see "
                        "docs/benchmarks.md; e.g. gaits/reference.json)")


def connect(args, **kwargs):
    """A client for a read-only tool: it never arms, so it neither disarms on exit nor takes
    over SIGINT (Ctrl-C ends the tool; a controlling script keeps its own safety)."""
    from host_sdk.client import Pupper

    kwargs.setdefault("disarm_on_close", False)
    kwargs.setdefault("handle_signals", False)
    return Pupper.connect(args.port, timeout=args.timeout, **kwargs)


def fail(cmd, error):
    sys.stderr.write("pupper %s: error: %s\n" % (cmd, error))
    return 1


def host_package_version():
    try:
        from importlib.metadata import version
        return version("pupper")
    except Exception:
        return "unknown"
