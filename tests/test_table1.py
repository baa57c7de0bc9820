"""The default datasets reproduce the paper's Table 1 rows within the calibration
ranges of DESIGN section 3 (mean reward per 100-step sequence).

The per-sequence std is about 19 (Monte-Carlo) and 8 (continuous random), and
the true Monte-Carlo mean (-18.7 +- 0.2 over 10,000 sequences) lies 0.8 inside
its range. A seeded sample of 2,000 sequences (standard error 0.4) is what the default
suite affords: it checks the seeded point estimate and its precision. The slow
test (-m slow) uses 10,000 sequences, enough to demand that the estimate lies
3 standard errors inside the range, which a sample from a distribution whose
mean sits outside the range would fail.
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
    # the point estimate is 3 standard errors or more inside the range
    assert target.low + 3 * se <= mean <= target.high - 3 * se, (target.name, mean, se)
