"""The Farama ecosystem's conventions (issue 13, section 2): envs pickle, reset's info
has step's keys, agent-centric and flat observations, consistent action spaces."""

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

import billiards_env  # noqa: F401  (registers the ids)
from billiards_env import BilliardsEnv, billiards_v0, billiards_v1


def assert_same(a, b):
    """Equal observations / infos, arrays compared bit for bit, dicts recursively."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, tuple | list):
        assert isinstance(b, tuple | list) and len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


# ---------------------------------------------------------------- pickling
GYM_FACTORIES = {
    "class-state": lambda: BilliardsEnv(),
    "class-both": lambda: BilliardsEnv("avoid-discrete", observation_type="both"),
    "class-chaser": lambda: BilliardsEnv(ball_policy="random"),
    "make-v0": lambda: gym.make("Billiards-AvoidDiscrete-v0"),
    "make-v1": lambda: gym.make("Billiards-Avoid-v1"),
    "make-gravity": lambda: gym.make("Billiards-Gravity-v0"),
}
PARALLEL_FACTORIES = {
    "v0": lambda: billiards_v0.parallel_env(preset="avoid-continuous"),
    "v1": lambda: billiards_v1.parallel_env(preset="avoid-discrete"),
    "v0-pixels": lambda: billiards_v0.parallel_env(preset="billiards", observation_type="pixels"),
}
AEC_FACTORIES = {
    "v0": lambda: billiards_v0.env(preset="avoid-discrete"),
    "v1": lambda: billiards_v1.env(preset="avoid-continuous"),
}


def gym_actions(env, n, seed=0):
    env.action_space.seed(seed)
    return [env.action_space.sample() for _ in range(n)]


@pytest.mark.parametrize("name", sorted(GYM_FACTORIES))
def test_gym_env_pickles_and_resets_alike(name):
    env = GYM_FACTORIES[name]()
    clone = pickle.loads(pickle.dumps(env))
    assert_same(env.reset(seed=5), clone.reset(seed=5))
    for a in gym_actions(env, 20):
        assert_same(env.step(a), clone.step(a))


@pytest.mark.parametrize("name", sorted(GYM_FACTORIES))
def test_stepped_gym_env_pickles_with_its_episode(name):
    """A copy taken mid-episode goes on exactly as the original (world, RNG of the
    scripted balls, step counter of TimeLimit), by pickle and by deepcopy."""
    env = GYM_FACTORIES[name]()
    env.reset(seed=1)
    actions = gym_actions(env, 100, seed=2)
    for a in actions[:40]:
        env.step(a)
    clones = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    for a in actions[40:]:
        out = env.step(a)
        for clone in clones:
            assert_same(out, clone.step(a))
    if hasattr(env, "spec") and env.spec is not None and env.spec.max_episode_steps:
        assert out[3]  # truncated at 100 in the original and in the copies alike
    # a copy of a stepped env resets like a fresh one
    fresh = GYM_FACTORIES[name]()
    assert_same(fresh.reset(seed=9), clones[0].reset(seed=9))


def parallel_actions(env, n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        acts = {}
        for agent in env.possible_agents:
            space = env.action_space(agent)
            acts[agent] = int(rng.integers(space.n)) if isinstance(space, gym.spaces.Discrete) else \
                rng.uniform(space.low, space.high).astype(np.float32)
        out.append(acts)
    return out


@pytest.mark.parametrize("name", sorted(PARALLEL_FACTORIES))
def test_parallel_env_pickles(name):
    env = PARALLEL_FACTORIES[name]()
    clone = pickle.loads(pickle.dumps(env))
    assert_same(env.reset(seed=5), clone.reset(seed=5))
    actions = parallel_actions(env, 100)
    for acts in actions[:30]:
        assert_same(env.step(acts), clone.step(acts))
    mid = pickle.loads(pickle.dumps(env))  # stepped: carries its episode
    assert mid.agents == env.agents and mid.num_cycles == 30
    for acts in actions[30:]:
        assert_same(env.step(acts), mid.step(acts))
    assert env.agents == mid.agents == []  # both truncated at max_cycles
    assert_same(env.state(), mid.state())


@pytest.mark.parametrize("name", sorted(AEC_FACTORIES))
def test_aec_env_pickles(name):
    env = AEC_FACTORIES[name]()
    env.reset(seed=3)
    actions = iter(parallel_actions(env.unwrapped, 200, seed=4))
    acts = {}

    def turn(e):
        agent = e.agent_selection
        obs, reward, term, trunc, info = e.last()
        e.step(None if term or trunc else acts[agent])
        return agent, obs, reward, term, trunc, info

    for i in range(3 * 25 + 1):  # stop mid-cycle: the copy must keep the stored actions
        if i % 3 == 0:
            acts = next(actions)
        turn(env)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.agent_selection == env.agent_selection
    for i in range(3 * 25 + 1, 3 * 60):
        if i % 3 == 0:
            acts = next(actions)
        assert_same(turn(env), turn(clone))
    fresh = AEC_FACTORIES[name]()
    fresh.reset(seed=8)
    clone.reset(seed=8)
    assert_same(fresh.observe("ego"), clone.observe("ego"))


def test_env_with_an_open_window_pickles_without_it():
    env = BilliardsEnv(render_mode="human")
    env.reset(seed=0)  # opens the (dummy) pygame window
    assert env._renderer._viewer is not None
    clone = pickle.loads(pickle.dumps(env))
    assert clone._renderer._viewer is None and env._renderer._viewer is not None
    a = env.action_space.sample()
    assert_same(env.step(a), clone.step(a))  # the copy opens its own window
    assert clone._renderer._viewer is not None
    clone.close()
    env.close()


def test_async_vector_env_steps():
    """Gymnasium's async vector env (subprocesses) builds and steps the ids."""
    envs = gym.make_vec("Billiards-Avoid-v1", num_envs=2, vectorization_mode="async")
    try:
        obs, info = envs.reset(seed=0)
        assert obs.shape == (2, 3, 4)
        obs, *_ = envs.step(envs.action_space.sample())
        assert obs.shape == (2, 3, 4)
    finally:
        envs.close()


