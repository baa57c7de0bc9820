"""The default datasets reproduce the paper's Table 1 rows within 3 standard errors
of the calibration references of docs/design.md section 3 (mean reward per
100-step sequence; STOVE's code measured -18.05 +- 0.33 for Monte-Carlo).

The per-sequence rewards are heavy-tailed (std about 19 for Monte-Carlo, 10 for
continuous random), so the default test uses a fixed seed and 2,000 / 1,000
sequences; the slow test (-m slow) uses 10,000 / 4,000.
"""

import pytest

from billiards_env import datasets
from billiards_env.calibration import TARGETS, Measurement, format_table

MC = next(t for t in TARGETS if t.policy == "monte-carlo")
CONT = next(t for t in TARGETS if t.preset == "avoid-continuous")


def table1(target, n, seed):
    row = datasets.generate(target.preset, target.policy, n, 100, seed=seed, images=False, workers=2).table1_row()
    return Measurement(target, row["mean_reward"], row["se_reward"], n)


@pytest.mark.parametrize(("target", "n"), [(MC, 2000), (CONT, 1000)])
def test_table1_row_within_calibration_range(target, n):
    m = table1(target, n, seed=2024)
    assert m.ok, format_table([m])
    assert m.se < 0.5


@pytest.mark.slow
@pytest.mark.parametrize(("target", "n"), [(MC, 10_000), (CONT, 4000)])
def test_table1_row_large_sample(target, n):
    m = table1(target, n, seed=7)
    assert m.ok, format_table([m])
    assert m.se < 0.25
