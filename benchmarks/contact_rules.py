"""The two ego contact rules side by side; writes a markdown report.

    python benchmarks/contact_rules.py [--out docs/contact-rules.md] [--workers 2]

For each rule: the calibration figures (mean reward per 100-step episode, s.e.,
against STOVE's own figures), and under uniform random and extreme actions on
each controlled preset: the share of 100-step episodes (reset every 100 steps,
as users run them) with an ego-ball overlap above 0.1, the deepest overlap, the
longest run of contact steps, the longest run touching one same ball, and the
env step cost. Then long episodes without reset (2 x 10,000 steps), where
STOVE's rule locks, and the start distribution against STOVE's rule.
"""

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from billiards_env import World, __version__, get_config
from billiards_env.calibration import (
    contact_stats,
    format_table,
    ks_critical,
    ks_statistic,
    measure,
    pair_distances,
    stove_start_positions,
)

PRESETS = ("avoid-continuous", "avoid-discrete", "avoid-crowded")
RULES = ("stove", "elastic")

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--out", default="docs/contact-rules.md")
parser.add_argument("--workers", type=int, default=2)
parser.add_argument("--episodes", type=int, default=400, help="100-step episodes per contact row (default 400)")
args = parser.parse_args()
t0 = time.perf_counter()
lines = [
    "# The ego's contact rules, measured",
    "",
    f"Written by `python benchmarks/contact_rules.py` (billiards-env {__version__}, {platform.machine()}, "
    f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}). Other balls passive. "
    "`stove` is STOVE's rule (the v0 envs), `elastic` the v1 envs' (docs/design.md section 2).",
    "",
]
for rule in RULES:
    print(f"calibration, {rule}", flush=True)
    results = measure(1000, seed=0, workers=args.workers, contact_rule=rule,
                      episodes_per_target={"monte-carlo, discrete": 3000})
    lines += [f"## Calibration, `{rule}`", "", format_table(results), ""]
    if rule == "elastic":
        lines += ["STOVE's figures are for STOVE's rule; under the elastic rule no ball stays inside the ego, "
                  "so fewer steps are contact steps.", ""]

header = ("| rule | preset | actions | episodes x steps | mean reward / episode | s.e. | episodes with overlap > 0.1 "
          "| deepest overlap | longest contact run | longest run on one ball | step cost (us) |")
rows = [header, "|" + "---|" * 11]
for steps, episodes, kinds in ((100, args.episodes, ("random", "extreme")), (10_000, 2, ("random", "extreme"))):
    for rule in RULES:
        for preset in PRESETS:
            for kind in kinds:
                print(f"contacts {rule} {preset} {kind} {episodes}x{steps}", flush=True)
                s = contact_stats(preset, rule, episodes=episodes, steps=steps, actions=kind, seed=0)
                rows.append(f"| {rule} | {preset} | {kind} | {episodes} x {steps} | {s.mean_reward:.2f} | "
                            f"{s.se_reward:.2f} | {s.overlap_share:.3f} | {s.max_overlap:.3f} | {s.longest_contact_run} "
                            f"| {s.longest_same_ball_run} | {s.step_us:.0f} |")
lines += [
    "## Contacts and overlaps",
    "",
    "Random: uniform actions. Extreme: a random corner of the action box (or a random discrete move) every step. "
    "Overlap = 2 radius - the ego-ball centre distance at a step's end. Step cost: the Gymnasium view's `step()`, "
    "state observations, mean over all steps, on this machine.",
    "",
    *rows,
    "",
]

print("start distribution", flush=True)
cfg = get_config("avoid-discrete")
world = World(cfg)
rng = np.random.default_rng(0)
n = 20_000
ours = pair_distances(np.stack([world.sample_initial_state(rng)[:, :2] for _ in range(n)]))
ref = pair_distances(stove_start_positions(np.random.default_rng(1), cfg, n))
d = ks_statistic(ours, ref)
lines += [
    "## Start distribution",
    "",
    f"{n} start states of avoid-discrete from `World.sample_initial_state` against {n} drawn by STOVE's rule as "
    "STOVE writes it (`calibration.stove_start_positions`): mean pairwise centre distance "
    f"{ours.mean():.3f} vs {ref.mean():.3f}; two-sample KS D = {d:.4f} (critical value at the 0.1% level, counting "
    f"each configuration once: {ks_critical(n, n):.4f}).",
    "",
    f"Total: {time.perf_counter() - t0:.0f} s.",
    "",
]
Path(args.out).parent.mkdir(parents=True, exist_ok=True)
Path(args.out).write_text("\n".join(lines))
print(f"wrote {args.out}")
