"""The MuJoCo Pupper built from firmware_py.robot: masses, geometry against the kinematics,
joint limits as hard stops, initial poses, and the simulated IMU."""
import math

import mujoco
import numpy as np
import pytest

from firmware_py import kinematics, robot
from sim_hil import m2006, physics
from sim_hil.errors import SimError
from sim_hil.plant import Plant


@pytest.fixture(scope="module")
def rp():
    return physics.RobotPhysics("standing")


def body_mass(model, name):
    return float(model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)])


def test_masses_match_the_robot_description(rp):
    m = rp.model
    assert body_mass(m, "base") == pytest.approx(robot.CHASSIS_MASS_KG)
    for leg in robot.LEG_NAMES:
        assert body_mass(m, leg + "_abduction_link") == pytest.approx(robot.ABDUCTION_LINK_MASS_KG)
        assert body_mass(m, leg + "_upper_leg") == pytest.approx(robot.UPPER_LEG_MASS_KG)
        assert body_mass(m, leg + "_lower_leg") == pytest.approx(robot.LOWER_LEG_MASS_KG)
    assert rp.total_mass_kg() == pytest.approx(robot.TOTAL_MASS_KG)
    assert robot.TOTAL_MASS_KG == pytest.approx(2.135)


def test_joints_axes_limits_armature_and_options(rp):
    m = rp.model
    assert m.opt.timestep == 0.001
    assert m.nu == 12 and m.njnt == 13
    for j, name in enumerate(physics.JOINT_NAMES):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        axis = (1, 0, 0) if j % 3 == 0 else (0, 1, 0)
        assert tuple(m.jnt_axis[jid]) == axis
        assert bool(m.jnt_limited[jid])
        assert tuple(m.jnt_range[jid]) == pytest.approx(robot.JOINT_LIMITS_RAD[j % 3])
        dof = m.jnt_dofadr[jid]
        assert m.dof_armature[dof] == pytest.approx(1e-6 * 36 ** 2)
        assert m.dof_damping[dof] == pytest.approx(0.0045)
        assert m.actuator_trnid[j, 0] == jid and m.actuator_gear[j, 0] == 1.0
    for leg in robot.LEG_NAMES:
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, leg + "_foot")
        assert m.geom_size[g, 0] == pytest.approx(robot.FOOT_RADIUS_M)
        assert m.geom_friction[g, 0] == pytest.approx(1.0)
    assert "<compiler angle=\"radian\" autolimits=\"true\"/>" in physics.robot_mjcf()


def test_foot_positions_agree_with_the_kinematics():
    p = physics.RobotPhysics("standing")
    m, d = p.model, p.data
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = [rng.uniform(lo, hi) for lo, hi in (robot.JOINT_LIMITS_RAD[j % 3] for j in range(12))]
        d.qpos[0:3] = (0.3, -0.2, 0.5)
        d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
        d.qpos[7:19] = q
        mujoco.mj_kinematics(m, d)
        for leg in range(4):
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, robot.LEG_NAMES[leg] + "_foot")
            got = d.geom_xpos[g] - np.array([0.3, -0.2, 0.5])
            want = kinematics.leg_fk(leg, *q[3 * leg:3 * leg + 3])
            assert got == pytest.approx(want, abs=1e-9)


def test_initial_poses():
    p = physics.RobotPhysics("standing")
    d, m = p.data, p.model
    assert list(p.q) == pytest.approx(physics.standing_joints_rad())
    # Feet at the default stance, 0.14 m under the body, touching the ground.
    assert d.qpos[2] == pytest.approx(robot.DEFAULT_BODY_HEIGHT_M + robot.FOOT_RADIUS_M)
    for leg, target in enumerate(robot.default_stance()):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, robot.LEG_NAMES[leg] + "_foot")
        assert d.geom_xpos[g] - d.qpos[0:3] == pytest.approx(target, abs=1e-9)
        assert d.geom_xpos[g][2] - robot.FOOT_RADIUS_M == pytest.approx(0.0, abs=1e-9)
    p = physics.RobotPhysics("lying")
    for _ in range(500):                               # motors off: it settles on the ground
        p.step(np.zeros(12), np.full(12, float(m2006.breakaway_torque_nm(0.0))))
    assert p.base_pos()[2] == pytest.approx(robot.CHASSIS_SIZE_M[2] / 2, abs=0.005)
    assert abs(p.base_lin_vel()).max() < 1e-3
    with pytest.raises(SimError, match="initial"):
        physics.RobotPhysics("sitting")


