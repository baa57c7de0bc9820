"""CEM, MCTS and the policies."""

import numpy as np
import pytest

from billiards_env import get_config
from gnn_agent import SimulatorModel
from gnn_agent.evaluation import run_episodes
from gnn_agent.models import one_hot
from gnn_agent.planning import (
    ActionSpec,
    CEMConfig,
    CEMPlanner,
    MCTSConfig,
    MCTSPlanner,
    avoidance_cost,
    colored_noise,
    sequence_cost,
)
from gnn_agent.policies import MPCPolicy, RandomPolicy


class ToyModel:
    """'Contact probability' of a step = squared distance of the action to a target, capped at 1.
    Sequences whose first action has x > nan_above roll out to NaN."""

    any_n = True

    def __init__(self, target=(0.7, -1.2), nan_above=None):
        self.config = get_config("avoid-continuous")
        self.target = np.array(target)
        self.nan_above = nan_above
        self.calls = 0

    @property
    def action_dim(self):
        return 2

    def rollout(self, states, actions):
        self.calls += 1
        b, h, _ = actions.shape
        p = np.minimum(((actions - self.target) ** 2).sum(-1) / 4, 1.0)
        if self.nan_above is not None:
            p[actions[:, 0, 0] > self.nan_above] = np.nan
        return np.repeat(states[:, None], h, axis=1), p

    def predict(self, state, action):
        s, p = self.rollout(state[None], np.asarray(action)[None, None])
        return s[0, 0], float(p[0, 0])


STATES = np.zeros((3, 3, 4))


def test_cem_finds_the_optimum_of_a_quadratic():
    model = ToyModel()
    planner = CEMPlanner(model, CEMConfig(horizon=3, population=200, elites=20, iterations=8, init_std=0.7), seed=0)
    action = planner.plan(STATES)
    np.testing.assert_allclose(action, np.tile(model.target, (3, 1)), atol=0.08)
    assert model.calls == 8  # one batched model call per iteration for all 3 environments
    np.testing.assert_allclose(planner.last_mean, np.broadcast_to(model.target, (3, 3, 2)), atol=0.05)
    assert (planner.last_cost < 1e-3).all()


def test_nan_rollouts_rank_worst():
    costs = sequence_cost(np.array([[0.1, np.nan], [0.9, 0.9], [np.inf, 0.0]]), 1.0)
    assert costs[0] == np.inf and costs[2] == np.inf and costs[1] == pytest.approx(1.8)
    # the optimum (x = 0.7) lies where rollouts are NaN: the planner must stay below x = 0.2
    model = ToyModel(target=(0.7, 0.0), nan_above=0.2)
    action = CEMPlanner(model, CEMConfig(horizon=3, population=100, elites=10, iterations=4), seed=1).plan(STATES)
    assert (action[:, 0] <= 0.2).all()
    assert (action[:, 0] > -0.3).all()  # and still as close to the optimum as it is allowed


def test_warm_start_shifts_the_plan():
    planner = CEMPlanner(ToyModel(), CEMConfig(horizon=4, population=50, elites=5, iterations=2), seed=0)
    planner.plan(STATES)
    np.testing.assert_array_equal(planner._mean[:, :-1], planner.last_mean[:, 1:])
    np.testing.assert_array_equal(planner._mean[:, -1], 0.0)  # the new last step starts from the prior
    kept = planner._elites
    assert kept.shape == (3, 2, 4, 2)  # 30 % of 5 elites, shifted
    np.testing.assert_array_equal(kept[:, :, -1], 0.0)
    planner.reset()
    assert planner._mean is None


def test_colored_noise_is_smoother_with_larger_beta():
    rng = np.random.default_rng(0)
    white, pink = colored_noise(0, (2000, 16), rng), colored_noise(2.0, (2000, 16), rng)
    def lag1(x):
        return np.mean(x[:, 1:] * x[:, :-1])
    assert abs(lag1(white)) < 0.05 and lag1(pink) > 0.5
    assert pink.std() == pytest.approx(1.0, abs=0.05)


