"""Sprint (the paper's benchmark): from rest, cover 5 m as fast as possible; score =
5 m / time (m/s).

    from host_sdk.paper_benchmarks.sprint import run_sprint
    result, traj = run_sprint()                 # emulator, reference gait
    result["score_m_s"], result["failed"], result["metrics"]["cost_of_transport"]

Protocol (emulator): the firmware in the loop (CPython core, or the MicroPython port) on
the emulated M2006/C610 actuators and CAN buses; the robot stands up from lying (not
timed), settles, then the clock starts with the robot at rest and the trot planner's first
command. The course is straight along the robot's initial heading (+x). The run ends:

- finished: the base has moved ``distance_m`` (5 m) along x (ground truth; time
  interpolated between controller periods) -> score = distance / time;
- failed, "fall": body height below ``min_height_m`` (0.07 m, half the nominal 0.14 m) or
  roll/pitch beyond ``max_tilt_rad`` (0.785 rad = 45 deg);
- failed, "left the lane": |y| > ``lane_half_width_m`` (0.5 m either side of the start
  line: a 1 m lane, about 4 robot widths, so a gait may wander but not veer off);
- failed, firmware: it left the control mode (watchdog, lost feedback, e-stop, ...);
- failed, "timeout": not finished within ``timeout_s`` (30 s: slower than 0.17 m/s).

On a robot (a serial port) there is no ground truth: the finish is judged by leg odometry
(time the 5 m externally for an official score), falls by the IMU attitude.
"""
import math
import time

import numpy as np

from host_sdk.paper_benchmarks.common import BenchmarkError, machine_info
from host_sdk.paper_benchmarks.metrics import course_metrics
from host_sdk.locomotion import (GaitParams, PHASE_TROT, fall_monitor, open_session,
                                 run_trot)

SPRINT_DISTANCE_M = 5.0
LANE_HALF_WIDTH_M = 0.5
MIN_HEIGHT_M = 0.07
MAX_TILT_RAD = 0.785
TIMEOUT_S = 30.0


def _finish_line(distance_m, extra_check=None):
    """A ``stop`` for run_trot that ends the run once x - x0 >= distance; records the
    interpolated crossing time in ``state``."""
    state = {"finished": False, "t_finish": None, "index": None, "prev": None}

    def stop(row, traj):
        x = row["base_pos"][0] if math.isfinite(row["base_pos"][0]) else row["odom"][0]
        x0 = row["x0"] if math.isfinite(row["base_pos"][0]) else 0.0
        d = x - x0
        prev = state["prev"]
        state["prev"] = (row["t_trot"], d)
        if d >= distance_m:
            if prev is not None and d > prev[1]:
                f = (distance_m - prev[1]) / (d - prev[1])
                state["t_finish"] = prev[0] + f * (row["t_trot"] - prev[0])
            else:
                state["t_finish"] = row["t_trot"]
            state["finished"] = True
            state["index"] = len(traj) - 1
            return True
        return False
    return stop, state


