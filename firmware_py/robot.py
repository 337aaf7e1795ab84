"""The one description of Pupper v2 (DJI M2006 actuators).

Firmware, planner and simulator all read this module, so geometry, masses, limits and the
CAN bus map exist exactly once. Values come from the public Pupper v2 URDF (see
../shared/DESIGN.md). Portable: plain tuples and floats, importable under MicroPython.

Conventions: body frame x forward, y left, z up. Legs FR, FL, BR, BL (0..3). Joints per leg:
abduction (about +x), hip (about +y), knee (about +y, relative to the upper leg); positive
angles follow the right-hand rule. At q = (0, 0, 0) the leg hangs straight down. Actuator
index = 3 * leg + joint.
"""
import math

NUM_LEGS = 4
JOINTS_PER_LEG = 3
NUM_JOINTS = 12

LEG_NAMES = ("FR", "FL", "BR", "BL")
JOINT_NAMES = ("abduction", "hip", "knee")

# Mass (kg)
CHASSIS_MASS_KG = 0.991
ABDUCTION_LINK_MASS_KG = 0.106
UPPER_LEG_MASS_KG = 0.142
LOWER_LEG_MASS_KG = 0.038
TOTAL_MASS_KG = CHASSIS_MASS_KG + NUM_LEGS * (
    ABDUCTION_LINK_MASS_KG + UPPER_LEG_MASS_KG + LOWER_LEG_MASS_KG)

# Chassis box used for inertia and collision (m): length, width, height.
CHASSIS_SIZE_M = (0.276, 0.094, 0.05)

# Geometry (m)
ABDUCTION_X_M = 0.10            # abduction axes at x = +/- this (front/back)
ABDUCTION_Y_M = 0.047           # and y = +/- this (left/right)
ABDUCTION_OFFSET_M = 0.0395     # hip joint further out laterally from the abduction axis
UPPER_LEG_M = 0.08              # hip to knee
LOWER_LEG_M = 0.11              # knee to foot centre
FOOT_RADIUS_M = 0.01

# Abduction axis origin per leg in the body frame, and lateral side (+1 left, -1 right).
LEG_ORIGINS_M = (
    (ABDUCTION_X_M, -ABDUCTION_Y_M, 0.0),    # FR
    (ABDUCTION_X_M, ABDUCTION_Y_M, 0.0),     # FL
    (-ABDUCTION_X_M, -ABDUCTION_Y_M, 0.0),   # BR
    (-ABDUCTION_X_M, ABDUCTION_Y_M, 0.0),    # BL
)
LEG_SIDES = (-1.0, 1.0, -1.0, 1.0)

# Joint limits (rad), per joint within a leg, from the URDF.
ABDUCTION_LIMITS_RAD = (-0.785, 0.785)
HIP_LIMITS_RAD = (-1.309, 4.451)
KNEE_LIMITS_RAD = (-2.880, 2.880)
JOINT_LIMITS_RAD = (ABDUCTION_LIMITS_RAD, HIP_LIMITS_RAD, KNEE_LIMITS_RAD)
Q_MIN_RAD = tuple(JOINT_LIMITS_RAD[j % 3][0] for j in range(NUM_JOINTS))
Q_MAX_RAD = tuple(JOINT_LIMITS_RAD[j % 3][1] for j in range(NUM_JOINTS))

