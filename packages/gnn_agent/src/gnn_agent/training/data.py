"""Training windows from billiards_env datasets."""

from __future__ import annotations

import numpy as np
import torch

from billiards_env.datasets import Dataset


class Windows:
    """Sequences as tensors: ``seq`` (N, L+1, n, 4) states, ``actions`` (N, L, A)
    and ``contacts`` (N, L), where ``actions[:, t]`` leads from ``seq[:, t]`` to
    ``seq[:, t+1]`` and ``contacts[:, t]`` says whether the ego touched a ball then."""

    def __init__(self, dataset: Dataset) -> None:
        if dataset.initial_states is not None:
            seq = np.concatenate([dataset.initial_states[:, None], dataset.states], axis=1)
            actions, rewards = dataset.actions, dataset.rewards[..., 0]
        else:  # e.g. imported from STOVE's layout: start at the first stored frame
            seq, actions, rewards = dataset.states, dataset.actions[:, 1:], dataset.rewards[:, 1:, 0]
        self.seq = torch.as_tensor(seq, dtype=torch.float32)
        self.actions = torch.as_tensor(actions, dtype=torch.float32)
        self.contacts = torch.as_tensor(rewards < 0, dtype=torch.float32)
        self.config = dataset.config

    @classmethod
    def from_arrays(cls, seq, actions, contacts, config) -> Windows:
        """Windows of given arrays: ``seq`` (N, L+1, n, 4), ``actions`` (N, L, A), ``contacts``
        (N, L) 0/1, as the attributes above (e.g. states inferred from frames)."""
        self = cls.__new__(cls)
        self.seq = torch.as_tensor(np.asarray(seq), dtype=torch.float32)
        self.actions = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
        self.contacts = torch.as_tensor(np.asarray(contacts), dtype=torch.float32)
        if self.seq.shape[:2] != (self.actions.shape[0], self.actions.shape[1] + 1) or \
                self.contacts.shape != self.actions.shape[:2]:
            raise ValueError(f"seq {tuple(self.seq.shape)}, actions {tuple(self.actions.shape)} and contacts "
                             f"{tuple(self.contacts.shape)} do not fit (N, L+1, n, 4), (N, L, A), (N, L)")
        self.config = config
        return self

    @property
    def n_sequences(self) -> int:
        return self.seq.shape[0]

    @property
    def length(self) -> int:
        return self.actions.shape[1]

    def stats(self, targets) -> dict[str, object]:
        """Velocity scale and mean/std of the network's targets ``targets(states, actions,
        next_states)`` (:meth:`InteractionNetwork.targets`). The ego's figures leave out the
        steps where it touched a ball (the stopped branch covers those), and ``loss_std`` is the
        other balls' std for every ball: one unit for all, as the position RMSE weighs them (the
        ego's std over every step is about 6 times theirs)."""
        vel = self.seq[..., 2:]
        nxt, cur = self.seq[:, 1:], self.seq[:, :-1]
        n = cur.shape[2]
        delta = targets(cur.reshape(-1, n, 4), self.actions.reshape(-1, self.actions.shape[-1]),
                        nxt.reshape(-1, n, 4)).reshape(nxt.shape)
        others = delta[:, :, 1:].reshape(-1, 4)
        ego = delta[:, :, 0][self.contacts < 0.5]
        out = {
            "vel_scale": float(vel.std().clamp_min(1e-3)),
            "delta_mean": [ego.mean(0).tolist(), others.mean(0).tolist()],
            "delta_std": [ego.std(0).clamp_min(1e-3).tolist(), others.std(0).clamp_min(1e-3).tolist()],
        }
        out["loss_std"] = [out["delta_std"][1], out["delta_std"][1]]
        return out

    def index(self, count: int, horizon: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        if horizon > self.length:
            raise ValueError(f"rollout of {horizon} steps needs sequences that long; these have {self.length}")
        seqs = torch.randint(0, self.n_sequences, (count,), generator=generator)
        starts = torch.randint(0, self.length - horizon + 1, (count,), generator=generator)
        return seqs, starts

    def gather(self, seqs: torch.Tensor, starts: torch.Tensor, horizon: int):
        """-> start states (B, n, 4), actions (B, K, A), targets (B, K, n, 4), contacts (B, K)."""
        offs = starts[:, None] + torch.arange(horizon)[None]
        s0 = self.seq[seqs, starts]
        targets = self.seq[seqs[:, None], offs + 1]
        return s0, self.actions[seqs[:, None], offs], targets, self.contacts[seqs[:, None], offs]

    def sample(self, count: int, horizon: int, generator: torch.Generator):
        return self.gather(*self.index(count, horizon, generator), horizon)


def _discrete_permutations() -> torch.Tensor:
    """(8, 9) index maps: row g sends discrete action k to the action pointing along T_g(direction k)."""
    from billiards_env.physics import DISCRETE_DIRECTIONS

    dirs = torch.as_tensor(DISCRETE_DIRECTIONS, dtype=torch.float64)
    rows = []
    for g in range(8):
        moved = _transform_vectors(dirs, torch.full((len(dirs),), g))
        rows.append(torch.cdist(moved, dirs).argmin(1))
    return torch.stack(rows)


def _transform_vectors(v: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Apply element ``g`` (0..7) of the square's symmetry group to 2-D vectors v (B, ..., 2);
    bit 2 swaps x and y, then bits 0 and 1 flip x and y."""
    shape = (-1,) + (1,) * (v.dim() - 2)
    swap = (g & 4).bool().view(shape)
    x, y = v[..., 0], v[..., 1]
    x, y = torch.where(swap, y, x), torch.where(swap, x, y)
    sx = 1.0 - 2.0 * (g & 1).to(v.dtype).view(shape)
    sy = 1.0 - 2.0 * ((g >> 1) & 1).to(v.dtype).view(shape)
    return torch.stack([x * sx, y * sy], dim=-1)


def augment_symmetry(batch, config, generator: torch.Generator):
    """Map every window of a batch through a random symmetry of the square box
    (the 8 rotations and reflections about its centre). The physics is
    invariant under them, so this multiplies the distinct training windows by 8
    without changing their distribution. Continuous actions turn like
    velocities; one-hot discrete actions are permuted onto the turned direction."""
    s0, actions, targets, contacts = batch
    g = torch.randint(0, 8, (s0.shape[0],), generator=generator)
    centre = config.size / 2

    def states(s: torch.Tensor) -> torch.Tensor:
        pos = _transform_vectors(s[..., :2] - centre, g) + centre
        return torch.cat([pos, _transform_vectors(s[..., 2:], g)], dim=-1)

    if actions.shape[-1] == 2:
        actions = _transform_vectors(actions, g)
    else:
        perm = _discrete_permutations()[g]  # (B, 9): new index of each old action
        moved = torch.zeros_like(actions)
        moved.scatter_(-1, perm[:, None, :].expand_as(actions), actions)
        actions = moved
    return states(s0), actions, states(targets), contacts
