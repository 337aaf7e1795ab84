"""The MicroPython source an image is built from: a tree or a tarball (extracted once into
the cache), its commit and version environment (``BUNDLE_INFO.txt``/``bundle.env`` of a
bundle, or git), and the check that it is the pinned commit."""
import hashlib
import os
import re
import shutil
import subprocess
import tarfile
import tempfile

from host_sdk import firmware_image

PINNED_MICROPYTHON_COMMIT = "6bde1b58a722ebf0aec33042029286ae11f4e18f"
"""The MicroPython commit these images are built and measured from (v1.29.0-preview-716,
after the mimxrt ``machine.CAN`` driver landed)."""

DEFAULT_BUNDLE_ENV = "PUPPER_MICROPYTHON_SRC"
DEFAULT_BUNDLE = os.path.join("..", "shared", "micropython", "micropython-src.tar.gz")


class MicroPythonBuildError(firmware_image.BuildError):
    """The MicroPython image could not be built (source, commit, toolchain or make failed)."""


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
