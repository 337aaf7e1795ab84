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
  lockstep, driven through ``host_sdk.Pupper`` on the lockstep ``sim`` transport (the real
  firmware core, CPython or MicroPython). Commands go through the firmware's TORQUE path: the wanted current ``i``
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

Modules: ``model`` (the model, its fit, the Bode analysis, the thermal estimate: pure
functions), ``sweeps`` (the experiments on a rig and ``characterize``), ``leg`` (the robot's
lifted-leg rig), ``report`` (figures, summary, JSON).
"""
from host_sdk.characterize.model import (CharacterizeError, DEFAULT_CURRENTS_A,
                                         DEFAULT_FREQS_HZ, DEFAULT_SPEEDS_RAD_S, GEAR,
                                         PAPER_BANDWIDTH_HZ, PAPER_MODEL, QUICK_CURRENTS_A,
                                         QUICK_FREQS_HZ, QUICK_SPEEDS_RAD_S,
                                         THERMAL_PAUSE_ABOVE, THERMAL_PAUSE_UNTIL,
                                         THERMAL_TAU_S, THERMAL_TRIP_A2, TICK_S,
                                         ThermalEstimate, bandwidth_3db, bode_from_records,
                                         fit_friction_model, model_torque_nm, relative_errors,
                                         sine_fit)
from host_sdk.characterize.sweeps import (characterize, measure_frequency_response,
                                          measure_torque_current, summarize_points)
from host_sdk.characterize.leg import (ACCEL_SPAN, BODE_NOTE, GRAVITY_M_S2, LEG_BIN_RAD,
                                       LEG_HIP_RAD, LEG_KNEE_RANGE_RAD, LEG_MAX_ACCEL_RAD_S2,
                                       LEG_SPEEDS_RAD_S, LegRig, QUICK_LEG_SPEEDS_RAD_S,
                                       bin_leg_samples, characterize_leg, knee_load_torque_nm)
from host_sdk.characterize.report import (jsonable, plot_bode, plot_torque_current,
                                          save_figures, summary_text)


def __getattr__(name):
    # ``SimDyno`` lives in the emulator (``sim_hil.rigs``); resolved by name on first use.
    if name == "SimDyno":
        from host_sdk import extensions
        return extensions.load("SimDyno")
    raise AttributeError("module %r has no attribute %r" % (__name__, name))
