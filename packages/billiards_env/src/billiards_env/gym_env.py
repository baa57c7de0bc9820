"""Gymnasium view of the ego ball; the other balls follow scripted policies."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from .adapters import (
    Renderer,
    check_observation_type,
    check_render,
    ego_action_space,
    observation_space,
    observe,
    reset_world,
)
from .config import BilliardsConfig, get_config
from .physics import World
from .policies import get_ball_policy
from .render import check_ball_colors


class BilliardsEnv(gym.Env):
    """The billiards world seen by the red ego ball (ball 0).

    ## Action space

    | preset | space | meaning |
    |---|---|---|
    | ``avoid-discrete`` | ``Discrete(9)`` | sets the ego velocity to ``0.6 * dir[k]``: stay, +x, +y, (+a,+a), -x, -y, (-a,-a), (-a,+a), (+a,-a), a = 1/sqrt(2) (STOVE) |
    | ``avoid-continuous``, ``avoid-crowded`` | ``Box(-2, 2, (2,), float32)`` | acceleration: velocity += 0.5 * a per step, speed capped at 2 |
    | ``billiards``, ``gravity``, ``multi-billiards`` | ``Box(-1, 1, (2,), float32)`` | the ego is an ordinary ball: velocity += 0.2 * a per step (0 = free motion) |

    Out-of-range finite continuous actions are clipped; wrong shapes or
    dtypes, NaN and inf raise ``InvalidActionError`` (a ``ValueError``) and
    leave the world unchanged.

    ## Observation space

    | ``observation_type`` | space |
    |---|---|
    | ``"state"`` (default) | ``Box((n, 4), float32)``: rows [x, y, vx, vy] of every ball, ego first |
    | ``"flat"`` | ``Box((n * 4,), float32)``: the same rows concatenated, for SB3's ``MlpPolicy``, RLlib's default encoders and other vector-input libraries |
    | ``"pixels"`` | ``Box(0, 255, (image_size, image_size, 3), uint8)``, ego red; with SB3's ``CnnPolicy`` at 32x32 use ``gnn_agent.baselines.cnn.SmallCNN`` (NatureCNN needs >= 36 px) |
    | ``"both"`` | ``Dict(state=..., pixels=...)`` |

    docs/ecosystem.md says which to use with which library.

    ## Reward

    -1 for each step in which the ego touches another ball, else 0.
    ``info["contacts"]`` is the number of balls touched in the step (0 in
    ``reset()``'s info, which has the same keys as ``step()``'s). The
    collision rate of an episode is the fraction of its steps with reward -1.

    ## Starting state

    STOVE's distribution (centres uniform in the middle half of the box, the
    whole configuration redrawn until no pair overlaps, total velocity norm
    0.5); ``reset(options={"state": s})`` starts from a given (n, 4) state, which
    must have every ball inside the box, no overlap and speeds <= ``max_speed``
    (else ``InvalidStateError``, the world unchanged).

    ## Episode end

    Never terminates. The registered ids truncate after 100 steps
    (``max_episode_steps=100``, Gymnasium's ``TimeLimit``). ``step()`` before
    ``reset()`` raises ``RuntimeError`` on the class itself, and Gymnasium's
    ``ResetNeeded`` through ``gym.make`` (its ``OrderEnforcing`` wrapper).

    ## Version History

    * v1 (``Billiards-Avoid-v1, Billiards-AvoidDiscrete-v1, Billiards-AvoidCrowded-v1``): ``contact_rule="elastic"``. Under STOVE's rule a ball's
      normal velocity is negated at every touch, also while it already moves away,
      and the ego moves one substep before its contacts are tested, so a ball can
      sink into the ego and flip back and forth inside it: measured with uniform
      random actions, 3.3% of continuous 100-step episodes overlap by more than 0.1
      and single contacts last up to thousands of steps in long episodes. The
      elastic rule reflects a ball only while it approaches the ego and tests
      contacts before the ego moves, so no ball overlaps the ego by more than one
      substep of travel and nothing locks (docs/contact-rules.md has the figures).
    * v0 (``Billiards-*-v0``): the paper's environment, STOVE's contact rule, kept bit for
      bit for reproducing the paper and STOVE. Since billiards-env 0.2 a reset
      state that overlaps, reaches into a wall or exceeds ``max_speed`` is refused
      (``InvalidStateError``), and starts are drawn as STOVE draws them (the whole
      configuration again until no pair overlaps).

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | ``preset`` | ``"avoid-continuous"`` | preset name or a ``BilliardsConfig`` |
    | ``ball_policy`` | ``"passive"`` | other balls: ``"passive"`` (free motion), ``"random"`` or ``"chaser"`` (steer toward the ego) |
    | ``observation_type`` | ``"state"`` | ``"state"``, ``"flat"``, ``"pixels"`` or ``"both"`` |
    | ``image_size`` | 32 | side of pixel observations |
    | ``render_mode`` | None | ``"human"`` or ``"rgb_array"`` |
    | ``render_size`` | 256 | side of rendered frames |
    | ``ball_colors`` | ``"distinct"`` | colours of pixels and renders: ``"distinct"`` (one per ball) or ``"same"`` (hard mode: every non-ego ball the same green) |
    | ``**overrides`` | | any ``BilliardsConfig`` field, e.g. ``contact_rule="elastic"`` |

    The env pickles (and deep-copies) with its episode: a copy goes on exactly as
    the original. An unknown argument raises ``UnknownConfigFieldError`` (an
    ``InvalidConfigError`` and a ``TypeError``).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        preset: str | BilliardsConfig = "avoid-continuous",
        *,
        ball_policy: str = "passive",
        observation_type: str = "state",
        image_size: int = 32,
        render_mode: str | None = None,
        render_size: int = 256,
        ball_colors: str = "distinct",
        **overrides: Any,
    ) -> None:
        self.config = get_config(preset, **overrides)
        self.ball_colors = check_ball_colors(ball_colors)
        check_observation_type(observation_type, image_size)
        check_render(render_mode, render_size, self.metadata["render_modes"])
        self.ball_policy_name = ball_policy
        self._ball_policy = get_ball_policy(ball_policy)
        self._passive = ball_policy == "passive"
        self.observation_type = observation_type
        self.image_size = image_size
        self.render_mode = render_mode
        self.render_size = render_size
        self.world = World(self.config)
        self.observation_space = observation_space(self.config, observation_type, image_size)
        self.action_space = ego_action_space(self.config)
        self._needs_reset = True
        self._renderer = Renderer(self.world, render_mode, render_size, self.metadata["render_fps"], "Billiards",
                                  ball_colors)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        reset_world(self.world, self.np_random, options)
        self._needs_reset = False
        if self.render_mode == "human":
            self.render()
        return self._observe(), {"contacts": 0}  # step's keys, as Minari's DataCollector needs

    def step(self, action: Any):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        others = None if self._passive else self._ball_policy(self.world.get_state(), self.np_random)
        contacts = self.world.step(action, others)
        if self.render_mode == "human":
            self.render()
        return self._observe(), -1.0 if contacts else 0.0, False, False, {"contacts": contacts}

    def _observe(self):
        return observe(self.world.get_state(), self.config, self.observation_type, self.image_size, self.ball_colors)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
