"""The Farama ecosystem's conventions (issue 13, section 2): envs pickle, reset's info
has step's keys, agent-centric and flat observations, consistent action spaces."""

import copy
import pickle
import warnings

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


# ---------------------------------------------------------------- flat observations
def test_gym_flat_observation_is_the_state_rows_concatenated():
    flat, state = gym.make("Billiards-AvoidCrowded-v1", observation_type="flat"), gym.make("Billiards-AvoidCrowded-v1")
    assert flat.observation_space.shape == (24,) and flat.observation_space.dtype == np.float32
    np.testing.assert_array_equal(flat.observation_space.low, state.observation_space.low.ravel())
    np.testing.assert_array_equal(flat.observation_space.high, state.observation_space.high.ravel())
    f, _ = flat.reset(seed=4)
    s, _ = state.reset(seed=4)
    np.testing.assert_array_equal(f, s.ravel())
    for a in gym_actions(flat, 10):
        np.testing.assert_array_equal(flat.step(a)[0], state.step(a)[0].ravel())


@pytest.mark.parametrize("env_id", ["Billiards-Avoid-v1", "Billiards-AvoidDiscrete-v1", "Billiards-Billiards-v0"])
def test_flat_passes_the_checkers_without_the_shape_warning(env_id):
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    gym_check_env(gym.make(env_id, observation_type="flat").unwrapped)
    with pytest.warns(UserWarning, match="unconventional shape"):  # what flat is for
        sb3_check_env(gym.make(env_id).unwrapped, warn=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(gym.make(env_id, observation_type="flat").unwrapped, warn=True)
    # none about the observation; the [-2, 2] action box of the paper is still advised against
    assert [str(w.message) for w in caught if "action space" not in str(w.message)] == []


def test_sb3_mlp_policy_trains_on_flat():
    from stable_baselines3 import PPO

    env = gym.make("Billiards-Avoid-v1", observation_type="flat")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, device="cpu", seed=0).learn(128)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)


@pytest.mark.parametrize("view", ["global", "agent"])
def test_pettingzoo_flat_passes_the_checkers(view):
    from pettingzoo.test import api_test, parallel_api_test

    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*graphical observation.*")  # (n, 4) draws it
        parallel_api_test(billiards_v1.parallel_env(observation_type="flat", observation_view=view), num_cycles=100)
        api_test(billiards_v1.env(preset="avoid-discrete", observation_type="flat", observation_view=view),
                 num_cycles=100)
    env, ref = billiards_v1.parallel_env(observation_type="flat", observation_view=view), \
        billiards_v1.parallel_env(observation_view=view)
    obs, ref_obs = env.reset(seed=2)[0], ref.reset(seed=2)[0]
    for agent in env.possible_agents:
        assert env.observation_space(agent).shape == (12,)
        np.testing.assert_array_equal(obs[agent], ref_obs[agent].ravel())


# ---------------------------------------------------------------- agent-centric view
def test_global_view_is_the_default_and_unchanged():
    default, explicit = billiards_v1.parallel_env(), billiards_v1.parallel_env(observation_view="global")
    assert default.observation_view == "global"
    for env in (default, explicit):
        obs, _ = env.reset(seed=6)
        for agent in env.possible_agents:  # every agent: the whole state, ball i in row i
            np.testing.assert_array_equal(obs[agent], env.state())


@pytest.mark.parametrize("observation_type", ["state", "flat", "both"])
def test_agent_view_puts_the_agent_first(observation_type):
    env = billiards_v1.parallel_env(preset="avoid-crowded", observation_view="agent", observation_type=observation_type)
    obs, _ = env.reset(seed=1)
    for acts in parallel_actions(env, 3):
        obs, *_ = env.step(acts)
    state = env.state()
    n = len(env.possible_agents)
    for i, agent in enumerate(env.possible_agents):
        o = obs[agent]["state"] if observation_type == "both" else obs[agent]
        rows = o.reshape(n, 4)
        order = [i] + [j for j in range(n) if j != i]  # own row, then the others in ball order
        np.testing.assert_array_equal(rows, state[order])
        assert env.observation_space(agent).contains(obs[agent])
        if i > 0:
            np.testing.assert_array_equal(rows[1], state[0])  # a ball sees the ego second


def test_agent_view_pixels_draw_the_agent_red():
    from billiards_env.render import draw

    env = billiards_v1.parallel_env(observation_view="agent", observation_type="pixels", image_size=48)
    obs, _ = env.reset(seed=0, options={"state": np.array([[2.0, 2.0, 0, 0], [5.0, 5.0, 0, 0], [8.0, 8.0, 0, 0]])})
    state = env.state()
    for i, agent in enumerate(env.possible_agents):
        rows, cols = np.nonzero((obs[agent][..., 0] > 200) & (obs[agent][..., 1] < 50) & (obs[agent][..., 2] < 50))
        # red blob centre, in box units (row 0 is the top of the box)
        x = (cols.mean() + 0.5) * 10 / 48
        y = 10 - (rows.mean() + 0.5) * 10 / 48
        np.testing.assert_allclose([x, y], state[i, :2], atol=0.3)
        order = [i] + [j for j in range(3) if j != i]
        np.testing.assert_array_equal(obs[agent], draw(state[order, :2], env.config.radius, env.config.size, 48))


