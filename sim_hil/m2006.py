"""DJI M2006 P36 gearmotor behind a C610 controller: the actuator physics of the emulator.

The paper's dynamometer model (output side, omega in rad/s, current i in A)::

    tau_m   = 0.0069 Nm/A * i                      (at the rotor)
    tau_f   = -0.021 sgn(w) - 0.0045 w - 10.0 sgn(w) |tau_m|
    tau_out = 36 * tau_m + tau_f

plus what the formula leaves out and a plant needs:

- **Current loop**: the C610's closed current loop is a first-order lag from the set-point
  to the actual current, time constant ``CURRENT_LOOP_TAU_S``. The value is tuned so that a
  sine sweep of commanded current (0..5 A at a constant shaft speed, torque read on the dyno)
  measures the paper's 17 Hz torque bandwidth (-3 dB); ``tests/test_sim_m2006.py`` measures it.
  The lag is integrated exactly (piecewise constant set-points, also mid-step), and the torque
  applied over a step is the step's mean current.
- **Saturation and back-EMF**: the set-point is clamped to +/-10 A; the phase-equivalent DC
  model ``v = R i + k_e w_rotor`` with ``|v| <= VOLTAGE_LIMIT_V`` bounds the current the loop can
  reach. With k_e = k_t = 0.0069 V s/rad, R = 0.5 ohm and an effective 15.7 V (65 % of the 24 V
  bus: modulation depth, dead time and the phase-equivalent scaling), the output torque at 10 A
  reaches zero at about 60 rad/s (the paper's maximum speed); the limit starts to bite at about
  43 rad/s.
- **Stiction**: at (near) zero output speed the gearbox holds up to a breakaway torque
  ``STICTION_FACTOR * (0.021 Nm + 10 |tau_m|)``, i.e. 1.25 times the sliding Coulomb plus
  load-dependent friction (0.026 Nm unloaded, 0.89 Nm at 10 A). The physics engine realises
  it: the Coulomb + load-dependent part is a MuJoCo joint ``frictionloss`` (a dry-friction
  constraint that sticks below its limit), set each step from this model to the breakaway value
  when the shaft is (near) still and to the sliding value otherwise; the viscous part is joint
  damping.
- **Power**: electrical input ``P = R i^2 + k_e w_rotor i`` (copper loss plus mechanical
  power at the rotor; negative when the motor regenerates).
- **Inertia**: rotor 1.0e-6 kg m^2 (estimate), reflected to the output times 36^2 = 1.3e-3
  kg m^2 (MuJoCo joint armature).

``M2006Bank`` advances the plant's 12 motors together each millisecond.
"""
import array
import math

import numpy as np

from firmware_py import robot

from . import kernels
from .errors import SimError

GEAR_RATIO = robot.GEAR_RATIO
KT_NM_PER_A = robot.MOTOR_TORQUE_CONSTANT_NM_PER_A          # at the rotor
KE_V_S_PER_RAD = KT_NM_PER_A                               # SI: k_e == k_t (rotor side)
FRICTION_COULOMB_NM = robot.FRICTION_COULOMB_NM             # output side
FRICTION_VISCOUS_NM_S_PER_RAD = robot.FRICTION_VISCOUS_NM_S_PER_RAD
FRICTION_LOAD_DEPENDENT = robot.FRICTION_LOAD_DEPENDENT     # times |tau_m| (rotor Nm)
CURRENT_LIMIT_A = robot.MAX_CURRENT_A                       # C610 set-point range
RESISTANCE_OHM = 0.5                                        # phase-equivalent winding
BUS_VOLTAGE_V = 24.0
VOLTAGE_LIMIT_V = 15.7                                      # effective, see module doc
STICTION_FACTOR = 1.25                                      # breakaway / sliding friction
STICK_SPEED_RAD_S = 2e-3                                    # below this the shaft "sticks"
ROTOR_INERTIA_KG_M2 = 1.0e-6
REFLECTED_INERTIA_KG_M2 = ROTOR_INERTIA_KG_M2 * GEAR_RATIO * GEAR_RATIO
# Continuous-time value would be 1/(2*pi*17 Hz) = 9.36 ms; tuned on the measured sweep.
CURRENT_LOOP_TAU_S = 9.3e-3


def motor_torque_nm(current_a):
    """Torque at the rotor (Nm) for a motor current (A)."""
    return KT_NM_PER_A * np.asarray(current_a, dtype=float)


def friction_torque_nm(omega_out_rad_s, tau_m_nm):
    """The paper's sliding friction at the output (Nm) for output speed and rotor torque."""
    w = np.asarray(omega_out_rad_s, dtype=float)
    s = np.sign(w)
    return (-FRICTION_COULOMB_NM * s - FRICTION_VISCOUS_NM_S_PER_RAD * w
            - FRICTION_LOAD_DEPENDENT * s * np.abs(tau_m_nm))


