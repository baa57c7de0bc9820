"""Evaluation figures of a dynamics model on test windows."""

from __future__ import annotations

import numpy as np
import torch

from billiards_env import BilliardsConfig
from billiards_env.stats import CONFIDENCE, percentile_bootstrap

from ..models.gnn import InteractionNetwork, contact_bce, contact_probability, free_flight
from .data import Windows

ROLLOUT_KS = (1, 5, 10, 20)


def auc(scores: np.ndarray, labels: np.ndarray, weights: np.ndarray | None = None) -> float | np.ndarray:
    """Area under the ROC curve: the Mann-Whitney U with tied scores counted half, nan without a
    positive or a negative. ``weights`` (n,) or (k, n), each sample's multiplicity, give the AUC of
    the weighted samples ((k,) values: :func:`auc_interval`'s bootstrap resamples)."""
    scores, labels = np.asarray(scores, float).ravel(), np.asarray(labels).ravel() > 0.5
    w = np.ones((1, len(scores))) if weights is None else np.atleast_2d(np.asarray(weights, float))
    _, level = np.unique(scores, return_inverse=True)  # tied scores share a level
    levels = level.max(initial=-1) + 1
    at = (level + levels * np.arange(len(w))[:, None]).ravel()  # (k, n) -> bins of (k, levels)

    def per_level(x: np.ndarray) -> np.ndarray:
        return np.bincount(at, weights=x.ravel(), minlength=len(w) * levels).reshape(len(w), levels)

    pos, neg = per_level(w * labels), per_level(w * ~labels)  # the weight at each score level
    below = np.cumsum(neg, axis=1) - neg
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (pos * (below + 0.5 * neg)).sum(1) / (pos.sum(1) * neg.sum(1))
    a = np.where((pos.sum(1) > 0) & (neg.sum(1) > 0), a, np.nan)
    return float(a[0]) if weights is None or np.ndim(weights) == 1 else a


def auc_interval(scores: np.ndarray, labels: np.ndarray, groups: np.ndarray, confidence: float = CONFIDENCE,
                 resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of :func:`auc` over independent ``groups`` (n,) (e.g. the
    episode of each window: the windows of one episode share its traffic), resampled whole;
    resamples without a positive or a negative are left out (the interval is then conditional on
    drawing both: give it where two groups or more hold each). Memory: 1000 x n weights at a time."""
    _, group = np.unique(np.asarray(groups).ravel(), return_inverse=True)
    n_groups = group.max(initial=-1) + 1

    def statistic(idx: np.ndarray) -> np.ndarray:  # idx (k, groups) -> (k,)
        counts = np.stack([np.bincount(row, minlength=n_groups) for row in idx])
        return auc(scores, labels, counts[:, group])

    return percentile_bootstrap(statistic, n_groups, confidence, resamples, seed, skip_nan=True)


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
