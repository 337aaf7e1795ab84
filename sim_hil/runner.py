"""The emulator: a plant, the firmware in the loop, and its host link, on one clock.

    emu = Emulator(scene="flat", seed=0, firmware="cpython", link="queue")
    host = emu.host                      # LockstepHost on the queue link
    host.hello()
    emu.run_for(0.5, controller)         # lockstep: per 1 ms controller(emu), tick, step
    emu.close()

Clock modes:

- **lockstep** (``step`` / ``run_for``): simulated time. Each millisecond the host side
  acts (``controller(emu)``), then ``firmware.tick(now_us)`` (reads feedback, sends
  commands), then ``plant.step()``. Same seed, same trace; as fast as the machine allows.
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
``"queue"`` (in-process, with ``emu.host`` for synchronous lockstep driving).

Faults: ``emu.faults`` (``EmulatorFaults``) covers serial corruption and stopping the
host's command stream (link side) and passes motor/CAN faults to ``plant.faults``.
"""
import collections
import threading
import time

from firmware_py.boards._linux import (  # noqa: F401  (lag_report: re-exported)
    DurationLog, SlotPacer, lag_report, raise_priority)
from protocol import framing, schema, wire
from sim_hil import kernels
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


_TELEMETRY = wire.codec("TELEMETRY")
_TELEMETRY_LEN = _TELEMETRY.size + framing.OVERHEAD     # an unstuffed TELEMETRY frame body


def _telemetry_f32(codec):
    """(start, end): the bytes of a frame body of ``codec`` that hold all its float fields
    (the NaN/inf test of ``kernels.frame_body``); None unless they are one run of float32
    (``codec.f32_runs`` covers every float field, and is None with a float64 among them)."""
    runs = codec.f32_runs
    return runs[0] if runs is not None and len(runs) == 1 else None


_TELEMETRY_F32 = _telemetry_f32(_TELEMETRY)


