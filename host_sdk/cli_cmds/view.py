"""``pupper view``: serve the robot's live state to Foxglove (3D robot, joints, IMU, faults)."""
import sys
import time

from host_sdk.cli_cmds._sdk_common import add_port_arguments, connect, fail

NAME = "view"
HELP = "serve the robot's live state to Foxglove over its WebSocket protocol (3D view)"


def add_arguments(parser):
    add_port_arguments(parser)
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default: %(default)s; 0.0.0.0 exposes "
                             "the robot's state to the network)")
    parser.add_argument("--ws-port", type=int, default=8765, metavar="PORT",
                        help="WebSocket port (default: %(default)s; 0: any free port)")
    parser.add_argument("--rate", type=float, default=50.0, metavar="HZ",
                        help="frames published per second (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--write-layout", metavar="FILE.json", default=None,
                        help="write a Foxglove layout for these channels (3D robot, velocity "
                             "and attitude plots, status) to FILE and exit")


def run(args):
    from host_sdk.errors import PupperError
    from host_sdk.scene import emulator_ground_truth
    from host_sdk.view import LiveView

    if args.write_layout:
        from host_sdk.view import foxglove_layout_json
        try:
            text = foxglove_layout_json()
            with open(args.write_layout, "w") as f:
                f.write(text + "\n")
        except (PupperError, OSError) as e:
            return fail(NAME, e)
        print("wrote %s (Foxglove: Layouts -> Import from file)" % args.write_layout)
        return 0
    if not args.rate > 0:
        return fail(NAME, "--rate must be > 0, got %r" % args.rate)
    try:
        with LiveView(host=args.host, port=args.ws_port, max_rate_hz=None) as view:
            print("foxglove: %s" % view.url, flush=True)
            with connect(args) as robot:
                # On the "sim" port the emulator runs in this process: its ground truth too.
                emu = getattr(getattr(robot, "_transport", None), "emulator", None)
                sys.stderr.write("pupper view: firmware %s on %s; in Foxglove open a "
                                 "WebSocket connection to %s; Ctrl-C stops\n" % (
                                     robot.info.firmware_version, robot.port, view.url))
                sys.stderr.flush()
                period = 1.0 / args.rate
                end = None if args.seconds is None else time.monotonic() + args.seconds
                try:
                    while end is None or time.monotonic() < end:
                        t0 = time.monotonic()
                        frame = robot.telemetry(wait=True)
                        gt = emulator_ground_truth(emu) if emu is not None else None
                        view.publish_telemetry(frame, ground_truth=gt)
                        time.sleep(max(0.0, period - (time.monotonic() - t0)))
                except KeyboardInterrupt:
                    pass
            published = view.published
    except PupperError as e:
        return fail(NAME, e)
    sys.stderr.write("pupper view: published %d frames\n" % published)
    return 0
