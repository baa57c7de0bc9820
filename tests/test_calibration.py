"""The four calibration targets of docs/design.md section 3, over 200 seeded episodes each."""

from billiards_env.calibration import TARGETS, format_table, measure


def test_calibration_targets_hold():
    results = measure(episodes=200, seed=0)
    assert [m.target for m in results] == list(TARGETS)
    for m in results:
        assert m.episodes == 200
        assert m.ok, format_table(results)
        # each figure is measured precisely enough to be meaningful against its range
        assert m.se < (m.target.high - m.target.low) / 3, format_table(results)
