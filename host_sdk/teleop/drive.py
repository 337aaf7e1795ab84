"""The teleop loop: stand up, then drive the trot planner live from an ``InputSource``.

    from host_sdk.locomotion import open_session
    from host_sdk.teleop import KeyboardInput, TeleopSettings, run_teleop
    with open_session("sim") as session, KeyboardInput(TeleopSettings()) as keys:
        result = run_teleop(session, keys, pace=True)

Each controller period (the planner's 10 ms) the loop polls the input, lets the
``TeleopController`` apply the intents and the dead-man rule, steps a planner and sends its
targets (JOINT_PD through IK, or CARTESIAN_IMPEDANCE foot targets), then reads the
telemetry back. Phases (``TeleopDriver.phase``):

- ``inactive``: disarmed (a gamepad waits for L1); ``standing up``: the locomotion
  driver's stand-up (``host_sdk.locomotion.run_trot`` with no trot), from any pose;
- ``stand``: all feet down, the stand planner (a ``TrotPlanner`` with the all-stance gait)
  holding body height, pitch and roll; ``trot``: the trot planner stepping. The loop trots
  while the controller wants to walk and returns to ``stand`` once the velocity has been
  zero for one gait cycle (every foot back at its default stance) at a tick with all four
  feet down;
- ``fault``: the firmware left the control mode (watchdog, lost feedback, e-stop...), the
  link failed or the telemetry went stale (``link_timeout_s``): the loop sends DISARM
  (the firmware damps, then idles) as the SDK does on exit, stops commanding and shows the
  reason until the operator quits (or, on a gamepad, re-activates with L1).

When every input is lost (terminal closed, gamepad gone) the dead-man rule stops the
robot; once it stands, the loop waits ``lost_exit_s`` and ends. The caller disarms at exit
(the CLI does; the SDK client does at close).
"""
import math
import sys
import time

from host_sdk.client import status_names
from host_sdk.errors import PupperError
from host_sdk.locomotion import (CONTROL_MODES, GaitParams, LegOdometry, command_for,
                                 roll_pitch_yaw, run_trot, wrap_angle)
from host_sdk.planner import GaitConfig, TrotPlanner
from host_sdk.teleop.control import TeleopController, TeleopSettings

PHASES = ("inactive", "standing up", "stand", "trot", "fault")


class _StopRequested(Exception):
    """Raised from the stand-up's progress callback to end it (quit or deactivate)."""


class VelocityEstimate:
    """Body-frame velocity (vx, vy, yaw rate), low-passed with ``tau_s`` (the trot shakes
    the raw values at the step frequency)."""

    def __init__(self, tau_s=0.25):
        self.tau_s = tau_s
        self.value = (0.0, 0.0, 0.0)

    def update(self, raw, dt_s):
        a = dt_s / (self.tau_s + dt_s)
        self.value = tuple(v + a * (r - v) for v, r in zip(self.value, raw))
        return self.value

    def reset(self):
        self.value = (0.0, 0.0, 0.0)