class LockstepHost:
    """A synchronous host for lockstep runs, straight on the portable protocol codec.

    The SDK client blocks on replies, which in lockstep only come when the emulator steps;
    this host never blocks: ``send``/``request`` queue a frame and return its seq, ``poll``
    (called by ``Emulator.run_for`` before each tick) decodes what the firmware sent.
    ``port`` is any pyserial-like object (``QueueSerial`` with timeout 0 is the usual one).

    ``telemetry`` is the newest TELEMETRY message. A poll that brings exactly one whole,
    intact TELEMETRY frame (the usual tick) checks it (CRC, length, NaN/inf: the decoder's
    counters stay exact) and keeps its bytes; they are decoded when ``telemetry`` is read,
    so telemetry superseded unread costs no decoding. With ``on_message`` set, every message
    is decoded as it arrives.
    """

    def __init__(self, port):
        self.port = port      # read only what in_waiting says is there: never blocks
        self.decoder = wire.Decoder()
        self.seq = 0
        self._telemetry = None
        self._telemetry_body = None     # checked, not yet decoded (see the class doc)
        self.telemetry_count = 0
        self.hello_ack = None
        self.replies = {}
        self.nacks = []
        self.faults = []
        self.counts = {}
        self.on_message = None
        self._codecs = {}
        # QueueSerial.read_available: everything waiting in one call (else in_waiting+read)
        self._take = getattr(port, "read_available", None)
        self._frame_body = kernels.frame_body

    @property
    def telemetry(self):
        """The newest TELEMETRY (a decoded message), or None before the first."""
        body = self._telemetry_body
        if body is not None:
            self._telemetry = _TELEMETRY.decode_body(body)
            self._telemetry_body = None
        return self._telemetry

    @telemetry.setter
    def telemetry(self, msg):
        self._telemetry = msg
        self._telemetry_body = None

    def _next_seq(self):
        self.seq = (self.seq + 1) & 0xFFFF
        return self.seq

    def send(self, name, **fields):
        """Encode and write message ``name``; returns its seq."""
        seq = self._next_seq()
        self.port.write(wire.encode(name, seq, **fields))
        return seq

    def send_values(self, name, values):
        """Like ``send`` with a flat value list in wire order (the fast path)."""
        c = self._codecs.get(name)
        if c is None:
            c = self._codecs[name] = wire.codec(name)
        seq = self._next_seq()
        self.port.write(wire.encode_values(c, seq, values))
        return seq

    def send_command(self, command):
        """Send an SDK command object (anything with ``to_wire() -> (name, fields)``, e.g.
        ``host_sdk.JointPDCommand``); returns its seq."""
        name, fields = command.to_wire()
        return self.send(name, **fields)

    def hello(self, session_id=0x5EED):
        return self.send("HELLO", proto_major=schema.PROTOCOL_MAJOR,
                         proto_minor=schema.PROTOCOL_MINOR, session_id=session_id,
                         schema_hash=schema.schema_hash())

    def joint_pd(self, q_ref, kp, kd, dq_ref=None, tau_ff=None):
        """Send a JOINT_PD_COMMAND (12 values each; scalars kp/kd are broadcast)."""
        n = schema.NUM_JOINTS
        kp = [float(kp)] * n if not hasattr(kp, "__len__") else list(kp)
        kd = [float(kd)] * n if not hasattr(kd, "__len__") else list(kd)
        dq_ref = [0.0] * n if dq_ref is None else list(dq_ref)
        tau_ff = [0.0] * n if tau_ff is None else list(tau_ff)
        return self.send_values("JOINT_PD_COMMAND", list(q_ref) + dq_ref + kp + kd + tau_ff)

    def result(self, seq):
        """``("ACK", msg)``, ``("NACK", msg)`` or None (not answered yet) for request seq."""
        return self.replies.get(seq)

    def poll(self):
        """Read and dispatch everything the firmware sent; returns the messages."""
        port = self.port
        take = self._take
        if take is not None:
            data = take()
            if not data:
                return ()
        else:
            n = getattr(port, "in_waiting", 0)
            if not n:
                return ()
            data = port.read(n)
        if (data[0] == 0x7E and self.on_message is None and data[1] == _TELEMETRY.id
                and _TELEMETRY_F32 is not None and self._telemetry_only(data)):
            return _LAZY_TELEMETRY
        msgs = self.decoder.feed(data)
        counts = self.counts
        for m in msgs:
            name = m.name
            counts[name] = counts.get(name, 0) + 1
            if name == "TELEMETRY":
                self._telemetry = m
                self._telemetry_body = None
                self.telemetry_count += 1
            elif name == "ACK":
                self.replies[m.ack_seq] = ("ACK", m)
            elif name == "NACK":
                self.replies[m.ack_seq] = ("NACK", m)
                self.nacks.append(m)
            elif name == "FAULT":
                self.faults.append(m)
            elif name == "HELLO_ACK":
                self.hello_ack = m
            elif name in ("CONFIG", "PONG"):
                self.replies[m.ack_seq] = (name, m)
            if self.on_message is not None:
                self.on_message(m)
        return msgs

    def _telemetry_only(self, data):
        """If ``data`` is exactly one whole TELEMETRY frame, intact and of this version's
        length, account for it as ``Decoder.feed`` would, keep its body for the lazy
        ``telemetry`` and return True; else False (nothing changed: the decoder takes it).
        The frame test is ``kernels.frame_body``."""
        dec = self.decoder
        if dec._pending or dec._discarding:
            return False
        res = self._frame_body(data, _TELEMETRY_LEN, framing.MAX_STUFFED, framing.CRC_RESIDUE,
                               _TELEMETRY_F32[0], _TELEMETRY_F32[1])
        if res is None:
            return False
        st = dec.stats
        st["bytes"] += len(data)
        st["frames"] += 1
        if not res[1]:
            st["nonfinite"] += 1
        self._telemetry_body = res[0]
        self.telemetry_count += 1
        counts = self.counts
        counts["TELEMETRY"] = counts.get("TELEMETRY", 0) + 1
        return True

    def stats(self):
        """Decoder counters plus message counts (what a client's link statistics show)."""
        d = dict(self.decoder.stats)
        d["messages"] = dict(self.counts)
        return d


# What ``poll`` returns for a lazily kept TELEMETRY (one message arrived; see the class doc)
_LAZY_TELEMETRY = ("TELEMETRY",)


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
        self.host = LockstepHost(self.link.host) if link == "queue" and self.link else None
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
        """Lockstep for ``seconds`` of simulated time. Before each tick the lockstep host
        (queue link) is polled and ``controller(emu)`` called; it may return True to stop
        early. Returns the number of ticks run."""
        n = int(round(float(seconds) / TICK_S))
        if n < 0:
            raise EmulatorError("run_for: seconds must be >= 0, got %r" % (seconds,))
        if self._thread is not None:
            raise EmulatorError("run_for: the real-time runner is going; stop() it first")
        host = self.host
        t0 = time.perf_counter()
        done = 0
        try:
            for _ in range(n):
                if host is not None:
                    host.poll()
                if controller is not None and controller(self):
                    break
                self.step()
                done += 1
        finally:
            self.wall_s += time.perf_counter() - t0
        if host is not None:
            host.poll()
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
        if self.host is not None:
            d["host"] = self.host.stats()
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


# ---- scripted host behaviour for lockstep runs ------------------------------------------

def standing_pose():
    """The 12 joint angles (rad) of the default stance (``firmware_py.robot``), by IK."""
    from firmware_py import kinematics, robot
    q = []
    for leg, foot in enumerate(robot.default_stance()):
        q.extend(kinematics.leg_ik(leg, foot[0], foot[1], foot[2]))
    return [float(x) for x in q]


