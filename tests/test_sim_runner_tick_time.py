"""The firmware's real time per tick in the emulator (TELEMETRY.tick_us_max), and the
real-time loop's accounting: missed ticks, how far simulated time is behind, priority.

The real-time loop is driven by a fake clock here (``Emulator.perf_counter`` / ``sleep``),
so lateness and missed ticks are exact and nothing depends on this machine's timing; the
tick time itself is the real measurement and only its presence is checked.
"""
import errno
import os
import shutil
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from protocol import schema, wire  # noqa: E402
from sim_hil.runner import Emulator, EmulatorError, lag_report, raise_priority  # noqa: E402

HAVE_MP = shutil.which("micropython") is not None


def _telemetry(emu, seconds, stats=None):
    """Every TELEMETRY the SDK client decodes over the first ``seconds`` of lockstep (the
    handshake's included); closes the emulator."""
    from sim_hil.sdk_port import lockstep_client
    got = []
    with lockstep_client(emu) as robot:
        robot.on_telemetry(got.append)
        robot.transport.clock.sleep(seconds - emu.sim_time_s)
        robot.telemetry()           # take the last tick's frame
        if stats is not None:
            stats.update(emu.stats())
        return got


@pytest.mark.parametrize("firmware", ["cpython", pytest.param(
    "micropython", marks=pytest.mark.skipif(not HAVE_MP, reason="micropython not installed"))])
def test_tick_time_reaches_telemetry_when_asked(firmware):
    emu = Emulator(firmware=firmware, link="queue", seed=1, report_tick_time=True)
    stats = {}
    tele = _telemetry(emu, 0.2, stats)
    assert len(tele) > 10
    # a firmware tick takes some microseconds: measured, never 0 once reported
    assert all(m.tick_us_max > 0 for m in tele[1:]), [m.tick_us_max for m in tele[:20]]
    ft = stats["firmware_tick_us"]
    assert ft["ticks"] == 200 and stats["tick_time_reported"] is True
    # the telemetry reports the longest tick between frames: never above the longest seen
    assert max(m.tick_us_max for m in tele) <= ft["max_us"] + 1e-6
    assert 0 < ft["median_us"] <= ft["max_us"]


@pytest.mark.parametrize("firmware", ["cpython", pytest.param(
    "micropython", marks=pytest.mark.skipif(not HAVE_MP, reason="micropython not installed"))])
def test_lockstep_default_measures_but_keeps_telemetry_bit_exact(firmware):
    stats = {}
    tele = _telemetry(Emulator(firmware=firmware, link="queue", seed=1), 0.1, stats)
    assert tele and all(m.tick_us_max == 0 for m in tele)
    assert stats["firmware_tick_us"]["ticks"] == 100 and stats["firmware_tick_us"]["max_us"] > 0
    assert stats["tick_time_reported"] is False


def _run_reporting(seed):
    emu = Emulator(link="queue", seed=seed, record=True, report_tick_time=True)
    tele = _telemetry(emu, 0.3)
    return emu.trace[:300], tele


def test_reported_tick_time_is_the_only_difference_between_lockstep_runs():
    trace_a, tele_a = _run_reporting(4)
    trace_b, tele_b = _run_reporting(4)
    assert trace_a == trace_b
    assert len(tele_a) == len(tele_b) > 100

    def without_tick_time(m):
        d = {k: v.tolist() if hasattr(v, "tolist") else v for k, v in m.as_dict().items()}
        for k in ("tick_us_max", "rx_time", "rx_wall_ns", "age_s"):
            d.pop(k, None)
        return d
    assert [without_tick_time(m) for m in tele_a] == [without_tick_time(m) for m in tele_b]


@pytest.mark.parametrize("firmware", ["cpython", pytest.param(
    "micropython", marks=pytest.mark.skipif(not HAVE_MP, reason="micropython not installed"))])
def test_sdk_sees_the_tick_time_of_the_real_time_emulator(firmware):
    from _sim_runner_util import start
    emu, robot = start(firmware=firmware, initial="lying", seed=5)
    try:
        frames = [robot.telemetry(wait=True) for _ in range(20)]
    finally:
        robot.close()
        emu.close()
    # each frame carries the longest firmware tick since the previous one: never 0
    assert all(f.tick_us_max > 0 for f in frames), [f.tick_us_max for f in frames]


def test_bad_report_tick_time_is_refused():
    with pytest.raises(EmulatorError, match="report_tick_time must be None, True or False, "
                                            "got 'yes'"):
        Emulator(link="queue", report_tick_time="yes")


