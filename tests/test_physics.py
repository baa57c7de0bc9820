"""Physics semantics and invariants of the pymunk world."""

import math

import numpy as np
import pytest

from billiards_env import World, get_config
from billiards_env.physics import DISCRETE_DIRECTIONS


def world(preset, state, **overrides):
    w = World(get_config(preset, **overrides))
    w.set_state(np.asarray(state, dtype=float))
    return w


def test_billiards_energy_is_conserved_over_10000_steps():
    w = World(get_config("billiards"))
    w.set_state(w.sample_initial_state(np.random.default_rng(7)))
    e0 = w.kinetic_energy()
    v0 = w.get_state()[:, 2:]
    directions = set()
    for _ in range(10_000):
        w.step(np.zeros(2))
        directions.add(tuple(np.sign(w.get_state()[:, 2:]).ravel()))
    rel = abs(w.kinetic_energy() - e0) / e0
    assert rel < 1e-6, rel
    # the balls really bounced: many velocity sign patterns were visited
    assert len(directions) > 20 and not np.allclose(w.get_state()[:, 2:], v0)


def test_multi_billiards_energy_is_conserved():
    w = World(get_config("multi-billiards"))
    w.set_state(w.sample_initial_state(np.random.default_rng(1)))
    e0 = w.kinetic_energy()
    for _ in range(2_000):
        w.step(np.zeros(2))
    assert abs(w.kinetic_energy() - e0) / e0 < 1e-6


@pytest.mark.parametrize(
    ("preset", "steps"),
    [("avoid-continuous", 100_000), ("avoid-crowded", 20_000), ("avoid-discrete", 20_000), ("multi-billiards", 20_000), ("gravity", 10_000)],
)
def test_extreme_random_actions_keep_balls_in_the_box(preset, steps):
    cfg = get_config(preset)
    w = World(cfg)
    rng = np.random.default_rng(0)
    w.set_state(w.sample_initial_state(rng))
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=float)
    bound = cfg.ego_action_bound if cfg.action_mode == "continuous" else 1.0
    lo, hi = np.inf, -np.inf
    fastest = 0.0
    for t in range(steps):
        ego = int(rng.integers(9)) if cfg.action_mode == "discrete" else corners[rng.integers(4)] * bound * 1.5
        balls = corners[rng.integers(4, size=cfg.n_balls - 1)]
        w.step(ego, balls)
        if t % 10 == 0:
            s = w.get_state()
            assert np.isfinite(s).all(), f"non-finite state at step {t}"
            lo, hi = min(lo, s[:, :2].min()), max(hi, s[:, :2].max())
            fastest = max(fastest, np.linalg.norm(s[:, 2:], axis=1).max())
    r = cfg.radius
    # centres stay inside the box; pymunk's contact slop lets a ball overlap a wall by < 10 %
    assert lo > 0.9 * r and hi < cfg.size - 0.9 * r, (lo, hi)
    assert fastest <= cfg.max_speed + 1e-9


def test_discrete_action_sets_the_ego_velocity():
    w = world("avoid-discrete", [[5, 5, 0.3, -0.2], [2, 2, 0, 0], [8, 8, 0, 0]])
    for k in range(9):
        w.set_state([[5, 5, 0.3, -0.2], [2, 2, 0, 0], [8, 8, 0, 0]])
        w.step(k)
        s = w.get_state()
        np.testing.assert_allclose(s[0, 2:], 0.6 * DISCRETE_DIRECTIONS[k], atol=1e-12)
        np.testing.assert_allclose(s[0, :2], [5, 5] + 0.6 * DISCRETE_DIRECTIONS[k], atol=1e-9)


def test_continuous_action_accelerates_with_a_speed_cap():
    w = world("avoid-continuous", [[5, 5, 0, 0], [2, 2, 0, 0], [8, 2, 0, 0]])
    w.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(w.get_state()[0, 2:], [0.5, 0.0], atol=1e-12)
    w.set_state([[5, 5, 0, 0], [2, 2, 0, 0], [8, 2, 0, 0]])
    for _ in range(3):
        w.step(np.array([2.0, 2.0]))
    assert np.linalg.norm(w.get_state()[0, 2:]) == pytest.approx(2.0)  # capped at ego_max_speed
    w.set_state([[5, 5, 0, 0], [2, 2, 0, 0], [8, 2, 0, 0]])
    w.step(np.array([7.0, -9.0]))  # out of range: clipped to [-2, 2]
    np.testing.assert_allclose(w.get_state()[0, 2:], [1.0, -1.0], atol=1e-12)


