"""The two ego contact rules: "stove" is STOVE's rule bit for bit (the v0 envs),
"elastic" never lets a ball sink into the ego or lock it (the v1 envs)."""

import gymnasium as gym
import numpy as np
import pytest

import billiards_env
from billiards_env import World, billiards_v0, billiards_v1, get_config
from billiards_env.calibration import contact_stats

CONTROLLED = ("avoid-continuous", "avoid-discrete", "avoid-crowded")

# Final states after 300 steps of seeded random actions from fixed starts, computed
# with the code before the contact_rule field existed (commit 15e61b8).
GOLDEN = {
    "avoid-continuous": (
        [[5.0, 5.0, 0.0, 0.0], [6.9, 5.3, -0.3, 0.05], [3.0, 7.0, 0.1, -0.2]],
        103,
        [[4.495550219667579, 3.728481889797237, 0.4585290412021401, -1.1485420235429358],
         [7.817609755371466, 1.8306758788186432, -0.24400507825928772, 0.09748748551915624],
         [1.3514596872723421, 4.591348786431171, 0.02046953220646186, 0.2702567486707429]],
    ),
    "avoid-discrete": (
        [[5.0, 5.0, 0.0, 0.0], [5.2, 7.05, 0.02, -0.35], [7.5, 3.0, -0.2, 0.1]],
        14,
        [[7.639843281672906, 2.948085712099503, 0.42426406871192845, -0.42426406871192845],
         [3.250902979685178, 4.5567500584769185, -0.09171484514454639, 0.35017012319237006],
         [1.357300734313995, 2.007886279555767, -0.06128715635173827, 0.1952259113690335]],
    ),
}


def one_substep_of_travel(cfg):
    """The most the ego and a ball can close in on each other in one substep."""
    ego = cfg.action_force if cfg.action_mode == "discrete" else cfg.ego_max_speed
    return (ego + cfg.ball_max_speed) / cfg.substeps


@pytest.mark.parametrize("preset", sorted(GOLDEN))
def test_stove_rule_is_unchanged_bit_for_bit(preset):
    start, touches, final = GOLDEN[preset]
    cfg = get_config(preset)
    assert cfg.contact_rule == "stove"
    world = World(cfg)
    world.set_state(np.array(start))
    rng = np.random.default_rng(7)
    total = 0
    for _ in range(300):
        action = int(rng.integers(9)) if cfg.action_mode == "discrete" else rng.uniform(-2, 2, 2)
        total += world.step(action)
    assert total == touches
    assert world.get_state().tolist() == final


def ball_inside_the_ego(rule, steps=50):
    """A ball overlapping the ego by 0.3 and drifting; the ego is told to stay."""
    world = World(get_config("avoid-discrete", contact_rule=rule))
    world.set_state(np.array([[5.0, 5.0, 0.0, 0.0], [6.7, 5.0, 0.1, 0.05], [2.0, 8.0, 0.0, 0.1]]))
    contacts, gaps = [], []
    for _ in range(steps):
        contacts.append(world.step(0))
        s = world.get_state()
        gaps.append(np.hypot(*(s[1, :2] - s[0, :2])))
    return np.array(contacts), np.array(gaps)


def test_stove_rule_keeps_a_ball_inside_the_ego():
    contacts, gaps = ball_inside_the_ego("stove")
    assert contacts.all()  # locked: a contact at every step
    assert gaps.max() < 2.0


def test_elastic_rule_lets_a_ball_inside_the_ego_leave():
    contacts, gaps = ball_inside_the_ego("elastic")
    assert contacts[:2].sum() >= 1 and contacts[5:].sum() == 0
    assert gaps[-1] > 2.0
    assert np.all(np.diff(gaps[:5]) > 0)  # it moves straight out


