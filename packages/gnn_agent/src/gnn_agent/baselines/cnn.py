"""A CNN features extractor for SB3's ``CnnPolicy`` on small images.

SB3's default, NatureCNN (8x8 stride 4, 4x4 stride 2, 3x3), needs images of at
least 36 pixels: on billiards-env's default 32x32 pixels its last layer has no
output and the policy cannot be built. :class:`SmallCNN` uses 3x3 kernels with
padding, so it takes any image from 8 pixels up::

    from stable_baselines3 import PPO
    from gnn_agent.baselines.cnn import SmallCNN

    env = gym.make("Billiards-Avoid-v1", observation_type="pixels")  # 32x32x3 uint8
    model = PPO("CnnPolicy", env, policy_kwargs=dict(features_extractor_class=SmallCNN))

Needs stable-baselines3 (``pip install gnn-agent[ppo]``).
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

__all__ = ["SmallCNN"]


class SmallCNN(BaseFeaturesExtractor):
    """Three 3x3 convolutions (32, 64, 64 channels; the first two of stride 2, so
    32x32 -> 16x16 -> 8x8 -> 8x8), then a linear layer to ``features_dim`` with ReLU.

    Takes channel-first images, as SB3 hands them to the extractor (its
    ``VecTransposeImage`` turns the env's HxWxC into CxHxW, and ``CnnPolicy`` scales
    uint8 to [0, 1]). ``normalized_image=True`` accepts float images already in
    [0, 1], as NatureCNN's argument of that name does.
    """

    def __init__(self, observation_space: gym.Space, features_dim: int = 256, normalized_image: bool = False) -> None:
        if not isinstance(observation_space, gym.spaces.Box) or not is_image_space(
            observation_space, check_channels=False, normalized_image=normalized_image
        ):
            raise ValueError(
                f"SmallCNN takes image observations (a channel-first Box, uint8 in [0, 255] unless "
                f"normalized_image=True), got {observation_space}; for state vectors use MlpPolicy"
            )
        side = min(observation_space.shape[1:])
        if side < 8:
            raise ValueError(f"SmallCNN needs images of at least 8x8 pixels, got {observation_space.shape[1:]}")
        super().__init__(observation_space, features_dim)
        channels = observation_space.shape[0]
        self.cnn = nn.Sequential(
            nn.Conv2d(channels, 32, kernel_size=3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flatten = self.cnn(torch.zeros((1, *observation_space.shape))).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flatten, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations))
