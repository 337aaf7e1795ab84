"""The qemu Cortex-M7 board: the ``qemu-m7-image`` under ``qemu-system-arm -machine
mps2-an500``, its UART on pipes, driven through the raw REPL."""
import os
import shutil
import subprocess
import time

from host_sdk.errors import PupperError

QEMU_MACHINE = "mps2-an500"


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
