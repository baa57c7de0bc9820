"""Policies with stable-baselines3's ``predict(obs, deterministic=True) -> (action, state)``."""

from __future__ import annotations

from typing import Any

import numpy as np

from .models.base import WorldModel
from .planning.cem import CEMConfig, CEMPlanner
from .planning.objective import ActionSpec, CostFunction, avoidance_cost


class MPCPolicy:
    """Model-predictive control: plan with ``planner`` on ``model``, execute the first action.

    ``obs`` is a state observation (n, 4) or a batch (K, n, 4) of K environments,
    planned together in one batched model call per CEM iteration. Returns an int
    (discrete) or a (2,) array per environment, as the env's action space expects.
    With the true simulator (:class:`~gnn_agent.SimulatorModel`) this is the
    ground-truth MPC baseline. ``cost`` and ``action_spec`` go to the planner
    (defaults: the avoidance cost, the model's actions); ``planner_kwargs`` are
    fields of its config (:class:`CEMConfig`, :class:`~gnn_agent.planning.MCTSConfig`).
    """

    def __init__(self, model: WorldModel, planner: str | Any = "cem", seed: int | None = 0, *,
                 cost: CostFunction = avoidance_cost, action_spec: ActionSpec | None = None, **planner_kwargs: Any):
        self.model = model
        spec = action_spec or ActionSpec.for_model(model)
        if planner == "cem":
            self.planner = CEMPlanner(model, CEMConfig(**planner_kwargs), seed=seed, cost=cost, action_spec=spec)
        elif planner == "mcts":
            from .planning.mcts import MCTSConfig, MCTSPlanner

            self.planner = MCTSPlanner(model, MCTSConfig(**planner_kwargs), seed=seed, cost=cost, action_spec=spec)
        elif hasattr(planner, "plan"):
            self.planner = planner
        else:
            raise ValueError(f"planner must be 'cem', 'mcts' or an object with plan(), got {planner!r}")
        self.discrete = spec.discrete

    def reset(self) -> None:
        self.planner.reset()

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        obs = np.asarray(obs)
        single = obs.ndim == 2
        batch = obs[None] if single else obs
        if batch.ndim != 3 or batch.shape[-1] != 4:
            raise ValueError(f"MPCPolicy needs state observations (n, 4) or (K, n, 4), got shape {obs.shape}")
        actions = self.planner.plan(batch.astype(np.float64))
        if self.discrete:
            actions = actions.argmax(-1) if actions.ndim == 2 else actions
            return (int(actions[0]) if single else actions.astype(np.int64)), None
        actions = actions.astype(np.float32)
        return (actions[0] if single else actions), None


class PixelMPCPolicy(MPCPolicy):
    """:class:`MPCPolicy` acting from pixels with a :class:`~gnn_agent.models.pixel.PixelWorldModel`.

    ``obs`` is a frame (H, W, 3) or a batch (K, H, W, 3) of K environments. The policy keeps
    the history it needs (the last two tracked slot positions and velocities of each
    environment, :class:`~gnn_agent.models.pixel.FrameTracker`, and the actions it chose last,
    which it takes to be the ones the envs executed), infers the latent states from it and
    plans on them. :meth:`reset` clears it for all environments; ``episode_start`` (SB3's
    per-environment flags, as a VecEnv that resets environments on its own needs) for some."""

    #: what the evaluation feeds this policy (:func:`gnn_agent.evaluation.run_episodes`)
    observation_type = "pixels"

    def __init__(self, model, planner: str | Any = "cem", seed: int | None = 0, **kwargs: Any):
        from .models.pixel import FrameTracker

        super().__init__(model, planner, seed, **kwargs)
        self.tracker = FrameTracker(model)
        self.last_states: np.ndarray | None = None
        self.last_actions: np.ndarray | None = None  # (K, A) in the model's format: what led to the next frame

    @property
    def ball_colors(self) -> str:
        """The colours of the frames the model was trained on (the evaluation renders these)."""
        return self.model.ball_colors

    def reset(self) -> None:
        super().reset()
        self.tracker.reset()
        self.last_actions = None

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        obs = np.asarray(obs)
        single = obs.ndim == 3
        frames = obs[None] if single else obs
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"PixelMPCPolicy needs frames (H, W, 3) or (K, H, W, 3), got shape {obs.shape}")
        if self.last_actions is not None and len(self.last_actions) != len(frames):
            self.last_actions = None  # a new batch of environments
        self.last_states = self.tracker.update(frames, self.last_actions, episode_start)
        actions, _ = super().predict(self.last_states, deterministic=deterministic)
        acts = np.atleast_1d(np.asarray(actions))
        self.last_actions = np.eye(self.model.action_dim)[acts] if self.discrete else acts.reshape(len(frames), -1)
        return (actions[0] if single else actions), None


class RandomPolicy:
    """Uniform random actions of an action space (seeded)."""

    def __init__(self, action_space, seed: int | None = 0) -> None:
        self.action_space = action_space
        self.action_space.seed(seed)

    def reset(self) -> None:
        pass

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        obs = np.asarray(obs)
        if obs.ndim == 3:
            return np.stack([np.asarray(self.action_space.sample()) for _ in range(obs.shape[0])]), None
        return self.action_space.sample(), None
