"""The boards ``pupper flash`` writes to: a MicroPython board behind a serial port, driven
through its raw REPL with mpremote's ``SerialTransport`` (``SerialBoard``), and a board whose
filesystem is mounted on this host, CircuitPython's USB drive (``DriveBoard``). Both offer
the same file primitives (walk with hashes, read, write, remove, makedirs, atomic replace,
reset) that ``host_sdk.flash`` builds the A/B sequence from."""
import ast
import hashlib
import os
import time

from host_sdk import image_manifest
from host_sdk.errors import FlashError

DEFAULT_TIMEOUT_S = 5.0
UPLOAD_CHUNK = 1024


class PortNotFoundError(FlashError):
    """The serial port (or drive) does not exist or cannot be opened."""


class PortBusyError(FlashError):
    """Another program holds the serial port."""


class BoardNotRespondingError(FlashError, TimeoutError):
    """Nothing answered on the port within the timeout (or the board stopped answering)."""


class NotMicroPythonError(FlashError):
    """Something answered, but it is not a MicroPython REPL (or it is CircuitPython)."""


# ---- board-side snippets (MicroPython; kept small and allocation-light) ----

_INFO = """import sys, os
try:
 import hashlib
 _h = hasattr(hashlib, 'sha256')
except ImportError:
 _h = False
_i = sys.implementation
print(repr({'implementation': _i.name, 'version': tuple(_i.version), 'platform': sys.platform,
 'mpy': getattr(_i, '_mpy', None), 'machine': getattr(_i, '_machine', ''),
 'cwd': os.getcwd(), 'sha256': _h}))
"""

_WALK = """import os
def _pw(d, r, hs):
 try:
  it = list(os.ilistdir(d))
 except OSError:
  return
 for e in it:
  n = e[0]
  p = d + '/' + n
  if e[1] & 0x4000:
   print(repr((r + n + '/', -1, '')), end=',')
   _pw(p, r + n + '/', hs)
  else:
   s = 0
   x = ''
   f = open(p, 'rb')
   if hs:
    h = hashlib.sha256()
   while 1:
    k = f.readinto(_b)
    if not k:
     break
    s += k
    if hs:
     h.update(_m[:k])
   f.close()
   if hs:
    x = binascii.hexlify(h.digest()).decode()
   print(repr((r + n, s, x)), end=',')
_b = bytearray(512)
_m = memoryview(_b)
_hs = %(hash)r
if _hs:
 import hashlib, binascii
_pw(%(dir)r, '', _hs)
"""

_READ = """try:
 f = open(%(path)r, 'rb')
except OSError:
 print('None')
else:
 print(repr(f.read()))
 f.close()
"""

_HASH = """import hashlib, binascii
try:
 f = open(%(path)r, 'rb')
except OSError:
 print('None')
else:
 h = hashlib.sha256()
 while 1:
  b = f.read(512)
  if not b:
   break
  h.update(b)
 f.close()
 print(repr(binascii.hexlify(h.digest()).decode()))
"""

_REMOVE = """import os
for p in %(files)r:
 try:
  os.remove(p)
 except OSError:
  pass
for p in %(dirs)r:
 try:
  os.rmdir(p)
 except OSError:
  pass
"""

_MKDIRS = """import os
for p in %(dirs)r:
 try:
  os.mkdir(p)
 except OSError:
  pass
 if not os.stat(p)[0] & 0x4000:
  raise OSError('not a directory: ' + p)
"""

# Write-temp-then-rename. FAT refuses to rename onto an existing file; then the old one is
# removed first (the loader falls back to the temp pointer for that instant).
_REPLACE = """import os
try:
 os.rename(%(src)r, %(dst)r)
except OSError:
 os.remove(%(dst)r)
 os.rename(%(src)r, %(dst)r)
try:
 os.sync()
except (AttributeError, OSError):
 pass
"""


