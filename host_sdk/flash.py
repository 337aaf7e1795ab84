"""Flash a firmware image onto a board: A/B slots, on-board verification, atomic switch.

    from host_sdk import flash
    result = flash.flash(port="/dev/ttyACM0", image="build/firmware/micropython-teensy4")

Layout on the board (paths relative to the board's filesystem root, which is the working
directory of its REPL; for the unix port that is its cwd)::

    main.py                 the loader (from the image; replaced atomically, only if changed;
                            code.py on CircuitPython; a board's own file is kept as .orig)
    pupper/active           pointer file: "slot_a" or "slot_b"
    pupper/slot_a/...       one complete image: manifest.json + modules
    pupper/slot_b/...       the other one
    pupper/config.bin       calibration/configuration, owned by the firmware; never written here

Sequence: check the image and its schema hash against this host package; connect to the
raw REPL (no soft reset: ``resume`` semantics); back up ``pupper/config.bin`` to the host;
invalidate the *inactive* slot (its manifest goes first), upload the changed files with
per-file progress and the manifest last; hash every file ON THE BOARD (hashlib) and compare
with the manifest; install the loader if it differs; rewrite ``pupper/active`` through a
temp file and ``os.rename``; reset. Until the rename the previous slot stays the one that
boots, so an interrupted upload cannot leave the board unbootable.

Talks to the board through mpremote's ``SerialTransport`` (raw REPL, raw-paste mode).
CircuitPython boards expose a USB drive instead: ``flash(drive=...)`` applies the same A/B
sequence to the mounted filesystem. The two kinds of board are ``host_sdk.flash_boards``
(its names are importable from here too).
"""
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time

from host_sdk import firmware_image
from host_sdk.errors import FlashError
from host_sdk.flash_boards import (DEFAULT_TIMEOUT_S, UPLOAD_CHUNK,  # noqa: F401
                                   BoardInfo, BoardNotRespondingError, DriveBoard,
                                   NotMicroPythonError, PortBusyError, PortNotFoundError,
                                   SerialBoard, open_board)

ROOT = "pupper"
SLOTS = ("slot_a", "slot_b")
POINTER = ROOT + "/active"
POINTER_NEW = ROOT + "/active.new"
CONFIG_PATH = ROOT + "/config.bin"
NOBOOT = ROOT + "/noboot"


class SchemaMismatchError(FlashError):
    """The image's protocol schema differs from this host package's (use force to flash)."""


class IncompatibleImageError(FlashError):
    """The image cannot run on this board (target, .mpy version or architecture)."""


UnsafeManifestError = firmware_image.UnsafeManifestError


class VerifyError(FlashError):
    """A file on the board does not hash to the manifest's value; nothing was switched."""


# ---- progress ----

class Progress:
    """Receives flashing progress; this base class ignores it (subclass to display/hook)."""

    def stage(self, text):
        pass

    def file_start(self, index, total, path, size, upload):
        pass

    def file_progress(self, done, size):
        pass

    def file_done(self, index, total, path):
        pass


class ProgressBar(Progress):
    """A per-file text progress bar; on a non-terminal, one line per file."""

    def __init__(self, stream=None, width=24):
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._line = ""

    def _emit(self, text, final):
        if self.tty:
            self.stream.write("\r" + text.ljust(len(self._line)) + ("\n" if final else ""))
            self._line = "" if final else text
        elif final:
            self.stream.write(text + "\n")
        self.stream.flush()

    def stage(self, text):
        self._emit("== " + text, True)

    def file_start(self, index, total, path, size, upload):
        self._cur = (index, total, path, size, upload)
        self.file_progress(0, size)

    def file_progress(self, done, size):
        index, total, path, _, upload = self._cur
        frac = 1.0 if not upload or size == 0 else min(1.0, done / size)
        n = int(round(frac * self.width))
        self._text = "[%*d/%d] %s %3d%% %7d B  %s%s" % (
            len(str(total)), index, total, "#" * n + "-" * (self.width - n), frac * 100, size,
            path, "" if upload else "  (unchanged)")
        if self.tty:
            self._emit(self._text, False)

    def file_done(self, index, total, path):
        self._emit(self._text, True)


# ---- the flashing sequence ----

class FlashResult:
    """What a flash did: ``slot`` written, ``previous`` slot, counts, backup path, timings."""

    def __init__(self, **kw):
        self.__dict__.update(kw)

    def __repr__(self):
        return "FlashResult(%s)" % ", ".join("%s=%r" % kv for kv in sorted(self.__dict__.items()))


