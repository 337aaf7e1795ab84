"""What a firmware image is: its targets, its manifest, and the checks an image passes
before anything is flashed (``verify_image``: every file against the manifest;
``check_manifest_paths``: no write outside the image's slot)."""
import hashlib
import json
import os
import re

from host_sdk.errors import FlashError, PupperError
from host_sdk.image_loader import LOADER_NAME

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "pupper-firmware-image/1"

# MicroPython's native architecture numbers (sys.implementation._mpy bits 10.., .mpy header).
MPY_ARCHS = ("none", "x86", "x64", "armv6", "armv6m", "armv7m", "armv7em", "armv7emsp",
             "armv7emdp", "xtensa", "xtensawin", "rv32imc", "rv64imc")


class ImageError(PupperError):
    """An image directory or manifest is missing, malformed or does not match its files."""


class BuildError(ImageError):
    """The image could not be built (bad target, compiler missing or failing, bad sources)."""


class UnsafeManifestError(ImageError, FlashError):
    """A manifest field would make flashing write outside the image's slot (a loader path
    other than the target's one boot file, a file path that is absolute, climbs with ``..``
    or names something odd) or has the wrong type. Raised before anything is written;
    ``field`` and ``value`` name the offending entry."""

    def __init__(self, message, field=None, value=None):
        super().__init__(message)
        self.field = field
        self.value = value


class Target:
    """A board runtime an image is built for."""

    def __init__(self, name, code_format, march, implementation, platforms, keywords, doc,
                 loader_name=LOADER_NAME):
        self.name = name
        self.loader_name = loader_name      # the file the board runs at boot
        self.code_format = code_format      # "mpy" or "py"
        self.march = march                  # mpy-cross -march value, or None
        self.implementation = implementation  # sys.implementation.name on the board
        self.platforms = platforms          # accepted sys.platform values on the board
        self.keywords = keywords            # board-module name fragments belonging to it
        self.doc = doc


TARGETS = {
    "micropython-teensy4": Target(
        "micropython-teensy4", "mpy", "armv7emdp", "micropython", ("mimxrt",),
        ("teensy", "mimxrt"), "Teensy 4.0/4.1 running MicroPython (.mpy, Cortex-M7 with FPU)"),
    "circuitpython": Target(
        "circuitpython", "py", None, "circuitpython", (),
        ("circuitpython", "cpy", "canio"), "CircuitPython board (plain .py, copied to the drive)",
        loader_name="code.py"),
    "unix": Target(
        "unix", "mpy", "x64", "micropython", ("linux", "darwin"),
        ("unix", "posix", "linux"), "MicroPython unix port (x86-64): the virtual board"),
}

_PATH_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
IDENTIFIER = re.compile(r"[A-Za-z_]\w*")
DOTTED_NAME = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")

def sha256_file(path):
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(65536), b""):
            h.update(block)
    return h.hexdigest()


def get_target(name):
    """The Target called ``name``; BuildError naming the valid ones otherwise."""
    try:
        return TARGETS[name]
    except KeyError:
        raise BuildError("target %r is unknown; choose one of %s"
                         % (name, ", ".join(sorted(TARGETS)))) from None


def manifest_text(manifest):
    """The canonical JSON text of a manifest (sorted keys, stable across runs)."""
    return json.dumps(manifest, indent=1, sort_keys=True) + "\n"


def load_manifest(image_dir):
    """Read and sanity-check ``image_dir/manifest.json``; ImageError if absent or malformed."""
    path = os.path.join(image_dir, MANIFEST_NAME)
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise ImageError("%s is not a firmware image: no %s (build one with "
                         "`pupper firmware build`)" % (image_dir, MANIFEST_NAME)) from None
    except (OSError, ValueError) as e:
        raise ImageError("cannot read %s: %s" % (path, e)) from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ImageError("%s: format is %r, expected %r" % (
            path, manifest.get("format") if isinstance(manifest, dict) else None, MANIFEST_FORMAT))
    for key in ("target", "firmware_version", "schema_hash", "entry", "files", "loader"):
        if key not in manifest:
            raise ImageError("%s: field %r is missing" % (path, key))
    check_manifest_paths(manifest, path)
    return manifest


def slot_path_problem(rel):
    """Why ``rel`` may not name a file inside a slot directory, or None if it may.

    A slot file path is relative, '/'-separated, and each part is a plain name
    (letters, digits, ``_ . -``, not starting with a dot): no absolute path, no ``..``,
    no empty or ``.`` part, no backslash or drive letter, and not the manifest itself.
    """
    if not isinstance(rel, str):
        return "it is not a string"
    if not rel:
        return "it is empty"
    if rel.startswith("/") or "\\" in rel or ":" in rel:
        return "it is an absolute path (or has a backslash or drive letter)"
    for part in rel.split("/"):
        if part in ("", ".", ".."):
            return "it has a %r part (only plain names inside the slot)" % part
        if not _PATH_PART.fullmatch(part):
            return "its part %r is not a plain file name ([A-Za-z0-9_.-], no leading dot)" % part
    if rel == MANIFEST_NAME:
        return "the manifest is written by the flasher itself"
    return None


