"""gnn-agent on the road: highway-env scenes as vehicle graphs, a vehicle GNN world model, MPC.

Needs the ``driving`` extra (``pip install "gnn-agent[driving]"``, highway-env) for the
environments; the model, the costs and the dataset files work without it. See docs/driving.md.
"""

from .adapter import (
    FEATURES,
    SCENES,
    Graph,
    Scene,
    align_previous,
    graph,
    kinematics_config,
    make_env,
    road_rows,
    scene,
)
from .model import DrivingModelConfig, DrivingWorldModel, VehicleGNN, load_model, save_model, with_previous

__all__ = ["FEATURES", "SCENES", "DrivingModelConfig", "DrivingWorldModel", "Graph", "Scene", "VehicleGNN",
           "align_previous", "graph", "kinematics_config", "load_model", "make_env", "road_rows", "save_model", "scene",
           "with_previous"]