class StandController:
    """Lockstep host script: HELLO, ARM, then JOINT_PD from the measured pose to
    ``q_target`` (default: the standing pose) with a smooth (cubic) interpolation over
    ``stand_s``, then hold it. Commands go out every ``period_ms``. ``after`` (optional)
    takes over once the stand is done: ``after(emu, controller)`` is called every tick.

    ``phase`` is one of hello/arm/stand/hold/after/failed; ``log`` lists (tick, event).
    """

    def __init__(self, q_target=None, stand_s=1.0, kp=6.0, kd=0.3, period_ms=5,
                 hold_s=None, after=None):
        self.q_target = list(q_target) if q_target is not None else standing_pose()
        self.stand_s = float(stand_s)
        self.kp = kp
        self.kd = kd
        self.period_ms = int(period_ms)
        self.hold_s = hold_s
        self.after = after
        self.phase = "hello"
        self.log = []
        self._seq = None
        self._t0_ms = None
        self._q0 = None
        self._sent_ms = -10 ** 9
        self._deadline = None
        self.stop_commanding = False

    def _event(self, emu, what):
        self.log.append((emu.ticks, what))

    def __call__(self, emu):
        host = emu.host
        ms = emu.ticks
        if self.phase == "hello":
            if self._seq is None:
                self._seq = host.hello()
                self._deadline = ms + 500
            elif host.hello_ack is not None:
                if host.hello_ack.result != 0:
                    self.phase = "failed"
                    self._event(emu, "hello refused: %d" % host.hello_ack.result)
                    return None
                self._event(emu, "hello ok")
                self.phase = "arm"
                self._seq = None
            elif ms > self._deadline:
                self.phase = "failed"
                self._event(emu, "no HELLO_ACK")
        if self.phase == "arm":
            if self._seq is None:
                if host.telemetry is None:
                    return None
                self._seq = host.send("ARM")
                self._deadline = ms + 500
            else:
                r = host.result(self._seq)
                if r is not None:
                    if r[0] != "ACK":
                        self.phase = "failed"
                        self._event(emu, "ARM refused: %s" % getattr(r[1], "detail", r))
                        return None
                    self._event(emu, "armed")
                    self.phase = "stand"
                    self._q0 = list(host.telemetry.q)
                    self._t0_ms = ms
                elif ms > self._deadline:
                    self.phase = "failed"
                    self._event(emu, "no ARM answer")
        if self.phase in ("stand", "hold"):
            t = (ms - self._t0_ms) * 1e-3
            if self.phase == "stand" and t >= self.stand_s:
                self.phase = "hold"
                self._event(emu, "standing")
            if self.phase == "hold" and self.hold_s is not None and \
                    t >= self.stand_s + self.hold_s and self.after is not None:
                self.phase = "after"
                self._event(emu, "hold done")
        if self.phase in ("stand", "hold") and not self.stop_commanding:
            if ms - self._sent_ms >= self.period_ms:
                self._sent_ms = ms
                self.send_pose(emu, (ms - self._t0_ms) * 1e-3)
        elif self.phase == "after":
            return self.after(emu, self)
        return None

    def pose_at(self, t):
        """(q_ref, dq_ref) of the stand-up interpolation at ``t`` seconds after arming."""
        T = self.stand_s
        if t >= T or T <= 0:
            return list(self.q_target), [0.0] * len(self.q_target)
        s = t / T
        h = 3 * s * s - 2 * s * s * s
        dh = (6 * s - 6 * s * s) / T
        q = [a + (b - a) * h for a, b in zip(self._q0, self.q_target)]
        dq = [(b - a) * dh for a, b in zip(self._q0, self.q_target)]
        return q, dq

    def send_pose(self, emu, t):
        q, dq = self.pose_at(t)
        return emu.host.joint_pd(q, self.kp, self.kd, dq_ref=dq)


def hold_then_watchdog(emu, hold_s=0.5, after_s=1.3, q_target=None, stand_s=0.0):
    """The firmware-in-the-loop comparison scenario (lockstep, queue link): HELLO, ARM,
    JOINT_PD hold of ``q_target`` (default: the standing pose) for ``hold_s``, then the
    host goes silent for ``after_s`` (watchdog: DAMPING, later IDLE).

    Returns {"log", "mode_changes", "q" (per-tick joint angles), "faults", "nacks"}.
    """
    ctl = StandController(q_target=q_target, stand_s=stand_s)
    qs = []
    start = {"ms": None}

    def controller(e):
        ctl(e)
        if ctl.phase in ("stand", "hold") and start["ms"] is None:
            start["ms"] = e.ticks
        if start["ms"] is not None:
            if e.ticks - start["ms"] >= int(round((stand_s + hold_s) * 1000)):
                ctl.stop_commanding = True
            qs.append(tuple(float(x) for x in e.plant.state().q))
            if e.ticks - start["ms"] >= int(round((stand_s + hold_s + after_s) * 1000)):
                return True
        if ctl.phase == "failed":
            return True
        return None

    emu.run_for(stand_s + hold_s + after_s + 1.0, controller)
    return {"log": list(ctl.log), "mode_changes": list(emu.mode_changes), "q": qs,
            "faults": [(f.code, f.joint) for f in emu.host.faults],
            "nacks": [(n.code, n.detail) for n in emu.host.nacks], "phase": ctl.phase}
