"""Foxglove messages of the robot's state: one implementation for the live view and the log.

``RobotScene.messages(telemetry, log_time_ns, commanded, ground_truth)`` turns one
TELEMETRY frame (a ``host_sdk.Telemetry``, or anything with its field names: a locomotion
``Sample``, a wire TELEMETRY message) into ``(topic, message)`` pairs, JSON-encodable dicts
in Foxglove's well-known schemas where one fits (the 3D panel draws them) and in ``pupper.*``
schemas otherwise (the Plot and Raw Messages panels show them). ``host_sdk.view.LiveView``
publishes them over Foxglove's WebSocket protocol; ``host_sdk.log.Recorder`` writes them to
the MCAP log. Nothing here imports foxglove-sdk (JSON needs no generated code).

Topics (``TOPICS``: topic -> schema name; ``SCHEMAS``: schema name -> JSON Schema):

- ``/tf`` (foxglove.FrameTransforms): ``world`` -> ``base`` and every URDF joint's transform
  (``base`` -> ``FR_abduction_link`` -> ``FR_upper_leg`` -> ``FR_lower_leg`` -> ``FR_foot``,
  ...), so a URDF layer on ``/robot_description`` moves with the robot. ``world`` -> ``base``
  is the ground truth when given (the emulator), else the IMU attitude with the base at the
  height where the lowest foot sphere touches z = 0 (x = y = 0: telemetry has no position).
- ``/joint_states`` (foxglove.JointStates): position, velocity, effort (commanded torque).
- ``/pupper/joints`` (pupper.Joints): q, dq, current, tau as 12-vectors, with joint names.
- ``/pupper/imu`` (pupper.Imu): quaternion, roll/pitch/yaw, gyro, specific force.
- ``/pupper/body_velocity`` (pupper.BodyVelocity): commanded vx, vy, yaw rate (when known);
  measured from the legs (stance feet, see ``measured_body_velocity``) and the gyro; the
  emulator's ground truth when given.
- ``/pupper/status`` (pupper.Status): mode, status word, fault names, armed, e-stop.
- ``/pupper/foot_targets`` (foxglove.SceneUpdate): spheres at the commanded foot positions in
  the ``base`` frame (when known: CARTESIAN_IMPEDANCE ``r_ref``, or JOINT_PD ``q_ref``
  through the forward kinematics).
- ``/ground_truth/pose`` (foxglove.PoseInFrame): the emulator's body pose in ``world``.
- ``/robot_description`` (std_msgs/String, ``data`` = the URDF): what Foxglove's URDF layer
  reads from a topic (source "Topic"), live and in a recorded log.
"""
import math
import time

from firmware_py import kinematics, robot
from host_sdk import urdf as urdf_mod
from host_sdk.telemetry import fault_names
from host_sdk.locomotion import roll_pitch_yaw
from protocol import schema

WORLD_FRAME = "world"
BASE_FRAME = "base"
TF_TOPIC = "/tf"
JOINT_STATES_TOPIC = "/joint_states"
JOINTS_TOPIC = "/pupper/joints"
IMU_TOPIC = "/pupper/imu"
BODY_VELOCITY_TOPIC = "/pupper/body_velocity"
STATUS_TOPIC = "/pupper/status"
FOOT_TARGETS_TOPIC = "/pupper/foot_targets"
GROUND_TRUTH_TOPIC = "/ground_truth/pose"
ROBOT_DESCRIPTION_TOPIC = "/robot_description"
# A foot counts as in stance when its sphere is within this height of the lowest one (level
# frame of the IMU attitude): the feet the measured body velocity is taken from.
STANCE_BAND_M = 0.01
FOOT_TARGET_COLOR = {"r": 0.1, "g": 0.85, "b": 0.3, "a": 0.9}

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def _obj(props, title=None, description=None):
    d = {"type": "object", "properties": props}
    if title:
        d["title"] = title
    if description:
        d["description"] = description
    return d


def _vec(n, doc):
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n, "description": doc}


_TIME = _obj({"sec": _INT, "nsec": _INT}, description="time since the epoch")
_XYZ = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj({"position": _XYZ, "orientation": _QUAT})
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_TRANSFORM = _obj({"timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
                   "translation": _XYZ, "rotation": _QUAT}, "foxglove.FrameTransform")
