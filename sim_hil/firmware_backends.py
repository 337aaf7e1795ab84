"""Host backends of the firmware's interfaces, and the glue that builds a core on a plant.

The firmware never imports board code: everything is injected. Here are the host-side
pieces the emulator injects (the CAN buses and the IMU come from ``sim_hil.plant``, the
host byte stream from ``sim_hil.host_serial``):

- ``MemoryStore`` / ``FileStore``: the config store (``load() -> bytes or None``,
  ``save(data) -> bool``), in memory or in a file (written atomically);
- ``SimClock``: the simulated microsecond clock of lockstep runs;
- ``calibrated_store(offsets)``: a store pre-loaded with the plant's mount offsets as
  ``zero_offset``, in ``firmware_py.config``'s own format, so the firmware boots
  "calibrated" and its joint angles equal the physical ones;
- ``HostStream(link)``: the firmware's host byte stream on a link; on a pty link it also
  answers ``connected()`` (does a client have the pty open? ``PtyClientWatch``, shared
  with ``pupper firmware run`` in ``firmware_py.boards._linux``), so a client that closes
  the port ends its session at once (``firmware_py.interfaces``);
- ``build_core(plant, host, ...)``: a ``firmware_py.core.Core`` wired to a plant.
"""
import os
import tempfile

from firmware_py.boards._linux import PtyClientWatch  # noqa: F401  (re-exported)
from sim_hil.errors import SimError


class BoardError(SimError):
    """Root of the errors raised by the emulator's board backends."""


class MemoryStore:
    """Config store in memory. ``saves`` counts successful saves."""

    def __init__(self, data=None):
        self.data = None if data is None else bytes(data)
        self.saves = 0
        self.fail_saves = False

    def load(self):
        return self.data

    def save(self, data):
        if self.fail_saves:
            return False
        self.data = bytes(data)
        self.saves += 1
        return True


class FileStore:
    """Config store in a file (survives emulator restarts); written atomically."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self.saves = 0

    def load(self):
        try:
            with open(self.path, "rb") as f:
                return f.read()
        except FileNotFoundError:
            return None

    def save(self, data):
        folder = os.path.dirname(os.path.abspath(self.path))
        try:
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=".pupper-config-")
            with os.fdopen(fd, "wb") as f:
                f.write(bytes(data))
            os.replace(tmp, self.path)
        except OSError:
            return False
        self.saves += 1
        return True


class SimClock:
    """Simulated monotonic clock in integer microseconds (lockstep time)."""

    def __init__(self, start_us=0):
        self.now_us = int(start_us)

    def advance(self, dt_us):
        self.now_us += int(dt_us)
        return self.now_us

    @property
    def now_s(self):
        return self.now_us * 1e-6


class HostStream:
    """The firmware's host byte stream on a ``sim_hil.host_serial`` link (``read`` / ``write``
    are the link's own), with ``connected()`` on a pty link where inotify works (see
    ``PtyClientWatch``); elsewhere ``connected`` is None (unknown, the core ignores it)."""

    def __init__(self, link):
        fw = link.firmware
        self.read = fw.read
        self.write = fw.write
        self.watch = None
        self.connected = None
        path = getattr(link, "path", None)
        if getattr(link, "kind", None) == "pty" and path:
            w = PtyClientWatch(path)
            if w.available:
                self.watch = w
                self.connected = w.connected


def config_bytes(zero_offsets, **fields):
    """Config-store contents: the firmware's default ``firmware_py.config.Config`` with
    ``zero_offset`` = ``zero_offsets`` (12 floats, rad) and any other ``fields`` replaced,
    validated and packed in the firmware's own store format."""
    from firmware_py import config
    offsets = [float(x) for x in zero_offsets]
    if len(offsets) != 12:
        raise BoardError("zero_offsets: need 12 values, got %d" % len(offsets))
    cfg = config.Config()
    cfg.zero_offset = offsets
    for name, value in fields.items():
        if name not in config.FIELD_NAMES:
            raise BoardError("config field %r does not exist (fields: %s)" % (
                name, ", ".join(config.FIELD_NAMES)))
        setattr(cfg, name, list(value) if isinstance(value, (list, tuple)) else value)
    err = cfg.check()
    if err is not None:
        raise BoardError(str(err))
    return cfg.pack()


def calibrated_store(zero_offsets, **fields):
    """A ``MemoryStore`` whose config holds ``zero_offsets`` (e.g. ``plant.mount_offsets``)
    and any other config ``fields`` given."""
    return MemoryStore(config_bytes(zero_offsets, **fields))


def build_core(plant, host, store=None, board="sim-cpython", imu=True):
    """A ``firmware_py.core.Core`` on ``plant``'s CAN buses and IMU with host stream
    ``host``; ``store`` defaults to one calibrated with ``plant.mount_offsets``."""
    from firmware_py.core import Core
    if store is None:
        store = calibrated_store(plant.mount_offsets)
    return Core(list(plant.firmware_buses), host, imu=plant.imu if imu else None,
                store=store, board=board)
