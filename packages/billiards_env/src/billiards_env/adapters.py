"""Pieces shared by the PettingZoo and Gymnasium adapters: argument checks,
spaces, observations, reset and rendering."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from .config import BilliardsConfig
from .physics import N_DISCRETE_ACTIONS, World
from .render import Viewer, draw

OBSERVATION_TYPES = ("state", "flat", "pixels", "both")
#: PettingZoo view: "global" (every agent gets the same rows, ball i in row i) or
#: "agent" (the agent's own row first, then the others in ball order).
OBSERVATION_VIEWS = ("global", "agent")


def check_observation_type(observation_type: str, image_size: int) -> None:
    if observation_type not in OBSERVATION_TYPES:
        raise ValueError(f"observation_type must be one of {OBSERVATION_TYPES}, got {observation_type!r}")
    if isinstance(image_size, bool) or not isinstance(image_size, int) or not 8 <= image_size <= 1024:
        raise ValueError(f"image_size must be an int in [8, 1024], got {image_size!r}")


def state_space(config: BilliardsConfig) -> spaces.Box:
    """float32 (n, 4), rows [x, y, vx, vy]; speeds never exceed ``max_speed``."""
    n, s, v = config.n_balls, config.size, config.max_speed
    low = np.tile(np.array([0.0, 0.0, -v, -v], dtype=np.float32), (n, 1))
    high = np.tile(np.array([s, s, v, v], dtype=np.float32), (n, 1))
    return spaces.Box(low, high, dtype=np.float32)


def flat_state_space(config: BilliardsConfig) -> spaces.Box:
    """float32 (n * 4,): :func:`state_space` with its rows concatenated."""
    box = state_space(config)
    return spaces.Box(box.low.ravel(), box.high.ravel(), dtype=np.float32)


def observation_space(config: BilliardsConfig, observation_type: str, image_size: int) -> spaces.Space:
    pixels = spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
    if observation_type == "state":
        return state_space(config)
    if observation_type == "flat":
        return flat_state_space(config)
    if observation_type == "pixels":
        return pixels
    return spaces.Dict({"state": state_space(config), "pixels": pixels})


def ego_action_space(config: BilliardsConfig) -> spaces.Space:
    """The ego's action space of a config: Discrete(9), a Box of +-ego_action_bound, or a ball's box."""
    if config.action_mode == "discrete":
        return spaces.Discrete(N_DISCRETE_ACTIONS)
    if config.action_mode == "continuous":
        b = config.ego_action_bound
        return spaces.Box(-b, b, (2,), dtype=np.float32)
    return ball_action_space()


def ball_action_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


def observe(state: np.ndarray, config: BilliardsConfig, observation_type: str, image_size: int,
            ball_colors: str = "distinct") -> Any:
    """The observation of a (n, 4) state: float32 state (flat: its rows concatenated),
    uint8 pixels (drawn with the colour scheme ``ball_colors``), or a dict of both."""
    if observation_type == "state":
        return state.astype(np.float32)
    if observation_type == "flat":
        return state.astype(np.float32).ravel()
    pixels = draw(state[:, :2], config.radius, config.size, image_size, ball_colors)
    if observation_type == "pixels":
        return pixels
    return {"state": state.astype(np.float32), "pixels": pixels}


def agent_row_order(n: int, i: int) -> np.ndarray:
    """Row order of ball ``i``'s agent-centric view: ``i`` first, then the others in
    ball order (for every ball but the ego, the ego is the second row)."""
    return np.array([i] + [j for j in range(n) if j != i])


def check_render(render_mode: str | None, render_size: int, modes: list[str]) -> None:
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be one of {modes} or None, got {render_mode!r}")
    if isinstance(render_size, bool) or not isinstance(render_size, int) or not 16 <= render_size <= 2048:
        raise ValueError(f"render_size must be an int in [16, 2048], got {render_size!r}")


def reset_world(world: World, rng: np.random.Generator, options: dict | None) -> None:
    """Start an episode: from ``options["state"]`` if given (checked by
    :meth:`World.check_start_state`: inside the box, no overlap, speeds <= max_speed),
    else STOVE's distribution. Other option keys are ignored, as Gymnasium and
    PettingZoo envs do."""
    options = options or {}
    if "state" in options:
        world.set_state(world.check_start_state(options["state"]))
    else:
        world.set_state(world.sample_initial_state(rng))


class Renderer:
    """``render()`` for both adapters: a frame (rgb_array) or the window (human)."""

    def __init__(self, world: World, render_mode: str | None, render_size: int, fps: float, caption: str,
                 ball_colors: str = "distinct") -> None:
        self.world, self.mode, self.size, self.fps, self.caption = world, render_mode, render_size, fps, caption
        self.ball_colors = ball_colors
        self._viewer: Viewer | None = None

    def __getstate__(self) -> dict:
        # A pickled env carries its world, not its window: the copy opens its own
        # window at its first human render.
        return {**self.__dict__, "_viewer": None}

    def render(self) -> np.ndarray | None:
        if self.mode is None:
            return None
        cfg = self.world.config
        frame = draw(self.world.get_state()[:, :2], cfg.radius, cfg.size, self.size, self.ball_colors)
        if self.mode == "rgb_array":
            return frame
        if self._viewer is None:
            self._viewer = Viewer(max(self.size, 256), caption=self.caption)
        self._viewer.show(frame, self.fps)
        return None

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
