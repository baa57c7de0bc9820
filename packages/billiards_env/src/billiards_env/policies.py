"""Scripted policies: for the non-ego balls (Gymnasium view) and for the ego
(demos and datasets). All draw randomness from the generator they are given."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .config import BilliardsConfig
from .physics import N_DISCRETE_ACTIONS

#: Default ego policy of each action mode for datasets (the paper's Table 1 datasets).
DEFAULT_DATA_POLICY = {"discrete": "monte-carlo", "continuous": "random", "none": "passive"}

BallPolicy = Callable[[np.ndarray, np.random.Generator], np.ndarray]


def passive_balls(state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Zero actions: free billiard motion."""
    return np.zeros((state.shape[0] - 1, 2))


def random_balls(state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Uniform accelerations in [-1, 1]^2."""
    return rng.uniform(-1.0, 1.0, size=(state.shape[0] - 1, 2))


def chaser_balls(state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Full acceleration toward the ego (speed capped by ``ball_max_speed``)."""
    delta = state[:1, :2] - state[1:, :2]
    dist = np.linalg.norm(delta, axis=1, keepdims=True)
    return np.divide(delta, dist, out=np.zeros_like(delta), where=dist > 0)


BALL_POLICIES: dict[str, BallPolicy] = {
    "passive": passive_balls,
    "random": random_balls,
    "chaser": chaser_balls,
}


def get_ball_policy(name: str) -> BallPolicy:
    if name not in BALL_POLICIES:
        raise ValueError(f"unknown ball_policy {name!r}; choose one of {sorted(BALL_POLICIES)}")
    return BALL_POLICIES[name]


class EgoPolicy:
    """A scripted ego policy; ``reset`` at the start of every episode."""

    def __init__(self, config: BilliardsConfig) -> None:
        self.config = config

    def reset(self, rng: np.random.Generator) -> None:  # noqa: B027 - optional hook
        pass

    def sample(self, rng: np.random.Generator):
        """A uniform action of the ego's action space."""
        cfg = self.config
        if cfg.action_mode == "discrete":
            return int(rng.integers(N_DISCRETE_ACTIONS))
        bound = cfg.ego_action_bound if cfg.action_mode == "continuous" else 1.0
        return rng.uniform(-bound, bound, size=2)

    def __call__(self, state: np.ndarray, rng: np.random.Generator):
        raise NotImplementedError


class RandomEgo(EgoPolicy):
    """Uniform random actions every step."""

    def __call__(self, state, rng):
        return self.sample(rng)


class PassiveEgo(EgoPolicy):
    """No-op: discrete action 0 (stay) or zero acceleration."""

    def __call__(self, state, rng):
        return 0 if self.config.action_mode == "discrete" else np.zeros(2)


class MonteCarloEgo(EgoPolicy):
    """STOVE's Monte-Carlo action policy: the first action is uniform; after that
    the policy keeps its action and switches with probability p per step, p ~
    U(0.2, 0.3) drawn per episode. A discrete switch picks one of the 8 other
    actions uniformly (as STOVE does); a continuous switch draws a new uniform
    action."""

    def reset(self, rng):
        self.p = float(rng.uniform(0.2, 0.3))
        self.action = self.sample(rng)

    def __call__(self, state, rng):
        if rng.random() < self.p:
            if self.config.action_mode == "discrete":
                self.action = (self.action + 1 + int(rng.integers(N_DISCRETE_ACTIONS - 1))) % N_DISCRETE_ACTIONS
            else:
                self.action = self.sample(rng)
        return self.action


EGO_POLICIES: dict[str, type[EgoPolicy]] = {
    "random": RandomEgo,
    "passive": PassiveEgo,
    "monte-carlo": MonteCarloEgo,
}


def make_ego_policy(name: str, config: BilliardsConfig) -> EgoPolicy:
    if name not in EGO_POLICIES:
        raise ValueError(f"unknown ego policy {name!r}; choose one of {sorted(EGO_POLICIES)}")
    return EGO_POLICIES[name](config)