def read_pointer(board):
    """The slot name the loader boots first, or None (same rule as the loader)."""
    for p in (POINTER, POINTER_NEW):
        data = board.read(p)
        if data is not None:
            s = data.decode("utf-8", "replace").strip()
            if s in SLOTS:
                return s
    return None


def check_compatible(manifest, info, force=False):
    """Raise IncompatibleImageError if the image cannot run on the board described by info."""
    tgt = firmware_image.get_target(manifest["target"])
    if info.implementation != tgt.implementation and info.implementation != "unknown":
        raise IncompatibleImageError("image is for %s (%s) but the board runs %s"
                                     % (tgt.name, tgt.implementation, info.implementation))
    mpy = manifest.get("mpy")
    if manifest.get("code_format") == "mpy" and mpy:
        if info.mpy is None:
            raise IncompatibleImageError("board %s does not report a .mpy version; use a .py "
                                         "image" % info.describe())
        if info.mpy_version != mpy["version"]:
            raise IncompatibleImageError(
                "image holds .mpy v%d but the board loads .mpy v%d (%s); build with a matching "
                "mpy-cross or update MicroPython on the board"
                % (mpy["version"], info.mpy_version, info.describe()))
        if mpy["native_modules"] and (info.mpy_arch != mpy["arch"]
                                      or info.mpy_sub_version != mpy["sub_version"]):
            raise IncompatibleImageError(
                "image has native code for %s (mpy sub-version %s) but the board is %s "
                "(sub-version %s): %s would not import"
                % (mpy["arch"], mpy["sub_version"], info.mpy_arch, info.mpy_sub_version,
                   mpy["native_modules"][0]))
    if tgt.platforms and info.platform not in tgt.platforms and not force:
        raise IncompatibleImageError(
            "image is for target %s (sys.platform %s) but the board is %s; pass force to "
            "flash anyway" % (tgt.name, "/".join(tgt.platforms), info.describe()))


def check_schema(manifest, force=False):
    """Refuse an image whose schema hash differs from this host package's, unless forced."""
    from protocol import schema
    host = schema.schema_hash()
    if manifest["schema_hash"] != host:
        msg = ("image schema hash 0x%08x (protocol %s) differs from the installed host "
               "package's 0x%08x (protocol %d.%d): the SDK could not talk to this firmware"
               % (manifest["schema_hash"], manifest.get("protocol_version"), host,
                  schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR))
        if not force:
            raise SchemaMismatchError(msg + "; rebuild the image from this checkout or pass --force")
        return msg
    return None


def _image_files(image_dir, manifest):
    with open(os.path.join(image_dir, firmware_image.MANIFEST_NAME), "rb") as f:
        manifest_bytes = f.read()
    files = {}
    for rel in sorted(manifest["files"]):
        files[rel] = manifest["files"][rel]["sha256"]
    return files, manifest_bytes


def _dirs_of(paths):
    dirs = set()
    for p in paths:
        parts = p.split("/")[:-1]
        for i in range(1, len(parts) + 1):
            dirs.add("/".join(parts[:i]))
    return sorted(dirs, key=lambda d: (d.count("/"), d))


BACKUP_DIR_MODE = 0o700
BACKUP_FILE_MODE = 0o600


def private_backup_dir(backup_dir):
    """Create ``backup_dir`` (mode 0700) or tighten an existing one to 0700.

    A calibration backup is the robot's zero offsets and limits: only its owner may read it,
    whatever the umask. An existing directory that is not ours, or a shared sticky one
    (like /tmp, whose mode must not change), is refused with FlashError instead.
    """
    os.makedirs(backup_dir, mode=BACKUP_DIR_MODE, exist_ok=True)
    st = os.stat(backup_dir)
    if st.st_mode & 0o077 and st.st_mode & 0o1000:
        raise FlashError("backup directory %s is a shared directory (mode %04o): choose a "
                         "private one with --backup-dir" % (backup_dir, st.st_mode & 0o7777))
    if st.st_mode & 0o777 != BACKUP_DIR_MODE:
        if hasattr(os, "getuid") and st.st_uid != os.getuid():
            raise FlashError("backup directory %s (mode %04o) belongs to another user: "
                             "choose your own with --backup-dir"
                             % (backup_dir, st.st_mode & 0o7777))
        os.chmod(backup_dir, BACKUP_DIR_MODE)
    for name in os.listdir(backup_dir):  # backups written before the modes were enforced
        p = os.path.join(backup_dir, name)
        if name.startswith("config-") and os.path.isfile(p) and not os.path.islink(p):
            if os.stat(p).st_mode & 0o777 != BACKUP_FILE_MODE:
                os.chmod(p, BACKUP_FILE_MODE)


