"""``pupper firmware``: build and inspect firmware images.

- ``pupper firmware build [--target T] [-o DIR]``: compile ``firmware_py`` and the portable
  protocol (.mpy, or .py for CircuitPython), write ``manifest.json`` and the loader.
- ``pupper firmware build --target micropython-teensy41-image|qemu-m7-image --micropython SRC``:
  build MicroPython itself with the firmware frozen in (``host_sdk.mpbuild``).
- ``pupper firmware show DIR``: check an image against its manifest (or a MicroPython image
  against its build-info.json) and summarise it.
- ``pupper firmware run --can IFACE:CHANNEL[,CHANNEL]``: the firmware core as a Linux
  process at 1 kHz (board ``linux-python-can``: CAN on any python-can interface, the host
  link on a pty). Prints ``serial: PATH`` first (flushed), then runs until Ctrl-C or
  SIGTERM (exit 0; zero current is sent on every bus before it exits); on stderr, like
  ``pupper sim serve``: the scheduling priority it got, warnings when ticks were missed
  and the lateness summary at the end.
"""
import os
import sys

from host_sdk.image_manifest import TARGETS
from host_sdk.mpbuild import NATIVE_TARGETS

NAME = "firmware"
HELP = "build a firmware image (.mpy + manifest) or show/verify one"


def add_arguments(parser):
    sub = parser.add_subparsers(dest="firmware_command", metavar="FWCOMMAND")
    sub.required = True
    b = sub.add_parser(
        "build", help="compile the firmware image for a board",
        description="Compile firmware_py and the portable protocol modules for a board "
                    "runtime and write manifest.json (versions, git revision, schema hash, "
                    "sha256 of every file) and the boot loader main.py. Reproducible: the "
                    "same sources give the same bytes.")
    b.add_argument("--target", choices=tuple(TARGETS) + tuple(NATIVE_TARGETS),
                   default="micropython-teensy4",
                   help="board runtime (default: %(default)s); the *-image targets build "
                        "MicroPython itself with the firmware frozen in (needs --micropython)")
    b.add_argument("-o", "--output", metavar="DIR",
                   help="output directory (default: build/firmware/TARGET); must be absent, "
                        "empty or a previous image")
    b.add_argument("--entry", default=None, metavar="MODULE:FUNC",
                   help="function the loader calls at boot (default: firmware_py.main:run)")
    b.add_argument("--march", default=None,
                   help="override mpy-cross -march (default: armv7emdp for Teensy 4.x, x64 "
                        "for unix)")
    b.add_argument("--source", default=None, metavar="DIR",
                   help="source tree holding firmware_py/ and protocol/ (default: the "
                        "installed one)")
    b.add_argument("--micropython", metavar="SRC", default=None,
                   help="*-image targets: MicroPython source tree or tarball (e.g. "
                        "../shared/micropython/micropython-src.tar.gz)")
    b.add_argument("--allow-micropython-commit", metavar="HASH", default=None,
                   help="*-image targets: build a MicroPython commit other than the pinned "
                        "one (name it)")
    b.add_argument("--make-var", action="append", default=[], metavar="NAME=VALUE",
                   help="*-image targets: extra make variable for the port build (recorded "
                        "in build-info.json)")
    b.set_defaults(_fw_run=_run_build)

    r = sub.add_parser(
        "run", help="run the firmware core as a Linux process on python-can buses",
        description="Run the firmware core (firmware_py, the same code as on the Teensy) at "
                    "1 kHz in this process, driving the C610s on a python-can interface (a "
                    "Pi's CAN HAT: socketcan:can0,can1; a USB adapter: slcan:/dev/ttyACM0,"
                    "/dev/ttyACM1 or gs_usb; the emulator: slcan ports of 'pupper sim serve "
                    "--can slcan'). The host link is a pty: the first line on stdout is "
                    "'serial: PATH', which the SDK and every pupper command open like "
                    "/dev/ttyACM0. Ctrl-C or SIGTERM stops it (zero current on every bus "
                    "first) and prints the tick lateness on stderr.")
    r.add_argument("--can", required=True, metavar="IFACE:CHANNEL[,CHANNEL]",
                   help="python-can interface and channels: bus 0 (front legs) then bus 1 "
                        "(rear legs), e.g. socketcan:can0,can1")
    r.add_argument("--bitrate", type=int, default=1000000,
                   help="CAN bitrate in bit/s passed to python-can (default: %(default)s; "
                        "SocketCAN takes it from 'ip link' instead)")
    r.add_argument("--can-option", action="append", default=[], metavar="NAME=VALUE",
                   help="extra keyword for python-can's Bus (repeatable; numbers are "
                        "converted), e.g. sleep_after_open=0 for slcan on a pty")
    r.add_argument("--imu", default="none", metavar="none|mpu6050:/dev/i2c-N[:ADDR]",
                   help="IMU: none (the attitude estimate stays level) or an MPU-6050 on a "
                        "Linux I2C bus, e.g. mpu6050:/dev/i2c-1 (address 0x68 unless given; "
                        "keep the robot still while the gyro bias is measured at start; "
                        "default: %(default)s)")
    r.add_argument("--can-log", metavar="FILE",
                   help="write every CAN frame received and sent with python-can's writers "
                        "(format by extension: .asc .blf .csv .log .trc ...)")
    r.add_argument("--store", metavar="FILE",
                   help="config store file (zero offsets, gains; default: "
                        "$XDG_CONFIG_HOME/pupper/firmware-config.bin)")
    r.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this many seconds (default: 0, run until stopped)")
    r.add_argument("--priority", choices=("auto", "normal"), default="auto",
                   help="auto: ask for SCHED_FIFO, else a lower nice value, and say on "
                        "stderr what was granted; normal: leave it (default: %(default)s)")
    r.set_defaults(_fw_run=_run_firmware)

    s = sub.add_parser("show", help="verify an image against its manifest and summarise it")
    s.add_argument("image", metavar="DIR", help="image directory")
    s.add_argument("--files", action="store_true", help="also list every file with its sha256")
    s.set_defaults(_fw_run=_run_show)


