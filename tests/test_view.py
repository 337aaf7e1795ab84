"""The live view: Foxglove messages of the robot's state (host_sdk.scene) and their
WebSocket server (host_sdk.view.LiveView, ``pupper view``), read back by a client speaking
Foxglove's WebSocket protocol (tests/_foxglove_ws_client.py)."""
import json
import math
import os
import random
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from firmware_py import kinematics, robot
from host_sdk import scene, urdf

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _quat_xyzw_to_matrix(r):
    x, y, z, w = r["x"], r["y"], r["z"], r["w"]
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def feet_from_tf(transforms):
    """Each foot's position in ``base`` by chaining the /tf message's transforms (4x4
    matrices; independent of host_sdk.urdf.compose)."""
    by_child = {t["child_frame_id"]: t for t in transforms}
    out = []
    for foot in urdf.FOOT_LINKS:
        m = np.eye(4)
        f = foot
        while f != "base":
            t = by_child[f]
            step = np.eye(4)
            step[:3, :3] = _quat_xyzw_to_matrix(t["rotation"])
            step[:3, 3] = [t["translation"][k] for k in "xyz"]
            m = step @ m
            f = t["parent_frame_id"]
        out.append(m[:3, 3])
    return out


def feet_from_kinematics(q):
    return [np.array(kinematics.leg_fk(leg, *q[3 * leg:3 * leg + 3])) for leg in range(4)]


class FakeTelemetry:
    """The fields of a host_sdk.Telemetry the scene reads."""

    def __init__(self, q, dq=None, gyro=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0),
                 status=0, mode=3):
        self.q = list(q)
        self.dq = list(dq) if dq is not None else [0.0] * 12
        self.current = [0.1 * i for i in range(12)]
        self.tau = [-0.05 * i for i in range(12)]
        self.quat = list(quat)
        self.gyro = list(gyro)
        self.accel = [0.0, 0.0, 9.81]
        self.status = status
        self.mode = mode
        self.seq = 7
        self.tick = 70


def standing_q():
    q = []
    for leg, p in enumerate(robot.default_stance()):
        q.extend(kinematics.leg_ik(leg, *p))
    return q


# ---- scene (no foxglove-sdk needed) ------------------------------------------------------

def test_tf_chain_gives_the_kinematics_feet_for_random_angles():
    sc = scene.RobotScene()
    rng = random.Random(5)
    for _ in range(100):
        q = [rng.uniform(*robot.JOINT_LIMITS_RAD[j % 3]) for j in range(12)]
        msgs = dict(sc.messages(FakeTelemetry(q), log_time_ns=1))
        for got, expected in zip(feet_from_tf(msgs[scene.TF_TOPIC]["transforms"]),
                                 feet_from_kinematics(q)):
            assert np.abs(got - expected).max() < 1e-9


