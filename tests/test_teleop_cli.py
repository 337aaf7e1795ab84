"""``pupper teleop`` as a command: help, bad arguments, the ``--view`` hook (a stand-in
``host_sdk.view`` with the interface the live view provides, and the error when it is
missing), and SIGTERM restoring the terminal."""
import json
import os
import select
import signal
import subprocess
import sys
import termios
import time
import types

import pytest

from host_sdk.cli import main as cli_main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, "tests", "fixtures", "ps4_drive.json")


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit):
        cli_main(["teleop", "--help"])
    out = capsys.readouterr().out
    for opt in ("--input", "--mode", "--gamepad-map", "--deadman-s", "--summary", "--view",
                "--replay", "--realtime"):
        assert opt in out


@pytest.mark.parametrize("argv, message", [
    (["--deadman-s", "0"], "--deadman-s must be a positive number"),
    (["--seconds", "-1"], "--seconds must be a positive number"),
    (["--replay", FIXTURE], "--replay needs --input gamepad"),
])
def test_bad_arguments_are_refused_naming_them(argv, message, capsys):
    assert cli_main(["teleop", "--port", "sim"] + argv) == 1
    assert message in capsys.readouterr().err


def test_view_without_the_view_module_is_a_clear_error(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "host_sdk.view", None)    # import fails
    import host_sdk
    monkeypatch.delattr(host_sdk, "view", raising=False)
    assert cli_main(["teleop", "--port", "sim", "--view"]) == 1
    assert "--view needs the live view (host_sdk.view" in capsys.readouterr().err


class FakeView:
    def __init__(self):
        self.published = []
        self.closed = False

    def publish_telemetry(self, telemetry, commanded=None, ground_truth=None):
        self.published.append((telemetry, commanded, ground_truth))

    def close(self):
        self.closed = True


def test_view_is_fed_telemetry_commands_and_ground_truth(monkeypatch, tmp_path, capsys):
    views = []
    mod = types.ModuleType("host_sdk.view")

    def add_view_arguments(parser):
        parser.add_argument("--view", action="store_true")

    def open_view_from_args(args):
        if not args.view:
            return None
        views.append(FakeView())
        return views[-1]

    mod.add_view_arguments = add_view_arguments
    mod.open_view_from_args = open_view_from_args
    monkeypatch.setitem(sys.modules, "host_sdk.view", mod)
    import host_sdk
    monkeypatch.setattr(host_sdk, "view", mod, raising=False)   # if the real one was imported
    summary = tmp_path / "s.json"
    rc = cli_main(["teleop", "--port", "sim", "--input", "gamepad", "--replay", FIXTURE,
                   "--view", "--quiet", "--seconds", "3.5", "--summary", str(summary)])
    assert rc == 0, capsys.readouterr().err
    (view,) = views
    assert view.closed
    assert len(view.published) > 50
    from host_sdk import Telemetry
    tele, commanded, truth = view.published[-1]
    assert isinstance(tele, Telemetry) and tele.mode_name == "JOINT_PD"
    assert len(tele.q) == 12 and len(tele.quat) == 4
    assert set(commanded) == {"vx", "vy", "yaw_rate", "foot_targets"}
    feet = commanded["foot_targets"]                 # 12 floats, FR FL BR BL x y z
    assert len(feet) == 12 and all(-0.2 < feet[3 * leg + 2] < -0.05 for leg in range(4))
    assert feet[0] > 0 and feet[1] < 0 and feet[4] > 0 and feet[6] < 0   # FR front right...
    assert commanded["vx"] > 0.3                 # the recorded stick is forward at 3.5 s
    assert set(truth) >= {"base_pos", "base_quat", "base_lin_vel"}
    assert len(truth["base_pos"]) == 3 and len(truth["base_quat"]) == 4
    d = json.loads(summary.read_text())
    assert d["input"] == "gamepad (replay)" and d["distance"]["forward_m"] > 0.05


