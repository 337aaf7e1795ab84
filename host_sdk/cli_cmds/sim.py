"""``pupper sim``: the emulator from the command line.

- ``pupper sim serve``: the real-time emulator with the firmware in the loop; prints
  ``serial: /dev/pts/N`` first (flushed), then serves until Ctrl-C or SIGTERM (exit 0).
  ``--can IFACE:CH0,CH1`` puts the 12 virtual C610s on a python-can bus and ``--can slcan``
  on SLCAN ptys (``can0: PATH ...`` and ``can1: ...`` follow the serial line), both
  without the emulator's firmware by default (``serial: none``): the firmware is outside
  (``sim_hil.can_bridge``). ``--can-log FILE`` writes the bus traffic with python-can.
  On stderr: the scheduling priority it got, a warning whenever ticks were missed
  (simulated time behind wall time), and a summary at the end (``ServeReporter``).
- ``pupper sim run``: a scripted lockstep run (stand up from lying with JOINT_PD
  interpolation, hold, trot forward with the trot planner), reported as JSON.

``pupper sim run`` drives the robot through ``host_sdk.Pupper`` on the lockstep ``sim`` port.
These are emulator commands: the emulator's parts (``Emulator``, ``StandController``,
``SimError``, ``lag_report``) come by name from ``host_sdk.extensions`` when a command
runs, so ``pupper --help`` and the SDK do not import ``sim_hil``.
"""
import json
import math
import sys
import time

from host_sdk import extensions
from host_sdk.view import add_view_arguments

NAME = "sim"
LOCKSTEP_SESSION_ID = 0x5EED    # a fixed HELLO session id: a seed then fixes every byte
HELP = "run the emulator: serve a virtual robot on a pty, or a scripted lockstep run"

_FIRMWARES = ("cpython", "micropython")
_SCENES = ("flat", "dyno")
_CANS = ("direct", "virtual")


