"""World models: one interface (:class:`WorldModel`), two implementations."""

from .base import WorldModel, action_dim, one_hot
from .gnn import GNNConfig, GNNWorldModel, InteractionNetwork
from .simulator import SimulatorModel

__all__ = ["GNNConfig", "GNNWorldModel", "InteractionNetwork", "SimulatorModel", "WorldModel", "action_dim", "one_hot"]
