"""Benchmark of the emulator plant: microseconds per ``Plant.step()`` (direct and python-can
virtual CAN, steady and changing traffic) and per part of it (bare MuJoCo step, the M2006
bank, CAN frame lengths). Prints medians and p99 (noisy VMs: compare within one run).

    python3 -m benchmarks.plant [--steps N] [--json FILE]

Each plant step carries realistic traffic: the firmware side sends the two C610 command
frames per bus (a joint PD holding the standing pose) and drains the 12 feedback frames;
only ``plant.step()`` is timed (the firmware-side send/recv cost is reported separately).
"hold" is that PD alone (the frames settle and repeat, as when the robot stands still);
"moving" adds a 2 Hz, 3 A sine to every set-point, so the command and feedback frames
change every millisecond (no frame-length cache hits, as in a trot).
"""
import argparse
import json
import math
import os
import platform
import random
import struct
import time

import numpy as np


def _percentiles(xs):
    a = np.asarray(xs) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def bench_plant(can, steps, traffic="hold"):
    from firmware_py import robot
    from sim_hil import physics
    from sim_hil.plant import Plant

    p = Plant(can=can, initial="standing", seed=0)
    signs = robot.DIRECTION_SIGNS
    q_des = physics.standing_joints_rad()
    zero = p.mount_offsets
    buses = p.firmware_buses
    step_t, fw_t = [], []
    q = list(q_des)
    pack = struct.Struct(">hhhh").pack
    unpack = struct.Struct(">HhhH").unpack
    moving = traffic == "moving"
    for k in range(steps):
        t0 = time.perf_counter()
        for b, bus in enumerate(buses):
            while True:
                f = bus.recv()
                if f is None:
                    break
                j = 6 * b + f[0] - 0x201
                count = unpack(f[1])[0]
                # Good enough for a load generator: no unwrapping (the pose stays within a turn).
                q[j] = signs[j] * count * 2 * 3.141592653589793 / 8192 / 36 - zero[j]
            ma = [0] * 8
            for e in range(6):
                j = 6 * b + e
                v = signs[j] * 14000.0 * (q_des[j] - q[j])
                if moving:
                    v += 3000.0 * math.sin(2 * math.pi * 2.0 * k * 1e-3 + j)
                ma[e] = max(-10000, min(10000, int(v)))
            bus.send(0x200, pack(*ma[0:4]))
            bus.send(0x1FF, pack(*ma[4:8]))
        t1 = time.perf_counter()
        p.step()
        t2 = time.perf_counter()
        fw_t.append(t1 - t0)
        step_t.append(t2 - t1)
    stats = p.can_stats()
    p.close()
    return _percentiles(step_t), _percentiles(fw_t), stats


def bench_mujoco(steps):
    import mujoco

    from sim_hil import physics

    r = physics.RobotPhysics("standing")
    m, d = r.model, r.data
    ts = []
    for _ in range(steps):
        t0 = time.perf_counter()
        mujoco.mj_step(m, d)
        ts.append(time.perf_counter() - t0)
    dyno = physics.DynoPhysics()
    dyno.set_load_speed(5.0)
    td = []
    for _ in range(steps):
        t0 = time.perf_counter()
        mujoco.mj_step(dyno.model, dyno.data)
        td.append(time.perf_counter() - t0)
    return _percentiles(ts), _percentiles(td)


def bench_bank(steps):
    """M2006Bank of 12 motors: a new set-point for every motor each step (4 arrival times,
    one per command frame), then ``advance``."""
    from sim_hil import m2006

    bank = m2006.M2006Bank(12)
    omega = [0.3 * math.sin(k) for k in range(12)]
    ts = []
    for n in range(steps):
        t0 = time.perf_counter()
        for k in range(12):
            bank.set_command(k, 4.0 * math.sin(0.01 * n + k), (1 + k // 4) * 2.4e-4)
        bank.advance(omega)
        ts.append(time.perf_counter() - t0)
    return _percentiles(ts)


def bench_frame_bits(n=20000):
    """us per 8-byte frame length: the C kernel (when built) and its Python reference."""
    from sim_hil import kernels

    rnd = random.Random(1)
    frames = [(0x201 + rnd.randrange(6), bytes(rnd.randrange(256) for _ in range(8)))
              for _ in range(n)]
    out = {}
    for ns in (kernels.native, kernels.reference):
        if ns is None:
            continue
        t0 = time.perf_counter()
        for can_id, data in frames:
            ns.frame_bits(can_id, data)
        out[ns.name] = (time.perf_counter() - t0) / n * 1e6
    return out


def _cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000, help="plant steps per case")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args(argv)
    res = {"machine": "%s, %s, %d cores, Python %s, MuJoCo %s" % (
        platform.machine(), _cpu_name(), os.cpu_count() or 0, platform.python_version(),
        __import__("mujoco").__version__)}
    print("machine: %s" % res["machine"])
    (mj_med, mj_p99), (dy_med, dy_p99) = bench_mujoco(args.steps)
    res["mj_step_us"] = {"median": mj_med, "p99": mj_p99}
    res["mj_step_dyno_us"] = {"median": dy_med, "p99": dy_p99}
    print("mujoco mj_step, Pupper (12 joints, 1 ms): median %.1f us, p99 %.1f us"
          % (mj_med, mj_p99))
    print("mujoco mj_step, dyno (1 joint):           median %.1f us, p99 %.1f us"
          % (dy_med, dy_p99))
    bk_med, bk_p99 = bench_bank(args.steps)
    res["m2006_bank_us"] = {"median": bk_med, "p99": bk_p99}
    print("M2006 bank, 12 motors, 12 new set-points: median %.1f us, p99 %.1f us"
          % (bk_med, bk_p99))
    res["frame_bits_us"] = bench_frame_bits()
    print("CAN frame length (8 bytes, exact stuffing + CRC-15): %s" % ", ".join(
        "%.2f us (%s)" % (v, k) for k, v in res["frame_bits_us"].items()))
    for can in ("direct", "virtual"):
        for traffic in ("hold", "moving"):
            (med, p99), (fmed, fp99), stats = bench_plant(can, args.steps, traffic)
            res["plant_%s_%s" % (can, traffic)] = {
                "median_us": med, "p99_us": p99, "firmware_side_median_us": fmed,
                "can": stats}
            print("plant.step() can=%-7s %-6s: median %.1f us, p99 %.1f us  (%.0fx real time "
                  "for the plant alone; firmware-side CAN send/recv + load generator: median "
                  "%.1f us)" % (can, traffic, med, p99, 1000.0 / med, fmed))
            for s in stats:
                print("  bus %d: load %.1f %% (peak 1 ms window %.1f %%), %d frames, late %d, "
                      "overwritten %d" % (s["bus"], 100 * s["load"],
                                          100 * s["peak_window_load"], s["frames"],
                                          s["late_frames"], s["overwritten_frames"]))
    d = res["plant_direct_hold"]["median_us"]
    res["plant_direct_hold_split_us"] = {"mj_step": mj_med, "m2006_bank": bk_med,
                                         "can_c610_rest": d - mj_med - bk_med}
    print("plant.step() direct, hold, split by medians: MuJoCo %.0f us, M2006 bank %.0f us, "
          "CAN timing + C610 frames + the rest %.0f us" % (mj_med, bk_med, d - mj_med - bk_med))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
            f.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
