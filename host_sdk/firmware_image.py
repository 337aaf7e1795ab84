"""Build a verifiable firmware image: ``firmware_py`` + the portable protocol, a manifest, a loader.

An image is a directory::

    manifest.json          what the image is: versions, schema hash, target, sha256 of every file
    main.py                the boot loader; `pupper flash` installs it as the board's /main.py
                           (code.py for CircuitPython, which prefers that name)
    firmware_py/...        compiled modules (.mpy for MicroPython targets, .py for CircuitPython)
    protocol/...

On the board the modules and the manifest live in an A/B slot directory (``pupper/slot_a`` or
``pupper/slot_b``); the loader reads the pointer file ``pupper/active``, puts that slot on
``sys.path``, checks that the code it imports is the code the manifest describes and calls
the manifest's entry function. See docs/flashing.md.

The manifest's ``firmware_version`` and ``schema_hash`` are taken from the very sources that
are compiled (evaluated in an isolated interpreter), so they are exactly what the firmware
reports in HELLO_ACK. Builds are reproducible: no timestamps, sorted paths, and each .mpy
embeds its repository-relative source name rather than an absolute path.
"""
import ast
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

from host_sdk.errors import FlashError, PupperError

MANIFEST_NAME = "manifest.json"
LOADER_NAME = "main.py"
LOADER_MARKER = "# Pupper boot loader"
MANIFEST_FORMAT = "pupper-firmware-image/1"
DEFAULT_ENTRY = "firmware_py.main:run"
CPYTHON_ONLY_PROTOCOL = ("host.py", "docs.py")
"""protocol modules that need CPython (construct, docs generation) and never go on a board."""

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

_MARKER = re.compile(r"^#\s*pupper-targets:\s*(.*?)\s*$")
_PATH_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_IDENTIFIER = re.compile(r"[A-Za-z_]\w*")
_DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")


def repo_root():
    """The source tree holding the installed ``firmware_py`` and ``protocol`` packages."""
    import firmware_py
    return os.path.dirname(os.path.dirname(os.path.abspath(firmware_py.__file__)))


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


def parse_entry(entry):
    """``"pkg.mod:func"`` -> ``("pkg.mod", "func")``; BuildError on a malformed value."""
    module, _, function = (entry or "").partition(":")
    if not (_DOTTED.fullmatch(module) and _IDENTIFIER.fullmatch(function)):
        raise BuildError("entry %r is not of the form 'package.module:function'" % (entry,))
    return module, function


def _declared_targets(path):
    """Targets named by a ``# pupper-targets: a, b`` comment in the first lines, or None."""
    with open(path, encoding="utf-8") as f:
        for _ in range(15):
            line = f.readline()
            if not line:
                break
            m = _MARKER.match(line.strip())
            if m:
                return set(t for t in re.split(r"[,\s]+", m.group(1)) if t)
    return None


def belongs_to_target(rel_path, abs_path, target):
    """Whether a source file goes into an image for ``target``.

    An explicit ``# pupper-targets: unix, micropython-teensy4`` comment near the top wins
    (``all`` = every target, ``none`` / ``cpython`` = no image). Otherwise modules under a
    ``boards/`` folder whose name names another target (teensy, circuitpython, unix, ...) are
    left out; everything else is included.
    """
    declared = _declared_targets(abs_path)
    if declared is not None:
        unknown = declared - set(TARGETS) - {"all", "none", "cpython"}
        if unknown:
            raise BuildError("%s: '# pupper-targets:' names unknown target(s) %s; valid: %s"
                             % (rel_path, ", ".join(sorted(unknown)),
                                ", ".join(sorted(TARGETS) + ["all", "none"])))
        return "all" in declared or target.name in declared
    parts = rel_path.replace(os.sep, "/").split("/")
    if "boards" not in parts[:-1]:
        return True
    stem = parts[-1][:-3].lower()
    if stem.startswith("_"):
        return True
    if any(k in stem for k in target.keywords):
        return True
    for other in TARGETS.values():
        if other is not target and any(k in stem for k in other.keywords):
            return False
    return True


