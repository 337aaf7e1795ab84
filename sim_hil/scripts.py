"""Lockstep host scripts on the SDK client: the stand-up, and the watchdog scenario.

    emu = Emulator(seed=0, link="queue", initial="lying")
    with sdk_port.lockstep_client(emu) as robot:        # host_sdk.Pupper, in lockstep
        script = StandController(stand_s=1.0, hold_s=0.5, after=trot)
        script.run(robot, 3.0, on_tick=check)            # check(robot, script) each tick

They drive the emulator through ``host_sdk.Pupper`` on ``sim_hil.sdk_port.LockstepTransport``
(the client's requests and the transport's clock step it), so every byte goes through the
SDK's encoder and decoder, as a user's script does. ``pupper sim run`` (by name, through
``host_sdk.extensions``), the emulator's wire-level tests and ``benchmarks.stuck_encoder``
use them.
"""
from sim_hil.runner import TICK_S, standing_pose


class StandController:
    """A lockstep host script on a ``host_sdk.Pupper`` (``sim_hil.sdk_port.lockstep_client``
    or the ``sim:clock=lockstep`` port): ARM, then JOINT_PD from the measured pose to
    ``q_target`` (default: the standing pose) with a smooth (cubic) interpolation over
    ``stand_s``, then hold it. Commands go out every ``period_ms``. ``after`` (optional)
    takes over once the stand is done: ``after(robot, script)`` is called every tick.

    ``run(robot, seconds)`` drives it tick by tick. ``phase`` is one of
    arm/stand/hold/after/failed; ``log`` lists (tick, event).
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
        self.phase = "arm"
        self.log = []
        self.ticks = 0          # the emulator's tick count as this tick's action began
        self._t0_ms = None
        self._q0 = None
        self._sent_ms = -10 ** 9
        self.stop_commanding = False

    def run(self, robot, seconds, on_tick=None):
        """Drive ``robot`` for ``seconds`` of simulated time: this script's action, then
        ``on_tick(robot, self)`` (True stops early), then the transport's clock runs the
        emulator to the next tick with something to do (every tick with ``on_tick`` or an
        ``after``, else the next command). Returns the ticks run."""
        transport = robot.transport
        emu = transport.emulator
        sleep = transport.clock.sleep
        start = emu.ticks
        end = start + int(round(float(seconds) / TICK_S))
        while emu.ticks < end:
            self.step(robot, emu.ticks)
            if on_tick is not None and on_tick(robot, self):
                break
            ticks = 1 if on_tick is not None else self.idle_ticks(emu.ticks)
            ticks = min(ticks, end - emu.ticks)
            if ticks > 0:
                sleep(ticks * TICK_S)
            robot.telemetry()       # take what the ticks sent (the client keeps the newest)
        return emu.ticks - start

    def idle_ticks(self, ticks):
        """Emulator ticks from tick ``ticks`` until this script next has something to do:
        the next command while it stands or holds, else 1 (an ``after`` runs every tick)."""
        if self.after is None and self.phase in ("stand", "hold"):
            return max(1, self._sent_ms + self.period_ms - ticks)
        return 1

    def _event(self, what):
        self.log.append((self.ticks, what))

    def step(self, robot, ticks):
        """This script's action at emulator tick ``ticks`` (ARM blocks: the client's
        request steps the emulator until the answer)."""
        from host_sdk.errors import PupperError
        self.ticks = ticks
        if self.phase == "arm":
            try:
                robot.arm()
            except PupperError as e:
                self.phase = "failed"
                self._event("ARM refused: %s" % e)
                return None
            self.ticks = ticks = robot.transport.emulator.ticks
            self._event("armed")
            self.phase = "stand"
            self._q0 = [float(x) for x in robot.telemetry().q]
            self._t0_ms = ticks
        if self.phase in ("stand", "hold"):
            t = (ticks - self._t0_ms) * 1e-3
            if self.phase == "stand" and t >= self.stand_s:
                self.phase = "hold"
                self._event("standing")
            if self.phase == "hold" and self.hold_s is not None and \
                    t >= self.stand_s + self.hold_s and self.after is not None:
                self.phase = "after"
                self._event("hold done")
        if self.phase in ("stand", "hold") and not self.stop_commanding:
            if ticks - self._sent_ms >= self.period_ms:
                self._sent_ms = ticks
                self.send_pose(robot, (ticks - self._t0_ms) * 1e-3)
        elif self.phase == "after":
            from host_sdk.errors import CommandRejected
            try:
                return self.after(robot, self)
            except CommandRejected as e:    # an earlier command's NACK (e.g. disarmed)
                self._event("rejected: %s" % e)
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

    def send_pose(self, robot, t):
        """Send the pose of ``t``; a NACK of an earlier command (the client raises it on the
        next send) is logged and the pose goes out again next tick."""
        from host_sdk.commands import JointPDCommand
        from host_sdk.errors import CommandRejected
        q, dq = self.pose_at(t)
        try:
            return robot.send(JointPDCommand(q_ref=q, dq_ref=dq, kp=self.kp, kd=self.kd))
        except CommandRejected as e:
            self._sent_ms = -10 ** 9
            self._event("rejected: %s" % e)
            return None


def hold_then_watchdog(robot, hold_s=0.5, after_s=1.3, q_target=None, stand_s=0.0):
    """The firmware-in-the-loop comparison scenario on a lockstep ``host_sdk.Pupper``:
    ARM, JOINT_PD hold of ``q_target`` (default: the standing pose) for ``hold_s``, then
    the host goes silent for ``after_s`` (watchdog: DAMPING, later IDLE).

    Returns {"log", "mode_changes", "q" (per-tick joint angles), "faults", "nacks",
    "phase"}.
    """
    emu = robot.transport.emulator
    ctl = StandController(q_target=q_target, stand_s=stand_s)
    qs = []
    start = {"ms": None}
    nacks = []
    remove = robot.on_event(lambda ev: nacks.append((ev["code"], ev["detail"]))
                            if ev.get("type") == "NACK" else None)

    def on_tick(r, script):
        ticks = script.ticks
        if script.phase in ("stand", "hold") and start["ms"] is None:
            start["ms"] = ticks
        if start["ms"] is not None:
            if ticks - start["ms"] >= int(round((stand_s + hold_s) * 1000)):
                script.stop_commanding = True
            qs.append(tuple(float(x) for x in emu.plant.state().q))
            if ticks - start["ms"] >= int(round((stand_s + hold_s + after_s) * 1000)):
                return True
        return script.phase == "failed"

    try:
        ctl.run(robot, stand_s + hold_s + after_s + 1.0, on_tick)
    finally:
        remove()
    return {"log": list(ctl.log), "mode_changes": list(emu.mode_changes), "q": qs,
            "faults": [(f["code"], f["joint"]) for f in robot.faults], "nacks": nacks,
            "phase": ctl.phase}
