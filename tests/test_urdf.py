"""``pupper urdf``: the generated URDF read by yourdfpy and by MuJoCo matches the one robot
description (masses, joint limits) and firmware_py.kinematics (feet for random joint angles)."""
import math
import random

import numpy as np
import pytest

from firmware_py import kinematics, robot
from host_sdk import urdf
from host_sdk.cli import main as cli_main

LINK_MASSES = {"base": robot.CHASSIS_MASS_KG, "abduction_link": robot.ABDUCTION_LINK_MASS_KG,
               "upper_leg": robot.UPPER_LEG_MASS_KG, "lower_leg": robot.LOWER_LEG_MASS_KG,
               "foot": 0.0}


def random_joint_angles(rng):
    """12 angles uniform within the description's limits."""
    return [rng.uniform(*robot.JOINT_LIMITS_RAD[j % 3]) for j in range(robot.NUM_JOINTS)]


def feet_from_kinematics(q):
    return [kinematics.leg_fk(leg, *q[3 * leg:3 * leg + 3]) for leg in range(robot.NUM_LEGS)]


@pytest.fixture(scope="module")
def urdf_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("urdf") / "pupper.urdf"
    assert cli_main(["urdf", "-o", str(path)]) == 0
    return path


def test_cli_writes_the_generated_urdf(urdf_path, capsys):
    assert urdf_path.read_text() == urdf.urdf_xml()
    assert cli_main(["urdf"]) == 0
    assert capsys.readouterr().out == urdf.urdf_xml()


def test_yourdfpy_masses_limits_and_feet(urdf_path):
    yourdfpy = pytest.importorskip("yourdfpy")
    model = yourdfpy.URDF.load(str(urdf_path))
    masses = {}
    for name, link in model.link_map.items():
        masses[name] = link.inertial.mass if link.inertial is not None else 0.0
    assert sum(masses.values()) == pytest.approx(2.135, abs=1e-9)
    assert sum(masses.values()) == pytest.approx(robot.TOTAL_MASS_KG, abs=1e-12)
    for leg in robot.LEG_NAMES:
        for kind, mass in LINK_MASSES.items():
            name = "base" if kind == "base" else "%s_%s" % (leg, kind)
            assert masses[name] == pytest.approx(mass, abs=1e-12), name
    assert list(model.actuated_joint_names) == list(urdf.JOINT_NAMES)
    for i, name in enumerate(urdf.JOINT_NAMES):
        j = model.joint_map[name]
        assert (j.limit.lower, j.limit.upper) == pytest.approx(robot.JOINT_LIMITS_RAD[i % 3],
                                                               abs=1e-12)
        expected_axis = (1.0, 0.0, 0.0) if i % 3 == 0 else (0.0, 1.0, 0.0)
        assert tuple(j.axis) == pytest.approx(expected_axis, abs=1e-12)
    for foot in urdf.FOOT_LINKS:
        (shape,) = model.link_map[foot].collisions
        assert shape.geometry.sphere.radius == pytest.approx(robot.FOOT_RADIUS_M)
    rng = random.Random(16)
    for _ in range(50):
        q = random_joint_angles(rng)
        model.update_cfg(np.array(q))
        for leg, expected in enumerate(feet_from_kinematics(q)):
            t = model.get_transform(frame_to=urdf.FOOT_LINKS[leg], frame_from="base")
            assert np.abs(t[:3, 3] - np.array(expected)).max() < 1e-6, (leg, q)


def _mujoco_feet(model, data, q):
    import mujoco

    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    return [data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f)].copy()
            for f in urdf.FOOT_LINKS]


def test_mujoco_reads_the_urdf_with_the_mjcf_numbers(urdf_path):
    import mujoco

    from sim_hil import physics

    model = mujoco.MjModel.from_xml_path(str(urdf_path))
    mjcf = mujoco.MjModel.from_xml_string(physics.robot_mjcf())
    assert float(model.body_mass.sum()) == pytest.approx(2.135, abs=1e-9)
    assert float(model.body_mass.sum()) == pytest.approx(float(mjcf.body_mass.sum()), abs=1e-12)
    for b in range(1, mjcf.nbody):
        name = mjcf.body(b).name
        u = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        assert u >= 0, name
        assert model.body_mass[u] == pytest.approx(mjcf.body_mass[b], abs=1e-12), name
        assert np.allclose(model.body_ipos[u], mjcf.body_ipos[b], atol=1e-12), name
        assert np.allclose(np.sort(model.body_inertia[u]), np.sort(mjcf.body_inertia[b]),
                           rtol=1e-9, atol=0), name
    assert model.njnt == robot.NUM_JOINTS
    for i, name in enumerate(urdf.JOINT_NAMES):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert model.jnt_qposadr[jid] == i
        assert tuple(model.jnt_range[jid]) == pytest.approx(robot.JOINT_LIMITS_RAD[i % 3])
        assert model.dof_damping[model.jnt_dofadr[jid]] == pytest.approx(
            physics.JOINT_DAMPING_NM_S_PER_RAD)
    spheres = [g for g in range(model.ngeom)
               if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]
    assert sorted(model.body(model.geom_bodyid[g]).name for g in spheres) == sorted(
        urdf.FOOT_LINKS)
    assert all(model.geom_size[g][0] == pytest.approx(robot.FOOT_RADIUS_M) for g in spheres)
    data = mujoco.MjData(model)
    rng = random.Random(61)
    for _ in range(50):
        q = random_joint_angles(rng)
        for got, expected in zip(_mujoco_feet(model, data, q), feet_from_kinematics(q)):
            assert np.abs(got - np.array(expected)).max() < 1e-6, q


def test_link_transforms_chain_to_the_kinematics_feet():
    rng = random.Random(3)
    for _ in range(200):
        q = random_joint_angles(rng)
        tf = urdf.link_transforms(q)
        assert len(tf) == len(urdf.robot_description().joints) == 16
        for leg, expected in enumerate(feet_from_kinematics(q)):
            pos, quat = urdf.compose(tf, "base", urdf.FOOT_LINKS[leg])
            assert np.abs(pos - np.array(expected)).max() < 1e-9
            assert math.isclose(sum(c * c for c in quat), 1.0, rel_tol=1e-12)


def test_zero_pose_hangs_straight_down():
    """Golden values from the description alone: at q = 0 each foot is below its hip."""
    tf = urdf.link_transforms([0.0] * 12)
    for leg in range(robot.NUM_LEGS):
        ox, oy, oz = robot.LEG_ORIGINS_M[leg]
        pos, _ = urdf.compose(tf, "base", urdf.FOOT_LINKS[leg])
        expected = (ox, oy + robot.LEG_SIDES[leg] * robot.ABDUCTION_OFFSET_M,
                    oz - robot.UPPER_LEG_M - robot.LOWER_LEG_M)
        assert pos == pytest.approx(expected, abs=1e-12)
