"""Evaluation figures of a dynamics model on test windows."""

from __future__ import annotations

import numpy as np
import torch

from billiards_env import BilliardsConfig

from ..models.gnn import InteractionNetwork, contact_bce, contact_probability, free_flight
from .data import Windows

ROLLOUT_KS = (1, 5, 10, 20)


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tied ranks averaged)."""
    scores, labels = np.asarray(scores, float).ravel(), np.asarray(labels).ravel() > 0.5
    pos, neg = labels.sum(), (~labels).sum()
    if pos == 0 or neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    i = 0
    while i < len(scores):  # average the ranks of ties
        j = i
        while j + 1 < len(scores) and sorted_scores[j + 1] == sorted_scores[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


def constant_velocity(s0: torch.Tensor, horizon: int, config: BilliardsConfig) -> torch.Tensor:
    """Baseline: every ball keeps its velocity and bounces off the walls. -> (B, K, n, 4)"""
    t = torch.arange(1, horizon + 1, dtype=s0.dtype)[None, :, None, None]
    pos, vel = free_flight(s0[:, None, :, :2], s0[:, None, :, 2:], t, config.radius, config.size)
    return torch.cat([pos, vel], dim=-1)


def position_rmse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """RMSE of ball positions (Euclidean per ball) at each step: (B, K, n, 4) -> (K,)"""
    return ((pred[..., :2] - target[..., :2]) ** 2).sum(-1).mean(dim=(0, 2)).sqrt()


@torch.no_grad()
def rollout(net: InteractionNetwork, s0: torch.Tensor, actions: torch.Tensor):
    states, log_nc = [], []
    s = s0
    for t in range(actions.shape[1]):
        s, lnc = net.step(s, actions[:, t])
        states.append(s)
        log_nc.append(lnc)
    return torch.stack(states, 1), torch.stack(log_nc, 1)


@torch.no_grad()
def evaluate(net: InteractionNetwork, windows: Windows, count: int = 2000, seed: int = 0,
             ks: tuple[int, ...] = ROLLOUT_KS) -> dict[str, float]:
    """Figures on ``count`` fixed windows of ``max(ks)`` steps (same windows every call)."""
    net.eval()
    horizon = min(max(ks), windows.length)
    ks = tuple(k for k in ks if k <= horizon)
    gen = torch.Generator().manual_seed(seed)
    s0, actions, targets, contacts = windows.sample(count, horizon, gen)
    pred, _ = rollout(net, s0, actions)
    rmse = position_rmse(pred, targets)
    base = position_rmse(constant_velocity(s0, horizon, windows.config), targets)
    # one-step, teacher-forced: state and contact figures over every step of the windows
    inputs = torch.cat([s0[:, None], targets[:, :-1]], 1).reshape(-1, *s0.shape[1:])
    one, lnc = net.step(inputs, actions.reshape(-1, actions.shape[-1]))
    truth = targets.reshape(-1, *s0.shape[1:])
    labels = contacts.reshape(-1)
    std = net.loss_scale(s0.shape[1])
    out = {
        "loss": float((((one - truth) / std) ** 2).mean() + contact_bce(lnc, labels)),
        "pos_err": float(((one[..., :2] - truth[..., :2]) ** 2).sum(-1).mean().sqrt()),
        "vel_err": float(((one[..., 2:] - truth[..., 2:]) ** 2).sum(-1).mean().sqrt()),
        "coll_bce": float(contact_bce(lnc, labels)),
        "coll_auc": auc(contact_probability(lnc).numpy(), labels.numpy()),
    }
    for k in ks:
        out[f"rmse_{k}"] = float(rmse[k - 1])
        out[f"cv_rmse_{k}"] = float(base[k - 1])
    k10 = min(10, horizon)
    err = ((pred[:, k10 - 1, :, :2] - targets[:, k10 - 1, :, :2]) ** 2).sum(-1)
    out[f"rmse_{k10}_ego"] = float(err[:, 0].mean().sqrt())
    out[f"rmse_{k10}_others"] = float(err[:, 1:].mean().sqrt())
    return out