def check_manifest_paths(manifest, where="manifest"):
    """Refuse a manifest that could make flashing write anywhere but its slot.

    Flashing writes exactly two kinds of files: the manifest's ``files`` inside the chosen
    slot directory (``pupper/slot_a`` or ``pupper/slot_b``), and the loader at the one boot
    file name of the image's target (``main.py``, ``code.py`` on CircuitPython). So the
    target must be known, ``loader.path`` must be that name, every ``files`` key must pass
    ``slot_path_problem`` and carry a sha256 and a size, and the entry must be a module and
    function name. UnsafeManifestError names the field and value; nothing has been written.
    """
    def refuse(field, value, why):
        raise UnsafeManifestError("%s: manifest field %s = %r is refused: %s"
                                  % (where, field, value, why), field=field, value=value)

    target = manifest.get("target")
    if not isinstance(target, str) or target not in TARGETS:
        refuse("target", target, "not a known target (%s)" % ", ".join(sorted(TARGETS)))
    loader_name = TARGETS[target].loader_name
    loader = manifest.get("loader")
    if not isinstance(loader, dict):
        refuse("loader", loader, "not an object with path, sha256 and size")
    if loader.get("path") != loader_name:
        refuse("loader.path", loader.get("path"),
               "the loader of a %s image is always %r (the board's boot file); an image "
               "writes nothing else outside its slot" % (target, loader_name))
    if not isinstance(loader.get("sha256"), str) or not _SHA256_HEX.fullmatch(loader["sha256"]):
        refuse("loader.sha256", loader.get("sha256"), "not 64 lower-case hex digits")
    files = manifest.get("files")
    if not isinstance(files, dict):
        refuse("files", files, "not an object of slot path -> {sha256, size}")
    for rel in sorted(files, key=str):
        problem = slot_path_problem(rel)
        if problem:
            refuse("files[%r]" % (rel,), rel, problem + "; files go only inside the slot "
                   "directory (pupper/slot_a or pupper/slot_b)")
        entry = files[rel]
        if (not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str)
                or not _SHA256_HEX.fullmatch(entry["sha256"])):
            refuse("files[%r].sha256" % (rel,), entry.get("sha256") if isinstance(entry, dict)
                   else entry, "not 64 lower-case hex digits")
        size = entry.get("size")
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            refuse("files[%r].size" % (rel,), size, "not a byte count >= 0")
    entry = manifest.get("entry")
    if not isinstance(entry, dict):
        refuse("entry", entry, "not an object with module and function")
    if not isinstance(entry.get("module"), str) or not DOTTED_NAME.fullmatch(entry["module"]):
        refuse("entry.module", entry.get("module"), "not a dotted module name")
    if not isinstance(entry.get("function"), str) or not IDENTIFIER.fullmatch(entry["function"]):
        refuse("entry.function", entry.get("function"), "not a function name")


def verify_image(image_dir):
    """Check every file of an image against its manifest; return the manifest.

    ImageError names the first missing, extra or altered file.
    """
    manifest = load_manifest(image_dir)
    expected = dict(manifest["files"])
    expected[manifest["loader"]["path"]] = manifest["loader"]
    present = set()
    for dirpath, dirnames, filenames in os.walk(image_dir):
        dirnames.sort()
        for fn in filenames:
            rel = os.path.relpath(os.path.join(dirpath, fn), image_dir).replace(os.sep, "/")
            if rel != MANIFEST_NAME:
                present.add(rel)
    for rel in sorted(expected):
        if rel not in present:
            raise ImageError("image %s: file %s listed in the manifest is missing" % (image_dir, rel))
        got = sha256_file(os.path.join(image_dir, *rel.split("/")))
        if got != expected[rel]["sha256"]:
            raise ImageError("image %s: %s has sha256 %s, manifest says %s"
                             % (image_dir, rel, got, expected[rel]["sha256"]))
    extra = sorted(present - set(expected))
    if extra:
        raise ImageError("image %s: file %s is not in the manifest" % (image_dir, extra[0]))
    return manifest


def describe(manifest):
    """A few human-readable lines about an image."""
    lines = [
        "target            %s" % manifest["target"],
        "firmware version  %s" % manifest["firmware_version"],
        "git revision      %s%s" % (manifest.get("git_revision"),
                                    " (dirty)" if manifest.get("git_dirty") else ""),
        "protocol          %s, schema hash %s" % (manifest.get("protocol_version"),
                                                  manifest.get("schema_hash_hex")),
        "entry             %s:%s" % (manifest["entry"]["module"], manifest["entry"]["function"]),
        "files             %d (%d bytes)" % (len(manifest["files"]),
                                             sum(f["size"] for f in manifest["files"].values())),
    ]
    if manifest.get("mpy"):
        m = manifest["mpy"]
        lines.append("mpy               v%d, arch %s, %d native module(s)"
                     % (m["version"], m["arch"], len(m["native_modules"])))
    return lines

