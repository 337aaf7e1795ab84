"""Board entry point: wire a board backend to the core and run the 1 kHz loop (portable).

``pupper flash`` installs a loader whose entry is ``firmware_py.main:run``; ``run()`` with
no argument opens the board of the running interpreter (``firmware_py.boards.
micropython_teensy41`` or ``circuitpython_teensy41``, the only modules that import
``machine`` / ``canio`` / ``usb_cdc``) and never returns.

The loop, per period (1000 us): ``core.tick(now)`` -> report its duration to the core
(TELEMETRY.tick_us_max) -> in the idle rest of the period, the garbage collector by the
armed state -> busy-wait for the next deadline. A tick that overruns its period moves the
deadline instead of bursting to catch up (``Loop.overruns``).

Garbage collection (a ``gc.collect()`` takes about 1.1-1.2 M instructions on the
Cortex-M7, some 3 ms: three ticks): never inside a tick (``gc.threshold(-1)``, and the
heap is kept from running out), and while the robot is armed only as a last resort.
Disarmed, the loop collects whenever more than ``disarmed_slack`` bytes were allocated
since the last collection, so a session arms with a nearly empty heap. Armed, it
collects only when less than ``gc_reserve`` bytes are free (three times the largest
allocation of a tick seen, at least 16 KiB; counted in ``armed_collections``). With the C
kernels the armed tick allocates nothing on its normal path (a decoded host command
aside), so the heap lasts far longer than a session; on a stock build (the Python
references, several KB per tick) the reserve rule collects every few dozen ticks.
A board with a ``pace()`` method waits for its own slots instead of the busy-wait
(``linux_python_can``: sleep, then yield, lateness recorded), called before each tick.
A board with a ``start()`` method has it called once, after the collector ran and right
before the first tick (``linux_python_can``: discard the frames that queued while the
process started).

Boards are found by name in ``BOARDS`` (``open_board(name, **options)``), imported on
first use.

A KeyboardInterrupt (the Teensy USB host raises it on ``pupper flash``'s escape sequence)
ends ``run`` after zero current has been sent on every bus.
"""
import gc
import sys

from firmware_py import c610
from firmware_py.core import Core

PERIOD_US = 1000
_MASK = 0x3FFFFFFF
_HALF = 0x20000000


def ticks_diff(a, b):
    """a - b for microsecond counters wrapping at 2^30."""
    d = (a - b) & _MASK
    if d >= _HALF:
        d -= _MASK + 1
    return d


def _large():
    return 1 << 30


def _zero():
    return 0


# board name -> module in firmware_py.boards with open_board(**options)
BOARDS = {
    "micropython-teensy41": "micropython_teensy41",
    "circuitpython-teensy41": "circuitpython_teensy41",
    "linux-python-can": "linux_python_can",
}


def board_module(name):
    """The backend module of board ``name`` (a key of ``BOARDS``), imported now."""
    mod = BOARDS.get(name)
    if mod is None:
        raise ValueError("board %r: known boards are %s" % (name, ", ".join(sorted(BOARDS))))
    package = __import__("firmware_py.boards." + mod)
    return getattr(package.boards, mod)


def open_board(name, **options):
    """Board ``name`` opened with ``options`` (its module's ``open_board``)."""
    return board_module(name).open_board(**options)


def default_board(**options):
    """The board backend of the running interpreter, opened with ``options``."""
    if sys.implementation.name == "circuitpython":
        return open_board("circuitpython-teensy41", **options)
    return open_board("micropython-teensy41", **options)


class Loop:
    """The fixed-rate loop around one core (``board``: buses, host, imu, store, name,
    now_us())."""

    def __init__(self, board, period_us=PERIOD_US, gc_reserve=16384, disarmed_slack=16384):
        self.board = board
        self.period_us = period_us
        self.core = Core(board.buses, board.host, imu=board.imu, store=board.store,
                         board=board.name)
        self.gc_reserve = gc_reserve
        self.disarmed_slack = disarmed_slack
        self.ticks = 0
        self.overruns = 0
        self.collections = 0
        self.armed_collections = 0
        self.max_tick_alloc = 0
        self.gc = gc                  # (the heap interface: tests give a fake)

    def run(self, max_ticks=None):
        now = self.board.now_us
        core = self.core
        period = self.period_us
        heap = self.gc
        mem_free = getattr(heap, "mem_free", None)     # CPython: no heap accounting
        mem_alloc = getattr(heap, "mem_alloc", None)
        if mem_free is None or mem_alloc is None:
            mem_free = _large
            mem_alloc = _zero
        try:
            heap.threshold(-1)        # no collection triggered by allocation volume
        except (AttributeError, ValueError, TypeError):
            pass
        heap.collect()
        freeze = getattr(heap, "freeze", None)   # CPython: what exists now is never scanned
        if freeze is not None:
            freeze()
        live = mem_alloc()
        armed = self.armed
        pace = getattr(self.board, "pace", None)
        start = getattr(self.board, "start", None)
        if start is not None:
            start()                   # last, right before the first tick
        deadline = now()
        n = 0
        while max_ticks is None or n < max_ticks:
            if pace is not None:
                pace()
            a0 = mem_alloc()
            t0 = now()
            core.tick(t0)
            core.report_tick_us(ticks_diff(now(), t0))
            used = mem_alloc() - a0
            if used > self.max_tick_alloc:
                self.max_tick_alloc = used
                if 3 * used > self.gc_reserve:
                    self.gc_reserve = 3 * used
            n += 1
            self.ticks = n
            if armed():
                collect = mem_free() < self.gc_reserve
                if collect:
                    self.armed_collections += 1
            else:
                collect = mem_alloc() - live > self.disarmed_slack
            if collect:
                heap.collect()
                live = mem_alloc()
                self.collections += 1
            if pace is not None:
                continue
            deadline = (deadline + period) & _MASK
            if ticks_diff(now(), deadline) > period:
                deadline = now()
                self.overruns += 1
            else:
                while ticks_diff(deadline, now()) > 0:
                    pass
        return core

    def armed(self):
        """Is the robot armed (the collection rule's question)?"""
        return self.core.safety.armed

    def stop_motors(self):
        """Send zero current to every ESC (what the core sends when disarmed)."""
        zero = c610.pack_command(0, 0, 0, 0)
        for bus in self.board.buses:
            for can_id in (c610.CMD_ID_LOW, c610.CMD_ID_HIGH):
                try:
                    bus.send(can_id, zero)
                except Exception:
                    pass


def run(board=None, period_us=PERIOD_US, max_ticks=None, **options):
    """Run the firmware on ``board`` (default: this interpreter's Teensy backend, opened
    with ``options``); returns the core after ``max_ticks`` ticks (never, by default)."""
    if board is None:
        board = default_board(**options)
    loop = Loop(board, period_us)
    try:
        return loop.run(max_ticks)
    except KeyboardInterrupt:
        loop.stop_motors()
        raise