# Actuator: DJI M2006 P36 + C610 (paper's dynamometer model, output side).
GEAR_RATIO = 36.0
ENCODER_COUNTS_PER_ROTOR_TURN = 8192
# A joint position target at most this far beyond a joint limit is taken as the limit
# (clamped) by the SDK and the firmware; farther out it is refused. Four rotor counts at
# the joint (2 pi / (8192 * 36) rad each, 8.5e-5 rad in all): a joint lying on its hard
# stop reads a fraction of a count to a count or two past the limit (encoder quantisation
# and float32 telemetry, whose rounding near 4.5 rad is 5e-7 rad), so holding the pose one
# read works there, while a target a visible angle outside the limit is still refused.
Q_LIMIT_TOLERANCE_RAD = 4 * 2.0 * math.pi / (ENCODER_COUNTS_PER_ROTOR_TURN * GEAR_RATIO)
MOTOR_TORQUE_CONSTANT_NM_PER_A = 0.0069     # at the rotor
FRICTION_COULOMB_NM = 0.021                  # tau_f = -c*sgn(w) - b*w - k*sgn(w)*|tau_m|
FRICTION_VISCOUS_NM_S_PER_RAD = 0.0045
FRICTION_LOAD_DEPENDENT = 10.0               # times |tau_m| at the rotor
# Torsional stiffness of the 36:1 gearbox between rotor (encoder) and output, as seen at the
# output: the rotor angle is 36 (theta_out + tau / k). No published value for the M2006 P36;
# industrial planetary gearheads of 15-40 Nm rated torque have 7e3-1.2e4 Nm/rad (2.1-3.5
# Nm/arcmin), 250-600 Nm/rad per Nm rated, so 300-600 Nm/rad for this 1 Nm gearbox. This is
# the stiffest plausible value (a few times that): the emulator's gearbox, and the bound the
# firmware's stuck-encoder rule assumes (the least rotor motion a torque change can make).
GEARBOX_STIFFNESS_NM_PER_RAD = 2000.0
C610_MAX_CURRENT_MA = 10000
MAX_CURRENT_A = 10.0
CONTINUOUS_TORQUE_NM = 1.0
MAX_OUTPUT_SPEED_RAD_S = 60.0
TORQUE_BANDWIDTH_HZ = 17.0

# CAN bus map: front legs on bus 0, rear legs on bus 1, ESC IDs 1..6 on each bus.
NUM_BUSES = 2


def joint_bus(index):
    """CAN bus (0 or 1) carrying actuator ``index``."""
    return 0 if index < 6 else 1


def joint_esc_id(index):
    """C610 ESC ID (1..6) of actuator ``index`` on its bus."""
    return index % 6 + 1


# Per-joint direction sign between the motor's positive rotation and the joint's.
DIRECTION_SIGNS = (-1, -1, 1, -1, 1, -1, -1, -1, 1, -1, 1, -1)

# Default stance of the reference trot controller (DESIGN.md).
STANCE_DELTA_X_M = 0.10
STANCE_DELTA_Y_M = 0.10
STANCE_X_SHIFT_M = 0.005
DEFAULT_BODY_HEIGHT_M = 0.14


def default_stance():
    """Foot positions (x, y, z) per leg in the body frame for the default stance."""
    dx = STANCE_DELTA_X_M
    dy = STANCE_DELTA_Y_M
    sx = STANCE_X_SHIFT_M
    z = -DEFAULT_BODY_HEIGHT_M
    return ((dx + sx, -dy, z), (dx + sx, dy, z), (-dx + sx, -dy, z), (-dx + sx, dy, z))


# Homing (calibration), as the original firmware did it: joint groups in the order knees,
# abduction, hips; each joint moves 0.0015 rad per 1 ms tick (1.5 rad/s) towards its hard
# stop under a 6 A current limit, and the stop is detected when the measured current reaches
# 5 A. The hard stops are the joint limits above (the emulator's MuJoCo limits are exactly
# these). Directions as in the original: abduction outward (the leg's side), hips +1 (to
# 4.451 rad), knees -1 (to -2.880 rad).
HOMING_JOINT_ORDER = (2, 0, 1)              # joint within a leg: knee, abduction, hip
HOMING_DIRECTIONS = tuple(
    (int(LEG_SIDES[j // 3]), 1, -1)[j % 3] for j in range(NUM_JOINTS))
HOMING_STOP_RAD = tuple(
    Q_MAX_RAD[j] if HOMING_DIRECTIONS[j] > 0 else Q_MIN_RAD[j] for j in range(NUM_JOINTS))
HOMING_STEP_RAD_PER_TICK = 0.0015
HOMING_SPEED_RAD_S = HOMING_STEP_RAD_PER_TICK / 0.001
HOMING_CURRENT_LIMIT_A = 6.0
HOMING_TRIP_CURRENT_A = 5.0
