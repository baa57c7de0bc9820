"""GNN-MPC planner settings on validation episodes, apart from the report's evaluation seeds
(docs/driving-log.md section 3.1): choose here, then measure the choice once on the report's episodes.

    OMP_NUM_THREADS=1 python benchmarks/driving_tuning.py intersection \
        reports/driving/intersection/model.safetensors 20 5:10 8:10 8:30

Each VARIANT is HORIZON:CRASH_COST[:PROGRESS_REWARD[:ARRIVAL_REWARD[:OVERLAP[:POPULATION[:ITERATIONS]]]]]
(the report's --progress-reward, --arrival-reward, --overlap as 1, --population and --iterations; left
out: 0, 0, 0 and the report's defaults); episodes are seeded VALIDATION_SEED + i.
"""

import sys
import time

import torch

from gnn_agent.driving import load_model
from gnn_agent.driving.mpc import MPCDriver, run_episode, summarize
from gnn_agent.driving.report import Settings
from gnn_agent.planning import CEMConfig

#: validation seeds: apart from the recordings (0.., 100000..) and the evaluation (10000..)
VALIDATION_SEED = 20_000

torch.set_num_threads(1)
name, model, episodes = sys.argv[1], load_model(sys.argv[2]), int(sys.argv[3])
for variant in sys.argv[4:]:
    horizon, crash_cost, *rest = variant.split(":")
    progress, arrival, overlap, population, iterations = \
        rest + [0, 0, 0, Settings.population, Settings.iterations][len(rest):]
    cem = CEMConfig(horizon=int(horizon), population=int(population), elites=8, iterations=int(iterations))
    driver = MPCDriver(model, name, cem, crash_cost=float(crash_cost), progress_reward=float(progress),
                       arrival_reward=float(arrival), overlap=bool(int(overlap)))
    start = time.perf_counter()
    row = summarize(variant, [run_episode(name, driver, VALIDATION_SEED + i) for i in range(episodes)])
    lo, hi = row["crash_ci"]
    print(f"{variant}: horizon {horizon}, crash cost {crash_cost}, progress {progress}, arrival {arrival}, "
          f"overlap {bool(int(overlap))}, {population} x {iterations}: "
          f"return {row['return']:.2f} +- {row['return_ci']:.2f}, "
          f"crash rate {row['crash_rate']:.2f} [{lo:.2f}, {hi:.2f}], arrival rate {row['arrival_rate']:.2f}, "
          f"decision {row['latency_median_ms']:.0f} ms median ({episodes} episodes, {time.perf_counter() - start:.0f} s)",
          flush=True)