@pytest.mark.parametrize("preset", CONTROLLED)
def test_elastic_ego_stops_before_a_ball(preset):
    """The ego heading straight at a resting ball stops short of it (the first substep
    of a step is checked too), and the ball is not pushed."""
    cfg = get_config(preset, contact_rule="elastic")
    world = World(cfg)
    n = cfg.n_balls
    state = np.zeros((n, 4))
    state[0, :2] = (5.0, 5.0)
    state[1, :2] = (7.0 + 1e-3, 5.0)
    for i in range(2, n):
        state[i, :2] = (1.5 + 1.2 * (i - 2), 8.5)
    world.set_state(state)
    action = 1 if cfg.action_mode == "discrete" else np.array([2.0, 0.0])
    for _ in range(5):
        touched = world.step(action)
        s = world.get_state()
        assert np.hypot(*(s[1, :2] - s[0, :2])) >= 2.0
    assert touched == 1
    assert s[1].tolist() == [7.0 + 1e-3, 5.0, 0.0, 0.0]


def stress(preset, actions, episodes, steps):
    stats = contact_stats(preset, "elastic", episodes=episodes, steps=steps, actions=actions, seed=3)
    bound = one_substep_of_travel(get_config(preset))
    assert stats.max_overlap <= bound, stats
    # a stopped ego is never held by one ball for more than a handful of steps
    # (100,000 steps measured 16 at most; under "stove" runs last thousands of steps)
    assert stats.longest_same_ball_run <= 25, stats
    return stats


@pytest.mark.parametrize("actions", ["random", "extreme"])
@pytest.mark.parametrize("preset", CONTROLLED)
def test_elastic_rule_under_random_and_extreme_actions(preset, actions):
    stress(preset, actions, episodes=2, steps=5000)


@pytest.mark.slow
@pytest.mark.parametrize("actions", ["random", "extreme"])
@pytest.mark.parametrize("preset", CONTROLLED)
def test_elastic_rule_100k_steps(preset, actions):
    stress(preset, actions, episodes=10, steps=10_000)


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-crowded"])
def test_stove_rule_locks_under_the_same_stress(preset):
    """The stress test above can fail: STOVE's rule fails it (measured: overlaps of
    0.5 and contacts with one ball lasting over 1,000 steps)."""
    stats = contact_stats(preset, "stove", episodes=2, steps=5000, actions="random", seed=3)
    assert stats.max_overlap > 0.1 and stats.longest_same_ball_run > 25


def test_v0_ids_use_stove_v1_ids_use_elastic():
    for env_id in billiards_env.GYM_IDS:
        assert gym.make(env_id).unwrapped.config.contact_rule == "stove"
    assert set(billiards_env.GYM_IDS_V1) == {"Billiards-Avoid-v1", "Billiards-AvoidDiscrete-v1",
                                             "Billiards-AvoidCrowded-v1"}
    for env_id, preset in billiards_env.GYM_IDS_V1.items():
        env = gym.make(env_id)
        assert env.unwrapped.config == get_config(preset, contact_rule="elastic")
        assert env.spec.max_episode_steps == 100
    assert gym.make("Billiards-Avoid-v1", contact_rule="stove").unwrapped.config.contact_rule == "stove"


def test_pettingzoo_v1_uses_elastic():
    assert billiards_v0.parallel_env(preset="avoid-discrete").config.contact_rule == "stove"
    env = billiards_v1.parallel_env(preset="avoid-discrete")
    assert env.config.contact_rule == "elastic"
    assert env.metadata["name"] == "billiards_v1"
    assert billiards_v1.env(preset="avoid-crowded").unwrapped.config.contact_rule == "elastic"
    # a config is taken as it is
    assert billiards_v1.parallel_env(preset=get_config("avoid-discrete")).config.contact_rule == "stove"


def test_version_history_in_every_env_docstring():
    from billiards_env import BilliardsEnv, BilliardsParallelEnv

    for cls in (BilliardsEnv, BilliardsParallelEnv):
        doc = cls.__doc__
        assert "## Version History" in doc
        assert "v1" in doc.split("## Version History")[1] and "v0" in doc.split("## Version History")[1]
