"""Trot planner speed: ``python -m benchmarks.planner [--steps N] [--json FILE]``.

Times ``TrotPlanner.step`` (gait + stance + swing + tilt + IK for 4 legs) one call at a
time at controller periods 0.01 s and 0.001 s and prints the median and p99 (us per step),
for a fixed command, for a new command every tick (clipping and per-command constants
recomputed), and for ``joint_targets()``. For the ratio it times ``NumpyReferencePlanner``
below: the same step written the way the original StanfordQuadruped controller is
(3x4 numpy arrays, per-leg numpy vector math, numpy IK per leg), and checks that both
agree (max joint-angle difference). Numbers from this noisy VM: compare ratios within one
run, not absolute times across runs.
"""
import argparse
import json
import platform
import sys
import time

import numpy as np

from host_sdk.paper_benchmarks.common import machine_info
from host_sdk.planner import MotionCommand, PlannerConfig, TrotPlanner


# ---------------------------------------------------------------------------------------
def _rotz(theta):
    c = np.cos(theta)
    s = np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotx(theta):
    c = np.cos(theta)
    s = np.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _roty(theta):
    c = np.cos(theta)
    s = np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class NumpyReferencePlanner:
    """The planner step in the original controller's numpy style (reference for speed and
    for an independent check of the numbers).

    Supports gaits whose swings are single phases and whose legs spend the rest of the
    cycle in stance (trot, pace, bound), like the original ``Gaits.py``: phase look-up by a
    loop over phase ticks, ``contact_phases[:, phase]``, swing progress from the
    sub-phase tick.
    """

    def __init__(self, config=None):
        c = config if config is not None else PlannerConfig()
        self.c = c
        self.dt = c.dt_s
        self.contact_phases = np.array(c.gait.contacts)                 # legs x phases
        self.phase_ticks = np.array([int(round(d / c.dt_s)) for d in c.gait.phase_durations_s])
        self.phase_length = int(self.phase_ticks.sum())
        self.default_stance = np.array(c.default_stance_m).T            # 3 x 4
        g = c.geometry
        self.leg_origins = np.array(g.leg_origins_m).T                  # 3 x 4
        self.abduction_offsets = np.array(g.leg_sides) * g.abduction_offset_m
        self.l1 = g.upper_leg_m
        self.l2 = g.lower_leg_m
        self.d = g.abduction_offset_m
        self.kz = -np.expm1(-c.dt_s / c.stance_z_time_constant_s)
        self.reset()

    def reset(self):
        self.ticks = 0
        self.height = self.c.body_height_m
        self.foot_locations = self.default_stance.copy()
        self.foot_locations[2, :] = -self.height

    def phase_index(self, ticks):
        phase_time = ticks % self.phase_length
        phase_sum = 0
        for i in range(len(self.phase_ticks)):
            phase_sum += self.phase_ticks[i]
            if phase_time < phase_sum:
                return i
        raise AssertionError("unreachable")

    def subphase_ticks(self, ticks):
        phase_time = ticks % self.phase_length
        phase_sum = 0
        for i in range(len(self.phase_ticks)):
            phase_sum += self.phase_ticks[i]
            if phase_time < phase_sum:
                return phase_time - phase_sum + self.phase_ticks[i]
        raise AssertionError("unreachable")

    def contacts(self, ticks):
        return self.contact_phases[:, self.phase_index(ticks)]

    def leg_ik(self, r, leg):
        x, y, z = r - self.leg_origins[:, leg]
        zp = -np.sqrt(y ** 2 + z ** 2 - self.d ** 2)
        q_abd = np.arctan2(z, y) - np.arctan2(zp, self.abduction_offsets[leg])
        q_abd = (q_abd + np.pi) % (2.0 * np.pi) - np.pi
        c = (x ** 2 + zp ** 2 - self.l1 ** 2 - self.l2 ** 2) / (2.0 * self.l1 * self.l2)
        q_knee = -np.arccos(np.clip(c, -1.0, 1.0))
        q_hip = np.arctan2(-x, -zp) - np.arctan2(self.l2 * np.sin(q_knee),
                                                 self.l1 + self.l2 * np.cos(q_knee))
        return np.array([q_abd, q_hip, q_knee])

    def step(self, command):
        c = self.c
        dt = self.dt
        v = np.array([np.clip(command.vx, -c.max_vx_m_s, c.max_vx_m_s),
                      np.clip(command.vy, -c.max_vy_m_s, c.max_vy_m_s), 0.0])
        wz = np.clip(command.yaw_rate, -c.max_yaw_rate_rad_s, c.max_yaw_rate_rad_s)
        h_cmd = c.body_height_m if command.body_height is None else command.body_height
        h_cmd = np.clip(h_cmd, c.min_body_height_m, c.max_body_height_m)
        pitch = np.clip(command.pitch, -c.max_pitch_rad, c.max_pitch_rad)
        roll = np.clip(command.roll, -c.max_roll_rad, c.max_roll_rad)
        contact_modes = self.contacts(self.ticks)
        self.height = self.height + (h_cmd - self.height) * self.kz
        new = np.zeros((3, 4))
        vel = np.zeros((3, 4))
        for leg in range(4):
            foot = self.foot_locations[:, leg]
            if contact_modes[leg] == 1:
                delta_p = -v * dt
                delta_r = _rotz(-wz * dt)
                loc = delta_r @ foot + delta_p
                loc[2] = foot[2] + (-h_cmd - foot[2]) * self.kz
                omega = np.array([0.0, 0.0, wz])
                vv = -v - np.cross(omega, loc)
                vv[2] = (-h_cmd - loc[2]) / c.stance_z_time_constant_s
            else:
                swing_ticks = self.phase_ticks[self.phase_index(self.ticks)]
                stance_ticks = self.phase_length - swing_ticks
                sub = self.subphase_ticks(self.ticks)
                prop = (sub + 1) / swing_ticks
                t_stance = stance_ticks * dt
                td = (_rotz(c.beta * t_stance * wz) @ self.default_stance[:, leg]
                      + c.alpha * t_stance * v)
                time_left = dt * (swing_ticks - sub)
                vxy = (td - foot) / time_left * np.array([1.0, 1.0, 0.0])
                u = 2.0 * prop if prop <= 0.5 else 2.0 - 2.0 * prop
                height = u * u * (3.0 - 2.0 * u)
                rate = 12.0 * u * (1.0 - u) * (1.0 if prop <= 0.5 else -1.0)
                loc = foot * np.array([1.0, 1.0, 0.0]) + vxy * dt
                loc[2] = -self.height + c.z_clearance_m * height
                vv = vxy.copy()
                vv[2] = c.z_clearance_m * rate / (swing_ticks * dt)
            new[:, leg] = loc
            vel[:, leg] = vv
        self.foot_locations = new
        tilt = (_roty(pitch) @ _rotx(roll)).T
        final = tilt @ new
        final_vel = tilt @ vel
        q = np.zeros((3, 4))
        for leg in range(4):
            q[:, leg] = self.leg_ik(final[:, leg], leg)
        self.ticks += 1
        return final, final_vel, contact_modes, q


