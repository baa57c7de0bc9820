"""Perception metrics: slots against true balls, for evaluation only (docs/pixels.md).

Slots carry no names, so each sequence's slots are matched to its balls once,
by the exact minimum-cost assignment over its first ``match_frames`` frames,
and that matching is kept for the whole sequence (STOVE's protocol):

- aligned position error: the mean distance (box units) of each ball to its slot;
- identity-swap rate: the fraction of sequences in which some frame's own best
  assignment differs from the sequence's fixed one;
- velocity error: the mean distance of the slots' velocity to the balls' true
  velocity (``vel_err``), and to the true positions' finite difference
  (``vel_err_fd``; what a perfect perception's finite difference would give).
"""

from __future__ import annotations

import numpy as np

from ..models.perception import best_permutation

#: frames the fixed slot-to-ball matching of a sequence is chosen on
MATCH_FRAMES = 3


def finite_difference_states(positions: np.ndarray) -> np.ndarray:
    """Positions (N, T, K, 2) -> states (N, T, K, 4) with velocity p_t - p_{t-1} (frame 0: frame
    1's): the plain finite difference, the baseline the pixel model's velocity estimator is
    measured against."""
    pos = np.asarray(positions, dtype=np.float64)
    vel = np.diff(pos, axis=1)
    vel = np.concatenate([vel[:, :1], vel], axis=1) if pos.shape[1] > 1 else np.zeros_like(pos)
    return np.concatenate([pos, vel], axis=-1)


def pair_costs(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """pred (..., K, 2), true (..., n, 2) -> squared distances (..., n, K): ball i to slot j."""
    return ((true[..., :, None, :] - pred[..., None, :, :]) ** 2).sum(-1)


def match_sequences(pred: np.ndarray, true: np.ndarray, frames: int = MATCH_FRAMES) -> np.ndarray:
    """pred (N, T, K, 2), true (N, T, n, 2) with K = n -> (N, n): ball i is slot perm[i], chosen on
    the first ``frames`` frames."""
    cost = pair_costs(pred[:, :frames], true[:, :frames]).sum(1)  # (N, n, K)
    return best_permutation(cost)


def swapped_sequences(pred: np.ndarray, true: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """(N,) bool: True where a frame's own best assignment differs from the fixed ``perm``."""
    per_frame = best_permutation(pair_costs(pred, true))  # (N, T, n)
    return (per_frame != perm[:, None]).any(axis=(1, 2))


def perception_metrics(pred: np.ndarray, true: np.ndarray, frames: int = MATCH_FRAMES) -> dict[str, float]:
    """pred: inferred states (N, T, K, 4) (tracked, with velocities); true: states
    (N, T, n, 4). -> pos_err, pos_rmse, swap_rate, vel_err, vel_err_fd (see the module docstring)."""
    pred, true = np.asarray(pred, dtype=np.float64), np.asarray(true, dtype=np.float64)
    if pred.shape[:2] != true.shape[:2] or pred.shape[2] != true.shape[2]:
        raise ValueError(f"pred {pred.shape} and true {true.shape} must have the same sequences, frames and objects")
    perm = match_sequences(pred[..., :2], true[..., :2], frames)
    aligned = np.take_along_axis(pred, perm[:, None, :, None], axis=2)  # slot of each ball
    dist = np.linalg.norm(aligned[..., :2] - true[..., :2], axis=-1)
    out = {
        "pos_err": float(dist.mean()),
        "pos_rmse": float(np.sqrt((dist**2).mean())),
        "swap_rate": float(swapped_sequences(pred[..., :2], true[..., :2], perm).mean()),
        "sequences": int(pred.shape[0]),
    }
    if pred.shape[1] > 1:
        vel = aligned[:, 1:, :, 2:]
        out["vel_err"] = float(np.linalg.norm(vel - true[:, 1:, :, 2:], axis=-1).mean())
        out["vel_err_fd"] = float(np.linalg.norm(vel - np.diff(true[..., :2], axis=1), axis=-1).mean())
    return out