def run_course(name, gait=None, distance_m=SPRINT_DISTANCE_M, port="sim", seed=0,
               firmware="cpython", timeout_s=TIMEOUT_S, lane_half_width_m=LANE_HALF_WIDTH_M,
               min_height_m=MIN_HEIGHT_M, max_tilt_rad=MAX_TILT_RAD, plant=None,
               session=None, progress=None, extra=None, mode=None):
    """Run a straight course of ``distance_m`` (Sprint; Scramble with an obstacle
    ``plant``) and score it. Returns ``(result dict, Trajectory)``; see the module docstring
    for the rules. ``session`` reuses an open session (else one is opened on ``port``)."""
    gait = GaitParams() if gait is None else gait
    if not isinstance(gait, GaitParams):
        raise BenchmarkError("gait must be a GaitParams, got %r" % (gait,))
    for label, v in (("distance_m", distance_m), ("timeout_s", timeout_s),
                     ("lane_half_width_m", lane_half_width_m)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 \
                or not math.isfinite(v):
            raise BenchmarkError("%s: %s must be a positive number, got %r" % (name, label, v))
    own = session is None
    t_wall = time.perf_counter()
    if own:
        session = open_session(port, firmware=firmware, seed=seed, plant=plant)
    try:
        stop, fin = _finish_line(float(distance_m))
        monitor = fall_monitor(max_tilt_rad=max_tilt_rad, min_height_m=min_height_m,
                               lane_half_width_m=lane_half_width_m)
        traj = run_trot(session, vx=gait.vx_m_s, vy=0.0, yaw=0.0, seconds=timeout_s,
                        gait=gait, mode=mode, monitor=monitor, stop=stop, progress=progress,
                        disarm_at_end=True)
        emu_stats = None
        emu = getattr(session, "emulator", None)
        if emu is not None:
            emu_stats = {"sim_seconds": emu.sim_time_s, "wall_seconds": emu.wall_s,
                         "real_time_factor": emu.sim_time_s / emu.wall_s if emu.wall_s else None,
                         "firmware": emu.firmware_kind, "can": emu.can_kind, "seed": emu.seed}
    finally:
        if own:
            session.close()
    sl = traj.trot_slice()
    i0 = sl.start
    failed = traj.failed
    reason = traj.failure_reason
    if not failed and not fin["finished"]:
        failed = True
        covered = _covered(traj)
        reason = "timeout: %.2f m of %.2f m in %.1f s" % (covered, distance_m, timeout_s)
    i_end = fin["index"] if fin["finished"] else max(i0, len(traj) - 1)
    covered = float(distance_m) if fin["finished"] else _covered(traj)
    time_s = fin["t_finish"] if fin["finished"] else None
    metrics = course_metrics(traj, i0, i_end, covered) if len(traj) > i0 else {}
    v = traj.speed_m_s()[sl] if len(traj) > i0 else np.zeros(0)
    metrics["max_speed_m_s"] = float(v.max()) if len(v) else None
    metrics["leg_saturation_faults"] = sum(1 for f in traj.faults
                                           if f.get("name") == "LEG_SATURATED")
    result = {
        "benchmark": name,
        "score_m_s" if name == "sprint" else "score_s": (
            (float(distance_m) / time_s if name == "sprint" else time_s)
            if not failed and time_s else None),
        "time_s": time_s if not failed else None,
        "distance_m": float(distance_m),
        "covered_m": covered,
        "failed": bool(failed),
        "failure_reason": reason,
        "metrics": metrics,
        "rules": {"distance_m": float(distance_m), "lane_half_width_m": lane_half_width_m,
                  "min_height_m": min_height_m, "max_tilt_rad": max_tilt_rad,
                  "timeout_s": timeout_s},
        "gait": gait.to_dict(),
        "mode": mode or gait.mode,
        "session": traj.session_kind,
        "port": port if own else getattr(session, "port", None),
        "ground_truth": traj.has_ground_truth,
        "link": traj.link,
        "faults": traj.faults[:50],
        "nacks": traj.nacks[:50],
        "emulator": emu_stats,
        "machine": machine_info(),
        "wall_s": time.perf_counter() - t_wall,
    }
    if extra:
        result.update(extra)
    return result, traj


def _covered(traj):
    sl = traj.trot_slice()
    p = traj.position()[sl]
    return float(p[-1, 0] - p[0, 0]) if len(p) else 0.0


def run_sprint(gait=None, distance_m=SPRINT_DISTANCE_M, **kwargs):
    """Sprint: see the module docstring and ``run_course`` for the arguments. Returns
    ``(result, trajectory)``; ``result["score_m_s"]`` is None when the run failed."""
    return run_course("sprint", gait=gait, distance_m=distance_m, **kwargs)


def trot_rows(traj):
    """Boolean mask of the trot rows (for plots)."""
    return traj.phase == PHASE_TROT
