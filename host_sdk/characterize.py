"""Actuator characterisation (``pupper characterize``): the paper's dynamometer experiments.

Three measurements of one M2006 + C610 actuator, each as the paper made it:

1. **Torque against current at several output speeds** (the paper's measured-torque
   figure): the load holds the output speed; the current is stepped through a list; after
   each step settles, the mean output torque, measured current and speed are recorded.
2. **Friction-model fit**: a linear least-squares fit of the paper's model (output side)::

       tau_out = 36 kt i + c sgn(w) + b w + k sgn(w) |tau_m|,   tau_m = kt i

   Linear in (36 kt, c, b, k kt), from which kt, c, b, k follow (the paper's values:
   kt = 0.0069 Nm/A, c = -0.021 Nm, b = -0.0045 Nm s/rad, k = -10.0), with R^2. Points at
   zero speed are measured and plotted but not fitted: the model has no stiction term
   (``sgn(0) = 0``), and the paper reports its zero-speed error (up to 28 %) separately;
   so do we (``stiction``).
3. **Frequency response 0-40 Hz** (the paper's Bode plot): a sinusoidal current from 0 to
   5 A at a constant shaft speed (so the friction stays on one branch and the response is
   linear), one frequency at a time; torque and commanded current are fitted with sines of
   that frequency, giving gain (Nm/A) and phase; the magnitude is normalised to the lowest
   frequency and the -3 dB bandwidth interpolated.

Acquisition, firmware in the loop:

- ``SimDyno`` (``sim_hil.rigs``, found by name through ``host_sdk.extensions``; also
  reachable as ``host_sdk.characterize.SimDyno``): the emulator's ``dyno`` scene in
  lockstep (``sim_hil.runner.Emulator``, queue link, the real firmware core, CPython or
  MicroPython). Commands go through the firmware's TORQUE path: the wanted current ``i``
  becomes the torque ``tau`` that the firmware's own actuator model
  (``firmware_py.actuator``) maps back to ``i`` at the measured speed; the firmware sends
  the C610 set-point over the emulated CAN bus. Measurements: the dyno's
  torque sensor (plant state), the firmware's telemetry current and speed. The firmware's
  position limits allow +/-6.28 rad, so the shaft cannot turn forever: every experiment
  is laid out in passes across that range, with a zero-current return in between (as a
  real limited-travel rig does).
- ``LegRig``: a real robot over the SDK (see ``docs/characterization.md``): one leg lifted,
  a known mass at the foot; the joint is moved at constant speeds by JOINT_PD and the
  output torque is the known gravity torque of leg and mass. Limits are documented there.

A host-side I^2t estimate (the firmware's own thermal model: 30 s time constant, tripping
at the continuous current squared) inserts zero-current cooling pauses before a step would
take the motor near the firmware's thermal derating, and points measured while the
firmware reports THERMAL_LIMIT are flagged and not fitted.
"""
import math
import time

import numpy as np

from firmware_py import robot
from firmware_py import safety as fw_safety
from host_sdk.errors import PupperError
from protocol import schema

GEAR = robot.GEAR_RATIO
PAPER_MODEL = {
    "kt_nm_per_a": robot.MOTOR_TORQUE_CONSTANT_NM_PER_A,
    "coulomb_nm": -robot.FRICTION_COULOMB_NM,
    "viscous_nm_s_per_rad": -robot.FRICTION_VISCOUS_NM_S_PER_RAD,
    "load_dependent": -robot.FRICTION_LOAD_DEPENDENT,
}
PAPER_BANDWIDTH_HZ = 17.0

DEFAULT_SPEEDS_RAD_S = (-30.0, -10.0, 0.0, 10.0, 30.0)
DEFAULT_CURRENTS_A = tuple(float(x) for x in range(-10, 11))
DEFAULT_FREQS_HZ = (1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 17.0, 18.0, 20.0,
                    22.0, 25.0, 30.0, 35.0, 40.0)
QUICK_SPEEDS_RAD_S = (-20.0, 0.0, 5.0, 20.0)
QUICK_CURRENTS_A = (-8.0, -3.0, 3.0, 8.0)
QUICK_FREQS_HZ = (2.0, 10.0, 15.0, 20.0, 30.0)

