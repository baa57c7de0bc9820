"""Monte-Carlo tree search over discrete actions (STOVE's 9), on any world model.

STOVE's settings by default: 100 expansions per decision, tree depth 10,
random rollouts of 20 steps, UCT constant c = 1, discount 0.95. The reward of
a step is minus its cost (default: the predicted contact probability,
:func:`~gnn_agent.planning.objective.avoidance_cost`). An expansion evaluates
all children of a leaf at once, and the K trees of K environments expand side
by side: each expansion is one batched model call for the K x 9 children and
one for their K x 9 random rollouts.

``leaves`` > 1 expands that many leaves of each tree per model call (leaf-parallel
MCTS with a virtual loss, as in AlphaGo's parallel search): after a leaf is picked,
every node on its path counts ``leaves_loss`` once more, as a visit with the worst
value, until the batch is backed up, so the next pick in the batch goes elsewhere.
The budget stays ``expansions`` leaves; the sequential model calls per decision
drop by the factor ``leaves``. ``leaves=1`` is the sequential search, unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..models.base import WorldModel, one_hot
from ..options import nonnegative_int, option, positive_int
from .objective import ActionSpec, CostFunction, avoidance_cost


@dataclass
class MCTSConfig:
    expansions: int = option(100, "MCTS: expansions per decision", positive_int)
    depth: int = 10
    rollout_steps: int = option(20, "MCTS: random-rollout steps from each new leaf", nonnegative_int)
    c: float = 1.0
    discount: float = 0.95
    leaves: int = option(1, "MCTS: leaves expanded per batched model call (1: sequential search; "
                         ">1: leaf-parallel with a virtual loss)", positive_int)
    #: the cost of a step whose predicted cost is NaN: the avoidance cost's worst, a sure contact
    nan_cost: float = 1.0

    def validate(self) -> None:
        for name in ("expansions", "depth", "leaves"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.rollout_steps < 0 or not 0 < self.discount <= 1 or self.c < 0 or not math.isfinite(self.nan_cost):
            raise ValueError("rollout_steps >= 0, 0 < discount <= 1, c >= 0 and a finite nan_cost are required")


class _Node:
    __slots__ = ("state", "reward", "depth", "children", "visits", "value_sum", "pending")

    def __init__(self, state: np.ndarray, reward: float, depth: int) -> None:
        self.state, self.reward, self.depth = state, reward, depth
        self.children: list[_Node] | None = None
        self.visits, self.value_sum = 0, 0.0
        self.pending = 0  # virtual visits of the batch being selected (leaf-parallel search)

    def value(self, loss: float = 0.0) -> float:
        """Mean return; with pending virtual visits, each counted as a return of ``loss``."""
        n = self.visits + self.pending
        return (self.value_sum + self.pending * loss) / n if n else 0.0


class MCTSPlanner:
    """``plan(states (K, n, 4)) -> one-hot actions (K, A)``; ``cost`` and ``action_spec`` as in CEM."""

    def __init__(self, model: WorldModel, config: MCTSConfig | None = None, seed: int | None = 0, *,
                 cost: CostFunction = avoidance_cost, action_spec: ActionSpec | None = None) -> None:
        self.spec = action_spec or ActionSpec.for_model(model)
        if not self.spec.discrete:
            raise ValueError("MCTS plans over discrete actions; use CEM for continuous ones")
        self.model, self.cost = model, cost
        self.cfg = config or MCTSConfig()
        self.cfg.validate()
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def _select(self, root: _Node) -> list[_Node]:
        path = [root]
        node = root
        loss = self._virtual_loss
        while node.children is not None:
            log_n = math.log(max(node.visits + node.pending, 1))
            best, best_score = None, -math.inf
            for child in node.children:  # every child has a visit: its rollout at expansion
                n = child.visits + child.pending
                score = child.reward + self.cfg.discount * child.value(loss) + self.cfg.c * math.sqrt(log_n / n)
                score += 1e-9 * self.rng.random()  # random tie-break
                if score > best_score:
                    best, best_score = child, score
            node = best
            path.append(node)
        return path

    @property
    def _virtual_loss(self) -> float:
        """The return a pending visit counts as: every remaining step a sure contact (the worst)."""
        cfg = self.cfg
        return -cfg.nan_cost * (1 - cfg.discount ** (cfg.depth + cfg.rollout_steps)) / (1 - cfg.discount) \
            if cfg.discount < 1 else -cfg.nan_cost * (cfg.depth + cfg.rollout_steps)

    def _select_batch(self, root: _Node, count: int) -> list[list[_Node]]:
        """Up to ``count`` distinct paths from ``root`` (virtual visits steer them apart)."""
        paths: list[list[_Node]] = []
        for _ in range(count):
            path = self._select(root)
            if any(path[-1] is p[-1] for p in paths):
                break  # the tree has no other leaf worth a pick now
            paths.append(path)
            for node in path:
                node.pending += 1
        for path in paths:
            for node in path:
                node.pending = 0
        return paths

    def _backup(self, path: list[_Node], value: float) -> None:
        # value: return from the last node of the path onwards
        for node in reversed(path):
            node.visits += 1
            node.value_sum += value
            value = node.reward + self.cfg.discount * value

    def plan(self, states: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        states = np.asarray(states, dtype=np.float64)
        k = states.shape[0]
        roots = [_Node(states[i], 0.0, 0) for i in range(k)]
        n_actions = self.spec.dim
        actions = one_hot(np.arange(n_actions), n_actions)[:, None]  # (A, 1, A)
        gammas = cfg.discount ** np.arange(cfg.rollout_steps)
        left = [cfg.expansions] * k  # leaves each tree may still expand
        while any(left):
            paths = []
            for i, root in enumerate(roots):
                if not left[i]:
                    continue
                picked = self._select_batch(root, min(cfg.leaves, left[i])) if cfg.leaves > 1 else [self._select(root)]
                left[i] -= len(picked)
                paths += picked
            grow = [i for i, p in enumerate(paths) if p[-1].depth < cfg.depth]
            for i, p in enumerate(paths):
                if i not in grow:  # at the depth limit: back up what the leaf already knows
                    self._backup(p[:-1], p[-1].reward + cfg.discount * p[-1].value())
            if not grow:
                continue
            leaves = np.stack([paths[i][-1].state for i in grow])
            nxt, p1 = self.model.rollout(np.repeat(leaves, n_actions, axis=0), np.tile(actions, (len(grow), 1, 1)))
            children = nxt[:, 0]
            rewards = -np.nan_to_num(self.cost(nxt, p1)[:, 0], nan=cfg.nan_cost)
            if cfg.rollout_steps:
                rand = one_hot(self.rng.integers(n_actions, size=(len(children), cfg.rollout_steps)), n_actions)
                pred, pr = self.model.rollout(children, rand)
                values = -(np.nan_to_num(self.cost(pred, pr), nan=cfg.nan_cost) * gammas).sum(-1)
            else:
                values = np.zeros(len(children))
            for j, i in enumerate(grow):
                leaf = paths[i][-1]
                sl = slice(j * n_actions, (j + 1) * n_actions)
                leaf.children = [_Node(s, float(r), leaf.depth + 1) for s, r in zip(children[sl], rewards[sl])]
                for child, v in zip(leaf.children, values[sl]):
                    child.visits, child.value_sum = 1, float(v)
                best = max(r + cfg.discount * v for r, v in zip(rewards[sl], values[sl]))
                self._backup(paths[i], best)
        choice = []
        for root in roots:
            q = np.array([c.reward + cfg.discount * c.value() for c in root.children])
            choice.append(int(self.rng.choice(np.flatnonzero(q >= q.max() - 1e-12))))
        return one_hot(np.array(choice), n_actions)