def _common(p, scene=True, serve=False):
    if serve:
        p.add_argument("--firmware", choices=_FIRMWARES + ("none",), default=None,
                       help="firmware in the loop: in-process CPython core, the same core "
                            "under the MicroPython unix port, or none (the motors only, "
                            "for a firmware outside the emulator). Default: cpython; none "
                            "with --can slcan or IFACE:CHANNEL,CHANNEL")
    else:
        p.add_argument("--firmware", choices=_FIRMWARES, default="cpython",
                       help="firmware in the loop: in-process CPython core, or the same "
                            "core under the MicroPython unix port (default: %(default)s)")
    if scene:
        p.add_argument("--scene", choices=_SCENES, default="flat",
                       help="flat ground with the robot, or the single-actuator dyno "
                            "(default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    if serve:
        p.add_argument("--can", default="direct", metavar="direct|virtual|slcan|IFACE:CH0,CH1",
                       help="CAN path: direct in-process, python-can virtual buses in the "
                            "process, slcan (each bus as SLCAN ptys, like CANable "
                            "adapters), or the motors on a python-can bus, e.g. "
                            "socketcan:can0,can1 or pcan:PCAN_USBBUS1,PCAN_USBBUS2 "
                            "(hardware in the loop; default: %(default)s)")
        p.add_argument("--slcan-ports", type=int, default=2, metavar="K",
                       help="with --can slcan: ptys per bus, each an adapter on that bus "
                            "(default: %(default)s)")
        p.add_argument("--can-log", metavar="FILE", default=None,
                       help="write the bus traffic with python-can's writers, the format "
                            "from the extension (.asc, .blf, .csv, .log, .trc, ...)")
    else:
        p.add_argument("--can", choices=_CANS, default="direct",
                       help="CAN path: direct in-process, or python-can virtual buses "
                            "(default: %(default)s)")


def _joint_at_seconds(text):
    """``JOINT@SECONDS`` -> (joint, seconds), for ``--stop-feedback``."""
    import argparse
    joint, sep, seconds = text.partition("@")
    try:
        j, t = int(joint), float(seconds)
    except ValueError:
        j, t = None, None
    if not sep or j is None or not 0 <= j <= 11 or not (t >= 0 and math.isfinite(t)):
        raise argparse.ArgumentTypeError("expected JOINT@SECONDS with JOINT 0..11 and "
                                         "SECONDS >= 0, got %r" % text)
    return j, t


def add_arguments(parser):
    sub = parser.add_subparsers(dest="sim_command", metavar="SIMCOMMAND")
    sub.required = True
    serve = sub.add_parser(
        "serve", help="real-time emulator; prints 'serial: PATH' then serves until stopped",
        description="Start the real-time (1 kHz) emulator with the firmware in the loop and "
                    "its host link on a pty. The first line on stdout is 'serial: PATH'; open "
                    "PATH with any SDK script (pupper info --port PATH). Ctrl-C or SIGTERM "
                    "stops it and prints the tick lateness on stderr.")
    _common(serve, serve=True)
    serve.add_argument("--initial", choices=("lying", "standing", "suspended"), default="lying",
                       help="initial pose of the robot (default: %(default)s)")
    serve.add_argument("--host-link", choices=("relay", "direct"), default="relay",
                       help="with --firmware micropython: relay the pty's bytes over the "
                            "board socket (default), or let the MicroPython process read "
                            "and write the pty itself (no serial fault injection then)")
    serve.add_argument("--serial-corruption", type=float, default=0.0, metavar="RATE",
                       help="corrupt serial bytes in both directions at RATE (0..1; frame "
                            "mode: one CRC error per hit frame)")
    serve.add_argument("--can-drop-rate", type=float, default=0.0, metavar="P",
                       help="drop CAN frames with probability P")
    serve.add_argument("--stop-feedback", action="append", default=[], metavar="JOINT@S",
                       type=_joint_at_seconds,
                       help="fault: joint JOINT's C610 stops sending feedback S seconds "
                            "after the start (repeatable; e.g. 4@2.5)")
    serve.add_argument("--status-every", type=float, default=0.0, metavar="S",
                       help="print mode and lateness to stderr every S seconds (0: never)")
    serve.add_argument("--priority", choices=("auto", "normal"), default="auto",
                       help="auto: ask for SCHED_FIFO, else a lower nice value, and say on "
                            "stderr what was granted; normal: leave it (default: %(default)s)")
    add_view_arguments(serve)
    serve.set_defaults(_sim_run=_run_serve)

    run = sub.add_parser(
        "run", help="scripted lockstep scenario: stand up, hold, trot forward; JSON report",
        description="Run a scripted scenario in lockstep (simulated time, as fast as the "
                    "machine allows): stand up from lying with JOINT_PD interpolation, hold, "
                    "then trot forward with the trot planner. Prints a summary and writes "
                    "the full report with --json.")
    run.add_argument("--seconds", type=float, default=5.0,
                     help="simulated seconds in total (default: %(default)s)")
    _common(run, scene=False)
    run.add_argument("--vx", type=float, default=0.3,
                     help="forward speed command of the trot, m/s (default: %(default)s)")
    run.add_argument("--stand-s", type=float, default=1.0,
                     help="stand-up interpolation time, s (default: %(default)s)")
    run.add_argument("--hold-s", type=float, default=0.5,
                     help="hold time before trotting, s (default: %(default)s)")
    run.add_argument("--json", metavar="FILE", help="write the report as JSON to FILE")
    run.add_argument("--quiet", action="store_true", help="no progress display")
    run.set_defaults(_sim_run=_run_scenario)


def run(args):
    return args._sim_run(args)


class ServeReporter:
    """What ``pupper sim serve`` (and ``pupper firmware run``) says on ``stream`` (stderr)
    about a real-time loop: the scheduling priority it got, a warning (at most every
    ``interval_s``) whenever ticks were missed (for the emulator: simulated time fell
    behind wall time), and a final summary. The loop is an object with ``priority`` and
    ``realtime_stats()`` (the emulator, or ``linux_python_can.LinuxBoard``; a cheap
    ``lag_stats()`` is used for the warnings when it has one). ``name`` starts each line;
    ``lag_report(stats, previous_missed)`` words the warning (default: the emulator's)."""

    def __init__(self, stream, interval_s=1.0, name="pupper sim", lag_report=None):
        self.stream = stream
        self.interval_s = interval_s
        self.name = name
        self._lag_report = lag_report
        self.reported_missed = 0
        self.last_report_s = None

    def _say(self, text):
        self.stream.write("%s: %s\n" % (self.name, text))
        self.stream.flush()

    def started(self, emu):
        pr = emu.priority or {}
        self._say(("" if pr.get("ok") else "WARNING: ") + pr.get("note", "priority unknown"))

    def poll(self, emu, now_s):
        """Warn if ticks were missed since the last warning (rate-limited)."""
        if self.last_report_s is not None and now_s - self.last_report_s < self.interval_s:
            return
        stats = getattr(emu, "lag_stats", None)
        rt = stats() if stats is not None else emu.realtime_stats()
        report = self._lag_report or extensions.load("lag_report")
        line = report(rt, self.reported_missed)
        if line is not None:
            self._say("WARNING: " + line)
            self.reported_missed = rt["missed_ticks"]
            self.last_report_s = now_s

    def finished(self, rt):
        if not rt["ticks"]:
            return
        behind = rt.get("behind_ms")
        period = ""
        if rt.get("period_median_us") is not None:
            period = "period median %.0f us, p99 %.0f us, max %.0f us, " % (
                rt["period_median_us"], rt["period_p99_us"], rt["period_max_us"])
        self._say("%d ticks, lateness median %.0f us, p99 %.0f us, max %.0f us, %smissed %d, "
                  "%s%d frame(s) to the host dropped (read too slowly)"
                  % (rt["ticks"], rt["median_us"], rt["p99_us"], rt["max_us"], period,
                     rt["missed_ticks"],
                     "" if behind is None else "behind wall time %.1f ms, " % behind,
                     rt.get("frames_to_host_dropped") or 0))

    def can_summary(self, can_stats):
        """Per bus, what went over an outside bus: the SLCAN ports' frames (to the tool,
        dropped because it read too slowly, from the tool) or a python-can bus's."""
        for s in can_stats:
            for p in s.get("slcan_ports") or ():
                self._say("can%d %s: %d frame(s) to the tool, %d dropped (read too slowly), "
                          "%d from the tool, %d error repl%s" % (
                              s["bus"], p["path"], p["frames_to_tool"], p["lines_dropped"],
                              p["frames_from_tool"], p["error_replies"],
                              "y" if p["error_replies"] == 1 else "ies"))
            if "tx_errors" in s and "interface" in s:
                self._say("can%d %s:%s: %d frame(s) received, %d sent, %d send error(s)%s" % (
                    s["bus"], s["interface"], s["channel"], s["rx_frames"], s["tx_frames"],
                    s["tx_errors"], " (last: %s)" % s["last_tx_error"]
                    if s.get("last_tx_error") else ""))


# ---- serve ------------------------------------------------------------------------------

def _run_serve(args):
    import signal
    import threading

    from host_sdk.client import status_names
    from host_sdk.view import EmulatorTelemetry, ViewError, open_view_from_args

    Emulator = extensions.load("Emulator")
    SimError = extensions.load("SimError")
    emu = None
    can = None
    try:
        if args.slcan_ports < 1:
            raise SimError("--slcan-ports must be >= 1, got %d" % args.slcan_ports)
        can, firmware = extensions.load("make_can")(args.can, args.firmware, args.slcan_ports,
                                                    args.can_log)
        args.firmware = firmware
        mp_options = None
        if args.host_link == "direct":
            if args.firmware != "micropython":
                sys.stderr.write("pupper sim serve: --host-link direct needs --firmware "
                                 "micropython\n")
                if not isinstance(can, str):
                    can.close()
                return 2
            mp_options = {"direct_pty": True}
        emu = Emulator(scene=args.scene, seed=args.seed, can=can, firmware=args.firmware,
                       link="pty", initial=args.initial, mp_options=mp_options)
        can = None                      # the emulator's plant owns (and closes) it now
        if args.serial_corruption:
            emu.faults.corrupt_serial(args.serial_corruption, seed=args.seed)
        if args.can_drop_rate:
            emu.faults.set_can_drop_rate(args.can_drop_rate)
        view = open_view_from_args(args)
    except (SimError, ViewError) as e:
        sys.stderr.write("pupper sim serve: %s\n" % e)
        if emu is not None:
            emu.close()
        elif can is not None and not isinstance(can, str):
            can.close()
        return 2
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, on_signal)
    reporter = ServeReporter(sys.stderr)
    try:
        emu.start(priority=args.priority == "auto")
        sys.stdout.write("serial: %s\n" % (emu.serial_path or "none"))
        for b, paths in enumerate(emu.can_ports() or ()):   # SLCAN: a bus's ptys per line
            sys.stdout.write("can%d: %s\n" % (b, " ".join(paths)))
        sys.stdout.flush()
        sys.stderr.write("pupper sim: %s firmware, %s scene, seed %d, CAN %s%s; Ctrl-C stops\n"
                         % (args.firmware, args.scene, args.seed, args.can,
                            ", log %s" % args.can_log if args.can_log else ""))
        sys.stderr.flush()
        reporter.started(emu)
        last = time.monotonic()
        started = last
        pending_faults = sorted(args.stop_feedback, key=lambda f: f[1])
        while not stop.is_set():
            while pending_faults and time.monotonic() - started >= pending_faults[0][1]:
                joint, _ = pending_faults.pop(0)
                try:
                    emu.faults.stop_feedback(joint)
                    said = "fault: joint %d's C610 stopped its feedback" % joint
                except SimError as e:       # e.g. joint 4 on the one-actuator dyno
                    said = "WARNING: --stop-feedback %d: %s" % (joint, e)
                sys.stderr.write("pupper sim: %s\n" % said)
                sys.stderr.flush()
            wait_s = 0.2 if view is None else view.min_period_s
            if pending_faults:
                wait_s = min(wait_s, 0.01)
            stop.wait(wait_s)
            if view is not None:    # the emulator's own state: its telemetry goes to the pty
                state = EmulatorTelemetry(emu)
                view.publish_telemetry(state, ground_truth=state.ground_truth)
            if emu.error is not None:
                sys.stderr.write("pupper sim: emulator stopped: %r\n" % (emu.error,))
                return 1
            reporter.poll(emu, time.monotonic())
            if args.status_every > 0 and time.monotonic() - last >= args.status_every:
                last = time.monotonic()
                rt = emu.realtime_stats()
                sys.stderr.write("t=%.1f s mode=%s status=%s lateness median %.0f us p99 "
                                 "%.0f us missed %d\n" % (
                                     emu.sim_time_s, emu.mode_name,
                                     ",".join(status_names(emu.status)) or "-",
                                     rt["median_us"] or 0, rt["p99_us"] or 0,
                                     rt["missed_ticks"]))
                sys.stderr.flush()
    finally:
        if view is not None:
            view.close()
        rt = emu.stop()
        try:
            can_stats = emu.plant.can_stats()
        except Exception:   # a summary must not fail on one missing part
            can_stats = []
        emu.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    reporter.finished(rt)
    reporter.can_summary(can_stats)
    return 0


