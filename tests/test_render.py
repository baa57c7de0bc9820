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


# ---------------------------------------------------------------- observations stay plain
#: sha256 of draw(STATE) at 32x32, and of the pixel observations of a fixed-seed episode, taken before
#: video frames got walls, labels and contact marks: observations and datasets must not change
PLAIN_FRAME_SHA256 = "07ff35590205cf795314791d47574076fa11aa4e1ac20e07ebb60962f6dbf889"
PIXEL_EPISODE_SHA256 = "755d759881f653e2e975c4af5fd5b2986703ff9f62b4a9e0006d5fa12980d17c"


def test_observation_pixels_are_unchanged_by_the_video_decorations():
    import hashlib

    assert hashlib.sha256(draw(STATE[:, :2], 1.0, 10.0, 32).tobytes()).hexdigest() == PLAIN_FRAME_SHA256
    env = BilliardsEnv("avoid-continuous", observation_type="pixels")
    obs, _ = env.reset(seed=3)
    h = hashlib.sha256(obs.tobytes())
    for _ in range(20):
        obs, *_ = env.step(np.array([1.0, -0.5], np.float32))
        h.update(obs.tobytes())
    assert h.hexdigest() == PIXEL_EPISODE_SHA256


def test_dataset_images_are_the_plain_frames():
    from billiards_env import datasets

    ds = datasets.generate("avoid-discrete", "random", 2, 5, seed=0, workers=1, progress=False)
    np.testing.assert_array_equal(ds.images, draw(ds.states[..., :2], 1.0, 10.0, 32))


# ---------------------------------------------------------------- video frames
def test_video_frames_draw_walls_label_step_and_contact():
    from billiards_env.render import CONTACT_COLOR, WALL_COLOR, video_frames

    size = 96
    positions = np.stack([STATE[:, :2], STATE[:, :2]])
    frames = video_frames(positions, 1.0, 10.0, size, label="gt-mpc H=10", contacts=[False, True], total_steps=100)
    wall = max(2, size // 64)
    strip = (frames.shape[1] - size - 2 * wall) // 2
    assert frames.shape == (2, size + 2 * wall + 2 * strip, size + 2 * wall, 3)
    box = frames[0, strip + wall : strip + wall + size, wall : wall + size]
    np.testing.assert_array_equal(box, draw(STATE[:, :2], 1.0, 10.0, size))  # the balls as observations draw them
    # the walls: a grey line all around the box
    for edge in (frames[0, strip, :], frames[0, -strip - 1, :], frames[0, strip:-strip, 0], frames[0, strip:-strip, -1]):
        assert (edge == WALL_COLOR).all()
    # text above (the label) and below (the step counter)
    assert frames[0, :strip].max() > 150 and frames[0, -strip:].max() > 150
    # a contact frame: a white ring around the ego (outside the ball: the box differs only there) and "contact"
    hit = frames[1, strip + wall : strip + wall + size, wall : wall + size]
    changed = np.argwhere((hit != box).any(-1))
    ego = np.array([size * 0.25, size * 0.25])  # (row, column) of the ego at (2.5, 7.5)
    dist = np.linalg.norm(changed + 0.5 - ego, axis=1)
    assert len(changed) > 20 and dist.min() > size / 10 - 1 and dist.max() < size / 10 + 6
    assert (hit == CONTACT_COLOR).all(-1).sum() > 20
    right = frames[:, -strip:, frames.shape[2] // 2 :]
    assert right[0].max() < 100 < right[1].max()  # "contact" only on the contact frame
    assert not np.array_equal(frames[0, -strip:], video_frames(positions[:1], 1.0, 10.0, size, first_step=7)[0, -strip:])


def test_video_frames_cut_a_long_label_and_check_their_input():
    from billiards_env.render import video_frames

    long = video_frames(STATE[None, :, :2], 1.0, 10.0, 64, label="x" * 200)
    assert long.shape[2] == 64 + 2 * 2  # the label never widens the frame
    with pytest.raises(ValueError, match="contacts"):
        video_frames(STATE[None, :, :2], 1.0, 10.0, 64, contacts=[True, False])
    with pytest.raises(ValueError, match="positions"):
        video_frames(STATE[:, :2], 1.0, 10.0, 64)