_VELOCITY = _obj({"vx": _NUM, "vy": _NUM, "yaw_rate": _NUM})
_ANY_LIST = {"type": "array", "items": {"type": "object"}}
_ENTITY = _obj({
    "timestamp": _TIME, "frame_id": _STR, "id": _STR,
    "lifetime": _obj({"sec": _INT, "nsec": _INT}), "frame_locked": _BOOL,
    "metadata": _ANY_LIST, "arrows": _ANY_LIST, "cubes": _ANY_LIST,
    "spheres": {"type": "array", "items": _obj({"pose": _POSE, "size": _XYZ,
                                                 "color": _COLOR})},
    "cylinders": _ANY_LIST, "lines": _ANY_LIST, "triangles": _ANY_LIST, "texts": _ANY_LIST,
    "models": _ANY_LIST}, "foxglove.SceneEntity")

SCHEMAS = {
    "foxglove.FrameTransforms": _obj(
        {"transforms": {"type": "array", "items": _TRANSFORM}}, "foxglove.FrameTransforms",
        "Transforms between frames (Foxglove schema, JSON encoding)"),
    "foxglove.JointStates": _obj(
        {"timestamp": _TIME, "joints": {"type": "array", "items": _obj(
            {"name": _STR, "position": _NUM, "velocity": _NUM, "effort": _NUM})}},
        "foxglove.JointStates", "Joint positions (rad), velocities (rad/s), efforts (Nm)"),
    "foxglove.SceneUpdate": _obj(
        {"deletions": _ANY_LIST, "entities": {"type": "array", "items": _ENTITY}},
        "foxglove.SceneUpdate", "3D primitives (Foxglove schema, JSON encoding)"),
    "foxglove.PoseInFrame": _obj(
        {"timestamp": _TIME, "frame_id": _STR, "pose": _POSE}, "foxglove.PoseInFrame",
        "A pose in a frame (Foxglove schema, JSON encoding)"),
    "std_msgs/String": _obj({"data": _STR}, "std_msgs/String",
                            "The URDF text (what Foxglove's URDF layer reads from a topic)"),
    "pupper.Joints": _obj({
        "timestamp": _TIME, "names": {"type": "array", "items": _STR},
        "position_rad": _vec(12, "joint position, rad"),
        "velocity_rad_s": _vec(12, "joint velocity, rad/s"),
        "current_a": _vec(12, "measured motor current, joint side, A"),
        "torque_nm": _vec(12, "commanded joint torque after safety, Nm")},
        "pupper.Joints", "Joint state of the 12 actuators (actuator order)"),
    "pupper.Imu": _obj({
        "timestamp": _TIME, "quat_wxyz": _vec(4, "attitude, body to world"),
        "roll_rad": _NUM, "pitch_rad": _NUM, "yaw_rad": _NUM,
        "gyro_rad_s": _vec(3, "angular rate, body frame"),
        "accel_m_s2": _vec(3, "specific force, body frame")},
        "pupper.Imu", "The firmware's attitude estimate and IMU sample"),
    "pupper.BodyVelocity": _obj({
        "timestamp": _TIME, "commanded": _VELOCITY, "measured": _VELOCITY,
        "ground_truth": _VELOCITY,
        "stance_legs": {"type": "array", "items": _INT,
                        "description": "legs the measured velocity comes from"}},
        "pupper.BodyVelocity",
        "Body velocity, body frame (m/s, rad/s): commanded, measured from the legs and the "
        "gyro, and the emulator's ground truth"),
    "pupper.Status": _obj({
        "timestamp": _TIME, "mode": _INT, "mode_name": _STR, "status": _INT,
        "faults": {"type": "array", "items": _STR}, "armed": _BOOL, "estop": _BOOL,
        "seq": _INT, "tick": _INT}, "pupper.Status", "Control mode and faults"),
}

TOPICS = {
    TF_TOPIC: "foxglove.FrameTransforms",
    JOINT_STATES_TOPIC: "foxglove.JointStates",
    JOINTS_TOPIC: "pupper.Joints",
    IMU_TOPIC: "pupper.Imu",
    BODY_VELOCITY_TOPIC: "pupper.BodyVelocity",
    STATUS_TOPIC: "pupper.Status",
    FOOT_TARGETS_TOPIC: "foxglove.SceneUpdate",
    GROUND_TRUTH_TOPIC: "foxglove.PoseInFrame",
    ROBOT_DESCRIPTION_TOPIC: "std_msgs/String",
}


