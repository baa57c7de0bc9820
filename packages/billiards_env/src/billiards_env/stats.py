"""Confidence intervals for collision rates, and the claims a report may make from them.

A collision rate is measured over episodes: each of E episodes contributes the
fraction of its T steps with an ego contact. The episodes are independent
(seeded resets), the steps within one are not: contacts cluster (a ball held
between the ego and a wall, STOVE's lock), so the per-episode spread is several
times the binomial one. :func:`rate_interval` therefore resamples episodes
(a percentile bootstrap of the mean, as rliable does) and widens the result to
contain the exact Clopper-Pearson interval on the pooled step count, which
keeps a rate of 0 from getting a zero-width interval. Both parts are exact or
conservative at the sample size; docs/design.md section 9 gives the reasons.

No scipy: the binomial tails are summed exactly in log space and inverted by
bisection.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: the confidence level of every interval in the reports
CONFIDENCE = 0.95
#: bootstrap resamples of :func:`bootstrap_mean_interval`
RESAMPLES = 10_000


def _log_binomial_pmf(n: int, p: float) -> np.ndarray:
    """log P(X = j) for j = 0..n, X ~ Binomial(n, p), 0 < p < 1."""
    j = np.arange(n + 1, dtype=np.float64)
    log_choose = np.concatenate([[0.0], np.cumsum(np.log((n - j[1:] + 1) / j[1:]))])
    return log_choose + j * math.log(p) + (n - j) * math.log1p(-p)


def binomial_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p), summed exactly (log-sum-exp)."""
    if k < 0:
        return 0.0
    if k >= n or p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    logs = _log_binomial_pmf(n, p)[: k + 1]
    top = logs.max()
    return float(min(1.0, math.exp(top) * np.exp(logs - top).sum()))


def _bisect(f, lo: float, hi: float, iterations: int = 200) -> float:
    """The root of a function that is decreasing on [lo, hi] (f(lo) >= 0 >= f(hi))."""
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if f(mid) > 0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-15:
            break
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The exact (Clopper-Pearson) two-sided interval for a binomial proportion k / n.

    The lower end is the p with P(X >= k | p) = alpha / 2, the upper end the p with
    P(X <= k | p) = alpha / 2 (0 for k = 0, 1 for k = n): coverage is at least
    ``confidence`` for every p and n.
    """
    if not (isinstance(n, int | np.integer) and isinstance(k, int | np.integer)) or n < 1 or not 0 <= k <= n:
        raise ValueError(f"need integers 0 <= k <= n, n >= 1; got k={k!r}, n={n!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    k, n = int(k), int(n)
    half = (1.0 - confidence) / 2
    # P(X >= k | p) = 1 - cdf(k - 1) increases in p; P(X <= k | p) decreases in p
    lower = 0.0 if k == 0 else _bisect(lambda p: half - (1.0 - binomial_cdf(k - 1, n, p)), 0.0, 1.0)
    upper = 1.0 if k == n else _bisect(lambda p: binomial_cdf(k, n, p) - half, 0.0, 1.0)
    return lower, upper


def bootstrap_mean_interval(values: Sequence[float], confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of independent ``values`` (seeded, so a report is
    reproducible). With all values equal it has zero width: see :func:`rate_interval`."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or len(x) == 0 or not np.isfinite(x).all():
        raise ValueError("need a non-empty 1-D sequence of finite values")
    return percentile_bootstrap(lambda idx: x[idx].mean(axis=1), len(x), confidence, resamples, seed)


def percentile_bootstrap(statistic, n: int, confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                         seed: int = 0, skip_nan: bool = False) -> tuple[float, float]:
    """The ``confidence`` percentile interval of ``statistic(idx)`` over seeded resamples ``idx``
    (k, n) of n independent units with replacement, drawn in chunks of 1000 resamples.
    ``statistic`` returns one value per resample (k,); with ``skip_nan`` the resamples where it is
    undefined (nan) are left out (else a nan makes the interval nan)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    rng = np.random.default_rng(seed)
    values = np.empty(resamples)
    for start in range(0, resamples, 1000):
        stop = min(start + 1000, resamples)
        values[start:stop] = statistic(rng.integers(0, n, (stop - start, n)))
    half = (1.0 - confidence) / 2
    if not skip_nan:
        lo, hi = np.quantile(values, [half, 1.0 - half])
        return float(lo), float(hi)
    if np.isnan(values).all():
        raise ValueError("the statistic is undefined (nan) on every resample")
    lo, hi = np.nanquantile(values, [half, 1.0 - half])
    return float(lo), float(hi)