def run(args):
    from host_sdk.errors import PupperError
    try:
        return args._fw_run(args)
    except PupperError as e:
        print("error: %s" % e, file=sys.stderr)
        return 1


def _run_build(args):
    if args.target in NATIVE_TARGETS:
        return _run_build_native(args)
    from host_sdk import firmware_image
    out = args.output or os.path.join("build", "firmware", args.target)
    manifest = firmware_image.build_image(
        out, args.target, source_root=args.source,
        entry=args.entry or firmware_image.DEFAULT_ENTRY, march=args.march)
    print("built %s" % os.path.abspath(out))
    for line in firmware_image.describe(manifest):
        print("  " + line)
    return 0


def _run_build_native(args):
    from host_sdk import mpbuild
    for opt, value in (("--entry", args.entry), ("--march", args.march)):
        if value is not None:
            raise mpbuild.MicroPythonBuildError("%s does not apply to --target %s"
                                                % (opt, args.target))
    if not args.micropython:
        raise mpbuild.MicroPythonBuildError(
            "--target %s needs --micropython SRC (a MicroPython source tree or tarball, e.g. "
            "%s)" % (args.target, mpbuild.DEFAULT_BUNDLE))
    out = args.output or os.path.join("build", "firmware", args.target)
    info = mpbuild.build(args.target, args.micropython, out, source_root=args.source,
                         allow_commit=args.allow_micropython_commit,
                         extra_make_vars=args.make_var,
                         log=lambda msg: print(msg, file=sys.stderr))
    print("built %s" % os.path.abspath(out))
    for line in mpbuild.describe(info):
        print("  " + line)
    return 0


def _run_show(args):
    from host_sdk import firmware_image
    if (not os.path.exists(os.path.join(args.image, firmware_image.MANIFEST_NAME))
            and os.path.exists(os.path.join(args.image, "build-info.json"))):
        return _run_show_native(args)
    manifest = firmware_image.verify_image(args.image)
    print("image %s: all files match the manifest" % os.path.abspath(args.image))
    for line in firmware_image.describe(manifest):
        print("  " + line)
    if args.files:
        for rel, f in sorted(manifest["files"].items()):
            print("  %s  %7d  %s" % (f["sha256"], f["size"], rel))
    return 0


