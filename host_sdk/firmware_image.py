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

This module builds images; what an image is (targets, manifest, checks) is
``host_sdk.image_manifest`` and its boot loader ``host_sdk.image_loader``, whose names are
importable from here too.
"""
import ast
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

from host_sdk.image_loader import (LOADER_MARKER, LOADER_NAME, LOADER_SOURCE,  # noqa: F401
                                   LOADER_VERSION)
from host_sdk.image_manifest import (MANIFEST_FORMAT, MANIFEST_NAME, MPY_ARCHS,  # noqa: F401
                                     TARGETS, BuildError, ImageError, Target,
                                     UnsafeManifestError, check_manifest_paths, describe,
                                     get_target, load_manifest, manifest_text,
                                     slot_path_problem, sha256_file, verify_image,
                                     DOTTED_NAME, IDENTIFIER)

DEFAULT_ENTRY = "firmware_py.main:run"
CPYTHON_ONLY_PROTOCOL = ("host.py", "docs.py")
"""protocol modules that need CPython (construct, docs generation) and never go on a board."""

_TARGETS_COMMENT = re.compile(r"^#\s*pupper-targets:\s*(.*?)\s*$")


def repo_root():
    """The source tree holding the installed ``firmware_py`` and ``protocol`` packages."""
    import firmware_py
    return os.path.dirname(os.path.dirname(os.path.abspath(firmware_py.__file__)))


def parse_entry(entry):
    """``"pkg.mod:func"`` -> ``("pkg.mod", "func")``; BuildError on a malformed value."""
    module, _, function = (entry or "").partition(":")
    if not (DOTTED_NAME.fullmatch(module) and IDENTIFIER.fullmatch(function)):
        raise BuildError("entry %r is not of the form 'package.module:function'" % (entry,))
    return module, function


def _declared_targets(path):
    """Targets named by a ``# pupper-targets: a, b`` comment in the first lines, or None."""
    with open(path, encoding="utf-8") as f:
        for _ in range(15):
            line = f.readline()
            if not line:
                break
            m = _TARGETS_COMMENT.match(line.strip())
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


def install_output(staging, out_dir):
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
        install_output(staging, out_dir)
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
