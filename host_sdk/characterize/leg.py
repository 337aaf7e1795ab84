"""Characterisation on a real robot: one leg lifted with a known mass at the foot; the
output torque is the known gravity torque of leg and mass (``LegRig``)."""
import math
import time

import numpy as np

from firmware_py import robot
from host_sdk.characterize.model import (PAPER_BANDWIDTH_HZ, PAPER_MODEL, TICK_S,
                                         CharacterizeError)
from host_sdk.characterize.sweeps import summarize_points

LEG_SPEEDS_RAD_S = (-4.0, -2.0, -1.0, 1.0, 2.0, 4.0)
QUICK_LEG_SPEEDS_RAD_S = (-3.0, -1.0, 1.0, 3.0)
LEG_HIP_RAD = 0.9
LEG_KNEE_RANGE_RAD = (-2.0, -0.2)
LEG_BIN_RAD = 0.1
LEG_MAX_ACCEL_RAD_S2 = 3.0
ACCEL_SPAN = 5
GRAVITY_M_S2 = 9.81
BODE_NOTE = ("not measured on a lifted leg: a Bode plot of torque needs a torque sensor "
             "(the dyno); the leg's own motion only gives inertia x acceleration, whose "
             "inertia (rotor armature) is not known well enough to normalise a magnitude")


def knee_load_torque_nm(leg, q_abd, q_hip, q_knee, quat_wxyz, load_mass_kg):
    """Knee torque (Nm, joint side) that holds the lower leg and a point mass at the foot
    still against gravity: tau = -J_knee . (m_eff g_body), with m_eff = load + half the
    lower leg (its centre of mass is halfway along the knee->foot line, so its lever arm
    is half the foot's) and g_body the gravity vector in the body frame (from the
    attitude estimate ``quat_wxyz``, body to world)."""
    from firmware_py import kinematics
    w, x, y, z = (float(v) for v in quat_wxyz)
    # Third row of R (body -> world): world z in body coordinates; gravity = -g * that.
    zb = (2.0 * (x * z - w * y), 2.0 * (w * x + y * z), w * w - x * x - y * y + z * z)
    g_body = [-GRAVITY_M_S2 * c for c in zb]
    j = kinematics.leg_jacobian(leg, q_abd, q_hip, q_knee)
    m_eff = float(load_mass_kg) + 0.5 * robot.LOWER_LEG_MASS_KG
    col = (j[0][2], j[1][2], j[2][2])
    return -m_eff * (col[0] * g_body[0] + col[1] * g_body[1] + col[2] * g_body[2])


def bin_leg_samples(samples, leg, speed_rad_s, load_mass_kg, bin_rad=LEG_BIN_RAD,
                    min_samples=10, max_accel_rad_s2=None):
    """Constant-speed samples of a knee ramp -> points like ``measure_torque_current``'s.

    ``samples``: dicts with ``q`` (12), ``dq`` (12), ``current`` (12, joint side), ``quat``.
    Keeps samples whose knee speed is within 30 % of the ramp's and whose acceleration
    (``ddq_knee``, if given) is below ``max_accel_rad_s2``, bins them by the knee angle and
    gives per bin the mean current, speed and the known load torque."""
    k = 3 * leg + 2
    w = float(speed_rad_s)
    if max_accel_rad_s2 is None:
        max_accel_rad_s2 = LEG_MAX_ACCEL_RAD_S2
    bins = {}
    for smp in samples:
        dq = smp["dq"][k]
        if abs(dq - w) > 0.3 * abs(w):
            continue
        if abs(smp.get("ddq_knee", 0.0)) > max_accel_rad_s2:
            continue
        q = smp["q"]
        tau = knee_load_torque_nm(leg, q[3 * leg], q[3 * leg + 1], q[k], smp["quat"],
                                  load_mass_kg)
        b = int(math.floor(q[k] / bin_rad))
        bins.setdefault(b, []).append((smp["current"][k], dq, tau))
    points = []
    for b in sorted(bins):
        rows = bins[b]
        if len(rows) < min_samples:
            continue
        a = np.array(rows)
        # medians: a bin's few samples from a tracking transient do not pull it
        points.append({"speed_cmd_rad_s": w, "current_cmd_a": float("nan"),
                       "current_a": float(np.median(a[:, 0])),
                       "speed_rad_s": float(np.median(a[:, 1])),
                       "torque_nm": float(np.median(a[:, 2])),
                       "torque_std_nm": float(a[:, 2].std()),
                       "thermal_limited": False, "knee_bin_rad": (b + 0.5) * bin_rad,
                       "samples": len(rows)})
    return points


