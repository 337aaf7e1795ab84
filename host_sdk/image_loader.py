"""The boot loader an image installs as the board's boot file (``main.py``; ``code.py`` on
CircuitPython): it picks the A/B slot named in ``pupper/active``, checks the slot's code
against its manifest and calls the manifest's entry function."""

LOADER_NAME = "main.py"
LOADER_MARKER = "# Pupper boot loader"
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