def backup_config(board, backup_dir):
    """Copy the board's config file to ``backup_dir`` (content-addressed); path or None.

    The directory is made 0700 and the file 0600 (see ``private_backup_dir``); the file is
    written under a temporary name and renamed, so a backup is complete or absent.
    """
    data = board.read(CONFIG_PATH)
    if data is None:
        return None
    private_backup_dir(backup_dir)
    path = os.path.join(backup_dir, "config-%s.bin" % hashlib.sha256(data).hexdigest()[:16])
    if not os.path.exists(path):
        tmp = path + ".tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0),
                     BACKUP_FILE_MODE)
        try:
            os.fchmod(fd, BACKUP_FILE_MODE)  # the umask may have taken bits off (or left some)
            with os.fdopen(fd, "wb") as f:
                fd = None
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        finally:
            if fd is not None:
                os.close(fd)
        os.replace(tmp, path)
    return path


def default_backup_dir():
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return os.path.join(base, "pupper", "config-backups")


def flash_image(board, image_dir, force=False, progress=None, reset="soft", backup_dir=None):
    """Flash ``image_dir`` onto a connected ``board`` (SerialBoard or DriveBoard).

    Returns a FlashResult. Raises a FlashError subclass (or ImageError for a bad image);
    on any error before the pointer switch the board keeps booting its previous slot.
    """
    progress = progress or Progress()
    t0 = time.monotonic()
    manifest = firmware_image.verify_image(image_dir)
    warning = check_schema(manifest, force)
    check_compatible(manifest, board.info, force)
    files, manifest_bytes = _image_files(image_dir, manifest)

    backup = None
    if backup_dir:
        progress.stage("backing up %s" % CONFIG_PATH)
        backup = backup_config(board, backup_dir)
    config_before = board.hash_file(CONFIG_PATH)

    slot, booting = _choose_slot(board, progress)
    slot_dir = ROOT + "/" + slot
    keep = _prepare_slot(board, slot_dir, files)
    uploaded, nbytes = _upload(board, image_dir, slot_dir, files, manifest_bytes, keep,
                               progress)
    _verify_upload(board, slot_dir, files, manifest_bytes, booting, progress)
    loader_changed = _install_loader(board, image_dir, manifest["loader"], progress)

    progress.stage("switching %s -> %s" % (POINTER, slot))
    _switch_pointer(board, slot)

    config_after = board.hash_file(CONFIG_PATH)
    if config_after != config_before:  # cannot happen through this code; a guard all the same
        raise FlashError("%s changed during flashing (%r -> %r)" % (CONFIG_PATH, config_before,
                                                                   config_after))
    if reset != "none":
        progress.stage("resetting the board (%s)" % reset)
    board.reset(reset)
    return FlashResult(slot=slot, previous=booting, files=len(files), uploaded=uploaded,
                       unchanged=len(files) + 1 - uploaded, bytes_uploaded=nbytes,
                       loader_changed=loader_changed, config_backup=backup,
                       schema_warning=warning, firmware_version=manifest["firmware_version"],
                       schema_hash=manifest["schema_hash"], target=manifest["target"],
                       seconds=time.monotonic() - t0)


def _other_slot(slot):
    return SLOTS[1] if slot == SLOTS[0] else SLOTS[0]


def _choose_slot(board, progress):
    """(slot to write, slot that boots meanwhile or None): the inactive slot, unless the
    pointer names a broken slot; the loader then boots the other one, so that one is kept
    and the broken slot is written over."""
    active = read_pointer(board)
    slot = _other_slot(active)
    booting = active
    if active is not None:
        _, problem = verify_slot(board, active)
        if problem:
            progress.stage("active slot is broken (%s); keeping %s" % (problem, slot))
            slot, booting = active, (slot if verify_slot(board, slot)[1] is None else None)
    progress.stage("writing %s/%s (active: %s)" % (ROOT, slot, active or "none"))
    return slot, booting


