"""The emulator: a plant, the firmware in the loop, and its host link, on one clock.

    emu = Emulator(scene="flat", seed=0, firmware="cpython", link="queue")
    robot = sdk_port.lockstep_client(emu)   # host_sdk.Pupper; its reads step the emulator
    scripts.StandController(stand_s=0.5).run(robot, 1.0)
    robot.close()                            # closes the emulator too

Clock modes:

- **lockstep** (``step`` / ``run_for``): simulated time. Each millisecond
  ``controller(emu)`` (if any: the emulator's own instruments, e.g. an energy meter), then
  ``firmware.tick(now_us)`` (reads feedback, sends commands), then ``plant.step()``. The
  host is the SDK client on ``sim_hil.sdk_port.LockstepTransport``, which runs the
  emulator as the client reads and waits. Same seed, same trace; as fast as the machine
  allows.
- **real time** (``start`` / ``stop``): a thread ticks at 1 kHz against
  ``time.perf_counter``; each tick's lateness is recorded (``realtime_stats``: median,
  p99, max, missed ticks, how far simulated time is behind wall time). The firmware still
  sees 1 ms steps of simulated time; a tick that could not run in its slot is counted as
  missed, not run twice, so simulated time falls behind wall time by 1 ms per missed
  tick (``lag_report`` words it for a user). The thread asks for the scheduling
  priority it can get (``raise_priority``: SCHED_FIFO, else a lower nice value) and
  says what it got (``realtime_stats()["priority"]``).

The firmware's time per tick is measured in both modes (wall time around
``Core.tick``; the MicroPython child times its own tick with ``time.ticks_us``) and kept
in ``stats()["firmware_tick_us"]``. Whether it also goes to the core (TELEMETRY.
``tick_us_max``, as on the board) is ``report_tick_time``: None (default) while the
real-time runner is going, not in lockstep, where a measured value would make TELEMETRY's
bytes (and so byte counts, CRCs and the positions serial faults hit) differ run to run;
True always (a lockstep run then stays deterministic in everything but that field as
long as no serial fault is injected toward the host); False never.

Firmware in the loop two ways: ``firmware="cpython"`` (``firmware_py.core.Core`` in this
process) or ``firmware="micropython"`` (the same core under the real MicroPython unix port,
``sim_hil.mp_firmware``); ``firmware="none"``: no firmware and no host link, only the motors
on their buses, for a firmware outside the emulator (``can`` a transport to an external bus,
``sim_hil.can_bridge``). Link: ``"pty"`` (a real serial device for any SDK script) or
``"queue"`` (in-process byte queues: the lockstep transport's, or a real-time client's).

Faults: ``emu.faults`` (``EmulatorFaults``) covers serial corruption and stopping the
host's command stream (link side) and passes motor/CAN faults to ``plant.faults``.
"""
import collections
import threading
import time

from firmware_py.boards._linux import (  # noqa: F401  (lag_report: re-exported)
    DurationLog, SlotPacer, lag_report, raise_priority)
from protocol import schema
from sim_hil import firmware_backends
from sim_hil.errors import SimError
from sim_hil.faults import EmulatorFaults
from sim_hil.host_serial import make_link

TICK_US = 1000
TICK_S = 1e-3
_perf_counter_ns = time.perf_counter_ns
FIRMWARE_KINDS = ("cpython", "micropython", "none")
LINK_KINDS = ("pty", "queue")
MODE_LOG_LENGTH = 10000


class EmulatorError(SimError):
    """Root of the errors raised by the emulator runner."""


def _mode_name(mode):
    try:
        return schema.MODE_NAMES[int(mode)]
    except (IndexError, TypeError, ValueError):
        return str(mode)


def status_names(status):
    """Names of the set TELEMETRY.status bits, e.g. ``["ARMED", "WATCHDOG"]``."""
    return [name for name, bit in schema.STATUS_BITS if int(status) & bit]


