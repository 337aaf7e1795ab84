"""The URDF of Pupper, generated from the emulator's MuJoCo model of the one robot description.

``robot_description()`` compiles the emulator's ``sim_hil.physics.robot_mjcf()`` (built
from ``firmware_py.robot``; found by name through ``host_sdk.extensions``) with MuJoCo and
reads the link tree back from the compiled model: body masses, centres of mass and inertia
tensors (MuJoCo derives them from the geoms), joint axes and limits, joint damping and dry
friction, and the geoms. So the URDF carries exactly
the numbers the emulator simulates, with no second derivation of the inertias. The foot
spheres become fixed child links ``<LEG>_foot`` (a frame at each foot centre, with the
sphere as collision), and the MuJoCo capsules become cylinders (collision) and cylinders with
sphere caps (visual): URDF has no capsule.

``urdf_xml()`` writes it; ``link_transforms(q)`` gives each link's transform relative to its
parent for 12 joint angles (the live view's and the log's per-link transforms). Joint names
are ``<LEG>_<joint>`` (``FR_abduction``, ...), link names as in the MJCF (``base``,
``FR_abduction_link``, ``FR_upper_leg``, ``FR_lower_leg``, ``FR_foot``).

The URDF carries a ``<mujoco><compiler .../></mujoco>`` element, so MuJoCo loads it as is
(``mujoco.MjModel.from_xml_path("pupper.urdf")``: fixed base, collision geoms only, foot
links kept); other URDF readers ignore it. Rotor armature (the M2006's reflected inertia)
has no URDF field and is left out.
"""
import functools
import math
from xml.sax.saxutils import quoteattr

import numpy as np

from firmware_py import robot
from host_sdk.locomotion import roll_pitch_yaw

