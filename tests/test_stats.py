"""Interval maths of the reports (billiards_env.stats) against textbook values."""

import numpy as np
import pytest

from billiards_env import stats


@pytest.mark.parametrize(("k", "n", "low", "high"), [
    (0, 10_000, 0.0, 1 - 0.025 ** (1 / 10_000)),  # 3.688e-4, the "rule of 3.69" for 95%
    (5, 100, 0.01643, 0.11284),  # Clopper-Pearson tables (e.g. Newcombe 1998, method 4)
    (1, 10, 0.00253, 0.44502),
    (10, 10, 0.025 ** (1 / 10), 1.0),
    (50, 100, 0.39832, 0.60168),
])
def test_clopper_pearson_matches_textbook_values(k, n, low, high):
    lo, hi = stats.clopper_pearson(k, n)
    assert lo == pytest.approx(low, abs=6e-6) and hi == pytest.approx(high, abs=6e-6)


def test_clopper_pearson_is_the_inverse_of_the_binomial_tails():
    lo, hi = stats.clopper_pearson(7, 300, 0.9)
    assert stats.binomial_cdf(7, 300, hi) == pytest.approx(0.05, abs=1e-9)
    assert 1 - stats.binomial_cdf(6, 300, lo) == pytest.approx(0.05, abs=1e-9)
    # symmetric in k <-> n - k
    lo2, hi2 = stats.clopper_pearson(293, 300, 0.9)
    assert (lo2, hi2) == pytest.approx((1 - hi, 1 - lo), abs=1e-9)


def test_binomial_cdf_sums_the_exact_tail():
    from math import comb

    n, p = 30, 0.2
    exact = sum(comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(6))
    assert stats.binomial_cdf(5, n, p) == pytest.approx(exact, rel=1e-12)
    assert stats.binomial_cdf(-1, n, p) == 0 and stats.binomial_cdf(n, n, p) == 1


def test_clopper_pearson_refuses_bad_counts():
    for k, n in ((-1, 10), (11, 10), (0, 0), (1.5, 10)):
        with pytest.raises(ValueError):
            stats.clopper_pearson(k, n)


def test_bootstrap_interval_covers_the_mean_and_is_seeded():
    rng = np.random.default_rng(1)
    x = rng.exponential(0.02, 200)
    lo, hi = stats.bootstrap_mean_interval(x)
    assert lo < x.mean() < hi
    # about the normal interval at this sample size
    se = x.std(ddof=1) / np.sqrt(len(x))
    assert hi - lo == pytest.approx(2 * 1.96 * se, rel=0.15)
    assert stats.bootstrap_mean_interval(x) == (lo, hi)


def test_ratio_interval_covers_the_ratio_resamples_groups_in_pairs_and_is_seeded():
    rng = np.random.default_rng(2)
    den = rng.exponential(1.0, 50)
    num = 1.5 * den * rng.uniform(0.9, 1.1, 50)  # paired: the ratio is near 1.5 in every group
    lo, hi = stats.bootstrap_ratio_interval(num, den)
    assert lo < num.sum() / den.sum() < hi and 1.4 < lo and hi < 1.6
    # unpaired resampling of the same values would be far wider: the pairing is what narrows it
    lo_u, hi_u = stats.bootstrap_ratio_interval(num, rng.permutation(den))
    assert hi_u - lo_u > 3 * (hi - lo)
    assert stats.bootstrap_ratio_interval(num, den) == (lo, hi)
    for a, b in (([1.0], [1.0, 2.0]), ([], []), ([1.0], [0.0]), ([1.0], [np.nan])):
        with pytest.raises(ValueError):
            stats.bootstrap_ratio_interval(a, b)


def test_rate_interval_never_collapses_at_zero():
    r = stats.rate_interval(np.zeros(10), steps=100)
    assert (r.rate, r.low) == (0.0, 0.0)
    assert r.high == pytest.approx(stats.clopper_pearson(0, 1000)[1])  # 3.7e-3, the exact bound on 1000 steps
    assert str(r) == "0.0000 [0.0000, 0.0037]"


def test_rate_interval_is_the_bootstrap_when_contacts_cluster():
    # contacts in a few episodes only: far more spread than steps drawn independently
    rates = np.array([0.0] * 18 + [0.3, 0.5])
    r = stats.rate_interval(rates, steps=100)
    cp = stats.clopper_pearson(80, 2000)
    bs = stats.bootstrap_mean_interval(rates)
    assert (r.low, r.high) == (bs[0], bs[1])
    assert r.high - r.low > 3 * (cp[1] - cp[0])


def test_ratio_claims_are_resolved_only_by_disjoint_intervals():
    ppo = stats.RateInterval(0.0101, 0.0078, 0.0125, 100)
    gnn = stats.RateInterval(0.0004, 0.0001, 0.0008, 100)
    assert stats.ratio_claim(ppo, gnn) == "25.2x fewer collisions (at least 9.7x at the interval ends)"
    close = stats.RateInterval(0.0090, 0.0070, 0.0110, 100)
    assert stats.ratio_claim(ppo, close).startswith("not resolved: the 95% intervals overlap")
    zero = stats.RateInterval(0.0, 0.0, 0.0037, 10)
    assert stats.ratio_claim(ppo, zero) == ("ratio not resolved (a rate is 0: 0.0101 [0.0078, 0.0125] vs 0.0000 "
                                            "[0.0000, 0.0037]); the intervals are disjoint: at least 2.1x fewer "
                                            "collisions at their ends")
    assert stats.ratio_claim(close, stats.RateInterval(0.0, 0.0, 0.008, 10)).startswith(
        "not resolved: a rate is 0 and the 95% intervals overlap")


def test_summary_interval_is_at_least_the_exact_one_on_the_count():
    # the README's headline figures (100 episodes of 100 steps), stored as mean +- s.e. only
    ppo = stats.summary_interval(0.0101, 0.0012, 100, 100)
    assert (ppo.low, ppo.high) == pytest.approx((0.0101 - 1.96 * 0.0012, 0.0101 + 1.96 * 0.0012))
    gnn = stats.summary_interval(0.0004, 0.0002, 100, 100)
    assert gnn.low == pytest.approx(0.0004 - 1.96 * 0.0002)
    assert gnn.high == pytest.approx(stats.clopper_pearson(4, 10_000)[1])  # wider than mean + 1.96 s.e.
    assert stats.summary_interval(0.0, 0.0, 10, 100).high == pytest.approx(stats.clopper_pearson(0, 1000)[1])
    with pytest.raises(ValueError):
        stats.summary_interval(0.1, 0.01, 0, 100)


def test_percentile_bootstrap_leaves_out_resamples_where_the_statistic_is_undefined_if_asked():
    x = np.array([0.0, 0.0, 1.0, 3.0])

    def mean_unless_zero(idx):  # undefined on the resamples of zeros only
        m = x[idx].mean(axis=1)
        return np.where(m > 0, m, np.nan)

    lo, hi = stats.percentile_bootstrap(mean_unless_zero, len(x), resamples=4000, skip_nan=True)
    assert 0 < lo < x.mean() < hi <= 3.0
    assert np.isnan(stats.percentile_bootstrap(mean_unless_zero, len(x), resamples=4000)).all()  # opt-in only
    with pytest.raises(ValueError, match="undefined"):
        stats.percentile_bootstrap(lambda idx: np.full(len(idx), np.nan), 3, resamples=10, skip_nan=True)
