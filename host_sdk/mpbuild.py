"""Build MicroPython itself with the firmware frozen in: the Teensy 4.1 image and the qemu board.

    pupper firmware build --target micropython-teensy41-image --micropython SRC [-o DIR]
    pupper firmware build --target qemu-m7-image --micropython SRC [-o DIR]

``SRC`` is a MicroPython source tree or a tarball like ``../shared/micropython/
micropython-src.tar.gz``. Its commit must be ``PINNED_MICROPYTHON_COMMIT`` (the one place
that names it) unless ``allow_commit`` names the other commit explicitly. The build:

1. collects the firmware with the same per-target selection as the ``.mpy`` slot images
   (``firmware_image.collect_sources`` for ``micropython-teensy4``: no CPython-only modules,
   no other boards' modules) and stages it, with the frozen boot ``main.py`` (Teensy) or the
   benchmark driver and the portable tests (qemu), into a FROZEN_MANIFEST, and stages the
   C user module ``firmware_native/`` (``pupper_kernels``, the tick's float kernels) as
   ``USER_C_MODULES`` for both boards;
2. builds ``mpy-cross`` and the port out of tree (``BUILD=`` outside the source, so the
   source is only read), with ``SOURCE_DATE_EPOCH`` and the version strings fixed and every
   build path mapped away (``-ffile-prefix-map``), so the same inputs give the same bytes;
3. writes ``firmware.hex`` (Teensy), ``firmware.bin``, ``firmware.elf``, ``SHA256SUMS`` and
   ``build-info.json`` (MicroPython commit, make options, firmware version, schema hash,
   git revision of this repository, the frozen modules, the C module files and a key over
   all inputs).

``ensure_image`` reuses a previous output whose input key matches (the tests and the qemu
benchmark call it). ``QemuBoard`` runs the qemu image under ``qemu-system-arm`` and drives
its REPL (raw REPL on the emulated UART).
"""
import hashlib
import json
import os
import re
import shutil
import subprocess
import tarfile
import tempfile
import time

from host_sdk import firmware_image
from host_sdk.errors import PupperError

PINNED_MICROPYTHON_COMMIT = "6bde1b58a722ebf0aec33042029286ae11f4e18f"
"""The MicroPython commit these images are built and measured from (v1.29.0-preview-716,
after the mimxrt ``machine.CAN`` driver landed)."""

BUILD_INFO_NAME = "build-info.json"
SUMS_NAME = "SHA256SUMS"
BUILD_INFO_FORMAT = "pupper-micropython-image/1"
BUILDER_VERSION = 2            # bump when the build recipe changes (part of the input key)
QEMU_HEAP_BYTES = 768 * 1024   # the Teensy 4.1's GC heap
DEFAULT_BUNDLE_ENV = "PUPPER_MICROPYTHON_SRC"
DEFAULT_BUNDLE = os.path.join("..", "shared", "micropython", "micropython-src.tar.gz")
QEMU_MACHINE = "mps2-an500"


class MicroPythonBuildError(firmware_image.BuildError):
    """The MicroPython image could not be built (source, commit, toolchain or make failed)."""


class NativeTarget:
    """A MicroPython port + board that the firmware is frozen into."""

    def __init__(self, name, port, board, make_vars, outputs, frozen_main, with_tests, doc,
                 cflags=""):
        self.name = name
        self.cflags = cflags                # added to CFLAGS_EXTRA (shell-quoted)
        self.port = port
        self.board = board
        self.make_vars = make_vars          # ordered (name, value) pairs passed to make
        self.outputs = outputs              # files copied from the port's build directory
        self.frozen_main = frozen_main      # freeze FROZEN_MAIN_SOURCE as main.py
        self.with_tests = with_tests        # freeze the benchmark driver and portable tests
        self.doc = doc


