"""The trot driver: stand up, then trot with the planner, recording a ``Trajectory``.

``run_trot`` arms the robot, stands it up from whatever pose it is in (lying, in the
emulator) by a smooth JOINT_PD interpolation to the planner's standing pose, holds it, then
runs the trot planner (``host_sdk.planner.TrotPlanner``) at its period (10 ms) and sends its
targets as JOINT_PD (joint targets through the planner's IK, ``dq_ref`` from the foot
velocities) or CARTESIAN_IMPEDANCE (foot targets and ``v_ref``) commands (``command_for``).
"""
import math
import time

from firmware_py import robot as _robot
from host_sdk.client import status_names
from host_sdk.commands import CartesianImpedanceCommand, JointPDCommand
from host_sdk.errors import InvalidCommand
from host_sdk.locomotion.gait import MODES, GaitParams
from host_sdk.locomotion.trajectory import (PHASE_STAND, PHASE_TROT, LegOdometry, Trajectory,
                                            roll_pitch_yaw, wrap_angle)
from host_sdk.planner import MotionCommand, TrotPlanner

NUM_JOINTS = _robot.NUM_JOINTS
CONTROL_MODES = ("JOINT_PD", "CARTESIAN_IMPEDANCE")
_NAN3 = (math.nan,) * 3


def fall_monitor(max_tilt_rad=1.0, min_height_m=0.05, lane_half_width_m=None):
    """A ``monitor`` for ``run_trot``: returns a failure reason when the body tilts (roll or
    pitch, ground truth if available, else the IMU estimate) beyond ``max_tilt_rad``, the
    base drops below ``min_height_m`` (ground truth only) or leaves the lane
    |y| > ``lane_half_width_m`` (None: no lane)."""

    def monitor(row):
        quat = row["base_quat"] if math.isfinite(row["base_quat"][0]) else row["quat"]
        roll, pitch, _ = roll_pitch_yaw(quat)
        if abs(roll) > max_tilt_rad or abs(pitch) > max_tilt_rad:
            return "fall: tilt roll %.2f rad, pitch %.2f rad beyond %.2f rad" % (
                roll, pitch, max_tilt_rad)
        z = row["base_pos"][2]
        if math.isfinite(z) and z < min_height_m:
            return "fall: body height %.3f m below %.3f m" % (z, min_height_m)
        if lane_half_width_m is not None:
            y = row["base_pos"][1] if math.isfinite(row["base_pos"][1]) else row["odom"][1]
            if abs(y - row["y0"]) > lane_half_width_m:
                return "left the lane: |y| = %.3f m > %.3f m" % (abs(y - row["y0"]),
                                                                lane_half_width_m)
        return None
    return monitor


def command_for(mode, gait, planner, out):
    """The firmware command of planner output ``out`` in ``mode`` ("joint_pd": joint
    targets through the planner's IK and the gait's joint gains; "cartesian": foot targets
    and the gait's Cartesian gains)."""
    if mode == "joint_pd":
        q, dq = planner.joint_targets(out)
        return JointPDCommand(q_ref=q, dq_ref=dq, kp=list(gait.kp_nm_per_rad) * 4,
                              kd=list(gait.kd_nm_s_per_rad) * 4)
    return CartesianImpedanceCommand(r_ref=out.foot_positions, v_ref=out.foot_velocities,
                                     kp=gait.cart_kp_n_per_m, kd=gait.cart_kd_n_s_per_m)


def _checked_gait(gait, gains, mode):
    """(gait with ``gains`` applied, mode) or InvalidCommand naming the bad argument."""
    gait = GaitParams() if gait is None else gait
    if not isinstance(gait, GaitParams):
        raise InvalidCommand("gait = %r: must be a GaitParams" % (gait,), field="gait",
                             value=gait)
    if gains:
        gait = gait.replace(**dict(gains))
    mode = gait.mode if mode is None else mode
    if mode not in MODES:
        raise InvalidCommand("mode = %r: must be one of %s" % (mode, ", ".join(MODES)),
                             field="mode", value=mode)
    return gait, mode


