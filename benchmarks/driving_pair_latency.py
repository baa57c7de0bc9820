"""Decision time in intersection-multi-agent-v0 with and without the rollout's shortcuts
(driving.model.DrivingWorldModel, ``shortcuts``: repeated sequences and absent rows skipped) and the
heap pad (driving.mpc.reserve_heap); docs/driving.md sections 3.2 and 5.

    OMP_NUM_THREADS=1 python benchmarks/driving_pair_latency.py MODEL.safetensors [--episodes 3] [--no-pad] [--out FILE.json]

Plays seeded pair episodes (seeds 20000.., the validation seeds) with one plan for both cars
(``multi.JointDriver``) on the model with its shortcuts, and on every observation of the episode
also times a second JointDriver that computes every sequence and row, and each car planning alone
both ways (``MPCDriver``, the first car's observation), alternating which goes first. The heap pad
is a setting of the process, so ``--no-pad`` runs the whole benchmark without it. Planner: horizon 8,
population 64, 3 iterations, crash cost 100, progress reward 0.5 (the wider intersection model's).
Prints the medians and the 95th percentiles, the median of the per-decision ratios, the vehicles
present, and how often both versions chose the same actions (they compute the same rollouts, up to
float rounding)."""

import argparse
import json
import time

import numpy as np
import torch

from gnn_agent.driving import load_model, multi
from gnn_agent.driving.model import DrivingWorldModel
from gnn_agent.driving.mpc import MPCDriver, reserve_heap
from gnn_agent.planning import CEMConfig

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("model")
parser.add_argument("--episodes", type=int, default=3)
parser.add_argument("--no-pad", action="store_true", help="leave malloc's default (no reserve_heap)")
parser.add_argument("--out", help="write the figures here as JSON")
args = parser.parse_args()
torch.set_num_threads(1)
padded = False if args.no_pad else reserve_heap()

fast = load_model(args.model)
full = DrivingWorldModel(fast.net, shortcuts=False)
cem = CEMConfig(horizon=8, population=64, elites=8, iterations=3)
terms = dict(crash_cost=100.0, progress_reward=0.5)
timed = {"joint": {}, "alone": {}}
same = {"joint": 0, "alone": 0}
present = []
env = multi.make_env(intent=fast.intent)
for episode in range(args.episodes):
    seed = 20000 + episode
    drivers = {
        "joint": {m: multi.JointDriver(w, cem=cem, **terms) for m, w in (("fast", fast), ("full", full))},
        "alone": {m: MPCDriver(w, multi.SCENE, cem, **terms) for m, w in (("fast", fast), ("full", full))},
    }
    for kind in drivers.values():
        for d in kind.values():
            d.reset(2 * seed)
    obs, _ = env.reset(seed=seed)
    done, step = False, 0
    while not done:
        present.append(int((np.asarray(obs[0])[:, 0] > 0.5).sum()))
        chosen = {}
        for kind, pair in drivers.items():
            order = ("fast", "full") if step % 2 == 0 else ("full", "fast")
            for m in order:
                start = time.perf_counter()
                chosen[kind, m] = pair[m](obs if kind == "joint" else obs[0])
                timed[kind].setdefault(m, []).append(time.perf_counter() - start)
            same[kind] += chosen[kind, "fast"] == chosen[kind, "full"]
        obs, _, terminated, truncated, _ = env.step(tuple(int(a) for a in chosen["joint", "fast"]))
        done, step = terminated or truncated, step + 1
env.close()

decisions = len(present)
figures = {"model": args.model, "episodes": args.episodes, "decisions": decisions, "heap_pad": padded,
           "vehicles_present": {"median": float(np.median(present)), "mean": float(np.mean(present)),
                                "min": min(present), "max": max(present)}}
for kind, t in timed.items():
    fast_s, full_s = np.array(t["fast"]), np.array(t["full"])
    figures[kind] = {
        "shortcuts_median_ms": 1e3 * float(np.median(fast_s)), "shortcuts_p95_ms": 1e3 * float(np.percentile(fast_s, 95)),
        "everything_median_ms": 1e3 * float(np.median(full_s)), "everything_p95_ms": 1e3 * float(np.percentile(full_s, 95)),
        "median_ratio": float(np.median(fast_s / full_s)), "same_actions": same[kind] / decisions}
    print(f"{kind:5s} (heap pad {'on' if padded else 'off'}): shortcuts {figures[kind]['shortcuts_median_ms']:.0f} ms "
          f"median (p95 {figures[kind]['shortcuts_p95_ms']:.0f}), everything {figures[kind]['everything_median_ms']:.0f} "
          f"ms (p95 {figures[kind]['everything_p95_ms']:.0f}); per-decision ratio median "
          f"{figures[kind]['median_ratio']:.3f}; same actions in {same[kind]} of {decisions}")
print(f"vehicles present (of {np.asarray(obs[0]).shape[0]} rows): median {np.median(present):.0f}, "
      f"mean {np.mean(present):.2f}, {min(present)}..{max(present)}, over {decisions} decisions")
if args.out:
    with open(args.out, "w") as f:
        json.dump(figures, f, indent=1)
