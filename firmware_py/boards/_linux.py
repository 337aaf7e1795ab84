# pupper-targets: cpython
"""What a firmware core run as a Linux process and the real-time emulator share (CPython).

- ``raise_priority``: the best scheduling priority permitted (SCHED_FIFO, else a lower nice
  value), with a note saying what was granted and, if nothing, how to allow it;
- ``SlotPacer``: fixed-rate slots against the wall clock (sleep to just before a slot,
  then yield until it starts), each slot's lateness and the period between slot starts
  recorded (``DurationLog``), slots skipped when the loop was a period or more late
  counted as missed, not run twice; ``lag_report`` words missed slots for a user;
- ``PtyClientWatch``: whether a client has a pty's slave open (inotify), the host link's
  ``connected()``;
- ``CanLog``: CAN traffic written with python-can's ``can.Logger`` (format by extension)
  by a child process, so formatting never takes the GIL from the 1 kHz loop (the
  emulator's ``--can-log`` and ``pupper firmware run --can-log``).

Users: ``sim_hil.runner`` (the real-time emulator), ``sim_hil.firmware_backends`` (its pty host) and
``firmware_py.boards.linux_python_can`` (``pupper firmware run``). Not part of any board
image (Linux and CPython only: ctypes, os.sched_*).
"""
import array
import ctypes
import ctypes.util
import errno
import math
import os
import stat
import struct
import time
import tty
import weakref

FIFO_PRIORITY = 10          # SCHED_FIFO priority asked for by the real-time thread
NICE_STEPS = (-10, -5, -1)  # nice values tried, best first, when SCHED_FIFO is refused
SPIN_S = 150e-6             # SlotPacer: sleep until this long before a slot, then yield