NATIVE_TARGETS = {
    "micropython-teensy41-image": NativeTarget(
        "micropython-teensy41-image", "mimxrt", "TEENSY41",
        (("MICROPY_PY_SSL", "0"), ("MICROPY_SSL_MBEDTLS", "0")),
        ("firmware.hex", "firmware.bin", "firmware.elf"), True, False,
        "MicroPython for the Teensy 4.1 (ports/mimxrt, machine.CAN) with the firmware frozen "
        "in; boots into it"),
    "qemu-m7-image": NativeTarget(
        "qemu-m7-image", "qemu", "MPS2_AN500",
        (("MICROPY_HEAP_SIZE", str(QEMU_HEAP_BYTES)), ("MICROPY_VFS_LFS2", "1")),
        ("firmware.elf", "firmware.bin"), False, True,
        "MicroPython for qemu-system-arm -machine mps2-an500 (Cortex-M7, double FPU, 768 KiB "
        "heap) with the firmware, the benchmark driver and the portable tests frozen in",
        # littlefs (the tests' RAM filesystem) stamps files with mp_hal_time_ns(), which the
        # qemu port lacks: files get mtime 0 there
        cflags="'-Dmp_hal_time_ns()=0ULL'"),
}

# The firmware selection of the frozen images: the Teensy's slot-image selection.
SLOT_TARGET = "micropython-teensy4"

FROZEN_MAIN_MARKER = "# Pupper frozen boot"

# Frozen as main.py. MicroPython runs a frozen main.py in place of the filesystem's one
# (pyexec_file_if_exists looks for frozen modules first), so this one hands over to the
# filesystem's main.py (the A/B slot loader of `pupper flash`): flashed slots keep winning.
FROZEN_MAIN_SOURCE = FROZEN_MAIN_MARKER + r''' (frozen into the MicroPython image as main.py).
# 1. pupper/noboot on the filesystem: stay in the REPL.
# 2. a main.py on the filesystem (the slot loader `pupper flash` installs, or your own):
#    run it; flashed slots come before the frozen copy (the loader puts the slot first on
#    sys.path). If the Pupper loader finds no bootable slot, fall through to 3.
# 3. start the frozen firmware: firmware_py.main.run().
# Ctrl-C on the USB serial port stops the firmware and leaves the REPL (`pupper flash`).
import os


def _exists(path):
    try:
        os.stat(path)
        return True
    except OSError:
        return False


def _boot():
    if _exists("pupper/noboot"):
        print("pupper: pupper/noboot present, staying in the REPL")
        return
    if _exists("main.py"):
        with open("main.py") as f:
            code = f.read()
        exec(code, {"__name__": "__main__"})
        if not code.startswith(%(loader_marker)r):
            return
        code = None
        print("pupper: starting the frozen firmware instead")
    else:
        print("pupper: no main.py on the filesystem, starting the frozen firmware")
    import firmware_py.main
    firmware_py.main.run()


_boot()
'''.replace("%(loader_marker)r", repr(firmware_image.LOADER_MARKER))


def get_native_target(name):
    try:
        return NATIVE_TARGETS[name]
    except KeyError:
        raise MicroPythonBuildError("target %r is unknown; choose one of %s"
                                    % (name, ", ".join(sorted(NATIVE_TARGETS)))) from None


def default_cache_dir():
    """``$XDG_CACHE_HOME/pupper/mpbuild`` (default ``~/.cache/pupper/mpbuild``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "pupper", "mpbuild")


def default_bundle(repo=None):
    """The MicroPython source bundle: $PUPPER_MICROPYTHON_SRC, else ../shared/... beside the
    repository."""
    env = os.environ.get(DEFAULT_BUNDLE_ENV)
    if env:
        return env
    return os.path.normpath(os.path.join(repo or firmware_image.repo_root(), DEFAULT_BUNDLE))


def _sha256_bytes(data):
    return hashlib.sha256(data).hexdigest()


# ---- the MicroPython source ----

def _parse_bundle_info(text):
    """Commit and version fields of a bundle's BUNDLE_INFO.txt / bundle.env texts."""
    m = re.search(r"^micropython\s+([0-9a-f]{7,40})\b", text, re.M)
    return m.group(1) if m else None


def _parse_env(text):
    out = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#") and "=" in line:
            k, v = line.split("=", 1)
            out[k.strip()] = v.strip()
    return out


class Source:
    """A MicroPython source tree ready to build: its top directory, commit, version env."""

    def __init__(self, top, commit, env, identity, origin):
        self.top = top            # directory with py/, ports/, mpy-cross/
        self.commit = commit      # full or abbreviated hex, or None
        self.env = env            # MICROPY_GIT_TAG, MICROPY_GIT_HASH, SOURCE_DATE_EPOCH
        self.identity = identity  # a hash naming the exact source content (cache key)
        self.origin = origin      # "tarball sha256 ..." / "tree ..."


