"""World-model figures of vehicle-GNN training variants on one recording (docs/driving-log.md section 2.1).

    OMP_NUM_THREADS=1 python benchmarks/driving_variants.py data/driving highway 1500 OUT \
        history=0,huber=0 history=1,huber=0,ego_history=1 history=1,ego_history=0

Each VARIANT is comma-separated TrainConfig fields (history, ego_history, leader, intent: 0 or 1;
huber, unroll); the model is trained on DATA/SCENE-train.npz, saved as OUT/VARIANT.safetensors (for
benchmarks/driving_tuning.py) and measured on DATA/SCENE-test.npz; a variant with intent=1 on
DATA/SCENE-intent-train.npz and DATA/SCENE-intent-test.npz (`compare --intent` records them).
"""

import sys
import time
from dataclasses import fields
from pathlib import Path

import torch

from gnn_agent.driving import data, train
from gnn_agent.driving.model import save_model

torch.set_num_threads(1)
src, scene, steps, out = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
out.mkdir(parents=True, exist_ok=True)
types = {f.name: f.type for f in fields(train.TrainConfig)}
for variant in sys.argv[5:]:
    kw = dict(item.split("=") for item in variant.split(",") if item)
    cast = {k: (bool(int(v)) if types[k] in (bool, "bool") else float(v) if types[k] in (float, "float") else int(v))
            for k, v in kw.items()}
    cfg = train.TrainConfig(steps=steps, **cast)
    tag = "-intent" if cfg.intent else ""
    train_w, test_w = data.load(src / f"{scene}{tag}-train.npz"), data.load(src / f"{scene}{tag}-test.npz")
    start = time.perf_counter()
    net = train.train(train_w, cfg, log=None)
    save_model(net, out / f"{variant or 'default'}.safetensors")
    m = train.evaluate(net, test_w)
    print(f"{variant or 'default'} ({time.perf_counter() - start:.0f} s): others {m['vehicles_1step_ratio']:.3f} / "
          f"{m['vehicles_5step_ratio']:.3f}x, ego {m['ego_1step_ratio']:.3f} / {m['ego_5step_ratio']:.3f}x "
          f"constant velocity at 1 / 5 steps, collision AUC {m['collision_auc']:.3f}", flush=True)
