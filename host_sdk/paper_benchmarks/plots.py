"""PNG figures of locomotion runs (matplotlib, Agg backend: no display needed).

- ``plot_demo(traj, path)``: body trajectory (x-y), body height over time, forward speed
  and the 12 joint currents (``pupper demo``).
- ``plot_benchmark(traj, result, path)``: speed over time, electrical power over time and
  the path in the lane with any obstacles (``pupper bench sprint|scramble``).
"""
import numpy as np

from firmware_py import robot
from host_sdk.locomotion import PHASE_TROT

_LEG_COLOURS = ("tab:red", "tab:blue", "tab:orange", "tab:green")
_JOINT_STYLES = ("-", "--", ":")


def _pyplot():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def _shade_trot(ax, traj):
    if traj.trot_start_s is not None and len(traj):
        ax.axvspan(traj.trot_start_s, traj.t_s[-1], color="0.93", zorder=0)


def _xy(traj):
    if traj.has_ground_truth:
        return traj.base_pos[:, 0], traj.base_pos[:, 1], "ground truth"
    return traj.odom[:, 0], traj.odom[:, 1], "leg odometry"


def plot_demo(traj, path, title=None):
    """Write the demo figure to ``path`` (PNG); returns ``path``."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    ax = axes[0, 0]
    x, y, label = _xy(traj)
    ax.plot(x, y, color="k", lw=1.5, label="body (%s)" % label)
    if traj.has_ground_truth:
        sl = traj.trot_slice()
        ax.plot(traj.odom[sl, 0] + x[sl][:1], traj.odom[sl, 1] + y[sl][:1], color="tab:purple",
                lw=1, ls="--", label="leg odometry")
    if len(x):
        ax.plot(x[0], y[0], "go", label="start")
        ax.plot(x[-1], y[-1], "rs", label="end")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("body trajectory (top view)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")

    ax = axes[0, 1]
    _shade_trot(ax, traj)
    if traj.has_ground_truth:
        ax.plot(traj.t_s, traj.base_pos[:, 2], color="k", lw=1.2, label="body height")
        ax.set_ylabel("height [m]")
    ax.set_xlabel("time [s]")
    ax.set_title("body height (shaded: trotting)")
    ax.grid(True, alpha=0.3)

    ax = axes[1, 0]
    _shade_trot(ax, traj)
    for j in range(robot.NUM_JOINTS):
        leg, jt = divmod(j, 3)
        ax.plot(traj.t_s, traj.current_a[:, j], color=_LEG_COLOURS[leg],
                ls=_JOINT_STYLES[jt], lw=0.7,
                label="%s %s" % (robot.LEG_NAMES[leg], robot.JOINT_NAMES[jt]))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("measured current [A]")
    ax.set_title("joint currents (telemetry)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, ncol=4, loc="upper left")

    ax = axes[1, 1]
    _shade_trot(ax, traj)
    ax.plot(traj.t_s, traj.speed_m_s(), color="k", lw=1.2, label="forward speed")
    ax.plot(traj.t_s, traj.cmd[:, 0], color="tab:blue", lw=1, ls="--", label="command vx")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_title("forward speed")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_benchmark(traj, result, path, obstacles=(), lane_half_width_m=None):
    """Write the benchmark figure (speed, power, path) to ``path``; returns ``path``."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(10, 10))
    trot = traj.phase == PHASE_TROT
    t0 = traj.trot_start_s or 0.0
    t = traj.t_s[trot] - t0
    name = result.get("benchmark", "benchmark")
    score = result.get("score_m_s", result.get("score_s"))
    head = "%s: %s" % (name, ("FAILED (%s)" % result.get("failure_reason")) if result.get(
        "failed") else ("score %.3f %s" % (score, "m/s" if "score_m_s" in result else "s")))

    ax = axes[0]
    ax.plot(t, traj.speed_m_s()[trot], color="k", lw=1.2, label="forward speed (0.2 s window)")
    ax.plot(t, traj.cmd[trot, 0], color="tab:blue", ls="--", lw=1, label="command vx")
    if result.get("time_s"):
        ax.axhline(result["distance_m"] / result["time_s"], color="tab:green", lw=1,
                   label="average over the course")
    ax.set_xlabel("time since start [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_title(head)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)

    ax = axes[1]
    p = traj.power_w[trot]
    if np.any(np.isfinite(p)):
        ax.plot(t, p, color="tab:red", lw=0.8, label="total motor electrical power")
        mp = (result.get("metrics") or {}).get("mean_power_w")
        if mp:
            ax.axhline(mp, color="k", lw=1, ls="--", label="mean %.1f W" % mp)
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no electrical power (no simulator)", ha="center",
                transform=ax.transAxes)
    ax.set_xlabel("time since start [s]")
    ax.set_ylabel("power [W]")
    ax.grid(True, alpha=0.3)

    ax = axes[2]
    x, y, label = _xy(traj)
    x, y = x[trot], y[trot]
    x0 = y0 = 0.0
    if len(x):
        x0, y0 = x[0], y[0]
        ax.plot(x - x0, y - y0, color="k", lw=1.3, label="body (%s)" % label)
    for ob in obstacles or ():   # world coordinates -> relative to the start
        cx, cy = ob["x_m"] - x0, ob.get("y_m", 0.0) - y0
        hx, hy = ob["length_m"] / 2, ob["width_m"] / 2
        ax.add_patch(plt.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="tab:brown",
                                   alpha=0.5, label="obstacle %.0f mm" % (ob["height_m"] * 1e3)))
    if lane_half_width_m:
        for s in (-1, 1):
            ax.axhline(s * lane_half_width_m, color="tab:gray", ls=":", lw=1)
    if result.get("distance_m"):
        ax.axvline(result["distance_m"], color="tab:green", lw=1, label="finish")
    ax.set_xlabel("x from start [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("path in the lane (top view)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