def collect_sources(source_root, target):
    """Sorted (relative path, absolute path) of every .py that goes into the image.

    Globs ``firmware_py/**`` and ``protocol/**`` at build time, so modules added later are
    picked up; skips the CPython-only protocol modules, ``__pycache__`` and files marked for
    other targets.
    """
    out = []
    for pkg in ("firmware_py", "protocol"):
        base = os.path.join(source_root, pkg)
        if not os.path.isfile(os.path.join(base, "__init__.py")):
            raise BuildError("source tree %s has no %s package (missing %s)"
                             % (source_root, pkg, os.path.join(base, "__init__.py")))
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames[:] = sorted(d for d in dirnames
                                 if d != "__pycache__" and not d.startswith("."))
            for fn in sorted(filenames):
                if not fn.endswith(".py"):
                    continue
                abs_path = os.path.join(dirpath, fn)
                rel = os.path.relpath(abs_path, source_root).replace(os.sep, "/")
                if pkg == "protocol" and rel in ["protocol/" + n for n in CPYTHON_ONLY_PROTOCOL]:
                    continue
                if belongs_to_target(rel, abs_path, target):
                    out.append((rel, abs_path))
    return sorted(out)


_META_SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import firmware_py
import protocol.schema as s
n = 16
try:
    for f in s.BY_NAME["HELLO_ACK"].fields:
        if f.name == "firmware_version":
            n = f.count
except Exception:
    pass
print(json.dumps({"firmware_version": getattr(firmware_py, "FIRMWARE_VERSION", None),
                  "protocol_major": s.PROTOCOL_MAJOR, "protocol_minor": s.PROTOCOL_MINOR,
                  "schema_hash": s.schema_hash(), "hello_version_bytes": n}))
"""


def source_metadata(source_root):
    """Firmware version, protocol version and schema hash of the sources in ``source_root``.

    Evaluated in a fresh interpreter without site-packages, so the values come from the
    files being compiled, never from whatever copy this process imported.
    """
    proc = subprocess.run([sys.executable, "-I", "-S", "-c", _META_SCRIPT, source_root],
                          capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise BuildError("could not read versions from the sources in %s:\n%s"
                         % (source_root, proc.stderr.strip()))
    meta = json.loads(proc.stdout.strip().splitlines()[-1])
    version = meta["firmware_version"]
    if not isinstance(version, str) or not version:
        raise BuildError("firmware_py.FIRMWARE_VERSION must be a non-empty string, got %r"
                         % (version,))
    if (len(version.encode("utf-8")) > meta["hello_version_bytes"]
            or not re.fullmatch(r"[\x21-\x7e]+", version)):
        raise BuildError("firmware_py.FIRMWARE_VERSION %r must be printable ASCII without "
                         "spaces and fit HELLO_ACK.firmware_version (%d bytes)"
                         % (version, meta["hello_version_bytes"]))
    return meta


def git_info(source_root):
    """(revision, dirty) of the source tree; ("unknown", None) outside a git checkout."""
    try:
        rev = subprocess.run(["git", "-C", source_root, "rev-parse", "HEAD"],
                             capture_output=True, text=True, timeout=30)
        if rev.returncode != 0:
            return "unknown", None
        st = subprocess.run(["git", "-C", source_root, "status", "--porcelain", "--",
                             "firmware_py", "protocol"],
                            capture_output=True, text=True, timeout=30)
        dirty = bool(st.stdout.strip()) if st.returncode == 0 else None
        return rev.stdout.strip(), dirty
    except (OSError, subprocess.SubprocessError):
        return "unknown", None


def mpy_cross_path():
    """Path of the mpy-cross compiler (the ``mpy-cross`` pip package, else PATH)."""
    try:
        import mpy_cross
        path = mpy_cross.mpy_cross
        mpy_cross.fix_perms()
        if os.path.isfile(path):
            return path
    except (ImportError, SystemExit, AttributeError):
        pass
    path = shutil.which("mpy-cross")
    if path is None:
        raise BuildError("mpy-cross not found: pip install mpy-cross (or pip install -e .[dev])")
    return path


def mpy_cross_version(compiler):
    """The compiler's version line (recorded in the manifest)."""
    proc = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30)
    return (proc.stdout or proc.stderr).strip()