def _tarball_top(tar):
    tops = set()
    for member in tar.getmembers():
        name = member.name.lstrip("./")
        if name:
            tops.add(name.split("/")[0])
    if len(tops) != 1:
        raise MicroPythonBuildError("the tarball must hold one top directory, it holds %s"
                                    % sorted(tops)[:5])
    return tops.pop()


def _extract_tarball(path, cache_dir):
    """Extract a source tarball once into the cache (keyed by its sha256); its top dir."""
    digest = firmware_image.sha256_file(path)
    dest = os.path.join(cache_dir, "src", digest[:16])
    with tarfile.open(path) as tar:
        top = _tarball_top(tar)
        if os.path.isdir(os.path.join(dest, top, "py")):
            return os.path.join(dest, top), digest
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        staging = tempfile.mkdtemp(prefix=".extract-", dir=os.path.dirname(dest))
        try:
            tar.extractall(staging, filter="data")
            try:
                os.rename(staging, dest)
            except OSError:          # another process extracted it meanwhile
                shutil.rmtree(staging, ignore_errors=True)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return os.path.join(dest, top), digest


def _git(top, *args):
    try:
        p = subprocess.run(["git", "-C", top] + list(args), capture_output=True, text=True,
                           timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() if p.returncode == 0 else None


def _tree_identity(top):
    """A hash over (path, size, mtime) of every file of a source tree (no build dirs)."""
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(top):
        dirnames[:] = sorted(d for d in dirnames
                             if not d.startswith(("build", ".git")) and d != "__pycache__")
        for fn in sorted(filenames):
            p = os.path.join(dirpath, fn)
            try:
                st = os.stat(p)
            except OSError:
                continue
            h.update(("%s\0%d\0%d\n" % (os.path.relpath(p, top), st.st_size,
                                        st.st_mtime_ns)).encode())
    return h.hexdigest()


def open_source(src, cache_dir=None):
    """A ``Source`` for a tree or a tarball; MicroPythonBuildError if it is neither."""
    if not src:
        raise MicroPythonBuildError("no MicroPython source: pass --micropython SRC (a source "
                                    "tree or a tarball such as %s)" % DEFAULT_BUNDLE)
    src = os.path.abspath(src)
    cache_dir = cache_dir or default_cache_dir()
    if os.path.isfile(src):
        if not tarfile.is_tarfile(src):
            raise MicroPythonBuildError("MicroPython source %s is a file but not a tarball" % src)
        top, digest = _extract_tarball(src, cache_dir)
        identity = "tarball:" + digest
        origin = "tarball sha256 %s" % digest
    elif os.path.isdir(src):
        top = src
        identity = None
        origin = "tree"
    else:
        raise MicroPythonBuildError("MicroPython source %s does not exist (the bundle is "
                                    "../shared/micropython/micropython-src.tar.gz beside the "
                                    "repository; $%s names another)" % (src, DEFAULT_BUNDLE_ENV))
    for need in ("py/mpconfig.h", "mpy-cross/Makefile", "tools/makemanifest.py"):
        if not os.path.isfile(os.path.join(top, need)):
            raise MicroPythonBuildError("%s is not a MicroPython source tree (no %s)"
                                        % (top, need))
    env = {}
    commit = None
    info_path = os.path.join(top, "BUNDLE_INFO.txt")
    if os.path.isfile(info_path):
        with open(info_path, encoding="utf-8") as f:
            commit = _parse_bundle_info(f.read())
        env_path = os.path.join(top, "bundle.env")
        if os.path.isfile(env_path):
            with open(env_path, encoding="utf-8") as f:
                env = _parse_env(f.read())
    elif os.path.isdir(os.path.join(top, ".git")) or os.path.isfile(os.path.join(top, ".git")):
        commit = _git(top, "rev-parse", "HEAD")
        epoch = _git(top, "log", "-1", "--format=%ct")
        if epoch:
            env["SOURCE_DATE_EPOCH"] = epoch
    if identity is None:
        identity = "tree:%s:%s" % (commit, _tree_identity(top))
    keep = {k: v for k, v in env.items()
            if k in ("MICROPY_GIT_TAG", "MICROPY_GIT_HASH", "SOURCE_DATE_EPOCH")}
    return Source(top, commit, keep, identity, origin)


def check_commit(source, allow_commit=None):
    """Refuse a source that is not at the pinned commit, unless ``allow_commit`` names its
    commit (a prefix of at least 7 hex digits)."""
    commit = source.commit
    pinned = PINNED_MICROPYTHON_COMMIT
    if commit and (pinned.startswith(commit.lower()) if len(commit) >= 7 else False):
        return
    if allow_commit:
        allow = allow_commit.lower()
        if commit and len(allow) >= 7 and (commit.lower().startswith(allow)
                                           or allow.startswith(commit.lower())):
            return
        raise MicroPythonBuildError(
            "--allow-micropython-commit %s does not match the source's commit %s"
            % (allow_commit, commit or "(unknown: no git checkout and no BUNDLE_INFO.txt)"))
    raise MicroPythonBuildError(
        "MicroPython source %s is at commit %s, but the images are pinned to %s "
        "(host_sdk.mpbuild.PINNED_MICROPYTHON_COMMIT); use that commit (e.g. the bundle %s) or "
        "pass --allow-micropython-commit %s to build this one anyway"
        % (source.top, commit or "(unknown: no git checkout and no BUNDLE_INFO.txt)", pinned,
           DEFAULT_BUNDLE, commit or "HASH"))


# ---- what gets frozen ----

def frozen_files(target, source_root=None):
    """Sorted (path in the image, absolute source path, text or None) of every frozen file.

    The firmware selection is the one of the Teensy slot images
    (``firmware_image.collect_sources``); the Teensy adds the frozen boot ``main.py``, the
    qemu board the benchmark driver, ``tests/mp_run.py`` and ``tests/portable/*.py`` (as
    top-level modules, which is how ``mp_run`` imports them).
    """
    tgt = get_native_target(target)
    root = os.path.abspath(source_root or firmware_image.repo_root())
    out = [(rel, path, None) for rel, path in
           firmware_image.collect_sources(root, firmware_image.get_target(SLOT_TARGET))]
    if tgt.frozen_main:
        out.append(("main.py", None, FROZEN_MAIN_SOURCE))
    if tgt.with_tests:
        bench = os.path.join(root, "benchmarks", "_mp_firmware_bench.py")
        runner = os.path.join(root, "tests", "mp_run.py")
        for path in (bench, runner):
            if not os.path.isfile(path):
                raise MicroPythonBuildError("%s is missing" % path)
            out.append((os.path.basename(path), path, None))
        portable = os.path.join(root, "tests", "portable")
        for fn in sorted(os.listdir(portable)):
            if fn.endswith(".py"):
                out.append((fn, os.path.join(portable, fn), None))
    names = [r for r, _, _ in out]
    if len(set(names)) != len(names):
        raise MicroPythonBuildError("two frozen files share the path %s"
                                    % sorted(n for n in names if names.count(n) > 1)[0])
    return sorted(out)


def _stage_frozen(files, stage):
    """Copy the frozen files into ``stage``; a list of (path, sha256)."""
    listed = []
    for rel, path, text in files:
        dest = os.path.join(stage, *rel.split("/"))
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        if text is None:
            with open(path, "rb") as f:
                data = f.read()
        else:
            data = text.encode("utf-8")
        with open(dest, "wb") as f:
            f.write(data)
        listed.append((rel, _sha256_bytes(data)))
    return listed


# The C user module directory (``pupper_kernels``, the tick's float kernels) compiled into
# every image, relative to the repository; make gets the staged copy as USER_C_MODULES.
NATIVE_MODULES_DIR = "firmware_native"


def native_files(source_root=None):
    """Sorted (path relative to the repository, absolute path) of the C user module files
    (``firmware_native/``: sources, micropython.mk and micropython.cmake)."""
    root = os.path.abspath(source_root or firmware_image.repo_root())
    top = os.path.join(root, NATIVE_MODULES_DIR)
    if not os.path.isfile(os.path.join(top, "pupper_kernels", "micropython.mk")):
        raise MicroPythonBuildError("%s/pupper_kernels/micropython.mk is missing" % top)
    out = []
    for dirpath, dirnames, filenames in os.walk(top):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith((".", "__")))
        for fn in filenames:
            if fn.endswith((".c", ".h", ".mk", ".cmake")):
                path = os.path.join(dirpath, fn)
                out.append((os.path.relpath(path, root).replace(os.sep, "/"), path))
    return sorted(out)


