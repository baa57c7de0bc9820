"""Batched Cross-Entropy-Method MPC with the iCEM improvements (Pinneri et al.
2020): clipped sampling, colored noise, a decaying population, elites kept
across iterations and shifted to the next decision, execution of the best
sequence found, and a warm start from the shifted last plan.

One ``plan`` call plans for K environments at once: every iteration sends all
K x population candidate sequences to the world model in a single batched
``rollout``. Cost of a sequence: the sum over the horizon, optionally
discounted, of a cost function of the predicted steps (default: the predicted
contacts, :func:`~gnn_agent.planning.objective.avoidance_cost`); a NaN or
diverged rollout costs +inf (ranks worst). The actions come from an
:class:`~gnn_agent.planning.objective.ActionSpec`; discrete actions use a
categorical distribution per time step instead of a Gaussian (samples are
one-hot rows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..models.base import WorldModel, one_hot
from ..options import option, positive_int
from .objective import ActionSpec, CostFunction, avoidance_cost


@dataclass
class CEMConfig:
    horizon: int = 10
    population: int = option(64, "CEM: candidate sequences per iteration", positive_int)
    elites: int = option(8, "CEM: best candidates that update the distribution", positive_int)
    iterations: int = option(3, "CEM: iterations per decision", positive_int)
    population_decay: float = 1.0  # iCEM gamma: population shrinks by this factor per iteration
    noise_beta: float = 1.0  # colored noise exponent (0: white, 2: smoother)
    init_std: float = 0.5  # initial std, in units of the action bound
    alpha: float = 0.1  # smoothing of mean/std updates
    keep_elites: float = 0.3  # fraction of elites carried to the next iteration and decision
    discount: float = 1.0
    categorical_smoothing: float = 0.1  # discrete: mix of the elite frequencies with uniform

    def validate(self) -> None:
        for name in ("horizon", "population", "elites", "iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.elites > self.population:
            raise ValueError(f"elites ({self.elites}) must be <= population ({self.population})")
        if not 0 < self.population_decay <= 1:
            raise ValueError("population_decay must be in (0, 1]")
        if not 0 < self.discount <= 1:
            raise ValueError("discount must be in (0, 1]")


def colored_noise(beta: float, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise with power spectrum ~ 1/f^beta along the last axis, unit variance."""
    n = shape[-1]
    if beta == 0 or n < 2:
        return rng.standard_normal(shape)
    freqs = np.fft.rfftfreq(n)
    freqs[0] = freqs[1]
    scale = freqs ** (-beta / 2)
    spec = (rng.standard_normal((*shape[:-1], len(freqs))) + 1j * rng.standard_normal((*shape[:-1], len(freqs)))) * scale
    x = np.fft.irfft(spec, n=n, axis=-1)
    # unit variance in expectation (one factor for every sample, so low-frequency offsets survive):
    # irfft drops the imaginary parts of the DC (and, for even n, the Nyquist) terms
    weights = np.full(len(freqs), 4.0)
    weights[0] = 1.0
    if n % 2 == 0:
        weights[-1] = 1.0
    return x / (np.sqrt((weights * scale**2).sum()) / n)


def sequence_cost(step_costs: np.ndarray, discount: float) -> np.ndarray:
    """(..., H) costs of the steps -> (...) cost of the sequences; non-finite rollouts cost +inf."""
    weights = discount ** np.arange(step_costs.shape[-1])
    cost = (step_costs * weights).sum(-1)
    return np.where(np.isfinite(cost), cost, np.inf)