@pytest.mark.parametrize("preset", ["avoid-discrete", "avoid-continuous"])
def test_ball_reflects_off_the_ego_as_off_a_static_wall(preset):
    # ball_1 flies head-on into the ego at rest; under STOVE's rule it bounces back
    # with its speed unchanged and the ego does not move.
    w = world(preset, [[5, 5, 0, 0], [7.5, 5, -0.4, 0], [9, 9, 0, 0]])
    stay = 0 if preset == "avoid-discrete" else np.zeros(2)
    touched = 0
    for _ in range(3):
        touched += w.step(stay)
    s = w.get_state()
    assert touched >= 1
    np.testing.assert_allclose(s[1, 2:], [0.4, 0.0], atol=1e-9)
    np.testing.assert_allclose(s[0, :2], [5, 5], atol=1e-9)


def test_ego_transfers_no_momentum_and_stops():
    # the ego drives (+x) into a resting ball: the ball stays at rest, the ego stops.
    w = world("avoid-discrete", [[5, 5, 0, 0], [7.1, 5, 0, 0], [9, 9, 0, 0]])
    contacts = w.step(1)
    s = w.get_state()
    assert contacts == 1 and w.touched == {1}
    np.testing.assert_allclose(s[1, 2:], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s[0, 2:], [0.0, 0.0], atol=1e-12)
    assert s[0, 0] < 5.2  # stopped at contact (distance 2), not 0.6 further


def test_continuous_ego_velocity_is_zero_after_a_contact():
    w = world("avoid-continuous", [[5, 5, 1.0, 0], [7.5, 5, 0, 0], [9, 9, 0, 0]])
    w.step(np.zeros(2))
    np.testing.assert_allclose(w.get_state()[0, 2:], [0.0, 0.0])


@pytest.mark.parametrize("preset", ["avoid-discrete", "avoid-continuous"])
def test_ego_bounces_off_walls(preset):
    cfg = get_config(preset)
    w = world(preset, [[8.7, 5, 0.6, 0], [2, 2, 0, 0], [2, 8, 0, 0]])
    xs = []
    for _ in range(30):
        w.step(1 if preset == "avoid-discrete" else np.array([2.0, 0.0]))
        xs.append(w.get_state()[0, 0])
    assert max(xs) <= cfg.size - cfg.radius + 1e-12
    assert min(xs) >= cfg.radius - 1e-12


def test_uncontrolled_modes_have_a_dynamic_ego_that_exchanges_momentum():
    w = world("billiards", [[5, 5, 0.4, 0], [7.5, 5, 0, 0], [9 - 1.2, 9 - 1.2, 0, 0]])
    for _ in range(2):
        w.step(np.zeros(2))
    s = w.get_state()
    # equal masses, head-on elastic collision: the velocities are exchanged
    np.testing.assert_allclose(s[0, 2:], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(s[1, 2:], [0.4, 0.0], atol=1e-9)


def test_gravity_attracts():
    w = world("gravity", [[10, 15, 0, 0], [20, 15, 0, 0], [15, 25, 0, 0]])
    w.step(np.zeros(2))
    s = w.get_state()
    assert s[0, 2] > 0 and s[1, 2] < 0 and s[2, 3] < 0


@pytest.mark.parametrize("preset", ["avoid-discrete", "avoid-crowded", "multi-billiards", "gravity", "billiards"])
def test_initial_state_distribution(preset):
    cfg = get_config(preset)
    w = World(cfg)
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = w.sample_initial_state(rng)
        assert s.shape == (cfg.n_balls, 4)
        assert (s[:, :2] >= cfg.size / 4).all() and (s[:, :2] <= 3 * cfg.size / 4).all()
        d = np.linalg.norm(s[:, None, :2] - s[None, :, :2], axis=-1) + np.eye(cfg.n_balls) * 1e9
        assert d.min() > 2 * cfg.radius
        assert math.isclose(np.linalg.norm(s[:, 2:]), 0.5, rel_tol=1e-12)
