"""Planners on any :class:`~gnn_agent.models.WorldModel`."""

from .cem import CEMConfig, CEMPlanner, colored_noise, sequence_cost
from .mcts import MCTSConfig, MCTSPlanner

__all__ = ["CEMConfig", "CEMPlanner", "MCTSConfig", "MCTSPlanner", "colored_noise", "sequence_cost"]