def bootstrap_ratio_interval(numerators: Sequence[float], denominators: Sequence[float],
                             confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                             seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``sum(numerators) / sum(denominators)`` over independent
    groups, resampled in pairs: group i contributes ``numerators[i]`` and ``denominators[i]`` (e.g.
    two models' squared errors summed over the windows of one test sequence, which overlap)."""
    a, b = np.asarray(numerators, dtype=np.float64), np.asarray(denominators, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape or len(a) == 0 or not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("need two non-empty 1-D sequences of finite values of the same length")
    if (b < 0).any() or b.sum() <= 0:
        raise ValueError("the denominators must be >= 0 with a positive sum")

    def ratio(idx):
        with np.errstate(divide="ignore", invalid="ignore"):  # a resample of zero denominators only: inf
            return a[idx].sum(axis=1) / b[idx].sum(axis=1)

    return percentile_bootstrap(ratio, len(a), confidence, resamples, seed)


@dataclass(frozen=True)
class RateInterval:
    """A collision rate with its interval: ``low <= rate <= high``."""

    rate: float
    low: float
    high: float
    episodes: int
    confidence: float = CONFIDENCE

    def __str__(self) -> str:
        return f"{self.rate:.4f} [{self.low:.4f}, {self.high:.4f}]"


def rate_interval(episode_rates: Sequence[float], steps: int, confidence: float = CONFIDENCE,
                  seed: int = 0) -> RateInterval:
    """The mean of per-episode collision rates (each a fraction of ``steps`` steps) with an interval:
    the bootstrap over episodes, widened to contain the Clopper-Pearson interval on the pooled
    count of contact steps (the narrowest an honest interval can be if steps were independent)."""
    rates = np.asarray(episode_rates, dtype=np.float64)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if rates.ndim != 1 or len(rates) == 0 or ((rates < 0) | (rates > 1)).any():
        raise ValueError("episode rates must be a non-empty 1-D sequence of fractions in [0, 1]")
    hits = int(round(float((rates * steps).sum())))
    cp_lo, cp_hi = clopper_pearson(hits, len(rates) * steps, confidence)
    bs_lo, bs_hi = bootstrap_mean_interval(rates, confidence, seed=seed)
    mean = float(rates.mean())
    return RateInterval(mean, min(cp_lo, bs_lo, mean), max(cp_hi, bs_hi, mean), len(rates), confidence)


def summary_interval(rate: float, se: float, episodes: int, steps: int, z: float = 1.96) -> RateInterval:
    """For a rate stored as mean and standard error only (no per-episode rates): mean +- z s.e.
    (z = 1.96 for 95%), widened, as :func:`rate_interval` does, to contain the Clopper-Pearson
    interval on the count of contact steps (rate x episodes x steps). Reports mark such intervals."""
    if episodes < 1 or steps < 1 or not 0 <= rate <= 1 or not se >= 0:
        raise ValueError(f"need 0 <= rate <= 1, se >= 0, episodes and steps >= 1; got {rate}, {se}, {episodes}, {steps}")
    cp_lo, cp_hi = clopper_pearson(int(round(rate * episodes * steps)), episodes * steps)
    return RateInterval(rate, max(0.0, min(rate - z * se, cp_lo)), min(1.0, max(rate + z * se, cp_hi)), episodes)


def separated(a: RateInterval, b: RateInterval) -> bool:
    """Whether the two intervals are disjoint (a difference the reports may claim)."""
    return a.high < b.low or b.high < a.low


def ratio_claim(worse: RateInterval, better: RateInterval) -> str:
    """How many times fewer collisions ``better`` has than ``worse``, as a report may say it: the point
    ratio only when the intervals are disjoint and neither rate is 0, with the ratio the interval
    ends still guarantee; otherwise why it is not resolved."""
    if worse.rate == 0 or better.rate == 0:
        if separated(worse, better) and worse.rate > better.rate:
            return (f"ratio not resolved (a rate is 0: {worse} vs {better}); the intervals are disjoint: at least "
                    f"{worse.low / better.high:.1f}x fewer collisions at their ends")
        return f"not resolved: a rate is 0 and the {worse.confidence:.0%} intervals overlap ({worse} vs {better})"
    if not separated(worse, better):
        return f"not resolved: the {worse.confidence:.0%} intervals overlap ({worse} vs {better})"
    if worse.rate < better.rate:
        return f"not resolved: the second rate is the larger ({worse.rate:.4f} < {better.rate:.4f})"
    at_least = worse.low / better.high
    return f"{worse.rate / better.rate:.1f}x fewer collisions (at least {at_least:.1f}x at the interval ends)"
