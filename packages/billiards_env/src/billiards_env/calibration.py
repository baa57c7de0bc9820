"""Calibration of the world against STOVE's and the paper's reward statistics
(docs/design.md section 3): mean reward per 100-step episode of scripted ego
policies, and the ego's contact behaviour under each contact rule."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Target:
    """A reference mean reward per 100-step episode. ``reference_se`` is its standard
    error where the source gives one; otherwise ``reference_n`` is the number of
    episodes behind it, and its standard error is taken as our own per-episode
    spread over sqrt(reference_n)."""

    name: str
    preset: str
    policy: str
    reference: float
    reference_se: float | None
    reference_n: int
    source: str
    #: extra allowance (reward units) where the reference's protocol cannot be rerun
    allowance: float = 0.0


#: STOVE's figures were measured by running STOVE's own simulator (its envs.py, 100-step
#: episodes, mean +- s.e.); the continuous one is the paper's Table 1 (train -18.93 over
#: 1000 sequences, test -18.71 over 300; their mean here). STOVE's code has no
#: continuous mode and the paper's generator is not public, so that row also allows
#: 1.5 reward units: this world measures about 1.2 more contact steps per 100 than
#: the paper reports (docs/contact-rules.md).
TARGETS = (
    Target("monte-carlo, discrete", "avoid-discrete", "monte-carlo", -18.05, 0.33, 3000,
           "STOVE's code, 3000 episodes (paper Table 1: -17.28 / -16.38)"),
    Target("random, discrete", "avoid-discrete", "random", -7.59, 0.20, 1000, "STOVE's code, 1000 episodes"),
    Target("no-op, discrete", "avoid-discrete", "passive", -3.68, 0.07, 1000, "STOVE's code, 1000 episodes"),
    Target("random, continuous", "avoid-continuous", "random", -18.85, None, 1300,
           "paper Table 1: -18.93 (1000) / -18.71 (300)", allowance=1.5),
)
#: A figure agrees with its reference when they differ by at most this many standard
#: errors of the difference (both errors combined): a two-sided test at about 0.3%.
Z_TOLERANCE = 3.0


@dataclass(frozen=True)
class Measurement:
    target: Target
    mean: float
    se: float
    episodes: int

    @property
    def reference_se(self) -> float:
        t = self.target
        if t.reference_se is not None:
            return t.reference_se
        return self.se * math.sqrt(self.episodes / t.reference_n)  # our spread, their sample size

    @property
    def z(self) -> float:
        """(ours - reference) in standard errors of the difference."""
        return (self.mean - self.target.reference) / math.hypot(self.se, self.reference_se)

    @property
    def ok(self) -> bool:
        gap = abs(self.mean - self.target.reference) - self.target.allowance
        return gap <= Z_TOLERANCE * math.hypot(self.se, self.reference_se)


def measure(episodes: int = 200, seed: int = 0, workers: int = 1, contact_rule: str = "stove",
            episodes_per_target: dict[str, int] | None = None) -> list[Measurement]:
    """Mean reward per 100-step episode of each target's policy (seeded, no images).
    ``episodes_per_target`` (target name -> episodes) overrides ``episodes``."""
    from .datasets import generate

    out = []
    for target in TARGETS:
        n = (episodes_per_target or {}).get(target.name, episodes)
        row = generate(target.preset, target.policy, n, 100, seed=seed, images=False, workers=workers,
                       contact_rule=contact_rule).table1_row()
        out.append(Measurement(target, row["mean_reward"], row["se_reward"], n))
    return out


def format_table(results: list[Measurement]) -> str:
    lines = [
        "| policy, mode | episodes | mean reward / 100 steps | s.e. | reference | ref. s.e. | z | allowance | ok "
        "| source |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in results:
        t = m.target
        lines.append(
            f"| {t.name} | {m.episodes} | {m.mean:.2f} | {m.se:.2f} | {t.reference:.2f} | {m.reference_se:.2f} "
            f"| {m.z:+.1f} | {t.allowance:g} | {'yes' if m.ok else 'NO'} | {t.source} |"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- contact behaviour
ACTION_KINDS = ("random", "extreme", "held")


@dataclass(frozen=True)
class ContactStats:
    """How the ego's contacts behave over many episodes (see :func:`contact_stats`)."""

    preset: str
    contact_rule: str
    actions: str
    episodes: int
    steps: int
    mean_reward: float
    se_reward: float
    overlap_share: float  # share of episodes with an ego-ball overlap > 0.1 at some step end
    max_overlap: float  # deepest ego-ball overlap seen at a step end
    longest_contact_run: int  # most consecutive steps with an ego contact
    longest_same_ball_run: int  # most consecutive steps in which the ego touched one same ball
    step_us: float  # mean env step cost (Gymnasium view, state observations), microseconds