# ---------------------------------------------------------------------------------------
def _stats_us(samples_ns):
    a = np.sort(np.asarray(samples_ns, dtype=float)) / 1000.0
    return {"median_us": float(np.median(a)), "p99_us": float(a[int(0.99 * (len(a) - 1))]),
            "mean_us": float(a.mean()), "n": int(len(a))}


def _time_calls(fn, arg_seq, warmup):
    for i in range(warmup):
        fn(arg_seq[i % len(arg_seq)])
    clock = time.perf_counter_ns
    out = []
    append = out.append
    n = len(arg_seq)
    for i in range(n):
        a = arg_seq[i]
        t0 = clock()
        fn(a)
        append(clock() - t0)
    return out


def _machine():
    return machine_info(implementation=platform.python_implementation(),
                        numpy=np.__version__)


BENCH_COMMAND = MotionCommand(vx=0.4, vy=0.1, yaw_rate=0.5, pitch=0.05, roll=0.03)
ALT_COMMAND = MotionCommand(vx=0.41, vy=0.09, yaw_rate=0.52, pitch=0.04, roll=0.02)


def agreement(dt_s, ticks):
    """Max |difference| of joint angles and foot positions, planner vs numpy reference."""
    cfg = PlannerConfig(dt_s=dt_s)
    p = TrotPlanner(cfg)
    r = NumpyReferencePlanner(cfg)
    dq = 0.0
    dp = 0.0
    for k in range(ticks):
        cmd = BENCH_COMMAND if (k // 37) % 2 == 0 else ALT_COMMAND
        o = p.step(cmd)
        final, _, _, q = r.step(cmd)
        dq = max(dq, float(np.max(np.abs(np.array(o.joint_angles).reshape(4, 3).T - q))))
        dp = max(dp, float(np.max(np.abs(np.array(o.foot_positions).T - final))))
    return dq, dp


def run(steps=20000, ref_steps=4000):
    results = {"machine": _machine(), "steps": steps, "periods": {}}
    for dt in (0.01, 0.001):
        cfg = PlannerConfig(dt_s=dt)
        planner = TrotPlanner(cfg)
        fixed = [BENCH_COMMAND] * steps
        alternating = [BENCH_COMMAND, ALT_COMMAND] * (steps // 2)
        step_fixed = _stats_us(_time_calls(planner.step, fixed, 2000))
        planner.reset()
        step_new = _stats_us(_time_calls(planner.step, alternating, 2000))
        jt = _stats_us(_time_calls(lambda _: planner.joint_targets(), [None] * (steps // 4), 500))
        ref = NumpyReferencePlanner(cfg)
        ref_stats = _stats_us(_time_calls(ref.step, [BENCH_COMMAND] * ref_steps, 200))
        dq, dp = agreement(dt, 3 * TrotPlanner(cfg).gait.cycle_ticks)
        results["periods"]["%g" % dt] = {
            "step": step_fixed,
            "step_new_command_each_tick": step_new,
            "joint_targets": jt,
            "numpy_reference_step": ref_stats,
            "speedup_vs_numpy": ref_stats["median_us"] / step_fixed["median_us"],
            "max_joint_angle_diff_rad": dq,
            "max_foot_position_diff_m": dp,
        }
    return results


def _print(results):
    m = results["machine"]
    print("trot planner benchmark: %s, %s cores, Python %s, numpy %s"
          % (m["cpu"], m["cores"], m["python"], m["numpy"]))
    print("%-8s %-34s %10s %10s" % ("period", "what", "median us", "p99 us"))
    for dt, r in results["periods"].items():
        for key, label in (("step", "TrotPlanner.step"),
                           ("step_new_command_each_tick", "step, new command each tick"),
                           ("joint_targets", "joint_targets() (q, dq via J^-1)"),
                           ("numpy_reference_step", "numpy reference step")):
            s = r[key]
            print("%-8s %-34s %10.2f %10.2f" % (dt + " s", label, s["median_us"], s["p99_us"]))
        print("%-8s speedup vs numpy %.1fx; max |dq| vs reference %.2e rad, |dp| %.2e m"
              % (dt + " s", r["speedup_vs_numpy"], r["max_joint_angle_diff_rad"],
                 r["max_foot_position_diff_m"]))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.planner", description=__doc__.split(
        "\n\n")[0])
    ap.add_argument("--steps", type=int, default=20000, help="timed steps per case")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args(argv)
    if args.steps < 100:
        ap.error("--steps must be >= 100, got %d" % args.steps)
    results = run(steps=args.steps, ref_steps=max(100, args.steps // 5))
    _print(results)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