def _all_finite(values):
    return all(math.isfinite(v) for v in values)


def _json_floats(values):
    """``values`` as a list with every non-finite float replaced by None (JSON null)."""
    return [v if math.isfinite(v) else None for v in values]


def timestamp(ns):
    """Foxglove time {sec, nsec} of ``ns`` nanoseconds since the epoch."""
    ns = int(ns)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _xyz(v):
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(wxyz):
    return {"x": float(wxyz[1]), "y": float(wxyz[2]), "z": float(wxyz[3]),
            "w": float(wxyz[0])}


def _matvec(m, v):
    return (m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2])


def _mode_name(telemetry):
    name = getattr(telemetry, "mode_name", None)
    if isinstance(name, str):
        return name
    mode = getattr(telemetry, "mode", None)
    if isinstance(mode, str):
        return mode
    m = int(mode)
    return schema.MODE_NAMES[m] if 0 <= m < len(schema.MODE_NAMES) else "MODE_%d" % m


def _mode_value(telemetry):
    mode = getattr(telemetry, "mode", None)
    if isinstance(mode, str):
        return schema.MODE_NAMES.index(mode) if mode in schema.MODE_NAMES else -1
    return int(mode)


def foot_targets_from_command(name, fields):
    """12 foot positions (body frame, m) a motion command asks for, or None: ``r_ref`` of a
    CARTESIAN_IMPEDANCE_COMMAND, ``q_ref`` of a JOINT_PD_COMMAND through the forward
    kinematics. ``name``/``fields`` as a command's ``to_wire()`` or the client's
    ``on_command`` callback give them."""
    if name == "CARTESIAN_IMPEDANCE_COMMAND" and "r_ref" in fields:
        return [float(v) for v in fields["r_ref"]]
    if name == "JOINT_PD_COMMAND" and "q_ref" in fields:
        q = [float(v) for v in fields["q_ref"]]
        out = []
        for leg in range(robot.NUM_LEGS):
            out.extend(kinematics.leg_fk(leg, q[3 * leg], q[3 * leg + 1], q[3 * leg + 2]))
        return out
    return None


def measured_body_velocity(q, dq, gyro, quat):
    """Body velocity (vx, vy in the body frame, m/s; yaw rate about world z, rad/s) from the
    legs and the gyro, and the stance legs it used.

    A stance foot is still on the ground, so v_body = -(J(q) dq + omega x p_foot); averaged
    over the feet within ``STANCE_BAND_M`` of the lowest one (heights in the IMU's level
    frame). Foot slip and a wrong stance guess show up as error: an estimate, not a
    measurement of position."""
    rot = urdf_mod.rotation_matrix(quat)
    out = [0.0] * 12
    feet = []
    for leg in range(robot.NUM_LEGS):
        b = 3 * leg
        kinematics.leg_fk_jac(leg, q[b], q[b + 1], q[b + 2], out)
        p = (out[0], out[1], out[2])
        d0, d1, d2 = dq[b], dq[b + 1], dq[b + 2]
        v = (out[3] * d0 + out[4] * d1 + out[5] * d2,
             out[6] * d0 + out[7] * d1 + out[8] * d2,
             out[9] * d0 + out[10] * d1 + out[11] * d2)
        feet.append((_matvec(rot, p)[2], p, v))
    low = min(f[0] for f in feet)
    stance = [leg for leg, f in enumerate(feet) if f[0] <= low + STANCE_BAND_M]
    wx, wy, wz = (float(g) for g in gyro)
    vx = vy = 0.0
    for leg in stance:
        _, p, v = feet[leg]
        vx -= v[0] + (wy * p[2] - wz * p[1])
        vy -= v[1] + (wz * p[0] - wx * p[2])
    vx /= len(stance)
    vy /= len(stance)
    yaw_rate = _matvec(rot, (wx, wy, wz))[2]
    return {"vx": vx, "vy": vy, "yaw_rate": yaw_rate}, stance


def estimated_base_pose(q, quat):
    """World pose of the base without a position sensor: the IMU attitude, x = y = 0, and
    the height at which the lowest foot sphere touches the ground plane z = 0."""
    rot = urdf_mod.rotation_matrix(quat)
    low = math.inf
    for leg in range(robot.NUM_LEGS):
        p = kinematics.leg_fk(leg, q[3 * leg], q[3 * leg + 1], q[3 * leg + 2])
        low = min(low, _matvec(rot, p)[2])
    return (0.0, 0.0, robot.FOOT_RADIUS_M - low), tuple(float(c) for c in quat)