def _run_show_native(args):
    from host_sdk import mpbuild
    info = mpbuild.load_build_info(args.image)
    if info is None:
        raise mpbuild.MicroPythonBuildError(
            "image %s: a file does not match build-info.json (or it is unreadable)" % args.image)
    print("image %s: all files match build-info.json" % os.path.abspath(args.image))
    for line in mpbuild.describe(info):
        print("  " + line)
    if args.files:
        for f in info["frozen"]:
            print("  %s  %s" % (f["sha256"], f["path"]))
    return 0


# ---- run --------------------------------------------------------------------------------

def _option_value(text):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def can_options(pairs):
    """``["NAME=VALUE", ...]`` -> {NAME: value} (ints, floats, true/false converted)."""
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip():
            raise ValueError("--can-option %r: expected NAME=VALUE" % (pair,))
        out[name.strip()] = _option_value(value.strip())
    return out


def _run_firmware(args):
    import signal
    import threading
    import time

    from firmware_py import main as fw_main
    from host_sdk.cli_cmds.sim import ServeReporter

    backend = fw_main.board_module("linux-python-can")
    if args.seconds < 0 or args.seconds != args.seconds:
        sys.stderr.write("pupper firmware run: --seconds must be >= 0, got %r\n" % args.seconds)
        return 2
    try:
        options = can_options(args.can_option)
        board = backend.open_board(args.can, bitrate=args.bitrate, imu=args.imu,
                                   store_path=args.store, can_log=args.can_log,
                                   can_options=options)
    except (backend.BoardError, ValueError) as e:
        sys.stderr.write("pupper firmware run: %s\n" % e)
        return 2
    loop = fw_main.Loop(board)
    reporter = ServeReporter(sys.stderr, name="pupper firmware", lag_report=backend.lag_report)
    done = threading.Event()

    def watch():
        while not done.wait(0.2):
            reporter.poll(board, time.monotonic())

    def on_sigterm(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_sigterm)
    watcher = threading.Thread(target=watch, name="pupper-firmware-report", daemon=True)
    interface, channels = backend.parse_can_spec(args.can)
    try:
        sys.stdout.write("serial: %s\n" % board.host.path)
        sys.stdout.flush()
        sys.stderr.write("pupper firmware: board %s, CAN %s (%s), bitrate %d, IMU %s, store "
                         "%s%s; Ctrl-C stops\n" % (
                             board.name, interface,
                             ", ".join("bus %d %s" % (k, ch) for k, ch in enumerate(channels)),
                             args.bitrate, args.imu, board.store.path,
                             ", CAN log %s" % args.can_log if args.can_log else ""))
        sys.stderr.flush()
        watcher.start()
        if args.priority == "auto":       # the reporter too: it takes the GIL now and then
            board.raise_priority([watcher.native_id])
        else:
            board.priority = {"policy": "normal", "ok": False,
                              "note": "scheduling priority not raised (not asked for)"}
        reporter.started(board)
        max_ticks = int(round(args.seconds * 1000)) if args.seconds > 0 else None
        try:
            loop.run(max_ticks)
        except KeyboardInterrupt:
            pass
        loop.stop_motors()
    finally:
        signal.signal(signal.SIGTERM, old)
        done.set()
        rt = board.realtime_stats()
        board.close()
    reporter.finished(rt)
    can_line = "; ".join("bus %d: %d sent, %d send errors, %d received, %d ignored, %d "
                         "dropped at start" % (k, c["tx_frames"], c["tx_errors"],
                                               c["rx_frames"], c["ignored"], c["discarded"])
        for k, c in enumerate(rt["can"]))
    log = board.log
    logged = ""
    if log is not None:
        logged = "; %d frame(s) logged to %s%s" % (
            log.frames, args.can_log, " (log error: %s)" % log.error if log.error else "")
    sys.stderr.write("pupper firmware: CAN %s%s\n" % (can_line, logged))
    return 0