def test_discrete_cem_samples_valid_one_hot_actions():
    model = SimulatorModel("avoid-discrete")
    planner = CEMPlanner(model, CEMConfig(horizon=3, population=16, elites=4, iterations=2), seed=0)
    world = model.world
    states = np.stack([world.sample_initial_state(np.random.default_rng(i)) for i in range(2)])
    action = planner.plan(states)
    assert action.shape == (2, 9) and set(np.unique(action)) <= {0.0, 1.0} and (action.sum(-1) == 1).all()


def test_mcts_prefers_the_obviously_safe_action():
    # ball_1 rushes at the ego from the right; only moving left (-x) avoids it
    state = np.array([[5.0, 5.0, 0.0, 0.0], [7.3, 5.0, -0.5, 0.0], [8.5, 1.5, 0.0, 0.0]])
    model = SimulatorModel("avoid-discrete")
    safe = [a for a in range(9) if model.rollout(state[None], one_hot(np.full((1, 3), a)))[1].sum() == 0]
    assert safe and set(safe) <= {4, 6, 7}
    planner = MCTSPlanner(model, MCTSConfig(expansions=30, depth=3, rollout_steps=3), seed=0)
    for seed in range(3):
        planner.rng = np.random.default_rng(seed)
        choice = int(planner.plan(state[None]).argmax())
        assert choice in safe, (choice, safe)


def test_mcts_rejects_continuous_models():
    with pytest.raises(ValueError, match="discrete"):
        MCTSPlanner(SimulatorModel("avoid-continuous"))


def test_policy_api():
    cont = MPCPolicy(SimulatorModel("avoid-continuous"), "cem", horizon=3, population=8, elites=2, iterations=1)
    obs = np.array([[5.0, 5.0, 0, 0], [2, 2, 0.1, 0.1], [8, 8, -0.1, 0]], dtype=np.float32)
    action, state = cont.predict(obs, deterministic=True)
    assert action.shape == (2,) and action.dtype == np.float32 and state is None
    batch, _ = cont.predict(np.stack([obs, obs]))
    assert batch.shape == (2, 2)
    disc = MPCPolicy(SimulatorModel("avoid-discrete"), "mcts", expansions=5, depth=2, rollout_steps=2)
    a, _ = disc.predict(obs)
    assert isinstance(a, int) and 0 <= a < 9
    b, _ = disc.predict(np.stack([obs, obs, obs]))
    assert b.shape == (3,) and b.dtype == np.int64
    disc.reset()
    with pytest.raises(ValueError, match="state observations"):
        cont.predict(np.zeros((32, 32, 3)))
    with pytest.raises(ValueError, match="planner must be"):
        MPCPolicy(SimulatorModel("avoid-discrete"), "beam")
    rand = RandomPolicy(__import__("gymnasium").spaces.Discrete(9), seed=0)
    assert 0 <= rand.predict(obs)[0] < 9 and rand.predict(np.stack([obs] * 4))[0].shape == (4,)


def test_mpc_on_the_true_model_beats_random():
    preset = "avoid-continuous"
    space = __import__("billiards_env").adapters.ego_action_space(get_config(preset))
    mpc = MPCPolicy(SimulatorModel(preset), "cem", horizon=6, population=24, elites=4, iterations=1)
    r_mpc = run_episodes(mpc, preset, 4, seed=100, batch=4, steps=50)
    r_rand = run_episodes(RandomPolicy(space, seed=0), preset, 4, seed=100, batch=4, steps=50)
    hits_mpc, hits_rand = r_mpc.rates.sum() * 50, r_rand.rates.sum() * 50
    # 200 steps each: random collides in about 19 % of them; a two-proportion z-test at z > 4
    p1, p2 = hits_rand / 200, hits_mpc / 200
    pooled = (hits_rand + hits_mpc) / 400
    z = (p1 - p2) / np.sqrt(pooled * (1 - pooled) * 2 / 200)
    assert z > 4, (hits_rand, hits_mpc)
    assert r_mpc.latencies.shape == (50,) and r_mpc.batch == 4


