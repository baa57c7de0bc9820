"""Gymnasium view: registration, the ecosystem's checkers, scripted balls."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import billiards_env
from billiards_env import BilliardsEnv


@pytest.mark.parametrize("env_id", sorted(billiards_env.GYM_IDS))
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 100
    gym_check_env(env.unwrapped)


@pytest.mark.parametrize("env_id", ["Billiards-Avoid-v0", "Billiards-AvoidDiscrete-v0", "Billiards-AvoidCrowded-v0"])
def test_sb3_check_env(env_id):
    sb3_check_env(gym.make(env_id).unwrapped, warn=True)


@pytest.mark.parametrize("observation_type", ["pixels", "both"])
def test_check_env_pixel_observations(observation_type):
    env = gym.make("Billiards-AvoidDiscrete-v0", observation_type=observation_type)
    gym_check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    pixels = obs if observation_type == "pixels" else obs["pixels"]
    assert pixels.shape == (32, 32, 3) and pixels.dtype == np.uint8


def test_spaces_match_presets():
    assert gym.make("Billiards-AvoidDiscrete-v0").action_space == gym.spaces.Discrete(9)
    cont = gym.make("Billiards-Avoid-v0")
    assert cont.action_space.shape == (2,) and cont.action_space.high.tolist() == [2.0, 2.0]
    assert cont.observation_space.shape == (3, 4) and cont.observation_space.dtype == np.float32
    assert gym.make("Billiards-AvoidCrowded-v0").observation_space.shape == (6, 4)


def test_truncates_after_100_steps():
    env = gym.make("Billiards-Avoid-v0")
    env.reset(seed=0)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (t == 100)


def test_make_with_module_prefix_without_prior_import():
    code = (
        "import gymnasium as gym, sys\n"
        "assert 'billiards_env' not in sys.modules\n"
        "env = gym.make('billiards_env:Billiards-Avoid-v0')\n"
        "obs, _ = env.reset(seed=0)\n"
        "print(obs.shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(3, 4)"


def test_reward_is_minus_one_on_contact():
    env = BilliardsEnv("avoid-discrete")
    state = np.array([[4.0, 5.0, 0.0, 0.0], [6.2, 5.0, -0.5, 0.0], [8.5, 8.5, 0.0, 0.0]])
    env.reset(seed=0, options={"state": state})
    _, reward, _, _, info = env.step(0)
    assert reward == -1.0 and info["contacts"] == 1
    _, reward, _, _, info = env.step(4)  # move away (-x) while ball_1 recedes
    assert reward == 0.0 and info["contacts"] == 0


def test_chaser_balls_steer_toward_the_ego():
    env = BilliardsEnv("avoid-discrete", ball_policy="chaser")
    state = np.array([[2.0, 2.0, 0.0, 0.0], [8.0, 2.0, 0.0, 0.0], [2.0, 8.0, 0.0, 0.0]])
    env.reset(seed=0, options={"state": state})
    obs, *_ = env.step(0)
    np.testing.assert_allclose(obs[1, 2:], [-0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[2, 2:], [0.0, -0.2], atol=1e-6)
    for _ in range(3):
        obs, *_ = env.step(0)
    assert np.linalg.norm(obs[1, 2:]) == pytest.approx(0.6, abs=1e-6)  # capped at ball_max_speed


def test_chaser_raises_collision_rate():
    def rate(policy):
        env = BilliardsEnv("avoid-discrete", ball_policy=policy)
        hits = 0
        for ep in range(20):
            env.reset(seed=ep)
            hits += sum(env.step(0)[1] < 0 for _ in range(100))
        return hits / 2000

    passive, chaser = rate("passive"), rate("chaser")
    assert chaser > passive + 0.1, (passive, chaser)


def test_random_balls_use_the_env_rng():
    a, b = BilliardsEnv(ball_policy="random"), BilliardsEnv(ball_policy="random")
    for env in (a, b):
        env.reset(seed=3)
    for _ in range(20):
        oa, *_ = a.step(np.array([0.5, -0.5]))
        ob, *_ = b.step(np.array([0.5, -0.5]))
    np.testing.assert_array_equal(oa, ob)


def test_unknown_ball_policy_is_rejected():
    with pytest.raises(ValueError, match="ball_policy"):
        BilliardsEnv(ball_policy="sniper")
