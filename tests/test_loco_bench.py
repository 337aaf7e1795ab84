"""Sprint / Scramble smoke tests on shortened courses, failure detection, the search."""
import json

import mujoco
import numpy as np
import pytest

from host_sdk.paper_benchmarks import scramble, sprint
from host_sdk.paper_benchmarks.search import apply_params, search
from host_sdk.cli import main
from host_sdk.locomotion import GaitParams, open_session


def test_sprint_cli_short_course(tmp_path, capsys):
    js, png = tmp_path / "s.json", tmp_path / "s.png"
    rc = main(["bench", "sprint", "--distance", "0.5", "--json", str(js), "--plot", str(png),
               "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    r = json.loads(js.read_text())
    for key in ("benchmark", "score_m_s", "time_s", "failed", "failure_reason", "metrics",
                "gait", "rules", "machine", "link", "emulator"):
        assert key in r
    assert r["benchmark"] == "sprint" and r["failed"] is False and r["failure_reason"] is None
    assert 0.5 < r["time_s"] < 3.0
    assert r["score_m_s"] == pytest.approx(0.5 / r["time_s"])
    assert 0.15 < r["score_m_s"] < 0.8              # from rest, 0.6 m/s command, 1 m/s^2 ramp
    m = r["metrics"]
    assert 0.5 < m["cost_of_transport"] < 50.0
    assert m["energy_j"] > 0 and m["mean_power_w"] > 5.0
    assert m["orientation_error"]["truth"]["pitch_rms_rad"] < 0.2
    assert abs(m["lateral_drift"]["final_m"]) < 0.1
    assert m["odometry"]["truth_distance_m"] == pytest.approx(0.5, abs=0.02)
    assert r["rules"]["lane_half_width_m"] == 0.5
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert "sprint: score" in out


def _fault_after(joint, t_trot_s):
    state = {"session": None, "done": False}

    def progress(t, total, phase, row):
        if phase == "trot" and not state["done"] and row["t_trot"] >= t_trot_s:
            state["session"].emulator.faults.stop_feedback(joint)
            state["done"] = True
    return state, progress


def test_injected_fault_fails_the_sprint_with_the_reason():
    state, progress = _fault_after(4, 0.3)
    with open_session("sim") as s:
        state["session"] = s
        r, tr = sprint.run_sprint(distance_m=2.0, session=s, progress=progress)
    assert r["failed"] and r["score_m_s"] is None and r["time_s"] is None
    assert "firmware left the control mode" in r["failure_reason"]
    assert "FEEDBACK_LOST" in r["failure_reason"]
    assert any(f["name"] == "FEEDBACK_LOST" and f["joint"] == 4 for f in r["faults"])
    assert r["covered_m"] < 1.0


def test_limp_gait_is_a_fall():
    limp = GaitParams(kp_nm_per_rad=0.0, kd_nm_s_per_rad=0.05)   # stands, then no stiffness
    r, _ = sprint.run_sprint(gait=limp, distance_m=1.0, timeout_s=5.0)
    assert r["failed"] and r["failure_reason"].startswith("fall")


def test_lane_and_timeout_failures():
    r, _ = sprint.run_sprint(distance_m=1.0, lane_half_width_m=0.002, timeout_s=5.0)
    assert r["failed"] and r["failure_reason"].startswith("left the lane")
    slow = GaitParams(vx_m_s=0.05)
    r, _ = sprint.run_sprint(gait=slow, distance_m=1.0, timeout_s=1.0)
    assert r["failed"] and r["failure_reason"].startswith("timeout")
    assert 0.0 <= r["covered_m"] < 0.1


def test_scramble_geometry_in_the_scene():
    plant = scramble.make_plant(seed=0)
    try:
        m = plant.physics.model
        foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "FL_foot")
        for ob in scramble.OBSTACLES:
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, ob["name"])
            assert g >= 0, ob["name"]
            assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
            assert m.geom_bodyid[g] == 0                      # static, in the world
            np.testing.assert_allclose(m.geom_size[g], (ob["length_m"] / 2, 0.5,
                                                         ob["height_m"] / 2))
            np.testing.assert_allclose(m.geom_pos[g], (ob["x_front_m"] + ob["length_m"] / 2,
                                                        0.0, ob["height_m"] / 2))
            # the feet collide with it (MuJoCo's contype/conaffinity rule)
            assert (m.geom_contype[g] & m.geom_conaffinity[foot]) or \
                   (m.geom_contype[foot] & m.geom_conaffinity[g])
        heights = [ob["height_m"] for ob in scramble.OBSTACLES]
        assert len(heights) == 2 and all(0.02 <= h <= 0.06 for h in heights)
        # the robot starts clear of them
        assert plant.state().base_pos[0] + 0.3 < scramble.OBSTACLES[0]["x_front_m"]
    finally:
        plant.close()
    from sim_hil.plant import Plant
    flat = Plant()
    try:
        assert mujoco.mj_name2id(flat.physics.model, mujoco.mjtObj.mjOBJ_GEOM,
                                 "scramble_step1") == -1
    finally:
        flat.close()


def test_scramble_runs_up_to_the_first_obstacle(tmp_path):
    r, tr = scramble.run_scramble(distance_m=0.4, timeout_s=5.0)
    assert r["benchmark"] == "scramble" and not r["failed"]
    assert 0.4 < r["score_s"] < 3.0 and r["time_s"] == r["score_s"]
    assert [o["name"] for o in r["course"]["obstacles"]] == ["scramble_step1",
                                                             "scramble_step2"]
    from host_sdk.paper_benchmarks.plots import plot_benchmark
    png = tmp_path / "scr.png"
    plot_benchmark(tr, r, str(png), obstacles=r["course"]["obstacles"], lane_half_width_m=0.5)
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_search_two_trials_two_workers(tmp_path, capsys):
    out, js = tmp_path / "best.json", tmp_path / "search.json"
    rc = main(["bench", "sprint", "--search", "--trials", "2", "--workers", "2",
               "--distance", "0.3", "--timeout", "5", "--out", str(out), "--json", str(js),
               "--quiet"])
    text = capsys.readouterr().out
    rep = json.loads(js.read_text())
    assert rep["n_trials"] == 2 and rep["workers"] == 2 and rep["backend"] == "process"
    assert len(rep["trials"]) == 2
    base = rep["trials"][0]
    assert base["params"]["swing_s"] == 0.15 and base["params"]["kp"] == 10.0
    assert rep["best"]["fitness"] == max(t["fitness"] for t in rep["trials"])
    if rc == 0:
        best = GaitParams.load(str(out))
        assert best == apply_params(GaitParams(), rep["best"]["params"]).replace(
            name=best.name)
        assert "best gait" in text
    else:
        assert all(t["failed"] for t in rep["trials"])


def test_search_argument_checks():
    from host_sdk.paper_benchmarks.common import BenchmarkError
    with pytest.raises(BenchmarkError):
        search(trials=0)
    with pytest.raises(BenchmarkError):
        search(trials=1, space={"nope": (0, 1)})
    with pytest.raises(BenchmarkError):
        search(trials=1, backend="dask")
    g = apply_params(GaitParams(), {"vx_m_s": 1.1, "swing_s": 0.123, "overlap_s": 0.004,
                                    "kp": 12.0})
    assert g.max_vx_m_s == 1.1 and g.swing_s == 0.12 and g.overlap_s == 0.0
    assert g.kp_nm_per_rad == (12.0, 12.0, 12.0)
