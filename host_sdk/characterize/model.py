"""The paper's actuator model, its fit, the frequency-response analysis and the
host-side thermal estimate: pure functions of measured data."""
import math

import numpy as np

from firmware_py import robot
from firmware_py import safety as fw_safety
from host_sdk.errors import PupperError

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
