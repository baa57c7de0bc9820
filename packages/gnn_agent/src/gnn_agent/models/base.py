"""The world-model interface every planner uses.

A world model predicts, for B candidate action sequences of length H starting
from B states, the states after each step and the probability that the ego
touches another ball during each step:

    rollout(states (B, n, 4), actions (B, H, A)) -> (states (B, H, n, 4), p_contact (B, H))

States are float arrays with rows [x, y, vx, vy], ego first. Actions are the
ego's: A = 2 continuous values, or A = 9 for discrete actions as one-hot rows
(or any rows whose argmax is the action). The other balls move freely.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from billiards_env import BilliardsConfig
from billiards_env.physics import N_DISCRETE_ACTIONS


@runtime_checkable
class WorldModel(Protocol):
    """What planners see of a model."""

    config: BilliardsConfig
    #: True if the model takes any number of balls, False if only ``config.n_balls``
    any_n: bool

    @property
    def action_dim(self) -> int: ...

    def rollout(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def predict(self, state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float]: ...


def action_dim(config: BilliardsConfig) -> int:
    return N_DISCRETE_ACTIONS if config.action_mode == "discrete" else 2


def one_hot(indices: np.ndarray, n: int = N_DISCRETE_ACTIONS) -> np.ndarray:
    """(..., ) integer actions -> (..., n) float32 one-hot rows."""
    indices = np.asarray(indices)
    out = np.zeros((*indices.shape, n), dtype=np.float32)
    np.put_along_axis(out, indices[..., None].astype(np.int64), 1.0, axis=-1)
    return out


def check_rollout_args(model: WorldModel, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    states = np.asarray(states, dtype=np.float64)
    actions = np.asarray(actions)
    n = states.shape[-2] if model.any_n else model.config.n_balls
    if states.ndim != 3 or states.shape[1:] != (n, 4):
        raise ValueError(f"states must have shape (B, {n}, 4), got {states.shape}")
    if actions.ndim != 3 or actions.shape[0] != states.shape[0] or actions.shape[2] != model.action_dim:
        raise ValueError(f"actions must have shape ({states.shape[0]}, H, {model.action_dim}), got {actions.shape}")
    if not np.isfinite(states).all() or not np.isfinite(actions).all():
        raise ValueError("states and actions must be finite")
    return states, actions