# ---- run --------------------------------------------------------------------------------

class _Progress:
    """A one-line progress display on stderr (a line every 10 % when not a terminal)."""

    def __init__(self, total_s, enabled=True):
        self.total = total_s
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.next_wall = 0.0
        self.next_decile = 0.1

    def update(self, sim_s, phase):
        if not self.enabled:
            return
        wall = time.perf_counter() - self.t0
        frac = min(1.0, sim_s / self.total) if self.total > 0 else 1.0
        rtf = sim_s / wall if wall > 0 else 0.0
        if self.tty:
            if wall < self.next_wall and frac < 1.0:
                return
            self.next_wall = wall + 0.1
            bar = "#" * int(frac * 30)
            sys.stderr.write("\r[%-30s] %5.1f/%.1f s sim  %5.1fx real time  %-6s" % (
                bar, sim_s, self.total, rtf, phase))
        else:
            if frac + 1e-9 < self.next_decile and frac < 1.0:
                return
            self.next_decile = math.floor(frac * 10 + 1e-9) / 10.0 + 0.1
            sys.stderr.write("%3.0f%%  %.1f/%.1f s sim  %.1fx real time  %s\n" % (
                frac * 100, sim_s, self.total, rtf, phase))
        sys.stderr.flush()

    def done(self):
        if self.enabled and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


