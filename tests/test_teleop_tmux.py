"""The keyboard path through a real terminal: ``pupper teleop --port sim`` runs in a tmux
pane (the emulator in lockstep, kept at the wall clock); ``send-keys`` types t, holds the
up arrow and w (repeats every 0.1 s, inside the 0.5 s dead-man time), then space and
silence; ``capture-pane`` reads the status line. The robot must move forward (the ground
truth velocity on the status line and the distance in the ``--summary`` JSON), stop and
stand, and Esc must end the command with the terminal mode restored. Real time under load:
only signs and states are asserted, with generous time bounds."""
import json
import os
import re
import shutil
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRUTH = re.compile(r"truth vx=([+-]\d+\.\d+)")


class Pane:
    def __init__(self, command, tmp_path):
        self.socket = "pupper-teleop-test-%d" % os.getpid()
        self.tmux = ["tmux", "-L", self.socket, "-f", "/dev/null"]
        subprocess.run(self.tmux + ["new-session", "-d", "-s", "t", "-x", "230", "-y", "50",
                                    command], check=True, cwd=str(tmp_path))

    def keys(self, *keys):
        subprocess.run(self.tmux + ["send-keys", "-t", "t"] + list(keys), check=True)

    def screen(self):
        r = subprocess.run(self.tmux + ["capture-pane", "-p", "-t", "t"], check=True,
                           capture_output=True, text=True)
        return r.stdout

    def status(self):
        """The status block (from its top line: phase and commanded velocity)."""
        lines = self.screen().splitlines()
        tops = [i for i, ln in enumerate(lines) if " cmd vx=" in ln]
        return "\n".join(lines[tops[-1]:tops[-1] + 6]) if tops else ""

    def wait_for(self, predicate, timeout_s, what, during=None):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if during is not None:
                during()
            screen = self.screen()
            if predicate(screen, self.status()):
                return screen
            time.sleep(0.1)
        raise AssertionError("no %s within %.0f s; screen:\n%s" % (what, timeout_s,
                                                                  self.screen()))

    def close(self):
        subprocess.run(self.tmux + ["kill-server"], capture_output=True)


def truth_vx(status):
    m = TRUTH.search(status)
    return float(m.group(1)) if m else None


def test_keyboard_teleop_in_a_terminal_moves_forward_and_stops(tmp_path):
    summary = tmp_path / "summary.json"
    cmd = ("env -u COLUMNS -u LINES PYTHONPATH=%s %s -m host_sdk.cli teleop --port sim "
           "--summary %s; echo EXITED $?; echo MODES $(stty -a | tr ' ;' '\\n\\n' | "
           "grep -x -e icanon -e -icanon -e echo -e -echo | tr '\\n' ' ') END; sleep 120"
           % (ROOT, sys.executable, summary))
    pane = Pane(cmd, tmp_path)
    try:
        pane.wait_for(lambda s, st: st.startswith("stand "), 120, "standing status line")
        pane.keys("t")
        pane.wait_for(lambda s, st: st.startswith("trot"), 30, "trot")

        def hold_forward():        # the terminal's auto-repeat, by hand
            pane.keys("Up")
            pane.keys("w")

        screen = pane.wait_for(lambda s, st: (truth_vx(st) or 0) > 0.1, 60,
                               "forward ground-truth velocity", during=hold_forward)
        assert re.search(r"cmd vx=\+0\.[1-6]", pane.status()), screen
        assert re.search(r"measured vx=\+0\.\d\d", pane.status()), screen
        for _ in range(10):        # keep going a moment, then stop
            hold_forward()
            time.sleep(0.1)
        pane.keys("Space")
        # no more keys: the dead-man rule ramps to zero and the robot stands
        screen = pane.wait_for(
            lambda s, st: st.startswith("stand") and "cmd vx=+0.00" in st
            and abs(truth_vx(st) if truth_vx(st) is not None else 1) < 0.05,
            60, "stand with zero velocity")
        assert "dead-man" in screen and "firmware JOINT_PD armed" in screen
        assert re.search(r"link: \d+ frames, 0 CRC errors, gaps \d+ host / \d+ firmware, "
                         r"last \d+ ms ago", screen)
        pane.keys("Escape")
        screen = pane.wait_for(lambda s, st: re.search(r"MODES .* END", s), 60, "exit")
    finally:
        pane.close()
    assert "EXITED 0" in screen
    modes = re.search(r"MODES (.*) END", screen).group(1).split()
    assert "icanon" in modes and "echo" in modes            # the terminal mode restored
    d = json.loads(summary.read_text())
    assert d["input"] == "keyboard" and d["session"] == "lockstep"
    assert d["distance"]["source"] == "ground truth"
    assert d["distance"]["forward_m"] > 0.1
    assert d["max_command"]["vx"] > 0.05
    assert d["phase"] == "stand" and d["fault"] is None and d["command"] == [0.0, 0.0, 0.0]
    texts = [e for _, e in d["events"]]
    assert "trot on" in texts and "stop" in texts and "quit" in texts
    assert any(e.startswith("dead-man") for e in texts)
    assert texts.index("trot on") < texts.index("stop") < texts.index("quit")
    assert re.search(r"teleop [\d.]+ s: \+\d\.\d{3} m forward", screen)