ROBOT_NAME = "pupper"
JOINT_NAMES = tuple("%s_%s" % (robot.LEG_NAMES[i // 3], robot.JOINT_NAMES[i % 3])
                    for i in range(robot.NUM_JOINTS))
FOOT_LINKS = tuple("%s_foot" % n for n in robot.LEG_NAMES)
# Joint effort limit: the output torque of the motor constant at the current limit (before
# the gearbox friction of the paper's model takes its share).
EFFORT_LIMIT_NM = robot.GEAR_RATIO * robot.MOTOR_TORQUE_CONSTANT_NM_PER_A * robot.MAX_CURRENT_A
VELOCITY_LIMIT_RAD_S = robot.MAX_OUTPUT_SPEED_RAD_S
# Colours of the geometric visuals (r, g, b, a), by link kind.
COLORS = {"base": (0.25, 0.27, 0.32, 1.0), "abduction_link": (0.85, 0.45, 0.1, 1.0),
          "upper_leg": (0.2, 0.45, 0.85, 1.0), "lower_leg": (0.7, 0.7, 0.72, 1.0),
          "foot": (0.1, 0.1, 0.1, 1.0)}
# What MuJoCo's URDF reader needs to keep this model as written.
MUJOCO_COMPILER = ('<compiler angle="radian" autolimits="true" discardvisual="true"'
                   ' fusestatic="false" balanceinertia="false" inertiafromgeom="false"/>')


class Geometry:
    """A URDF shape: ``kind`` "box" (``size`` = full extents), "cylinder" (radius, length,
    along its z) or "sphere" (radius,), placed at ``xyz`` / ``rpy`` in its link."""

    __slots__ = ("kind", "size", "xyz", "rpy")

    def __init__(self, kind, size, xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)):
        self.kind = kind
        self.size = tuple(float(v) for v in size)
        self.xyz = tuple(float(v) for v in xyz)
        self.rpy = tuple(float(v) for v in rpy)


class Link:
    """A rigid link: ``mass_kg``, ``com_m`` (centre of mass in the link frame), ``inertia``
    (ixx, ixy, ixz, iyy, iyz, izz about the centre of mass, link axes, kg m^2), ``visuals``
    and ``collisions`` (lists of ``Geometry``) and a display colour ``rgba``."""

    __slots__ = ("name", "mass_kg", "com_m", "inertia", "visuals", "collisions", "rgba")

    def __init__(self, name, mass_kg=0.0, com_m=(0.0, 0.0, 0.0), inertia=(0.0,) * 6,
                 rgba=(0.5, 0.5, 0.5, 1.0)):
        self.name = name
        self.mass_kg = float(mass_kg)
        self.com_m = tuple(float(v) for v in com_m)
        self.inertia = tuple(float(v) for v in inertia)
        self.visuals = []
        self.collisions = []
        self.rgba = tuple(rgba)


class Joint:
    """A joint between ``parent`` and ``child``: ``kind`` "revolute" or "fixed"; the child
    frame sits at ``xyz`` / ``rpy`` in the parent frame (at zero angle) and turns about
    ``axis`` (child frame); ``lower``/``upper`` (rad), ``damping`` (Nm s/rad) and
    ``friction`` (Nm) for revolute joints; ``index`` is the actuator index (0..11) or None."""

    __slots__ = ("name", "kind", "parent", "child", "xyz", "rpy", "axis", "lower", "upper",
                 "damping", "friction", "index", "origin_quat")

    def __init__(self, name, kind, parent, child, xyz, quat_wxyz, axis=(1.0, 0.0, 0.0),
                 lower=0.0, upper=0.0, damping=0.0, friction=0.0, index=None):
        self.name = name
        self.kind = kind
        self.parent = parent
        self.child = child
        self.xyz = tuple(float(v) for v in xyz)
        self.origin_quat = tuple(float(v) for v in quat_wxyz)
        self.rpy = roll_pitch_yaw(self.origin_quat)
        self.axis = tuple(float(v) for v in axis)
        self.lower = float(lower)
        self.upper = float(upper)
        self.damping = float(damping)
        self.friction = float(friction)
        self.index = index


class RobotDescription:
    """Links and joints (parents before children) of the robot; ``root`` is the base link."""

    def __init__(self, links, joints):
        self.links = list(links)
        self.joints = list(joints)
        self.root = self.links[0].name
        self.link = {lk.name: lk for lk in self.links}
        self.joint = {j.name: j for j in self.joints}

    @property
    def total_mass_kg(self):
        return sum(lk.mass_kg for lk in self.links)


def rotation_matrix(quat_wxyz):
    """The 3x3 rotation (tuple of rows) of a (w, x, y, z) quaternion, normalised first; the
    identity for a zero or non-finite one."""
    w, x, y, z = (float(c) for c in quat_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0 or not math.isfinite(n):
        return ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    w, x, y, z = w / n, x / n, y / n, z / n
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def _inertia_tensor(principal, quat_wxyz):
    """(ixx, ixy, ixz, iyy, iyz, izz) of principal moments ``principal`` along axes rotated
    by ``quat_wxyz``: R diag(I) R^T."""
    rot = np.array(rotation_matrix(quat_wxyz))
    t = rot @ np.diag(principal) @ rot.T
    return (t[0, 0], t[0, 1], t[0, 2], t[1, 1], t[1, 2], t[2, 2])


def link_kind(name):
    """The ``COLORS`` key of a link name: base, abduction_link, upper_leg, lower_leg, foot."""
    for k in ("abduction_link", "upper_leg", "lower_leg", "foot"):
        if name.endswith(k):
            return k
    return "base"


@functools.lru_cache(maxsize=1)
def robot_description():
    """The ``RobotDescription`` read from the compiled MuJoCo model (see the module doc)."""
    import mujoco

    from host_sdk import extensions

    m = mujoco.MjModel.from_xml_string(extensions.load("robot_mjcf")())
    gt = mujoco.mjtGeom
    links, joints = [], []
    link_of_body = {}
    for b in range(1, m.nbody):
        name = m.body(b).name
        link = Link(name, m.body_mass[b], m.body_ipos[b],
                    _inertia_tensor(m.body_inertia[b], m.body_iquat[b]), COLORS[link_kind(name)])
        links.append(link)
        link_of_body[b] = link
        parent = int(m.body_parentid[b])
        if parent == 0:
            continue        # the base: the URDF's root link (floating in the world)
        if m.body_jntnum[b] != 1:
            raise ValueError("body %r: expected one joint, found %d" % (name, m.body_jntnum[b]))
        jid = int(m.body_jntadr[b])
        if m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE or np.any(m.jnt_pos[jid] != 0.0):
            raise ValueError("joint %r: expected a hinge at its body's origin" % m.joint(jid).name)
        jname = m.joint(jid).name
        dof = int(m.jnt_dofadr[jid])
        lo, hi = m.jnt_range[jid]
        joints.append(Joint(jname, "revolute", m.body(parent).name, name, m.body_pos[b],
                            m.body_quat[b], m.jnt_axis[jid], lo, hi, m.dof_damping[dof],
                            m.dof_frictionloss[dof], JOINT_NAMES.index(jname)))
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        if b == 0:
            continue        # the floor and obstacles are not part of the robot
        link = link_of_body[b]
        kind, size = int(m.geom_type[g]), m.geom_size[g]
        pos, quat = m.geom_pos[g], m.geom_quat[g]
        gname = m.geom(g).name
        if kind == gt.mjGEOM_SPHERE and gname in FOOT_LINKS:
            foot = Link(gname, rgba=COLORS["foot"])
            shape = Geometry("sphere", (size[0],))
            foot.visuals.append(shape)
            foot.collisions.append(shape)
            links.append(foot)
            joints.append(Joint(gname + "_joint", "fixed", link.name, gname, pos, quat))
        elif kind == gt.mjGEOM_BOX:
            shape = Geometry("box", 2.0 * size, pos, roll_pitch_yaw(quat))
            link.visuals.append(shape)
            link.collisions.append(shape)
        elif kind == gt.mjGEOM_CAPSULE:
            rpy = roll_pitch_yaw(quat)
            radius, half = size[0], size[1]
            link.collisions.append(Geometry("cylinder", (radius, 2.0 * half), pos, rpy))
            link.visuals.append(Geometry("cylinder", (radius, 2.0 * half), pos, rpy))
            axis = np.array(rotation_matrix(quat))[:, 2]    # the capsule's axis (geom z)
            for end in (-1.0, 1.0):
                link.visuals.append(Geometry("sphere", (radius,), pos + end * half * axis))
        else:
            raise ValueError("geom %r: no URDF shape for MuJoCo geom type %d" % (gname, kind))
    return RobotDescription(links, joints)


def _v(values):
    """Floats as the shortest text that reads back exactly; |v| < 1e-15 (rounding noise of
    the rotations) written as 0."""
    return " ".join(repr(float(v) + 0.0 if abs(float(v)) >= 1e-15 else 0.0) for v in values)


def _geometry_xml(g):
    if g.kind == "box":
        return '<box size="%s"/>' % _v(g.size)
    if g.kind == "cylinder":
        return '<cylinder radius="%s" length="%s"/>' % (_v(g.size[:1]), _v(g.size[1:]))
    return '<sphere radius="%s"/>' % _v(g.size)


def urdf_xml(description=None):
    """The URDF text of ``description`` (default: ``robot_description()``)."""
    d = robot_description() if description is None else description
    out = ['<?xml version="1.0"?>',
           '<!-- Generated by `pupper urdf` from firmware_py/robot.py (via the emulator\'s'
           ' MuJoCo model); do not edit. -->',
           '<robot name=%s>' % quoteattr(ROBOT_NAME),
           '  <mujoco>%s</mujoco>' % MUJOCO_COMPILER]
    for link in d.links:
        out.append('  <material name=%s><color rgba="%s"/></material>'
                   % (quoteattr(link.name + "_color"), _v(link.rgba)))
    for link in d.links:
        out.append('  <link name=%s>' % quoteattr(link.name))
        if link.mass_kg > 0.0:
            i = link.inertia
            out += ['    <inertial>',
                    '      <origin xyz="%s" rpy="0 0 0"/>' % _v(link.com_m),
                    '      <mass value="%s"/>' % _v([link.mass_kg]),
                    '      <inertia ixx="%s" ixy="%s" ixz="%s" iyy="%s" iyz="%s" izz="%s"/>'
                    % tuple(_v([x]) for x in i),
                    '    </inertial>']
        for tag, shapes in (("visual", link.visuals), ("collision", link.collisions)):
            for g in shapes:
                out += ['    <%s>' % tag,
                        '      <origin xyz="%s" rpy="%s"/>' % (_v(g.xyz), _v(g.rpy)),
                        '      <geometry>%s</geometry>' % _geometry_xml(g)]
                if tag == "visual":
                    out.append('      <material name=%s/>' % quoteattr(link.name + "_color"))
                out.append('    </%s>' % tag)
        out.append('  </link>')
    for j in d.joints:
        out += ['  <joint name=%s type="%s">' % (quoteattr(j.name), j.kind),
                '    <parent link=%s/>' % quoteattr(j.parent),
                '    <child link=%s/>' % quoteattr(j.child),
                '    <origin xyz="%s" rpy="%s"/>' % (_v(j.xyz), _v(j.rpy))]
        if j.kind == "revolute":
            out += ['    <axis xyz="%s"/>' % _v(j.axis),
                    '    <limit lower="%s" upper="%s" effort="%s" velocity="%s"/>'
                    % (_v([j.lower]), _v([j.upper]), _v([EFFORT_LIMIT_NM]),
                       _v([VELOCITY_LIMIT_RAD_S])),
                    '    <dynamics damping="%s" friction="%s"/>'
                    % (_v([j.damping]), _v([j.friction]))]
        out.append('  </joint>')
    out.append('</robot>')
    return "\n".join(out) + "\n"


def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def link_transforms(q, description=None):
    """Per joint of the description, ``(parent, child, translation, quat_wxyz)``: the child
    link's pose in its parent's frame for the 12 joint angles ``q`` (rad, actuator order)."""
    d = robot_description() if description is None else description
    out = []
    for j in d.joints:
        rot = j.origin_quat
        if j.index is not None:
            half = 0.5 * float(q[j.index])
            s = math.sin(half)
            ax, ay, az = j.axis
            rot = _quat_mul(rot, (math.cos(half), ax * s, ay * s, az * s))
        out.append((j.parent, j.child, j.xyz, rot))
    return out


def compose(transforms, root, frame):
    """Pose ``(translation, quat_wxyz)`` of ``frame`` in ``root`` by chaining the
    ``(parent, child, translation, quat_wxyz)`` transforms of ``link_transforms``."""
    by_child = {t[1]: t for t in transforms}
    chain = []
    f = frame
    while f != root:
        if f not in by_child:
            raise ValueError("frame %r is not below %r" % (frame, root))
        chain.append(by_child[f])
        f = by_child[f][0]
    pos = np.zeros(3)
    rot = (1.0, 0.0, 0.0, 0.0)
    for _parent, _child, xyz, quat in reversed(chain):
        pos = pos + np.array(rotation_matrix(rot)) @ np.asarray(xyz, dtype=float)
        rot = _quat_mul(rot, quat)
    return pos, rot
