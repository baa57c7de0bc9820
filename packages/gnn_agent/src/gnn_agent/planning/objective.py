"""What a planner optimizes and over which actions, apart from the planner itself.

A planner gets a world model, a :data:`CostFunction` over the model's
predictions and an :class:`ActionSpec`; it reads nothing else of the model, so
other objectives (the balls' pursuit reward, reaching a target) and other world
models plan without touching the planners (docs/design.md section 6).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from billiards_env import BilliardsConfig
from billiards_env.physics import N_DISCRETE_ACTIONS

#: ``cost(states (B, H, n, 4), p_contact (B, H)) -> (B, H)``: the cost of each predicted step
#: (lower is better); a NaN step ranks worst in every planner.
CostFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]


def avoidance_cost(states: np.ndarray, p_contact: np.ndarray) -> np.ndarray:
    """The avoidance presets' objective: the predicted probability of an ego contact per step
    (the expected number of the env's -1 rewards)."""
    return p_contact


@dataclass(frozen=True)
class ActionSpec:
    """The ego's actions as planners see them: ``dim`` values per step in
    ``[-bound, bound]``, or, when ``discrete``, one-hot rows over ``dim`` actions."""

    discrete: bool
    dim: int
    bound: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim < 1:
            raise ValueError(f"dim must be a positive int, got {self.dim!r}")
        if not (self.bound > 0 and np.isfinite(self.bound)):
            raise ValueError(f"bound must be a positive number, got {self.bound!r}")

    @classmethod
    def of(cls, config: BilliardsConfig) -> ActionSpec:
        """The ego's actions in an env config (discrete: STOVE's 9; continuous: a box of ego_action_bound)."""
        if config.action_mode == "discrete":
            return cls(discrete=True, dim=N_DISCRETE_ACTIONS)
        return cls(discrete=False, dim=2, bound=float(config.ego_action_bound))

    @classmethod
    def for_model(cls, model) -> ActionSpec:
        """A model's own ``action_spec`` if it has one, else that of its env config."""
        spec = getattr(model, "action_spec", None)
        return spec if isinstance(spec, ActionSpec) else cls.of(model.config)
