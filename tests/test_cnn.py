"""SmallCNN: SB3's CnnPolicy on billiards-env's default 32x32 pixels."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

import billiards_env  # noqa: F401  (registers the ids)
from gnn_agent.baselines.cnn import SmallCNN

PPO_KW = dict(n_steps=128, batch_size=64, n_epochs=1, device="cpu", seed=0)


def test_nature_cnn_cannot_take_32_pixels():
    """Why SmallCNN exists: SB3's default extractor has no output at 32x32."""
    with pytest.raises(RuntimeError):
        PPO("CnnPolicy", gym.make("Billiards-Avoid-v1", observation_type="pixels"), **PPO_KW)


@pytest.mark.parametrize("env_id", ["Billiards-Avoid-v1", "Billiards-AvoidDiscrete-v1"])
def test_ppo_cnn_policy_trains_on_32_pixels(env_id, tmp_path):
    env = gym.make(env_id, observation_type="pixels")
    assert env.observation_space.shape == (32, 32, 3)
    model = PPO("CnnPolicy", env, policy_kwargs=dict(features_extractor_class=SmallCNN), **PPO_KW)
    assert isinstance(model.policy.features_extractor, SmallCNN)
    before = [p.detach().clone() for p in model.policy.features_extractor.parameters()]
    model.learn(256)
    assert model.num_timesteps == 256
    after = list(model.policy.features_extractor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))  # the CNN itself learned
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
    model.save(tmp_path / "cnn.zip")
    loaded = PPO.load(tmp_path / "cnn.zip", device="cpu")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)


@pytest.mark.parametrize("side", [8, 32, 64])
def test_small_cnn_features(side):
    space = gym.spaces.Box(0, 255, (3, side, side), np.uint8)  # channel first, as SB3 hands it over
    cnn = SmallCNN(space, features_dim=64)
    out = cnn(torch.rand(5, 3, side, side))
    assert out.shape == (5, 64) and (out >= 0).all()


def test_small_cnn_refuses_what_is_not_an_image():
    with pytest.raises(ValueError, match="MlpPolicy"):
        SmallCNN(gym.spaces.Box(-1, 1, (12,), np.float32))
    with pytest.raises(ValueError, match="8x8"):
        SmallCNN(gym.spaces.Box(0, 255, (3, 4, 4), np.uint8))