def _stage_native(files, work):
    """Copy the C user module into ``work``; (its staged directory, [(path, sha256)])."""
    listed = []
    for rel, path in files:
        dest = os.path.join(work, *rel.split("/"))
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        with open(path, "rb") as f:
            data = f.read()
        with open(dest, "wb") as f:
            f.write(data)
        listed.append((rel, _sha256_bytes(data)))
    return os.path.join(work, NATIVE_MODULES_DIR), listed


def manifest_text(target, stage, files):
    """The FROZEN_MANIFEST: the board's own manifest (Teensy: _boot.py mounting the
    filesystem, asyncio, ...) plus the staged files."""
    tgt = get_native_target(target)
    lines = ["# generated by host_sdk.mpbuild for %s" % tgt.name]
    if tgt.port == "mimxrt":
        lines.append('include("$(BOARD_DIR)/manifest.py")')
    names = [rel for rel, _, _ in files]
    lines.append("freeze(%r, (%s,))" % (stage, ", ".join(repr(n) for n in names)))
    return "\n".join(lines) + "\n"


# ---- building ----

def toolchain_version():
    """First line of ``arm-none-eabi-gcc --version``; MicroPythonBuildError if missing."""
    gcc = shutil.which("arm-none-eabi-gcc")
    if gcc is None or shutil.which("make") is None:
        raise MicroPythonBuildError(
            "the ARM toolchain is missing (arm-none-eabi-gcc%s not on PATH): apt-get install "
            "gcc-arm-none-eabi libnewlib-arm-none-eabi make"
            % ("" if shutil.which("make") else ", make"))
    p = subprocess.run([gcc, "--version"], capture_output=True, text=True, timeout=30)
    return p.stdout.splitlines()[0].strip() if p.stdout else "arm-none-eabi-gcc"


