"""datasets.export_minari: a dataset round-trips through Minari's format (optional extra `minari`)."""

import importlib.util
import sys

import gymnasium as gym
import numpy as np
import pytest

from billiards_env import datasets
from billiards_env.render import draw

needs_minari = pytest.mark.skipif(importlib.util.find_spec("minari") is None,
                                  reason="the minari extra is not installed: pip install 'billiards-env[minari]'")

META = {"author": "tests", "author_email": "tests@example.invalid", "code_permalink": "tests/test_minari_export.py"}


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


@needs_minari
@pytest.mark.parametrize("preset", ["avoid-discrete", "avoid-continuous"])
def test_round_trip_keeps_states_actions_and_rewards(preset):
    data = datasets.generate(preset, "monte-carlo", 4, 12, seed=3, images=False)
    datasets.export_minari(data, f"billiards/{preset}/mc-v0", **META)
    import minari

    loaded = minari.load_dataset(f"billiards/{preset}/mc-v0")  # read back from disk
    assert loaded.total_episodes == 4 and loaded.total_steps == 4 * 12
    assert loaded.action_space == (gym.spaces.Discrete(9) if preset == "avoid-discrete"
                                   else gym.spaces.Box(-2, 2, (2,), np.float32))
    for i, ep in enumerate(loaded.iterate_episodes()):
        assert ep.id == i
        np.testing.assert_array_equal(ep.observations[0], data.initial_states[i])
        np.testing.assert_array_equal(ep.observations[1:], data.states[i])  # float64, bit for bit
        assert ep.observations.dtype == np.float64
        if preset == "avoid-discrete":
            assert ep.actions.shape == (12,)
            np.testing.assert_array_equal(np.eye(9, dtype=np.float32)[ep.actions], data.actions[i])
        else:
            np.testing.assert_array_equal(ep.actions, data.actions[i])
        np.testing.assert_array_equal(ep.rewards, data.rewards[i, :, 0])
        assert not ep.terminations.any() and ep.truncations.tolist() == [False] * 11 + [True]
    assert data.rewards.sum() < 0  # the comparison saw contacts, not only zeros


@needs_minari
def test_recovered_env_replays_the_episodes():
    import billiards_env  # noqa: F401  (registers the ids that Minari's env spec names)

    data = datasets.generate("avoid-continuous", "random", 2, 20, seed=5, images=False, substeps=20)
    loaded = datasets.export_minari(data, "billiards/replay-v0", **META)
    env = loaded.recover_environment()
    assert env.unwrapped.config.substeps == 20  # config fields that differ from the preset travel with the spec
    for ep in loaded.iterate_episodes():
        env.reset(options={"state": ep.observations[0]})
        for t, action in enumerate(ep.actions):
            _, reward, *_ = env.step(action)
            np.testing.assert_array_equal(env.unwrapped.world.get_state(), ep.observations[t + 1])
            assert reward == ep.rewards[t]


@needs_minari
def test_images_travel_losslessly_with_the_reset_frame():
    data = datasets.generate("avoid-discrete", "random", 2, 5, seed=0, images=True, image_size=16)
    loaded = datasets.export_minari(data, "billiards/pixels-v0", images=True, **META)
    cfg = data.config
    for i, ep in enumerate(loaded.iterate_episodes()):
        np.testing.assert_array_equal(ep.observations["pixels"][1:], data.images[i])
        np.testing.assert_array_equal(ep.observations["pixels"][0],
                                      draw(data.initial_states[i, :, :2], cfg.radius, cfg.size, 16))
        np.testing.assert_array_equal(ep.observations["state"][1:], data.states[i])
    assert loaded.recover_environment().unwrapped.observation_type == "both"


@needs_minari
def test_refuses_what_it_cannot_export():
    data = datasets.generate("avoid-discrete", "random", 1, 3, images=False)
    with pytest.raises(ValueError, match="images"):
        datasets.export_minari(data, "billiards/no-images-v0", images=True, **META)
    data.initial_states = None
    with pytest.raises(ValueError, match="initial_states"):
        datasets.export_minari(data, "billiards/no-reset-v0", **META)


def test_without_minari_the_error_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # import minari -> ImportError
    data = datasets.generate("avoid-discrete", "random", 1, 3, images=False)
    with pytest.raises(ImportError, match=r"pip install \"billiards-env\[minari\]\""):
        datasets.export_minari(data, "billiards/missing-v0")