class TrotAfterStand:
    """Lockstep host behaviour after the stand: the trot planner's JOINT_PD targets at its
    own period (default 10 ms), forward speed ``vx``; ``after(robot, script)`` of the
    emulator's ``StandController``."""

    def __init__(self, vx=0.3, kp=14.0, kd=0.5):
        from host_sdk.planner.trot import MotionCommand, TrotPlanner
        self.planner = TrotPlanner()
        self.command = MotionCommand(vx=float(vx))
        self.period_ms = max(1, int(round(self.planner.config.dt_s * 1000)))
        self.kp = kp
        self.kd = kd
        self.start_tick = None
        self.start_pos = None
        self.steps = 0

    def __call__(self, robot, stand):
        from host_sdk.commands import JointPDCommand
        if self.start_tick is None:
            self.start_tick = stand.ticks
            self.start_pos = tuple(float(x) for x in robot.transport.ground_truth().base_pos)
        if (stand.ticks - self.start_tick) % self.period_ms == 0:
            out = self.planner.step(self.command)
            q_ref, dq_ref = self.planner.joint_targets(out)
            robot.send(JointPDCommand(q_ref=q_ref, dq_ref=dq_ref, kp=self.kp, kd=self.kd))
            self.steps += 1
        return None


def scripted_run(seconds, firmware="cpython", can="direct", seed=0, vx=0.3, stand_s=1.0,
                 hold_s=0.5, progress=None):
    """The ``pupper sim run`` scenario through the SDK client on the lockstep emulator;
    returns the report dict."""
    from host_sdk.client import Pupper, status_names

    StandController = extensions.load("StandController")
    try:
        trot = TrotAfterStand(vx=vx)
        trot_error = None
    except ImportError as e:  # the planner is optional for the emulator itself
        trot, trot_error = None, repr(e)
    ctl = StandController(stand_s=stand_s, hold_s=hold_s, after=trot)
    nacks = []
    t_wall0 = time.perf_counter()
    port = "sim:clock=lockstep,initial=lying,seed=%d,firmware=%s,can=%s" % (seed, firmware, can)
    with Pupper.connect(port, session_id=LOCKSTEP_SESSION_ID) as robot:
        emu = robot.transport.emulator
        startup_s = time.perf_counter() - t_wall0
        pos0 = tuple(float(x) for x in robot.transport.ground_truth().base_pos)
        robot.on_event(lambda ev: nacks.append({"code": ev["code"], "detail": ev["detail"]})
                       if ev.get("type") == "NACK" else None)
        heights = {"min": float("inf")}

        def on_tick(r, script):
            if script.ticks % 10 == 0 and script.phase == "after":
                # the base height only: the physics' base position instead of a whole
                # PlantState snapshot
                z = float(emu.plant.physics.base_pos()[2])
                heights["min"] = min(heights["min"], z)
            return None

        chunk = 0.1
        while emu.sim_time_s < float(seconds) - 1e-9:
            ctl.run(robot, min(chunk, float(seconds) - emu.sim_time_s), on_tick)
            if progress is not None:
                progress.update(emu.sim_time_s, ctl.phase)
        st = emu.plant.state()
        pos = tuple(float(x) for x in st.base_pos)
        stats = emu.stats()
        host_stats = robot.stats
        tele = robot.telemetry()
        trot_s = ((emu.ticks - trot.start_tick) * 1e-3
                  if trot is not None and trot.start_tick is not None else 0.0)
        trot_dx = (pos[0] - trot.start_pos[0]) if trot_s > 0 else 0.0
        report = {
            "sim_seconds": emu.sim_time_s,
            "wall_seconds": emu.wall_s,
            "real_time_factor": emu.sim_time_s / emu.wall_s if emu.wall_s > 0 else None,
            "startup_seconds": startup_s,
            "firmware": firmware, "can": can, "seed": seed, "vx_command_m_s": vx,
            "phases": [{"tick": t, "event": ev} for t, ev in ctl.log],
            "final_phase": ctl.phase,
            "distance_m": math.hypot(pos[0] - pos0[0], pos[1] - pos0[1]),
            "forward_distance_m": pos[0] - pos0[0],
            "trot_seconds": trot_s,
            "trot_forward_distance_m": trot_dx,
            "trot_average_speed_m_s": trot_dx / trot_s if trot_s > 0 else None,
            "trot_error": trot_error,
            "base_start_m": pos0, "base_end_m": pos,
            "min_base_height_trot_m": heights["min"] if trot_s > 0 else None,
            "end_base_height_m": pos[2],
            "modes": [{"tick": t, "mode": m, "status": status_names(s)}
                      for t, m, s in emu.mode_changes],
            "final_mode": emu.mode_name,
            "final_status": status_names(emu.status),
            "link": {"host_decoder": host_stats, "firmware_rx": dict(tele.link),
                     "bytes": stats["link"]},
            "firmware_tick_us": stats.get("firmware_tick_us"),
            "can_load": [b.get("load") for b in stats.get("can_stats") or []
                         if isinstance(b, dict)],
            "can_stats": stats.get("can_stats"),
            "faults": [{"code": f["code"], "joint": f["joint"], "value": f["value"],
                        "tick": f["tick"]} for f in robot.faults],
            "nacks": nacks,
        }
    return report


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (str, int, bool)) or x is None:
        return x
    try:
        import numpy as np
        if isinstance(x, np.generic):
            return _jsonable(x.item())
        if isinstance(x, np.ndarray):
            return _jsonable(x.tolist())
    except ImportError:
        pass
    if hasattr(x, "__dict__"):
        return _jsonable(vars(x))
    return repr(x)


