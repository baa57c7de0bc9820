"""Training, metrics and checkpoints of the GNN world model."""

from .checkpoint import CheckpointError, load_network, save_checkpoint
from .data import Windows
from .metrics import auc, constant_velocity, evaluate
from .trainer import TrainConfig, TrainingError, train

__all__ = ["CheckpointError", "TrainConfig", "TrainingError", "Windows", "auc", "constant_velocity", "evaluate", "load_network",
           "save_checkpoint", "train"]
