"""The emulated rigs the SDK drives: the lockstep session, the dyno, the Scramble plant.

These are the emulator's extensions of the SDK. ``host_sdk`` finds them by name in its
table ``host_sdk.extensions.EMULATOR_PARTS`` and imports this module on first use, so the
SDK never imports the emulator; this module implements the SDK's interfaces (the session
of ``host_sdk.locomotion``, the rig of ``host_sdk.characterize``) and raises their errors.

- ``LockstepSession``: the emulator (``sim_hil.runner.Emulator``) in this process on its
  queue link, stepped in simulated time (as fast as the machine allows, deterministic for a
  seed); the firmware in the loop is the real core (CPython or the MicroPython port). It is
  what ``open_session("sim")`` gives (``pupper demo``, ``pupper trot --port sim``, the
  benchmarks, ``pupper teleop --port sim``).
- ``SimDyno``: the ``dyno`` scene in lockstep for ``host_sdk.characterize`` (see there).
- ``scramble_plant``: the plant with the Scramble course's obstacles in its MuJoCo scene.
"""
import math

import numpy as np

from firmware_py import actuator, robot
from host_sdk.characterize import TICK_S, CharacterizeError, ThermalEstimate
from host_sdk.locomotion import LocomotionError, Sample
from protocol import schema
from sim_hil.dyno_rig import DynoRig
from sim_hil.plant import Plant
from sim_hil.runner import Emulator, status_names

# the dyno's travel: the firmware's position limits, and the passes laid out within them
Q_LIMIT_RAD = 6.28                 # firmware config bound is +/-2 pi (float32-safe value)
Q_TRAVEL_RAD = 5.5                 # passes run within +/- this
REPOSITION_SPEED_RAD_S = 20.0
SPEED_SETTLE_S = 0.03              # extra settle after the load changes speed