class DurationLog:
    """Durations (s) of the real-time loop's ticks or the firmware's: a ring of recent
    values plus count and maximum."""

    def __init__(self, capacity=120000):
        self.values = array.array("d", bytes(8 * capacity))
        self.capacity = capacity
        self.count = 0
        self.max_s = 0.0

    def add(self, seconds):
        self.values[self.count % self.capacity] = seconds
        self.count += 1
        if seconds > self.max_s:
            self.max_s = seconds

    def summary(self):
        """{"ticks", "median_us", "p99_us", "max_us", "window_ticks"} (None before any)."""
        n = min(self.count, self.capacity)
        vals = sorted(self.values[:n])
        if not vals:
            return {"ticks": 0, "median_us": None, "p99_us": None, "max_us": None,
                    "window_ticks": 0}
        return {"ticks": self.count,
                "median_us": vals[len(vals) // 2] * 1e6,
                "p99_us": vals[min(len(vals) - 1, int(math.ceil(0.99 * len(vals))) - 1)] * 1e6,
                "max_us": self.max_s * 1e6, "window_ticks": len(vals)}


class SlotPacer:
    """Fixed-rate slots of ``period_s`` against ``perf_counter`` (seconds).

    ``start()`` sets slot 0 at now; each ``wait()`` sleeps to just before the next slot
    (``sleep``; the kernel oversleeps by ~50-100 us), then yields (``sleep(0)``, which
    also releases the GIL for other threads) until it starts, and returns the time it
    started. Each slot's lateness goes to ``lateness`` and the time since the previous
    slot started to ``periods`` (``DurationLog``). A slot started a period or more late
    skips the slots it overlapped: they are counted in ``missed`` (a fixed-rate loop does
    not run them twice to catch up). ``perf_counter`` and ``sleep`` are replaceable (tests
    of a loop run on a fake clock)."""

    def __init__(self, period_s, perf_counter=time.perf_counter, sleep=time.sleep,
                 spin_s=SPIN_S, capacity=120000):
        self.period_s = float(period_s)
        self.perf_counter = perf_counter
        self.sleep = sleep
        self.spin_s = spin_s
        self.lateness = DurationLog(capacity)
        self.periods = DurationLog(capacity)
        self.missed = 0
        self.started_at = None
        self._k = 0
        self._last = None

    def start(self):
        """Slot 0 is now; returns the time."""
        self.started_at = self.perf_counter()
        self._k = 0
        self._last = None
        return self.started_at

    def wait(self):
        """Wait for the next slot; returns the time it started."""
        if self.started_at is None:
            self.start()
        period = self.period_s
        perf = self.perf_counter
        sleep = self.sleep
        target = self.started_at + self._k * period
        now = perf()
        if now < target - self.spin_s:
            sleep(target - now - self.spin_s)
            now = perf()
        while now < target:
            sleep(0)
            now = perf()
        late = now - target
        self.lateness.add(late)
        if self._last is not None:
            self.periods.add(now - self._last)
        self._last = now
        if late >= period:
            skip = int(late / period)
            self.missed += skip
            self._k += skip
        self._k += 1
        return now


def raise_priority(pids=(0,), fifo_priority=FIFO_PRIORITY, nice_steps=NICE_STEPS):
    """Give the threads/processes ``pids`` (0: the calling thread; Linux schedules threads
    one by one) the best scheduling priority permitted: SCHED_FIFO at ``fifo_priority``,
    else the lowest of ``nice_steps`` allowed. Never raises.

    Returns {"policy": "SCHED_FIFO" | "nice" | "normal", "priority" (FIFO) or "nice",
    "ok": bool, "note": text for a user}. Needs CAP_SYS_NICE or an rtprio/nice limit
    (``ulimit -r`` / ``-e``, /etc/security/limits.conf); without them it says so.
    """
    pids = list(pids)
    refused = []
    fifo = getattr(os, "SCHED_FIFO", None)
    if fifo is not None and hasattr(os, "sched_setscheduler"):
        try:
            prio = min(int(fifo_priority), os.sched_get_priority_max(fifo))
            done = []
            try:
                for pid in pids:
                    os.sched_setscheduler(pid, fifo, os.sched_param(prio))
                    done.append(pid)
            except OSError:
                for pid in done:    # all or none: back to the normal policy
                    try:
                        os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
                    except OSError:
                        pass
                raise
            return {"policy": "SCHED_FIFO", "priority": prio, "ok": True,
                    "note": "real-time priority: SCHED_FIFO %d" % prio}
        except OSError as e:
            refused.append("SCHED_FIFO %d: %s" % (fifo_priority, e.strerror or e))
    else:
        refused.append("SCHED_FIFO: not available here")
    if hasattr(os, "setpriority"):
        err = None
        for nice in sorted(nice_steps):
            try:
                for pid in pids:
                    if os.getpriority(os.PRIO_PROCESS, pid) > nice:
                        os.setpriority(os.PRIO_PROCESS, pid, nice)
                got = os.getpriority(os.PRIO_PROCESS, pids[0]) if pids else nice
                return {"policy": "nice", "nice": got, "ok": True,
                        "note": "scheduling priority: nice %d (SCHED_FIFO refused: %s)"
                                % (got, "; ".join(refused))}
            except OSError as e:
                err = e
        refused.append("nice %d..%d: %s" % (min(nice_steps), max(nice_steps),
                                             err.strerror or err) if err
                       else "nice: no value to try")
    return {"policy": "normal", "ok": False,
            "note": "could not raise the scheduling priority (%s): ticks will be late or "
                    "missed when other processes load the CPU; allow it with CAP_SYS_NICE "
                    "or an rtprio limit (ulimit -r)" % "; ".join(refused)}


def lag_report(stats, previous_missed=0, who="the emulator"):
    """A line for a user when a real-time loop missed ticks since ``previous_missed``
    (``stats``: the emulator's ``realtime_stats()``, or ``pupper firmware run``'s; with
    ``behind_ms``, how far simulated time trails wall time, the line starts with it),
    else None. ``who`` names the loop that did not get the CPU."""
    missed = stats.get("missed_ticks") or 0
    if missed <= previous_missed:
        return None
    ticks = stats.get("ticks") or 0
    behind = stats.get("behind_ms")
    head = "" if behind is None else "simulated time is %.1f ms behind wall time: " % behind
    return ("%s%d tick(s) missed (%d of %d since the start, %.1f %%), %s did not get the "
            "CPU in time (machine overloaded?)" % (head, missed - previous_missed, missed,
                                                   ticks + missed,
                                                   100.0 * missed / max(1, ticks + missed),
                                                   who))


_IN_OPEN = 0x20
_IN_CLOSE_WRITE = 0x08
_IN_CLOSE_NOWRITE = 0x10
_IN_Q_OVERFLOW = 0x4000
_IN_IGNORED = 0x8000
_EVENT = struct.Struct("iIII")       # wd, mask, cookie, name length (then the name)


def _inotify():
    """libc's inotify_init1 / inotify_add_watch through ctypes, or None (not Linux)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        init = libc.inotify_init1
        add = libc.inotify_add_watch
    except (OSError, AttributeError):
        return None
    add.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_uint32)
    return init, add


class PtyClientWatch:
    """Whether a client has a pty's slave open, from inotify open/close events on its path.

    The emulator keeps its own slave descriptor (opened before the watch, so not counted)
    and the master never sees the client come and go; inotify reports every open and
    every last close of an open file description of the path, by any process (also a
    killed one). ``connected()`` answers True while a client has it open and False when
    none has, and False at least once after a close even if another client has opened it
    since; None when the events cannot be followed (queue overflow, watch gone). One
    non-blocking read per call. ``available`` is False where inotify is missing."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self.clients = 0
        self.opens = 0
        self.closes = 0
        self._closed_since = False
        self._lost = False
        self._fd = -1
        calls = _inotify()
        if calls is None:
            return
        init, add = calls
        fd = init(os.O_NONBLOCK | os.O_CLOEXEC)
        if fd < 0:
            return
        if add(fd, self.path.encode(), _IN_OPEN | _IN_CLOSE_WRITE | _IN_CLOSE_NOWRITE) < 0:
            os.close(fd)
            return
        self._fd = fd
        self._finalizer = weakref.finalize(self, os.close, fd)

    @property
    def available(self):
        return self._fd >= 0

    def _drain(self):
        while True:
            try:
                data = os.read(self._fd, 4096)
            except BlockingIOError:
                return
            except OSError:
                self._lost = True
                return
            if not data:
                return
            k = 0
            while k + _EVENT.size <= len(data):
                _wd, mask, _cookie, n = _EVENT.unpack_from(data, k)
                k += _EVENT.size + n
                if mask & _IN_OPEN:
                    self.opens += 1
                    self.clients += 1
                if mask & (_IN_CLOSE_WRITE | _IN_CLOSE_NOWRITE):
                    self.closes += 1
                    self.clients = max(0, self.clients - 1)
                    self._closed_since = True
                if mask & (_IN_Q_OVERFLOW | _IN_IGNORED):
                    self._lost = True

    def connected(self):
        if self._fd < 0:
            return None
        self._drain()
        if self._lost:
            return None
        if self._closed_since:
            self._closed_since = False
            return False
        return self.clients > 0

    def close(self):
        if self._fd >= 0:
            self._finalizer()
            self._fd = -1


class CanLogError(Exception):
    """``CanLog`` could not open its file (says which and why)."""


class CanLog:
    """python-can's writer for ``path`` (``can.Logger``: format by extension) in a child
    process (``python -m firmware_py.boards._linux --log-child PATH``): formatting thousands of
    frames a second in this process would take the GIL from the 1 kHz loop (the
    emulator's, or ``pupper firmware run``'s). A plain child
    process, not multiprocessing's spawn, which would re-run a user's script that has no
    ``__main__`` guard. ``add(timestamp_s, bus, frames, is_rx)`` queues (can_id, data)
    frames; a feeder thread hands them to the child every ``BATCH_S`` (length-prefixed
    marshal batches on its stdin); ``close()`` waits until everything is written and the
    file closed (``frames_queued``; after ``close``, ``frames``: frames written, ``error``:
    what went wrong, if anything)."""

    BATCH_S = 0.02

    def __init__(self, path):
        import queue
        import subprocess
        import sys
        import threading
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p or os.getcwd() for p in sys.path)
        self.path = path
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_py.boards._linux", "--log-child", path],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        ready = self._proc.stdout.readline().decode().strip()
        if ready != "ok":
            self._proc.wait(10.0)
            raise CanLogError("--can-log %r: %s" % (
                path, ready or "the log process ended at once"))
        self._queue = queue.SimpleQueue()
        self.frames_queued = 0
        self.frames = 0
        self.error = None
        self._thread = threading.Thread(target=self._feed, name="pupper-can-log-feed",
                                        daemon=True)
        self._thread.start()

    def add(self, timestamp_s, bus, frames, is_rx):
        if frames:
            self._queue.put((timestamp_s, bus, frames, is_rx))
            self.frames_queued += len(frames)

    def _feed(self):
        import marshal
        import queue
        q = self._queue
        out = self._proc.stdin
        while True:
            batch = [q.get()]
            while True:
                try:
                    batch.append(q.get_nowait())
                except queue.Empty:
                    break
            end = batch[-1] is None
            if end:
                batch.pop()
            try:
                if batch:
                    data = marshal.dumps(batch)
                    out.write(struct.pack("<I", len(data)) + data)
                if end:
                    out.write(struct.pack("<I", 0))
                out.flush()
            except OSError as e:        # the child died: reported by close()
                self.error = "the log process ended early: %s" % e
                return
            if end:
                return
            time.sleep(self.BATCH_S)

    def close(self):
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(30.0)
        self._thread = None
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        done = self._proc.stdout.readline().decode().split(None, 2)
        self._proc.wait(30.0)
        if len(done) >= 2 and done[0] == "done":
            self.frames = int(done[1])
            if len(done) > 2:
                self.error = done[2].strip()
        elif self.error is None:
            self.error = "the log process ended without its count"