def _jobs():
    return str(max(1, os.cpu_count() or 1))


def _make_env(source):
    env = dict(os.environ)
    for k in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "CFLAGS", "LDFLAGS"):
        env.pop(k, None)
    env.update(source.env)
    env.setdefault("SOURCE_DATE_EPOCH", "0")
    env["LC_ALL"] = "C"
    env["TZ"] = "UTC"
    env["PYTHONHASHSEED"] = "0"
    return env


def _run_make(args, env, what, log):
    log("make %s" % " ".join(a for a in args if not a.startswith("CFLAGS_EXTRA")))
    p = subprocess.run(["make"] + args, env=env, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        tail = "\n".join((p.stdout + p.stderr).splitlines()[-40:])
        raise MicroPythonBuildError("%s failed (make exit %d):\n%s" % (what, p.returncode, tail))


def _mpy_cross(source, cache_dir, env, log):
    """mpy-cross built once per source (cached); its path."""
    dest = os.path.join(cache_dir, "mpy-cross", _sha256_bytes(source.identity.encode())[:16])
    exe = os.path.join(dest, "mpy-cross")
    if os.path.isfile(exe):
        return exe
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    staging = tempfile.mkdtemp(prefix=".mpy-cross-", dir=os.path.dirname(dest))
    try:
        _run_make(["-C", os.path.join(source.top, "mpy-cross"), "BUILD=" + staging, "-j" + _jobs(),
                   "CFLAGS_EXTRA=-ffile-prefix-map=%s/=micropython/" % source.top],
                  env, "building mpy-cross", log)
        try:
            os.rename(staging, dest)
        except OSError:
            shutil.rmtree(staging, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return exe


def input_key(target, source, frozen, make_vars, cflags, toolchain, revision, native=()):
    """sha256 over everything that determines the image's bytes and its build-info.json
    (``revision``: git revision and dirty flag of this repository, which it records;
    ``native``: (path, sha256) of the staged C user module files)."""
    h = hashlib.sha256()
    h.update(json.dumps({"builder": BUILDER_VERSION, "target": target, "cflags": cflags,
                         "native": [list(item) for item in native],
                         "source": source.identity, "revision": list(revision),
                         "env": source.env, "make": list(make_vars), "toolchain": toolchain,
                         "frozen": frozen, "main": _sha256_bytes(FROZEN_MAIN_SOURCE.encode())},
                        sort_keys=True).encode())
    return h.hexdigest()


def _objcopy(args):
    p = subprocess.run(["arm-none-eabi-objcopy"] + args, capture_output=True, text=True,
                       timeout=120)
    if p.returncode != 0:
        raise MicroPythonBuildError("arm-none-eabi-objcopy %s failed: %s"
                                    % (" ".join(args), p.stderr.strip()))


def _make_vars(tgt, extra_make_vars):
    """The target's make variables with ``extra_make_vars`` added (same name: replaced)."""
    out = list(tgt.make_vars)
    for item in extra_make_vars:
        if isinstance(item, str):
            if "=" not in item or not re.fullmatch(r"[A-Za-z_]\w*", item.split("=", 1)[0]):
                raise MicroPythonBuildError("make variable %r is not NAME=VALUE" % item)
            item = tuple(item.split("=", 1))
        out = [kv for kv in out if kv[0] != item[0]] + [(item[0], item[1])]
    return out


def build(target, micropython, out_dir=None, source_root=None, allow_commit=None,
          extra_make_vars=(), extra_cflags="", cache_dir=None, log=None):
    """Build ``target`` from the MicroPython source ``micropython`` into ``out_dir``; returns
    the build info (a dict, also written as build-info.json).

    ``extra_make_vars`` are further ``NAME=VALUE`` make variables (e.g. an object
    representation to measure), ``extra_cflags`` further C flags (shell-quoted, e.g.
    ``-DMICROPY_OBJ_REPR=MICROPY_OBJ_REPR_C``); both are recorded in build-info.json and
    are part of the input key.
    """
    tgt = get_native_target(target)
    log = log or (lambda msg: None)
    root = os.path.abspath(source_root or firmware_image.repo_root())
    out_dir = os.path.abspath(out_dir or os.path.join("build", "firmware", target))
    cache_dir = os.path.abspath(cache_dir or default_cache_dir())
    firmware_image.check_output_dir(out_dir, BUILD_INFO_NAME, "a MicroPython image",
                                    MicroPythonBuildError)
    toolchain = toolchain_version()
    source = open_source(micropython, cache_dir)
    check_commit(source, allow_commit)
    make_vars = _make_vars(tgt, extra_make_vars)
    cflags = (tgt.cflags + " " + (extra_cflags or "")).strip()
    files = frozen_files(target, root)
    meta = firmware_image.source_metadata(root)
    revision, dirty = firmware_image.git_info(root)
    env = _make_env(source)

    work = tempfile.mkdtemp(prefix="pupper-mpbuild-")
    try:
        stage = os.path.join(work, "frozen")
        listed = _stage_frozen(files, stage)
        native_dir, native = _stage_native(native_files(root), work)
        key = input_key(target, source, listed, make_vars, cflags, toolchain, (revision, dirty),
                        native)
        manifest_path = os.path.join(work, "manifest.py")
        with open(manifest_path, "w", encoding="utf-8") as f:
            f.write(manifest_text(target, stage, files))
        mpy_cross = _mpy_cross(source, cache_dir, env, log)
        build_dir = os.path.join(work, "build")
        prefix_map = " ".join("-ffile-prefix-map=%s/=%s/" % (p, n) for p, n in
                              ((source.top, "micropython"), (work, "build")))
        args = ["-C", os.path.join(source.top, "ports", tgt.port), "BOARD=" + tgt.board,
                "BUILD=" + build_dir, "MICROPY_MPYCROSS=" + mpy_cross,
                "FROZEN_MANIFEST=" + manifest_path, "-j" + _jobs()]
        args += ["%s=%s" % kv for kv in make_vars]
        args.append("USER_C_MODULES=" + native_dir)
        args.append("CFLAGS_EXTRA=" + (prefix_map + " " + cflags).strip())
        t0 = time.monotonic()
        _run_make(args, env, "building ports/%s BOARD=%s" % (tgt.port, tgt.board), log)
        build_s = time.monotonic() - t0
        elf = os.path.join(build_dir, "firmware.elf")
        if not os.path.isfile(os.path.join(build_dir, "firmware.bin")):
            _objcopy(["-O", "binary", elf, os.path.join(build_dir, "firmware.bin")])
        staging = tempfile.mkdtemp(prefix=".pupper-mpimage-", dir=_parent(out_dir))
        try:
            sums = []
            for name in tgt.outputs:
                src = os.path.join(build_dir, name)
                dest = os.path.join(staging, name)
                if name == "firmware.elf":
                    # symbols kept (machine.CAN checks), debug info dropped
                    _objcopy(["--strip-debug", src, dest])
                else:
                    shutil.copyfile(src, dest)
                os.chmod(dest, 0o644)
                sums.append((name, firmware_image.sha256_file(dest), os.path.getsize(dest)))
            info = {
                "format": BUILD_INFO_FORMAT,
                "target": target,
                "port": tgt.port,
                "board": tgt.board,
                "micropython": {"commit": source.commit, "pinned": PINNED_MICROPYTHON_COMMIT,
                                "git_tag": source.env.get("MICROPY_GIT_TAG"),
                                "source": source.origin},
                "make_options": (["%s=%s" % kv for kv in make_vars]
                                 + ["USER_C_MODULES=" + NATIVE_MODULES_DIR]),
                "native_modules": [{"path": rel, "sha256": digest} for rel, digest in native],
                "cflags": cflags,
                "source_date_epoch": int(env["SOURCE_DATE_EPOCH"]),
                "toolchain": toolchain,
                "firmware_version": meta["firmware_version"],
                "protocol_version": "%d.%d" % (meta["protocol_major"], meta["protocol_minor"]),
                "schema_hash": meta["schema_hash"],
                "schema_hash_hex": "0x%08x" % meta["schema_hash"],
                "git_revision": revision,
                "git_dirty": dirty,
                "frozen": [{"path": rel, "sha256": digest} for rel, digest in listed],
                "files": {name: {"sha256": digest, "size": size} for name, digest, size in sums},
                "input_key": key,
            }
            with open(os.path.join(staging, SUMS_NAME), "w", encoding="utf-8",
                      newline="\n") as f:
                for name, digest, _ in sums:
                    f.write("%s  %s\n" % (digest, name))
            with open(os.path.join(staging, BUILD_INFO_NAME), "w", encoding="utf-8",
                      newline="\n") as f:
                f.write(json.dumps(info, indent=1, sort_keys=True) + "\n")
            os.chmod(staging, 0o755)
            if os.path.lexists(out_dir):
                shutil.rmtree(out_dir)
            os.rename(staging, out_dir)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        log("built %s in %.0f s" % (out_dir, build_s))
        return info
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _parent(path):
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    return parent


def load_build_info(out_dir):
    """build-info.json of an image directory whose files match it, or None."""
    try:
        with open(os.path.join(out_dir, BUILD_INFO_NAME), encoding="utf-8") as f:
            info = json.load(f)
    except (OSError, ValueError):
        return None
    for name, meta in info.get("files", {}).items():
        path = os.path.join(out_dir, name)
        if not os.path.isfile(path) or firmware_image.sha256_file(path) != meta["sha256"]:
            return None
    return info


def ensure_image(target, micropython, out_dir, source_root=None, allow_commit=None,
                 extra_make_vars=(), extra_cflags="", cache_dir=None, log=None):
    """The build info of ``out_dir``, rebuilt only when its input key differs."""
    tgt = get_native_target(target)
    root = os.path.abspath(source_root or firmware_image.repo_root())
    info = load_build_info(out_dir)
    if info is not None:
        cache_dir = os.path.abspath(cache_dir or default_cache_dir())
        source = open_source(micropython, cache_dir)
        check_commit(source, allow_commit)
        make_vars = _make_vars(tgt, extra_make_vars)
        cflags = (tgt.cflags + " " + (extra_cflags or "")).strip()
        with tempfile.TemporaryDirectory() as tmp:
            listed = _stage_frozen(frozen_files(target, root), tmp)
            _, native = _stage_native(native_files(root), tmp)
        key = input_key(target, source, listed, make_vars, cflags, toolchain_version(),
                        firmware_image.git_info(root), native)
        if info.get("input_key") == key:
            return info
    return build(target, micropython, out_dir, source_root=root, allow_commit=allow_commit,
                 extra_make_vars=extra_make_vars, extra_cflags=extra_cflags,
                 cache_dir=cache_dir, log=log)


def describe(info):
    """A few human-readable lines about a built image."""
    lines = [
        "target            %s (ports/%s BOARD=%s)" % (info["target"], info["port"], info["board"]),
        "micropython       %s (%s)" % (info["micropython"]["commit"],
                                      info["micropython"].get("git_tag")),
        "make options      %s" % " ".join(info["make_options"]),
        "extra C flags     %s" % (info.get("cflags") or "-"),
        "firmware version  %s, schema %s, git %s%s"
        % (info["firmware_version"], info["schema_hash_hex"], (info["git_revision"] or "?")[:12],
           " (dirty)" if info.get("git_dirty") else ""),
        "frozen modules    %d" % len(info["frozen"]),
    ]
    for name, meta in sorted(info["files"].items()):
        lines.append("%-17s %s  %d bytes" % (name, meta["sha256"][:16], meta["size"]))
    return lines


# ---- the qemu board ----

def qemu_command(elf, icount=True, serial="stdio"):
    """The qemu-system-arm command line running the qemu image ``elf``."""
    cmd = ["qemu-system-arm", "-machine", QEMU_MACHINE, "-nographic", "-monitor", "null",
           "-semihosting", "-serial", serial]
    if icount:
        cmd += ["-icount", "shift=0"]      # 1 instruction = 1 ns of virtual time
    return cmd + ["-kernel", elf]


class QemuError(PupperError):
    """The qemu board did not start, stopped answering or reported an error."""


class QemuBoard:
    """The qemu image under qemu-system-arm with its UART on pipes, driven by the raw REPL.

    ``exec(code)`` runs a script and returns its output (raises QemuError with the board's
    traceback on an exception). ``icount=True`` makes time deterministic: ``time.ticks_us()``
    then counts thousands of executed instructions.
    """

    def __init__(self, image_dir, icount=True, timeout_s=600.0):
        elf = os.path.join(image_dir, "firmware.elf")
        if not os.path.isfile(elf):
            raise QemuError("%s has no firmware.elf (build it with --target qemu-m7-image)"
                            % image_dir)
        if shutil.which("qemu-system-arm") is None:
            raise QemuError("qemu-system-arm is missing: apt-get install qemu-system-arm")
        self.timeout_s = timeout_s
        self.proc = subprocess.Popen(qemu_command(elf, icount), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        os.set_blocking(self.proc.stdout.fileno(), False)
        self._buf = b""
        self._read_until(b">>> ", 60.0, "the REPL prompt after boot")
        self._write(b"\r\x01")
        self._read_until(b"raw REPL; CTRL-B to exit\r\n>", 30.0, "the raw REPL")

    def _write(self, data):
        self.proc.stdin.write(data)
        self.proc.stdin.flush()

    def _read_until(self, marker, timeout_s, what):
        deadline = time.monotonic() + timeout_s
        while marker not in self._buf:
            if self.proc.poll() is not None:
                raise QemuError("qemu exited (status %s) while waiting for %s: %r %s"
                                % (self.proc.returncode, what, self._buf[-400:],
                                   self.proc.stderr.read().decode(errors="replace")))
            if time.monotonic() > deadline:
                raise QemuError("no %s from the qemu board within %.0f s; it sent %r"
                                % (what, timeout_s, self._buf[-400:]))
            try:
                chunk = os.read(self.proc.stdout.fileno(), 65536)
            except BlockingIOError:
                chunk = b""
            if chunk:
                self._buf += chunk
            else:
                time.sleep(0.005)
        i = self._buf.index(marker) + len(marker)
        out, self._buf = self._buf[:i], self._buf[i:]
        return out

    def exec(self, code, timeout_s=None):
        """Run ``code`` in the raw REPL; its stdout (str). QemuError on an exception."""
        if isinstance(code, str):
            code = code.encode("utf-8")
        for i in range(0, len(code), 256):        # the UART has a small receive buffer
            self._write(code[i:i + 256])
            time.sleep(0.002)
        self._write(b"\x04")
        self._read_until(b"OK", 30.0, "the raw REPL's OK")
        out = self._read_until(b"\x04", timeout_s or self.timeout_s, "the script's output")
        err = self._read_until(b"\x04>", 30.0, "the script's error output")
        out = out[:-1].decode("utf-8", errors="replace")
        err = err[:-2].decode("utf-8", errors="replace")
        if err.strip():
            raise QemuError("the script failed on the qemu board:\n%s%s" % (out, err))
        return out

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        for s in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            try:
                s.close()
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
