"""Offline metrics of a benchmark run (the paper's "offline comparison" quantities).

All take a ``host_sdk.locomotion.Trajectory`` and an index range (the course: from the trot
start to the finish) and use the emulator's ground truth when the trajectory has it, else
what the robot itself measured (IMU attitude estimate, leg odometry).

- cost of transport: electrical energy / (m g d), the energy being the time integral of the
  positive part of the 12 motors' total electrical power (``sim_hil.m2006``'s model: copper
  loss + back-EMF power; regenerated power is not credited, as a battery-side meter sees a
  supply that does not absorb it), m the robot's mass, d the distance covered;
- orientation error: RMS of roll and pitch (the body should stay level) and of yaw relative
  to the heading at the start (the course is straight), rad;
- lateral drift: y at the finish relative to the start, and the largest |y| on the way, m.
"""
import math

import numpy as np

from firmware_py import robot
from host_sdk.locomotion import roll_pitch_yaw

GRAVITY_M_S2 = 9.81


def cost_of_transport(energy_j, distance_m, mass_kg=robot.TOTAL_MASS_KG, g=GRAVITY_M_S2):
    """Dimensionless CoT = E / (m g d); None if it is undefined (no distance or energy)."""
    if energy_j is None or not math.isfinite(energy_j) or not distance_m or distance_m <= 0:
        return None
    return float(energy_j) / (mass_kg * g * float(distance_m))


def _angles(quats):
    a = np.array([roll_pitch_yaw(q) for q in quats]) if len(quats) else np.zeros((0, 3))
    if len(a):
        a[:, 2] = np.unwrap(a[:, 2])
    return a


def orientation_error(traj, sl):
    """RMS roll, pitch and yaw error (rad) over ``sl``: ground truth and IMU estimate."""
    out = {}
    for key, quats in (("truth", traj.base_quat[sl]), ("imu", traj.quat[sl])):
        if not len(quats) or not np.all(np.isfinite(quats)):
            out[key] = None
            continue
        a = _angles(quats)
        yaw = a[:, 2] - a[0, 2]
        out[key] = {"roll_rms_rad": float(np.sqrt(np.mean(a[:, 0] ** 2))),
                    "pitch_rms_rad": float(np.sqrt(np.mean(a[:, 1] ** 2))),
                    "yaw_rms_rad": float(np.sqrt(np.mean(yaw ** 2))),
                    "max_tilt_rad": float(np.max(np.maximum(np.abs(a[:, 0]),
                                                            np.abs(a[:, 1]))))}
    return out


def lateral_drift(traj, sl):
    """Lateral drift (m) over ``sl``: ``final_m`` (signed, y end - y start) and ``max_abs_m``."""
    p = traj.position()[sl]
    if not len(p):
        return {"final_m": None, "max_abs_m": None}
    y = p[:, 1] - p[0, 1]
    return {"final_m": float(y[-1]), "max_abs_m": float(np.max(np.abs(y)))}


def energy_between(traj, i0, i1):
    """Positive electrical energy (J) between rows i0 and i1 (session integral)."""
    e = traj.energy_j
    if not len(e) or not np.isfinite(e[i1]) or not np.isfinite(e[i0]):
        return None
    return float(e[i1] - e[i0])


def course_metrics(traj, i_start, i_end, distance_m):
    """Every offline metric of the course rows ``i_start..i_end`` (inclusive)."""
    sl = slice(i_start, i_end + 1)
    t = traj.t_s[sl]
    dur = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    energy = energy_between(traj, max(0, i_start - 1), i_end)
    power = traj.power_w[sl]
    finite_power = power[np.isfinite(power)]
    odo = traj.odom[sl]
    truth = traj.base_pos[sl]
    m = {
        "distance_m": distance_m,
        "duration_s": dur,
        "energy_j": energy,
        "cost_of_transport": cost_of_transport(energy, distance_m),
        "mean_power_w": (energy / dur) if energy is not None and dur > 0 else None,
        "peak_power_w": float(finite_power.max()) if len(finite_power) else None,
        "orientation_error": orientation_error(traj, sl),
        "lateral_drift": lateral_drift(traj, sl),
        "peak_current_a": float(np.max(np.abs(traj.current_a[sl]))) if len(t) else None,
        "rms_current_a": float(np.sqrt(np.mean(traj.current_a[sl] ** 2))) if len(t) else None,
    }
    if len(odo) and np.all(np.isfinite(truth)):
        m["odometry"] = {
            "distance_m": float(odo[-1, 0] - odo[0, 0]),
            "truth_distance_m": float(truth[-1, 0] - truth[0, 0]),
            "error_m": float((odo[-1, 0] - odo[0, 0]) - (truth[-1, 0] - truth[0, 0])),
        }
    elif len(odo):
        m["odometry"] = {"distance_m": float(odo[-1, 0] - odo[0, 0])}
    return m