def _log_child(path, inp, out):
    """The log process: open ``can.Logger(path)``, say "ok" (or why not), then write the
    batches that come until an empty one; answer "done N [error]"."""
    import marshal

    import can
    try:
        writer = can.Logger(path)
    except Exception as e:          # (any reason the file cannot be written, said once)
        out.write(("%s: %s\n" % (type(e).__name__, e)).encode())
        out.flush()
        return 1
    out.write(b"ok\n")
    out.flush()
    message = can.Message
    n = 0
    error = ""
    try:
        while True:
            head = inp.read(4)
            if len(head) < 4:
                break
            size = struct.unpack("<I", head)[0]
            if not size:
                break
            for ts, bus, frames, is_rx in marshal.loads(inp.read(size)):
                for can_id, payload in frames:
                    writer.on_message_received(message(
                        timestamp=ts, arbitration_id=can_id, is_extended_id=False,
                        data=payload, dlc=len(payload), channel=bus, is_rx=is_rx))
                    n += 1
    except Exception as e:           # a full disk: reported by close(), the emulator goes on
        error = " %s: %s" % (type(e).__name__, e)
    finally:
        writer.stop()
    out.write(("done %d%s\n" % (n, error.replace("\n", " "))).encode())
    out.flush()
    return 0


if __name__ == "__main__":
    import sys
    if len(sys.argv) != 3 or sys.argv[1] != "--log-child":
        sys.exit("usage: python -m firmware_py.boards._linux --log-child PATH (started by CanLog)")
    sys.exit(_log_child(sys.argv[2], sys.stdin.buffer, sys.stdout.buffer))


def open_raw_pty():
    """A pty for a serial endpoint: (master, slave, path). The slave is raw and mode 0600
    and stays open with the caller (so clients can come and go); the master is
    non-blocking. Both are closed if setting them up fails."""
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        path = os.ttyname(slave)
        os.chmod(path, stat.S_IRUSR | stat.S_IWUSR)
        os.set_blocking(master, False)
    except Exception:
        os.close(master)
        os.close(slave)
        raise
    return master, slave, path


def write_pty_master(fd, data):
    """``os.write`` to a non-blocking pty master: the bytes it took, 0 when it is full or
    no client has the slave open (EAGAIN, EIO); other errors raise."""
    try:
        return os.write(fd, data)
    except (BlockingIOError, InterruptedError):
        return 0
    except OSError as e:
        if e.errno in (errno.EAGAIN, errno.EIO):
            return 0
        raise
