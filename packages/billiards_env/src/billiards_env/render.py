"""Frames of the world (numpy rasterizer), the frames of videos, and the pygame window.

Observation pixels, ``render_mode="rgb_array"`` and ``render_mode="human"``
all come from :func:`draw`; the window only shows the array it returns, so
the two render modes draw the same frame. Image row 0 is the top of the box
(y up, x to the right); ball 0 (the ego) is red.

Videos (the GIFs of demos, recordings, evaluations and comparisons) come
from :func:`video_frames`: the same balls inside a drawn wall, with a label,
a step counter and a ring around the ego on a contact step. Only videos get
these marks; observations and datasets keep :func:`draw`'s plain frames.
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


#: side of the box in video frames, pixels (observations default to 32)
VIDEO_SIZE = 192
WALL_COLOR = (150, 150, 150)
TEXT_COLOR = (230, 230, 230)
#: the ring around the ego and the "contact" mark of a contact step
CONTACT_COLOR = (255, 255, 255)
CONTACT_TEXT_COLOR = (255, 90, 90)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # FreeType (Pillow >= 10.1)
    except (TypeError, OSError, ImportError):  # pragma: no cover - Pillow without FreeType: the bitmap font
        return ImageFont.load_default()


def _fit(pen, text: str, font, width: float) -> str:
    """``text``, cut and ended with an ellipsis where it is wider than ``width`` pixels."""
    if pen.textlength(text, font=font) <= width:
        return text
    while text and pen.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."


def video_frames(positions: np.ndarray, radius: float, box_size: float, size: int = VIDEO_SIZE, *, label: str = "",
                 contacts: np.ndarray | None = None, first_step: int = 0, total_steps: int | None = None) -> np.ndarray:
    """Frames (T, H, W, 3) of a video of ball ``positions`` (T, n, 2): :func:`draw`'s frame of the
    box at ``size`` pixels inside a grey wall, ``label`` above it, "step k" (k = ``first_step``
    + frame index, "k/total_steps" if given) below it, and on a frame whose ``contacts`` entry
    is true a white ring around the ego and "contact" beside the step counter.

    Frame t of an episode is the state after step t (frame 0 the reset state), so ``contacts[t]``
    is whether step t had an ego contact (False for frame 0).
    """
    from PIL import Image, ImageDraw

    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must be (T, n, 2), got shape {pos.shape}")
    count = len(pos)
    hits = np.zeros(count, bool) if contacts is None else np.asarray(contacts, bool).reshape(-1)
    if len(hits) != count:
        raise ValueError(f"contacts has {len(hits)} entries for {count} frames")
    wall = max(2, size // 64)
    font_px = max(10, size // 14)
    strip = font_px + 6
    width, height = size + 2 * wall, size + 2 * wall + 2 * strip
    font = _font(font_px)
    boxes = draw(pos, radius, box_size, size)
    frames = np.zeros((count, height, width, 3), np.uint8)
    frames[:, strip : height - strip] = WALL_COLOR
    frames[:, strip + wall : strip + wall + size, wall : wall + size] = boxes
    scale = size / box_size
    ring = radius * scale + max(2, size // 48)
    label = _fit(ImageDraw.Draw(Image.new("RGB", (1, 1))), label, font, width - 6)
    for t in range(count):
        image = Image.fromarray(frames[t])
        pen = ImageDraw.Draw(image)
        pen.text((3, 3), label, fill=TEXT_COLOR, font=font)
        step = first_step + t
        pen.text((3, height - strip + 3), f"step {step}" + (f"/{total_steps}" if total_steps is not None else ""),
                 fill=TEXT_COLOR, font=font)
        if hits[t]:
            cx = wall + pos[t, 0, 0] * scale
            cy = strip + wall + (box_size - pos[t, 0, 1]) * scale
            pen.ellipse((cx - ring, cy - ring, cx + ring, cy + ring), outline=CONTACT_COLOR, width=max(2, size // 96))
            pen.text((width - 3, height - strip + 3), "contact", fill=CONTACT_TEXT_COLOR, font=font, anchor="ra")
        frames[t] = np.asarray(image)
    return frames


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
