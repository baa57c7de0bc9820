"""Issue-12 inputs found by adversarial testing: each is refused with a clear error
before anything changes (the table in docs/errors.md lists them)."""

import copy
import json

import gymnasium as gym
import numpy as np
import pytest

import billiards_env  # noqa: F401 - registers the ids
from billiards_env import (
    BilliardsEnv,
    InvalidActionError,
    InvalidConfigError,
    InvalidStateError,
    UnknownConfigFieldError,
    World,
    billiards_v0,
    datasets,
    get_config,
)
from billiards_env.cli import main
from billiards_env.datasets import DatasetError

GOOD = np.array([[5.0, 5.0, 0.0, 0.0], [7.5, 5.0, 0.3, 0.1], [3.0, 3.0, -0.1, 0.2]])


def refused(env, state, match):
    env.reset(seed=0)
    before = env.world.get_state()
    with pytest.raises(InvalidStateError, match=match):
        env.reset(options={"state": state})
    np.testing.assert_array_equal(env.world.get_state(), before)


def edit(**rows):
    s = GOOD.copy()
    for i, row in rows.items():
        s[int(i[1:])] = row
    return s


@pytest.mark.parametrize(
    ("state", "match"),
    [
        (edit(b1=[7.5, 5.0, 1e3, 0.0]), r"speed 1000; speeds must be <= max_speed = 10"),
        (edit(b1=[7.5, 5.0, 1e300, 0.0]), r"max_speed = 10"),
        (edit(b1=[6.5, 5.0, 0.0, 0.0]), r"balls 0 and 1 overlap .* at least 2 \* radius = 2 apart"),
        (edit(b2=[8.0, 6.0, 0.0, 0.0]), r"balls 1 and 2 overlap"),
        (edit(b2=[0.0, 5.0, 0.0, 0.0]), r"reaches into the wall: centres must lie in \[1, 9\]"),
        (edit(b2=[10.0, 5.0, 0.0, 0.0]), r"reaches into the wall"),
        (edit(b2=[3.0, 0.5, 0.0, 0.0]), r"reaches into the wall"),
    ],
)
def test_reset_refuses_bad_start_states(state, match):
    refused(BilliardsEnv("avoid-continuous"), state, match)
    refused(BilliardsEnv("avoid-continuous", contact_rule="elastic"), state, match)


def test_reset_accepts_touching_balls_and_a_ball_at_the_wall():
    env = BilliardsEnv("avoid-continuous")
    state = edit(b1=[7.0, 5.0, 0.0, 0.0], b2=[1.0, 9.0, 0.0, 0.0])
    obs, _ = env.reset(options={"state": state})
    np.testing.assert_array_equal(obs, state.astype(np.float32))


def test_set_state_accepts_what_the_world_itself_reaches():
    """World.set_state (used to replay recordings and by GT-MPC) takes states that
    overlap, as STOVE's rule produces them, but never a speed beyond max_speed."""
    world = World(get_config("avoid-discrete"))
    world.set_state(edit(b1=[6.5, 5.0, 0.0, 0.0]))
    with pytest.raises(InvalidStateError, match="max_speed"):
        world.set_state(edit(b1=[7.5, 5.0, 11.0, 0.0]))


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"init_speed_norm": 1e308}, "init_speed_norm"),
        ({"init_speed_norm": 11.0}, "exceeds max_speed"),
        ({"ego_accel_scale": 1e308}, "ego_accel_scale"),
        ({"gravity": 1e6}, "gravity"),
        ({"gravity": 1e5, "n_balls": 3}, "gravity"),
        ({"max_speed": 1e308}, "max_speed"),
        ({"max_speed": 100.0}, r"max_speed / substeps = 2 exceeds radius 1"),
        ({"substeps": 1}, "max_speed / substeps"),
        ({"size": 1e308}, "size"),
        ({"radius": 1e-300}, "radius"),
        ({"mass": 1e300}, "mass"),
        ({"n_balls": 4, "radius": 2.5}, "do not fit"),
        ({"n_balls": 3, "radius": 2.5}, "do not fit"),
        ({"n_balls": 7}, "do not fit"),
        ({"contact_rule": "sticky"}, "contact_rule"),
    ],
)
def test_bad_configs_are_refused_up_front(overrides, match):
    with pytest.raises(InvalidConfigError, match=match):
        gym.make("Billiards-Avoid-v0", **overrides)
    with pytest.raises(InvalidConfigError, match=match):
        get_config("avoid-continuous", **overrides)