def test_a_shared_policy_tells_the_agents_apart_only_in_the_agent_view():
    """One policy for every ball (parameter sharing): in the global view each agent gets
    the same input and so the same action; in the agent view each gets its own ball
    first, and a shared 'steer toward the second row' policy makes every ball chase the ego."""

    def shared_policy(obs):  # toward the second row's ball, from the first row's
        rows = obs.reshape(-1, 4)
        d = rows[1, :2] - rows[0, :2]
        return (d / np.linalg.norm(d)).astype(np.float32)

    start = np.array([[5.0, 5.0, 0, 0], [2.0, 2.0, 0, 0], [8.0, 3.0, 0, 0]])
    for view in ("global", "agent"):
        env = billiards_v1.parallel_env(preset="billiards", observation_view=view, observation_type="flat")
        obs, _ = env.reset(seed=0, options={"state": start})
        actions = {a: shared_policy(obs[a]) for a in env.agents}
        distinct = {tuple(np.round(a, 6)) for a in actions.values()}
        assert len(distinct) == (3 if view == "agent" else 1)
        if view == "agent":
            for _ in range(5):
                obs, *_ = env.step({a: shared_policy(obs[a]) for a in env.agents})
            dist = np.linalg.norm(env.state()[1:, :2] - env.state()[0, :2], axis=1)
            assert (dist < np.linalg.norm(start[1:, :2] - start[0, :2], axis=1)).all()


def test_bad_observation_view_and_shared_action_space_are_refused():
    with pytest.raises(ValueError, match="observation_view"):
        billiards_v1.parallel_env(observation_view="ego")
    with pytest.raises(ValueError, match="shared_action_space"):
        billiards_v1.parallel_env(shared_action_space="yes")
    with pytest.raises(ValueError, match="observation_type"):
        BilliardsEnv(observation_type="flattened")


# ---------------------------------------------------------------- consistent action spaces
@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete", "avoid-crowded", "billiards"])
def test_shared_action_space_gives_every_agent_the_ego_space(preset):
    from pettingzoo.test import api_test, parallel_api_test

    env = billiards_v1.parallel_env(preset=preset, shared_action_space=True)
    spaces = [env.action_space(a) for a in env.possible_agents]
    assert all(s == spaces[0] for s in spaces)
    assert spaces[0] == billiards_v1.parallel_env(preset=preset).action_space("ego")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="Agents have different action space sizes")
        parallel_api_test(env, num_cycles=50)
        api_test(billiards_v1.env(preset=preset, shared_action_space=True), num_cycles=50)


def step_one_ball(action, **kw):
    env = billiards_v1.parallel_env(shared_action_space=True, **kw)
    start = np.array([[2.0, 2.0, 0, 0], [5.0, 5.0, 0, 0], [8.0, 8.0, 0, 0]])
    env.reset(seed=0, options={"state": start})
    ego = env.action_space("ego")
    idle = 0 if isinstance(ego, gym.spaces.Discrete) else np.zeros(2, np.float32)
    env.step({"ego": idle, "ball_1": action, "ball_2": idle})
    return env.state()[1, 2:]


def test_shared_action_space_maps_onto_the_balls_acceleration():
    # continuous: Box(-2, 2) / 2 -> the ball's [-1, 1]; velocity += 0.2 * a
    np.testing.assert_allclose(step_one_ball(np.array([2.0, -1.0], np.float32)), [0.2, -0.1], atol=1e-6)
    # discrete: k -> the unit direction DISCRETE_DIRECTIONS[k]
    np.testing.assert_allclose(step_one_ball(1, preset="avoid-discrete"), [0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(step_one_ball(6, preset="avoid-discrete"), [-0.2 / np.sqrt(2)] * 2, atol=1e-6)
    np.testing.assert_allclose(step_one_ball(0, preset="avoid-discrete"), [0.0, 0.0], atol=1e-6)
    from billiards_env import InvalidActionError

    with pytest.raises(InvalidActionError):
        step_one_ball(np.zeros(2, np.float32), preset="avoid-discrete")  # a vector where a Discrete is due
    aec = billiards_v1.env(preset="avoid-discrete", shared_action_space=True)
    aec.reset(seed=0)
    aec.step(3)  # ego
    with pytest.raises(InvalidActionError):
        aec.step(9)  # ball_1, out of Discrete(9): refused at its own turn
    aec.step(2)


def test_supersuit_parameter_sharing():
    """SuperSuit's vector env (one policy for all agents) refuses the avoidance presets'
    native spaces; ``shared_action_space=True``, or ``pad_action_space_v0`` on the
    continuous ones, gives it consistent spaces, and SB3 trains through it."""
    ss = pytest.importorskip("supersuit")
    from stable_baselines3 import PPO

    with pytest.raises(AssertionError, match="action spaces not consistent"):
        ss.pettingzoo_env_to_vec_env_v1(billiards_v1.parallel_env(observation_type="flat"))
    padded = ss.pad_action_space_v0(billiards_v1.parallel_env(observation_type="flat"))
    assert padded.action_space("ball_1") == padded.action_space("ego") == gym.spaces.Box(-2, 2, (2,), np.float32)
    obs, _ = ss.pettingzoo_env_to_vec_env_v1(padded).reset(seed=0)
    assert obs.shape == (3, 12)
    # agent_indicator_v0 appends a one-hot of the agent (shared policies that need its identity)
    marked = ss.agent_indicator_v0(billiards_v1.parallel_env(observation_type="flat", observation_view="agent"))
    assert marked.observation_space("ego").shape == (15,)
    for preset in ("avoid-continuous", "avoid-discrete"):
        env = billiards_v1.parallel_env(preset=preset, observation_type="flat", observation_view="agent",
                                        shared_action_space=True)
        venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 2, num_cpus=0,
                                     base_class="stable_baselines3")
        assert venv.num_envs == 6 and venv.observation_space.shape == (12,)
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)
            PPO("MlpPolicy", venv, n_steps=16, batch_size=48, n_epochs=1, device="cpu").learn(96)  # no seed=: SuperSuit's vec env has no seed()
        venv.close()
