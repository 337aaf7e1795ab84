"""``pupper sim serve`` as a subprocess and ``pupper sim run`` in lockstep."""
import json
import os
import select
import signal
import subprocess
import sys

import pytest

from host_sdk import Pupper
from host_sdk.cli import main as cli_main
from host_sdk.cli_cmds.sim import ServeReporter

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _serve(*extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve"] + list(extra),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=env)


def _first_line(proc, timeout_s=60.0):
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, "no line from pupper sim serve within %.0f s" % timeout_s
    return proc.stdout.readline().decode()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_prints_the_serial_line_first_and_stops_cleanly(sig):
    proc = _serve("--seed", "2", "--initial", "standing")
    try:
        line = _first_line(proc)
        assert line.startswith("serial: /dev/pts/"), line
        path = line.split(":", 1)[1].strip()
        assert os.stat(path).st_mode & 0o777 == 0o600
        if sig == signal.SIGTERM:
            with Pupper.connect(path, timeout=5.0, handle_signals=False) as robot:
                assert robot.info.board == "sim-cpython"
                assert robot.telemetry(wait=True).mode_name == "IDLE"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err.decode()
    assert out.decode().strip() == "", out       # nothing after the serial line on stdout
    err = err.decode()
    assert "lateness" in err and "behind wall time" in err and "to the host dropped" in err
    # the scheduling priority it got (or why not) is said either way
    assert ("real-time priority: SCHED_FIFO" in err or "scheduling priority: nice" in err
            or "could not raise the scheduling priority" in err), err


def test_run_writes_the_report(tmp_path, capsys):
    path = tmp_path / "run.json"
    rc = cli_main(["sim", "run", "--seconds", "2.6", "--json", str(path), "--quiet"])
    assert rc == 0
    rep = json.loads(path.read_text())
    for key in ("sim_seconds", "wall_seconds", "real_time_factor", "distance_m", "modes",
                "link", "can_load"):
        assert key in rep
    assert abs(rep["sim_seconds"] - 2.6) < 1e-9
    assert rep["wall_seconds"] > 0
    assert abs(rep["real_time_factor"] - rep["sim_seconds"] / rep["wall_seconds"]) < 1e-6
    assert rep["final_phase"] == "after" and rep["final_mode"] == "JOINT_PD"
    assert [m["mode"] for m in rep["modes"]][:3] == ["IDLE", "DAMPING", "JOINT_PD"]
    assert rep["end_base_height_m"] > 0.1                      # stood up
    assert rep["trot_seconds"] > 1.0 and rep["trot_forward_distance_m"] > 0.05
    assert rep["link"]["firmware_rx"]["rx_crc_errors"] == 0
    assert rep["link"]["host_decoder"]["crc_errors"] == 0
    assert len(rep["can_load"]) == 2 and all(0.5 < x < 1.0 for x in rep["can_load"])
    assert "trot" in capsys.readouterr().out


def test_run_refuses_bad_seconds(capsys):
    assert cli_main(["sim", "run", "--seconds", "-1"]) == 2
    assert "--seconds" in capsys.readouterr().err


class _FakeEmu:
    """What ServeReporter reads of an Emulator, with numbers set by the test."""

    def __init__(self, priority):
        self.priority = priority
        self.stats = {"ticks": 0, "missed_ticks": 0, "behind_ms": 0.0, "median_us": 20.0,
                      "p99_us": 80.0, "max_us": 900.0, "frames_to_host_dropped": 0}

    def realtime_stats(self):
        return dict(self.stats)


def test_serve_reporter_says_priority_lag_and_summary():
    import io
    out = io.StringIO()
    rep = ServeReporter(out, interval_s=1.0)
    emu = _FakeEmu({"policy": "normal", "ok": False, "note": "could not raise the "
                    "scheduling priority (SCHED_FIFO 10: Operation not permitted)"})
    rep.started(emu)
    assert out.getvalue() == ("pupper sim: WARNING: could not raise the scheduling priority "
                              "(SCHED_FIFO 10: Operation not permitted)\n")
    out.truncate(0), out.seek(0)
    emu.stats.update(ticks=1000)
    rep.poll(emu, 10.0)
    assert out.getvalue() == ""                   # nothing missed: nothing said
    emu.stats.update(ticks=1950, missed_ticks=50, behind_ms=50.4)
    rep.poll(emu, 10.2)
    assert out.getvalue() == (
        "pupper sim: WARNING: simulated time is 50.4 ms behind wall time: 50 tick(s) missed "
        "(50 of 2000 since the start, 2.5 %), the emulator did not get the CPU in time "
        "(machine overloaded?)\n")
    out.truncate(0), out.seek(0)
    emu.stats.update(ticks=2900, missed_ticks=100, behind_ms=100.0)
    rep.poll(emu, 10.7)                           # within a second of the last warning
    assert out.getvalue() == ""
    rep.poll(emu, 11.3)
    assert "50 tick(s) missed (100 of 3000" in out.getvalue()
    out.truncate(0), out.seek(0)
    emu.stats.update(frames_to_host_dropped=7)
    rep.finished(emu.realtime_stats())
    assert out.getvalue() == (
        "pupper sim: 2900 ticks, lateness median 20 us, p99 80 us, max 900 us, missed 100, "
        "behind wall time 100.0 ms, 7 frame(s) to the host dropped (read too slowly)\n")
    ok = _FakeEmu({"policy": "SCHED_FIFO", "ok": True, "priority": 10,
                   "note": "real-time priority: SCHED_FIFO 10"})
    out.truncate(0), out.seek(0)
    rep.started(ok)
    assert out.getvalue() == "pupper sim: real-time priority: SCHED_FIFO 10\n"
