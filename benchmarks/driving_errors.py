"""Where a vehicle GNN's 1-step error on the other vehicles is (docs/driving-log.md section 2).

    OMP_NUM_THREADS=1 python benchmarks/driving_errors.py reports/driving/highway/model.safetensors \
        data/driving/highway-test.npz

Per vehicle and step (the present, alive vehicles of the test windows), the GNN's and constant
velocity's mean position error in groups, and each group's share of the GNN's total error.
"""

import sys

import numpy as np
import torch

from gnn_agent.driving import data, load_model, train
from gnn_agent.driving.model import constant_velocity

torch.set_num_threads(1)
net, w = load_model(sys.argv[1]).net, data.load(sys.argv[2])
b = train.to_batch(w, net.config.actions, net.config.continuous)
with torch.no_grad():
    pred, _ = train.unroll(net, b, 1)
cv = constant_velocity(b.frame[:, 0], net.config.dt)
alive = (b.crash[:, 0] < 0.5) & b.valid[:, 0]
m = b.mask[:, 1] & b.mask[:, 0] & alive[:, None]
m[:, 0] = False  # the other vehicles
err = (pred[:, 0, :, :2] - b.frame[:, 1, :, :2]).norm(dim=-1)
err_cv = (cv[..., :2] - b.frame[:, 1, :, :2]).norm(dim=-1)
first = torch.as_tensor(w.step == 0)[:, None].expand_as(m)
sideways = (b.frame[:, 1, :, 1] - b.frame[:, 0, :, 1]).abs() > 0.3
h0, h1 = b.frame[:, 0, :, 4:6], b.frame[:, 1, :, 4:6]
turning = (h0[..., 0] * h1[..., 1] - h0[..., 1] * h1[..., 0]).abs() > 0.05
near = b.frame[:, 0, :, :2].norm(dim=-1) < 50
groups = {"all": m, "with a previous step": m & b.prev_mask, "an episode's first step": m & first,
          "moving sideways > 0.3 m": m & sideways, "not moving sideways": m & ~sideways,
          "sideways or first step": m & (sideways | first), "heading change > 0.05 rad": m & turning,
          "within 50 m of the ego": m & near, "constant velocity error < 1 m": m & (err_cv < 1)}
total = float(err[m].sum())
print(f"{'group':32s} {'steps':>6s} {'share':>6s} {'GNN m':>7s} {'CV m':>7s} {'error share':>11s}")
for name, g in groups.items():
    n = int(g.sum())
    print(f"{name:32s} {n:6d} {n / int(m.sum()):6.3f} {float(err[g].mean()):7.3f} {float(err_cv[g].mean()):7.3f} "
          f"{float(err[g].sum()) / total:11.2f}")
print(f"({np.count_nonzero(w.step == 0)} windows at an episode's first step of {len(w)})")