class LegRig:
    """A robot over the SDK with one leg lifted: its knee swept at constant speeds.

    The robot's body is held (a stand) so that leg ``leg`` hangs free with a known mass
    ``load_mass_kg`` at its foot. Every other joint holds its angle (JOINT_PD); the leg goes
    to abduction 0, hip ``hip_rad``, and the knee ramps across ``knee_range_rad`` at each
    speed (JOINT_PD with the ramp as reference and its speed as dq_ref). In the middle of a
    ramp the knee turns at constant speed, so the actuator's output torque is the gravity
    torque of lower leg and load (``knee_load_torque_nm``), and the telemetry reports the
    current the C610 measures: (current, speed, torque) points for the same fit.
    """

    def __init__(self, robot_client, leg=0, load_mass_kg=0.0, hip_rad=LEG_HIP_RAD,
                 knee_range_rad=LEG_KNEE_RANGE_RAD, kp_nm_per_rad=8.0, kd_nm_s_per_rad=0.3,
                 command_period_s=0.005):
        if leg not in range(4):
            raise CharacterizeError("leg must be 0..3 (FR, FL, BR, BL), got %r" % (leg,))
        if not load_mass_kg >= 0.0:
            raise CharacterizeError("load_mass_kg must be >= 0, got %r" % (load_mass_kg,))
        lo, hi = (float(x) for x in knee_range_rad)
        klo, khi = robot.KNEE_LIMITS_RAD
        if not klo < lo < hi < khi:
            raise CharacterizeError("knee_range_rad %r must lie inside the knee limits %r"
                                    % (knee_range_rad, robot.KNEE_LIMITS_RAD))
        self.robot = robot_client
        self.leg = leg
        self.load_mass_kg = float(load_mass_kg)
        self.hip_rad = float(hip_rad)
        self.knee_range_rad = (lo, hi)
        self.kp = float(kp_nm_per_rad)
        self.kd = float(kd_nm_s_per_rad)
        self.period_s = float(command_period_s)
        self.sim_s = None
        self._hold = None

    def describe(self):
        return {"kind": "robot, one leg lifted, known load (gravity torque)",
                "leg": robot.LEG_NAMES[self.leg], "joint": 3 * self.leg + 2,
                "load_mass_kg": self.load_mass_kg, "hip_rad": self.hip_rad,
                "knee_range_rad": list(self.knee_range_rad),
                "measurement": "telemetry current and speed; torque = gravity torque of "
                               "lower leg + load from the kinematics and the attitude"}

    def _command(self, q_ref, dq_ref):
        from host_sdk.commands import JointPDCommand
        kp = [self.kp * 2.0] * robot.NUM_JOINTS
        kd = [self.kd * 2.0] * robot.NUM_JOINTS
        b = 3 * self.leg
        kp[b:b + 3] = [self.kp] * 3
        kd[b:b + 3] = [self.kd] * 3
        self.robot.send(JointPDCommand(q_ref=q_ref, dq_ref=dq_ref, kp=kp, kd=kd))

    def _move(self, q_target, seconds):
        """Smooth (cubic) JOINT_PD move from the measured pose to ``q_target``."""
        q0 = [float(v) for v in self.robot.telemetry().q]
        n = max(1, int(round(seconds / self.period_s)))
        zero = [0.0] * robot.NUM_JOINTS
        t_next = time.monotonic()
        for i in range(1, n + 1):
            s = i / n
            h = 3 * s * s - 2 * s * s * s
            self._command([a + (b - a) * h for a, b in zip(q0, q_target)], zero)
            t_next += self.period_s
            time.sleep(max(0.0, t_next - time.monotonic()))
        self._hold = list(q_target)

    def _pose(self, knee):
        q = list(self._hold) if self._hold is not None else [
            float(v) for v in self.robot.telemetry().q]
        b = 3 * self.leg
        q[b:b + 3] = [0.0, self.hip_rad, knee]
        return q

    def ramp(self, speed_rad_s):
        """One constant-speed knee sweep; returns its telemetry samples."""
        w = float(speed_rad_s)
        if w == 0.0:
            raise CharacterizeError("speed_rad_s must be non-zero")
        lo, hi = self.knee_range_rad
        start, end = (lo, hi) if w > 0 else (hi, lo)
        self._move(self._pose(start), 0.6)
        self._hold_for(0.3)
        k = 3 * self.leg + 2
        duration = abs(end - start) / abs(w)
        zero = [0.0] * robot.NUM_JOINTS
        dq = list(zero)
        dq[k] = w
        q = self._pose(start)
        frames = []
        remove = self.robot.on_telemetry(frames.append)
        # The ramp runs on the firmware's clock (TELEMETRY.tick, 1 ms): on a robot that is
        # the wall clock; on an emulator that misses real-time slots it stays consistent
        # with the simulated motion.
        tick0 = self.robot.telemetry().tick
        try:
            t_next = time.monotonic()
            while True:
                t = ((self.robot.telemetry().tick - tick0) & 0xFFFFFFFF) * TICK_S
                if t >= duration:
                    break
                q[k] = start + w * t
                self._command(q, dq)
                t_next += self.period_s
                time.sleep(max(0.0, t_next - time.monotonic()))
        finally:
            remove()
        q[k] = end
        self._command(q, zero)
        self._hold = list(q)
        # frames received during the ramp, minus its first and last 15 % (acceleration),
        # each with the knee's acceleration (central difference over +/- ACCEL_SPAN frames)
        samples = []
        n = len(frames)
        h = ACCEL_SPAN
        for i in range(h, n - h):
            f = frames[i]
            rel = ((f.tick - tick0) & 0xFFFFFFFF) * TICK_S / duration
            if not 0.15 <= rel <= 0.85:
                continue
            a, b = frames[i - h], frames[i + h]
            dt = ((b.tick - a.tick) & 0xFFFFFFFF) * 1e-3
            if dt <= 0:
                continue
            samples.append({"q": f.q, "dq": f.dq, "current": f.current, "quat": f.quat,
                            "ddq_knee": (b.dq[k] - a.dq[k]) / dt})
        return samples

    def _hold_for(self, seconds):
        zero = [0.0] * robot.NUM_JOINTS
        n = max(1, int(round(seconds / self.period_s)))
        for _ in range(n):
            self._command(self._hold, zero)
            time.sleep(self.period_s)

    def measure(self, speeds_rad_s=LEG_SPEEDS_RAD_S, progress=None):
        points = []
        for n, w in enumerate(speeds_rad_s, 1):
            samples = self.ramp(w)
            points.extend(bin_leg_samples(samples, self.leg, w, self.load_mass_kg))
            if progress is not None:
                progress("knee ramps", n, len(speeds_rad_s))
        return points