class _FakeTime:
    """A clock that moves only when slept on or when a tick 'takes' time."""

    def __init__(self):
        self.t = 100.0

    def perf_counter(self):
        return self.t

    def sleep(self, s):
        self.t += s if s > 0 else 20e-6      # sleep(0) yields: a little time passes


def _fake_rt_run(emu, step_s, ticks):
    """Run the real-time loop in this thread on a fake clock: tick i takes step_s(i)
    seconds; stops after ``ticks`` ticks. Returns the fake clock."""
    fake = _FakeTime()
    emu.perf_counter = fake.perf_counter
    emu.sleep = fake.sleep
    real_step = Emulator.step
    count = {"n": 0}
    seen = []

    def step():
        seen.append(emu._reporting)
        real_step(emu)
        fake.t += step_s(count["n"])
        count["n"] += 1
        if count["n"] >= ticks:
            emu._stop.set()
    emu.step = step
    emu._rt_loop()
    del emu.step
    return fake, seen


def _frames_to_host(emu):
    """The messages the firmware sent toward the host so far (the queue link's host end,
    decoded by the protocol's codec)."""
    return wire.Decoder().feed(emu.link.host.read_available())


def test_realtime_loop_counts_missed_ticks_and_how_far_behind():
    with Emulator(link="queue", seed=2) as emu:
        # tick 50 takes 5.3 ms: slot 51 is 4.3 ms late, so it and the next 3 are missed
        # and the loop goes on at slot 55 (0.3 ms late)
        fake, reporting = _fake_rt_run(emu, lambda i: 5.3e-3 if i == 50 else 0.2e-3, 120)
        st = emu.realtime_stats()
        lag = emu.lag_stats()                # the cheap subset the warnings poll
        tele_seen = _frames_to_host(emu)
    assert lag == {"ticks": st["ticks"], "missed_ticks": 4, "behind_ms": st["behind_ms"]}
    assert emu.error is None
    assert st["ticks"] == 120 and st["missed_ticks"] == 4
    assert 4.0 <= st["behind_ms"] < 4.1, st["behind_ms"]
    assert 4300 <= st["max_us"] < 4400      # slot 51's lateness (plus a yield or two)
    # reporting to the core is on while the real-time loop runs (default None), off after
    assert all(reporting) and emu._reporting is False
    assert tele_seen and {m.name for m in tele_seen} == {"TELEMETRY"}
    line = lag_report(st, 0)
    assert "simulated time is 4.0 ms behind wall time: 4 tick(s) missed (4 of 124 since " \
           "the start, 3.2 %)" in line and "overloaded" in line
    assert lag_report(st, 4) is None        # nothing new since 4 missed


def test_realtime_loop_reports_tick_time_in_telemetry():
    with Emulator(link="queue", seed=2) as emu:
        emu.link.host.write(wire.encode("HELLO", 1, proto_major=schema.PROTOCOL_MAJOR,
                                        proto_minor=schema.PROTOCOL_MINOR, session_id=7,
                                        schema_hash=schema.schema_hash()))
        _fake_rt_run(emu, lambda i: 0.2e-3, 100)
        got = [m.tick_us_max for m in _frames_to_host(emu) if m.name == "TELEMETRY"]
    assert len(got) > 10 and all(v > 0 for v in got[1:]), got[:10]


def test_realtime_stats_before_start_have_no_lag():
    with Emulator(link="queue") as emu:
        st = emu.realtime_stats()
    assert st["ticks"] == 0 and st["missed_ticks"] == 0 and st["behind_ms"] is None
    assert st["frames_to_host_dropped"] == 0


# ---- scheduling priority (mocked: never needs root, never changes this process) -------

class _FakeSched:
    def __init__(self, fifo_error=None, nice_error=None, nice_now=0):
        self.fifo_error = fifo_error
        self.nice_error = nice_error
        self.nice = {}
        self.nice_now = nice_now
        self.policy = {}

    def sched_setscheduler(self, pid, policy, param):
        if self.fifo_error and policy == os.SCHED_FIFO:
            raise self.fifo_error
        self.policy[pid] = (policy, param.sched_priority)

    def getpriority(self, which, pid):
        return self.nice.get(pid, self.nice_now)

    def setpriority(self, which, pid, value):
        if self.nice_error is not None and value < self.nice_now and (
                self.nice_error[0] is None or value < self.nice_error[0]):
            raise self.nice_error[1]
        self.nice[pid] = value


