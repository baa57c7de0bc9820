"""SB3 DQN and PPO on the driving scenes: the model-free rows of the comparison (docs/driving.md section 3).

Both use SB3's standard ``MlpPolicy`` on the scene's own observation, flattened (on the continuous scene
only PPO, whose policy is then SB3's diagonal Gaussian on the action box; DQN has no continuous form): highway-env's
default Kinematics observation, normalized (highway-fast-v0: 5 vehicles x [presence, x, y, vx, vy];
intersection-v0: 15 vehicles x 7 features), which is what highway-env's own SB3 scripts train on.
The model's unnormalized rows (:func:`adapter.make_env`) would hand an MLP road coordinates in the
hundreds of metres. The observation config draws no random numbers, so a seed gives the same traffic
in both views (tested), and the baselines are evaluated on the GNN-MPC's seeded episodes.

Hyperparameters are highway-env's own for highway-fast-v0: DQN from its README quick start, PPO
from its ``scripts/sb3_highway_ppo.py``, which collects 768 steps per update over 6 workers; here one
env collects the same ~768 steps per update, rounded so that the updates fill the step budget exactly.
The trained policy's weights are kept as safetensors (no pickle), so a rerun does not retrain.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..extras import require
from .adapter import scene

ALGOS = ("dqn", "ppo")
#: highway-env's README quick start (DQN on highway-fast-v0)
DQN_KWARGS: dict[str, Any] = {"policy_kwargs": {"net_arch": [256, 256]}, "learning_rate": 5e-4, "buffer_size": 15000,
                              "learning_starts": 200, "batch_size": 32, "gamma": 0.8, "train_freq": 1,
                              "gradient_steps": 1, "target_update_interval": 50}
#: highway-env's scripts/sb3_highway_ppo.py (n_steps: see :func:`ppo_n_steps`)
PPO_KWARGS: dict[str, Any] = {"policy_kwargs": {"net_arch": {"pi": [256, 256], "vf": [256, 256]}},
                              "batch_size": 64, "n_epochs": 10, "learning_rate": 5e-4, "gamma": 0.8}
#: steps per PPO update in highway-env's script (6 workers x 128)
PPO_ROLLOUT = 768


def ppo_n_steps(steps: int) -> int:
    """Steps per PPO update near :data:`PPO_ROLLOUT`, the budget split into whole updates."""
    return max(1, steps // max(1, round(steps / PPO_ROLLOUT)))


def trained_steps(algo: str, steps: int) -> int:
    """The environment steps a run of budget ``steps`` takes: SB3's PPO collects whole updates until it
    has reached its total, so it is given the whole updates that fit the budget (6,000 = 8 x 750;
    20,000: 26 x 769 = 19,994; asking for 20,000 would collect 27 updates, 20,763 steps)."""
    if algo == "ppo":
        n = ppo_n_steps(steps)
        return steps // n * n
    return steps


def hyperparameters(algo: str, steps: int) -> dict[str, Any]:
    if algo == "dqn":
        return dict(DQN_KWARGS)
    if algo == "ppo":
        return {**PPO_KWARGS, "n_steps": ppo_n_steps(steps)}
    raise ValueError(f"unknown baseline {algo!r}; available: {list(ALGOS)}")


def make_env(name: str, **config: Any):
    """The scene with its own (normalized Kinematics) observation, flattened."""
    require("driving")
    require("ppo")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    s = scene(name)
    return gym.wrappers.FlattenObservation(gym.make(s.env_id, config={**dict(s.overrides), **config}))


def _model(algo: str, env, steps: int, seed: int):
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.logger import Logger

    cls = {"dqn": DQN, "ppo": PPO}[algo]
    model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **hyperparameters(algo, steps))
    # SB3's default logger (configure(None)) makes an empty /tmp/SB3-<date> folder on every learn()
    model.set_logger(Logger(None, []))
    return model


def train(algo: str, name: str, steps: int, seed: int = 0):
    """An SB3 model trained for ``steps`` environment steps on the scene (training episodes are
    seeded from ``seed``; the evaluation seeds are far from them)."""
    env = make_env(name)
    model = _model(algo, env, steps, seed)
    model.learn(total_timesteps=trained_steps(algo, steps))
    return model


def save(model, path: str | os.PathLike) -> None:
    from safetensors.torch import save as save_bytes

    from ..storage import atomic_write

    state = {k: v.detach().cpu().contiguous() for k, v in model.policy.state_dict().items()}
    atomic_write(path, save_bytes(state))


def load(algo: str, name: str, steps: int, path: str | os.PathLike, seed: int = 0):
    """The model :func:`train` made, with the weights :func:`save` wrote."""
    from pathlib import Path

    from safetensors.torch import load as load_bytes

    model = _model(algo, make_env(name), steps, seed)
    model.policy.load_state_dict(load_bytes(Path(path).read_bytes()))
    return model


class SB3Driver:
    """The greedy action of an SB3 model (a meta-action, or on a continuous scene PPO's mean action,
    clipped to the box by SB3); its observation is :func:`make_env`'s."""

    def __init__(self, model) -> None:
        from gymnasium import spaces

        self.model = model
        self.discrete = isinstance(model.action_space, spaces.Discrete)

    def __call__(self, obs: np.ndarray):
        action = self.model.predict(obs, deterministic=True)[0]
        return int(action) if self.discrete else np.asarray(action, dtype=np.float64)

    def reset(self, seed: int) -> None:
        pass


def parse(method: str, default_steps: int) -> tuple[str, int] | None:
    """``"dqn"`` -> ``("dqn", default_steps)``, ``"ppo-20000"`` -> ``("ppo", 20000)``; None for the
    other methods."""
    algo, _, steps = method.partition("-")
    if algo not in ALGOS:
        return None
    if not steps:
        return algo, default_steps
    if not steps.isdigit() or int(steps) < 1:
        raise ValueError(f"bad baseline {method!r}: {algo} or {algo}-STEPS")
    return algo, int(steps)