def ego_actions(config, kind: str, rng):
    """An endless generator of ego actions: ``random`` (uniform), ``extreme`` (a
    random corner of the action box every step, or a random discrete move: full
    speed, never still) or ``held`` (such an action held for a geometric number of
    steps of mean 20, which presses the ego into walls, corners and balls)."""
    import numpy as np

    if kind not in ACTION_KINDS:
        raise ValueError(f"actions must be one of {ACTION_KINDS}, got {kind!r}")
    discrete = config.action_mode == "discrete"
    bound = config.ego_action_bound if config.action_mode == "continuous" else 1.0
    held = None
    while True:
        if kind == "random":
            yield int(rng.integers(9)) if discrete else rng.uniform(-bound, bound, 2).astype(np.float32)
            continue
        if held is None or kind == "extreme" or rng.random() < 0.05:
            held = int(rng.integers(1, 9)) if discrete else (bound * rng.choice([-1.0, 1.0], 2)).astype(np.float32)
        yield held


def contact_stats(preset: str, contact_rule: str, episodes: int = 400, steps: int = 100, actions: str = "random",
                  seed: int = 0) -> ContactStats:
    """Run ``episodes`` episodes of ``steps`` steps (reset in between, as users run
    them) with the other balls passive and record the ego's contacts and overlaps."""
    import time

    import numpy as np

    from .gym_env import BilliardsEnv

    env = BilliardsEnv(preset, contact_rule=contact_rule)
    rng = np.random.default_rng(seed)
    source = ego_actions(env.config, actions, rng)
    two_r = 2 * env.config.radius
    rewards, overlapped = [], 0
    deepest, longest, run, elapsed = 0.0, 0, 0, 0.0
    same = np.zeros(env.config.n_balls, dtype=int)  # current run of contacts with each ball
    longest_same = 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed * 1_000_003 + ep)
        total, worst = 0.0, 0.0
        for _ in range(steps):
            action = next(source)
            t0 = time.perf_counter()
            obs, reward, *_ = env.step(action)
            elapsed += time.perf_counter() - t0
            total += reward
            run = run + 1 if reward < 0 else 0
            longest = max(longest, run)
            touched = np.zeros(env.config.n_balls, dtype=bool)
            touched[list(env.world.touched)] = True
            same = np.where(touched, same + 1, 0)
            longest_same = max(longest_same, int(same.max()))
            gap = np.sqrt(((obs[1:, :2] - obs[0, :2]) ** 2).sum(axis=1)).min()
            worst = max(worst, two_r - float(gap))
        run = 0
        same[:] = 0
        rewards.append(total)
        overlapped += worst > 0.1
        deepest = max(deepest, worst)
    r = np.asarray(rewards)
    return ContactStats(preset, contact_rule, actions, episodes, steps, float(r.mean()),
                        float(r.std(ddof=1) / np.sqrt(len(r))) if len(r) > 1 else float("nan"),
                        overlapped / episodes, deepest, longest, longest_same, 1e6 * elapsed / (episodes * steps))


# ----------------------------------------------------------------------------- start distribution
def stove_start_positions(rng, config, count: int):
    """Reference sample of STOVE's start rule written as STOVE writes it (its
    ``init_x``): draw every centre, start again while any pair overlaps; one
    configuration at a time. (count, n, 2). For comparison with the batched sampler."""
    import numpy as np

    n, lo, hi = config.n_balls, config.size / 4, 3 * config.size / 4
    out = np.empty((count, n, 2))
    for k in range(count):
        while True:
            x = rng.uniform(lo, hi, size=(n, 2))
            d = np.linalg.norm(x[:, None] - x[None], axis=-1)
            np.fill_diagonal(d, np.inf)
            if (d >= 2 * config.radius).all():
                break
        out[k] = x
    return out


def pair_distances(positions):
    """All pairwise centre distances of (count, n, 2) positions, flattened."""
    import numpy as np

    i, j = np.triu_indices(positions.shape[1], 1)
    return np.linalg.norm(positions[:, i] - positions[:, j], axis=-1).ravel()


def ks_statistic(a, b) -> float:
    """Two-sample Kolmogorov-Smirnov statistic (largest gap between the two CDFs)."""
    import numpy as np

    a, b = np.sort(a), np.sort(b)
    grid = np.concatenate([a, b])
    fa = np.searchsorted(a, grid, side="right") / len(a)
    fb = np.searchsorted(b, grid, side="right") / len(b)
    return float(np.abs(fa - fb).max())


def ks_critical(n: int, m: int, alpha: float = 0.001) -> float:
    """The two-sample KS statistic's critical value at level ``alpha`` (asymptotic)."""
    return math.sqrt(-0.5 * math.log(alpha / 2)) * math.sqrt((n + m) / (n * m))
