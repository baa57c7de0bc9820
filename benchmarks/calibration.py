"""Print the four calibration figures of docs/design.md section 3 beside their targets.

    python benchmarks/calibration.py [--episodes 200] [--seed 0] [--workers 2]
"""

import argparse
import time

from billiards_env.calibration import format_table, measure

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("--episodes", type=int, default=200)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--workers", type=int, default=2)
args = parser.parse_args()
t0 = time.perf_counter()
results = measure(args.episodes, args.seed, args.workers)
print(f"{args.episodes} seeded episodes of 100 steps per row (seed {args.seed})\n")
print(format_table(results))
print(f"\n{sum(m.ok for m in results)}/{len(results)} within target; {time.perf_counter() - t0:.1f} s")