TICK_S = 1e-3
THERMAL_TAU_S = fw_safety.THERMAL_TAU_S
THERMAL_TRIP_A2 = fw_safety.THERMAL_TRIP_A2
THERMAL_PAUSE_ABOVE = 0.7          # of the trip level, predicted at the end of a step
THERMAL_PAUSE_UNTIL = 0.4


class CharacterizeError(PupperError):
    """The characterisation could not run or its data are unusable (says why)."""


# ---- analysis (pure functions) -----------------------------------------------------------

def _check_same_length(**arrays):
    n = None
    out = {}
    for name, a in arrays.items():
        v = np.asarray(a, dtype=float).ravel()
        if n is None:
            n = v.size
        elif v.size != n:
            raise CharacterizeError("%s: expected %d values like the others, got %d"
                                    % (name, n, v.size))
        if not np.all(np.isfinite(v)):
            raise CharacterizeError("%s: non-finite value(s)" % name)
        out[name] = v
    return out


def model_torque_nm(coefs, current_a, speed_rad_s):
    """Output torque (Nm) of the friction model ``coefs`` (keys as in ``PAPER_MODEL``)."""
    i = np.asarray(current_a, dtype=float)
    w = np.asarray(speed_rad_s, dtype=float)
    kt = coefs["kt_nm_per_a"]
    s = np.sign(w)
    return (GEAR * kt * i + coefs["coulomb_nm"] * s + coefs["viscous_nm_s_per_rad"] * w
            + coefs["load_dependent"] * s * np.abs(kt * i))


def fit_friction_model(current_a, speed_rad_s, torque_nm):
    """Least-squares fit of ``tau = 36 kt i + c sgn(w) + b w + k sgn(w) |kt i|``.

    Returns {"kt_nm_per_a", "coulomb_nm", "viscous_nm_s_per_rad", "load_dependent", "r2",
    "rmse_nm", "n", "max_abs_error_nm"}. Needs points at two or more speeds of each sign
    and currents of both signs (else the terms are not separable)."""
    d = _check_same_length(current_a=current_a, speed_rad_s=speed_rad_s, torque_nm=torque_nm)
    i, w, y = d["current_a"], d["speed_rad_s"], d["torque_nm"]
    if i.size < 4:
        raise CharacterizeError("fit needs at least 4 points, got %d" % i.size)
    if np.any(w == 0.0):
        raise CharacterizeError("fit: speed_rad_s contains 0 (sgn(0) = 0 has no friction "
                                "branch; leave zero-speed points out)")
    s = np.sign(w)
    a = np.column_stack([i, s, w, s * np.abs(i)])
    if np.linalg.matrix_rank(a) < 4:
        raise CharacterizeError("fit: the points do not separate the four terms (need "
                                "several speeds of both signs and currents of both signs)")
    x, *_ = np.linalg.lstsq(a, y, rcond=None)
    kt = x[0] / GEAR
    pred = a @ x
    res = y - pred
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res ** 2)) / ss_tot if ss_tot > 0 else float("nan")
    return {"kt_nm_per_a": float(kt), "coulomb_nm": float(x[1]),
            "viscous_nm_s_per_rad": float(x[2]), "load_dependent": float(x[3] / kt),
            "r2": r2, "rmse_nm": float(np.sqrt(np.mean(res ** 2))),
            "max_abs_error_nm": float(np.max(np.abs(res))), "n": int(i.size)}


def relative_errors(fit, reference=None):
    """Per coefficient: (fit - reference) / |reference| (reference: ``PAPER_MODEL``)."""
    ref = PAPER_MODEL if reference is None else reference
    return {k: (fit[k] - v) / abs(v) for k, v in ref.items()}


def sine_fit(t_s, y, freq_hz):
    """Least-squares fit of a sine of known frequency plus an offset: returns
    (amplitude, phase_rad, offset) with ``y ~ amplitude * sin(2 pi f t + phase) + offset``."""
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(y, dtype=float)
    if t.size != v.size or t.size < 4:
        raise CharacterizeError("sine_fit: need >= 4 samples of t and y of equal length")
    wt = 2.0 * math.pi * float(freq_hz) * t
    m = np.column_stack([np.sin(wt), np.cos(wt), np.ones_like(t)])
    (a, b, c), *_ = np.linalg.lstsq(m, v, rcond=None)
    return float(math.hypot(a, b)), float(math.atan2(b, a)), float(c)


