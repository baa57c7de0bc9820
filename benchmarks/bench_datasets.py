"""Time the generation of a default dataset: 1000 + 300 sequences of 100 steps
with 32x32 images, with its breakdown into physics, rendering and writing.

    python benchmarks/bench_datasets.py [--preset avoid-discrete] [--workers 2]

Physics and rendering are CPU seconds summed over the workers; generation
and writing are wall seconds. STOVE's simulator needs about 430 s
single-threaded for the same work on this machine (figure from the issue,
not measured here).
"""

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

from billiards_env import datasets

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--preset", default="avoid-discrete")
parser.add_argument("--policy", default=None, help="default: monte-carlo (discrete) or random (continuous)")
parser.add_argument("--workers", type=int, default=2)
parser.add_argument("--train", type=int, default=1000)
parser.add_argument("--test", type=int, default=300)
args = parser.parse_args()
policy = args.policy or ("monte-carlo" if "discrete" in args.preset else "random")

print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores; preset {args.preset}, "
      f"policy {policy}, {args.workers} workers")
total = physics = render = write = gen_wall = 0.0
t_start = time.perf_counter()
with tempfile.TemporaryDirectory() as tmp:
    for split, n in (("train", args.train), ("test", args.test)):
        ds = datasets.generate(args.preset, policy, n, 100, split=split, workers=args.workers)
        t0 = time.perf_counter()
        path = datasets.save(ds, Path(tmp) / f"{split}.npz")
        write += time.perf_counter() - t0
        physics += ds.timings["physics_cpu"]
        render += ds.timings["render_cpu"]
        gen_wall += ds.timings["wall"]
        size = path.stat().st_size
        print(f"  {split}: {n} sequences, {size / 1e6:.1f} MB compressed")
total = time.perf_counter() - t_start
print(f"\ntotal wall {total:.1f} s (target <= 30 s; STOVE ~430 s single-threaded: {430 / total:.0f}x)")
print(f"  generation wall {gen_wall:.1f} s = physics {physics:.1f} CPU-s + rendering {render:.1f} CPU-s "
      f"over {args.workers} workers, plus process start and transfer")
print(f"  writing (compressed .npz, atomic) {write:.1f} s")