class Emulator:
    """Plant + firmware + host link on one clock (see the module docstring).

    ``plant`` may be passed in (else built from scene/seed/can/initial). ``calibrated``
    pre-loads the firmware's config store with the plant's mount offsets as zero offsets;
    ``store`` replaces that store. ``record`` keeps a per-tick trace (``trace``).
    ``mp_options`` are passed to ``MicroPythonFirmware`` (e.g. ``heapsize``); with
    ``direct_pty=True`` the MicroPython process reads and writes the pty master itself
    (``host_link_direct``; serial fault injection is then unavailable).
    ``mode_changes`` lists (tick, mode name, status word) at every change of mode or
    status (the latest ``MODE_LOG_LENGTH``). ``report_tick_time``: whether the measured
    firmware tick time goes to TELEMETRY.tick_us_max (None: in real-time runs only; see
    the module docstring).
    """

    def __init__(self, scene="flat", seed=0, can="direct", firmware="cpython", link="pty",
                 initial="lying", calibrated=True, store=None, record=False, plant=None,
                 mp_options=None, board=None, report_tick_time=None):
        if report_tick_time not in (None, True, False):
            raise EmulatorError("report_tick_time must be None, True or False, got %r"
                                % (report_tick_time,))
        if firmware not in FIRMWARE_KINDS:
            raise EmulatorError("firmware must be one of %s, got %r" % (
                "/".join(FIRMWARE_KINDS), firmware))
        if link not in LINK_KINDS:
            raise EmulatorError("link must be one of %s, got %r" % ("/".join(LINK_KINDS), link))
        self.scene = scene
        self.seed = int(seed)
        self.can_kind = can if isinstance(can, str) else getattr(can, "kind", "custom")
        self.firmware_kind = firmware
        self.lock = threading.RLock()
        self.clock = firmware_backends.SimClock()
        self.ticks = 0
        self.record = record
        self.trace = []
        self._closed = False
        self._thread = None
        self._stop = threading.Event()
        self._pacer = None                   # the real-time loop's SlotPacer (lateness)
        self._rt_start = None                # (wall s, simulated us) at the first slot
        self._rt_last_tick = None            # (wall s, simulated us) as the last tick began
        self._want_priority = False
        self._priority_set = None
        self._tick_times = DurationLog()    # the firmware's wall time per tick
        self._report_tick_time = report_tick_time
        self._reporting = False              # tick times go to the core now
        self.priority = None                 # what raise_priority obtained (real time)
        self.perf_counter = time.perf_counter   # the real-time loop's clock and sleep
        self.sleep = time.sleep                 # (replaceable, for tests of the loop)
        self._rt_error = None
        self.wall_s = 0.0
        self.started_at = None
        # (tick, mode name, status) at every change; bounded for long real-time sessions
        self.mode_changes = collections.deque(maxlen=MODE_LOG_LENGTH)
        self._last_mode_status = None
        self.plant = None
        self.link = None
        self.firmware = None
        self.host_link_direct = False
        try:
            if plant is None:
                from sim_hil.plant import Plant
                plant = Plant(scene=scene, seed=self.seed, can=can, initial=initial)
                if scene == "dyno":
                    # eleven parked C610s beside the actuator under test, so the firmware
                    # (which needs all twelve motors to ARM) can drive the dyno
                    from sim_hil.dyno_rig import DynoRig
                    plant = DynoRig(plant)
            self.plant = plant
            # no link with firmware "none": only the motors (driven by an external firmware)
            self.link = make_link(link, self.seed) if firmware != "none" else None
            if store is None:
                store = (firmware_backends.calibrated_store(plant.mount_offsets) if calibrated
                         else firmware_backends.MemoryStore())
            self.store = store
            if firmware == "cpython":
                self.firmware = firmware_backends.build_core(
                    plant, firmware_backends.HostStream(self.link), store=store,
                    board=board or "sim-cpython")
            elif firmware == "micropython":
                from sim_hil.mp_firmware import MicroPythonFirmware
                opts = dict(mp_options or {})
                if opts.pop("direct_pty", False):
                    if link != "pty":
                        raise EmulatorError("mp_options direct_pty needs link='pty', got %r"
                                            % (link,))
                    self.host_link_direct = True
                    opts["host_fd"] = self.link.fileno()
                self.firmware = MicroPythonFirmware(
                    plant.firmware_buses, self.link.firmware, imu=plant.imu, store=store,
                    board=board or "sim-micropython", **opts)
        except BaseException:
            self.close()
            raise
        self.faults = EmulatorFaults(self)
        self._in_process = firmware == "cpython"
        self._set_reporting(report_tick_time is True)

    # ---- properties ----------------------------------------------------------------
    @property
    def now_us(self):
        """Simulated time in microseconds (the clock the firmware ticks on)."""
        return self.clock.now_us

    @now_us.setter
    def now_us(self, value):
        self.clock.now_us = int(value)

    @property
    def serial_path(self):
        """The pty slave path (``/dev/pts/N``) for pyserial, or None for a queue link (or
        no firmware)."""
        return self.link.path if self.link is not None else None

    def can_ports(self):
        """The SLCAN pty paths of each bus (``[[can0 paths], [can1 paths]]``) when the
        buses are SLCAN ptys (``sim_hil.slcan.SlcanWire``), else None."""
        paths = getattr(getattr(self.plant, "_transport", None), "paths", None)
        if paths is None:
            return None
        from firmware_py import robot
        return [paths(b) for b in range(robot.NUM_BUSES)]

    @property
    def sim_time_s(self):
        return self.now_us * 1e-6

    @property
    def mode(self):
        return getattr(self.firmware, "mode", None)

    @property
    def mode_name(self):
        return _mode_name(self.mode)

    @property
    def status(self):
        return int(getattr(self.firmware, "status", 0) or 0)

    def _set_reporting(self, on):
        """Whether the measured tick time goes to the core (TELEMETRY.tick_us_max)."""
        self._reporting = bool(on)
        if not self._in_process and self.firmware is not None:
            self.firmware.report_tick_time = self._reporting   # the child reports it

    # ---- lockstep ------------------------------------------------------------------
    def step(self):
        """One millisecond: firmware tick at ``now_us`` (its wall time measured), then
        plant step."""
        with self.lock:
            clock = self.clock
            fw = self.firmware
            if fw is None:              # firmware "none": the motors only
                self.plant.step()
                clock.now_us += TICK_US
                self.ticks += 1
                return
            if self._in_process:
                t0 = _perf_counter_ns()
                fw.tick(clock.now_us)
                tick_us = (_perf_counter_ns() - t0) // 1000
                if self._reporting:
                    fw.report_tick_us(tick_us)
            else:
                fw.tick(clock.now_us)       # the child timed (and maybe reported) its tick
                tick_us = fw.last_tick_us
            self._tick_times.add(tick_us * 1e-6)
            self.plant.step()
            clock.now_us += TICK_US
            self.ticks += 1
            ms = (fw.mode, fw.status)
            if ms != self._last_mode_status:
                self._last_mode_status = ms
                self.mode_changes.append((self.ticks, _mode_name(ms[0]), int(ms[1] or 0)))
            if self.record:
                self._record()

    def _record(self):
        st = self.plant.state()
        self.trace.append((self.ticks, self.firmware.mode, int(self.firmware.status or 0),
                           tuple(float(x) for x in st.q), tuple(float(x) for x in st.base_pos)))

    def run_for(self, seconds, controller=None):
        """Lockstep for ``seconds`` of simulated time. Before each tick ``controller(emu)``
        is called; it may return True to stop early. Returns the number of ticks run."""
        n = int(round(float(seconds) / TICK_S))
        if n < 0:
            raise EmulatorError("run_for: seconds must be >= 0, got %r" % (seconds,))
        if self._thread is not None:
            raise EmulatorError("run_for: the real-time runner is going; stop() it first")
        t0 = time.perf_counter()
        done = 0
        try:
            for _ in range(n):
                if controller is not None and controller(self):
                    break
                self.step()
                done += 1
        finally:
            self.wall_s += time.perf_counter() - t0
        return done

    def run_until(self, predicate, timeout_s, controller=None):
        """Lockstep until ``predicate(emu)`` is true (checked before each tick) or
        ``timeout_s`` of simulated time passed; returns whether it became true."""
        state = {"ok": False}

        def ctl(emu):
            if predicate(emu):
                state["ok"] = True
                return True
            return controller(emu) if controller is not None else None
        self.run_for(timeout_s, ctl)
        if not state["ok"] and predicate(self):
            state["ok"] = True
        return state["ok"]

    # ---- real time -----------------------------------------------------------------
    def start(self, priority=True):
        """Run at 1 kHz against the wall clock in a background thread. With ``priority``
        the thread (and the MicroPython child) first ask for the best scheduling priority
        permitted (``raise_priority``); ``self.priority`` says what they got."""
        if self._thread is not None:
            return
        if self._closed:
            raise EmulatorError("start: the emulator is closed")
        self._stop.clear()
        self.started_at = time.monotonic()
        self._want_priority = bool(priority)
        self._priority_set = threading.Event()
        self._thread = threading.Thread(target=self._rt_loop, name="pupper-emulator",
                                        daemon=True)
        self._thread.start()
        self._priority_set.wait(5.0)    # so that self.priority is known when start returns

    def _priority_targets(self):
        """0 (this thread), the MicroPython child's pid if there is one, and the threads
        the CAN transport serves its buses with (``native_thread_ids()``: the SLCAN ptys'
        thread). Such a thread left at normal priority holds the GIL while the machine's
        other processes run, and the real-time thread waits for it (priority inversion:
        7-8 % of ticks missed on a loaded VM, 0.6 % with it raised too)."""
        targets = [0]
        pid = getattr(self.firmware, "pid", None)
        if pid is not None:
            targets.append(pid)
        ids = getattr(getattr(self.plant, "_transport", None), "native_thread_ids", None)
        if ids is not None:
            targets.extend(ids())
        return targets

    def _rt_loop(self):
        pacer = self._pacer = SlotPacer(TICK_S, self.perf_counter, self.sleep)
        stop = self._stop
        if self._want_priority:
            self.priority = raise_priority(self._priority_targets())
        else:
            self.priority = {"policy": "normal", "ok": False,
                             "note": "scheduling priority not raised (not asked for)"}
        if self._priority_set is not None:
            self._priority_set.set()
        if self._report_tick_time is None:
            self._set_reporting(True)
        start_wall = pacer.start()
        self._rt_start = (start_wall, self.clock.now_us)
        try:
            while not stop.is_set():
                now = pacer.wait()
                self._rt_last_tick = (now, self.clock.now_us)
                self.step()
        except BaseException as e:  # keep it for stop()/realtime_stats to report
            self._rt_error = e
        finally:
            if self._report_tick_time is None:
                self._set_reporting(False)
            self.wall_s += self.perf_counter() - start_wall

    @property
    def running(self):
        return self._thread is not None and self._thread.is_alive()

    @property
    def error(self):
        """The exception that ended the real-time thread, if any."""
        return self._rt_error

    def stop(self):
        """Stop the real-time thread (idempotent); returns ``realtime_stats()``."""
        t = self._thread
        if t is not None:
            self._stop.set()
            t.join(timeout=5.0)
            self._thread = None
        return self.realtime_stats()

    def lag_stats(self):
        """``ticks``, ``missed_ticks`` and ``behind_ms`` of ``realtime_stats`` without the
        percentiles: cheap enough to ask several times a second while running (sorting
        the lateness ring holds the GIL for milliseconds, which the real-time thread
        would wait for)."""
        pacer = self._pacer
        behind_ms = None
        if self._rt_start is not None and self._rt_last_tick is not None:
            wall0, sim0_us = self._rt_start
            wall, sim_us = self._rt_last_tick
            behind_ms = max(0.0, (wall - wall0) * 1e3 - (sim_us - sim0_us) * 1e-3)
        return {"ticks": pacer.lateness.count if pacer is not None else 0,
                "missed_ticks": pacer.missed if pacer is not None else 0,
                "behind_ms": behind_ms}

    def realtime_stats(self):
        """Lateness of real-time ticks: median/p99/max (us), ticks run, ``missed_ticks``
        (slots skipped because the loop was late by a period or more), ``behind_ms`` (how
        far simulated time trailed wall time, since ``start``, as the last tick began: 1 ms
        per missed tick plus that tick's lateness),
        ``priority`` (what ``raise_priority`` obtained) and, with the pty link, the frames
        dropped toward a host that reads too slowly."""
        pacer = self._pacer
        d = (pacer.lateness if pacer is not None else DurationLog(1)).summary()
        d.update(self.lag_stats())
        d["priority"] = self.priority
        if self.link is not None:
            d["frames_to_host_dropped"] = self.frames_to_host_dropped
        if self._rt_error is not None:
            d["error"] = repr(self._rt_error)
        return d

    def lag_report(self, previous_missed=0):
        """``lag_report(self.realtime_stats(), previous_missed)``: a line when ticks were
        missed since ``previous_missed``, else None."""
        return lag_report(self.realtime_stats(), previous_missed)

    @property
    def frames_to_host_dropped(self):
        """Firmware frames dropped whole because the host side had no room: by the
        emulator's link, or by the MicroPython child writing the pty itself."""
        n = self.link.counters.frames_to_host_dropped
        if self.host_link_direct:
            n += getattr(self.firmware, "host_frames_dropped", 0)
        return n

    # ---- reporting / lifetime -------------------------------------------------------
    def stats(self):
        """Everything measurable: time, link, CAN, firmware, faults."""
        d = {"sim_seconds": self.sim_time_s, "ticks": self.ticks,
             "wall_seconds": self.wall_s,
             "real_time_factor": (self.sim_time_s / self.wall_s) if self.wall_s > 0 else None,
             "firmware": self.firmware_kind, "can": self.can_kind, "scene": self.scene,
             "seed": self.seed, "mode": self.mode_name, "status": status_names(self.status),
             "link": self.link.stats() if self.link is not None else None,
             "firmware_tick_us": self._tick_times.summary(),
             "tick_time_reported": self._reporting}
        if self.host_link_direct:
            d["link"]["frames_to_host_dropped"] = self.frames_to_host_dropped
        try:
            d["can_stats"] = self.plant.can_stats()
        except Exception as e:  # a report must not fail on one missing part
            d["can_stats"] = {"error": repr(e)}
        if self.firmware_kind == "micropython":
            d["can_tx_refused"] = getattr(self.firmware, "can_tx_refused", 0)
        return d

    def close(self):
        """Stop the thread, the firmware (MicroPython process) and the link."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stop()
        finally:
            fw = self.firmware
            if fw is not None and hasattr(fw, "close"):
                try:
                    fw.close()
                except Exception:
                    pass
            if self.link is not None:
                self.link.close()
            plant_close = getattr(self.plant, "close", None)
            if plant_close is not None:
                try:
                    plant_close()
                except Exception:
                    pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---- the pose the lockstep scripts stand up to --------------------------------------------

def standing_pose():
    """The 12 joint angles (rad) of the default stance (``firmware_py.robot``), by IK."""
    from firmware_py import kinematics, robot
    q = []
    for leg, foot in enumerate(robot.default_stance()):
        q.extend(kinematics.leg_ik(leg, foot[0], foot[1], foot[2]))
    return [float(x) for x in q]