def characterize_leg(port, leg="FR", load_mass_kg=0.0, quick=False, timeout_s=3.0,
                     progress=None, speeds_rad_s=None, **rig_options):
    """The torque/current measurement and fit on a robot with leg ``leg`` lifted (see
    ``LegRig``); returns a report like ``characterize`` with ``bode`` None."""
    from host_sdk.client import Pupper
    from host_sdk.commands import JointPDCommand
    legs = robot.LEG_NAMES
    index = legs.index(leg) if leg in legs else leg
    if index not in range(4):
        raise CharacterizeError("leg must be one of %s, got %r" % (", ".join(legs), leg))
    speeds = speeds_rad_s or (QUICK_LEG_SPEEDS_RAD_S if quick else LEG_SPEEDS_RAD_S)
    t0 = time.perf_counter()
    with Pupper.connect(port, timeout=timeout_s) as client:
        client.arm()
        rig = LegRig(client, index, load_mass_kg, **rig_options)
        client.send(JointPDCommand(q_ref=client.telemetry().q, kp=rig.kp * 2.0,
                                   kd=rig.kd * 2.0))
        points = rig.measure(speeds, progress=progress)
        client.disarm()
    if not points:
        raise CharacterizeError("no constant-speed samples: did the knee follow the ramps? "
                                "(check that the leg hangs free)")
    try:
        summary = summarize_points(points, reject_outliers=True)
    except CharacterizeError as e:
        raise CharacterizeError("%s; with a lifted leg the load must make the knee torque "
                                "change sign against the friction: hang a known mass at the "
                                "foot (--load-mass-kg, e.g. 0.5)" % e)
    return {"rig": rig.describe(),
            "torque_current": {"points": points, "speeds_rad_s": [float(w) for w in speeds],
                               "currents_a": None},
            "friction_fit": summary, "paper_model": dict(PAPER_MODEL), "bode": None,
            "bode_note": BODE_NOTE, "paper_bandwidth_hz": PAPER_BANDWIDTH_HZ,
            "sim_seconds": None, "wall_seconds": time.perf_counter() - t0}
