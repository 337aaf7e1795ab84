"""The dynamometer experiments on a rig (``SimDyno`` or ``LegRig``): torque against
current at several speeds, the frequency response, and ``characterize`` (both, fitted)."""
import math
import time

import numpy as np

from firmware_py import robot
from host_sdk.characterize.model import (DEFAULT_CURRENTS_A, DEFAULT_FREQS_HZ,
                                         DEFAULT_SPEEDS_RAD_S, GEAR, PAPER_BANDWIDTH_HZ,
                                         PAPER_MODEL, CharacterizeError, bode_from_records,
                                         fit_friction_model, model_torque_nm,
                                         relative_errors)
from protocol import schema

def measure_torque_current(rig, speeds_rad_s=DEFAULT_SPEEDS_RAD_S, currents_a=DEFAULT_CURRENTS_A,
                           settle_s=0.06, average_s=0.05, progress=None):
    """Steady-state points: for each speed, each current; returns a list of dicts with the
    means of commanded/measured current, speed and torque, the torque's standard
    deviation, and ``thermal_limited`` (the firmware reported THERMAL_LIMIT)."""
    limit = getattr(rig, "current_limit_a", robot.MAX_CURRENT_A)
    for i in currents_a:
        if not (isinstance(i, (int, float)) and math.isfinite(i) and abs(i) <= limit):
            raise CharacterizeError("currents_a: %r A is outside +/-%g A (the rig's current "
                                    "limit)" % (i, limit))
    for w in speeds_rad_s:
        if not (isinstance(w, (int, float)) and math.isfinite(w)
                and abs(w) <= robot.MAX_OUTPUT_SPEED_RAD_S):
            raise CharacterizeError("speeds_rad_s: %r rad/s is outside +/-%g rad/s (the "
                                    "actuator's maximum speed)"
                                    % (w, robot.MAX_OUTPUT_SPEED_RAD_S))
    points = []
    total = len(speeds_rad_s) * len(currents_a)
    for w in speeds_rad_s:
        for i in currents_a:
            r = rig.run(w, float(i), settle_s + average_s, settle_s)
            hot = bool(np.any(r["status"] & schema.STATUS_THERMAL_LIMIT))
            points.append({
                "speed_cmd_rad_s": float(w), "current_cmd_a": float(i),
                "current_a": float(np.mean(r["current_a"])),
                "speed_rad_s": float(np.mean(r["speed_rad_s"])),
                "torque_nm": float(np.mean(r["torque_nm"])),
                "torque_std_nm": float(np.std(r["torque_nm"])),
                "thermal_limited": hot})
            if progress is not None:
                progress("torque/current", len(points), total)
    return points


def measure_frequency_response(rig, freqs_hz=DEFAULT_FREQS_HZ, speed_rad_s=2.0,
                               offset_a=2.5, amplitude_a=2.5, settle_s=0.06, min_cycles=2,
                               min_record_s=0.3, progress=None):
    """Sine current ``offset + amplitude sin(2 pi f t)`` at constant speed, per frequency;
    returns records for ``bode_from_records``."""
    if speed_rad_s == 0.0:
        raise CharacterizeError("speed_rad_s must be non-zero (stiction at rest makes the "
                                "response nonlinear)")
    records = []
    for f in freqs_hz:
        f = float(f)
        if not 0.0 < f < 250.0:
            raise CharacterizeError("frequency %r Hz out of range (0, 250)" % f)
        cycles = max(min_cycles, int(math.ceil(min_record_s * f)))
        rec_s = cycles / f
        wf = 2.0 * math.pi * f

        def cur(t, wf=wf):
            return offset_a + amplitude_a * math.sin(wf * t)
        rms = math.sqrt(offset_a ** 2 + 0.5 * amplitude_a ** 2)
        r = rig.run(speed_rad_s, cur, settle_s + rec_s, settle_s, current_rms_a=rms)
        records.append({"freq_hz": f, "t_s": r["t_s"], "current_a": r["current_cmd_a"],
                        "current_measured_a": r["current_a"], "torque_nm": r["torque_nm"],
                        "speed_rad_s": float(np.mean(r["speed_rad_s"]))})
        if progress is not None:
            progress("frequency response", len(records), len(freqs_hz))
    return records


