"""gnn-agent: GNN world models, planners and baselines for billiards-env."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from importlib.resources import files
from pathlib import Path

from .models import GNNWorldModel, SimulatorModel, WorldModel

try:
    __version__ = version("gnn-agent")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"

PRETRAINED = ("avoid-continuous", "avoid-discrete")


def pretrained_path(preset: str) -> Path:
    if preset not in PRETRAINED:
        raise ValueError(f"no pretrained model for {preset!r}; available: {list(PRETRAINED)}")
    return Path(str(files("gnn_agent") / "pretrained" / f"{preset}.json"))


def load_model(path: str | Path, device: str = "cpu") -> GNNWorldModel:
    """A GNN world model from a checkpoint (.json, or a run directory: its best checkpoint, or its
    last one if the best is missing or unusable)."""
    from .training.checkpoint import load_run

    net, _, _ = load_run(path)
    return GNNWorldModel(net, device)


def load_pretrained(preset: str, device: str = "cpu") -> GNNWorldModel:
    """The small model shipped in the wheel for ``avoid-continuous`` or ``avoid-discrete``."""
    return load_model(pretrained_path(preset), device)


__all__ = ["PRETRAINED", "GNNWorldModel", "SimulatorModel", "WorldModel", "__version__", "load_model",
           "load_pretrained", "pretrained_path"]
