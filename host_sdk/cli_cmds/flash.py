"""``pupper flash``: put a firmware image on a board (A/B slots, verified on the board).

    pupper flash --port /dev/ttyACM0                       # build for the board found, flash
    pupper flash --port /dev/ttyACM0 --image build/firmware/micropython-teensy4
    pupper flash --drive /media/$USER/CIRCUITPY --target circuitpython
    pupper flash --port /dev/ttyACM0 --status | --rollback
"""
import sys

from host_sdk.image_manifest import TARGETS

NAME = "flash"
HELP = "upload a firmware image to a board (verified A/B slots; calibration kept)"


def add_arguments(parser):
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", metavar="P",
                       help="serial port of a MicroPython board (e.g. /dev/ttyACM0)")
    where.add_argument("--drive", metavar="PATH",
                       help="mounted CircuitPython drive (e.g. /media/$USER/CIRCUITPY)")
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--image", metavar="DIR", help="image built by `pupper firmware build`")
    what.add_argument("--target", choices=tuple(TARGETS),
                      help="build an image for this target first (default: the target that "
                           "fits the board)")
    what.add_argument("--status", action="store_true",
                      help="show the board's slots, pointer and config file; change nothing")
    what.add_argument("--rollback", action="store_true",
                      help="verify the other slot on the board and switch back to it")
    parser.add_argument("--force", action="store_true",
                        help="flash even if the image's schema hash differs from this host "
                             "package's (or its target's platform differs from the board's)")
    parser.add_argument("--entry", metavar="MODULE:FUNC",
                        help="entry function when building (default: firmware_py.main:run)")
    parser.add_argument("--reset", choices=("soft", "hard", "none"), default="soft",
                        help="how to restart the board afterwards (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help="seconds to wait for the board to answer (default: %(default)s)")
    parser.add_argument("--backup-dir", metavar="DIR",
                        help="where the board's pupper/config.bin is copied before flashing "
                             "(default: ~/.local/state/pupper/config-backups)")
    parser.add_argument("--no-backup", action="store_true",
                        help="do not copy the board's config file to the host first")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


def run(args):
    from host_sdk import flash
    from host_sdk.errors import PupperError
    try:
        if args.status or args.rollback:
            board = flash.open_board(port=args.port, drive=args.drive, timeout_s=args.timeout)
            try:
                if args.rollback:
                    slot = flash.rollback(board, reset=args.reset)
                    print("switched to %s" % slot)
                else:
                    _print_status(flash.board_status(board))
            finally:
                board.close()
            return 0
        progress = flash.Progress() if args.quiet else flash.ProgressBar(sys.stdout)
        backup = None if args.no_backup else (args.backup_dir or flash.default_backup_dir())
        result = flash.flash(port=args.port, drive=args.drive, image=args.image,
                             target=args.target, force=args.force, progress=progress,
                             reset=args.reset, timeout_s=args.timeout, backup_dir=backup,
                             entry=args.entry)
    except PupperError as e:
        print("error: %s" % e, file=sys.stderr)
        return 1
    if result.schema_warning:
        print("warning (forced): %s" % result.schema_warning, file=sys.stderr)
    print("flashed firmware %s (schema 0x%08x, %s) into %s: %d of %d files uploaded, "
          "%d bytes, %.1f s%s" % (
              result.firmware_version, result.schema_hash, result.target, result.slot,
              result.uploaded, result.files + 1, result.bytes_uploaded, result.seconds,
              "; previous slot %s kept for --rollback" % result.previous if result.previous else ""))
    if result.config_backup:
        print("config backup: %s" % result.config_backup)
    return 0


def _print_status(st):
    print("board    %s" % st["board"])
    print("active   %s" % (st["active"] or "none"))
    for slot, m in sorted(st["slots"].items()):
        if m is None:
            desc = "empty/incomplete"
        elif "error" in m:
            desc = m["error"]
        else:
            desc = "firmware %s, schema %s, protocol %s, git %s, target %s, %s" % (
                m["firmware_version"], m["schema_hash_hex"], m["protocol_version"],
                (m["git_revision"] or "?")[:12], m["target"],
                "BROKEN: %s" % m["problem"] if m.get("problem") else "verified")
        print("%-8s %s%s" % (slot, desc, "  <- boots" if slot == st["active"] else ""))
    print("config   %s" % ("%d bytes" % st["config"] if st["config"] is not None else "none"))
    if st["noboot"]:
        print("noboot   present: the loader stays in the REPL")
