"""``pupper log``: record every telemetry frame (and events) to MCAP, optionally CSV too."""
import os
import sys
import time

from host_sdk.cli_cmds._sdk_common import add_port_arguments, connect, fail

NAME = "log"
HELP = "record telemetry to an MCAP file (opens in Foxglove), optionally exported as CSV"


def add_arguments(parser):
    add_port_arguments(parser)
    parser.add_argument("-o", "--output", required=True, metavar="FILE.mcap",
                        help="MCAP file to write")
    parser.add_argument("--seconds", type=float, default=None, metavar="S",
                        help="record for S seconds (default: until Ctrl-C)")
    parser.add_argument("--csv", default=None, metavar="FILE",
                        help="also export the telemetry as CSV when done")
    parser.add_argument("--scene-rate", type=float, default=50.0, metavar="HZ",
                        help="frames per second on the 3D-view channels (/tf, the URDF, "
                             "joints, IMU, ...; 0: none) (default: %(default)s)")


def run(args):
    from host_sdk.errors import PupperError
    from host_sdk.log import Recorder

    err = sys.stderr
    tty = err.isatty()
    try:
        with connect(args) as robot:
            rec = Recorder(robot, args.output, csv_path=args.csv,
                           scene_rate_hz=args.scene_rate)
            t0 = time.monotonic()
            end = None if args.seconds is None else t0 + args.seconds
            next_report = t0
            try:
                while end is None or time.monotonic() < end:
                    time.sleep(0.05 if end is None else max(0.0, min(0.05, end - time.monotonic())))
                    now = time.monotonic()
                    if now >= next_report:
                        size = os.path.getsize(args.output) if os.path.exists(args.output) else 0
                        line = "recording %s: %6.1f s%s  %8d frames  %d dropped  %.2f MB" % (
                            args.output, now - t0,
                            "" if end is None else " / %.1f s" % args.seconds,
                            rec.frames, rec.dropped, size / 1e6)
                        err.write(("\r" + line) if tty else (line + "\n"))
                        err.flush()
                        next_report = now + (0.25 if tty else 1.0)
            except KeyboardInterrupt:
                pass
            finally:
                rec.close()
            stats = robot.stats
    except PupperError as e:
        return fail(NAME, e)
    if tty:
        err.write("\n")
    print("wrote %s: %d telemetry frames (%d on the 3D-view channels), %d commands, %d "
          "events, %d frames missing on the link (decoder: %d crc errors, %d malformed)" % (
              args.output, rec.frames, rec.scene_frames, rec.commands, rec.events,
              rec.dropped, stats["crc_errors"], stats["malformed"]))
    if args.csv:
        print("wrote %s" % args.csv)
    return 0