class StatusLine:
    """The status block on ``stream``: redrawn in place on a terminal (cursor up, clear to
    the end), at most every ``period_s`` of teleop time; otherwise a block per
    ``plain_period_s``. Lines are cut to the terminal width so the redraw stays in place.
    ``lines`` keeps the latest block (tests read it). Write errors (a closed terminal)
    switch it off."""

    def __init__(self, stream=None, enabled=True, period_s=0.1, plain_period_s=1.0):
        self.stream = sys.stdout if stream is None else stream
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.period_s = period_s if self.tty else plain_period_s
        self.lines = []
        self._shown = 0
        self._next_s = None

    def due(self, now_s):
        """True when ``show`` would draw now (callers skip building the lines otherwise)."""
        return self.enabled and (self._next_s is None or now_s >= self._next_s)

    def show(self, now_s, lines, force=False):
        self.lines = list(lines)
        if not self.enabled:
            return
        if not force and self._next_s is not None and now_s < self._next_s:
            return
        self._next_s = now_s + self.period_s
        try:
            if self.tty:
                try:     # the terminal itself (it may be resized), not $COLUMNS
                    import os
                    columns = os.get_terminal_size(self.stream.fileno()).columns
                except (OSError, ValueError, AttributeError):
                    columns = 80
                width = max(20, columns - 1)
                text = ("\x1b[%dF" % self._shown if self._shown else "") + "\x1b[J"
                # \r\n: the terminal may have output post-processing off
                text += "\r\n".join(line[:width] for line in lines) + "\r\n"
                self.stream.write(text)
            else:
                self.stream.write("\n".join(lines) + "\n")
            self.stream.flush()
            self._shown = len(lines)
        except (OSError, ValueError):
            self.enabled = False

    def message(self, text):
        """A line above the status block (kept when the block is redrawn)."""
        if not self.enabled:
            return
        try:
            if self.tty and self._shown:
                self.stream.write("\x1b[%dF\x1b[J" % self._shown)
            self.stream.write(text + ("\r\n" if self.tty else "\n"))
            self.stream.flush()
            self._shown = 0
            self._next_s = None
        except (OSError, ValueError):
            self.enabled = False


class Pacer:
    """Keeps a simulated-time loop at the wall clock (the lockstep emulator runs faster
    than real time): ``wait(t_s)`` sleeps until ``t_s`` after the first call; far behind
    (a stall of the machine), it restarts from now instead of catching up."""

    def __init__(self):
        self._wall0 = None
        self._t0 = 0.0

    def wait(self, t_s):
        now = time.monotonic()
        if self._wall0 is None:
            self._wall0, self._t0 = now, t_s
            return
        ahead = (t_s - self._t0) - (now - self._wall0)
        if ahead > 0:
            time.sleep(ahead)
        elif ahead < -0.2:
            self._wall0, self._t0 = now, t_s


