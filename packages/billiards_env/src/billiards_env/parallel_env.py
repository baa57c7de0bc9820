"""PettingZoo ParallelEnv: every ball is an agent."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from .adapters import (
    OBSERVATION_VIEWS,
    Renderer,
    agent_row_order,
    ball_action_space,
    check_observation_type,
    check_render,
    ego_action_space,
    observation_space,
    observe,
    reset_world,
    state_space,
)
from .config import BilliardsConfig, get_config
from .physics import DISCRETE_DIRECTIONS, World, check_discrete_action, check_vector_action
from .render import check_ball_colors


class BilliardsParallelEnv(ParallelEnv):
    """Billiards world where every ball is a PettingZoo agent.

    ## Agents

    ``possible_agents = ["ego", "ball_1", ..., "ball_{n-1}"]``; ``"ego"`` is
    ball 0, the red one. No agent is ever removed before the end of the
    episode.

    ## Action spaces

    | agent | preset action mode | space | meaning |
    |---|---|---|---|
    | ``ego`` | ``discrete`` (avoid-discrete) | ``Discrete(9)`` | sets the ego velocity to ``0.6 * dir[k]``: stay, +x, +y, (+a,+a), -x, -y, (-a,-a), (-a,+a), (+a,-a), a = 1/sqrt(2) |
    | ``ego`` | ``continuous`` (avoid-continuous, avoid-crowded) | ``Box(-2, 2, (2,), float32)`` | acceleration: velocity += 0.5 * a per step, speed capped at 2 |
    | ``ego`` | ``none`` (billiards, gravity, multi-billiards) | ``Box(-1, 1, (2,), float32)`` | as ``ball_i`` |
    | ``ball_i`` | all | ``Box(-1, 1, (2,), float32)`` | acceleration: velocity += 0.2 * a per step; while a != 0 the speed is capped at 0.6; a = 0 is free billiard motion |
    | ``ball_i``, ``shared_action_space=True`` | ``discrete`` | ``Discrete(9)`` | acceleration ``DISCRETE_DIRECTIONS[k]`` (unit vectors; 0 = free motion) |
    | ``ball_i``, ``shared_action_space=True`` | ``continuous`` | ``Box(-2, 2, (2,), float32)`` | acceleration a / 2 |

    ``shared_action_space=True`` gives every agent the ego's space (one policy for
    all balls: SuperSuit's ``pettingzoo_env_to_vec_env_v1`` refuses inconsistent
    spaces); the ball's own acceleration is then mapped from it as in the table.

    Out-of-range finite continuous actions are clipped to the box. Wrong
    shape or dtype, NaN or inf raise ``InvalidActionError`` (a ``ValueError``)
    and leave the world unchanged. The controlled ego is kinematic: when it
    touches a ball it stops for the rest of the step and the ball reflects as
    off a static wall (``contact_rule``: always under ``"stove"``, v0; only while
    it approaches the ego under ``"elastic"``, v1).

    ## Observation spaces

    Every agent observes the whole world, in one of two views:

    | ``observation_view`` | what each agent gets |
    |---|---|
    | ``"global"`` (default) | the same observation for every agent: row i = ball i, ego first (in pixels the ego is red) |
    | ``"agent"`` | agent-centric: the world with the balls renumbered so that the agent is first, then the others in ball order (a ball sees the ego second; the ego's view is the global one); in pixels the agent's own ball is red |

    The agent view lets a policy shared between agents (SuperSuit's parameter
    sharing, RLlib, TorchRL) tell which ball it acts for; the role (ego or ball)
    and identity are not in it: SuperSuit's ``agent_indicator_v0`` appends them.

    | ``observation_type`` | space (the same for every agent) |
    |---|---|
    | ``"state"`` (default) | ``Box((n, 4), float32)``: rows [x, y, vx, vy]; x, y in [0, size], speeds <= ``max_speed`` |
    | ``"flat"`` | ``Box((n * 4,), float32)``: the same rows concatenated (SB3/SuperSuit ``MlpPolicy``, RLlib's default encoders) |
    | ``"pixels"`` | ``Box(0, 255, (image_size, image_size, 3), uint8)`` |
    | ``"both"`` | ``Dict(state=..., pixels=...)`` |

    ``state()`` returns the float32 (n, 4) state (``state_space``).

    ## Rewards

    ``ego``: -1 for each step in which it touches any other ball, else 0.
    ``ball_i``: +1 for each step in which it touches the ego (a pursuit
    objective; the scripted ``chaser`` pursues it), else 0.
    ``infos["ego"]["contacts"]`` is the number of balls the ego touched in the
    step; ``infos["ball_i"]["touched_ego"]`` is a bool. ``reset()`` returns the
    same keys (0 and False), as Minari's ``DataCollector`` needs.

    ## Starting state

    Ball centres uniform in the middle half of the box, the whole configuration
    redrawn until no pair overlaps; velocities normal, rescaled so that the norm
    of all velocities together is 0.5 (STOVE). ``reset(options={"state": s})``
    starts from a given (n, 4) state instead: every ball inside the box, no
    overlap, speeds <= ``max_speed`` (else ``InvalidStateError``).

    ## Episode end

    No termination. All agents are truncated after ``max_cycles`` steps
    (default 100); stepping after that, or before ``reset()``, raises
    ``RuntimeError``. The AEC view (``billiards_v0.env()``) checks each action at
    its own agent's turn (``InvalidActionError``, nothing stored, the env stays
    usable); its order errors are PettingZoo's ``OrderEnforcingWrapper``'s: a step
    before ``reset()`` raises ``AssertionError``, a step after every agent is done
    only warns.

    ## Version History

    * v1 (``billiards_v1``): ``contact_rule="elastic"``, so no ball stays inside
      the ego; the reasons and figures are in :class:`BilliardsEnv`'s Version
      History and docs/contact-rules.md.
    * v0 (``billiards_v0``): the paper's environment, STOVE's contact rule, kept
      bit for bit (bad reset states refused and STOVE's start sampler since 0.2).

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | ``preset`` | ``"avoid-continuous"`` | preset name or a ``BilliardsConfig`` |
    | ``observation_type`` | ``"state"`` | ``"state"``, ``"flat"``, ``"pixels"`` or ``"both"`` |
    | ``observation_view`` | ``"global"`` | ``"global"`` or ``"agent"`` (own row first) |
    | ``shared_action_space`` | False | every agent gets the ego's action space |
    | ``image_size`` | 32 | side of pixel observations |
    | ``ball_colors`` | ``"distinct"`` | colours of pixels and renders: ``"distinct"`` (one per ball) or ``"same"`` (hard mode: every ball but ball 0 the same green; with ``observation_view="agent"`` each agent sees itself red) |
    | ``render_mode`` | None | ``"human"`` (pygame window) or ``"rgb_array"`` |
    | ``render_size`` | 256 | side of rendered frames |
    | ``max_cycles`` | 100 | steps per episode |
    | ``**overrides`` | | any ``BilliardsConfig`` field, e.g. ``substeps=20`` |

    The env and its AEC view pickle (and deep-copy) with their episode.
    docs/ecosystem.md says which options to use with which library.
    """

    metadata = {
        "name": "billiards_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        preset: str | BilliardsConfig = "avoid-continuous",
        *,
        observation_type: str = "state",
        observation_view: str = "global",
        shared_action_space: bool = False,
        image_size: int = 32,
        ball_colors: str = "distinct",
        render_mode: str | None = None,
        render_size: int = 256,
        max_cycles: int = 100,
        **overrides: Any,
    ) -> None:
        self.config = get_config(preset, **overrides)
        check_observation_type(observation_type, image_size)
        self.ball_colors = check_ball_colors(ball_colors)
        if observation_view not in OBSERVATION_VIEWS:
            raise ValueError(f"observation_view must be one of {OBSERVATION_VIEWS}, got {observation_view!r}")
        if not isinstance(shared_action_space, bool):
            raise ValueError(f"shared_action_space must be a bool, got {shared_action_space!r}")
        check_render(render_mode, render_size, self.metadata["render_modes"])
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1:
            raise ValueError(f"max_cycles must be a positive int, got {max_cycles!r}")
        self.observation_type = observation_type
        self.observation_view = observation_view
        self.shared_action_space = shared_action_space
        self.image_size = image_size
        self.render_mode = render_mode
        self.render_size = render_size
        self.max_cycles = max_cycles
        self.world = World(self.config)
        n = self.config.n_balls
        self.possible_agents = ["ego"] + [f"ball_{i}" for i in range(1, n)]
        self.agents: list[str] = []
        obs_space = observation_space(self.config, observation_type, image_size)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        ego_space = ego_action_space(self.config)
        ball_space = ego_space if shared_action_space else ball_action_space()
        self.action_spaces = {a: ball_space for a in self.possible_agents[1:]}
        self.action_spaces["ego"] = ego_space
        self._agent_rows = {a: agent_row_order(n, i) for i, a in enumerate(self.possible_agents)}
        self.state_space = state_space(self.config)
        self.np_random, self.np_random_seed = seeding.np_random()
        self.num_cycles = 0
        self._reset_done = False
        self._renderer = Renderer(self.world, render_mode, render_size, self.metadata["render_fps"],
                                  self.metadata["name"], self.ball_colors)

    def observation_space(self, agent: str):
        return self.observation_spaces[self._known(agent)]

    def action_space(self, agent: str):
        return self.action_spaces[self._known(agent)]

    def _known(self, agent: str) -> str:
        if agent not in self.observation_spaces:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.possible_agents}")
        return agent

    def check_action(self, agent: str, action: Any) -> None:
        """Raise ``InvalidActionError`` if ``action`` is not valid for ``agent``
        (``KeyError`` for an unknown agent); changes nothing."""
        self._known(agent)
        if agent == "ego":
            self.world.check_actions(action, None)
        else:
            self._ball_acceleration(agent, action)

    def _ball_acceleration(self, agent: str, action: Any) -> Any:
        """A ball's action as the world takes it: an acceleration in [-1, 1]^2.
        Under ``shared_action_space`` a ball acts in the ego's space: ``Discrete(9)``
        picks the unit direction ``DISCRETE_DIRECTIONS[k]`` (0: none), a
        ``Box(-b, b)`` action is divided by ``b``."""
        if not self.shared_action_space or self.config.action_mode == "none":
            return check_vector_action(action, 1.0, agent)
        if self.config.action_mode == "discrete":
            return DISCRETE_DIRECTIONS[check_discrete_action(action, agent)]
        bound = self.config.ego_action_bound
        return check_vector_action(action, bound, agent) / bound

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None or not self._reset_done:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        reset_world(self.world, self.np_random, options)
        self.agents = self.possible_agents[:]
        self.num_cycles = 0
        self._reset_done = True
        obs = self._observations()
        infos = self._infos(0, frozenset())  # step's keys, as Minari's DataCollector needs
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def step(self, actions: dict[str, Any]):
        if not self._reset_done:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError(f"the episode ended after {self.max_cycles} cycles; call reset()")
        if not isinstance(actions, dict):
            raise TypeError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
        unknown = [a for a in actions if a not in self.agents]
        if unknown:
            raise KeyError(f"unknown agent(s) {unknown}; agents are {self.agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise KeyError(f"missing action(s) for agent(s) {missing}")
        others = [self._ball_acceleration(a, actions[a]) for a in self.agents[1:]]
        contacts = self.world.step(actions["ego"], others)  # validates before changing anything
        touched = self.world.touched
        self.num_cycles += 1
        truncated = self.num_cycles >= self.max_cycles
        rewards = {"ego": -1.0 if contacts else 0.0}
        for i, agent in enumerate(self.agents[1:], start=1):
            rewards[agent] = 1.0 if i in touched else 0.0
        infos = self._infos(contacts, touched)
        obs = self._observations()
        terminations = {a: False for a in self.agents}
        truncations = {a: truncated for a in self.agents}
        if truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def _infos(self, contacts: int, touched: frozenset[int]) -> dict[str, dict]:
        infos: dict[str, dict] = {"ego": {"contacts": contacts}}
        for i, agent in enumerate(self.agents[1:], start=1):
            infos[agent] = {"touched_ego": i in touched}
        return infos

    def _observations(self) -> dict[str, Any]:
        state = self.world.get_state()
        cfg, kind, size = self.config, self.observation_type, self.image_size
        if self.observation_view == "agent":
            # the world with the balls renumbered so that the agent is ball 0
            return {a: observe(state[self._agent_rows[a]], cfg, kind, size, self.ball_colors) for a in self.agents}
        obs = observe(state, cfg, kind, size, self.ball_colors)
        # Every agent sees the same world; give each its own copy so that an
        # agent's buffer can be changed without touching the others'.
        return {a: _copy(obs) for a in self.agents}

    def state(self) -> np.ndarray:
        return self.world.get_state().astype(np.float32)

    def render(self):
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()


def _copy(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {k: v.copy() for k, v in obs.items()}
    return obs.copy()
