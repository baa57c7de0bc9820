"""PettingZoo's own checkers on the billiards env."""

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
)

import billiards_env  # noqa: F401  (registers the ids)
from billiards_env import billiards_v0

PRESETS = ["avoid-continuous", "avoid-discrete", "avoid-crowded", "gravity"]


@pytest.mark.parametrize("preset", PRESETS)
def test_aec_api(preset):
    api_test(billiards_v0.env(preset=preset), num_cycles=200)


@pytest.mark.parametrize("observation_type", ["state", "pixels", "both"])
def test_aec_api_observation_types(observation_type):
    api_test(billiards_v0.env(preset="avoid-discrete", observation_type=observation_type), num_cycles=50)


@pytest.mark.parametrize("preset", PRESETS)
def test_parallel_api(preset):
    parallel_api_test(billiards_v0.parallel_env(preset=preset), num_cycles=200)


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete"])
def test_seed(preset):
    seed_test(lambda **kw: billiards_v0.env(preset=preset, **kw), num_cycles=50)
    parallel_seed_test(lambda **kw: billiards_v0.parallel_env(preset=preset, **kw), num_cycles=50)


def test_render():
    render_test(lambda render_mode=None: billiards_v0.env(preset="avoid-discrete", render_mode=render_mode))


def test_max_cycles():
    max_cycles_test(billiards_v0)


def test_registry_make():
    for kind in ("parallel", "aec"):
        env = pettingzoo.make(kind, "billiards/billiards_v0", preset="avoid-discrete", max_cycles=7)
        env.reset(seed=0)
        assert env.unwrapped.max_cycles == 7 if kind == "aec" else env.max_cycles == 7
        env.close()


def test_every_ball_is_an_agent_and_acts():
    env = billiards_v0.parallel_env(preset="avoid-continuous")
    assert env.possible_agents == ["ego", "ball_1", "ball_2"]
    assert env.observation_space("ego") is env.observation_space("ego")
    assert env.action_space("ball_1") is env.action_space("ball_1")
    state = np.array([[2.0, 2.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0], [8.0, 8.0, 0.0, 0.0]])
    env.reset(seed=0, options={"state": state})
    obs, *_ = env.step({"ego": np.zeros(2), "ball_1": np.array([1.0, 0.0]), "ball_2": np.zeros(2)})
    # ball_1's action accelerates it by 0.2 in x; ball_2 (zero action) stays put.
    np.testing.assert_allclose(obs["ego"][1, 2:], [0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs["ego"][1, :2], [5.2, 5.0], atol=1e-6)
    np.testing.assert_allclose(obs["ego"][2], state[2], atol=1e-6)


def test_pursuit_rewards_and_contacts_info():
    env = billiards_v0.parallel_env(preset="avoid-discrete")
    # ball_1 sits right of the ego, moving toward it: contact within the step.
    state = np.array([[4.0, 5.0, 0.0, 0.0], [6.2, 5.0, -0.5, 0.0], [8.5, 8.5, 0.0, 0.0]])
    env.reset(seed=0, options={"state": state})
    _, rewards, terms, truncs, infos = env.step({"ego": 0, "ball_1": np.zeros(2), "ball_2": np.zeros(2)})
    assert rewards == {"ego": -1.0, "ball_1": 1.0, "ball_2": 0.0}
    assert infos["ego"]["contacts"] == 1
    assert infos["ball_1"]["touched_ego"] and not infos["ball_2"]["touched_ego"]
    assert not any(terms.values()) and not any(truncs.values())
    assert env.state().shape == (3, 4) and env.state_space.contains(env.state())
