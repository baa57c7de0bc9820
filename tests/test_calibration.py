"""The calibration targets of docs/design.md section 3 (STOVE's own figures), over
200 seeded episodes each: each mean within 3 standard errors of its reference."""

import math

import pytest

from billiards_env.calibration import TARGETS, Measurement, Target, format_table, measure


def test_calibration_targets_hold():
    results = measure(episodes=200, seed=0)
    assert [m.target for m in results] == list(TARGETS)
    for m in results:
        assert m.episodes == 200
        assert m.ok, format_table(results)
        # precise enough to be meaningful: the band is a few rewards wide, not tens
        assert 3 * math.hypot(m.se, m.reference_se) < 5, format_table(results)


def test_the_z_test_rejects_a_figure_far_from_its_reference():
    target = Target("t", "avoid-discrete", "random", -7.59, 0.20, 1000, "")
    assert Measurement(target, -7.0, 0.2, 1000).ok
    assert not Measurement(target, -5.0, 0.2, 1000).ok  # 9 standard errors off
    # without a reference s.e., ours is scaled to the reference's sample size
    paper = Target("p", "avoid-continuous", "random", -18.85, None, 1300, "")
    m = Measurement(paper, -18.0, 0.4, 200)
    assert m.reference_se == pytest.approx(0.4 * math.sqrt(200 / 1300))


def test_an_allowance_widens_only_its_own_band():
    strict = Target("s", "avoid-continuous", "random", -18.85, 0.1, 1000, "")
    loose = Target("l", "avoid-continuous", "random", -18.85, 0.1, 1000, "", allowance=1.5)
    assert not Measurement(strict, -20.2, 0.1, 1000).ok
    assert Measurement(loose, -20.2, 0.1, 1000).ok
    assert not Measurement(loose, -21.0, 0.1, 1000).ok