# ---------------------------------------------------------------- reset info
def test_gym_reset_info_has_the_step_keys():
    env = gym.make("Billiards-Avoid-v1")
    _, reset_info = env.reset(seed=0)
    _, _, _, _, step_info = env.step(env.action_space.sample())
    assert reset_info == {"contacts": 0}
    assert reset_info.keys() == step_info.keys()
    assert type(reset_info["contacts"]) is type(step_info["contacts"]) is int


@pytest.mark.parametrize("make", [billiards_v0.parallel_env, billiards_v1.parallel_env])
def test_parallel_reset_infos_have_the_step_keys(make):
    env = make(preset="avoid-crowded")
    _, reset_infos = env.reset(seed=0)
    _, _, _, _, step_infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert reset_infos.keys() == step_infos.keys() == set(env.possible_agents)
    for agent in env.possible_agents:
        assert reset_infos[agent].keys() == step_infos[agent].keys()
        for key, value in reset_infos[agent].items():
            assert type(value) is type(step_infos[agent][key])
    assert reset_infos["ego"] == {"contacts": 0} and reset_infos["ball_1"] == {"touched_ego": False}


def test_aec_reset_infos_have_the_step_keys():
    env = billiards_v1.env(preset="avoid-discrete")
    env.reset(seed=0)
    at_reset = {a: dict(env.infos[a]) for a in env.agents}
    for _ in env.possible_agents:
        env.step(env.action_space(env.agent_selection).sample())
    for agent in env.possible_agents:
        assert at_reset[agent].keys() == env.infos[agent].keys()


def test_minari_records_infos(tmp_path, monkeypatch):
    """Minari's DataCollector(record_infos=True) refuses an episode whose reset info
    lacks the step keys; with them it stores ``contacts`` for every step."""
    minari = pytest.importorskip("minari")
    pytest.importorskip("jax", reason="DataCollector needs minari[create] (jax)")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = minari.DataCollector(gym.make("Billiards-Avoid-v1", max_episode_steps=12), record_infos=True)
    env.action_space.seed(0)
    for seed in (0, 1):
        env.reset(seed=seed)
        truncated = False
        while not truncated:
            *_, truncated, _ = env.step(env.action_space.sample())
    dataset = env.create_dataset("billiards/avoid/test-v0", algorithm_name="random")
    episodes = list(dataset.iterate_episodes())
    assert len(episodes) == 2
    for ep in episodes:
        assert ep.observations.shape == (13, 3, 4)
        assert ep.infos["contacts"].shape == (13,)  # the reset info and 12 steps
        assert ep.infos["contacts"][0] == 0
        np.testing.assert_array_equal(ep.infos["contacts"][1:] > 0, ep.rewards < 0)
