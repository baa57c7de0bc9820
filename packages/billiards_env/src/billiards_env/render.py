"""Frames of the world (numpy rasterizer) and the pygame window.

Observation pixels, ``render_mode="rgb_array"`` and ``render_mode="human"``
all come from :func:`draw`; the window only shows the array it returns, so
the two render modes draw the same frame. Image row 0 is the top of the box
(y up, x to the right); ball 0 (the ego) is red.
"""

from __future__ import annotations

import os

import numpy as np

#: Ball colours, ego first (cycled beyond 8 balls).
COLORS = np.array(
    [
        [255, 0, 0],  # ego: red
        [0, 200, 0],
        [40, 90, 255],
        [255, 215, 0],
        [220, 0, 220],
        [0, 210, 210],
        [255, 140, 0],
        [235, 235, 235],
    ],
    dtype=np.float32,
)


#: the ``ball_colors`` schemes: "distinct" (the default: :data:`COLORS`, one per ball) or "same"
#: (hard mode: the ego red, every other ball the same green, same brightness)
BALL_COLOR_SCHEMES = ("distinct", "same")


def check_ball_colors(scheme: str) -> str:
    if scheme not in BALL_COLOR_SCHEMES:
        raise ValueError(f"ball_colors must be one of {list(BALL_COLOR_SCHEMES)}, got {scheme!r}")
    return scheme


def ball_colors(n: int, scheme: str = "distinct") -> np.ndarray:
    """(n, 3) float32 colours of n balls, ego first: :data:`COLORS` cycled, or for ``scheme="same"``
    the ego's red and then ``COLORS[1]`` for every other ball (identical-looking balls)."""
    check_ball_colors(scheme)
    if scheme == "same":
        return COLORS[np.minimum(np.arange(n), 1)]
    return COLORS[np.arange(n) % len(COLORS)]


def draw(positions: np.ndarray, radius: float, box_size: float, image_size: int = 32,
         colors: str = "distinct") -> np.ndarray:
    """Rasterize balls at ``positions`` (..., n, 2) into uint8 frames (..., H, W, 3).

    Leading dimensions are a batch (e.g. a whole sequence at once). Edges are
    anti-aliased by pixel coverage; where balls overlap their colours add up
    and saturate (as in STOVE's renderer). Black background. ``colors``
    is a scheme of :data:`BALL_COLOR_SCHEMES` ("same": all non-ego balls alike).
    """
    pos = np.asarray(positions, dtype=np.float32)
    n = pos.shape[-2]
    px = box_size / image_size
    centres = (np.arange(image_size, dtype=np.float32) + 0.5) * px
    dx = centres[:, None] - pos[..., None, :, 0]  # (..., W, n)
    dy = centres[::-1, None] - pos[..., None, :, 1]  # (..., H, n): row 0 is the top of the box
    dist = np.sqrt(dx[..., None, :, :] ** 2 + dy[..., :, None, :] ** 2)  # (..., H, W, n)
    cover = np.clip((radius - dist) * np.float32(1.0 / px) + np.float32(0.5), 0.0, 1.0)
    frame = cover @ ball_colors(n, colors)  # (..., H, W, 3)
    return (np.minimum(frame, 255.0) + 0.5).astype(np.uint8)


class Viewer:
    """A pygame window that shows frames from :func:`draw` (pygame-ce)."""

    def __init__(self, window_size: int = 512, caption: str = "billiards") -> None:
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame  # imported lazily: only the human render mode needs it

        self._pg = pygame
        pygame.display.init()
        self.window = pygame.display.set_mode((window_size, window_size))
        pygame.display.set_caption(caption)
        self.clock = pygame.time.Clock()
        self.size = window_size

    def show(self, frame: np.ndarray, fps: float) -> None:
        pg = self._pg
        pg.event.pump()
        surface = pg.surfarray.make_surface(np.ascontiguousarray(frame.transpose(1, 0, 2)))
        if surface.get_size() != (self.size, self.size):
            surface = pg.transform.scale(surface, (self.size, self.size))
        self.window.blit(surface, (0, 0))
        pg.display.flip()
        if fps > 0:
            self.clock.tick(fps)

    def close(self) -> None:
        self._pg.display.quit()