class BoardInfo:
    """What a board says about itself (``sys.implementation``, ``sys.platform``, ...)."""

    def __init__(self, d):
        self.implementation = d.get("implementation")
        self.version = tuple(d.get("version") or ())
        self.platform = d.get("platform")
        self.mpy = d.get("mpy")
        self.machine = d.get("machine", "")
        self.cwd = d.get("cwd")
        self.has_sha256 = bool(d.get("sha256"))

    @property
    def mpy_version(self):
        return None if self.mpy is None else self.mpy & 0xFF

    @property
    def mpy_sub_version(self):
        return None if self.mpy is None else (self.mpy >> 8) & 3

    @property
    def mpy_arch(self):
        if self.mpy is None:
            return None
        a = self.mpy >> 10
        return image_manifest.MPY_ARCHS[a] if a < len(image_manifest.MPY_ARCHS) else str(a)

    def describe(self):
        v = ".".join(str(x) for x in self.version[:3])
        return "%s %s on %s (%s)" % (self.implementation, v, self.platform, self.machine)


class SerialBoard:
    """A MicroPython board behind a serial port, driven through its raw REPL.

    ``connect()`` interrupts whatever runs (Ctrl-C) and enters the raw REPL *without* a soft
    reset, as ``mpremote resume`` does (the unix port exits on a soft reset). Every error is
    a FlashError subclass naming the port and the operation.
    """

    kind = "serial"

    def __init__(self, port, timeout_s=DEFAULT_TIMEOUT_S, baudrate=115200):
        self.port = port
        self.timeout_s = float(timeout_s)
        self.baudrate = baudrate
        self.transport = None
        self.info = None

    # -- connection --
    def connect(self):
        try:
            import serial
            from mpremote.transport_serial import SerialTransport
        except ImportError as e:
            raise FlashError("mpremote/pyserial missing (pip install mpremote): %s" % e) from None
        if self.port.startswith("/") and not os.path.exists(self.port):
            raise PortNotFoundError("serial port %s does not exist%s"
                                    % (self.port, _available_ports_hint()))
        try:
            self.transport = SerialTransport(self.port, baudrate=self.baudrate,
                                             timeout=min(1.0, self.timeout_s))
        except Exception as e:  # mpremote hides the cause: ask pyserial for it
            try:
                serial.Serial(self.port, self.baudrate, exclusive=True).close()
            except Exception as cause:
                e = cause
            if "lock" in str(e).lower() or "busy" in str(e).lower():
                raise PortBusyError("serial port %s is in use by another program (an SDK "
                                    "script, `pupper sim`, a terminal?): %s" % (self.port, e)) from None
            raise PortNotFoundError("cannot open serial port %s: %s%s"
                                    % (self.port, e, _available_ports_hint())) from None
        self.transport.use_raw_paste = True
        self._serial_errors = (serial.SerialException, OSError)
        self._enter_raw_repl()
        self.info = BoardInfo(self._eval_repr(_INFO, "identify the board"))
        if self.info.implementation != "micropython":
            hint = ""
            if self.info.implementation == "circuitpython":
                hint = ("; CircuitPython boards are flashed through their USB drive: "
                        "pupper flash --drive /media/$USER/CIRCUITPY")
            raise NotMicroPythonError("board on %s runs %s, not MicroPython%s"
                                      % (self.port, self.info.describe(), hint))
        return self.info

    def _enter_raw_repl(self):
        ser = self.transport.serial
        banner = b"raw REPL; CTRL-B to exit\r\n"
        received = b""
        deadline = time.monotonic() + self.timeout_s
        try:
            while time.monotonic() < deadline:
                ser.write(b"\r\x03")        # interrupt a running program
                time.sleep(0.05)
                ser.write(b"\x03")
                time.sleep(0.05)
                while ser.in_waiting:
                    received += ser.read(ser.in_waiting)
                ser.write(b"\r\x01")        # enter raw REPL (no soft reset)
                attempt_end = min(deadline, time.monotonic() + 1.0)
                data = b""
                while time.monotonic() < attempt_end and not data.endswith(banner):
                    chunk = ser.read(1)
                    if chunk:
                        data += chunk
                received += data
                if data.endswith(banner):
                    self.transport.in_raw_repl = True
                    return
        except self._serial_errors as e:
            raise BoardNotRespondingError("serial port %s failed: %s" % (self.port, e)) from None
        if not received.strip():
            raise BoardNotRespondingError(
                "no board answered on %s within %.1f s (is it running MicroPython? is another "
                "program holding the port?)" % (self.port, self.timeout_s))
        if _pupper_frames(received):
            raise NotMicroPythonError(
                "the board on %s answers with Pupper protocol frames but no REPL: its firmware "
                "ignores Ctrl-C. Power-cycle it and retry at once, or see 'Recovery' in "
                "docs/flashing.md" % self.port)
        raise NotMicroPythonError(
            "something answered on %s but it is not a MicroPython REPL (no raw REPL after "
            "Ctrl-C, Ctrl-A); it sent %r" % (self.port, received[-120:]))

    def close(self):
        if self.transport is not None:
            try:
                if self.transport.in_raw_repl:
                    self.transport.exit_raw_repl()
                self.transport.close()
            except Exception:
                pass
            self.transport = None

    # -- primitives --
    def _exec(self, code, what):
        from mpremote.transport import TransportError, TransportExecError
        try:
            return self.transport.exec(code)
        except TransportExecError as e:
            last = (e.error_output.strip().splitlines() or ["?"])[-1]
            raise FlashError("board error while trying to %s: %s" % (what, last)) from None
        except TransportError as e:
            raise BoardNotRespondingError("board on %s stopped answering while trying to %s (%s)"
                                          % (self.port, what, e)) from None
        except self._serial_errors as e:
            raise BoardNotRespondingError("serial port %s failed while trying to %s: %s"
                                          % (self.port, what, e)) from None

    def _eval_repr(self, code, what):
        out = self._exec(code, what)
        try:
            return ast.literal_eval(out.decode().strip())
        except (ValueError, SyntaxError, UnicodeError):
            raise FlashError("unexpected answer from the board while trying to %s: %r"
                             % (what, out[:200])) from None

    def walk(self, path, hashes=True):
        """{relative path: (size, sha256 hex or "")} of the files under ``path`` (dirs as
        "name/": (-1, "")); empty if ``path`` does not exist."""
        on_board = hashes and self.info.has_sha256
        out = self._exec(_WALK % {"dir": path, "hash": on_board}, "list %s" % path)
        try:
            items = ast.literal_eval("[" + out.decode() + "]")
        except (ValueError, SyntaxError, UnicodeError):
            raise FlashError("unexpected listing of %s from the board: %r" % (path, out[:200])) from None
        result = {r: (s, h) for r, s, h in items}
        if hashes and not on_board:  # no hashlib.sha256 there: read back, hash here
            for r, (s, h) in list(result.items()):
                if s >= 0:
                    result[r] = (s, hashlib.sha256(self.read(path + "/" + r)).hexdigest())
        return result

    def read(self, path):
        """Bytes of a board file, or None if it does not exist."""
        return self._eval_repr(_READ % {"path": path}, "read %s" % path)

    def hash_file(self, path):
        """sha256 hex of one board file (hashed on the board), or None if it is absent."""
        if not self.info.has_sha256:
            data = self.read(path)
            return None if data is None else hashlib.sha256(data).hexdigest()
        return self._eval_repr(_HASH % {"path": path}, "hash %s" % path)

    def write(self, path, data, progress=None):
        from mpremote.transport import TransportError, TransportExecError
        try:
            self.transport.fs_writefile(path, data, chunk_size=UPLOAD_CHUNK,
                                        progress_callback=progress)
        except TransportExecError as e:
            last = (e.error_output.strip().splitlines() or ["?"])[-1]
            raise FlashError("board refused writing %s: %s" % (path, last)) from None
        except OSError as e:
            if isinstance(e, self._serial_errors[0]) or e.errno is None:
                raise BoardNotRespondingError("serial port %s failed while writing %s: %s"
                                              % (self.port, path, e)) from None
            raise FlashError("board refused writing %s: %s" % (path, e)) from None
        except TransportError as e:
            raise BoardNotRespondingError("board on %s stopped answering while writing %s (%s)"
                                          % (self.port, path, e)) from None
        except self._serial_errors as e:
            raise BoardNotRespondingError("serial port %s failed while writing %s: %s"
                                          % (self.port, path, e)) from None

    def remove(self, files, dirs=()):
        """Remove files, then (empty) dirs, in the order given; missing ones are ignored."""
        if files or dirs:
            self._exec(_REMOVE % {"files": list(files), "dirs": list(dirs)}, "remove old files")

    def makedirs(self, dirs):
        """Create dirs (parents first in the list)."""
        if dirs:
            self._exec(_MKDIRS % {"dirs": list(dirs)}, "create directories")

    def replace(self, src, dst):
        """Atomically rename ``src`` over ``dst``."""
        self._exec(_REPLACE % {"src": src, "dst": dst}, "rename %s to %s" % (src, dst))

    def reset(self, mode="soft"):
        """``soft``: friendly REPL + Ctrl-D (runs main.py; the unix port exits, which is its
        reset); ``hard``: machine.reset(); ``none``: leave the board in its REPL."""
        if mode == "none":
            return
        ser = self.transport.serial
        try:
            if mode == "hard":
                ser.write(b"import machine\r\nmachine.reset()\r\n\x04")
                self.transport.in_raw_repl = False
            else:
                self.transport.exit_raw_repl()
                time.sleep(0.1)
                ser.write(b"\x04")
            ser.flush()
        except self._serial_errors:
            pass  # the board went away mid-reset: that is a reset, too