def _run_scenario(args):
    if not args.seconds > 0 or not math.isfinite(args.seconds):
        sys.stderr.write("pupper sim run: --seconds must be a positive number, got %r\n"
                         % args.seconds)
        return 2
    SimError = extensions.load("SimError")
    progress = _Progress(args.seconds, enabled=not args.quiet)
    try:
        report = scripted_run(args.seconds, firmware=args.firmware, can=args.can,
                              seed=args.seed, vx=args.vx, stand_s=args.stand_s,
                              hold_s=args.hold_s, progress=progress)
    except SimError as e:
        progress.done()
        sys.stderr.write("pupper sim run: %s\n" % e)
        return 2
    progress.done()
    report = _jsonable(report)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
            f.write("\n")
    print("sim %.2f s in %.2f s wall (%.1fx real time), firmware %s, CAN %s" % (
        report["sim_seconds"], report["wall_seconds"], report["real_time_factor"] or 0,
        report["firmware"], report["can"]))
    print("phase %s, mode %s, status %s" % (report["final_phase"], report["final_mode"],
                                           ",".join(report["final_status"]) or "-"))
    if report["trot_seconds"]:
        print("trot %.2f s: forward %.3f m, average %.3f m/s" % (
            report["trot_seconds"], report["trot_forward_distance_m"],
            report["trot_average_speed_m_s"] or 0.0))
    if args.json:
        print("report: %s" % args.json)
    return 0 if report["final_phase"] != "failed" else 1