def _check_motion(vx, vy, yaw, seconds):
    for name, v in (("vx", vx), ("vy", vy), ("yaw", yaw), ("seconds", seconds)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InvalidCommand("run_trot: %s = %r must be a finite number" % (name, v),
                                 field=name, value=v)
    if seconds < 0:
        raise InvalidCommand("run_trot: seconds = %r must be >= 0" % (seconds,),
                             field="seconds", value=seconds)


def stand_up_pose(q0, q_stand, t_s, stand_s):
    """(q, dq) of the stand-up at ``t_s``: a smoothstep from ``q0`` to ``q_stand`` over
    ``stand_s``, then ``q_stand`` at rest."""
    if t_s < stand_s and stand_s > 0:
        s = t_s / stand_s
        h = 3 * s * s - 2 * s ** 3
        dh = (6 * s - 6 * s * s) / stand_s
        return ([a + (b - a) * h for a, b in zip(q0, q_stand)],
                [(b - a) * dh for a, b in zip(q0, q_stand)])
    return q_stand, [0.0] * NUM_JOINTS


class _TrotRun:
    """One ``run_trot`` call: its session, planner, trajectory and odometry."""

    def __init__(self, session, gait, mode, command, monitor, stop, progress, total_s):
        self.session = session
        self.gait = gait
        self.mode = mode
        self.command = command
        self.monitor = monitor
        self.stop = stop
        self.progress = progress
        self.total_s = total_s
        self.planner = TrotPlanner(gait.planner_config())
        self.dt = self.planner.config.dt_s
        self.traj = Trajectory(gait, command, session.kind)
        self.odometry = LegOdometry()
        self.x0 = self.y0 = 0.0
        self.ground = False

    def record(self, phase, cmd, contacts, t_trot):
        """Append one row (telemetry, ground truth, odometry); returns (row, sample)."""
        session = self.session
        s = session.telemetry()
        st = session.plant_state() if self.ground else None
        odo = self.odometry
        if phase == PHASE_TROT:
            odom = odo.update(s.q, s.dq, contacts, roll_pitch_yaw(s.quat)[2], self.dt)
        else:
            odom = (odo.x, odo.y, 0.0)
        energy = session.energy_j
        row = {"t_s": session.time_s, "phase": phase, "cmd": cmd,
               "base_pos": tuple(st.base_pos) if st is not None else _NAN3,
               "base_vel": tuple(st.base_lin_vel) if st is not None else _NAN3,
               "base_quat": tuple(st.base_quat) if st is not None else (math.nan,) * 4,
               "power_w": st.electrical_power_total_w if st is not None else math.nan,
               "energy_j": energy if energy is not None else math.nan,
               "quat": s.quat, "gyro": s.gyro, "accel": s.accel, "q": s.q, "dq": s.dq,
               "current_a": s.current, "tau_nm": s.tau, "status": s.status,
               "odom": odom, "contacts": tuple(contacts), "mode": s.mode}
        self.traj._append(**row)
        row["t_trot"] = t_trot
        row["x0"] = self.x0
        row["y0"] = self.y0
        return row, s

    def failure(self, row, s, phase_name):
        """Why the run fails at ``row`` (firmware out of control mode, or the monitor's
        reason), else None."""
        if s.mode not in CONTROL_MODES:
            return "firmware left the control mode during %s: mode %s, status %s" % (
                phase_name, s.mode, ",".join(status_names(s.status)) or "-")
        return self.monitor(row)

    def _fail(self, reason):
        self.traj.failed, self.traj.failure_reason = True, reason

    def stand_up(self, q0):
        """The JOINT_PD stand-up and settle; body checks start at the trot."""
        gait, dt, session = self.gait, self.dt, self.session
        q_stand = list(self.planner.joint_targets().q_ref)
        n = int(round(gait.stand_s / dt)) + int(round(gait.settle_s / dt))
        for k in range(n):
            q, dq = stand_up_pose(q0, q_stand, (k + 1) * dt, gait.stand_s)
            session.send(JointPDCommand(q_ref=q, dq_ref=dq, kp=gait.stand_kp_nm_per_rad,
                                        kd=gait.stand_kd_nm_s_per_rad))
            session.wait(dt)
            row, s = self.record(PHASE_STAND, (0.0, 0.0, 0.0), (1, 1, 1, 1), 0.0)
            if self.progress is not None:
                self.progress(row["t_s"], self.total_s, "stand", row)
            if k > 2 and s.mode not in CONTROL_MODES:
                self._fail(self.failure(row, s, "the stand-up"))
                break
        self.traj.events.append((session.time_s, "standing"))

    def motion_command(self, t_trot, s, heading, level):
        """(vx, vy, yaw rate) at ``t_trot`` from the ramp, the heading hold, the line hold
        and the tilt governor; updates ``level`` (pitch, roll) by the leveling integrator."""
        gait, dt = self.gait, self.dt
        vx, vy, yaw = self.command
        speed_goal = math.hypot(vx, vy)
        line_hold = gait.lateral_kp_per_s > 0 and vy == 0 and yaw == 0
        ramp = 1.0
        if gait.accel_m_s2 > 0 and speed_goal > 0:
            ramp = min(1.0, gait.accel_m_s2 * t_trot / speed_goal)
        roll_est, pitch_est, yaw_est = roll_pitch_yaw(s.quat)
        yaw_cmd = yaw + gait.heading_kp_per_s * wrap_angle(heading - yaw_est)
        vy_cmd = vy * ramp
        if line_hold:
            vy_cmd -= gait.lateral_kp_per_s * self.odometry.y
        if gait.level_ki_per_s > 0:
            config = self.planner.config
            lim_p, lim_r = config.max_pitch_rad, config.max_roll_rad
            level[0] = min(lim_p, max(-lim_p, level[0] - gait.level_ki_per_s * pitch_est * dt))
            level[1] = min(lim_r, max(-lim_r, level[1] - gait.level_ki_per_s * roll_est * dt))
        if gait.tilt_slowdown_rad > 0:
            governor = max(0.2, 1.0 - max(abs(roll_est), abs(pitch_est))
                           / gait.tilt_slowdown_rad)
            ramp = min(ramp, governor)
            if not line_hold:
                vy_cmd = min(abs(vy_cmd), abs(vy) * ramp) * (1 if vy_cmd >= 0 else -1)
        return (vx * ramp, vy_cmd, yaw_cmd)

    def trot(self, seconds):
        """The trot until ``seconds``, a failure or ``stop``."""
        session, dt, planner, traj = self.session, self.dt, self.planner, self.traj
        st = session.plant_state() if self.ground else None
        if st is not None:
            self.x0, self.y0 = float(st.base_pos[0]), float(st.base_pos[1])
        s = session.telemetry()
        heading = roll_pitch_yaw(s.quat)[2]
        traj.trot_start_s = session.time_s
        traj.events.append((traj.trot_start_s, "trot"))
        planner.reset()
        level = [0.0, 0.0]   # pitch, roll commands of the leveling integrator
        for k in range(int(round(seconds / dt))):
            t_trot = k * dt
            heading += self.command[2] * dt
            cmd = self.motion_command(t_trot, s, heading, level)
            out = planner.step(MotionCommand(vx=cmd[0], vy=cmd[1], yaw_rate=cmd[2],
                                             pitch=level[0], roll=level[1]))
            session.send(command_for(self.mode, self.gait, planner, out))
            session.wait(dt)
            row, s = self.record(PHASE_TROT, cmd, out.contacts, t_trot + dt)
            if self.progress is not None:
                self.progress(row["t_s"], self.total_s, "trot", row)
            reason = self.failure(row, s, "the trot")
            if reason is not None:
                self._fail(reason)
                break
            if self.stop is not None and self.stop(row, traj):
                break

    def finish(self, disarm, wall0):
        session, traj = self.session, self.traj
        if disarm:
            session.disarm()
        traj.faults = session.faults()
        traj.nacks = session.nacks()
        traj.link = session.link_stats()
        traj.energy_j_total = session.energy_j
        traj.energy_net_j_total = session.energy_net_j
        traj.wall_s = time.perf_counter() - wall0
        traj._finish()


def run_trot(session, vx=0.4, vy=0.0, yaw=0.0, seconds=10.0, mode=None, gains=None,
             gait=None, stand=True, monitor=None, stop=None, progress=None,
             disarm_at_end=False):
    """Stand up (from lying) and trot; returns a ``Trajectory``.

    ``vx``, ``vy`` (m/s, body frame) and ``yaw`` (rad/s) are the commanded motion; the
    command ramps from rest at ``gait.accel_m_s2`` and the IMU heading hold
    (``gait.heading_kp_per_s``) keeps the heading the yaw command integrates.
    ``seconds`` of trotting after the stand (``gait.stand_s`` + ``gait.settle_s``).
    ``mode``: "joint_pd" or "cartesian" (default: ``gait.mode``); ``gains``: a dict of
    GaitParams gain fields overriding the gait's (e.g. ``{"kp_nm_per_rad": 8}``).
    ``monitor(row) -> reason or None`` ends the run as failed (default: ``fall_monitor()``);
    ``stop(row, traj) -> bool`` ends it early as a success (e.g. a finish line); a row is a
    dict with the fields of ``Trajectory`` plus ``t_trot`` (time since the trot began) and
    ``x0``/``y0`` (position at the trot start). The firmware leaving the control mode
    (watchdog, lost feedback, e-stop...) also fails the run, naming the faults.
    ``progress(t_s, total_s, phase, row)`` is called every controller period.
    """
    gait, mode = _checked_gait(gait, gains, mode)
    _check_motion(vx, vy, yaw, seconds)
    stand_total = (gait.stand_s + gait.settle_s) if stand else 0.0
    run = _TrotRun(session, gait, mode, (float(vx), float(vy), float(yaw)),
                   fall_monitor() if monitor is None else monitor, stop, progress,
                   stand_total + seconds)
    wall0 = time.perf_counter()
    traj = run.traj
    session.connect()
    session.arm()
    traj.events.append((session.time_s, "armed"))
    sample = session.telemetry()
    run.ground = session.plant_state() is not None
    try:
        if stand:
            run.stand_up(list(sample.q))
        if not traj.failed:
            run.trot(seconds)
        traj.events.append((session.time_s, "failed: " + traj.failure_reason
                            if traj.failed else "done"))
    finally:
        run.finish(disarm_at_end, wall0)
    return traj