def _patch(monkeypatch, fake):
    monkeypatch.setattr(os, "sched_setscheduler", fake.sched_setscheduler)
    monkeypatch.setattr(os, "getpriority", fake.getpriority)
    monkeypatch.setattr(os, "setpriority", fake.setpriority)


def test_priority_fifo_when_permitted(monkeypatch):
    fake = _FakeSched()
    _patch(monkeypatch, fake)
    got = raise_priority([0, 1234])
    assert got["policy"] == "SCHED_FIFO" and got["ok"] and got["priority"] == 10
    assert fake.policy == {0: (os.SCHED_FIFO, 10), 1234: (os.SCHED_FIFO, 10)}
    assert "SCHED_FIFO 10" in got["note"]


def test_priority_falls_back_to_the_best_nice_permitted(monkeypatch):
    eperm = PermissionError(errno.EPERM, "Operation not permitted")
    # FIFO refused; nice below -5 refused (an RLIMIT_NICE of 25 would allow -5)
    fake = _FakeSched(fifo_error=eperm, nice_error=(-5, eperm))
    _patch(monkeypatch, fake)
    got = raise_priority([0])
    assert got["policy"] == "nice" and got["ok"] and got["nice"] == -5
    assert fake.nice == {0: -5} and fake.policy == {}
    assert "SCHED_FIFO 10: Operation not permitted" in got["note"]


def test_priority_says_when_it_gets_nothing(monkeypatch):
    eperm = PermissionError(errno.EPERM, "Operation not permitted")
    fake = _FakeSched(fifo_error=eperm, nice_error=(None, eperm))
    _patch(monkeypatch, fake)
    got = raise_priority([0])
    assert got["policy"] == "normal" and not got["ok"]
    assert fake.nice == {} and fake.policy == {}
    note = got["note"]
    assert note.startswith("could not raise the scheduling priority (SCHED_FIFO 10: "
                           "Operation not permitted; nice -10..-1: Operation not permitted)")
    assert "late or missed" in note and "CAP_SYS_NICE" in note


def test_priority_all_or_none_for_fifo(monkeypatch):
    class Partial(_FakeSched):
        def sched_setscheduler(self, pid, policy, param):
            if pid == 99 and policy == os.SCHED_FIFO:
                raise ProcessLookupError(errno.ESRCH, "No such process")
            self.policy[pid] = (policy, param.sched_priority)
    fake = Partial()
    _patch(monkeypatch, fake)
    got = raise_priority([0, 99])
    assert got["policy"] == "nice"                  # FIFO undone, nice used instead
    assert fake.policy[0] == (os.SCHED_OTHER, 0)
    assert fake.nice == {0: -10, 99: -10}


def test_start_records_the_priority_it_got(monkeypatch):
    eperm = PermissionError(errno.EPERM, "Operation not permitted")
    fake = _FakeSched(fifo_error=eperm, nice_error=(None, eperm))
    _patch(monkeypatch, fake)
    with Emulator(link="queue") as emu:
        emu.start()
        try:
            assert emu.priority["policy"] == "normal"
            assert emu.realtime_stats()["priority"]["note"].startswith(
                "could not raise the scheduling priority")
        finally:
            emu.stop()
        emu2_note = None
    with Emulator(link="queue") as emu2:
        emu2.start(priority=False)
        emu2.stop()
        emu2_note = emu2.priority["note"]
    assert "not asked for" in emu2_note and fake.policy == {}


def test_priority_also_for_the_transports_serving_threads(monkeypatch):
    """A CAN transport with threads of its own (the SLCAN ptys') gets them raised too."""
    fake = _FakeSched()
    _patch(monkeypatch, fake)
    with Emulator(link="queue") as emu:
        emu.plant._transport.native_thread_ids = lambda: [4321]
        assert emu._priority_targets() == [0, 4321]
        got = raise_priority(emu._priority_targets())
    assert got["policy"] == "SCHED_FIFO"
    assert fake.policy == {0: (os.SCHED_FIFO, 10), 4321: (os.SCHED_FIFO, 10)}


def test_the_slcan_wire_names_its_serving_thread():
    import threading

    from sim_hil.slcan import SlcanWire
    wire = SlcanWire(2, 1)
    try:
        ids = wire.native_thread_ids()
        alive = {t.native_id for t in threading.enumerate() if t.name == "pupper-slcan"}
        assert len(ids) == 1 and ids[0] in alive
    finally:
        wire.close()