def _prepare_slot(board, slot_dir, files):
    """Invalidate the slot (its manifest goes first: without it the loader never boots the
    slot), remove what the image does not have, create its directories. Returns the set of
    files already on the board with the right hash (not uploaded again)."""
    board.makedirs([ROOT])
    existing = board.walk(slot_dir, hashes=True)
    board.remove([slot_dir + "/" + firmware_image.MANIFEST_NAME])
    keep = {r for r, (s, h) in existing.items() if s >= 0 and files.get(r) == h}
    stale = [slot_dir + "/" + r for r, (s, h) in sorted(existing.items())
             if s >= 0 and r not in keep and r != firmware_image.MANIFEST_NAME]
    wanted_dirs = set(_dirs_of(files))
    stale_dirs = [slot_dir + "/" + r[:-1] for r, (s, h) in
                  sorted(existing.items(), key=lambda kv: -kv[0].count("/"))
                  if s < 0 and r[:-1] not in wanted_dirs]
    board.remove(stale, stale_dirs)
    board.makedirs([slot_dir] + [slot_dir + "/" + d for d in sorted(wanted_dirs,
                                                                     key=lambda d: d.count("/"))])
    return keep


def _upload(board, image_dir, slot_dir, files, manifest_bytes, keep, progress):
    """Write every file not in ``keep``, the manifest last; (files uploaded, bytes)."""
    order = list(files) + [firmware_image.MANIFEST_NAME]
    total = len(order)
    uploaded = 0
    nbytes = 0
    for i, rel in enumerate(order, 1):
        if rel == firmware_image.MANIFEST_NAME:
            data = manifest_bytes
        else:
            with open(os.path.join(image_dir, *rel.split("/")), "rb") as f:
                data = f.read()
        upload = rel not in keep
        progress.file_start(i, total, rel, len(data), upload)
        if upload:
            board.write(slot_dir + "/" + rel, data, progress.file_progress)
            uploaded += 1
            nbytes += len(data)
        progress.file_done(i, total, rel)
    return uploaded, nbytes


def _verify_upload(board, slot_dir, files, manifest_bytes, booting, progress):
    """Hash every file of the slot on the board; VerifyError for a missing, altered or
    extra file (the pointer has not moved, so ``booting`` still boots)."""
    expected = dict(files)
    expected[firmware_image.MANIFEST_NAME] = hashlib.sha256(manifest_bytes).hexdigest()
    progress.stage("verifying %d files on the board" % len(expected))
    on_board = board.walk(slot_dir, hashes=True)
    for rel in list(files) + [firmware_image.MANIFEST_NAME]:
        got = on_board.get(rel)
        if got is None:
            raise VerifyError("%s/%s is missing on the board after upload; %s still boots"
                              % (slot_dir, rel, booting or "the previous firmware"))
        if got[1] != expected[rel]:
            raise VerifyError("%s/%s on the board has sha256 %s, expected %s; not switching "
                              "(%s still boots)" % (slot_dir, rel, got[1], expected[rel],
                                                    booting or "the previous firmware"))
    extra = sorted(r for r, (s, h) in on_board.items() if s >= 0 and r not in expected)
    if extra:
        raise VerifyError("unexpected file %s/%s in the slot after upload" % (slot_dir, extra[0]))


def _install_loader(board, image_dir, loader, progress):
    """Install the image's loader (boot file) through a verified temporary file, if the
    board's differs; a board's own boot file is kept as ``.orig``. True if it changed."""
    current = board.hash_file(loader["path"])
    if current == loader["sha256"]:
        return False
    progress.stage("installing the loader %s" % loader["path"])
    if loader["path"] == "code.py" and board.read("code.txt") is not None:
        raise FlashError("code.txt on the board would run instead of the loader code.py; "
                         "remove or rename it")
    if current is not None:
        old = board.read(loader["path"])
        if (not old.startswith(firmware_image.LOADER_MARKER.encode())
                and board.read(loader["path"] + ".orig") is None):
            progress.stage("keeping the board's own %s as %s.orig"
                           % (loader["path"], loader["path"]))
            board.write(loader["path"] + ".orig", old)
    with open(os.path.join(image_dir, loader["path"]), "rb") as f:
        data = f.read()
    tmp = loader["path"] + ".new"
    board.write(tmp, data)
    got = board.hash_file(tmp)
    if got != loader["sha256"]:
        raise VerifyError("loader %s on the board has sha256 %s, expected %s"
                          % (tmp, got, loader["sha256"]))
    board.replace(tmp, loader["path"])
    return True


def _switch_pointer(board, slot):
    """Point the loader at ``slot``: write a temporary pointer, read it back, rename it
    over the pointer, and check what the loader will read."""
    board.write(POINTER_NEW, (slot + "\n").encode())
    if board.read(POINTER_NEW) != (slot + "\n").encode():
        raise VerifyError("pointer %s did not read back as %r" % (POINTER_NEW, slot))
    board.replace(POINTER_NEW, POINTER)
    if read_pointer(board) != slot:
        raise VerifyError("pointer %s does not name %s after the switch" % (POINTER, slot))