def mpy_header(path):
    """(version, sub_version, arch name) from a .mpy file's header."""
    with open(path, "rb") as f:
        head = f.read(4)
    if len(head) < 4 or head[0] != 0x4D:
        raise ImageError("%s is not a .mpy file" % path)
    arch = head[2] >> 2
    return head[1], head[2] & 3, MPY_ARCHS[arch] if arch < len(MPY_ARCHS) else str(arch)


def _compile(compiler, src, dest, rel, march):
    args = [compiler, "-o", dest, "-s", rel]
    if march:
        args.append("-march=" + march)
    args.append(src)
    proc = subprocess.run(args, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise BuildError("mpy-cross failed on %s:\n%s" % (rel, (proc.stderr or proc.stdout).strip()))


def strip_native(text, rel):
    """Source for a runtime without a native emitter (CircuitPython): each
    ``@micropython.native`` decorator line becomes a comment (same semantics, bytecode
    instead of machine code; line numbers kept). ``viper``/``asm_*`` code has other
    semantics and cannot be converted: BuildError. Returns (text, number of lines changed)."""
    tree = ast.parse(text, filename=rel)
    lines = text.splitlines(True)
    changed = 0
    for node in ast.walk(tree):
        for dec in getattr(node, "decorator_list", ()):
            if (isinstance(dec, ast.Attribute) and isinstance(dec.value, ast.Name)
                    and dec.value.id == "micropython"):
                if dec.attr != "native":
                    raise BuildError("%s:%d uses @micropython.%s, which CircuitPython cannot "
                                     "run; mark the module '# pupper-targets: ...' without "
                                     "circuitpython" % (rel, dec.lineno, dec.attr))
                line = lines[dec.lineno - 1]
                if line.strip() != "@micropython.native":
                    raise BuildError("%s:%d: put @micropython.native alone on its line"
                                     % (rel, dec.lineno))
                indent = line[:len(line) - len(line.lstrip())]
                lines[dec.lineno - 1] = indent + "# @micropython.native (no native emitter)\n"
                changed += 1
    return "".join(lines), changed


def _check_syntax(compiler, src, rel):
    """Compile-only check of a module shipped as source."""
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run([compiler, "-o", os.path.join(tmp, "x.mpy"), "-s", rel, src],
                              capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise BuildError("%s does not compile for %s:\n%s"
                         % (rel, "CircuitPython", (proc.stderr or proc.stdout).strip()))


def _has_function(src_path, func):
    with open(src_path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), filename=src_path)
    return any(isinstance(n, ast.FunctionDef) and n.name == func for n in tree.body)


def check_output_dir(out_dir, marker=MANIFEST_NAME, what="a Pupper image", error=BuildError):
    """Refuse an output path that is neither absent, empty, nor a previous image (a
    directory holding ``marker``); ``error`` is the exception class raised."""
    if os.path.lexists(out_dir):
        if not os.path.isdir(out_dir) or os.path.islink(out_dir):
            raise error("output %s exists and is not a directory" % out_dir)
        entries = os.listdir(out_dir)
        if entries and marker not in entries:
            raise error("output directory %s is not empty and is not %s; refusing to "
                        "overwrite it (choose another -o)" % (out_dir, what))


def _install_output(staging, out_dir):
    """Replace ``out_dir`` by the finished ``staging`` directory."""
    if os.path.lexists(out_dir):
        shutil.rmtree(out_dir)
    os.rename(staging, out_dir)


def build_image(out_dir, target="micropython-teensy4", source_root=None, entry=DEFAULT_ENTRY,
                extra_modules=(), march=None):
    """Build an image for ``target`` into ``out_dir`` and return its manifest (a dict).

    ``source_root`` is the tree holding ``firmware_py/`` and ``protocol/`` (default: the
    installed one). ``entry`` is ``"module:function"``, called by the loader at boot.
    ``extra_modules`` are ``(host_path, image_path)`` pairs of further portable modules
    (e.g. a board-specific entry). ``march`` overrides the target's mpy-cross architecture.
    ``out_dir`` must be absent, empty or a previous image (which is replaced).
    """
    tgt = get_target(target)
    source_root = os.path.abspath(source_root or repo_root())
    entry_module, entry_function = parse_entry(entry)
    if march is not None and march not in MPY_ARCHS[1:]:
        raise BuildError("march %r is unknown; choose one of %s" % (march, ", ".join(MPY_ARCHS[1:])))
    march = march or tgt.march

    sources = collect_sources(source_root, tgt)
    for host_path, image_path in extra_modules:
        image_path = image_path.replace(os.sep, "/")
        if not image_path.endswith(".py") or image_path.startswith("/") or ".." in image_path.split("/"):
            raise BuildError("extra module path %r must be a relative .py path" % (image_path,))
        if not os.path.isfile(host_path):
            raise BuildError("extra module %s does not exist" % host_path)
        sources.append((image_path, os.path.abspath(host_path)))
    sources.sort()
    rels = [r for r, _ in sources]
    if len(set(rels)) != len(rels):
        raise BuildError("duplicate module path in the image: %s"
                         % sorted(r for r in rels if rels.count(r) > 1)[0])

    entry_rel = entry_module.replace(".", "/")
    entry_src = dict(sources).get(entry_rel + ".py") or dict(sources).get(entry_rel + "/__init__.py")
    if entry_src is None:
        raise BuildError("entry module %s is not in the image (no %s.py); pass another entry "
                         "with --entry module:function" % (entry_module, entry_rel))
    if not _has_function(entry_src, entry_function):
        raise BuildError("entry function %s() is not defined at top level of %s"
                         % (entry_function, entry_module))

    meta = source_metadata(source_root)
    revision, dirty = git_info(source_root)
    compiler = mpy_cross_path()
    compiler_version = mpy_cross_version(compiler)

    out_dir = os.path.abspath(out_dir)
    check_output_dir(out_dir)
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix=".pupper-image-", dir=parent)
    os.chmod(staging, 0o755)
    try:
        manifest = _build_into(staging, sources, tgt, march, compiler, compiler_version, meta,
                               revision, dirty, entry_module, entry_function)
        _install_output(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return manifest


def _build_into(out_dir, sources, tgt, march, compiler, compiler_version, meta, revision,
                dirty, entry_module, entry_function):
    files = {}
    mpy_info = None
    native_stripped = []
    for rel, src in sources:
        if tgt.code_format == "mpy":
            rel_out = rel[:-3] + ".mpy"
            dest = os.path.join(out_dir, *rel_out.split("/"))
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            _compile(compiler, src, dest, rel, march)
            version, sub, arch = mpy_header(dest)
            if mpy_info is None:
                mpy_info = {"version": version, "sub_version": None, "arch": march,
                            "native_modules": []}
            if version != mpy_info["version"]:
                raise BuildError("mpy-cross wrote .mpy v%d for %s but v%d before"
                                 % (version, rel, mpy_info["version"]))
            if arch != "none":
                # Native code pins the exact sub-version and architecture on the board.
                mpy_info["sub_version"] = sub
                mpy_info["native_modules"].append(rel_out)
        else:
            rel_out = rel
            dest = os.path.join(out_dir, *rel_out.split("/"))
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            with open(src, encoding="utf-8") as f:
                text, n = strip_native(f.read(), rel)
            with open(dest, "w", encoding="utf-8", newline="\n") as f:
                f.write(text)
            if n:
                native_stripped.append(rel_out)
            _check_syntax(compiler, dest, rel)
        files[rel_out] = {"sha256": sha256_file(dest), "size": os.path.getsize(dest)}

    loader_path = os.path.join(out_dir, tgt.loader_name)
    with open(loader_path, "w", encoding="utf-8", newline="\n") as f:
        f.write(LOADER_SOURCE)
    manifest = {
        "format": MANIFEST_FORMAT,
        "target": tgt.name,
        "implementation": tgt.implementation,
        "firmware_version": meta["firmware_version"],
        "git_revision": revision,
        "git_dirty": dirty,
        "protocol_version": "%d.%d" % (meta["protocol_major"], meta["protocol_minor"]),
        "protocol_major": meta["protocol_major"],
        "protocol_minor": meta["protocol_minor"],
        "schema_hash": meta["schema_hash"],
        "schema_hash_hex": "0x%08x" % meta["schema_hash"],
        "entry": {"module": entry_module, "function": entry_function},
        "code_format": tgt.code_format,
        "compiler": compiler_version,
        "mpy": mpy_info,
        "native_stripped": native_stripped,
        "loader": {"path": tgt.loader_name, "version": LOADER_VERSION,
                   "sha256": sha256_file(loader_path), "size": os.path.getsize(loader_path)},
        "files": files,
    }
    with open(os.path.join(out_dir, MANIFEST_NAME), "w", encoding="utf-8", newline="\n") as f:
        f.write(manifest_text(manifest))
    return manifest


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
    if not isinstance(entry.get("module"), str) or not _DOTTED.fullmatch(entry["module"]):
        refuse("entry.module", entry.get("module"), "not a dotted module name")
    if not isinstance(entry.get("function"), str) or not _IDENTIFIER.fullmatch(entry["function"]):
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


LOADER_VERSION = 1

# The board's /main.py. Portable (MicroPython, CircuitPython); relative paths, because the
# board's filesystem root is the loader's working directory (the unix port: its cwd).
LOADER_SOURCE = LOADER_MARKER + r''' (installed by `pupper flash`; do not edit, it is checked by hash).
# Picks the A/B slot named in pupper/active, checks that the code in it matches its
# manifest and calls the manifest's entry function. If the active slot is broken, the
# other slot is tried. Create the file pupper/noboot to stay in the REPL instead.
import sys
import os

LOADER_VERSION = 1
_ROOT = "pupper"
_SLOTS = ("slot_a", "slot_b")


def _read(path):
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return None


def _active():
    for name in ("active", "active.new"):
        s = _read(_ROOT + "/" + name)
        if s is not None and s.strip() in _SLOTS:
            return s.strip()
    return None


def _print_exc(e):
    try:
        sys.print_exception(e)
    except AttributeError:
        print(repr(e))


def _forget(manifest, path):
    tops = []
    for rel in manifest.get("files", {}):
        top = rel.split("/")[0].split(".")[0]
        if top not in tops:
            tops.append(top)
    for name in list(sys.modules):
        if name.split(".")[0] in tops:
            del sys.modules[name]
    while path in sys.path:
        sys.path.remove(path)


def _prepare(slot):
    import json
    text = _read(_ROOT + "/" + slot + "/manifest.json")
    if text is None:
        raise OSError("no manifest in " + slot)
    m = json.loads(text)
    cwd = os.getcwd()
    if not cwd.endswith("/"):
        cwd += "/"
    path = cwd + _ROOT + "/" + slot
    sys.path.insert(0, path)
    try:
        import firmware_py
        got = getattr(firmware_py, "FIRMWARE_VERSION", None)
        if got != m["firmware_version"]:
            raise ImportError("firmware_py.FIRMWARE_VERSION %r != manifest %r"
                              % (got, m["firmware_version"]))
        import protocol.schema
        got = protocol.schema.schema_hash()
        if got != m["schema_hash"]:
            raise ImportError("schema hash 0x%08x != manifest 0x%08x" % (got, m["schema_hash"]))
        mod = m["entry"]["module"]
        __import__(mod)
        fn = getattr(sys.modules[mod], m["entry"]["function"])
    except Exception:
        _forget(m, path)
        raise
    return m, fn


def boot():
    """Start the firmware of the active slot (or the other one if that is broken)."""
    if _read(_ROOT + "/noboot") is not None:
        print("pupper: %s/noboot present, staying in the REPL" % _ROOT)
        return
    first = _active()
    order = [s for s in _SLOTS if s == first] + [s for s in _SLOTS if s != first]
    for slot in order:
        try:
            m, fn = _prepare(slot)
        except Exception as e:
            if slot == first or _read(_ROOT + "/" + slot + "/manifest.json") is not None:
                print("pupper: slot %s does not start:" % slot)
                _print_exc(e)
            continue
        print("pupper: booting %s firmware %s schema 0x%08x git %s entry %s.%s"
              % (slot, m["firmware_version"], m["schema_hash"],
                 m.get("git_revision", "?")[:12], m["entry"]["module"], m["entry"]["function"]))
        if slot != first:
            print("pupper: WARNING: running %s, the active slot %s is broken" % (slot, first))
        m = None
        try:
            import gc
            gc.collect()
        except ImportError:
            pass
        fn()
        return
    print("pupper: no bootable firmware slot; flash one with `pupper flash`")


boot()
'''