class LockstepSession:
    """The emulator in lockstep on its queue link (see the module docstring).

    ``emulator``: an existing ``sim_hil.runner.Emulator`` built with ``link="queue"``, or
    None to build one from ``firmware`` ("cpython" | "micropython"), ``seed``, ``can``,
    ``initial`` and ``plant`` (e.g. a ``Plant`` with obstacles). ``power_sample_ms``: the
    plant's electrical power is sampled every this many ticks (coprime with the 10 ms
    controller period so the samples sweep its phase) and integrated into
    ``energy_j`` / ``energy_net_j``.
    """

    kind = "lockstep"
    has_ground_truth = True

    def __init__(self, emulator=None, firmware="cpython", seed=0, can="direct",
                 initial="lying", plant=None, power_sample_ms=3, mp_options=None):
        if emulator is None:
            emulator = Emulator(scene="flat", seed=seed, can=can, firmware=firmware,
                                link="queue", initial=initial, plant=plant,
                                mp_options=mp_options)
        if emulator.host is None:
            raise LocomotionError("LockstepSession needs an Emulator with link='queue'")
        self.emulator = emulator
        self.host = emulator.host
        self.port = "sim (lockstep, %s firmware)" % emulator.firmware_kind
        self.energy_j = 0.0          # integral of max(0, total electrical power)
        self.energy_net_j = 0.0      # integral of total electrical power (regen counted)
        self._psample = max(1, int(power_sample_ms))
        self._tele_last_seq = None
        self.telemetry_frames = 0
        self.telemetry_dropped = 0
        self.host.on_message = self._on_message
        self._connected = False
        self.t0_s = emulator.sim_time_s

    # -- link --------------------------------------------------------------------------
    def _on_message(self, m):
        # The firmware numbers every frame it sends (TELEMETRY, ACK, FAULT...) from one
        # counter: a gap in it is a lost frame (counted as dropped telemetry, like the SDK).
        last = self._tele_last_seq
        if last is not None:
            d = (m.seq - last) & 0xFFFF
            if 1 < d < 0x8000:
                self.telemetry_dropped += d - 1
        self._tele_last_seq = m.seq
        if m.name == "TELEMETRY":
            self.telemetry_frames += 1

    def _hook(self, emu):
        if emu.ticks % self._psample == 0:
            p = emu.plant.state().electrical_power_total_w
            dt = self._psample * 1e-3
            self.energy_net_j += p * dt
            if p > 0.0:
                self.energy_j += p * dt
        return None

    def _wait_for(self, predicate, timeout_s, what):
        if not self.emulator.run_until(lambda e: predicate(), timeout_s, self._hook):
            raise LocomotionError("emulator: no %s within %.3g s of simulated time"
                                  % (what, timeout_s))

    def connect(self, timeout_s=1.0):
        """HELLO handshake and the first telemetry frame."""
        if self._connected:
            return
        self.host.hello_ack = None
        self.host.hello()
        self._wait_for(lambda: self.host.hello_ack is not None, timeout_s, "HELLO_ACK")
        if self.host.hello_ack.result != 0:
            raise LocomotionError("firmware refused HELLO (code %d)" % self.host.hello_ack.result)
        self._wait_for(lambda: self.host.telemetry is not None, timeout_s, "telemetry")
        self._connected = True

    def _request(self, name, timeout_s=1.0):
        seq = self.host.send(name)
        self._wait_for(lambda: self.host.result(seq) is not None, timeout_s,
                       "answer to %s" % name)
        kind, msg = self.host.result(seq)
        if kind != "ACK":
            raise LocomotionError("%s refused by the firmware: %s" % (
                name, getattr(msg, "detail", msg)))

    def arm(self):
        """ARM. The firmware ends a session on DISARM, its watchdog and link silence, and
        then refuses ARM ("no session"): HELLO again and ARM once more."""
        self.connect()
        try:
            self._request("ARM")
        except LocomotionError as e:
            if "no session" not in str(e):
                raise
            self._connected = False
            self.connect()
            self._request("ARM")

    def disarm(self):
        try:
            self._request("DISARM")
        except LocomotionError:
            pass

    def send(self, command):
        """Send a typed motion command (``JointPDCommand``, ``CartesianImpedanceCommand``)."""
        name, fw = command.to_wire()
        return self.host.send(name, **fw)

    def wait(self, seconds):
        """Advance ``seconds`` of simulated time."""
        self.emulator.run_for(seconds, self._hook)

    def telemetry(self):
        m = self.host.telemetry
        return None if m is None else Sample.from_message(m)

    @property
    def time_s(self):
        return self.emulator.sim_time_s - self.t0_s

    @property
    def wall_s(self):
        return self.emulator.wall_s

    def plant_state(self):
        return self.emulator.plant.state()

    def link_stats(self):
        """Host side: frames decoded, CRC/malformed errors, TELEMETRY received and dropped
        (sequence gaps), NACKs, FAULTs; firmware side: its rx counters."""
        d = dict(self.host.decoder.stats)
        out = {"frames_rx": d.get("frames", 0), "crc_errors": d.get("crc_errors", 0),
               "malformed": d.get("malformed", 0), "frames_tx": self.host.seq,
               "telemetry_frames": self.telemetry_frames,
               "telemetry_dropped": self.telemetry_dropped,
               "nacks": len(self.host.nacks), "faults": len(self.host.faults)}
        m = self.host.telemetry
        if m is not None:
            out["firmware"] = {k: getattr(m, k) for k in (
                "rx_frames", "rx_crc_errors", "rx_malformed", "rx_seq_gaps", "rx_rejected")}
        return out

    def faults(self):
        names = [n for n, _ in schema.STATUS_BITS]
        return [{"code": f.code, "name": names[f.code] if 0 <= f.code < len(names) else
                 str(f.code), "joint": f.joint, "value": f.value, "tick": f.tick}
                for f in self.host.faults]

    def nacks(self):
        return [{"code": n.code, "detail": n.detail} for n in self.host.nacks]

    def close(self):
        self.emulator.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SimDyno:
    """The emulator's dyno with the firmware in the loop (lockstep, queue link).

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
        try:
            self.emu = Emulator(scene="dyno", seed=int(seed), can=can, firmware=firmware,
                                link="queue", plant=self._rig, mp_options=mp_options)
        except BaseException:
            self.plant.close()
            raise
        self.host = self.emu.host
        self.firmware = firmware
        self.current_limit_a = float(current_limit_a)
        self.thermal = ThermalEstimate()
        self.sim_s = 0.0
        self.cooling_s = 0.0
        self.repositions = 0
        self._speed = None
        self._zero_tail = [0.0] * (robot.NUM_JOINTS - 1)
        self._start()

    # -- session ------------------------------------------------------------------------
    def _wait(self, predicate, timeout_s, what):
        if not self.emu.run_until(lambda e: predicate(), timeout_s):
            raise CharacterizeError("emulator: no %s within %.2f s (firmware mode %s, "
                                    "status %s)" % (what, timeout_s, self.emu.mode_name,
                                                    self.emu.status))

    def _request(self, name, **fields):
        seq = self.host.send(name, **fields)
        self._wait(lambda: self.host.result(seq) is not None, 0.2, "answer to " + name)
        kind, msg = self.host.result(seq)
        if kind == "NACK":
            raise CharacterizeError("firmware refused %s: %s (code %d)"
                                    % (name, msg.detail, msg.code))
        return msg

    def _start(self):
        h = self.host
        h.hello()
        self._wait(lambda: h.hello_ack is not None and h.telemetry is not None, 0.5,
                   "HELLO_ACK")
        if h.hello_ack.result != 0:
            raise CharacterizeError("firmware refused HELLO (result %d)" % h.hello_ack.result)
        cfg = self._request("GET_CONFIG")
        fields = {f.name: getattr(cfg, f.name) for f in schema.BY_NAME["SET_CONFIG"].fields
                  if f.name != "persist"}
        q_min = list(fields["q_min"])
        q_max = list(fields["q_max"])
        q_min[self.joint] = -Q_LIMIT_RAD
        q_max[self.joint] = Q_LIMIT_RAD
        fields.update(q_min=q_min, q_max=q_max, current_limit_a=self.current_limit_a,
                      watchdog_timeout_ms=200)
        self._request("SET_CONFIG", persist=0, **fields)
        self._request("ARM")
        self.set_speed(0.0)
        self._send_current(0.0)
        self._tick_n(20, 0.0)

    def close(self):
        self.emu.close()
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
        t = self.host.telemetry
        w = t.dq[self.joint] if t is not None else 0.0
        tau = actuator.torque_from_current(float(current_a), w)
        self.host.send_values("TORQUE_COMMAND", [tau] + self._zero_tail)

    def _check_mode(self):
        if self.emu.mode != schema.MODE_TORQUE:
            raise CharacterizeError(
                "firmware left TORQUE mode (mode %s, status %s; faults %s)"
                % (self.emu.mode_name, "|".join(status_names(self.emu.status)),
                   [(f.code, f.joint) for f in self.host.faults][-5:]))

    def _tick_n(self, n, current, rec=None, t0_s=0.0):
        """Run ``n`` ticks commanding ``current`` (number or f(t)); optional recording."""
        host = self.host
        emu = self.emu
        plant = self.plant
        j = self.joint
        sign = self.sign
        const = not callable(current)
        for k in range(n):
            t = t0_s + k * TICK_S
            i_cmd = current if const else current(t)
            host.poll()
            self._send_current(i_cmd)
            if rec is not None and k >= rec["from"]:
                tel = host.telemetry
                rec["t_s"].append(t)
                rec["current_cmd_a"].append(i_cmd)
                rec["current_a"].append(tel.current[j])
                rec["speed_rad_s"].append(tel.dq[j])
                rec["torque_nm"].append(sign * plant.dyno_torque_nm())
                rec["q_rad"].append(tel.q[j])
                rec["status"].append(tel.status)
            emu.step()
        host.poll()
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
