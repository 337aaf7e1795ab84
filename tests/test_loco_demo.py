"""``pupper demo`` and ``pupper trot`` smoke tests (short runs, firmware in the loop)."""
import json

import numpy as np

from host_sdk.cli import main
from host_sdk.locomotion import GaitParams, open_session, run_trot


def _png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_demo_trots_forward_and_writes_png(tmp_path, capsys):
    png = tmp_path / "demo.png"
    js = tmp_path / "demo.json"
    rc = main(["demo", "--seconds", "1.5", "--plot", str(png), "--json", str(js), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert _png(png) and png.stat().st_size > 10000
    r = json.loads(js.read_text())
    assert r["failed"] is False
    assert r["forward_distance_m"] > 0.15          # ~0.5 m/s after a 0.5 s ramp
    assert abs(r["lateral_m"]) < 0.1
    link = r["link"]
    assert link["crc_errors"] == 0 and link["telemetry_dropped"] == 0
    assert link["telemetry_frames"] > 2900          # 1 kHz telemetry for ~3 s
    assert link["firmware"]["rx_frames"] == link["frames_tx"]
    assert "distance:" in out and "average speed" in out and "link:" in out


def test_trot_cli_cartesian_mode(tmp_path, capsys):
    js = tmp_path / "trot.json"
    rc = main(["trot", "--port", "sim", "--vx", "0.3", "--seconds", "1.5", "--mode",
               "cartesian", "--json", str(js), "--quiet"])
    assert rc == 0, capsys.readouterr().out
    r = json.loads(js.read_text())
    assert r["forward_distance_m"] > 0.1
    assert "CARTESIAN_IMPEDANCE" in r["trajectory"]["modes"]


def test_run_trot_record_and_odometry():
    with open_session("sim:seed=1") as s:
        tr = run_trot(s, vx=0.4, seconds=2.0)
    assert not tr.failed
    sl = tr.trot_slice()
    assert tr.trot_start_s is not None and abs(tr.t_s[sl][0] - tr.trot_start_s - 0.01) < 1e-9
    assert np.all(np.diff(tr.t_s) > 0)
    for name, width in (("q", 12), ("current_a", 12), ("quat", 4), ("base_pos", 3)):
        assert getattr(tr, name).shape == (len(tr), width)
    assert all(m == "JOINT_PD" for m in tr.modes[sl.start:])
    d = tr.forward_distance_m()
    assert 0.3 < d < 1.0
    odo = tr.odom[sl][-1, 0] - tr.odom[sl][0, 0]
    assert abs(odo - d) < 0.25 * d                   # leg odometry tracks the truth
    assert np.all(np.diff(tr.energy_j) >= 0) and tr.energy_j_total > 0
    assert np.nanmax(np.abs(tr.current_a)) <= 7.0 + 1.6  # firmware current limit (+ESC slack)
    # the stand-up reached the planner's body height
    assert 0.12 < tr.base_pos[sl][0, 2] < 0.16


def test_bad_arguments_fail_clearly(capsys):
    assert main(["demo", "--seconds", "-1", "--plot", ""]) == 1
    assert "--seconds" in capsys.readouterr().err
    assert main(["trot", "--port", "sim", "--gait", "/nonexistent.json", "--quiet"]) == 1
    assert "nonexistent" in capsys.readouterr().err


def test_mode_argument_validated():
    import pytest
    from host_sdk.errors import InvalidCommand
    with open_session("sim") as s:
        with pytest.raises(InvalidCommand):
            run_trot(s, mode="torque", seconds=0.1)
    with pytest.raises(InvalidCommand):
        GaitParams(mode="pd")


def test_attitude_estimate_from_a_standing_start():
    """The emulator's "standing" start gives a free-fall first IMU sample (0, 0, 0); the
    firmware must not initialise its attitude from it (it read upside down: roll = pi)."""
    from host_sdk.locomotion import roll_pitch_yaw
    with open_session("sim:initial=standing") as s:
        s.connect()
        s.wait(0.6)
        est = roll_pitch_yaw(s.telemetry().quat)
        truth = roll_pitch_yaw(s.plant_state().base_quat)
    assert abs(est[0] - truth[0]) < 0.1 and abs(est[1] - truth[1]) < 0.2
