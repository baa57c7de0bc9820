"""Helpers of the world-model tests (models, training, checkpoints)."""

import numpy as np
import torch

from billiards_env import get_config
from gnn_agent import SimulatorModel
from gnn_agent.models import GNNConfig, InteractionNetwork


def small_net(preset="avoid-continuous", hidden=32, seed=0, **config):
    """A freshly initialized network for ``preset``; ``config``: other GNNConfig fields."""
    torch.manual_seed(seed)
    cfg = get_config(preset)
    return InteractionNetwork(GNNConfig(env=cfg.to_dict(), hidden=hidden, action_dim=9 if cfg.action_mode == "discrete"
                                        else 2, **config))


def zero_output(net):
    """No correction to the priors, and a contact head sure of no contact (so the ego's free branch)."""
    with torch.no_grad():
        net.node_mlp[-1].weight.zero_()
        net.node_mlp[-1].bias.zero_()
        net.contact_mlp[-1].weight.zero_()
        net.contact_mlp[-1].bias.fill_(-30.0)
    return net


def random_states(n_balls, b, seed=0):
    world = SimulatorModel(get_config("avoid-crowded" if n_balls == 6 else "avoid-continuous")).world
    rng = np.random.default_rng(seed)
    return np.stack([world.sample_initial_state(rng) for _ in range(b)])


def tiny_dataset(root):
    from billiards_env import datasets

    for split, n in (("train", 60), ("test", 20)):
        ds = datasets.generate("avoid-continuous", "random", n, 30, seed=1, split=split, images=False)
        datasets.save(ds, root / f"{split}.npz")
    return root
