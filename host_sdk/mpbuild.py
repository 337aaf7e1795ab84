"""Build MicroPython itself with the firmware frozen in: the Teensy 4.1 image and the qemu board.

    pupper firmware build --target micropython-teensy41-image --micropython SRC [-o DIR]
    pupper firmware build --target qemu-m7-image --micropython SRC [-o DIR]

``SRC`` is a MicroPython source tree or a tarball like ``../shared/micropython/
micropython-src.tar.gz``. Its commit must be ``PINNED_MICROPYTHON_COMMIT`` (the one place
that names it, in ``host_sdk.micropython_source``) unless ``allow_commit`` names the other
commit explicitly. The build:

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
benchmark call it). ``QemuBoard`` (``host_sdk.qemu_board``) runs the qemu image under
``qemu-system-arm`` and drives its REPL (raw REPL on the emulated UART). The source tree or
tarball is opened and checked by ``host_sdk.micropython_source``. The names of both are
importable from here too.
"""
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time

from host_sdk import firmware_image
from host_sdk.micropython_source import (DEFAULT_BUNDLE, DEFAULT_BUNDLE_ENV,  # noqa: F401
                                         PINNED_MICROPYTHON_COMMIT, MicroPythonBuildError,
                                         Source, check_commit, default_bundle,
                                         default_cache_dir, open_source)
from host_sdk.qemu_board import QEMU_MACHINE, QemuBoard, QemuError, qemu_command  # noqa: F401

BUILD_INFO_NAME = "build-info.json"
SUMS_NAME = "SHA256SUMS"
BUILD_INFO_FORMAT = "pupper-micropython-image/1"
BUILDER_VERSION = 2            # bump when the build recipe changes (part of the input key)
QEMU_HEAP_BYTES = 768 * 1024   # the Teensy 4.1's GC heap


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


# Options of both images for the tick (the qemu image measures the Teensy's): the attribute
# and global lookup cache on (the mimxrt port's FULL_FEATURES level leaves it off) and
# 1024 entries instead of 128, so the tick's hot names do not evict each other; a 256-entry
# mark stack, so a collection of the firmware's heap needs no second pass. Measured with
# ``python -m benchmarks.firmware --target qemu-m7`` (docs/benchmarks.md).
TICK_CFLAGS = ("-DMICROPY_OPT_MAP_LOOKUP_CACHE=1 -DMICROPY_OPT_MAP_LOOKUP_CACHE_SIZE=1024 "
               "-DMICROPY_ALLOC_GC_STACK_SIZE=256")

NATIVE_TARGETS = {
    "micropython-teensy41-image": NativeTarget(
        "micropython-teensy41-image", "mimxrt", "TEENSY41",
        (("MICROPY_PY_SSL", "0"), ("MICROPY_SSL_MBEDTLS", "0")),
        ("firmware.hex", "firmware.bin", "firmware.elf"), True, False,
        "MicroPython for the Teensy 4.1 (ports/mimxrt, machine.CAN) with the firmware frozen "
        "in; boots into it", cflags=TICK_CFLAGS),
    "qemu-m7-image": NativeTarget(
        "qemu-m7-image", "qemu", "MPS2_AN500",
        (("MICROPY_HEAP_SIZE", str(QEMU_HEAP_BYTES)), ("MICROPY_VFS_LFS2", "1")),
        ("firmware.elf", "firmware.bin"), False, True,
        "MicroPython for qemu-system-arm -machine mps2-an500 (Cortex-M7, double FPU, 768 KiB "
        "heap) with the firmware, the benchmark driver and the portable tests frozen in",
        # littlefs (the tests' RAM filesystem) stamps files with mp_hal_time_ns(), which the
        # qemu port lacks: files get mtime 0 there
        cflags="'-Dmp_hal_time_ns()=0ULL' " + TICK_CFLAGS),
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


def _sha256_bytes(data):
    return hashlib.sha256(data).hexdigest()


# ---- the MicroPython source ----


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


def _write_staged(dest_root, rel, data):
    """Write ``data`` as ``dest_root/rel`` (directories made); its sha256."""
    dest = os.path.join(dest_root, *rel.split("/"))
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    with open(dest, "wb") as f:
        f.write(data)
    return _sha256_bytes(data)


def _read_bytes(path):
    with open(path, "rb") as f:
        return f.read()


def _stage_frozen(files, stage):
    """Copy the frozen files into ``stage``; a list of (path, sha256)."""
    return [(rel, _write_staged(stage, rel, _read_bytes(path) if text is None
                                else text.encode("utf-8")))
            for rel, path, text in files]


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
    listed = [(rel, _write_staged(work, rel, _read_bytes(path))) for rel, path in files]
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
    tgt, make_vars, cflags = _build_options(target, extra_make_vars, extra_cflags)
    log = log or (lambda msg: None)
    root = os.path.abspath(source_root or firmware_image.repo_root())
    out_dir = os.path.abspath(out_dir or os.path.join("build", "firmware", target))
    cache_dir = os.path.abspath(cache_dir or default_cache_dir())
    firmware_image.check_output_dir(out_dir, BUILD_INFO_NAME, "a MicroPython image",
                                    MicroPythonBuildError)
    toolchain = toolchain_version()
    source = open_source(micropython, cache_dir)
    check_commit(source, allow_commit)
    files = frozen_files(target, root)
    meta = firmware_image.source_metadata(root)
    revision, dirty = firmware_image.git_info(root)
    env = _make_env(source)

    work = tempfile.mkdtemp(prefix="pupper-mpbuild-")
    try:
        listed, native_dir, native, key = _stage_inputs(
            work, target, root, files, source, make_vars, cflags, toolchain, (revision, dirty))
        t0 = time.monotonic()
        build_dir = _make_port(tgt, source, work, target, files, native_dir, make_vars,
                               cflags, env, cache_dir, log)
        build_s = time.monotonic() - t0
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
            "input_key": key,
        }
        _install_image(tgt, build_dir, out_dir, info)
        log("built %s in %.0f s" % (out_dir, build_s))
        return info
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _build_options(target, extra_make_vars, extra_cflags):
    """(NativeTarget, make variables, C flags) of a build."""
    tgt = get_native_target(target)
    return (tgt, _make_vars(tgt, extra_make_vars),
            (tgt.cflags + " " + (extra_cflags or "")).strip())


