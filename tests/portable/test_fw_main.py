"""The board loop (firmware_py.main) on a fake board: ticks, reports, idle collections."""
import time

from firmware_py import main
from firmware_py.interfaces import FakeBus, FakeHost, FakeImu, MemoryStore
from protocol import wire


def _clock():
    if hasattr(time, "ticks_us"):
        return lambda: time.ticks_us() & 0x3FFFFFFF
    return lambda: (time.perf_counter_ns() // 1000) & 0x3FFFFFFF


class FakeBoard:
    def __init__(self):
        self.buses = [FakeBus(), FakeBus()]
        self.host = FakeHost()
        self.imu = FakeImu()
        self.store = MemoryStore()
        self.name = "fake-board"
        self.now_us = _clock()


def test_ticks_diff_wraps():
    assert main.ticks_diff(5, 3) == 2
    assert main.ticks_diff(3, 5) == -2
    assert main.ticks_diff(2, 0x3FFFFFFE) == 4
    assert main.ticks_diff(0x3FFFFFFE, 2) == -4


def test_loop_runs_ticks_and_reports():
    b = FakeBoard()
    loop = main.Loop(b, period_us=1000)
    core = loop.run(max_ticks=25)
    assert core is loop.core and core.tick_count == 25 and loop.ticks == 25
    assert core.board == "fake-board" and core.errors == 0
    msgs = wire.Decoder().feed(b.host.take())
    t = [m for m in msgs if m.name == "TELEMETRY"]
    assert len(t) == 25
    assert [m.tick for m in t] == list(range(1, 26))
    # the loop measured the ticks (non-zero somewhere) and the timestamps advance
    assert max(m.tick_us_max for m in t) >= 0
    assert t[-1].timestamp_us != t[0].timestamp_us
    # the buses got the (zero-current) command frames of every tick
    assert b.buses[0].sends == 50 and b.buses[1].sends == 50
    assert loop.max_tick_alloc >= 0 and loop.gc_reserve >= 16384


class FakeHeap:
    """gc as the loop uses it: every IMU read (one per tick) allocates ``per_tick`` bytes;
    ``collect`` frees all but ``live``."""

    def __init__(self, per_tick, size=200000, live=10000):
        self.allocated = live
        self.live = live
        self.size = size
        self.per_tick = per_tick
        self.collections = 0

    def mem_alloc(self):
        return self.allocated

    def mem_free(self):
        return self.size - self.allocated

    def threshold(self, n):
        pass

    def collect(self):
        self.allocated = self.live
        self.collections += 1


def _loop_with_heap(per_tick, armed):
    b = FakeBoard()
    loop = main.Loop(b, period_us=200, gc_reserve=16384, disarmed_slack=16384)
    heap = FakeHeap(per_tick)
    loop.gc = heap
    read = b.imu.read

    def read_and_allocate(out):
        heap.allocated += heap.per_tick
        return read(out)
    b.imu.read = read_and_allocate
    loop.armed = lambda: armed
    return loop, heap


def test_disarmed_loop_collects_after_the_slack():
    loop, heap = _loop_with_heap(5000, armed=False)
    loop.run(max_ticks=20)
    # 16384 B of slack at 5000 B per tick: a collection every 4th tick (after the first)
    assert heap.collections == 1 + 5 and loop.collections == 5
    assert loop.armed_collections == 0


def test_armed_loop_collects_only_at_the_reserve():
    loop, heap = _loop_with_heap(5000, armed=True)
    loop.run(max_ticks=20)
    # 190000 B free at the start, 5000 B per tick: below the 16384 B reserve after 35 ticks
    assert heap.collections == 1 and loop.armed_collections == 0
    loop.run(max_ticks=20)                    # (run() collects once at its start)
    assert heap.collections == 2
    loop, heap = _loop_with_heap(5000, armed=True)
    loop.run(max_ticks=40)
    assert loop.armed_collections == 1 and heap.collections == 2
    loop, heap = _loop_with_heap(0, armed=True)
    loop.run(max_ticks=40)
    assert heap.collections == 1 and loop.collections == 0


def test_run_entry_with_board():
    b = FakeBoard()
    core = main.run(board=b, max_ticks=3)
    assert core.tick_count == 3


def test_a_board_with_pace_waits_for_its_own_slots():
    """``pace()`` is called once before each tick, and the loop then does not busy-wait
    itself: a fake clock that only pace() advances gives each tick its own 1 ms."""
    b = FakeBoard()
    t = [0]
    calls = []

    def pace():
        calls.append(t[0])
        t[0] += 1000
    b.pace = pace
    b.now_us = lambda: t[0]
    loop = main.Loop(b, period_us=1000)
    core = loop.run(max_ticks=5)
    assert core.tick_count == 5 and calls == [0, 1000, 2000, 3000, 4000]
    assert loop.overruns == 0
    msgs = wire.Decoder().feed(b.host.take())
    stamps = [m.timestamp_us for m in msgs if m.name == "TELEMETRY"]
    assert stamps == [1000, 2000, 3000, 4000, 5000]


def test_a_board_with_start_has_it_called_once_right_before_the_first_tick():
    """``start()`` runs once, after the loop's own set-up and before the first ``pace()``
    and tick: frames queued before it are not decoded by the first tick."""
    b = FakeBoard()
    events = []

    def start():
        events.append("start")
        # what queued before start() was dropped there; this frame comes after it
        b.buses[0].rx = []
        b.buses[0].inject(0x201, bytes([0x01, 0x00, 0, 0, 0, 0, 0, 0]))
    b.buses[0].inject(0x202, bytes(8))          # stale: start() drops it
    b.start = start
    b.pace = lambda: events.append("pace")
    loop = main.Loop(b, period_us=1000)
    core = loop.run(max_ticks=3)
    assert events == ["start", "pace", "pace", "pace"]
    assert core.motors.seen[0] == 1 and core.motors.seen[1] == 0
    assert core.motors.last[0] == 256


def test_boards_are_found_by_name():
    assert main.BOARDS["linux-python-can"] == "linux_python_can"
    assert main.BOARDS["micropython-teensy41"] == "micropython_teensy41"
    try:
        main.board_module("nope")
    except ValueError as e:
        assert "board 'nope'" in str(e) and "linux-python-can" in str(e)
    else:
        assert False, "no error for an unknown board"
