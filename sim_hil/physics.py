"""MuJoCo models of Pupper and of the actuator dyno, generated from ``firmware_py.robot``.

``robot_mjcf()`` writes the MJCF of the robot from the one robot description: a chassis box
with its mass on a free joint, per leg an abduction link, upper and lower leg (capsules with
the URDF masses) and a foot sphere (radius 0.01 m, friction 1.0), hinge joints with the
description's axes and limits (the limits are stiff hard stops, as homing needs), joint
armature = the M2006 rotor inertia reflected through 36:1, joint damping = the paper's viscous
friction, and a ground plane. Timestep 1 ms, implicit-in-velocity integration. The motors
drive the joints through ``motor`` actuators (gear 1; ctrl is the joint torque in Nm); the
Coulomb + load-dependent friction and stiction are the joints' ``frictionloss``, which the
plant sets every step from ``sim_hil.m2006``. Robot geoms collide with the ground only (not
with each other). Initial poses: "standing" puts the feet at ``robot.default_stance()``
(through ``kinematics.leg_ik``), i.e. the body origin 0.14 m above the foot centres and
0.15 m above the ground with the foot spheres just touching; "lying" folds the legs (upper
leg back, knee against its stop) and lets the unpowered robot settle onto its chassis for
0.6 s before time zero.

``dyno_mjcf()`` is the test rig of ``pupper characterize``: one actuator shaft (same
armature, damping and friction) coupled to a programmable load that holds a speed (a stiff
velocity servo; its torque is the measurement), applies a torque, or lets the shaft run free.

``RobotPhysics`` / ``DynoPhysics`` wrap model and data; ``SimImu`` turns the body state into
the firmware's IMU interface (``read(out) -> bool``).
"""
import math

import mujoco
import numpy as np

from firmware_py import kinematics, robot

from . import m2006
from .errors import SimError

TIMESTEP_S = 0.001
GRAVITY_M_S2 = 9.81
FOOT_FRICTION = 1.0
ARMATURE_KG_M2 = m2006.REFLECTED_INERTIA_KG_M2
JOINT_DAMPING_NM_S_PER_RAD = m2006.FRICTION_VISCOUS_NM_S_PER_RAD
# Hard stops: stiff limit constraints (time constant 2 ms = 2 timesteps, critically damped).
LIMIT_SOLREF = "0.002 1"
# Dry friction (frictionloss) as a stiff constraint: MuJoCo's default softness lets a joint
# creep at ~0.02 rad/s under a load just below the limit; this holds it to ~2e-6 rad/s.
FRICTION_SOLREF = "0.002 1"
FRICTION_SOLIMP = "0.9999 0.9999 0.001"
UPPER_LEG_RADIUS_M = 0.011
LOWER_LEG_RADIUS_M = 0.007
ABDUCTION_RADIUS_M = 0.014
# Folded "lying" joint angles (abduction outward, hip, knee): upper leg back, lower leg
# forward against the knee stop, chassis on the ground (where the unpowered robot settles).
LYING_ABDUCTION_OUT_RAD = 0.14
LYING_HIP_RAD = 1.32
LYING_KNEE_RAD = -2.85
LYING_SETTLE_STEPS = 600
# "suspended": the robot held in the air (base welded at its MJCF position, 0.3 m up, where no
# leg reaches the ground), legs unpowered and settled from hanging straight down: the pose
# for homing/calibration, in which every joint can swing to both hard stops.
SUSPEND_WELD = "suspend"
INITIAL_POSES = ("lying", "standing", "suspended")

# MuJoCo stages this small model does not need, switched off for speed: constraint-island
# discovery (one island here; the solver result is the same) and the BVH mid-phase (18
# geoms: brute force finds the same contacts). Traces are bit-identical with and without
# them (tests/test_sim_physics.py checks it).
SPEED_DISABLE_FLAGS = tuple(n for n in ("mjDSBL_ISLAND", "mjDSBL_MIDPHASE")
                            if hasattr(mujoco.mjtDisableBit, n))


