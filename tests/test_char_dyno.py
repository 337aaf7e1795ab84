"""``pupper characterize`` on the emulator's dyno, firmware in the loop (reduced sweeps):
the fit recovers the actuator model within 5 %, the bandwidth is 17 Hz within 2 Hz, the
CLI writes the figures and the JSON."""
import json
import math

import pytest

from host_sdk import characterize as ch
from host_sdk.cli import main
from sim_hil import rigs

PAPER = {"kt_nm_per_a": 0.0069, "coulomb_nm": -0.021, "viscous_nm_s_per_rad": -0.0045,
         "load_dependent": -10.0}


@pytest.fixture(scope="module")
def quick_report():
    with ch.SimDyno(firmware="cpython", seed=0) as rig:
        rep = ch.characterize(rig, ch.QUICK_SPEEDS_RAD_S, ch.QUICK_CURRENTS_A,
                              ch.QUICK_FREQS_HZ)
        rep["_rig_state"] = {"mode": rig.client.telemetry().mode_name,
                             "faults": rig.client.faults,
                             "nacks": rig.client.stats["nacks"]}
    return rep


def test_fit_recovers_model_coefficients_within_5_percent(quick_report):
    fit = quick_report["friction_fit"]["fit"]
    for key, ref in PAPER.items():
        assert fit[key] == pytest.approx(ref, rel=0.05), key
    assert fit["r2"] > 0.999
    # moving points only: 3 moving speeds x 4 currents
    assert fit["n"] == 12
    assert quick_report["friction_fit"]["points_thermal_limited"] == 0


def test_bandwidth_within_2hz_of_17(quick_report):
    bode = quick_report["bode"]
    assert bode["bandwidth_hz"] == pytest.approx(17.0, abs=2.0)
    db = bode["magnitude_db"]
    assert db[0] == 0.0 and all(a > b for a, b in zip(db, db[1:]))
    # On the w > 0 branch the static gain is (36 - 10) kt = 0.179 Nm/A.
    assert bode["reference_gain_nm_per_a"] == pytest.approx(26 * 0.0069, rel=0.02)
    # Phase lags more with frequency and includes a few ms of transport delay.
    assert all(a > b for a, b in zip(bode["phase_deg"], bode["phase_deg"][1:]))
    assert 0.0 < bode["transport_delay_s"] < 0.005


def test_measured_points_follow_the_paper_and_stiction_shows_at_rest(quick_report):
    pts = quick_report["torque_current"]["points"]
    assert len(pts) == 16
    for p in pts:
        # The firmware's TORQUE path delivered the wanted current (C610 measured).
        assert p["current_a"] == pytest.approx(p["current_cmd_a"], abs=0.02)
        if p["speed_cmd_rad_s"] != 0.0:
            w = p["speed_rad_s"]
            tau_m = 0.0069 * p["current_a"]
            model = 36 * tau_m - 0.021 * math.copysign(1, w) - 0.0045 * w \
                - 10 * math.copysign(1, w) * abs(tau_m)
            assert p["torque_nm"] == pytest.approx(model, abs=0.01)
            assert p["speed_rad_s"] == pytest.approx(p["speed_cmd_rad_s"], abs=0.2)
    # At rest the gearbox's stiction eats part of the drive torque: the model (36 kt i at
    # sgn 0) overestimates by tens of percent (the paper: up to 28 %).
    st = quick_report["friction_fit"]["stiction"]
    assert 0.1 < st["max_relative_error"] < 0.5
    assert quick_report["_rig_state"]["mode"] == "TORQUE"
    assert quick_report["_rig_state"]["nacks"] == 0


def test_micropython_firmware_gives_the_same_measurement():
    with ch.SimDyno(firmware="micropython", seed=0) as rig:
        pts = ch.measure_torque_current(rig, (-15.0, 15.0), (-6.0, 6.0))
    with ch.SimDyno(firmware="cpython", seed=0) as rig:
        ref = ch.measure_torque_current(rig, (-15.0, 15.0), (-6.0, 6.0))
    for a, b in zip(pts, ref):
        assert a["torque_nm"] == pytest.approx(b["torque_nm"], abs=1e-9)
        assert a["current_a"] == pytest.approx(b["current_a"], abs=1e-9)


def test_rig_refuses_a_segment_longer_than_its_travel():
    with ch.SimDyno() as rig:
        with pytest.raises(ch.CharacterizeError, match="travel"):
            rig.run(30.0, 1.0, 1.0, 0.5)          # 30 rad > 2 x 5.5 rad
        # Passes are laid out within the travel: three 0.3 s segments at 20 rad/s need a
        # return to the start of a pass; the shaft stays inside the firmware's limits.
        qs = []
        for _ in range(3):
            r = rig.run(20.0, 2.0, 0.3, 0.0)
            qs.extend(r["q_rad"])
        assert rig.repositions >= 2
        assert max(abs(q) for q in qs) < rigs.Q_LIMIT_RAD
        assert rig.emu.mode_name == "TORQUE"


def test_cli_writes_figures_and_json(tmp_path, capsys):
    out = tmp_path / "char.json"
    rc = main(["characterize", "--speeds=-12,12,-4,4", "--currents=-5,5",
               "--freqs", "3,12,17,24", "--json", str(out), "--plot-dir", str(tmp_path)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "R^2" in text and "bandwidth" in text
    rep = json.loads(out.read_text())
    assert rep["friction_fit"]["fit"]["kt_nm_per_a"] == pytest.approx(0.0069, rel=0.05)
    assert rep["bode"]["bandwidth_hz"] == pytest.approx(17.0, abs=2.0)
    for name in ("actuator_torque_current.png", "actuator_bode.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and 5_000 < len(data) < 200_000
    assert sorted(rep["figures"]) == sorted(str(tmp_path / n) for n in
                                            ("actuator_torque_current.png",
                                             "actuator_bode.png"))


def test_cli_rejects_bad_lists(capsys):
    assert main(["characterize", "--currents", "1,x"]) == 2
    assert "comma-separated" in capsys.readouterr().err


def test_out_of_range_sweep_is_refused_before_running():
    with ch.SimDyno() as rig:
        with pytest.raises(ch.CharacterizeError, match="currents_a: 12.0 A"):
            ch.measure_torque_current(rig, (10.0,), (1.0, 12.0))
        with pytest.raises(ch.CharacterizeError, match="speeds_rad_s: 90.0 rad/s"):
            ch.measure_torque_current(rig, (90.0,), (1.0,))
        with pytest.raises(ch.CharacterizeError, match="non-zero"):
            ch.measure_frequency_response(rig, (5.0,), speed_rad_s=0.0)
        assert rig.sim_s < 0.1          # nothing ran