def _fit_points(points):
    return fit_friction_model([p["current_a"] for p in points],
                              [p["speed_rad_s"] for p in points],
                              [p["torque_nm"] for p in points])


def summarize_points(points, reject_outliers=False):
    """Fit on the moving, thermally clean points; stiction error at zero speed; peaks.

    ``reject_outliers``: after a first fit, drop points whose residual exceeds
    max(3 robust sigmas (1.4826 MAD), 0.01 Nm) and fit again (for noisy rigs such as a
    lifted leg; the dyno's points are clean)."""
    moving = [p for p in points if p["speed_cmd_rad_s"] != 0.0 and not p["thermal_limited"]]
    if not moving:
        raise CharacterizeError("no moving points to fit")
    fit = _fit_points(moving)
    rejected = 0
    if reject_outliers:
        res = np.array([p["torque_nm"] for p in moving]) - model_torque_nm(
            fit, [p["current_a"] for p in moving], [p["speed_rad_s"] for p in moving])
        sigma = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        keep = [p for p, r in zip(moving, res) if abs(r) <= max(3.0 * sigma, 0.01)]
        if len(keep) < len(moving) and len(keep) >= 8:
            rejected = len(moving) - len(keep)
            moving = keep
            fit = _fit_points(moving)
    out = {"fit": fit, "relative_error_vs_paper": relative_errors(fit),
           "points_fitted": len(moving), "points_rejected_as_outliers": rejected,
           "points_thermal_limited": sum(1 for p in points if p["thermal_limited"])}
    still = [p for p in points if p["speed_cmd_rad_s"] == 0.0 and abs(p["current_a"]) > 0.5]
    if still:
        # The model's prediction at w = 0 (sgn = 0): pure 36 kt i; the measured torque falls
        # short of it by the stiction the gearbox absorbs.
        errs = [abs(p["torque_nm"] - GEAR * fit["kt_nm_per_a"] * p["current_a"])
                / abs(GEAR * fit["kt_nm_per_a"] * p["current_a"]) for p in still]
        out["stiction"] = {"max_relative_error": float(max(errs)),
                           "points": len(still)}
    pos = [p for p in moving if p["current_a"] * p["speed_rad_s"] > 0]
    neg = [p for p in moving if p["current_a"] * p["speed_rad_s"] < 0]
    if pos:
        out["peak_positive_work_torque_nm"] = float(max(abs(p["torque_nm"]) for p in pos))
    if neg:
        out["peak_negative_work_torque_nm"] = float(max(abs(p["torque_nm"]) for p in neg))
    return out


def characterize(rig, speeds_rad_s=DEFAULT_SPEEDS_RAD_S, currents_a=DEFAULT_CURRENTS_A,
                 freqs_hz=DEFAULT_FREQS_HZ, bode_speed_rad_s=2.0, progress=None):
    """All three measurements on ``rig``; returns the JSON-ready report."""
    t0 = time.perf_counter()
    points = measure_torque_current(rig, speeds_rad_s, currents_a, progress=progress)
    summary = summarize_points(points)
    records = measure_frequency_response(rig, freqs_hz, speed_rad_s=bode_speed_rad_s,
                                         progress=progress)
    bode = bode_from_records(records)
    bode["speed_rad_s"] = float(bode_speed_rad_s)
    bode["current_range_a"] = [0.0, 5.0]
    # The static gain on the branch the sweep runs on, from the fitted model: (36 + k) kt.
    fit = summary["fit"]
    s = math.copysign(1.0, bode_speed_rad_s)
    bode["model_static_gain_nm_per_a"] = float(
        fit["kt_nm_per_a"] * (GEAR + s * fit["load_dependent"]))
    report = {
        "rig": getattr(rig, "describe", lambda: {})(),
        "torque_current": {"points": points, "speeds_rad_s": [float(w) for w in speeds_rad_s],
                           "currents_a": [float(i) for i in currents_a]},
        "friction_fit": summary,
        "paper_model": dict(PAPER_MODEL),
        "bode": bode,
        "paper_bandwidth_hz": PAPER_BANDWIDTH_HZ,
        "sim_seconds": getattr(rig, "sim_s", None),
        "wall_seconds": time.perf_counter() - t0,
    }
    return report
