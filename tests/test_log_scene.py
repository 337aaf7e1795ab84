"""MCAP logs carry the live view's Foxglove channels: per-link transforms that match the
kinematics, the URDF (message, attachment, metadata), foot targets from the commands, the
emulator's ground truth; the existing channels and --csv keep working."""
import csv
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from _sdk_fake_fw import FakeFirmware
from firmware_py import kinematics, robot
from host_sdk import JointPDCommand, Pupper, scene, urdf
from host_sdk.log import TELEMETRY_TOPIC, URDF_ATTACHMENT, Recorder, read_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _quat_xyzw_to_matrix(r):
    x, y, z, w = r["x"], r["y"], r["z"], r["w"]
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def poses_in(transforms, root):
    """4x4 pose in ``root`` of every frame below it, by chaining the transforms."""
    by_child = {t["child_frame_id"]: t for t in transforms}
    out = {}
    for frame in by_child:
        m = np.eye(4)
        f = frame
        while f != root:
            t = by_child[f]
            step = np.eye(4)
            step[:3, :3] = _quat_xyzw_to_matrix(t["rotation"])
            step[:3, 3] = [t["translation"][k] for k in "xyz"]
            m = step @ m
            f = t["parent_frame_id"]
        out[frame] = m
    return out


def read_all(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, m.log_time, json.loads(m.data))
                for _s, ch, m in reader.iter_messages()]
        f.seek(0)
        attachments = {a.name: a for a in make_reader(f).iter_attachments()}
        f.seek(0)
        metadata = {r.name: dict(r.metadata) for r in make_reader(f).iter_metadata()}
    return summary, msgs, attachments, metadata


def _wait(cond, n=2000):
    for _ in range(n):
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_pupper_log_on_the_emulator_replays_in_3d(tmp_path):
    path = tmp_path / "sim.mcap"
    csv_path = tmp_path / "sim.csv"
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "host_sdk.cli", "log", "--port", "sim",
                        "--seconds", "1.5", "-o", str(path), "--csv", str(csv_path)],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary, msgs, attachments, metadata = read_all(path)
    channels = {c.topic: c for c in summary.channels.values()}
    for topic, name in scene.TOPICS.items():
        assert summary.schemas[channels[topic].schema_id].name == name
        assert channels[topic].message_encoding == "json"
    xml = urdf.urdf_xml()
    assert attachments[URDF_ATTACHMENT].data.decode() == xml
    assert metadata["robot_description"] == {"format": "urdf", "data": xml}
    assert [m["data"] for t, _, m in msgs if t == scene.ROBOT_DESCRIPTION_TOPIC] == [xml]
    telemetry = [m for t, _, m in msgs if t == TELEMETRY_TOPIC]
    by_seq = {m["seq"]: m for m in telemetry}
    tfs = [(lt, m) for t, lt, m in msgs if t == scene.TF_TOPIC]
    truth = {lt: m for t, lt, m in msgs if t == scene.GROUND_TRUTH_TOPIC}
    status = {lt: m for t, lt, m in msgs if t == scene.STATUS_TOPIC}
    assert len(tfs) >= 20        # ~50 Hz over 1.5 s (fewer if the machine stalls)
    assert len(tfs) == len(status) == len(truth) < len(telemetry)
    for lt, tf in tfs:
        frame = by_seq[status[lt]["seq"]]      # the frame the transforms were built from
        assert frame["rx_wall_ns"] == lt
        q = frame["q"]
        poses = poses_in(tf["transforms"], "base")
        for leg, foot in enumerate(urdf.FOOT_LINKS):
            expected = kinematics.leg_fk(leg, *q[3 * leg:3 * leg + 3])
            assert np.abs(poses[foot][:3, 3] - expected).max() < 1e-6
        base = tf["transforms"][0]
        assert (base["parent_frame_id"], base["child_frame_id"]) == ("world", "base")
        assert base["translation"] == truth[lt]["pose"]["position"]
        assert base["rotation"] == truth[lt]["pose"]["orientation"]
        assert 0.0 < base["translation"]["z"] < 0.12        # lying on its chassis
    # the existing channels and the CSV export still work
    log = read_log(path)
    assert len(log) == len(telemetry) > 100
    with open(csv_path, newline="") as f:
        assert len(list(csv.reader(f))) == len(log) + 1
    assert "on the 3D-view channels" in r.stdout


