"""Collision rates on a log axis, with their intervals: the figures of ``evaluate`` and ``compare``.

The rates of a report span three decades (random about 0.2, the planners 1e-4
to 1e-2), so a linear axis squeezes every method that matters into its bottom
tenth. A log axis cannot show 0, which planners often measure: a rate of 0 is
drawn as an open marker on the axis floor, its error bar reaching up to the
upper end of its interval, and the caption says so.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from billiards_env.stats import RateInterval


def rate_floor(intervals: Sequence[RateInterval]) -> float:
    """The bottom of the log axis: a power of ten at least 2x below every positive rate and upper
    interval end. Lower ends below it (an exact interval's lower end for 1 contact in 10,000 steps
    is 2.5e-6) run into the bottom edge rather than stretching the axis over empty decades."""
    positive = [v for r in intervals for v in (r.rate, r.high) if v > 0]
    smallest = min(positive, default=1e-3)
    return 10.0 ** math.floor(math.log10(smallest / 2))


def plot_rates(ax, xs: Sequence[float], intervals: Sequence[RateInterval], floor: float, *, fmt: str = "o",
               label: str | None = None, **style) -> None:
    """Points at the rates with error bars over their intervals; rates of 0 open, on ``floor``."""
    ys = [max(r.rate, floor) for r in intervals]
    below = [y - max(r.low, floor) for y, r in zip(ys, intervals)]
    above = [max(r.high, floor) - y for y, r in zip(ys, intervals)]
    lines = ax.errorbar(xs, ys, yerr=[below, above], fmt=fmt, capsize=3, label=label, **style)
    zeros = [(x, y) for x, y, r in zip(xs, ys, intervals) if r.rate == 0]
    if zeros:
        zx, zy = zip(*zeros)
        color = lines[0].get_color()
        ax.plot(zx, zy, fmt[0] if fmt[0] not in "-:." else "o", mfc="white", mec=color, color=color, zorder=5)


def rate_axis(ax, floor: float, ylabel: str = "collision rate (log scale)") -> None:
    """A log y axis from ``floor`` to 1 with plain-number tick labels."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.set_yscale("log")
    ax.set_ylim(floor * 0.9, 1.0)
    ax.yaxis.set_major_locator(LogLocator(base=10))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def interval_caption(episodes: Sequence[int], confidence: float) -> str:
    """What the error bars are, for a figure's caption."""
    counts = sorted(set(episodes))
    n = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"
    return (f"Error bars: {confidence:.0%} intervals over {n} episodes (bootstrap over episodes, widened to the exact "
            "binomial interval on the steps). Open marker on the bottom edge: a rate of 0.")


def samples_label(value: float) -> str:
    """10000 -> "1e4", 30000 -> "3e4", 2000 -> "2,000": a tick label for a sample count."""
    value = int(value)
    exponent = len(str(value)) - 1
    mantissa, rest = divmod(value, 10**exponent)
    return f"{mantissa}e{exponent}" if rest == 0 and exponent >= 4 else f"{value:,}"


def samples_axis(ax, samples: Sequence[int]) -> None:
    """A log x axis of sample counts ticked at the counts measured."""
    from matplotlib.ticker import NullFormatter, NullLocator

    ax.set_xscale("log")
    ticks = sorted({s for s in samples if s > 0})
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xticks(ticks, [samples_label(t) for t in ticks])
    if ticks:
        ax.set_xlim(ticks[0] / 1.5, ticks[-1] * 1.5)
