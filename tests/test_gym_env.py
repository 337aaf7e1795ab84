"""``Pupper-v0``: the Gymnasium environment over the lockstep emulator (firmware in the loop)."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim_hil.gym_env as ge
from sim_hil.gym_env import GymEnvError, PupperEnv


@pytest.fixture
def env():
    e = PupperEnv()
    yield e
    e.close()


def test_registered_on_import_with_time_limit():
    assert "Pupper-v0" in gym.registry
    e = gym.make("Pupper-v0")
    try:
        assert e.spec.max_episode_steps == 1000
        assert isinstance(e.unwrapped, PupperEnv)
    finally:
        e.close()
    ge.register()                          # idempotent


def test_passes_gymnasium_env_checker(env):
    check_env(env, skip_render_check=True)


def test_spaces_and_shapes(env):
    assert env.action_space.shape == (12,) and env.action_space.dtype == np.float32
    assert env.observation_space.shape == (43,)
    obs, info = env.reset(seed=0)
    assert obs.shape == (43,) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)
    assert info["mode"] == "JOINT_PD"
    # The observation is the firmware's telemetry: standing pose, level attitude.
    np.testing.assert_allclose(obs[:12], env.q_stand, atol=0.1)
    assert obs[24] == pytest.approx(1.0, abs=0.01)          # quat w
    np.testing.assert_array_equal(obs[31:], 0.0)            # previous action
    a = np.full(12, 0.25, dtype=np.float32)
    obs2, r, term, trunc, info = env.step(a)
    assert obs2.shape == (43,) and isinstance(r, float)
    assert term is False and trunc is False
    np.testing.assert_array_equal(obs2[31:], a)
    # One control period of 20 firmware ticks per step, and the observation is fresh.
    assert info["sim_time_s"] == pytest.approx(0.02)
    assert info["telemetry_tick"] == env.emu.firmware.tick_count
    t0 = info["telemetry_tick"]
    _, _, _, _, info = env.step(a)
    assert info["telemetry_tick"] - t0 == 20


def test_standing_still_is_stable_and_rewards_no_motion(env):
    env.reset(seed=1)
    total = 0.0
    for _ in range(50):
        obs, r, term, trunc, info = env.step(np.zeros(12, dtype=np.float32))
        assert not term
        total += r
    assert abs(info["forward_speed_m_s"]) < 0.05
    assert info["base_pos"][2] > 0.1 and info["tilt_rad"] < 0.1
    # Reward = speed - small energy and tilt penalties: near zero, not positive, standing.
    assert -0.2 < total / 50 < 0.01
    assert info["power_w"] > 0.0


def test_same_seed_same_episode_different_seed_differs():
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, (15, 12)).astype(np.float32)

    def episode(seed):
        e = PupperEnv()
        try:
            obs, _ = e.reset(seed=seed)
            out = [obs]
            rewards = []
            for a in actions:
                o, r, *_ = e.step(a)
                out.append(o)
                rewards.append(r)
            return np.array(out), np.array(rewards)
        finally:
            e.close()
    o1, r1 = episode(3)
    o2, r2 = episode(3)
    o3, _ = episode(4)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(o1[0], o3[0])


def test_fall_terminates():
    e = PupperEnv(action_scale_rad=1.0)
    try:
        e.reset(seed=0)
        a = np.array([0.0, 1.0, 0.0] * 4, dtype=np.float32)     # hips forward: body drops
        for k in range(100):
            obs, r, term, trunc, info = e.step(a)
            if term:
                break
        assert term and info["fell"] and not info["fault"]
        assert info["base_pos"][2] < e.min_base_height_m
        assert k < 50
    finally:
        e.close()


def test_limp_robot_falls_during_first_step():
    e = PupperEnv(kp_nm_per_rad=0.0, kd_nm_s_per_rad=0.05)
    try:
        e.reset(seed=0)
        _, _, term, _, info = e.step(np.zeros(12, dtype=np.float32))
        assert term and info["fell"]
    finally:
        e.close()


def test_control_period_is_configurable():
    e = PupperEnv(control_period_s=0.005)
    try:
        e.reset(seed=0)
        _, _, _, _, info = e.step(np.zeros(12, dtype=np.float32))
        t0 = info["telemetry_tick"]
        _, _, _, _, info = e.step(np.zeros(12, dtype=np.float32))
        assert info["telemetry_tick"] - t0 == 5
        assert e.ticks_per_step == 5
    finally:
        e.close()


def test_bad_arguments_and_actions_are_refused(env):
    with pytest.raises(GymEnvError, match="control_period_s"):
        PupperEnv(control_period_s=0.0125)
    with pytest.raises(GymEnvError, match="kp_nm_per_rad"):
        PupperEnv(kp_nm_per_rad=50.0)
    with pytest.raises(GymEnvError, match="firmware"):
        PupperEnv(firmware="rust")
    with pytest.raises(GymEnvError, match="step before reset"):
        env.step(np.zeros(12, dtype=np.float32))
    env.reset(seed=0)
    with pytest.raises(GymEnvError, match="12 values"):
        env.step(np.zeros(11, dtype=np.float32))
    with pytest.raises(GymEnvError, match="non-finite"):
        env.step(np.full(12, np.nan, dtype=np.float32))