def test_sigterm_disarms_restores_the_terminal_and_writes_the_summary(tmp_path):
    master, slave = os.openpty()
    summary = tmp_path / "s.json"
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    before = termios.tcgetattr(slave)
    proc = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "teleop", "--port", "sim",
                             "--summary", str(summary)], stdin=slave, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=ROOT, env=env)
    try:
        out = b""
        end = time.monotonic() + 120
        while b"] standing" not in out and time.monotonic() < end:
            r, _, _ = select.select([proc.stdout], [], [], 0.5)
            if r:
                out += os.read(proc.stdout.fileno(), 65536)
        assert b"] standing" in out, out.decode()
        assert not termios.tcgetattr(slave)[3] & termios.ICANON     # raw while running
        proc.send_signal(signal.SIGTERM)
        rest, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + signal.SIGTERM, err.decode()
        assert termios.tcgetattr(slave) == before
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        os.close(slave)
    d = json.loads(summary.read_text())
    assert any(e == "interrupted (SIGTERM)" for _, e in d["events"])
    assert d["firmware_mode"] == "JOINT_PD"      # the last frame before the DISARM


def test_sighup_while_walking_stops_stands_and_ends(tmp_path):
    """The terminal closed (SIGHUP): the dead-man rule at once, a stand, then the end."""
    master, slave = os.openpty()
    summary = tmp_path / "s.json"
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "teleop", "--port", "sim",
                             "--summary", str(summary)], stdin=slave, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=ROOT, env=env)
    try:
        out = b""
        end = time.monotonic() + 120
        while b"] standing" not in out and time.monotonic() < end:
            r, _, _ = select.select([proc.stdout], [], [], 0.5)
            if r:
                out += os.read(proc.stdout.fileno(), 65536)
        assert b"] standing" in out, out.decode()
        os.write(master, b"t")
        for _ in range(15):
            os.write(master, b"w")
            time.sleep(0.1)
        proc.send_signal(signal.SIGHUP)
        rest, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err.decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        os.close(slave)
    d = json.loads(summary.read_text())
    assert "SIGHUP" in d["input_lost"]
    assert d["phase"] == "stand" and d["command"] == [0.0, 0.0, 0.0]
    assert d["max_command"]["vx"] > 0.05 and d["distance"]["forward_m"] > 0.0
    texts = [e for _, e in d["events"]]
    lost = next(i for i, e in enumerate(texts) if e.startswith("input lost: terminal"))
    assert texts.index("trot on") < lost < texts.index("stand")
    assert texts[-1].startswith("input lost (")            # ended because of it


def test_nothing_of_teleop_in_the_sdk_core_and_evdev_only_for_the_gamepad():
    code = ("import sys, host_sdk, host_sdk.client\n"
            "assert 'host_sdk.teleop' not in sys.modules\n"
            "import host_sdk.teleop, host_sdk.teleop.gamepad, host_sdk.cli\n"
            "host_sdk.cli.build_parser()\n"
            "assert 'evdev' not in sys.modules, 'evdev imported eagerly'\n"
            "from host_sdk.teleop.gamepad import GamepadMap\n"
            "GamepadMap()\n"
            "assert 'evdev' in sys.modules\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    if p.returncode and "No module named 'evdev'" in p.stderr:
        pytest.skip("evdev not installed")
    assert p.returncode == 0, p.stderr


def test_the_real_live_view_takes_what_teleop_publishes():
    """With ``host_sdk.view`` and foxglove-sdk installed: a real ``LiveView`` (any free
    port) fed by the teleop loop publishes frames and never fails (a failure would switch
    the view off with a 'view error' event)."""
    view_mod = pytest.importorskip("host_sdk.view")
    pytest.importorskip("foxglove")
    from host_sdk.locomotion import open_session
    from host_sdk.teleop import StatusLine, TeleopDriver, TeleopSettings
    from host_sdk.teleop.gamepad import ReplayGamepad, load_recording
    pytest.importorskip("evdev")
    settings = TeleopSettings()
    view = view_mod.LiveView(port=0, max_rate_hz=None)
    try:
        with open_session("sim:seed=0") as session:
            d = TeleopDriver(session, ReplayGamepad(settings, load_recording(FIXTURE)),
                             settings=settings, start_active=False, view=view,
                             status=StatusLine(enabled=False), max_seconds=3.5)
            s = d.run()
    finally:
        view.close()
    assert d.view is view, [e for e in s["events"] if "view" in e[1]]
    assert view.published >= 3.5 / 0.02 - 5          # every 2nd period of 10 ms