class DriveBoard:
    """A board whose filesystem is mounted on this host (CircuitPython's CIRCUITPY drive).

    Same A/B layout; "on the board" hashing reads the files back through the mount.
    """

    kind = "drive"

    def __init__(self, root):
        self.root = os.path.abspath(root)
        self.port = self.root
        self.info = None

    def connect(self):
        if not os.path.isdir(self.root):
            raise PortNotFoundError("drive %s does not exist (is the board's USB drive mounted?)"
                                    % self.root)
        impl = "circuitpython" if os.path.exists(os.path.join(self.root, "boot_out.txt")) else "unknown"
        self.info = BoardInfo({"implementation": impl, "platform": "drive", "sha256": True,
                               "cwd": self.root})
        return self.info

    def close(self):
        pass

    def _p(self, path):
        return os.path.join(self.root, *path.split("/"))

    def walk(self, path, hashes=True):
        base = self._p(path)
        out = {}
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames.sort()
            rel_dir = os.path.relpath(dirpath, base).replace(os.sep, "/")
            prefix = "" if rel_dir == "." else rel_dir + "/"
            for d in dirnames:
                out[prefix + d + "/"] = (-1, "")
            for fn in filenames:
                p = os.path.join(dirpath, fn)
                out[prefix + fn] = (os.path.getsize(p),
                                    image_manifest.sha256_file(p) if hashes else "")
        return out

    def read(self, path):
        try:
            with open(self._p(path), "rb") as f:
                return f.read()
        except FileNotFoundError:
            return None

    def hash_file(self, path):
        p = self._p(path)
        return image_manifest.sha256_file(p) if os.path.isfile(p) else None

    def write(self, path, data, progress=None):
        try:
            with open(self._p(path), "wb") as f:
                for i in range(0, len(data), 4096):
                    f.write(data[i:i + 4096])
                    if progress:
                        progress(min(i + 4096, len(data)), len(data))
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            raise FlashError("cannot write %s on the drive: %s" % (path, e)) from None

    def remove(self, files, dirs=()):
        for p in files:
            try:
                os.remove(self._p(p))
            except FileNotFoundError:
                pass
        for p in dirs:
            try:
                os.rmdir(self._p(p))
            except OSError:
                pass

    def makedirs(self, dirs):
        for d in dirs:
            os.makedirs(self._p(d), exist_ok=True)

    def replace(self, src, dst):
        os.replace(self._p(src), self._p(dst))
        if hasattr(os, "sync"):
            os.sync()

    def reset(self, mode="soft"):
        pass  # CircuitPython reloads by itself when files on its drive change


def _pupper_frames(data):
    """Whether ``data`` holds intact Pupper protocol frames (a running firmware)."""
    try:
        from protocol import wire
        return bool(wire.Decoder().feed(bytes(data)))
    except Exception:
        return False


def _available_ports_hint():
    try:
        from serial.tools import list_ports
        ports = sorted(p.device for p in list_ports.comports())
    except Exception:
        ports = []
    return "; available ports: %s" % ", ".join(ports) if ports else "; no serial ports found"


def open_board(port=None, drive=None, timeout_s=DEFAULT_TIMEOUT_S):
    """A connected SerialBoard (``port``) or DriveBoard (``drive``)."""
    if (port is None) == (drive is None):
        raise FlashError("give exactly one of port (MicroPython over serial) or drive "
                         "(CircuitPython USB drive)")
    board = SerialBoard(port, timeout_s) if port is not None else DriveBoard(drive)
    try:
        board.connect()
    except BaseException:
        board.close()
        raise
    return board
