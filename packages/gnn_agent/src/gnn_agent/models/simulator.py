"""The true simulator as a world model: a pool of billiards_env physics worlds
driven by set_state / step. It matches ``env.step`` exactly."""

from __future__ import annotations

import numpy as np

from billiards_env import BilliardsConfig, World, get_config

from .base import action_dim, check_rollout_args


class SimulatorModel:
    """Ground-truth dynamics; contact "probabilities" are 0 or 1."""

    any_n = False

    def __init__(self, config: BilliardsConfig | str) -> None:
        self.config = get_config(config)
        self.worlds: list[World] = [World(self.config)]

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
        world = self.worlds[0]
        for i in range(b):
            world.set_state(states[i])
            for t in range(h):
                contact[i, t] = world.step(self._ego_action(actions[i, t])) > 0
                out[i, t] = world.get_state()
        return out, contact

    def predict(self, state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float]:
        s, c = self.rollout(np.asarray(state)[None], np.asarray(action)[None, None])
        return s[0, 0], float(c[0, 0])
