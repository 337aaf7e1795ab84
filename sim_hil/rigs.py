"""The emulated rigs the SDK drives: the dyno and the Scramble plant.

These are the emulator's extensions of the SDK. ``host_sdk`` finds them by name in its
table ``host_sdk.extensions.EMULATOR_PARTS`` and imports this module on first use, so the
SDK never imports the emulator; this module implements the SDK's interfaces (the rig of
``host_sdk.characterize``) and raises its errors. The robot is driven through the SDK
client (``host_sdk.Pupper``) on the lockstep ``sim`` transport (``sim_hil.sdk_port``), as
``open_session("sim")`` drives it for the trot.

- ``SimDyno``: the ``dyno`` scene in lockstep for ``host_sdk.characterize`` (see there).
- ``scramble_plant``: the plant with the Scramble course's obstacles in its MuJoCo scene.
"""
import math

import numpy as np

from firmware_py import actuator, robot
from host_sdk.characterize import TICK_S, CharacterizeError, ThermalEstimate
from host_sdk.client import Mode, Pupper, status_names
from host_sdk.commands import TorqueCommand
from sim_hil.dyno_rig import DynoRig
from sim_hil.plant import Plant

# the dyno's travel: the firmware's position limits, and the passes laid out within them
Q_LIMIT_RAD = 6.28                 # firmware config bound is +/-2 pi (float32-safe value)
Q_TRAVEL_RAD = 5.5                 # passes run within +/- this
REPOSITION_SPEED_RAD_S = 20.0
SPEED_SETTLE_S = 0.03              # extra settle after the load changes speed
SESSION_ID = 0x5EED                # a fixed HELLO session id: a seed fixes every byte

