"""How well can the intersection's other vehicles be predicted without their routes?
(docs/driving-log.md section 2.3)

    OMP_NUM_THREADS=1 python benchmarks/driving_route_floor.py TEST.npz [MODEL.safetensors ...] \
        [--samples 12] [--known-samples 2] [--episodes N]

A reference predictor with more information than the rows, the routes apart: highway-env itself.
Each test episode of the recording (``data.record``'s seeds, meta ``seed`` + episode) is replayed
with its recorded ego actions (the env is deterministic given the seed and the actions; every
replayed state is checked against the recording's rows), and at each step the running env is
copied (``copy.deepcopy``, as the oracle does) and played forward with the recorded actions:

- ``same``: one copy as it is, same routes and same random generator: it must reproduce the
  recording (a check of the replay; error ~0);
- ``routes known``: ``--known-samples`` copies with the true routes and a fresh random generator (future
  spawns and the other draws redrawn): what the rest of the future's randomness leaves;
- ``routes drawn``: ``--samples`` copies whose other vehicles that have not entered the junction
  (still on an incoming lane ``o* -> ir*`` and steering along it) get a destination drawn as the env draws most (uniform
  over the three other exits) and a fresh random generator. A vehicle's route is not in the rows
  until it turns; everything else the copy knows is more than the rows show (each driver's IDM
  parameters, vehicles outside the 10 nodes, the ego's own route), though it draws the routes from
  the env's prior rather than from what a vehicle's past (its yields) shows of them: an estimate of
  what the routes leave, not a strict bound on a model of the rows.

Each predictor's position of a vehicle after k steps is the geometric median of its copies'
positions (the point that minimizes the expected Euclidean error, the figure this measures, under
the copies' distribution). The errors are taken on the windows and vehicles ``train.evaluate``
takes (present at the start and after k steps, the ego alive), beside constant velocity on the same
ones and, for each MODEL, the vehicle GNN's error on the same windows.
"""

import argparse
import copy
import time

import numpy as np
import torch

from gnn_agent.driving import data, train
from gnn_agent.driving.adapter import make_env, road_rows, scene, vehicle_row
from gnn_agent.driving.model import load_model

torch.set_num_threads(1)


def geometric_median(points: np.ndarray, iterations: int = 50) -> np.ndarray:
    """Weiszfeld's iteration over points (S, 2) with NaN rows left out -> (2,) (NaN if none)."""
    p = points[~np.isnan(points).any(-1)]
    if len(p) == 0:
        return np.full(2, np.nan)
    m = p.mean(0)
    for _ in range(iterations):
        d = np.maximum(np.linalg.norm(p - m, axis=-1), 1e-6)
        m = (p / d[:, None]).sum(0) / (1 / d).sum()
    return m


def redraw_routes(sim, rng: np.random.Generator) -> None:
    """Every other vehicle still on an incoming lane gets a destination drawn uniformly over the other three exits."""
    for v in sim.road.vehicles:
        if v in sim.controlled_vehicles or not hasattr(v, "plan_route_to"):
            continue
        start, end, _ = v.lane_index
        target = v.target_lane_index  # a vehicle whose controller already steers into the junction has turned
        if start.startswith("o") and end.startswith("ir") and target[:2] == (start, end):
            here = int(start[1:])
            v.plan_route_to("o" + str(rng.choice([c for c in range(4) if c != here])))


