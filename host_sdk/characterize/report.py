"""The characterisation report: figures, the summary text and its JSON form."""
import math

import numpy as np

from host_sdk.characterize.model import GEAR, model_torque_nm

def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_torque_current(report, path):
    """The measured-torque figure: output torque against current, one curve per speed,
    with the fitted model (dashed); zero-speed points show the stiction shortfall."""
    plt = _pyplot()
    pts = report["torque_current"]["points"]
    fit = report["friction_fit"]["fit"]
    fig, ax = plt.subplots(figsize=(6.0, 4.2), dpi=100)
    speeds = sorted({p["speed_cmd_rad_s"] for p in pts})
    cmap = plt.get_cmap("coolwarm")
    for k, w in enumerate(speeds):
        ps = sorted((p for p in pts if p["speed_cmd_rad_s"] == w), key=lambda p: p["current_a"])
        color = cmap(k / max(1, len(speeds) - 1)) if w != 0.0 else "k"
        i = np.array([p["current_a"] for p in ps])
        ax.plot(i, [p["torque_nm"] for p in ps], "o", ms=3.5, color=color,
                label="%+g rad/s" % w)
        if w != 0.0 and i.size > 1:
            ii = np.linspace(i.min(), i.max(), 50)
            ax.plot(ii, model_torque_nm(fit, ii, np.full_like(ii, w)), "--", lw=1.0,
                    color=color)
    all_i = [p["current_a"] for p in pts]
    ii = np.linspace(min(all_i), max(all_i), 3)
    ax.plot(ii, GEAR * fit["kt_nm_per_a"] * ii, ":", color="0.5", lw=1.0,
            label="36 kt i (no friction)")
    ax.set_xlabel("motor current (A)")
    ax.set_ylabel("output torque (Nm)")
    ax.set_title("Torque vs current; fit R$^2$ = %.5f (dashed)" % fit["r2"], fontsize=10)
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_bode(report, path):
    """The frequency-response figure: magnitude (dB) and phase of output torque over
    commanded current, with the -3 dB line and the bandwidth."""
    plt = _pyplot()
    b = report["bode"]
    f = np.array(b["freq_hz"])
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.0, 4.6), dpi=100, sharex=True)
    ax1.plot(f, b["magnitude_db"], "o-", ms=3.5)
    ax1.axhline(-3.0, color="0.5", ls=":", lw=1.0)
    bw = b.get("bandwidth_hz")
    if bw is not None:
        ax1.axvline(bw, color="C3", ls="--", lw=1.0, label="-3 dB at %.1f Hz" % bw)
        ax1.legend(fontsize=8, loc="lower left")
    ax1.set_ylabel("magnitude (dB)")
    ax1.set_title("Torque response to a 0-5 A sine current at %g rad/s"
                  % b.get("speed_rad_s", 0.0), fontsize=10)
    ax1.grid(True, lw=0.3)
    ax2.plot(f, b["phase_deg"], "o-", ms=3.5, color="C1")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("frequency (Hz)")
    ax2.grid(True, lw=0.3)
    ax2.set_xlim(0, max(40.0, float(f.max())))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def summary_text(report):
    """Human-readable summary of a report (the CLI prints it)."""
    ff = report["friction_fit"]
    fit = ff["fit"]
    rel = ff["relative_error_vs_paper"]
    lines = ["Friction-model fit (%d points, moving): R^2 = %.6f, rmse %.4f Nm"
             % (fit["n"], fit["r2"], fit["rmse_nm"]),
             "  %-22s %12s %12s %9s" % ("coefficient", "fitted", "paper", "error")]
    for key, label in (("kt_nm_per_a", "kt (Nm/A, rotor)"), ("coulomb_nm", "c (Nm)"),
                       ("viscous_nm_s_per_rad", "b (Nm s/rad)"),
                       ("load_dependent", "k (x |tau_m|)")):
        lines.append("  %-22s %12.5g %12.5g %8.2f%%"
                     % (label, fit[key], report["paper_model"][key], 100.0 * rel[key]))
    if "peak_positive_work_torque_nm" in ff:
        lines.append("Peak torque: positive work %.2f Nm, negative work %.2f Nm"
                     % (ff["peak_positive_work_torque_nm"],
                        ff.get("peak_negative_work_torque_nm", float("nan"))))
    if "stiction" in ff:
        lines.append("At zero speed (stiction, not in the model): torque error up to %.0f %%"
                     % (100.0 * ff["stiction"]["max_relative_error"]))
    b = report.get("bode")
    if b is None:
        lines.append("Bode plot: %s" % report.get("bode_note", "not measured"))
        return "\n".join(lines)
    bw = b["bandwidth_hz"]
    lines.append("Torque bandwidth (-3 dB): %s (paper: %g Hz); static gain %.4f Nm/A "
                 "(model %.4f)" % ("%.2f Hz" % bw if bw is not None else "not reached",
                                   report["paper_bandwidth_hz"],
                                   b["reference_gain_nm_per_a"],
                                   b.get("model_static_gain_nm_per_a", float("nan"))))
    if b.get("transport_delay_s") is not None:
        lines.append("Command-to-torque transport delay: %.2f ms"
                     % (1e3 * b["transport_delay_s"]))
    if report.get("sim_seconds"):
        lines.append("Simulated %.1f s in %.1f s" % (report["sim_seconds"],
                                                     report["wall_seconds"]))
    return "\n".join(lines)


def save_figures(report, plot_dir):
    """Write ``actuator_torque_current.png`` and ``actuator_bode.png`` into ``plot_dir``;
    returns the paths."""
    import os
    paths = [os.path.join(plot_dir, "actuator_torque_current.png")]
    plot_torque_current(report, paths[0])
    if report.get("bode") is not None:
        paths.append(os.path.join(plot_dir, "actuator_bode.png"))
        plot_bode(report, paths[1])
    return paths


def jsonable(x):
    """``x`` with numpy values made plain and non-finite floats as None (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
