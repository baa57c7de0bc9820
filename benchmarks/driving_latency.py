"""Where the GNN-MPC decision time goes on highway-fast-v0 (docs/driving.md section 3).

Pads the heap as the comparison does (driving.mpc.reserve_heap, since the seventeenth session; the
figures of docs/driving.md section 3 from before it were taken without).

    OMP_NUM_THREADS=1 python benchmarks/driving_latency.py reports/driving/highway/model.safetensors \
        data/driving/highway-test.npz
"""

import sys
import time

import numpy as np
import torch

from gnn_agent.driving import data, load_model
from gnn_agent.driving.mpc import MPCDriver, driving_cost, reserve_heap

torch.set_num_threads(1)
reserve_heap()
model = load_model(sys.argv[1])
states = data.kinematics_rows(data.load(sys.argv[2]).rows[:30, 0])
actions = np.eye(5)[np.random.default_rng(0).integers(5, size=(67, 5))]
start = time.perf_counter()
for s in states:
    pred, p = model.rollout(np.repeat(s[None], 67, 0), actions)
rollout = (time.perf_counter() - start) / len(states)
cost = driving_cost("highway")
start = time.perf_counter()
for _ in states:
    cost(pred, p)
cost_s = (time.perf_counter() - start) / len(states)
driver = MPCDriver(model, "highway")
start = time.perf_counter()
for s in states:
    driver(s)
decision = (time.perf_counter() - start) / len(states)
print(f"one rollout of 67 candidates x 5 steps: {rollout * 1e3:.1f} ms; the cost: {cost_s * 1e3:.2f} ms; "
      f"a decision (3 CEM iterations): {decision * 1e3:.1f} ms ({len(states)} states)")