def verify_slot(board, slot):
    """Check a slot on the board against its own manifest: (manifest or None, problem or None).

    The problem is a short text (no manifest, unreadable manifest, a missing/altered/extra
    file); None means every file hashes (on the board) to its manifest's value.
    """
    slot_dir = ROOT + "/" + slot
    text = board.read(slot_dir + "/" + firmware_image.MANIFEST_NAME)
    if text is None:
        return None, "%s holds no complete image (no manifest)" % slot_dir
    try:
        manifest = json.loads(text)
        files = manifest["files"]
    except (ValueError, KeyError, TypeError):
        return None, "%s/%s is unreadable" % (slot_dir, firmware_image.MANIFEST_NAME)
    on_board = board.walk(slot_dir, hashes=True)
    for rel, entry in sorted(files.items()):
        got = on_board.get(rel)
        if got is None:
            return manifest, "%s/%s is missing" % (slot_dir, rel)
        if got[1] != entry.get("sha256"):
            return manifest, "%s/%s is altered (sha256 %s)" % (slot_dir, rel, got[1])
    extra = sorted(r for r, (size, _) in on_board.items()
                   if size >= 0 and r not in files and r != firmware_image.MANIFEST_NAME)
    if extra:
        return manifest, "%s/%s is not in its manifest" % (slot_dir, extra[0])
    return manifest, None


def board_status(board, verify=True):
    """The board's flashing state: pointer, config file size, and per slot None (empty) or
    its manifest summary with ``problem`` (None when, with ``verify``, every file checks out
    on the board; not checked without ``verify``)."""
    status = {"board": board.info.describe(), "active": read_pointer(board), "slots": {},
              "config": None, "noboot": board.read(NOBOOT) is not None}
    listing = board.walk(ROOT, hashes=False)
    if "config.bin" in listing:
        status["config"] = listing["config.bin"][0]
    for slot in SLOTS:
        if verify:
            m, problem = verify_slot(board, slot)
        else:
            text = board.read(ROOT + "/" + slot + "/" + firmware_image.MANIFEST_NAME)
            m, problem = None, None
            if text is not None:
                try:
                    m = json.loads(text)
                except ValueError:
                    problem = "unreadable manifest"
        if m is None:
            empty = problem is None or "no manifest" in problem
            status["slots"][slot] = None if empty else {"error": problem}
            continue
        info = {k: m.get(k) for k in ("firmware_version", "schema_hash_hex", "git_revision",
                                      "target", "protocol_version")}
        info["problem"] = problem
        status["slots"][slot] = info
    return status


def rollback(board, reset="soft"):
    """Switch the pointer to the other slot after verifying it on the board; its slot name."""
    other = _other_slot(read_pointer(board))
    _, problem = verify_slot(board, other)
    if problem:
        raise VerifyError("cannot roll back: %s" % problem)
    _switch_pointer(board, other)
    board.reset(reset)
    return other


def target_for_board(info):
    """The image target that fits a connected board."""
    if info.implementation == "circuitpython":
        return "circuitpython"
    for name, tgt in firmware_image.TARGETS.items():
        if info.implementation == tgt.implementation and info.platform in tgt.platforms:
            return name
    raise IncompatibleImageError("no image target for %s; pass --target or --image"
                                 % info.describe())


def flash(port=None, image=None, target=None, drive=None, force=False, progress=None,
          reset="soft", timeout_s=DEFAULT_TIMEOUT_S, backup_dir=None, entry=None):
    """Connect, (build if no image is given,) flash and reset. Returns a FlashResult.

    With neither ``image`` nor ``target`` the target is chosen from what the board reports
    and the image is built from the installed sources into a temporary directory.
    """
    if image is not None and target is not None:
        raise FlashError("give an image or a target to build, not both")
    if image is not None:  # fail before touching the port
        check_schema(firmware_image.verify_image(image), force)
    board = open_board(port=port, drive=drive, timeout_s=timeout_s)
    tmp = None
    try:
        if image is None:
            target = target or target_for_board(board.info)
            tmp = tempfile.mkdtemp(prefix="pupper-image-")
            if progress:
                progress.stage("building the %s image" % target)
            firmware_image.build_image(os.path.join(tmp, "image"), target,
                                       entry=entry or firmware_image.DEFAULT_ENTRY)
            image = os.path.join(tmp, "image")
        return flash_image(board, image, force=force, progress=progress, reset=reset,
                           backup_dir=backup_dir)
    finally:
        board.close()
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