def bandwidth_3db(freqs_hz, magnitude_db):
    """First frequency where the magnitude falls through -3 dB (linear interpolation in dB
    between the two measured frequencies around it), or None if it never does."""
    f = np.asarray(freqs_hz, dtype=float)
    m = np.asarray(magnitude_db, dtype=float)
    for k in range(1, f.size):
        if m[k] < -3.0 <= m[k - 1]:
            return float(f[k - 1] + (f[k] - f[k - 1]) * (-3.0 - m[k - 1]) / (m[k] - m[k - 1]))
    return None


def bode_from_records(records, reference_gain=None):
    """Gain, magnitude (dB, relative to the lowest frequency or ``reference_gain``) and
    phase (deg, unwrapped) from per-frequency records {"freq_hz", "t_s", "current_a",
    "torque_nm"}; plus the -3 dB bandwidth."""
    rows = []
    for r in sorted(records, key=lambda r: r["freq_hz"]):
        f = r["freq_hz"]
        ai, pi, _ = sine_fit(r["t_s"], r["current_a"], f)
        at, pt, _ = sine_fit(r["t_s"], r["torque_nm"], f)
        if ai <= 0.0:
            raise CharacterizeError("bode: no current excitation at %g Hz" % f)
        rows.append((f, at / ai, pt - pi))
    if not rows:
        raise CharacterizeError("bode: no frequencies measured")
    freqs = np.array([r[0] for r in rows])
    gain = np.array([r[1] for r in rows])
    phase = np.unwrap(np.array([r[2] for r in rows]))
    phase -= 2.0 * math.pi * round(phase[0] / (2.0 * math.pi))
    g0 = gain[0] if reference_gain is None else float(reference_gain)
    mag_db = 20.0 * np.log10(gain / g0)
    bw = bandwidth_3db(freqs, mag_db)
    # Delay implied by the phase at the highest frequency minus a first-order lag with the
    # measured bandwidth (what is left is transport: host -> firmware -> CAN -> C610).
    delay = None
    if bw is not None:
        lag = -np.arctan(freqs / bw)
        delay = float(np.polyfit(2 * math.pi * freqs, phase - lag, 1)[0] * -1.0)
    return {"freq_hz": freqs.tolist(), "gain_nm_per_a": gain.tolist(),
            "magnitude_db": mag_db.tolist(), "phase_deg": np.degrees(phase).tolist(),
            "reference_gain_nm_per_a": float(g0), "bandwidth_hz": bw,
            "transport_delay_s": delay}


# ---- thermal bookkeeping -----------------------------------------------------------------

class ThermalEstimate:
    """The firmware's I^2t filter, run on the host over the currents it commands, to pause
    before a step would approach the firmware's thermal derating."""

    def __init__(self, tau_s=THERMAL_TAU_S, trip_a2=THERMAL_TRIP_A2):
        self.tau_s = float(tau_s)
        self.trip_a2 = float(trip_a2)
        self.x_a2 = 0.0

    def after(self, current_rms_a, seconds):
        """I^2t state after ``seconds`` at ``current_rms_a`` (not applied)."""
        i2 = current_rms_a * current_rms_a
        return i2 + (self.x_a2 - i2) * math.exp(-seconds / self.tau_s)

    def advance(self, current_rms_a, seconds):
        self.x_a2 = self.after(current_rms_a, seconds)

    def cooling_s(self, current_rms_a, seconds):
        """Zero-current seconds needed first so that the step stays below the pause level
        (0 if none)."""
        if self.after(current_rms_a, seconds) <= THERMAL_PAUSE_ABOVE * self.trip_a2:
            return 0.0
        target = THERMAL_PAUSE_UNTIL * self.trip_a2
        if self.x_a2 <= target:
            return 0.0
        return self.tau_s * math.log(self.x_a2 / target)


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


# ---- real robot: one leg lifted, a known load -------------------------------------------------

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


# ---- figures and summary ---------------------------------------------------------------------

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


def __getattr__(name):
    # ``SimDyno`` lives in the emulator (``sim_hil.rigs``); resolved by name on first use.
    if name == "SimDyno":
        from host_sdk import extensions
        return extensions.load("SimDyno")
    raise AttributeError("module %r has no attribute %r" % (__name__, name))