class SimDyno:
    """The emulator's dyno with the firmware in the loop, driven through ``host_sdk.Pupper``
    on the lockstep ``sim`` transport (``client``; its emulator is ``emu``).

    ``run(speed_rad_s, current, duration_s, record_after_s)`` holds the load at
    ``speed_rad_s`` (joint side) while commanding ``current`` (A, joint side; a number or
    ``f(t_s)``) through the firmware's TORQUE path, and returns the samples recorded after
    ``record_after_s``: dict of arrays ``t_s``, ``current_cmd_a``, ``current_a``
    (telemetry), ``speed_rad_s`` (telemetry), ``torque_nm`` (dyno sensor, joint side),
    ``q_rad``, ``status``. Travel is managed: a run that would leave +/-``Q_TRAVEL_RAD``
    first returns the shaft (zero current) to the start of a pass.
    """

    def __init__(self, firmware="cpython", seed=0, can="direct", current_limit_a=10.0,
                 mp_options=None):
        self.joint = 0
        self.sign = float(robot.DIRECTION_SIGNS[self.joint])
        self.plant = Plant(scene="dyno", seed=int(seed), can=can)
        self._rig = DynoRig(self.plant, self.joint)
        port = "sim:scene=dyno,clock=lockstep,seed=%d,can=%s,firmware=%s" % (
            int(seed), can, firmware)
        if mp_options and "heapsize" in mp_options:
            port += ",heapsize=%s" % mp_options["heapsize"]
        try:
            self.client = Pupper.connect(port, timeout=0.5, session_id=SESSION_ID,
                                         plant=self._rig)
        except BaseException:
            self.plant.close()
            raise
        self.emu = self.client.transport.emulator
        self._clock = self.client.transport.clock
        self.firmware = firmware
        self.current_limit_a = float(current_limit_a)
        self.thermal = ThermalEstimate()
        self.sim_s = 0.0
        self.cooling_s = 0.0
        self.repositions = 0
        self._speed = None
        self._zero_tail = [0.0] * (robot.NUM_JOINTS - 1)
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    # -- session ------------------------------------------------------------------------
    def _start(self):
        """Open the joint's travel (position limits), set the current limit and a 200 ms
        watchdog, ARM, and settle at zero current."""
        client = self.client
        cfg = client.get_config()
        q_min = list(cfg.q_min)
        q_max = list(cfg.q_max)
        q_min[self.joint] = -Q_LIMIT_RAD
        q_max[self.joint] = Q_LIMIT_RAD
        client.set_config(cfg, q_min=q_min, q_max=q_max,
                          current_limit_a=self.current_limit_a, watchdog_timeout_ms=200)
        client.arm()
        self.set_speed(0.0)
        self._send_current(0.0)
        self._tick_n(20, 0.0)

    def close(self):
        self.client.close(disarm=False)
        self.plant.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def describe(self):
        return {"kind": "emulator dyno (lockstep, firmware in the loop)",
                "firmware": self.firmware, "joint": self.joint,
                "current_limit_a": self.current_limit_a,
                "measurement": "dyno torque sensor (plant), telemetry current and speed",
                "command_path": "TORQUE_COMMAND through the firmware's actuator model",
                "repositions": self.repositions, "cooling_s": self.cooling_s}

    # -- low level ----------------------------------------------------------------------
    @property
    def q_rad(self):
        """Physical shaft angle, joint side."""
        return self.sign * self.plant.physics.angle_rad

    def set_speed(self, speed_rad_s):
        if self._speed != speed_rad_s:
            self.plant.set_load_speed(self.sign * float(speed_rad_s))
            self._speed = float(speed_rad_s)

    def _send_current(self, current_a):
        t = self.client.telemetry()
        tau = actuator.torque_from_current(float(current_a), t.dq[self.joint])
        self.client.send(TorqueCommand([tau] + self._zero_tail))

    def _check_mode(self):
        t = self.client.telemetry()
        if t.mode != Mode.TORQUE:
            raise CharacterizeError(
                "firmware left TORQUE mode (mode %s, status %s; faults %s)"
                % (t.mode_name, "|".join(status_names(t.status)),
                   [(f["code"], f["joint"]) for f in self.client.faults][-5:]))

    def _tick_n(self, n, current, rec=None, t0_s=0.0):
        """Run ``n`` ticks commanding ``current`` (number or f(t)); optional recording."""
        client = self.client
        sleep = self._clock.sleep
        plant = self.plant
        j = self.joint
        sign = self.sign
        const = not callable(current)
        for k in range(n):
            t = t0_s + k * TICK_S
            i_cmd = current if const else current(t)
            self._send_current(i_cmd)
            if rec is not None and k >= rec["from"]:
                tel = client.telemetry()
                rec["t_s"].append(t)
                rec["current_cmd_a"].append(i_cmd)
                rec["current_a"].append(tel.current[j])
                rec["speed_rad_s"].append(tel.dq[j])
                rec["torque_nm"].append(sign * plant.dyno_torque_nm())
                rec["q_rad"].append(tel.q[j])
                rec["status"].append(tel.status)
            sleep(TICK_S)
        client.telemetry()
        self.sim_s += n * TICK_S

    def cool(self, seconds):
        """Zero current at standstill for ``seconds`` (thermal pause)."""
        self.set_speed(0.0)
        n = int(round(seconds / TICK_S))
        self._tick_n(n, 0.0)
        self.thermal.advance(0.0, n * TICK_S)
        self.cooling_s += n * TICK_S

    def move_to(self, q_target):
        """Return the shaft to ``q_target`` at zero current (load-driven), then stop."""
        q = self.q_rad
        if abs(q - q_target) > 0.05:
            self.repositions += 1
            v = math.copysign(REPOSITION_SPEED_RAD_S, q_target - q)
            self.set_speed(v)
            n = int(abs(q_target - q) / REPOSITION_SPEED_RAD_S / TICK_S)
            self._tick_n(max(n, 1), 0.0)
            self.thermal.advance(0.0, n * TICK_S)
        self.set_speed(0.0)
        self._tick_n(10, 0.0)
        self.thermal.advance(0.0, 10 * TICK_S)

    # -- experiments --------------------------------------------------------------------
    def run(self, speed_rad_s, current, duration_s, record_after_s, current_rms_a=None):
        """One constant-speed segment; see the class docstring."""
        w = float(speed_rad_s)
        dur = float(duration_s)
        extra = SPEED_SETTLE_S if self._speed != w else 0.0
        travel = abs(w) * (dur + extra)
        if travel > 2.0 * Q_TRAVEL_RAD:
            raise CharacterizeError("segment of %.2f s at %g rad/s needs %.1f rad of travel; "
                                    "the rig has %.1f" % (dur, w, travel, 2 * Q_TRAVEL_RAD))
        q_end = self.q_rad + math.copysign(travel, w) if w else self.q_rad
        if w and abs(q_end) > Q_TRAVEL_RAD:
            self.move_to(-math.copysign(Q_TRAVEL_RAD, w))
            extra = SPEED_SETTLE_S
        if abs(self.q_rad) > Q_TRAVEL_RAD + 0.3:
            self.move_to(0.0)
            extra = SPEED_SETTLE_S
        if current_rms_a is None:
            if callable(current):
                ts = np.arange(0.0, dur, TICK_S)
                current_rms_a = float(np.sqrt(np.mean([current(t) ** 2 for t in ts])))
            else:
                current_rms_a = abs(float(current))
        pause = self.thermal.cooling_s(current_rms_a, dur + extra)
        if pause > 0.0:
            q_keep = self.q_rad
            self.cool(pause)
            self.move_to(q_keep)
            extra = SPEED_SETTLE_S
        self.set_speed(w)
        if extra:
            first = current if not callable(current) else current(0.0)
            self._tick_n(int(round(extra / TICK_S)), first)
        n = int(round(dur / TICK_S))
        rec = {"from": int(round(record_after_s / TICK_S)), "t_s": [], "current_cmd_a": [],
               "current_a": [], "speed_rad_s": [], "torque_nm": [], "q_rad": [],
               "status": []}
        self._tick_n(n, current, rec)
        self.thermal.advance(current_rms_a, dur + extra)
        self._check_mode()
        out = {k: np.asarray(v, dtype=float) for k, v in rec.items() if k != "from"}
        out["status"] = np.asarray(rec["status"], dtype=np.int64)
        return out


def scramble_plant(seed, obstacle_geoms):
    """The flat scene's plant, lying, with ``obstacle_geoms`` (``sim_hil`` box geoms: name,
    centre ``pos``, half extents ``size``, m) in its MuJoCo scene."""
    return Plant(scene="flat", seed=seed, initial="lying", obstacles=obstacle_geoms)