def _stage_inputs(work, target, root, files, source, make_vars, cflags, toolchain, revision):
    """Stage the frozen ``files`` and the C user module in ``work``; (frozen (path, sha256)
    list, staged C module directory, its (path, sha256) list, input key)."""
    listed = _stage_frozen(files, os.path.join(work, "frozen"))
    native_dir, native = _stage_native(native_files(root), work)
    key = input_key(target, source, listed, make_vars, cflags, toolchain, revision, native)
    return listed, native_dir, native, key


def _make_port(tgt, source, work, target, files, native_dir, make_vars, cflags, env,
               cache_dir, log):
    """Build mpy-cross (cached) and the port with the staged inputs; the build directory
    (holding firmware.elf and firmware.bin)."""
    manifest_path = os.path.join(work, "manifest.py")
    with open(manifest_path, "w", encoding="utf-8") as f:
        f.write(manifest_text(target, os.path.join(work, "frozen"), files))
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
    _run_make(args, env, "building ports/%s BOARD=%s" % (tgt.port, tgt.board), log)
    elf = os.path.join(build_dir, "firmware.elf")
    if not os.path.isfile(os.path.join(build_dir, "firmware.bin")):
        _objcopy(["-O", "binary", elf, os.path.join(build_dir, "firmware.bin")])
    return build_dir


def _install_image(tgt, build_dir, out_dir, info):
    """Copy the target's outputs (the ELF without debug info) into ``out_dir`` with
    SHA256SUMS and build-info.json; ``info["files"]`` gets their hashes and sizes. The
    directory is assembled beside ``out_dir`` and renamed into place."""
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
        info["files"] = {name: {"sha256": digest, "size": size} for name, digest, size in sums}
        with open(os.path.join(staging, SUMS_NAME), "w", encoding="utf-8", newline="\n") as f:
            for name, digest, _ in sums:
                f.write("%s  %s\n" % (digest, name))
        with open(os.path.join(staging, BUILD_INFO_NAME), "w", encoding="utf-8",
                  newline="\n") as f:
            f.write(json.dumps(info, indent=1, sort_keys=True) + "\n")
        os.chmod(staging, 0o755)
        firmware_image.install_output(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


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
    tgt, make_vars, cflags = _build_options(target, extra_make_vars, extra_cflags)
    root = os.path.abspath(source_root or firmware_image.repo_root())
    info = load_build_info(out_dir)
    if info is not None:
        cache_dir = os.path.abspath(cache_dir or default_cache_dir())
        source = open_source(micropython, cache_dir)
        check_commit(source, allow_commit)
        with tempfile.TemporaryDirectory() as tmp:
            key = _stage_inputs(tmp, target, root, frozen_files(target, root), source,
                                make_vars, cflags, toolchain_version(),
                                firmware_image.git_info(root))[3]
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
