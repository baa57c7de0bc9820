"""Calibration of the world against STOVE's and the paper's reward statistics
(docs/design.md section 3): mean reward per 100-step episode of scripted ego policies."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Target:
    name: str
    preset: str
    policy: str
    low: float
    high: float
    reference: str


TARGETS = (
    Target("monte-carlo, discrete", "avoid-discrete", "monte-carlo", -19.5, -14.5,
           "paper Table 1: -17.28 / -16.38; STOVE's code: -16.6, -20.4"),
    Target("random, discrete", "avoid-discrete", "random", -10.0, -5.5, "STOVE's code: -7.2, -9.0"),
    Target("no-op, discrete", "avoid-discrete", "passive", -5.0, -3.0, "STOVE's code: -4.0"),
    Target("random, continuous", "avoid-continuous", "random", -21.0, -16.5, "paper Table 1: -18.93 / -18.71"),
)


@dataclass(frozen=True)
class Measurement:
    target: Target
    mean: float
    se: float
    episodes: int

    @property
    def ok(self) -> bool:
        return self.target.low <= self.mean <= self.target.high


def measure(episodes: int = 200, seed: int = 0, workers: int = 1) -> list[Measurement]:
    """Mean reward per 100-step episode of each target's policy (seeded, no images)."""
    from .datasets import generate

    out = []
    for target in TARGETS:
        row = generate(target.preset, target.policy, episodes, 100, seed=seed, images=False, workers=workers).table1_row()
        out.append(Measurement(target, row["mean_reward"], row["se_reward"], episodes))
    return out


def format_table(results: list[Measurement]) -> str:
    lines = [
        "| policy, mode | mean reward / 100 steps | s.e. | target | ok | reference |",
        "|---|---|---|---|---|---|",
    ]
    for m in results:
        t = m.target
        lines.append(
            f"| {t.name} | {m.mean:.2f} | {m.se:.2f} | {t.low} .. {t.high} | {'yes' if m.ok else 'NO'} | {t.reference} |"
        )
    return "\n".join(lines)