class RobotScene:
    """Builds the Foxglove messages of the robot's state (see the module doc).

    ``description``: the ``host_sdk.urdf.RobotDescription`` whose link transforms go on
    ``/tf`` (default: the generated one)."""

    def __init__(self, description=None):
        self.description = urdf_mod.robot_description() if description is None else description
        self.joint_names = list(urdf_mod.JOINT_NAMES)

    def robot_description_message(self, urdf_xml):
        return {"data": urdf_xml}

    def frame_transforms(self, q, stamp, base_pos, base_quat):
        tf = [{"timestamp": stamp, "parent_frame_id": WORLD_FRAME,
               "child_frame_id": BASE_FRAME, "translation": _xyz(base_pos),
               "rotation": _quat(base_quat)}]
        for parent, child, xyz, rot in urdf_mod.link_transforms(q, self.description):
            tf.append({"timestamp": stamp, "parent_frame_id": parent, "child_frame_id": child,
                       "translation": _xyz(xyz), "rotation": _quat(rot)})
        return {"transforms": tf}

    def foot_targets(self, targets, stamp):
        spheres = []
        d = 2.0 * robot.FOOT_RADIUS_M
        for leg in range(robot.NUM_LEGS):
            spheres.append({"pose": {"position": _xyz(targets[3 * leg:3 * leg + 3]),
                                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                            "size": {"x": d, "y": d, "z": d}, "color": FOOT_TARGET_COLOR})
        entity = {"timestamp": stamp, "frame_id": BASE_FRAME, "id": "foot_targets",
                  "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": True, "metadata": [],
                  "arrows": [], "cubes": [], "spheres": spheres, "cylinders": [], "lines": [],
                  "triangles": [], "texts": [], "models": []}
        return {"deletions": [], "entities": [entity]}

    def messages(self, telemetry, log_time_ns=None, commanded=None, ground_truth=None):
        """``[(topic, message dict), ...]`` for one telemetry frame.

        ``log_time_ns``: the messages' time (default: the frame's ``rx_wall_ns`` if it has
        one, else now). ``commanded``: None or a dict with any of ``vx``, ``vy``,
        ``yaw_rate`` (m/s, rad/s, body frame) and ``foot_targets`` (12 floats, body frame).
        ``ground_truth``: None or a dict with ``base_pos`` (3, m, world), ``base_quat``
        (w, x, y, z) and optionally ``base_lin_vel`` (3, m/s, world)."""
        if log_time_ns is None:
            log_time_ns = getattr(telemetry, "rx_wall_ns", None) or time.time_ns()
        stamp = timestamp(log_time_ns)
        q = [float(v) for v in telemetry.q]
        dq = [float(v) for v in telemetry.dq]
        current = [float(v) for v in telemetry.current]
        tau = [float(v) for v in telemetry.tau]
        quat = [float(v) for v in telemetry.quat]
        gyro = [float(v) for v in telemetry.gyro]
        accel = [float(v) for v in telemetry.accel]
        # A NaN or inf field (the client flags it in Telemetry.nonfinite) goes out as null,
        # and nothing is derived from it: JSON has no NaN, and Foxglove rejects the token.
        pose_ok = _all_finite(q) and _all_finite(quat)
        motion_ok = pose_ok and _all_finite(dq) and _all_finite(gyro)
        if ground_truth is not None:
            base_pos = [float(v) for v in ground_truth["base_pos"]]
            base_quat = [float(v) for v in ground_truth["base_quat"]]
        elif pose_ok:
            base_pos, base_quat = estimated_base_pose(q, quat)
        names = self.joint_names
        out = []
        if pose_ok:
            out.append((TF_TOPIC, self.frame_transforms(q, stamp, base_pos, base_quat)))
        jq, jdq, jtau = _json_floats(q), _json_floats(dq), _json_floats(tau)
        out += [
            (JOINT_STATES_TOPIC, {"timestamp": stamp, "joints": [
                {"name": names[i], "position": jq[i], "velocity": jdq[i], "effort": jtau[i]}
                for i in range(robot.NUM_JOINTS)]}),
            (JOINTS_TOPIC, {"timestamp": stamp, "names": names, "position_rad": jq,
                            "velocity_rad_s": jdq, "current_a": _json_floats(current),
                            "torque_nm": jtau}),
        ]
        roll, pitch, yaw = _json_floats(roll_pitch_yaw(quat)) if _all_finite(quat) else \
            (None, None, None)
        out.append((IMU_TOPIC, {"timestamp": stamp, "quat_wxyz": _json_floats(quat),
                                "roll_rad": roll, "pitch_rad": pitch, "yaw_rad": yaw,
                                "gyro_rad_s": _json_floats(gyro),
                                "accel_m_s2": _json_floats(accel)}))
        out.append((BODY_VELOCITY_TOPIC, _body_velocity(stamp, q, dq, gyro, quat, motion_ok,
                                                        commanded, ground_truth)))
        out.append((STATUS_TOPIC, _status(telemetry, stamp)))
        targets = None if commanded is None else commanded.get("foot_targets")
        if targets is not None and _all_finite(float(v) for v in targets):
            if len(targets) != 3 * robot.NUM_LEGS:
                raise ValueError("commanded foot_targets: expected 12 values, got %d"
                                 % len(targets))
            out.append((FOOT_TARGETS_TOPIC, self.foot_targets([float(v) for v in targets],
                                                              stamp)))
        if ground_truth is not None:
            out.append((GROUND_TRUTH_TOPIC, {"timestamp": stamp, "frame_id": WORLD_FRAME,
                                             "pose": {"position": _xyz(base_pos),
                                                      "orientation": _quat(base_quat)}}))
        return out


def _body_velocity(stamp, q, dq, gyro, quat, motion_ok, commanded, ground_truth):
    """The BODY_VELOCITY message: measured (when the motion fields are finite), commanded
    and ground-truth body velocities, each present only when known."""
    velocity = {"timestamp": stamp}
    if motion_ok:
        measured, stance = measured_body_velocity(q, dq, gyro, quat)
        velocity.update(measured=measured, stance_legs=stance)
    if commanded is not None:
        cmd = {k: float(commanded[k]) for k in ("vx", "vy", "yaw_rate")
               if commanded.get(k) is not None and math.isfinite(float(commanded[k]))}
        if cmd:
            velocity["commanded"] = cmd
    if ground_truth is not None and ground_truth.get("base_lin_vel") is not None:
        rot = urdf_mod.rotation_matrix([float(v) for v in ground_truth["base_quat"]])
        v = [float(c) for c in ground_truth["base_lin_vel"]]
        body = (rot[0][0] * v[0] + rot[1][0] * v[1] + rot[2][0] * v[2],
                rot[0][1] * v[0] + rot[1][1] * v[1] + rot[2][1] * v[2])
        gt = {"vx": body[0], "vy": body[1]}
        if ground_truth.get("base_ang_vel") is not None:    # body frame (MuJoCo)
            gt["yaw_rate"] = _matvec(rot, [float(c) for c in ground_truth["base_ang_vel"]])[2]
        velocity["ground_truth"] = gt
    return velocity


def _status(telemetry, stamp):
    """The STATUS message: mode, status word, fault names, armed/e-stop, seq and tick."""
    status = int(telemetry.status)
    return {"timestamp": stamp, "mode": _mode_value(telemetry),
            "mode_name": _mode_name(telemetry), "status": status,
            "faults": fault_names(status),
            "armed": bool(status & schema.STATUS_ARMED),
            "estop": bool(status & schema.STATUS_ESTOP),
            "seq": int(getattr(telemetry, "seq", 0) or 0),
            "tick": int(getattr(telemetry, "tick", 0) or 0)}


def ground_truth_of(plant_state):
    """The ``ground_truth`` dict of ``messages`` from a ``sim_hil.plant.PlantState``."""
    return {"base_pos": plant_state.base_pos, "base_quat": plant_state.base_quat,
            "base_lin_vel": plant_state.base_lin_vel, "base_ang_vel": plant_state.base_ang_vel}


def emulator_ground_truth(emulator):
    """{base_pos, base_quat, base_lin_vel (world), base_ang_vel (body)} of a running
    ``sim_hil.runner.Emulator`` (e.g. the one behind the in-process ``sim`` port)."""
    with emulator.lock:
        return ground_truth_of(emulator.plant.state())
