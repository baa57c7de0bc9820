"""Start states follow STOVE's rule (its envs.py ``init_x``): every centre uniform
in the middle half of the box, the whole configuration drawn again whenever any
pair overlaps. Compared with a plain one-at-a-time reference of that rule by a
two-sample Kolmogorov-Smirnov test on the pairwise centre distances."""

import numpy as np
import pytest

from billiards_env import World, get_config
from billiards_env.calibration import ks_critical, ks_statistic, pair_distances, stove_start_positions

N = 10_000


def ball_by_ball(rng, cfg, count):
    """The rule used before: redraw only the ball that overlaps (starts closer)."""
    out = np.empty((count, cfg.n_balls, 2))
    for k in range(count):
        placed = 0
        while placed < cfg.n_balls:
            p = rng.uniform(cfg.size / 4, 3 * cfg.size / 4, size=2)
            if placed == 0 or (np.linalg.norm(out[k, :placed] - p, axis=1) >= 2 * cfg.radius).all():
                out[k, placed] = p
                placed += 1
    return out


@pytest.fixture(scope="module")
def samples():
    cfg = get_config("avoid-discrete")
    world = World(cfg)
    rng = np.random.default_rng(11)
    ours = np.stack([world.sample_initial_state(rng)[:, :2] for _ in range(N)])
    return cfg, ours, stove_start_positions(np.random.default_rng(12), cfg, N), ball_by_ball(np.random.default_rng(13), cfg, N)


def test_start_distribution_matches_stoves_rule(samples):
    cfg, ours, reference, _ = samples
    d = ks_statistic(pair_distances(ours), pair_distances(reference))
    # conservative: the three distances of one configuration count as one sample
    assert d < ks_critical(N, N), d
    assert pair_distances(ours).min() >= 2 * cfg.radius
    lo, hi = cfg.size / 4, 3 * cfg.size / 4
    assert ours.min() >= lo and ours.max() <= hi


def test_the_comparison_detects_the_ball_by_ball_rule(samples):
    """The old sampler's closer starts fail the same test."""
    _, _, reference, old = samples
    d = ks_statistic(pair_distances(old), pair_distances(reference))
    assert d > ks_critical(N, N), d
    assert pair_distances(old).mean() < pair_distances(reference).mean()


def test_crowded_starts_are_free_of_overlap_and_seeded():
    world = World(get_config("avoid-crowded"))
    a = [world.sample_initial_state(np.random.default_rng(s)) for s in range(20)]
    b = [world.sample_initial_state(np.random.default_rng(s)) for s in range(20)]
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    for state in a:
        d = np.linalg.norm(state[:, None, :2] - state[None, :, :2], axis=-1) + np.eye(6) * 1e9
        assert d.min() >= 2.0
        assert np.linalg.norm(state[:, 2:]) == pytest.approx(0.5)
