"""Each kind of bad input raises a clear exception and leaves the world unchanged."""

import numpy as np
import pytest

from billiards_env import (
    BilliardsEnv,
    BilliardsParallelEnv,
    InvalidActionError,
    InvalidConfigError,
    InvalidStateError,
    billiards_v0,
    get_config,
)


def gym_env(preset):
    env = BilliardsEnv(preset)
    env.reset(seed=0)
    return env


def unchanged(env, fn, exc, match):
    before = env.world.get_state()
    with pytest.raises(exc, match=match):
        fn()
    np.testing.assert_array_equal(env.world.get_state(), before)


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(3), r"shape \(2,\)"),
        (np.zeros((1, 2)), r"shape \(2,\)"),
        ([1.0], r"shape \(2,\)"),
        ([[1.0, 2.0], [3.0]], "not an array"),
    ],
)
def test_wrong_shape(action, match):
    env = gym_env("avoid-continuous")
    unchanged(env, lambda: env.step(action), InvalidActionError, match)


@pytest.mark.parametrize("action", [np.array(["a", "b"]), np.array([1 + 2j, 0]), np.array([True, False]), None])
def test_wrong_dtype_continuous(action):
    env = gym_env("avoid-continuous")
    unchanged(env, lambda: env.step(action), InvalidActionError, "real numbers")


@pytest.mark.parametrize("action", [1.5, np.float32(2.0), "3", True, None])
def test_wrong_dtype_discrete(action):
    env = gym_env("avoid-discrete")
    unchanged(env, lambda: env.step(action), InvalidActionError, "integer")


@pytest.mark.parametrize("action", [9, -1, 100])
def test_discrete_out_of_range(action):
    env = gym_env("avoid-discrete")
    unchanged(env, lambda: env.step(action), InvalidActionError, "out of range")


def test_discrete_accepts_numpy_integers_and_sb3_style_arrays():
    env = gym_env("avoid-discrete")
    for action in (3, np.int64(3), np.array(3), np.array([3])):
        env.step(action)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf(bad):
    env = gym_env("avoid-continuous")
    unchanged(env, lambda: env.step(np.array([0.5, bad])), InvalidActionError, "finite")


def test_nan_in_another_balls_action_leaves_the_world_unchanged():
    env = billiards_v0.parallel_env(preset="avoid-continuous")
    env.reset(seed=0)
    actions = {"ego": np.ones(2), "ball_1": np.zeros(2), "ball_2": np.array([np.nan, 0.0])}
    unchanged(env, lambda: env.step(actions), InvalidActionError, "ball_2.*finite")
    assert env.num_cycles == 0


def test_out_of_range_continuous_actions_are_clipped():
    a, b = gym_env("avoid-continuous"), gym_env("avoid-continuous")
    oa, *_ = a.step(np.array([50.0, -50.0]))
    ob, *_ = b.step(np.array([2.0, -2.0]))
    np.testing.assert_array_equal(oa, ob)


def test_unknown_agent():
    env = billiards_v0.parallel_env(preset="avoid-discrete")
    env.reset(seed=0)
    actions = {"ego": 0, "ball_1": np.zeros(2), "ball_2": np.zeros(2), "ball_7": np.zeros(2)}
    unchanged(env, lambda: env.step(actions), KeyError, "unknown agent.*ball_7")
    with pytest.raises(KeyError, match="unknown agent"):
        env.action_space("referee")


def test_missing_agent():
    env = billiards_v0.parallel_env(preset="avoid-discrete")
    env.reset(seed=0)
    unchanged(env, lambda: env.step({"ego": 0, "ball_1": np.zeros(2)}), KeyError, "missing action.*ball_2")


def test_actions_must_be_a_dict():
    env = billiards_v0.parallel_env(preset="avoid-discrete")
    env.reset(seed=0)
    unchanged(env, lambda: env.step([0, 0, 0]), TypeError, "dict")


def test_step_after_the_episode_ended():
    env = billiards_v0.parallel_env(preset="avoid-discrete", max_cycles=3)
    env.reset(seed=0)
    for _ in range(3):
        env.step({a: env.action_space(a).sample() for a in env.agents})
    assert env.agents == []
    unchanged(env, lambda: env.step({"ego": 0}), RuntimeError, "episode ended")


def test_step_before_reset():
    with pytest.raises(RuntimeError, match="reset"):
        BilliardsEnv().step(np.zeros(2))
    with pytest.raises(RuntimeError, match="reset"):
        BilliardsParallelEnv().step({})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"preset": "snooker"}, "unknown preset"),
        ({"radius": -1.0}, "radius"),
        ({"radius": 3.0}, "radius"),
        ({"n_balls": 0}, "n_balls"),
        ({"n_balls": 2.5}, "n_balls"),
        ({"n_balls": 40}, "n_balls"),
        ({"substeps": 0}, "substeps"),
        ({"size": float("nan")}, "size"),
        ({"action_mode": "joystick"}, "action_mode"),
        ({"mode": "snooker"}, "mode"),
        ({"gravity": -1.0}, "gravity"),
        ({"n_balls": 12}, "do not fit"),
        ({"max_speed": 1.0}, "max_speed"),
        ({"friction": 0.1}, "unknown config field"),
    ],
)
def test_invalid_config(kwargs, match):
    with pytest.raises(InvalidConfigError, match=match):
        BilliardsEnv(**kwargs)
    with pytest.raises(InvalidConfigError, match=match):
        BilliardsParallelEnv(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"observation_type": "rgb"}, "observation_type"),
        ({"image_size": 4}, "image_size"),
        ({"render_mode": "ansi"}, "render_mode"),
        ({"render_size": 0}, "render_size"),
        ({"max_cycles": 0}, "max_cycles"),
    ],
)
def test_invalid_env_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BilliardsParallelEnv(**kwargs)


@pytest.mark.parametrize(
    ("state", "match"),
    [
        (np.zeros((2, 4)), "shape"),
        (np.full((3, 4), np.nan), "finite"),
        (np.array([[5, 5, 0, 0], [2, 2, 0, 0], [11, 5, 0, 0]], dtype=float), "inside the box"),
        (np.array([["a"] * 4] * 3), "real numbers"),
    ],
)
def test_invalid_state(state, match):
    env = gym_env("avoid-continuous")
    unchanged(env, lambda: env.reset(options={"state": state}), InvalidStateError, match)


def test_config_error_is_a_value_error_with_a_clear_message():
    with pytest.raises(ValueError, match=r"substeps must be in \[1, 10000\], got 0"):
        get_config("avoid-discrete", substeps=0)