def test_gravity_preset_within_bounds():
    get_config("gravity")  # G = 0.5, radius 2: far below the bound
    with pytest.raises(InvalidConfigError, match="gravity"):
        get_config("gravity", gravity=1e4)


@pytest.mark.parametrize(
    "overrides",
    [
        {"ego_accel_scale": 1e6, "ego_action_bound": 1e6},
        {"max_speed": 50.0, "init_speed_norm": 50.0},
        {"n_balls": 6, "radius": 1.0},
        {"substeps": 10, "max_speed": 10.0},
    ],
)
def test_configs_at_the_edge_of_validity_stay_finite_and_in_the_box(overrides):
    for rule in ("stove", "elastic"):
        env = BilliardsEnv("avoid-continuous", contact_rule=rule, **overrides)
        env.reset(seed=1)
        env.action_space.seed(1)
        for _ in range(200):
            obs, *_ = env.step(env.action_space.sample())
            assert np.isfinite(obs).all()
            assert (obs[:, :2] >= 0).all() and (obs[:, :2] <= env.config.size).all()


def test_gravity_at_its_bound_stays_finite():
    cfg = get_config("gravity")
    # the largest G the bound admits for this world
    g = cfg.max_speed * 3 * np.sqrt(3) * cfg.radius**2 / (2 * cfg.mass * (cfg.n_balls - 1)) * 0.999
    env = BilliardsEnv("gravity", gravity=float(g))
    env.reset(seed=0)
    for _ in range(200):
        obs, *_ = env.step(np.zeros(2))
        assert np.isfinite(obs).all() and (np.abs(obs[:, 2:]) <= cfg.max_speed).all()


def test_unknown_keyword_is_a_type_error_and_a_config_error():
    with pytest.raises(TypeError, match="frameskip"):
        gym.make("Billiards-Avoid-v0", frameskip=4)
    with pytest.raises(UnknownConfigFieldError):
        gym.make("Billiards-Avoid-v1", frameskip=4)
    assert issubclass(UnknownConfigFieldError, InvalidConfigError)
    assert issubclass(UnknownConfigFieldError, TypeError)
    with pytest.raises(InvalidConfigError, match="unknown config field"):
        billiards_v0.parallel_env(friction=0.1)


# ----------------------------------------------------------------------------- AEC and order errors
@pytest.mark.parametrize(
    ("preset", "bad"),
    [("avoid-continuous", np.array([np.nan, 0.0])), ("avoid-continuous", np.zeros(3)), ("avoid-discrete", 9),
     ("avoid-discrete", 1.5)],
)
def test_aec_refuses_a_bad_ego_action_at_its_own_turn_and_stays_usable(preset, bad):
    env = billiards_v0.env(preset=preset)
    env.reset(seed=0)
    assert env.agent_selection == "ego"
    with pytest.raises(InvalidActionError):
        env.step(bad)
    assert env.agent_selection == "ego"  # nothing stored, the turn did not pass
    for _ in range(3 * len(env.agents)):  # three full cycles work
        env.step(env.action_space(env.agent_selection).sample())


def test_aec_refuses_a_bad_ball_action_at_its_own_turn():
    env = billiards_v0.env(preset="avoid-continuous")
    env.reset(seed=0)
    env.step(np.zeros(2, dtype=np.float32))
    assert env.agent_selection == "ball_1"
    with pytest.raises(InvalidActionError, match="ball_1"):
        env.step(np.array([np.inf, 0.0]))
    env.step(np.zeros(2, dtype=np.float32))
    env.step(np.zeros(2, dtype=np.float32))
    assert env.agent_selection == "ego"


