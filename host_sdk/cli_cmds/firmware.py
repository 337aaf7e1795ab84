"""``pupper firmware``: build and inspect firmware images.

- ``pupper firmware build [--target T] [-o DIR]``: compile ``firmware_py`` and the portable
  protocol (.mpy, or .py for CircuitPython), write ``manifest.json`` and the loader.
- ``pupper firmware build --target micropython-teensy41-image|qemu-m7-image --micropython SRC``:
  build MicroPython itself with the firmware frozen in (``host_sdk.mpbuild``).
- ``pupper firmware show DIR``: check an image against its manifest (or a MicroPython image
  against its build-info.json) and summarise it.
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