def test_planners_optimize_the_cost_function_they_are_given():
    """Another objective plans without touching the planners: here, CEM reaches for a target
    position of the ego in the predicted states instead of avoiding contacts."""
    model = SimulatorModel("avoid-continuous")
    state = np.array([[5.0, 5.0, 0.0, 0.0], [1.5, 8.5, 0.0, 0.0], [8.5, 8.5, 0.0, 0.0]])

    def reach(states, p_contact):  # distance of the ego to (8, 2) after each step
        return np.linalg.norm(states[..., 0, :2] - [8.0, 2.0], axis=-1)

    planner = CEMPlanner(model, CEMConfig(horizon=3, population=32, elites=4, iterations=3), seed=0, cost=reach)
    action = planner.plan(state[None])[0]
    assert action[0] > 1.0 and action[1] < -1.0  # accelerates toward the target's corner
    assert np.array_equal(avoidance_cost(np.zeros((2, 3, 3, 4)), np.full((2, 3), 0.25)), np.full((2, 3), 0.25))
    # MCTS likewise: with a cost that rewards contacts it picks an action that hits ball_1
    rush = np.array([[5.0, 5.0, 0.0, 0.0], [7.3, 5.0, -0.5, 0.0], [8.5, 1.5, 0.0, 0.0]])
    mcts = MCTSPlanner(SimulatorModel("avoid-discrete"), MCTSConfig(expansions=30, depth=2, rollout_steps=0), seed=0,
                       cost=lambda states, p: 1.0 - p)
    hit = SimulatorModel("avoid-discrete").rollout(rush[None], mcts.plan(rush[None])[:, None])[1][0, 0]
    assert hit == 1.0


def test_planners_search_the_action_spec_they_are_given():
    model = ToyModel(target=(0.7, -1.2))
    spec = ActionSpec(discrete=False, dim=2, bound=0.5)  # a smaller box than the model's env allows
    cfg = CEMConfig(horizon=3, population=100, elites=10, iterations=4)
    action = CEMPlanner(model, cfg, seed=0, action_spec=spec).plan(STATES)
    assert np.abs(action).max() <= 0.5 and action[:, 1].mean() < -0.3  # as near the target as the box allows
    assert (CEMPlanner(model, cfg, seed=0).plan(STATES)[:, 1] < -0.5).any()  # the model's own box is larger
    assert ActionSpec.of(get_config("avoid-discrete")) == ActionSpec(discrete=True, dim=9)
    with pytest.raises(ValueError, match="discrete"):
        MCTSPlanner(SimulatorModel("avoid-discrete"), action_spec=spec)


def test_leaf_parallel_mcts_keeps_the_budget_and_finds_the_safe_action():
    state = np.array([[5.0, 5.0, 0.0, 0.0], [7.3, 5.0, -0.5, 0.0], [8.5, 1.5, 0.0, 0.0]])
    model = SimulatorModel("avoid-discrete")
    safe = [a for a in range(9) if model.rollout(state[None], one_hot(np.full((1, 3), a)))[1].sum() == 0]
    calls = []

    class Counting:
        def __init__(self, inner):
            self.inner, self.action_dim, self.config, self.any_n = inner, inner.action_dim, inner.config, False

        def rollout(self, states, actions):
            calls.append(len(states))
            return self.inner.rollout(states, actions)

    for leaves in (1, 6):
        calls.clear()
        planner = MCTSPlanner(Counting(model), MCTSConfig(expansions=30, depth=3, rollout_steps=3, leaves=leaves),
                              seed=0)
        choice = int(planner.plan(np.stack([state, state])).argmax(-1)[0])
        assert choice in safe, (leaves, choice, safe)
        expanded = sum(calls[0::2]) // 9  # every other call expands leaves (9 children each), the rest roll out
        assert expanded <= 2 * 30  # two trees, at most 30 leaves each
        if leaves == 1:  # one leaf per tree per call pair (none when both trees sit at the depth limit)
            assert set(calls) <= {9, 18} and len(calls) <= 2 * 30 and expanded >= 2 * 25
        else:
            assert len(calls) < 2 * 30 / 3  # far fewer sequential calls
            assert max(calls) > 18 and expanded >= 2 * 20  # batches of leaves; most of the budget is used
    with pytest.raises(ValueError, match="leaves"):
        MCTSConfig(leaves=0).validate()