def test_aec_order_errors_are_pettingzoos():
    env = billiards_v0.env(preset="avoid-discrete", max_cycles=1)
    with pytest.raises(AssertionError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    for agent in env.agent_iter():
        _, _, term, trunc, _ = env.last()
        env.step(None if term or trunc else env.action_space(agent).sample())
    assert env.agents == []
    from pettingzoo.utils.env_logger import EnvLogger

    EnvLogger.flush()
    env.step(0)  # PettingZoo logs a warning and does nothing
    assert any("terminated or truncated" in str(m) for m in EnvLogger.mqueue)
    EnvLogger.flush()


def test_gym_make_step_before_reset_is_gymnasiums_reset_needed():
    with pytest.raises(gym.error.ResetNeeded):
        gym.make("Billiards-Avoid-v0").step(np.zeros(2))
    with pytest.raises(RuntimeError, match="reset"):
        BilliardsEnv().step(np.zeros(2))


# ----------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "train.npz"
    datasets.save(datasets.generate("avoid-continuous", "random", 3, 10, seed=1, images=False), path)
    return datasets.load(path)


@pytest.mark.parametrize(
    ("key", "change", "match"),
    [
        ("actions", lambda a: a.__setitem__((0, 0, 0), np.nan), "actions contain NaN"),
        ("actions", lambda a: a.__setitem__((0, 0, 0), 1e30), r"actions must lie in \[-2.0, 2.0\]"),
        ("initial_states", lambda a: a.__setitem__((0, 0, 0), np.nan), "initial_states contain NaN"),
        ("rewards", lambda a: a.__setitem__((0, 0, 0), -np.inf), "rewards contain NaN or inf"),
        ("rewards", lambda a: a.__setitem__((0, 0, 0), 5.0), "rewards must be -1"),
        ("states", lambda a: a.__setitem__((0, 0, 0, 0), 1e6), "centres must lie in the box"),
        ("states", lambda a: a.__setitem__((0, 0, 0, 2), 50.0), "speeds must be <= max_speed"),
        ("initial_states", lambda a: a.__setitem__((0, 0, 1), -3.0), "initial_states: ball centres"),
    ],
)
def test_load_validates_every_array(saved, tmp_path, key, change, match):
    ds = copy.deepcopy(saved)
    change(getattr(ds, key))
    path = tmp_path / "bad.npz"
    arrays = ds.arrays()
    np.savez_compressed(path, metadata=np.array(json.dumps(ds.metadata)), **arrays)
    with pytest.raises(DatasetError, match=match):
        datasets.load(path)


def test_load_validates_discrete_one_hot(tmp_path):
    ds = datasets.generate("avoid-discrete", "random", 2, 5, seed=1, images=False)
    ds.actions[0, 0] = 0.5
    path = tmp_path / "bad.npz"
    np.savez_compressed(path, metadata=np.array(json.dumps(ds.metadata)), **ds.arrays())
    with pytest.raises(DatasetError, match="one-hot"):
        datasets.load(path)


@pytest.fixture(scope="module")
def stove_dict():
    return datasets.to_stove(datasets.generate("avoid-discrete", "monte-carlo", 2, 6, seed=1))


@pytest.mark.parametrize(("key", "value"), [("r", []), ("n", "three"), ("hw", None), ("y", np.zeros(3))])
def test_import_stove_bad_fields_raise_dataset_error(stove_dict, key, value):
    data = dict(stove_dict)
    data[key] = value
    with pytest.raises(DatasetError, match="STOVE"):
        datasets.from_stove(data)


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("fps", ["0", "-5", "nan", "1e9"])
def test_record_refuses_bad_fps(tmp_path, capsys, fps):
    with pytest.raises(SystemExit) as exc:
        main(["record", "--fps", fps, "--out", str(tmp_path / "x.gif")])
    assert exc.value.code == 2
    assert "--fps: must be in (0, 100]" in capsys.readouterr().err
    assert not (tmp_path / "x.gif").exists()


def test_generate_refuses_nothing_to_do(tmp_path, capsys):
    assert main(["generate", "--train", "0", "--test", "0", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nothing to generate" in err
    assert not (tmp_path / "d").exists()


def test_generate_caps_workers(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert main(["generate", "--train", "2", "--test", "0", "--length", "3", "--workers", "64", "-q",
                 "--no-images", "--out", str(tmp_path / "d")]) == 0
    assert "--workers 64 capped to 2" in capsys.readouterr().err