class CEMPlanner:
    """``plan(states (K, n, 4)) -> actions (K, A)``; keeps a warm-start plan per environment.

    ``cost`` scores the predicted steps (default: the contact probabilities); ``action_spec``
    the actions to search (default: the model's, :meth:`ActionSpec.for_model`)."""

    def __init__(self, model: WorldModel, config: CEMConfig | None = None, seed: int | None = 0, *,
                 cost: CostFunction = avoidance_cost, action_spec: ActionSpec | None = None) -> None:
        self.model = model
        self.cfg = config or CEMConfig()
        self.cfg.validate()
        self.cost = cost
        self.spec = action_spec or ActionSpec.for_model(model)
        self.discrete, self.bound, self.dim = self.spec.discrete, self.spec.bound, self.spec.dim
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self._mean: np.ndarray | None = None  # (K, H, A): Gaussian mean or categorical probabilities
        self._elites: np.ndarray | None = None  # (K, E, H, A) kept for the next decision

    def _initial(self, k: int) -> np.ndarray:
        h = self.cfg.horizon
        if self.discrete:
            return np.full((k, h, self.dim), 1.0 / self.dim)
        return np.zeros((k, h, self.dim))

    def _shift(self, x: np.ndarray, fill: np.ndarray) -> np.ndarray:
        return np.concatenate([x[..., 1:, :], fill], axis=-2)

    def _sample(self, mean: np.ndarray, std: np.ndarray, count: int) -> np.ndarray:
        k, h, a = mean.shape
        if self.discrete:
            cum = np.cumsum(mean, axis=-1)[:, None]  # (K, 1, H, A)
            u = self.rng.random((k, count, h, 1))
            idx = (u > cum).sum(-1).clip(max=a - 1)
            return one_hot(idx, a)
        noise = colored_noise(self.cfg.noise_beta, (k, count, a, h), self.rng).transpose(0, 1, 3, 2)
        return np.clip(mean[:, None] + std[:, None] * noise, -self.bound, self.bound)  # clipped sampling

    def plan(self, states: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        states = np.asarray(states, dtype=np.float64)
        k = states.shape[0]
        if self._mean is None or self._mean.shape[0] != k:
            self._mean, self._elites = self._initial(k), None
        mean = self._mean
        std = np.full(mean.shape, cfg.init_std * self.bound)
        best_seq = np.zeros((k, cfg.horizon, self.dim))
        best_cost = np.full(k, np.inf)
        kept = self._elites
        n_keep = max(1, int(round(cfg.keep_elites * cfg.elites)))
        for it in range(cfg.iterations):
            count = max(cfg.elites * 2, int(cfg.population * cfg.population_decay**it))
            cand = self._sample(mean, std, count)
            if kept is not None:
                cand = np.concatenate([cand, kept], axis=1)
            if it == cfg.iterations - 1 and not self.discrete:
                cand = np.concatenate([cand, mean[:, None]], axis=1)  # iCEM: also try the mean
            c = cand.shape[1]
            pred, p = self.model.rollout(np.repeat(states, c, axis=0), cand.reshape(k * c, cfg.horizon, self.dim))
            cost = sequence_cost(self.cost(pred, p).reshape(k, c, cfg.horizon), cfg.discount)
            # break ties between equal costs (common with the true simulator) at random
            order = np.argsort(cost + 1e-9 * self.rng.random(cost.shape), axis=1)
            elite_idx = order[:, : cfg.elites]
            elites = np.take_along_axis(cand, elite_idx[:, :, None, None], axis=1)
            improved = cost[np.arange(k), order[:, 0]] < best_cost
            best_seq[improved] = cand[np.arange(k), order[:, 0]][improved]
            best_cost = np.minimum(best_cost, cost[np.arange(k), order[:, 0]])
            if self.discrete:
                freq = elites.mean(axis=1)
                target = (1 - cfg.categorical_smoothing) * freq + cfg.categorical_smoothing / self.dim
                mean = (1 - cfg.alpha) * target + cfg.alpha * mean
            else:
                mean = (1 - cfg.alpha) * elites.mean(axis=1) + cfg.alpha * mean
                std = (1 - cfg.alpha) * elites.std(axis=1) + cfg.alpha * std
            kept = elites[:, :n_keep]
        # warm start: shift the plan and the kept elites by one step
        self.last_mean = mean
        fill = self._initial(k)[:, :1]
        self._mean = self._shift(mean, fill)
        if self.discrete:
            tail = one_hot(self.rng.integers(self.dim, size=(k, n_keep, 1)), self.dim)
        else:
            tail = np.zeros((k, n_keep, 1, self.dim))
        self._elites = self._shift(kept, tail)
        self.last_cost = best_cost
        self.last_plan = best_seq  # (K, H, A): the sequences whose first actions are returned
        return best_seq[:, 0]