def test_recorder_foot_targets_follow_the_commands(tmp_path):
    fw = FakeFirmware(str(tmp_path), auto_telemetry=False)
    path = tmp_path / "cmd.mcap"
    q_ref = []
    for leg, p in enumerate(robot.default_stance()):
        q_ref.extend(kinematics.leg_ik(leg, *p))
    try:
        with Pupper.connect(fw.path, handle_signals=False) as bot:
            with Recorder(bot, path, scene_rate_hz=1000.0) as rec:
                fw.emit_telemetry(2)
                assert _wait(lambda: bot.stats["telemetry_frames"] == 2)
                bot.arm()
                bot.send(JointPDCommand(q_ref=q_ref, kp=2.0))
                assert _wait(lambda: "JOINT_PD_COMMAND" in fw.names())
                rec.set_commanded(vx=0.3, yaw_rate=-0.2)
                time.sleep(0.01)
                fw.emit_telemetry(2)
                assert _wait(lambda: bot.stats["telemetry_frames"] == 4)
                time.sleep(0.01)
    finally:
        fw.close()
    assert rec.scene_frames >= 2
    _summary, msgs, _att, _meta = read_all(path)
    targets = [m for t, _, m in msgs if t == scene.FOOT_TARGETS_TOPIC]
    assert targets
    spheres = targets[-1]["entities"][0]["spheres"]
    for leg, s in enumerate(spheres):
        p = [s["pose"]["position"][k] for k in "xyz"]
        assert p == pytest.approx(robot.default_stance()[leg], abs=1e-9)
    vel = [m for t, _, m in msgs if t == scene.BODY_VELOCITY_TOPIC]
    assert vel[-1]["commanded"] == {"vx": 0.3, "yaw_rate": -0.2}
    assert "commanded" not in vel[0]
    assert not [m for t, _, m in msgs if t == scene.GROUND_TRUTH_TOPIC]   # not the emulator
    base = [m for t, _, m in msgs if t == scene.TF_TOPIC][-1]["transforms"][0]
    assert base["parent_frame_id"] == "world"      # estimated from the IMU and the feet


def test_scene_rate_zero_writes_only_the_pupper_channels(tmp_path):
    fw = FakeFirmware(str(tmp_path), auto_telemetry=False)
    path = tmp_path / "plain.mcap"
    try:
        with Pupper.connect(fw.path, handle_signals=False) as bot:
            with Recorder(bot, path, scene_rate_hz=0) as rec:
                fw.emit_telemetry(5)
                assert _wait(lambda: bot.stats["telemetry_frames"] == 5)
    finally:
        fw.close()
    summary, msgs, attachments, _meta = read_all(path)
    assert {c.topic for c in summary.channels.values()} == {"/telemetry", "/commands",
                                                            "/events"}
    assert rec.scene_frames == 0 and not attachments
    assert len([1 for t, _, _ in msgs if t == TELEMETRY_TOPIC]) == 5


def test_pupper_log_over_the_emulators_pty(tmp_path):
    """``pupper log`` on a serial port (the emulator's pty): transforms match the
    kinematics; the base pose is estimated (IMU attitude, lowest foot on the ground)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    serve = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve",
                              "--initial", "standing"], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True)
    path = tmp_path / "pty.mcap"
    try:
        line = serve.stdout.readline()
        assert line.startswith("serial: "), line
        r = subprocess.run([sys.executable, "-m", "host_sdk.cli", "log", "--port",
                            line.split()[1], "--seconds", "1.0", "-o", str(path)],
                           env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    finally:
        serve.terminate()
        serve.wait(timeout=30)
    _summary, msgs, attachments, _meta = read_all(path)
    assert attachments[URDF_ATTACHMENT].data.decode() == urdf.urdf_xml()
    by_seq = {m["seq"]: m for t, _, m in msgs if t == TELEMETRY_TOPIC}
    status = {lt: m for t, lt, m in msgs if t == scene.STATUS_TOPIC}
    tfs = [(lt, m) for t, lt, m in msgs if t == scene.TF_TOPIC]
    assert len(tfs) >= 10
    assert not [1 for t, _, _ in msgs if t == scene.GROUND_TRUTH_TOPIC]
    for lt, tf in tfs:
        q = by_seq[status[lt]["seq"]]["q"]
        world = poses_in(tf["transforms"], "world")
        body = poses_in(tf["transforms"], "base")
        lowest = min(world[f][2, 3] for f in urdf.FOOT_LINKS)
        assert lowest == pytest.approx(robot.FOOT_RADIUS_M, abs=1e-9)   # on the ground
        for leg, foot in enumerate(urdf.FOOT_LINKS):
            expected = kinematics.leg_fk(leg, *q[3 * leg:3 * leg + 3])
            assert np.abs(body[foot][:3, 3] - expected).max() < 1e-6
