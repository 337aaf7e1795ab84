"""``pupper teleop`` over the emulator's pty, the real robot's path: ``pupper sim serve``
(the emulator in real time behind a pty) and ``pupper teleop --port /dev/pts/N`` through
the SDK client, keys from a pipe on its stdin (the keyboard backend reads a pipe like a
terminal). Without ground truth in the teleop process, the distance is leg odometry.
Real time under load: signs and states only, generous bounds."""
import json
import os
import select
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _relax_watchdog(pty):
    """The firmware's command watchdog to 250 ms (kept by the emulator's firmware for the
    next client): this VM's stalls of tens of ms under load would trip the default 50 ms
    while the teleop process waits for a core; what is tested does not depend on it."""
    from host_sdk import Pupper
    with Pupper.connect(pty, timeout=10, handle_signals=False, disarm_on_close=False) as r:
        r.set_config(watchdog_timeout_ms=250)


class Lines:
    """Non-blocking line reader of a subprocess's stdout."""

    def __init__(self, proc):
        self.proc = proc
        self.buf = b""
        self.lines = []

    def pump(self, timeout_s=0.0):
        r, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if r:
            data = os.read(self.proc.stdout.fileno(), 65536)
            self.buf += data
            *done, self.buf = self.buf.split(b"\n")
            self.lines += [d.decode() for d in done]
            return bool(data)
        return False

    def wait_for(self, text, timeout_s, start=0):
        """Wait for a line ending in ``text`` from line ``start`` on; its index."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for i in range(start, len(self.lines)):
                if self.lines[i].endswith(text):
                    return i
            self.pump(0.2)
        raise AssertionError("no %r within %.0f s; output:\n%s" % (
            text, timeout_s, "\n".join(self.lines[-30:])))


def test_teleop_over_the_emulators_pty_moves_forward_and_stops(tmp_path):
    serve = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve", "--seed",
                              "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                             env=_env())
    teleop = None
    try:
        r, _, _ = select.select([serve.stdout], [], [], 60)
        assert r, "pupper sim serve printed nothing"
        line = serve.stdout.readline().decode()
        assert line.startswith("serial: "), line
        pty = line.split(":", 1)[1].strip()
        _relax_watchdog(pty)
        summary = tmp_path / "summary.json"
        teleop = subprocess.Popen(
            [sys.executable, "-m", "host_sdk.cli", "teleop", "--port", pty, "--timeout", "10",
             "--summary", str(summary)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, cwd=ROOT, env=_env())
        out = Lines(teleop)
        standing = out.wait_for("] standing", 90)
        teleop.stdin.write(b"t")
        teleop.stdin.flush()
        for _ in range(40):                  # w held: repeats inside the dead-man time
            teleop.stdin.write(b"w")
            teleop.stdin.flush()
            out.pump(0.1)
        teleop.stdin.write(b" ")
        teleop.stdin.flush()
        out.wait_for("] stand", 30, start=standing + 1)   # after the trot
        time.sleep(1.0)
        teleop.stdin.write(b"\x1b")          # Esc: quit
        teleop.stdin.flush()
        rest, err = teleop.communicate(timeout=60)
        text = "\n".join(out.lines) + rest.decode()
    finally:
        for p in (teleop, serve):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert teleop.returncode == 0, err.decode() + text
    d = json.loads(summary.read_text())
    assert d["session"] == "client" and d["port"] == pty
    assert d["distance"]["source"] == "leg odometry"
    assert d["distance"]["forward_m"] > 0.1, d["distance"]
    assert d["max_command"]["vx"] > 0.2
    assert d["fault"] is None and d["phase"] == "stand" and d["command"] == [0.0, 0.0, 0.0]
    # (a frame cut by opening the pty mid-stream may count as a CRC error or two)
    assert d["link"]["telemetry_frames"] > 1000 and d["link"]["crc_errors"] < 5
    texts = [e for _, e in d["events"]]
    assert texts.index("trot on") < texts.index("stop") < texts.index("quit")
    assert any(e.startswith("dead-man") for e in texts)
    # the plain status blocks (stdout is a pipe) show the forward measurement
    assert any(line.startswith("measured vx=+0.") and not line.startswith("measured vx=+0.00")
               for line in text.splitlines()), text
    assert "firmware JOINT_PD armed" in text


def test_link_lost_mid_walk_shows_the_fault_and_exits_on_quit(tmp_path):
    """The emulator (the robot's side of the link) dies while walking: the status block
    shows the lost link, teleop stops commanding and exits with 1 when asked to quit."""
    serve = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve", "--seed",
                              "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                             env=_env())
    teleop = None
    try:
        r, _, _ = select.select([serve.stdout], [], [], 60)
        assert r, "pupper sim serve printed nothing"
        pty = serve.stdout.readline().decode().split(":", 1)[1].strip()
        _relax_watchdog(pty)
        summary = tmp_path / "summary.json"
        teleop = subprocess.Popen(
            [sys.executable, "-m", "host_sdk.cli", "teleop", "--port", pty, "--timeout", "10",
             "--summary", str(summary)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, cwd=ROOT, env=_env())
        out = Lines(teleop)
        out.wait_for("] standing", 90)
        teleop.stdin.write(b"t")
        teleop.stdin.flush()
        for _ in range(10):
            teleop.stdin.write(b"w")
            teleop.stdin.flush()
            out.pump(0.1)
        serve.kill()                                  # the link's far end is gone
        serve.wait()
        fault = out.wait_for("robot damped (DISARM)", 30)
        assert "FAULT: link" in out.lines[fault], out.lines[fault]
        out.wait_for("robot damped. Quit: Esc / Ctrl-C", 30)   # the status block says so
        teleop.stdin.write(b"\x1b")
        teleop.stdin.flush()
        teleop.communicate(timeout=60)
    finally:
        for p in (teleop, serve):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert teleop.returncode == 1
    d = json.loads(summary.read_text())
    assert d["phase"] == "fault" and d["fault"].startswith("link")
    assert d["command"] == [0.0, 0.0, 0.0]