def test_estimated_base_pose_puts_the_standing_feet_on_the_ground():
    pos, quat = scene.estimated_base_pose(standing_q(), (1.0, 0.0, 0.0, 0.0))
    assert pos == pytest.approx((0.0, 0.0, robot.DEFAULT_BODY_HEIGHT_M + robot.FOOT_RADIUS_M),
                                abs=1e-12)
    assert quat == (1.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("v, omega", [((0.3, -0.1, 0.0), (0.0, 0.0, 0.0)),
                                       ((-0.2, 0.25, 0.0), (0.0, 0.0, 1.2)),
                                       ((0.1, 0.0, 0.0), (0.2, -0.1, 0.5))])
def test_measured_body_velocity_inverts_stance_leg_motion(v, omega):
    """Golden: feet fixed in the world move in the body frame at -(v + omega x p); joint
    rates from the Jacobian's inverse; the estimate must return v and the yaw rate."""
    q = standing_q()
    dq = []
    for leg in range(4):
        qq = q[3 * leg:3 * leg + 3]
        p = np.array(kinematics.leg_fk(leg, *qq))
        jac = np.array(kinematics.leg_jacobian(leg, *qq))
        foot_v = -(np.array(v) + np.cross(omega, p))
        dq.extend(np.linalg.solve(jac, foot_v))
    measured, stance = scene.measured_body_velocity(q, dq, omega, (1.0, 0.0, 0.0, 0.0))
    assert stance == [0, 1, 2, 3]
    assert measured["vx"] == pytest.approx(v[0], abs=1e-9)
    assert measured["vy"] == pytest.approx(v[1], abs=1e-9)
    assert measured["yaw_rate"] == pytest.approx(omega[2], abs=1e-12)


def test_measured_body_velocity_uses_only_the_stance_feet():
    q = standing_q()
    q[3 * 1 + 1] += 0.6     # FL hip forward and the knee bent more: that foot is lifted
    q[3 * 1 + 2] -= 0.8
    dq = [0.0] * 12
    dq[3:6] = [0.0, 5.0, -3.0]           # the swing leg moves fast; stance legs still
    measured, stance = scene.measured_body_velocity(q, dq, (0.0, 0.0, 0.0),
                                                    (1.0, 0.0, 0.0, 0.0))
    assert stance == [0, 2, 3]
    assert measured["vx"] == pytest.approx(0.0, abs=1e-12)
    assert measured["vy"] == pytest.approx(0.0, abs=1e-12)


def test_foot_targets_from_commands():
    from host_sdk.commands import CartesianImpedanceCommand, JointPDCommand

    q = standing_q()
    name, fields = JointPDCommand(q_ref=q).to_wire()
    targets = scene.foot_targets_from_command(name, fields)
    assert np.allclose(np.reshape(targets, (4, 3)), feet_from_kinematics(q), atol=1e-12)
    r = [c for p in robot.default_stance() for c in p]
    name, fields = CartesianImpedanceCommand(r_ref=r).to_wire()
    assert scene.foot_targets_from_command(name, fields) == pytest.approx(r)
    assert scene.foot_targets_from_command("ARM", {}) is None


def test_scene_messages_carry_commanded_and_ground_truth():
    sc = scene.RobotScene()
    q = standing_q()
    targets = [c for p in robot.default_stance() for c in p]
    gt = {"base_pos": (1.0, 2.0, 0.15), "base_quat": (math.cos(0.25), 0.0, 0.0, math.sin(0.25)),
          "base_lin_vel": (0.0, 0.3, 0.0), "base_ang_vel": (0.0, 0.0, 0.4)}
    msgs = dict(sc.messages(FakeTelemetry(q, status=1 | (1 << 2)), 3_000_000_123,
                            commanded={"vx": 0.2, "vy": 0.0, "yaw_rate": -0.5,
                                       "foot_targets": targets}, ground_truth=gt))
    assert set(msgs) == set(scene.TOPICS) - {scene.ROBOT_DESCRIPTION_TOPIC}
    assert msgs[scene.JOINTS_TOPIC]["timestamp"] == {"sec": 3, "nsec": 123}
    vel = msgs[scene.BODY_VELOCITY_TOPIC]
    assert vel["commanded"] == {"vx": 0.2, "vy": 0.0, "yaw_rate": -0.5}
    # world velocity +y seen from a body yawed by +0.5 rad
    assert vel["ground_truth"]["vx"] == pytest.approx(0.3 * math.sin(0.5))
    assert vel["ground_truth"]["vy"] == pytest.approx(0.3 * math.cos(0.5))
    assert vel["ground_truth"]["yaw_rate"] == pytest.approx(0.4)
    spheres = msgs[scene.FOOT_TARGETS_TOPIC]["entities"][0]["spheres"]
    assert [[s["pose"]["position"][k] for k in "xyz"] for s in spheres] == \
        np.reshape(targets, (4, 3)).tolist()
    base = msgs[scene.TF_TOPIC]["transforms"][0]
    assert (base["parent_frame_id"], base["child_frame_id"]) == ("world", "base")
    assert [base["translation"][k] for k in "xyz"] == [1.0, 2.0, 0.15]
    assert base["rotation"]["w"] == pytest.approx(math.cos(0.25))
    assert msgs[scene.GROUND_TRUTH_TOPIC]["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 0.15}
    st = msgs[scene.STATUS_TOPIC]
    assert (st["mode_name"], st["armed"], st["faults"]) == ("JOINT_PD", True, ["WATCHDOG"])
    with pytest.raises(ValueError, match="foot_targets"):
        sc.messages(FakeTelemetry(q), 1, commanded={"foot_targets": [0.0] * 11})


def test_non_finite_telemetry_gives_valid_json_and_no_derived_messages():
    q = standing_q()
    q[4] = float("nan")
    t = FakeTelemetry(q, gyro=(0.0, float("inf"), 0.0))
    msgs = scene.RobotScene().messages(t, 5, commanded={"vx": float("nan"), "vy": 0.1})
    for _topic, m in msgs:
        json.dumps(m, allow_nan=False)          # raises on NaN / inf
    d = dict(msgs)
    assert scene.TF_TOPIC not in d                 # no pose from a NaN joint angle
    assert d[scene.JOINTS_TOPIC]["position_rad"][4] is None
    assert d[scene.JOINTS_TOPIC]["position_rad"][3] == q[3]
    assert d[scene.IMU_TOPIC]["gyro_rad_s"] == [0.0, None, 0.0]
    assert "measured" not in d[scene.BODY_VELOCITY_TOPIC]
    assert d[scene.BODY_VELOCITY_TOPIC]["commanded"] == {"vy": 0.1}


def test_view_without_foxglove_sdk_says_what_to_install():
    code = ("import sys; sys.modules['foxglove'] = None; from host_sdk.cli import main; "
            "sys.exit(main(['view', '--port', 'sim']))")
    r = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1
    assert "needs the foxglove-sdk package: pip install 'pupper[view]'" in r.stderr
    assert r.stdout == ""


def test_sdk_core_imports_no_view_packages():
    code = ("import sys; import host_sdk, host_sdk.client, host_sdk.commands, "
            "host_sdk.planner, host_sdk.log, host_sdk.scene, host_sdk.urdf, host_sdk.view; "
            "from host_sdk.cli import build_parser; build_parser(); "
            "bad = [m for m in ('foxglove', 'websockets', 'yourdfpy') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


# ---- the WebSocket server ----------------------------------------------------------------

def _need_view():
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    from _foxglove_ws_client import FoxgloveClient
    return FoxgloveClient


def _check_advertised(client):
    for topic, schema_name in scene.TOPICS.items():
        ch = client.channels[topic]
        assert ch["encoding"] == "json"
        name = ch.get("schemaName")
        assert name == schema_name, topic
        assert ch["schemaEncoding"] == "jsonschema"
        assert json.loads(ch["schema"]) == scene.SCHEMAS[schema_name]


def test_live_view_serves_emulator_telemetry_to_a_foxglove_client():
    FoxgloveClient = _need_view()
    from host_sdk.client import Pupper
    from host_sdk.scene import emulator_ground_truth
    from host_sdk.view import LiveView

    with Pupper.connect("sim", timeout=10) as bot, LiveView(port=0, max_rate_hz=None) as view:
        assert view.url == "ws://127.0.0.1:%d" % view.port and view.port > 0
        emu = bot._transport.emulator
        with FoxgloveClient(view.url) as client:
            assert client.subprotocol in ("foxglove.websocket.v1", "foxglove.sdk.v1")
            assert "parameters" in client.server_info["capabilities"]
            _check_advertised(client)
            client.subscribe(list(scene.TOPICS))
            params = client.get_parameters(["/robot_description"])
            assert params["/robot_description"] == urdf.urdf_xml()
            frame = bot.telemetry(wait=True)
            gt = emulator_ground_truth(emu)
            targets = [c for p in robot.default_stance() for c in p]
            commanded = {"vx": 0.25, "vy": -0.05, "yaw_rate": 0.4, "foot_targets": targets}
            got = {}

            def complete(msgs):
                got.update((t, m) for t, _lt, m in msgs)
                if len(got) < len(scene.TOPICS):   # publish again until every topic arrived
                    view.publish_telemetry(frame, commanded=commanded, ground_truth=gt)
                return len(got) == len(scene.TOPICS)

            complete([])
            client.messages(timeout_s=20.0, until=complete)
    joints = got[scene.JOINTS_TOPIC]
    assert joints["names"] == list(urdf.JOINT_NAMES)
    assert joints["position_rad"] == frame.q.tolist()
    assert joints["velocity_rad_s"] == frame.dq.tolist()
    assert joints["current_a"] == frame.current.tolist()
    assert joints["torque_nm"] == frame.tau.tolist()
    states = {j["name"]: j for j in got[scene.JOINT_STATES_TOPIC]["joints"]}
    for i, name in enumerate(urdf.JOINT_NAMES):
        assert (states[name]["position"], states[name]["velocity"], states[name]["effort"]) \
            == (frame.q[i], frame.dq[i], frame.tau[i])
    for a, b in zip(feet_from_tf(got[scene.TF_TOPIC]["transforms"]),
                    feet_from_kinematics(list(frame.q))):
        assert np.abs(a - b).max() < 1e-6
    assert got[scene.IMU_TOPIC]["quat_wxyz"] == frame.quat.tolist()
    status = got[scene.STATUS_TOPIC]
    assert (status["mode_name"], status["faults"], status["seq"]) == (
        frame.mode_name, frame.faults, frame.seq)
    assert got[scene.BODY_VELOCITY_TOPIC]["commanded"] == {"vx": 0.25, "vy": -0.05,
                                                           "yaw_rate": 0.4}
    pose = got[scene.GROUND_TRUTH_TOPIC]["pose"]
    assert [pose["position"][k] for k in "xyz"] == gt["base_pos"].tolist()
    spheres = got[scene.FOOT_TARGETS_TOPIC]["entities"][0]["spheres"]
    assert [c for s in spheres for c in (s["pose"]["position"][k] for k in "xyz")] == targets
    assert got[scene.ROBOT_DESCRIPTION_TOPIC]["data"] == urdf.urdf_xml()


def test_rate_limit_and_close():
    _need_view()
    from host_sdk.view import LiveView

    view = LiveView(port=0, max_rate_hz=0.001)
    t = FakeTelemetry(standing_q())
    assert view.publish_telemetry(t) is True
    assert view.publish_telemetry(t) is False       # within 1000 s of the last one
    view.close()
    view.close()
    assert view.publish_telemetry(t) is False
    assert view.published == 1


def test_port_in_use_is_a_clear_error():
    _need_view()
    from host_sdk.view import LiveView, ViewError

    with LiveView(port=0) as first:
        with pytest.raises(ViewError, match="cannot serve Foxglove on 127.0.0.1:%d"
                           % first.port):
            LiveView(port=first.port)


def _url_from(stream, prefix="foxglove: "):
    line = stream.readline()
    m = re.match(re.escape(prefix) + r"(ws://127\.0\.0\.1:\d+)$", line.strip())
    assert m, line
    return m.group(1)


def _latest_consistent(msgs):
    """(joints, tf) messages of one timestamp from a list of received messages."""
    by_stamp = {}
    for topic, _lt, m in msgs:
        by_stamp.setdefault(json.dumps(m["timestamp"] if "timestamp" in m else
                                       m["transforms"][0]["timestamp"]), {})[topic] = m
    for group in reversed(list(by_stamp.values())):
        if scene.JOINTS_TOPIC in group and scene.TF_TOPIC in group:
            return group
    return None


def _check_lying_robot(client):
    client.subscribe([scene.JOINTS_TOPIC, scene.TF_TOPIC, scene.GROUND_TRUTH_TOPIC,
                      scene.STATUS_TOPIC])
    msgs = client.messages(timeout_s=30.0, until=lambda m: _latest_consistent(m) is not None
                           and any(t == scene.GROUND_TRUTH_TOPIC for t, _, _ in m))
    group = _latest_consistent(msgs)
    q = group[scene.JOINTS_TOPIC]["position_rad"]
    from sim_hil import physics
    assert np.abs(np.array(q) - physics.lying_joints_rad()).max() < 0.15
    for a, b in zip(feet_from_tf(group[scene.TF_TOPIC]["transforms"]), feet_from_kinematics(q)):
        assert np.abs(a - b).max() < 1e-6
    gt = [m for t, _, m in msgs if t == scene.GROUND_TRUTH_TOPIC][-1]
    assert 0.0 < gt["pose"]["position"]["z"] < 0.12       # the chassis lies on the ground


def test_pupper_view_command_on_the_emulator():
    FoxgloveClient = _need_view()
    proc = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "view", "--port", "sim",
                             "--ws-port", "0", "--seconds", "60"], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = _url_from(proc.stdout)
        with FoxgloveClient(url) as client:
            _check_advertised(client)
            _check_lying_robot(client)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert re.search(r"published \d+ frames", err)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_sim_serve_with_view():
    FoxgloveClient = _need_view()
    proc = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve", "--view",
                             "--view-port", "0"], env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        url = _url_from(proc.stderr)
        assert proc.stdout.readline().startswith("serial: /dev/pts/")
        with FoxgloveClient(url) as client:
            _check_advertised(client)
            _check_lying_robot(client)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_trot_with_view_publishes_commands_and_keeps_the_run(tmp_path):
    """The view shows the trot (commanded velocity, foot targets, ground truth) and the
    lockstep run is the same as without it."""
    FoxgloveClient = _need_view()
    args = [sys.executable, "-m", "host_sdk.cli", "trot", "--port", "sim", "--seconds", "3",
            "--quiet"]
    proc = subprocess.Popen(args + ["--view", "--view-port", "0", "--json",
                                    str(tmp_path / "view.json")], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got = []
    try:
        url = _url_from(proc.stderr)
        with FoxgloveClient(url) as client:
            client.subscribe([scene.BODY_VELOCITY_TOPIC, scene.FOOT_TARGETS_TOPIC,
                              scene.GROUND_TRUTH_TOPIC])

            def enough(msgs):
                got[:] = msgs
                return any(t == scene.BODY_VELOCITY_TOPIC and m["commanded"]["vx"] > 0.3
                           for t, _, m in msgs)

            client.messages(timeout_s=120.0, until=enough)
        proc.communicate(timeout=300)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    cmd_vx = [m["commanded"]["vx"] for t, _, m in got if t == scene.BODY_VELOCITY_TOPIC]
    assert max(cmd_vx) <= 0.4 + 1e-9 and min(cmd_vx) >= 0.0
    trotting = {json.dumps(m["timestamp"]) for t, _, m in got
                if t == scene.BODY_VELOCITY_TOPIC and m["commanded"]["vx"] > 0.0}
    targets = [m for t, _, m in got if t == scene.FOOT_TARGETS_TOPIC
               and json.dumps(m["entities"][0]["timestamp"]) in trotting]
    assert targets
    for m in targets:       # trot foot targets: the stance height, or up to 8 cm above it
        for s in m["entities"][0]["spheres"]:
            z = s["pose"]["position"]["z"] + robot.DEFAULT_BODY_HEIGHT_M
            assert -0.01 < z < 0.09
    assert any(t == scene.GROUND_TRUTH_TOPIC for t, _, _ in got)
    plain = subprocess.run(args + ["--json", str(tmp_path / "plain.json")], env=_env(),
                           capture_output=True, text=True, timeout=300)
    assert plain.returncode == 0, plain.stderr
    with_view = json.loads((tmp_path / "view.json").read_text())
    without = json.loads((tmp_path / "plain.json").read_text())
    assert with_view["forward_distance_m"] == without["forward_distance_m"] > 0.5


def test_pupper_view_over_the_emulators_pty():
    """``pupper view`` on a serial port (the emulator's pty, as a robot's /dev/ttyACM0):
    the same channels; the body pose estimated (no ground truth off the sim port)."""
    FoxgloveClient = _need_view()
    serve = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve"],
                             env=_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                             text=True)
    view = None
    try:
        line = serve.stdout.readline()
        assert line.startswith("serial: "), line
        view = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "view", "--port",
                                 line.split()[1], "--ws-port", "0", "--seconds", "60"],
                                env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        with FoxgloveClient(_url_from(view.stdout)) as client:
            _check_advertised(client)
            client.subscribe([scene.JOINTS_TOPIC, scene.TF_TOPIC, scene.GROUND_TRUTH_TOPIC])
            msgs = client.messages(timeout_s=30.0, until=lambda m: len(m) >= 60)
        group = _latest_consistent(msgs)
        q = group[scene.JOINTS_TOPIC]["position_rad"]
        from sim_hil import physics
        assert np.abs(np.array(q) - physics.lying_joints_rad()).max() < 0.15
        for a, b in zip(feet_from_tf(group[scene.TF_TOPIC]["transforms"]),
                        feet_from_kinematics(q)):
            assert np.abs(a - b).max() < 1e-6
        assert not [t for t, _, _ in msgs if t == scene.GROUND_TRUTH_TOPIC]
        base = group[scene.TF_TOPIC]["transforms"][0]
        assert (base["translation"]["x"], base["translation"]["y"]) == (0.0, 0.0)
        view.send_signal(signal.SIGINT)
        view.communicate(timeout=30)
        assert view.returncode == 0
    finally:
        for proc in (view, serve):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _panels(node):
    if node.get("type") == "panel":
        yield node
    for item in node.get("items", []):
        yield from _panels(item["content"])