def play(env, tracked_idx: list[int], actions: np.ndarray, steps: int, seed: int | None,
         routes_rng: np.random.Generator | None) -> np.ndarray:
    """Positions (steps, n, 2) of the tracked vehicles (indices into road.vehicles at the copy;
    NaN once one has left the road) in a copy of the env played with ``actions``."""
    sim = copy.deepcopy(env.unwrapped)
    tracked = [sim.road.vehicles[j] for j in tracked_idx]
    if seed is not None:  # a fresh generator, shared by the env and its road as in the original
        sim.np_random.bit_generator.state = np.random.default_rng(seed).bit_generator.state
    if routes_rng is not None:
        redraw_routes(sim, routes_rng)
    out = np.full((steps, len(tracked), 2), np.nan)
    for k in range(steps):
        _, _, terminated, truncated, _ = sim.step(int(actions[k]))
        alive = {id(v) for v in sim.road.vehicles}
        for i, v in enumerate(tracked):
            if id(v) in alive:
                out[k, i] = v.position
        if terminated or truncated:
            break
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("test")
    p.add_argument("models", nargs="*")
    p.add_argument("--samples", type=int, default=12, help="copies per window with the routes drawn")
    p.add_argument("--known-samples", type=int, default=2, help="copies per window with the true routes")
    p.add_argument("--episodes", type=int, default=None, help="the first N episodes only")
    a = p.parse_args()
    w = data.load(a.test)
    s = scene(w.meta["scene"])
    if s.name != "intersection":
        raise SystemExit("routes are the intersection's: give an intersection-v0 recording")
    starts = np.flatnonzero(w.step == 0)
    n_win = len(w) if a.episodes is None or a.episodes >= len(starts) else int(starts[a.episodes])
    starts = starts[:a.episodes]
    K, n = w.actions.shape[1], s.nodes
    preds = {name: np.full((n_win, K, n, 2), np.nan) for name in ("same", "routes known", "routes drawn")}
    env = make_env(s)
    rng = np.random.default_rng(12345)
    t0, worst = time.perf_counter(), 0.0
    for e, first in enumerate(starts):
        env.reset(seed=int(w.meta["seed"]) + e)
        u = env.unwrapped
        idx = first
        while idx < n_win and (idx == first or w.step[idx] != 0):
            _, vehicles = road_rows(env, n)
            rows = np.stack([vehicle_row(v) for v in vehicles])
            present = w.rows[idx, 0, :, 0] > 0.5
            worst = max(worst, float(np.abs(rows[:, 1:] - w.rows[idx, 0, :len(rows), 1:])[present[:len(rows)]].max()))
            if len(vehicles) != int(present.sum()):
                raise SystemExit(f"window {idx}: {len(vehicles)} vehicles replayed, {int(present.sum())} recorded")
            tracked_idx = [u.road.vehicles.index(v) for v in vehicles]
            steps = int(w.valid[idx].sum())
            acts = w.actions[idx]
            nv = len(vehicles)
            preds["same"][idx, :steps, :nv] = play(env, tracked_idx, acts, steps, None, None)[:, :nv]
            for name, redraw, count in (("routes known", False, a.known_samples), ("routes drawn", True, a.samples)):
                runs = np.stack([play(env, tracked_idx, acts, steps, int(rng.integers(2**31)),
                                      rng if redraw else None) for _ in range(count)])
                for k in range(steps):
                    for i in range(nv):
                        preds[name][idx, k, i] = geometric_median(runs[:, k, i])
            _, _, terminated, truncated, _ = env.step(int(acts[0]))
            idx += 1
            if terminated or truncated:
                break
        print(f"episode {e + 1}/{len(starts)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    dt = 1.0 / env.unwrapped.config["policy_frequency"]
    env.close()
    print(f"replay: largest difference from the recorded rows {worst:.2e} (must be ~0)")
    sub = w.subset(np.arange(n_win))
    truth = sub.rows[..., 1:3].astype(np.float64)
    present = sub.rows[..., 0] > 0.5
    alive = np.cumprod(sub.crash < 0.5, 1) * sub.valid
    steps_ahead = np.arange(1, K + 1)[None, :, None, None]
    preds["constant velocity"] = truth[:, :1] + steps_ahead * dt * sub.rows[:, :1, :, 3:5].astype(np.float64)
    errors = {}
    for k in (1, K):
        m = present[:, k] & present[:, 0] & (alive[:, k - 1, None] > 0)
        m[:, 0] = False  # the other vehicles only
        errs = {name: np.linalg.norm(pr[:, k - 1] - truth[:, k], axis=-1)[m] for name, pr in preds.items()}
        errors[k] = errs
        cvm = float(errs["constant velocity"].mean())
        print(f"after {k} step(s), {int(m.sum())} vehicle steps of the other vehicles:")
        for name, err in errs.items():
            missing = int(np.isnan(err).sum())
            print(f"  {name}: {np.nanmean(err):.3f} m, {np.nanmean(err) / cvm:.3f}x constant velocity"
                  + (f" ({missing} without a position in any copy)" if missing else ""))
    for model in a.models:
        mm = train.evaluate(load_model(model).net, sub)
        print(f"{model}: others {mm['vehicles_1step_gnn_m']:.3f} / {mm[f'vehicles_{K}step_gnn_m']:.3f} m "
              f"({mm['vehicles_1step_ratio']:.3f} / {mm[f'vehicles_{K}step_ratio']:.3f}x constant velocity, whose "
              f"{mm['vehicles_1step_cv_m']:.3f} / {mm[f'vehicles_{K}step_cv_m']:.3f} m are the figures above)")

if __name__ == "__main__":
    main()
