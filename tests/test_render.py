"""Pixel observations and the two render modes."""

import numpy as np
import pytest

from billiards_env import BilliardsEnv, billiards_v0
from billiards_env.render import draw

STATE = np.array([[2.5, 7.5, 0, 0], [7.5, 2.5, 0, 0], [7.5, 7.5, 0, 0]], dtype=float)


def test_pixels_show_the_red_ego_where_it_is():
    frame = draw(STATE[:, :2], 1.0, 10.0, 32)
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
    # x = 2.5 -> column 8, y = 7.5 -> row 8 (row 0 is the top of the box)
    assert tuple(frame[8, 8]) == (255, 0, 0)
    assert tuple(frame[24, 24]) == (0, 200, 0)  # ball_1 at (7.5, 2.5): green
    assert tuple(frame[8, 24]) == (40, 90, 255)  # ball_2 at (7.5, 7.5): blue
    assert tuple(frame[24, 8]) == (0, 0, 0)  # empty quarter: black
    # a ball covers about pi r^2 pixels (anti-aliased edge)
    ego_only = draw(STATE[:1, :2], 1.0, 10.0, 32)[..., 0].astype(float) / 255
    assert ego_only.sum() == pytest.approx(np.pi * (32 / 10) ** 2, rel=0.05)


@pytest.mark.parametrize("image_size", [16, 32, 64])
def test_image_size_is_configurable(image_size):
    env = BilliardsEnv(observation_type="pixels", image_size=image_size)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (image_size, image_size, 3)
    assert env.observation_space.contains(obs)


def test_both_observation_is_consistent():
    env = BilliardsEnv("avoid-discrete", observation_type="both")
    obs, _ = env.reset(seed=0, options={"state": STATE})
    np.testing.assert_array_equal(obs["state"], STATE.astype(np.float32))
    np.testing.assert_array_equal(obs["pixels"], draw(STATE[:, :2], 1.0, 10.0, 32))


def test_rgb_array_render():
    env = BilliardsEnv(render_mode="rgb_array", render_size=128)
    env.reset(seed=0, options={"state": STATE})
    frame = env.render()
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, draw(STATE[:, :2], 1.0, 10.0, 128))


def test_human_window_shows_the_rgb_array_frame():
    pygame = pytest.importorskip("pygame")
    human = BilliardsEnv(render_mode="human", render_size=256)
    rgb = BilliardsEnv(render_mode="rgb_array", render_size=256)
    for env in (human, rgb):
        env.reset(seed=0, options={"state": STATE})
    assert human.render() is None
    shown = pygame.surfarray.array3d(pygame.display.get_surface()).transpose(1, 0, 2)
    np.testing.assert_array_equal(shown, rgb.render())
    human.close()


def test_parallel_env_render_modes():
    env = billiards_v0.parallel_env(render_mode="rgb_array", render_size=64)
    env.reset(seed=0)
    assert env.render().shape == (64, 64, 3)
    assert billiards_v0.parallel_env().render() is None
