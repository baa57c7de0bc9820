"""The true simulator as a world model: one billiards_env physics world driven
by set_state / step. It matches ``env.step`` exactly, the scripted
balls included: pass the env's ``ball_policy``."""

from __future__ import annotations

import numpy as np

from billiards_env import BilliardsConfig, World, get_config
from billiards_env.policies import get_ball_policy

from .base import action_dim, check_rollout_args


class SimulatorModel:
    """Ground-truth dynamics; contact "probabilities" are 0 or 1.

    ``ball_policy`` names the other balls' script, as in the env
    (``"passive"``, ``"chaser"`` or ``"random"``). Chaser and passive balls are
    functions of the state, so rollouts are exact; random balls draw from
    this model's own generator (``seed``), so they match the env in
    distribution only.
    """

    any_n = False

    def __init__(self, config: BilliardsConfig | str, ball_policy: str = "passive", seed: int = 0) -> None:
        self.config = get_config(config)
        self._ball_policy = get_ball_policy(ball_policy)
        self._passive = ball_policy == "passive"
        self._rng = np.random.default_rng(seed)
        self.world = World(self.config)

    @property
    def action_dim(self) -> int:
        return action_dim(self.config)

    def _ego_action(self, row: np.ndarray):
        if self.config.action_mode == "discrete":
            return int(np.argmax(row))
        return row.astype(np.float64)

    def rollout(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        states, actions = check_rollout_args(self, states, actions)
        b, h = actions.shape[:2]
        out = np.empty((b, h, self.config.n_balls, 4))
        contact = np.zeros((b, h))
        world = self.world
        for i in range(b):
            world.set_state(states[i])
            state = states[i]
            for t in range(h):
                others = None if self._passive else self._ball_policy(state, self._rng)
                contact[i, t] = world.step(self._ego_action(actions[i, t]), others) > 0
                out[i, t] = state = world.get_state()
        return out, contact

    def predict(self, state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float]:
        s, c = self.rollout(np.asarray(state)[None], np.asarray(action)[None, None])
        return s[0, 0], float(c[0, 0])