def sliding_friction_level_nm(tau_m_nm):
    """Magnitude of the Coulomb + load-dependent friction (Nm, output side)."""
    return FRICTION_COULOMB_NM + FRICTION_LOAD_DEPENDENT * np.abs(tau_m_nm)


def breakaway_torque_nm(tau_m_nm):
    """Largest output torque the still gearbox holds by stiction (Nm) at rotor torque tau_m."""
    return STICTION_FACTOR * sliding_friction_level_nm(tau_m_nm)


def steady_output_torque_nm(current_a, omega_out_rad_s):
    """The paper's model: output torque (Nm) at a steady current and output speed (sliding)."""
    tau_m = motor_torque_nm(current_a)
    return GEAR_RATIO * tau_m + friction_torque_nm(omega_out_rad_s, tau_m)


def current_limits_a(omega_out_rad_s):
    """(low, high) motor current (A) reachable at an output speed: +/-10 A and |v| <= V_max."""
    w_rotor = np.asarray(omega_out_rad_s, dtype=float) * GEAR_RATIO
    emf = KE_V_S_PER_RAD * w_rotor
    hi = np.minimum(CURRENT_LIMIT_A, (VOLTAGE_LIMIT_V - emf) / RESISTANCE_OHM)
    lo = np.maximum(-CURRENT_LIMIT_A, (-VOLTAGE_LIMIT_V - emf) / RESISTANCE_OHM)
    return lo, hi


def electrical_power_w(current_a, omega_out_rad_s):
    """Electrical input power (W): copper loss R i^2 plus k_e w_rotor i (negative: regen)."""
    i = np.asarray(current_a, dtype=float)
    w_rotor = np.asarray(omega_out_rad_s, dtype=float) * GEAR_RATIO
    return RESISTANCE_OHM * i * i + KE_V_S_PER_RAD * w_rotor * i