def _speed_flags(model, on=True):
    """Set (or clear) ``SPEED_DISABLE_FLAGS`` on ``model``."""
    bits = 0
    for n in SPEED_DISABLE_FLAGS:
        bits |= int(getattr(mujoco.mjtDisableBit, n))
    if on:
        model.opt.disableflags |= bits
    else:
        model.opt.disableflags &= ~bits


JOINT_NAMES = tuple("%s_%s" % (robot.LEG_NAMES[i // 3], robot.JOINT_NAMES[i % 3])
                    for i in range(robot.NUM_JOINTS))


def _f(x):
    return repr(float(x))


def _vec(*xs):
    return " ".join(_f(x) for x in xs)


def _quat_from_rpy(roll, pitch):
    """Quaternion (w, x, y, z) of R = Ry(pitch) * Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    # q = qy(pitch) * qx(roll)
    return (cp * cr, cp * sr, sp * cr, -sp * sr)


def obstacle_mjcf(obstacles):
    """MJCF <geom> lines of static boxes: each a dict with ``pos`` (x, y, z centre, m),
    ``size`` (half extents, m) and optional ``name``, ``friction`` (default FOOT_FRICTION)."""
    out = []
    for i, ob in enumerate(obstacles or ()):
        pos = [float(v) for v in ob["pos"]]
        size = [float(v) for v in ob["size"]]
        if len(pos) != 3 or len(size) != 3 or min(size) <= 0.0 or not all(
                math.isfinite(v) for v in pos + size):
            raise SimError("obstacle %d: pos and size need 3 finite values, size > 0; got %r"
                           % (i, ob))
        out.append('    <geom name="%s" type="box" pos="%s" size="%s" contype="1"'
                   ' conaffinity="1" friction="%s 0.005 0.0001" rgba="0.6 0.45 0.3 1"/>'
                   % (ob.get("name", "obstacle%d" % i), _vec(*pos), _vec(*size),
                      _f(ob.get("friction", FOOT_FRICTION))))
    return out


def robot_mjcf(floor_tilt_rad=(0.0, 0.0), obstacles=()):
    """MJCF text of Pupper on a ground plane (tilted by (roll, pitch) rad if asked), with
    optional static box ``obstacles`` (see ``obstacle_mjcf``)."""
    roll, pitch = (float(v) for v in floor_tilt_rad)
    fq = _quat_from_rpy(roll, pitch)
    sx, sy, sz = robot.CHASSIS_SIZE_M
    fl = _f(m2006.breakaway_torque_nm(0.0))
    lines = [
        '<mujoco model="pupper">',
        '  <compiler angle="radian" autolimits="true"/>',
        '  <option timestep="%s" integrator="implicitfast" gravity="0 0 %s"/>'
        % (_f(TIMESTEP_S), _f(-GRAVITY_M_S2)),
        '  <default>',
        '    <joint type="hinge" armature="%s" damping="%s" frictionloss="%s"'
        ' solreflimit="%s" solreffriction="%s" solimpfriction="%s"/>'
        % (_f(ARMATURE_KG_M2), _f(JOINT_DAMPING_NM_S_PER_RAD), fl, LIMIT_SOLREF,
           FRICTION_SOLREF, FRICTION_SOLIMP),
        '    <geom contype="2" conaffinity="1" condim="3" friction="%s 0.005 0.0001"/>'
        % _f(FOOT_FRICTION),
        '  </default>',
        '  <worldbody>',
        '    <geom name="floor" type="plane" size="0 0 0.05" quat="%s" contype="1"'
        ' conaffinity="1" friction="%s 0.005 0.0001"/>' % (_vec(*fq), _f(FOOT_FRICTION)),
    ] + obstacle_mjcf(obstacles) + [
        '    <body name="base" pos="0 0 0.3">',
        '      <freejoint name="base"/>',
        '      <geom name="chassis" type="box" size="%s" mass="%s"/>'
        % (_vec(sx / 2, sy / 2, sz / 2), _f(robot.CHASSIS_MASS_KG)),
        '      <site name="imu" pos="0 0 0"/>',
    ]
    for leg in range(robot.NUM_LEGS):
        name = robot.LEG_NAMES[leg]
        ox, oy, oz = robot.LEG_ORIGINS_M[leg]
        sd = robot.LEG_SIDES[leg] * robot.ABDUCTION_OFFSET_M
        a_lo, a_hi = robot.ABDUCTION_LIMITS_RAD
        h_lo, h_hi = robot.HIP_LIMITS_RAD
        k_lo, k_hi = robot.KNEE_LIMITS_RAD
        lines += [
            '      <body name="%s_abduction_link" pos="%s">' % (name, _vec(ox, oy, oz)),
            '        <joint name="%s_abduction" axis="1 0 0" range="%s %s"/>'
            % (name, _f(a_lo), _f(a_hi)),
            '        <geom name="%s_abduction_geom" type="capsule" fromto="0 0 0 0 %s 0"'
            ' size="%s" mass="%s"/>' % (name, _f(sd), _f(ABDUCTION_RADIUS_M),
                                        _f(robot.ABDUCTION_LINK_MASS_KG)),
            '        <body name="%s_upper_leg" pos="0 %s 0">' % (name, _f(sd)),
            '          <joint name="%s_hip" axis="0 1 0" range="%s %s"/>'
            % (name, _f(h_lo), _f(h_hi)),
            '          <geom name="%s_upper_geom" type="capsule" fromto="0 0 0 0 0 %s"'
            ' size="%s" mass="%s"/>' % (name, _f(-robot.UPPER_LEG_M),
                                        _f(UPPER_LEG_RADIUS_M), _f(robot.UPPER_LEG_MASS_KG)),
            '          <body name="%s_lower_leg" pos="0 0 %s">' % (name, _f(-robot.UPPER_LEG_M)),
            '            <joint name="%s_knee" axis="0 1 0" range="%s %s"/>'
            % (name, _f(k_lo), _f(k_hi)),
            '            <geom name="%s_lower_geom" type="capsule" fromto="0 0 0 0 0 %s"'
            ' size="%s" mass="%s"/>' % (name, _f(-robot.LOWER_LEG_M),
                                        _f(LOWER_LEG_RADIUS_M), _f(robot.LOWER_LEG_MASS_KG)),
            '            <geom name="%s_foot" type="sphere" pos="0 0 %s" size="%s"'
            ' mass="0"/>' % (name, _f(-robot.LOWER_LEG_M), _f(robot.FOOT_RADIUS_M)),
            '          </body>',
            '        </body>',
            '      </body>',
        ]
    lines += ['    </body>', '  </worldbody>',
              '  <equality>',
              '    <weld name="%s" body1="base" active="false"/>' % SUSPEND_WELD,
              '  </equality>',
              '  <actuator>']
    for jn in JOINT_NAMES:
        lines.append('    <motor name="%s_motor" joint="%s" gear="1"/>' % (jn, jn))
    lines += [
        '  </actuator>',
        '  <sensor>',
        '    <gyro name="imu_gyro" site="imu"/>',
        '    <accelerometer name="imu_accel" site="imu"/>',
        '    <framequat name="imu_quat" objtype="site" objname="imu"/>',
        '  </sensor>',
        '</mujoco>',
    ]
    return "\n".join(lines) + "\n"


def standing_joints_rad():
    """12 joint angles of the default stance (robot.default_stance() through leg_ik)."""
    q = []
    for leg, (x, y, z) in enumerate(robot.default_stance()):
        q.extend(kinematics.leg_ik(leg, x, y, z))
    return q


def lying_joints_rad():
    """12 joint angles of the folded "lying" pose."""
    q = []
    for leg in range(robot.NUM_LEGS):
        q += [robot.LEG_SIDES[leg] * LYING_ABDUCTION_OUT_RAD, LYING_HIP_RAD, LYING_KNEE_RAD]
    return q


def _lowest_point_z(model, data):
    """Lowest z of any robot geom (spheres, capsules, boxes) at the current kinematics."""
    low = math.inf
    for g in range(model.ngeom):
        if model.geom_bodyid[g] == 0:
            continue
        kind = model.geom_type[g]
        pos = data.geom_xpos[g]
        rot = data.geom_xmat[g].reshape(3, 3)
        size = model.geom_size[g]
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            z = pos[2] - size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            z = pos[2] - abs(rot[2, 2]) * size[1] - size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            z = pos[2] - float(np.abs(rot[2, :]) @ size[:3])
        else:
            continue
        low = min(low, z)
    return low


class RobotPhysics:
    """The MuJoCo Pupper: model, data and the per-step interface used by the plant.

    ``q``/``dq`` are views of the 12 joint positions/velocities (physical convention of
    ``firmware_py.robot``); ``step(joint_torque_nm, friction_level_nm)`` applies the motor
    torques (actuator ctrl) and the dry-friction limits (joint frictionloss) and advances 1 ms.
    """

    def __init__(self, initial="lying", floor_tilt_rad=(0.0, 0.0), obstacles=()):
        self.model = mujoco.MjModel.from_xml_string(robot_mjcf(floor_tilt_rad, obstacles))
        _speed_flags(self.model)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.qadr = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]
                              for n in JOINT_NAMES])
        self.dadr = np.array([m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]
                              for n in JOINT_NAMES])
        # The generated model lays joints out contiguously after the free joint.
        if not (np.array_equal(self.qadr, np.arange(7, 19))
                and np.array_equal(self.dadr, np.arange(6, 18))):
            raise SimError("unexpected joint layout in the generated MJCF")
        self.q = self.data.qpos[7:19]
        self.dq = self.data.qvel[6:18]
        self._frictionloss = self.model.dof_frictionloss[6:18]
        self._ctrl = self.data.ctrl
        self.base_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
        self._suspend_eq = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, SUSPEND_WELD)
        self._s_gyro = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "imu_gyro")]
        self._s_acc = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "imu_accel")]
        self._s_quat = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "imu_quat")]
        if not (self._s_acc == self._s_gyro + 3 and self._s_quat == self._s_gyro + 6):
            raise SimError("unexpected IMU sensor layout in the generated MJCF")
        # A view of the 10 IMU values (MjData's buffers stay put; each .sensordata access
        # would build a new array object)
        self._imu_view = self.data.sensordata[self._s_gyro:self._s_gyro + 10]
        self.reset(initial)

    def reset(self, initial="lying"):
        """Put the robot in ``initial`` ("lying" or "standing": at rest, feet/body touching;
        "suspended": base welded in the air, legs settled from hanging straight down)."""
        if initial == "lying":
            q0 = lying_joints_rad()
        elif initial == "standing":
            q0 = standing_joints_rad()
        elif initial == "suspended":
            q0 = [0.0] * robot.NUM_JOINTS
        else:
            raise SimError("initial: expected one of %s, got %r" % (INITIAL_POSES, initial))
        mujoco.mj_resetData(self.model, self.data)
        d = self.data
        d.qpos[0:3] = (0.0, 0.0, 0.5)
        d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
        d.qpos[7:19] = q0
        mujoco.mj_kinematics(self.model, d)
        low = _lowest_point_z(self.model, d)
        d.qpos[2] = 0.5 - low
        suspended = initial == "suspended"
        d.eq_active[self._suspend_eq] = 1 if suspended else 0
        if suspended:   # the weld holds the base at its reference (MJCF) pose
            d.qpos[0:3] = self.model.body_pos[self.base_body]
        d.qvel[:] = 0.0
        d.ctrl[:] = 0.0
        self._frictionloss[:] = m2006.breakaway_torque_nm(0.0)
        mujoco.mj_forward(self.model, d)
        if initial in ("lying", "suspended"):
            # Unpowered, the folded robot settles onto its chassis (the lifted one's legs
            # swing to rest) within ~0.3 s: do that before time zero so it starts at rest.
            zero = np.zeros(robot.NUM_JOINTS)
            level = m2006.breakaway_torque_nm(zero)
            for _ in range(LYING_SETTLE_STEPS):
                self.step(zero, level)
            d.time = 0.0
            d.qvel[:] = 0.0
            mujoco.mj_forward(self.model, d)
        self.initial = initial
        return list(d.qpos[7:19])

    def step(self, joint_torque_nm, friction_level_nm):
        """Apply joint torques (Nm) and dry-friction limits (Nm), advance one timestep."""
        self._ctrl[:] = joint_torque_nm
        self._frictionloss[:] = friction_level_nm
        mujoco.mj_step(self.model, self.data)

    @property
    def time_s(self):
        return float(self.data.time)

    def total_mass_kg(self):
        return float(self.model.body_mass.sum())

    def base_pos(self):
        return self.data.qpos[0:3].copy()

    def base_quat(self):
        """Base orientation quaternion (w, x, y, z), world frame."""
        return self.data.qpos[3:7].copy()

    def base_lin_vel(self):
        """Base linear velocity (m/s), world frame."""
        return self.data.qvel[0:3].copy()

    def base_ang_vel(self):
        """Base angular velocity (rad/s), body frame."""
        return self.data.qvel[3:6].copy()

    def imu_sample(self, out):
        """Gyro (body, rad/s), specific force (body, m/s^2), quat: out[0:3], [3:6], [6:10].

        MuJoCo's sensors are evaluated at the start of the last step (the state the step
        started from), i.e. sampled at the beginning of each millisecond.
        """
        s = self.data.sensordata
        g, a, qa = self._s_gyro, self._s_acc, self._s_quat
        out[0:3] = s[g:g + 3]
        out[3:6] = s[a:a + 3]
        out[6:10] = s[qa:qa + 4]

    def imu_sample_list(self):
        """[gyro x3, specific force x3, quat w,x,y,z] as floats (see ``imu_sample``)."""
        return self._imu_view.tolist()

    def joint_friction_nm(self):
        """Dry-friction torque (Nm) on each joint in the last step (from the constraint forces)."""
        d = self.data
        out = [0.0] * robot.NUM_JOINTS
        n = d.nefc
        if n:
            fric = mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF
            for typ, dof, f in zip(d.efc_type[:n].tolist(), d.efc_id[:n].tolist(),
                                   d.efc_force[:n].tolist()):
                if typ == fric and dof >= 6:
                    out[dof - 6] += f
        return out


def dyno_mjcf(load_inertia_kg_m2=1.0e-4, load_kv_nm_s_per_rad=20.0):
    """MJCF text of the dyno: one actuator shaft and a load (velocity servo + torque source)."""
    if not load_inertia_kg_m2 > 0.0:
        raise SimError("load_inertia_kg_m2 must be > 0, got %r" % (load_inertia_kg_m2,))
    if not load_kv_nm_s_per_rad > 0.0:
        raise SimError("load_kv_nm_s_per_rad must be > 0, got %r" % (load_kv_nm_s_per_rad,))
    # A thin disc whose inertia about its axis (z, turned onto x) is load_inertia: I = m r^2/2.
    radius = 0.03
    mass = 2.0 * load_inertia_kg_m2 / (radius * radius)
    return "\n".join([
        '<mujoco model="pupper_dyno">',
        '  <compiler angle="radian" autolimits="true"/>',
        '  <option timestep="%s" integrator="implicitfast" gravity="0 0 %s"/>'
        % (_f(TIMESTEP_S), _f(-GRAVITY_M_S2)),
        '  <worldbody>',
        '    <body name="shaft" pos="0 0 0.1">',
        '      <joint name="shaft" type="hinge" axis="1 0 0" armature="%s" damping="%s"'
        ' frictionloss="%s" solreffriction="%s" solimpfriction="%s"/>'
        % (_f(ARMATURE_KG_M2), _f(JOINT_DAMPING_NM_S_PER_RAD),
           _f(m2006.breakaway_torque_nm(0.0)), FRICTION_SOLREF, FRICTION_SOLIMP),
        '      <geom name="load_disc" type="cylinder" size="%s 0.002"'
        ' quat="0.7071068 0 0.7071068 0" mass="%s" contype="0" conaffinity="0"/>'
        % (_f(radius), _f(mass)),
        '    </body>',
        '  </worldbody>',
        '  <actuator>',
        '    <motor name="motor" joint="shaft" gear="1"/>',
        '    <velocity name="load_speed" joint="shaft" kv="%s"/>' % _f(load_kv_nm_s_per_rad),
        '    <motor name="load_torque" joint="shaft" gear="1"/>',
        '  </actuator>',
        '</mujoco>',
    ]) + "\n"


class DynoPhysics:
    """One actuator shaft on the test rig against a programmable load.

    Load modes: ``set_load_speed(rad_s)`` (a stiff velocity servo holds the shaft speed; the
    torque it needs is measured), ``set_load_torque(nm)`` (a constant torque on the shaft),
    ``set_load_free()``. ``measured_torque_nm()`` is what the rig's torque sensor reads: the
    torque the actuator delivers to the load (positive in the actuator's direction), i.e. minus
    the load's torque on the shaft.
    """

    def __init__(self, load_inertia_kg_m2=1.0e-4, load_kv_nm_s_per_rad=20.0):
        self.model = mujoco.MjModel.from_xml_string(
            dyno_mjcf(load_inertia_kg_m2, load_kv_nm_s_per_rad))
        self.data = mujoco.MjData(self.model)
        self.kv = float(load_kv_nm_s_per_rad)
        self._frictionloss = self.model.dof_frictionloss
        self.load_mode = "free"
        self.set_load_free()

    def _speed_servo(self, on):
        kv = self.kv if on else 0.0
        self.model.actuator_gainprm[1, 0] = kv
        self.model.actuator_biasprm[1, 2] = -kv

    def set_load_speed(self, speed_rad_s):
        """Hold the shaft at ``speed_rad_s`` (velocity servo with gain kv)."""
        v = float(speed_rad_s)
        if not math.isfinite(v):
            raise SimError("load speed_rad_s must be finite, got %r" % (speed_rad_s,))
        self._speed_servo(True)
        self.data.ctrl[1] = v
        self.data.ctrl[2] = 0.0
        self.load_mode = "speed"

    def set_load_torque(self, torque_nm):
        """Apply a constant torque ``torque_nm`` to the shaft (positive: actuator direction)."""
        t = float(torque_nm)
        if not math.isfinite(t):
            raise SimError("load torque_nm must be finite, got %r" % (torque_nm,))
        self._speed_servo(False)
        self.data.ctrl[1] = 0.0
        self.data.ctrl[2] = t
        self.load_mode = "torque"

    def set_load_free(self):
        """No load: the shaft runs free (only its own inertia, friction and the disc)."""
        self._speed_servo(False)
        self.data.ctrl[1] = 0.0
        self.data.ctrl[2] = 0.0
        self.load_mode = "free"

    def step(self, motor_torque_nm, friction_level_nm):
        self.data.ctrl[0] = motor_torque_nm
        self._frictionloss[0] = friction_level_nm
        mujoco.mj_step(self.model, self.data)

    @property
    def angle_rad(self):
        return float(self.data.qpos[0])

    @property
    def speed_rad_s(self):
        return float(self.data.qvel[0])

    def joint_friction_nm(self):
        """Dry-friction torque (Nm) on the shaft in the last step (constraint force)."""
        d = self.data
        total = 0.0
        for r in range(d.nefc):
            if d.efc_type[r] == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF:
                total += float(d.efc_force[r])
        return total

    def load_torque_nm(self):
        """Torque the load applied to the shaft in the last step (Nm)."""
        return float(self.data.actuator_force[1] + self.data.actuator_force[2])

    def measured_torque_nm(self):
        """Torque sensor reading (Nm): what the actuator delivers to the load."""
        return -self.load_torque_nm()


class SimImu:
    """The firmware's IMU interface from the simulated body state, optional noise and bias.

    ``update(gyro, accel, quat)`` is called by the plant once per millisecond with the true
    values; ``read(out)`` fills out[0:3] gyro (rad/s, body frame) and out[3:6] specific force
    (m/s^2, body frame; (0, 0, +9.81) level at rest) and returns True once per new sample.
    With ``noise=True``, white noise (``gyro_noise_rad_s``, ``accel_noise_m_s2`` standard
    deviations per sample) and constant biases drawn once (``gyro_bias_std_rad_s``,
    ``accel_bias_std_m_s2``) come from a numpy generator seeded with ``seed``.
    ``orientation_wxyz`` is the true orientation of the IMU (not part of the firmware interface).
    """

    def __init__(self, seed=0, noise=False, gyro_noise_rad_s=0.002, accel_noise_m_s2=0.02,
                 gyro_bias_std_rad_s=0.005, accel_bias_std_m_s2=0.05):
        self.noise = bool(noise)
        self.sample = [0.0, 0.0, 0.0, 0.0, 0.0, GRAVITY_M_S2]
        self.orientation_wxyz = (1.0, 0.0, 0.0, 0.0)
        self.samples = 0
        self.reads = 0
        self._new = False
        self._rng = np.random.default_rng(seed)
        self._std = np.array([gyro_noise_rad_s] * 3 + [accel_noise_m_s2] * 3, dtype=float)
        if self.noise:
            self.bias = np.concatenate([
                self._rng.normal(0.0, gyro_bias_std_rad_s, 3),
                self._rng.normal(0.0, accel_bias_std_m_s2, 3)])
        else:
            self.bias = np.zeros(6)
        self.failed = False

    def update(self, gyro, accel, quat=None):
        """New true sample (body-frame gyro rad/s, specific force m/s^2, quat w,x,y,z)."""
        if self.failed:
            return
        if self.noise:
            v = (np.concatenate([gyro, accel]) + self.bias
                 + self._rng.standard_normal(6) * self._std)
            self.sample = v.tolist()
        else:
            self.sample = [float(gyro[0]), float(gyro[1]), float(gyro[2]),
                           float(accel[0]), float(accel[1]), float(accel[2])]
        if quat is not None:
            self.orientation_wxyz = (float(quat[0]), float(quat[1]), float(quat[2]),
                                     float(quat[3]))
        self.samples += 1
        self._new = True

    def update_list(self, v):
        """``update(v[0:3], v[3:6], v[6:10])`` for a list of 10 Python floats (the plant's
        per-millisecond path: no conversions)."""
        if self.failed:
            return
        if self.noise:
            self.update(v[0:3], v[3:6], v[6:10])
            return
        self.sample = v[0:6]
        self.orientation_wxyz = (v[6], v[7], v[8], v[9])
        self.samples += 1
        self._new = True

    def read(self, out):
        """Fill out[0:6] with the latest sample; True if it is new since the last read."""
        if not self._new:
            return False
        s = self.sample
        out[0] = s[0]
        out[1] = s[1]
        out[2] = s[2]
        out[3] = s[3]
        out[4] = s[4]
        out[5] = s[5]
        self._new = False
        self.reads += 1
        return True
