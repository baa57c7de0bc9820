"""Planners on any :class:`~gnn_agent.models.WorldModel`, for a cost function and an action spec."""

from .cem import CEMConfig, CEMPlanner, colored_noise, sequence_cost
from .mcts import MCTSConfig, MCTSPlanner
from .objective import ActionSpec, CostFunction, avoidance_cost

__all__ = ["ActionSpec", "CEMConfig", "CEMPlanner", "CostFunction", "MCTSConfig", "MCTSPlanner", "avoidance_cost",
           "colored_noise", "sequence_cost"]