class M2006Bank:
    """``n`` M2006 + C610 current loops, advanced together in steps of ``dt_s``.

    Per step: ``set_command(k, current_a, at_s)`` records a new set-point for motor ``k``
    taking effect ``at_s`` seconds into the coming step (as a CAN frame arriving mid-step
    does); ``advance(omega_out)`` integrates the current loops over the step at the given
    output speeds (rad/s, motor direction; n floats) and returns the per-motor output drive
    torque ``36 * tau_m`` (Nm, from the step's mean current). After it, ``current_a`` is the
    actual current, ``mean_current_a`` the step's mean, ``friction_level_nm`` the
    dry-friction limit for the physics (breakaway when still, sliding otherwise),
    ``power_w`` the step's electrical power. ``set_enabled(k, False)`` models a dead
    controller (no current).

    The values live in two float64 buffers, the kernel ``sim_hil.kernels.bank_advance``'s
    arguments: ``state`` (``setpoint_a`` | ``current_a`` | the new set-point's time and
    value | a segment-integrated end current and mean) and ``outputs``
    (``mean_current_a`` | ``drive_torque_nm`` | ``friction_level_nm`` | ``power_w`` |
    ``joint_torque_nm``); the named attributes are views of them.
    """

    def __init__(self, n, dt_s=1e-3, tau_s=CURRENT_LOOP_TAU_S):
        if not isinstance(n, int) or n < 1:
            raise SimError("M2006Bank: n must be an int >= 1, got %r" % (n,))
        if not dt_s > 0.0:
            raise SimError("M2006Bank: dt_s must be > 0, got %r" % (dt_s,))
        if not tau_s > 0.0:
            raise SimError("M2006Bank: tau_s must be > 0, got %r" % (tau_s,))
        self.n = n
        self.dt_s = float(dt_s)
        self.tau_s = float(tau_s)
        self._decay = math.exp(-self.dt_s / self.tau_s)
        self._mean_gain = self.tau_s / self.dt_s * (1.0 - self._decay)
        self.params = array.array("d", (
            self.dt_s, self.tau_s, self._decay, self._mean_gain, KT_NM_PER_A, GEAR_RATIO,
            FRICTION_COULOMB_NM, FRICTION_LOAD_DEPENDENT, STICK_SPEED_RAD_S,
            STICTION_FACTOR, RESISTANCE_OHM, _EMF_PER_OUTPUT_RAD_S,
            _VOLTAGE_FREE_SPEED_RAD_S, VOLTAGE_LIMIT_V, _INV_R, CURRENT_LIMIT_A))
        self.state = kernels.doubles(6 * n)
        self.outputs = kernels.doubles(5 * n)
        self.enabled = array.array("b", [1]) * n
        self._ones = kernels.doubles(n, 1.0)
        state = memoryview(self.state)
        (self.setpoint_a, self.current_a, self._td, self._u1, self._segment_end,
         self._segment_mean) = (state[i * n:(i + 1) * n] for i in range(6))
        outputs = memoryview(self.outputs)
        (self.mean_current_a, self.drive_torque_nm, self.friction_level_nm, self.power_w,
         self.joint_torque_nm) = (outputs[i * n:(i + 1) * n] for i in range(5))
        self._extra = []       # further set-point changes this step: (k, at_s, value)
        self._kernel = kernels.active().bank_advance
        self.reset()

    def reset(self):
        """All currents and set-points to zero."""
        n = self.n
        self.state[:] = kernels.doubles(6 * n)
        self._u1[:] = kernels.doubles(n, math.nan)
        self._segment_end[:] = kernels.doubles(n, math.nan)
        self._segment_mean[:] = kernels.doubles(n, math.nan)
        self.outputs[:] = kernels.doubles(5 * n)
        self.friction_level_nm[:] = kernels.doubles(n, float(breakaway_torque_nm(0.0)))
        del self._extra[:]

    def set_state(self, k, current_a, setpoint_a=None):
        """Set motor ``k``'s actual current (and optionally its set-point), e.g. for tests."""
        self.current_a[k] = float(current_a)
        if setpoint_a is not None:
            self.setpoint_a[k] = float(setpoint_a)

    def set_command(self, k, current_a, at_s=0.0):
        """New set-point (A, clamped to +/-10 A) for motor ``k``, ``at_s`` into the next step."""
        if not 0 <= k < self.n:
            raise SimError("M2006Bank.set_command: motor index %r out of range 0..%d"
                           % (k, self.n - 1))
        value = float(current_a)
        if value != value:
            raise SimError("M2006Bank.set_command: current_a is NaN for motor %d" % k)
        value = max(-CURRENT_LIMIT_A, min(CURRENT_LIMIT_A, value))
        at = max(0.0, min(self.dt_s, float(at_s)))
        if self._u1[k] != self._u1[k]:
            self._td[k] = at
            self._u1[k] = value
        else:
            self._extra.append((k, at, value))

    def set_enabled(self, k, on):
        """Enable or disable (no current at all: a dead controller) motor ``k``."""
        self.enabled[k] = 1 if on else 0

    def advance(self, omega_out_rad_s, signs=None):
        """Integrate the current loops over one step at output speeds ``signs[k] *
        omega_out_rad_s[k]`` (signs: default all +1); returns ``drive_torque_nm``. With
        joint-side speeds and the direction signs, ``joint_torque_nm`` is the joint-side
        torque."""
        if len(omega_out_rad_s) != self.n:
            raise SimError("M2006Bank.advance: need %d speeds, got %d"
                           % (self.n, len(omega_out_rad_s)))
        speeds = omega_out_rad_s
        if not _float64_buffer(speeds):
            speeds = array.array("d", [float(w) for w in speeds])
        self.advance_buffers(speeds, self._ones if signs is None else signs)
        return self.drive_torque_nm

    def advance_buffers(self, speeds, signs):
        """``advance`` for n-value float64 buffers of speeds and signs, unchecked (the
        plant's per-millisecond call)."""
        if self._extra:
            self._integrate_segments()
        self._kernel(self.params, self.state, self.outputs, self.enabled, signs, speeds)

    def _integrate_segments(self):
        """Exact lag integration for motors with several set-points within this step: their
        end current and mean into the state's segment part, their last set-point as the
        set-point, no pending change."""
        tau = self.tau_s
        h = self.dt_s
        changes = {}
        for k, at, value in self._extra:
            changes.setdefault(k, [(self._td[k], self._u1[k])]).append((at, value))
        del self._extra[:]
        for k, lst in changes.items():
            lst.sort(key=lambda c: c[0])          # stable: same-time changes keep order
            u = self.setpoint_a[k]
            i = self.current_a[k]
            t = 0.0
            acc = 0.0
            for at, value in lst + [(h, None)]:
                if at > t:
                    e = math.exp(-(at - t) / tau)
                    acc += (at - t) * u + (i - u) * tau * (1.0 - e)
                    i = u + (i - u) * e
                    t = at
                if value is not None:
                    u = value
            self._segment_end[k] = i
            self._segment_mean[k] = acc / h
            self.setpoint_a[k] = u
            self._u1[k] = math.nan
            self._td[k] = 0.0


def _float64_buffer(values):
    """Whether ``values`` is a C-contiguous float64 buffer (what the kernel takes)."""
    try:
        view = memoryview(values)
    except TypeError:
        return False
    return view.format in ("d", "<d", "=d") and view.c_contiguous


_EMF_PER_OUTPUT_RAD_S = KE_V_S_PER_RAD * GEAR_RATIO
_INV_R = 1.0 / RESISTANCE_OHM
# Below this output speed (V_max - k_e w_rotor)/R >= 10 A: the voltage limit cannot bind.
_VOLTAGE_FREE_SPEED_RAD_S = (VOLTAGE_LIMIT_V - CURRENT_LIMIT_A * RESISTANCE_OHM) / \
    _EMF_PER_OUTPUT_RAD_S
