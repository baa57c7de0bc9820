"""The default datasets reproduce the paper's Table 1 rows within the calibration
ranges of docs/design.md section 3 (mean reward per 100-step sequence).

The per-sequence std is about 19 (Monte-Carlo) and 12 (continuous random).
Measured means: Monte-Carlo -18.9 +- 0.14 over 20,000 sequences (0.6 inside
its range), continuous random -20.1 +- 0.19 over 4,000 (0.9 inside). The
default test uses a fixed seed and 2,000 / 1,000 sequences (s.e. 0.4), so it
is deterministic but would miss the range for some other seeds; the slow test
(-m slow) uses 10,000 / 4,000 sequences, where a false failure has a
probability below 0.1 %.
"""

import pytest

from billiards_env import datasets
from billiards_env.calibration import TARGETS

MC = next(t for t in TARGETS if t.policy == "monte-carlo")
CONT = next(t for t in TARGETS if t.preset == "avoid-continuous")


def table1(target, n, seed):
    ds = datasets.generate(target.preset, target.policy, n, 100, seed=seed, images=False, workers=2)
    return ds.table1_row()


@pytest.mark.parametrize(("target", "n"), [(MC, 2000), (CONT, 1000)])
def test_table1_row_within_calibration_range(target, n):
    row = table1(target, n, seed=2024)
    mean, se = row["mean_reward"], row["se_reward"]
    assert target.low <= mean <= target.high, (target.name, mean, se)
    assert se < 0.5


@pytest.mark.slow
@pytest.mark.parametrize(("target", "n"), [(MC, 10_000), (CONT, 4000)])
def test_table1_row_large_sample(target, n):
    row = table1(target, n, seed=7)
    mean, se = row["mean_reward"], row["se_reward"]
    assert target.low <= mean <= target.high, (target.name, mean, se)
    assert se < 0.25