class TeleopDriver:
    """One teleop run on a ``host_sdk.locomotion.Session`` (the lockstep emulator or a
    robot); ``run()`` until quit. See the module docstring.

    ``mode``: "joint_pd" or "cartesian" (default: the gait's); ``gait``: ``GaitParams``
    (stand-up, gains, planner); ``settings``: ``TeleopSettings`` (default: from the gait's
    planner limits); ``start_active``: stand up at once (keyboard) or wait for an activate
    intent (gamepad L1); ``status``: a ``StatusLine`` (None: none); ``view``: an object
    with ``publish_telemetry(telemetry, commanded=None, ground_truth=None)`` (the live
    view), fed every ``view_every`` periods with a ``host_sdk.Telemetry``, the commanded
    ``{"vx", "vy", "yaw_rate", "foot_targets"}`` (12 floats: 4 feet x (x, y, z) m, body
    frame; None while standing up) and the emulator's ground truth (``host_sdk.scene.
    ground_truth_of`` of its ``PlantState``; None on a robot); ``pace``: sleep to
    keep simulated time at the wall clock (the lockstep emulator driven by a person);
    ``max_seconds``: end after this much teleop time (None: until quit);
    ``link_timeout_s``: telemetry older than this is a lost link; ``lost_exit_s``: with
    every input lost, end this long after the robot stands; ``help_line``: the status
    block's last line (default: the keys); ``record``: keep ``trace``, one dict per period
    (time at its end, phase, command, target, dead-man, estimates, ground-truth pose, body
    pose, firmware mode and status).

    Time is the loop's own clock, ``ticks * dt`` (the sessions' clocks restart when they
    arm); intents are stamped with it.
    """

    def __init__(self, session, source, mode=None, gait=None, settings=None,
                 start_active=True, status=None, view=None, view_every=2, pace=False,
                 max_seconds=None, link_timeout_s=0.5, lost_exit_s=1.0, help_line=None,
                 record=False):
        self.session = session
        self.trace = [] if record else None
        self.source = source
        self.help = help_line or ("w/s a/d move  q/e turn  (arrows too)  t trot  r/f height  "
                                  "space stop  Esc quit")
        self.gait = GaitParams() if gait is None else gait
        self.mode = self.gait.mode if mode is None else mode
        config = self.gait.planner_config()
        self.settings = TeleopSettings.from_planner(config) if settings is None else settings
        self.controller = TeleopController(self.settings, start_active=start_active)
        self.trot_planner = TrotPlanner(config)
        self.stand_planner = TrotPlanner(config.with_gait(GaitConfig.stand()))
        self.dt = config.dt_s
        self.cycle_ticks = self.trot_planner.gait.cycle_ticks
        self.status = status
        self.view = view
        self.view_every = max(1, int(view_every))
        self.pacer = Pacer() if pace else None
        self.max_seconds = max_seconds
        self.link_timeout_s = link_timeout_s
        self.lost_exit_s = lost_exit_s
        self.t_s = 0.0
        self.ticks = 0
        self.phase = "inactive"
        self.fault = None
        self.events = []
        self.sample = None
        self.output = None
        self.measured = VelocityEstimate()
        self.truth = VelocityEstimate()
        self.odometry = LegOdometry()
        self._ground = None
        self._ground_state = None
        self._zero_ticks = 0
        self._last_tick = None
        self._last_tick_s = 0.0
        self._lost_since = None
        self._stand_since = None
        self._start_pose = None        # (x, y, yaw) of the ground truth when driving began
        self._pose = None
        self._path_m = 0.0
        self._odo_path_m = 0.0
        self._odo_start = None
        self.time_in = {p: 0.0 for p in PHASES}
        self.max_command = [0.0, 0.0, 0.0]
        self.max_truth_vx = 0.0
        self.min_truth_vx = 0.0

    # -- helpers -------------------------------------------------------------------------
    def _event(self, text):
        self.events.append((round(self.t_s, 3), text))
        if self.status is not None:
            self.status.message("[%7.2f s] %s" % (self.t_s, text))

    def _poll(self):
        for intent in self.source.poll(self.t_s):
            self.controller.handle(intent)

    def _advance(self):
        """One period of time passed (after the session waited)."""
        self.ticks += 1
        self.t_s = self.ticks * self.dt
        self.time_in[self.phase] += self.dt
        if self.pacer is not None:
            self.pacer.wait(self.t_s)

    def _read(self):
        """Telemetry, ground truth and the estimates after a period."""
        s = self.session.telemetry()
        self.sample = s
        if s is None:
            return
        if s.tick != self._last_tick:
            self._last_tick = s.tick
            self._last_tick_s = self.t_s
        if self._ground is None:
            self._ground = self.session.plant_state() is not None
        contacts = self.output.contacts if (self.output is not None
                                            and self.phase == "trot") else (1, 1, 1, 1)
        _, _, yaw = roll_pitch_yaw(s.quat)
        x0, y0 = self.odometry.x, self.odometry.y
        x, y, a = self.odometry.update(s.q, s.dq, contacts, yaw, self.dt)
        dx, dy = (x - x0) / self.dt, (y - y0) / self.dt
        c, sn = math.cos(a), math.sin(a)
        self.measured.update((c * dx + sn * dy, -sn * dx + c * dy, s.gyro[2]), self.dt)
        if self.phase in ("stand", "trot"):
            if self._odo_start is None:
                self._odo_start = (x0, y0, a)
            self._odo_path_m += math.hypot(x - x0, y - y0)
        if self._ground:
            st = self.session.plant_state()
            _, _, gyaw = roll_pitch_yaw(st.base_quat)
            vxw, vyw = float(st.base_lin_vel[0]), float(st.base_lin_vel[1])
            c, sn = math.cos(gyaw), math.sin(gyaw)
            tv = self.truth.update((c * vxw + sn * vyw, -sn * vxw + c * vyw,
                                    float(st.base_ang_vel[2])), self.dt)
            pose = (float(st.base_pos[0]), float(st.base_pos[1]), gyaw)
            if self.phase in ("stand", "trot"):
                if self._start_pose is None:
                    self._start_pose = pose
                elif self._pose is not None:
                    self._path_m += math.hypot(pose[0] - self._pose[0], pose[1] - self._pose[1])
                self.max_truth_vx = max(self.max_truth_vx, tv[0])
                self.min_truth_vx = min(self.min_truth_vx, tv[0])
            self._pose = pose
            self._ground_state = st

    def _check_robot(self):
        """The fault reason, or None while the robot is in a control mode on a fresh link."""
        s = self.sample
        if s is None:
            return "no telemetry"
        if self.t_s - self._last_tick_s > self.link_timeout_s:
            return "link lost: no new telemetry for %.2f s" % (self.t_s - self._last_tick_s)
        if s.mode not in CONTROL_MODES:
            return "firmware left the control mode: mode %s, status %s" % (
                s.mode, ",".join(status_names(s.status)) or "-")
        return None

    def _enter_fault(self, reason):
        self.fault = reason
        self.phase = "fault"
        self._event("FAULT: %s; robot damped (DISARM)" % reason)
        self.session.disarm()
        self.controller.active = False
        self.controller._reset_motion()

    def _publish(self, commanded_targets=True):
        if self.view is None or self.ticks % self.view_every:
            return
        telemetry = self.session.client.telemetry()
        c = self.controller.command
        commanded = None
        if commanded_targets and self.output is not None:
            commanded = {"vx": c[0], "vy": c[1], "yaw_rate": c[2],
                         "foot_targets": [v for p in self.output.foot_positions for v in p]}
        try:
            ground_truth = None
            if self._ground_state is not None:
                from host_sdk.scene import ground_truth_of   # the view's own (it imports it)
                ground_truth = ground_truth_of(self._ground_state)
            self.view.publish_telemetry(telemetry, commanded=commanded,
                                        ground_truth=ground_truth)
        except Exception as e:   # the view must never stop the robot's loop
            self._event("view error (view closed): %s" % e)
            self.view = None

    def _record(self):
        c = self.controller
        s = self.sample
        self.trace.append({
            "t_s": self.t_s, "phase": self.phase, "command": c.command, "target": c.target,
            "deadman": c.deadman, "measured": self.measured.value,
            "truth": self.truth.value if self._ground else None,
            "pose": self._pose, "body_height_m": c.body_height_m, "pitch_rad": c.pitch_rad,
            "roll_rad": c.roll_rad, "mode": None if s is None else s.mode,
            "status": None if s is None else s.status})

    # -- the status block ----------------------------------------------------------------
    def status_lines(self):
        """The status block: lines of at most about 80 characters (an SSH terminal).

        1. phase, commanded velocity (vx, vy m/s, yaw rad/s), body height, pitch, roll;
        2. measured velocity (leg odometry and gyro) and, in the emulator, ground truth;
        3. firmware mode, armed, fault bits; 4. link health (telemetry frames, CRC errors,
        sequence gaps host/firmware, age of the last frame); 5. the input (last intent,
        dead-man, lost); 6. the keys.
        A fault adds its reason."""
        c = self.controller
        cmd = c.command
        m = self.measured.value
        s = self.sample
        phase = self.phase
        if phase == "trot" and not c.wants_walk:
            phase = "trot (stopping)"
        elif phase == "stand" and c.trot:
            phase = "stand (trot on)"
        lines = ["%-15s cmd vx=%+.2f vy=%+.2f yaw=%+.2f  h=%.3f pitch=%+.2f roll=%+.2f" % (
            phase.upper() if phase == "fault" else phase, cmd[0], cmd[1], cmd[2],
            c.body_height_m, c.pitch_rad, c.roll_rad)]
        line = "measured vx=%+.2f vy=%+.2f yaw=%+.2f" % m
        if self._ground:
            line += " | truth vx=%+.2f vy=%+.2f yaw=%+.2f" % self.truth.value
        lines.append(line)
        if s is not None:
            names = status_names(s.status)
            faults = [n for n in names if n != "ARMED"]
            lines.append("firmware %s %s  faults: %s" % (
                s.mode, "armed" if "ARMED" in names else "disarmed", ",".join(faults) or "none"))
        else:
            lines.append("firmware: no telemetry")
        ls = self.session.link_stats()
        fw = ls.get("firmware") or {}
        last = "never" if c.last_input_s is None else "%.1f s ago" % (self.t_s - c.last_input_s)
        lines.append("link: %d frames, %d CRC errors, gaps %d host / %s firmware, "
                     "last %.0f ms ago" % (
                         ls.get("telemetry_frames", 0), ls.get("crc_errors", 0),
                         ls.get("telemetry_dropped", 0), fw.get("rx_seq_gaps", "?"),
                         1e3 * (self.t_s - self._last_tick_s)))
        lines.append("input %s: %s%s" % (
            self.source.name, "LOST (%s)" % c.input_lost if c.input_lost else "last " + last,
            ", dead-man (velocity to zero)" if c.deadman and not c.input_lost else ""))
        lines.append(self.help)
        if self.fault is not None:
            lines.append("FAULT: %s" % self.fault)
            lines.append("robot damped. Quit: Esc / Ctrl-C%s" % (
                "; L1 re-activates" if "gamepad" in self.source.name else ""))
        return lines

    def _show(self, force=False):
        if self.status is not None and (force or self.status.due(self.t_s)):
            self.status.show(self.t_s, self.status_lines(), force=force)

    # -- phases --------------------------------------------------------------------------
    def _stand_up(self):
        """Arm and stand up from the current pose (the locomotion driver's stand-up)."""
        self.phase = "standing up"
        self._event("arming and standing up")
        c = self.controller
        c.body_height_m = self.settings.body_height_m
        c.pitch_rad = c.roll_rad = 0.0

        def progress(t_s, total_s, phase, row):
            self._advance()
            self._read()
            self._poll()
            self._show()
            self._publish(commanded_targets=False)
            if c.quit or not c.active:
                raise _StopRequested()

        try:
            traj = run_trot(self.session, seconds=0.0, mode=self.mode, gait=self.gait,
                            progress=progress, disarm_at_end=False)
        except _StopRequested:
            self.session.disarm()
            self.phase = "inactive"
            self._event("stand-up interrupted; disarmed")
            return
        except PupperError as e:
            self._enter_fault("stand-up failed: %s" % e)
            return
        if traj.failed:
            self._enter_fault(traj.failure_reason)
            return
        h = self.settings.body_height_m
        self.stand_planner.reset(body_height_m=h)
        self.phase = "stand"
        self._stand_since = self.t_s
        self._event("standing")

    def _drive_tick(self):
        c = self.controller
        command = c.update(self.t_s, self.dt)
        if self.phase == "stand" and c.wants_walk:
            self.trot_planner.reset(body_height_m=self.stand_planner.body_height_m)
            self.phase = "trot"
            self._zero_ticks = 0
            self._stand_since = None
            self._event("trot")
        elif self.phase == "trot":
            if c.wants_walk:
                self._zero_ticks = 0
            else:
                self._zero_ticks += 1
                if self._zero_ticks > self.cycle_ticks and all(self.output.contacts):
                    self.stand_planner.reset(body_height_m=self.trot_planner.body_height_m)
                    self.phase = "stand"
                    self._stand_since = self.t_s
                    self._event("stand")
        planner = self.trot_planner if self.phase == "trot" else self.stand_planner
        self.output = planner.step(command)
        for i in range(3):
            self.max_command[i] = max(self.max_command[i], abs(c.command[i]))
        self.session.send(command_for(self.mode, self.gait, planner, self.output))

    def run(self):
        """Drive until quit (or ``max_seconds``); returns ``summary()``."""
        c = self.controller
        self.session.connect()
        self._read()
        self._last_tick_s = self.t_s
        self._event("connected (%s); input: %s" % (self.session.port, self.source.name))
        while True:
            self._poll()
            if c.quit:
                break
            if self.max_seconds is not None and self.t_s >= self.max_seconds:
                self._event("time limit %.1f s" % self.max_seconds)
                break
            lost = self.source.lost is not None
            if lost and self._lost_since is None:
                self._lost_since = self.t_s
            if lost and (self.phase in ("inactive", "fault") or (
                    self.phase == "stand" and self._stand_since is not None
                    and self.t_s - max(self._stand_since, self._lost_since)
                    >= self.lost_exit_s)):
                self._event("input lost (%s): ending" % self.source.lost)
                break
            if self.phase in ("inactive", "fault"):
                if c.active and not lost:
                    self.fault = None
                    self._stand_up()
                    continue
                self.session.wait(self.dt)
                self._advance()
                self._read()
            else:
                if not c.active:
                    self.session.disarm()
                    self.phase = "inactive"
                    self._event("deactivated: disarmed (damped)")
                    continue
                try:
                    self._drive_tick()
                    self.session.wait(self.dt)
                    self._advance()
                    self._read()
                except PupperError as e:
                    self._enter_fault("link: %s" % e)
                    continue
                reason = self._check_robot()
                if reason is not None:
                    self._enter_fault(reason)
            self._show()
            self._publish()
            if self.trace is not None:
                self._record()
        self._show(force=True)
        return self.summary()

    # -- result --------------------------------------------------------------------------
    def summary(self):
        """What happened, JSON-friendly: distance travelled (ground truth in the emulator,
        else leg odometry) in the frame of the robot's heading when it first stood
        (forward_m, lateral_m, path_m), time per phase, the largest commanded and
        measured speeds, the final state, faults, link statistics and the event log."""
        c = self.controller
        out = {"port": self.session.port, "session": self.session.kind,
               "input": self.source.name, "mode": self.mode, "seconds": round(self.t_s, 3),
               "phase": self.phase, "fault": self.fault,
               "time_in_phase_s": {k: round(v, 3) for k, v in self.time_in.items()},
               "command": list(c.command), "target": list(c.target),
               "max_command": {"vx": self.max_command[0], "vy": self.max_command[1],
                               "yaw_rate": self.max_command[2]},
               "measured": list(self.measured.value), "deadman": c.deadman,
               "input_lost": c.input_lost, "body_height_m": c.body_height_m,
               "events": [[t, e] for t, e in sorted(self.events + c.events,
                                                       key=lambda ev: ev[0])]}
        if self._ground and self._start_pose is not None and self._pose is not None:
            x0, y0, yaw0 = self._start_pose
            dx, dy = self._pose[0] - x0, self._pose[1] - y0
            out["distance"] = {"source": "ground truth",
                               "forward_m": math.cos(yaw0) * dx + math.sin(yaw0) * dy,
                               "lateral_m": -math.sin(yaw0) * dx + math.cos(yaw0) * dy,
                               "path_m": self._path_m,
                               "heading_change_rad": wrap_angle(self._pose[2] - yaw0)}
            out["truth"] = list(self.truth.value)
            out["max_truth_vx"] = self.max_truth_vx
            out["min_truth_vx"] = self.min_truth_vx
        elif self._odo_start is not None:
            x0, y0, a0 = self._odo_start
            dx, dy = self.odometry.x - x0, self.odometry.y - y0
            out["distance"] = {"source": "leg odometry",
                               "forward_m": math.cos(a0) * dx + math.sin(a0) * dy,
                               "lateral_m": -math.sin(a0) * dx + math.cos(a0) * dy,
                               "path_m": self._odo_path_m}
        s = self.sample
        if s is not None:
            out["firmware_mode"] = s.mode
            out["firmware_status"] = status_names(s.status)
        out["faults"] = self.session.faults()
        out["link"] = self.session.link_stats()
        return out


def run_teleop(session, source, **kwargs):
    """``TeleopDriver(session, source, **kwargs).run()``: the summary dict."""
    return TeleopDriver(session, source, **kwargs).run()


__all__ = ["TeleopDriver", "run_teleop", "StatusLine", "Pacer", "VelocityEstimate"]