def test_foxglove_layout_matches_the_channels(tmp_path):
    pytest.importorskip("foxglove")
    from host_sdk.cli import main
    from host_sdk.view import foxglove_layout_json

    path = tmp_path / "layout.json"
    assert main(["view", "--write-layout", str(path)]) == 0
    assert path.read_text() == foxglove_layout_json() + "\n"
    committed = os.path.join(ROOT, "docs", "foxglove", "pupper_layout.json")
    with open(committed) as f:
        assert f.read() == path.read_text(), "regenerate docs/foxglove/pupper_layout.json"
    panels = list(_panels(json.loads(path.read_text())["content"]))
    (three_d,) = [p for p in panels if p["panelType"] == "ThreeDee"]
    (layer,) = three_d["config"]["layers"].values()
    assert (layer["layerId"], layer["sourceType"], layer["topic"]) == (
        "foxglove.Urdf", "topic", scene.ROBOT_DESCRIPTION_TOPIC)
    assert three_d["config"]["followTf"] == "base"
    paths = [s["value"] for p in panels if p["panelType"] == "Plot"
             for s in p["config"]["paths"]]
    assert len(paths) == 8
    for value in paths:                 # every plotted field exists in its channel's schema
        topic, _, field = value.partition(".")
        node = scene.SCHEMAS[scene.TOPICS[topic]]
        for key in field.split("."):
            node = node["properties"][key]
        assert node["type"] == "number", value
    (raw,) = [p for p in panels if p["panelType"] == "RawMessages"]
    assert raw["config"]["topicPath"] in scene.TOPICS