def test_joint_limits_are_hard_stops():
    p = physics.RobotPhysics("standing")
    p.model.opt.gravity[:] = 0.0                       # legs free in the air
    p.data.qpos[2] = 1.0
    tau = np.zeros(12)
    tau[2] = 1.5          # FR knee driven towards +2.88 (6 A homing-level torque)
    tau[3] = -1.5         # FL abduction towards -0.785
    for _ in range(1500):
        p.step(tau, np.full(12, 0.03))
    assert p.q[2] == pytest.approx(robot.KNEE_LIMITS_RAD[1], abs=0.02)
    assert p.q[3] == pytest.approx(robot.ABDUCTION_LIMITS_RAD[0], abs=0.02)
    assert abs(p.dq[2]) < 1e-3 and abs(p.dq[3]) < 1e-3


def quat_to_matrix(w, x, y, z):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_imu_reads_gravity_level_and_under_static_tilt():
    out = [0.0] * 6
    p = Plant(initial="lying")
    p.run(0.3)
    assert p.imu.read(out) and not p.imu.read(out)     # one new sample per millisecond
    assert out[3:6] == pytest.approx([0.0, 0.0, 9.81], abs=0.01)
    assert out[0:3] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
    p.close()
    roll, pitch = 0.2, -0.1
    p = Plant(initial="lying", floor_tilt_rad=(roll, pitch))
    p.run(0.6)
    p.step()
    assert p.imu.read(out)
    st = p.state()
    r = quat_to_matrix(*st.base_quat)
    # The chassis lies flat on the tilted floor: its z axis is the floor normal.
    normal = quat_to_matrix(*physics._quat_from_rpy(roll, pitch))[:, 2]
    assert r[:, 2] == pytest.approx(normal, abs=2e-3)
    expect = r.T @ np.array([0.0, 0.0, 9.81])
    assert out[3:6] == pytest.approx(expect, abs=0.02)
    assert expect[1] == pytest.approx(9.81 * math.sin(roll), abs=0.05)
    assert out[0:3] == pytest.approx([0.0, 0.0, 0.0], abs=2e-3)
    assert p.imu.orientation_wxyz == pytest.approx(st.base_quat, abs=1e-3)
    p.close()


def test_imu_noise_and_bias_are_seeded():
    def samples(seed):
        imu = physics.SimImu(seed=seed, noise=True, gyro_noise_rad_s=0.01, accel_noise_m_s2=0.1,
                             gyro_bias_std_rad_s=0.02, accel_bias_std_m_s2=0.2)
        out = [0.0] * 6
        rows = []
        for _ in range(4000):
            imu.update((0.0, 0.0, 0.0), (0.0, 0.0, 9.81))
            imu.read(out)
            rows.append(list(out))
        return np.array(rows), imu.bias
    a, bias = samples(5)
    b, _ = samples(5)
    c, _ = samples(6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.mean(axis=0) == pytest.approx(np.array([0, 0, 0, 0, 0, 9.81]) + bias, abs=0.01)
    assert a.std(axis=0) == pytest.approx([0.01] * 3 + [0.1] * 3, rel=0.1)
    assert np.abs(bias).max() > 0.0


@pytest.mark.parametrize("scene", ["flat", "obstacles"])
def test_speed_flags_leave_the_physics_bit_identical(scene):
    """Island discovery and the mid-phase are off for speed only: with them back on, the
    same torques give the same qpos/qvel/sensors bit for bit, through contacts, hard stops,
    falls and (scene obstacles) boxes under the feet."""
    from host_sdk.paper_benchmarks import scramble
    obstacles = scramble.scene_geoms() if scene == "obstacles" else ()
    if scene == "obstacles":
        # the robot starts over the first box's front edge, so feet land on and beside it
        first = obstacles[0]
        obstacles = [dict(o, pos=(o["pos"][0] - first["pos"][0] + first["size"][0] * 0.5,
                                  o["pos"][1], o["pos"][2])) for o in obstacles]
    assert physics.SPEED_DISABLE_FLAGS
    rng = np.random.default_rng(7)
    torques = rng.uniform(-2.0, 2.0, (1500, robot.NUM_JOINTS))
    level = m2006.breakaway_torque_nm(np.zeros(robot.NUM_JOINTS))
    traces = []
    for on in (True, False):
        rp = physics.RobotPhysics(initial="standing", obstacles=obstacles)
        assert bool(rp.model.opt.disableflags) is True
        if not on:
            physics._speed_flags(rp.model, False)
            assert rp.model.opt.disableflags == 0
        out = []
        for k in range(len(torques)):
            rp.step(torques[k] if k % 300 < 150 else np.zeros(robot.NUM_JOINTS), level)
            out.append(np.concatenate([rp.data.qpos, rp.data.qvel, rp.data.sensordata]))
        traces.append(np.array(out))
    contacts = traces[0]
    assert np.array_equal(traces[0], traces[1])
    assert float(np.ptp(contacts[:, 2])) > 0.02          # it moved: fell, bounced, pushed
