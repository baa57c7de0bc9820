"""The driving comparison: data, world model, seeded episodes, report (docs/driving.md section 4).

``python -m gnn_agent.driving --scene highway --out reports/driving/highway`` records
ground-truth windows (sticky random actions), trains the vehicle GNN, measures it
against constant velocity on a test recording, evaluates random, always-IDLE and
GNN-MPC on the same seeded episodes, and writes ``report.md`` (table with 95%
intervals), ``rows.json``, ``returns.png`` and a GIF of one GNN-MPC episode. Every
stage is kept in the output folder (``train.npz``, ``test.npz``, ``model.safetensors``,
``episodes-METHOD.json``) and reused by a rerun with the same settings.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..planning import CEMConfig
from ..storage import atomic_write, save_figure, sha256_file, write_gif, write_json
from . import data, train
from .adapter import SCENES, scene
from .model import load_model, save_model
from .mpc import ConstantDriver, Episode, MPCDriver, RandomDriver, run_episode, summarize

#: evaluation episodes are seeded EVAL_SEED + i, apart from every recording seed
EVAL_SEED = 10_000
TEST_SEED = 100_000


@dataclass
class Settings:
    scene: str = "highway"
    transitions: int = 10_000
    test_transitions: int = 2_000
    train_steps: int = 2_000
    episodes: int = 50
    horizon: int = 5
    population: int = 64
    iterations: int = 3
    crash_cost: float = 10.0
    methods: tuple[str, ...] = ("random", "idle", "gnn-mpc")
    seed: int = 0


def _stage(path: Path, key: dict, make, load, save):
    """Reuse ``path`` if its sidecar key matches, else make and save it."""
    key_path = path.with_name(path.name + ".key.json")
    if path.exists() and key_path.exists() and json.loads(key_path.read_text()) == key:
        return load(path)
    obj = make()
    save(obj, path)
    write_json(key_path, key)
    return obj


def run(settings: Settings, out: str | os.PathLike, log=print, data_dir: str | os.PathLike | None = None) -> dict:
    s, cfg = scene(settings.scene), settings
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    src = Path(data_dir) if data_dir else out
    src.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    def timed(name, fn):
        start = time.perf_counter()
        value = fn()
        timings[name] = round(time.perf_counter() - start, 1)
        return value

    train_w = timed("record_train", lambda: _stage(
        src / f"{s.name}-train.npz", {"transitions": cfg.transitions, "seed": cfg.seed},
        lambda: data.record(s.name, cfg.transitions, seed=cfg.seed), data.load, data.save))
    test_w = timed("record_test", lambda: _stage(
        src / f"{s.name}-test.npz", {"transitions": cfg.test_transitions, "seed": TEST_SEED},
        lambda: data.record(s.name, cfg.test_transitions, seed=TEST_SEED), data.load, data.save))
    log(f"{s.name}: {len(train_w)} train / {len(test_w)} test windows")
    tcfg = train.TrainConfig(steps=cfg.train_steps, seed=cfg.seed)
    model = timed("train", lambda: _stage(
        out / "model.safetensors", {"train": asdict(tcfg), "transitions": cfg.transitions, "seed": cfg.seed},
        lambda: train.train(train_w, tcfg, log=log), lambda p: load_model(p).net,
        lambda net, p: save_model(net, p)))
    metrics = timed("metrics", lambda: train.evaluate(model, test_w))
    log("world model: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                    for k, v in metrics.items()))
    from .model import DrivingWorldModel

    world = DrivingWorldModel(model)
    cem = CEMConfig(horizon=cfg.horizon, population=cfg.population, elites=8, iterations=cfg.iterations)
    rows, gif = [], None
    for method in cfg.methods:
        policy = {"random": lambda: RandomDriver(s.actions), "idle": lambda: ConstantDriver(s.idle),
                  "gnn-mpc": lambda: MPCDriver(world, s.name, cem, crash_cost=cfg.crash_cost)}[method]()
        key: dict = {"episodes": cfg.episodes}
        if method == "gnn-mpc":
            key.update(cem=asdict(cem), crash_cost=cfg.crash_cost, model=sha256_file(out / "model.safetensors"))
        path = out / f"episodes-{method}.json"
        key_path = path.with_name(path.name + ".key.json")
        episodes = None
        if path.exists() and key_path.exists() and json.loads(key_path.read_text()) == key:
            episodes = [Episode(**e) for e in json.loads(path.read_text())]
        if episodes is None:
            start = time.perf_counter()
            episodes = [run_episode(s.name, policy, EVAL_SEED + i) for i in range(cfg.episodes)]
            timings[f"episodes_{method}"] = round(time.perf_counter() - start, 1)
            write_json(path, [asdict(e) for e in episodes])
            write_json(key_path, key)
        row = summarize(method, episodes)
        rows.append(row)
        log(f"{method}: return {row['return']:.2f} +- {row['return_ci']:.2f}, crashes {row['crash_rate']:.2f}, "
            f"arrivals {row['arrival_rate']:.2f}, latency {row['latency_median_ms']:.1f} ms")
    if "gnn-mpc" in cfg.methods:
        policy = MPCDriver(world, s.name, cem, crash_cost=cfg.crash_cost)
        gif = run_episode(s.name, policy, EVAL_SEED, record=True)
        write_gif(out / "gnn-mpc.gif", gif.frames, fps=3)
    result = {"settings": asdict(cfg), "scene": asdict(s), "metrics": metrics, "rows": rows, "timings_s": timings,
              "seconds": round(time.perf_counter() - t0, 1), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs"}
    write_json(out / "rows.json", result)
    if rows:
        _plot(rows, out / "returns.png", s)
    atomic_write(out / "report.md", _markdown(result, gif is not None))
    return result


def _plot(rows: list[dict], path: Path, s) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    names = [r["method"] for r in rows]
    x = np.arange(len(rows))
    axes[0].bar(x, [r["return"] for r in rows], yerr=[r["return_ci"] for r in rows], capsize=4, color="tab:blue")
    axes[0].set_title(f"{s.env_id}: return (95% CI)")
    rate = np.array([r["crash_rate"] for r in rows])
    lo, hi = np.array([r["crash_ci"] for r in rows]).T
    axes[1].bar(x, rate, yerr=[rate - lo, hi - rate], capsize=4, color="tab:red")
    axes[1].set_title("crash rate (Wilson 95%)")
    axes[1].set_ylim(0, 1)
    for ax in axes:
        ax.set_xticks(x, names)
    fig.suptitle(f"{rows[0]['episodes']} seeded episodes per method", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def _markdown(result: dict, gif: bool) -> str:
    s, cfg, m = result["scene"], result["settings"], result["metrics"]
    lines = [f"# gnn-agent on {s['env_id']}", "",
             f"{cfg['transitions']} training transitions (sticky random actions), {cfg['train_steps']} training "
             f"steps; {cfg['episodes']} seeded episodes per method (seeds {EVAL_SEED}..). Machine: "
             f"{result['machine']}; {result['seconds']:.0f} s in all.", "",
             "## World model (test recording, seed 100000)", "",
             "| | GNN (m) | constant velocity (m) | ratio |", "|---|---|---|---|"]
    for who in ("vehicles", "ego"):
        for k in (1, 5):
            if f"{who}_{k}step_gnn_m" in m:
                lines.append(f"| {who}, {k}-step position error | {m[f'{who}_{k}step_gnn_m']:.3f} | "
                             f"{m[f'{who}_{k}step_cv_m']:.3f} | {m[f'{who}_{k}step_ratio']:.2f} |")
    lines += ["", f"Collision AUC (1 step, from recorded states): {m['collision_auc']:.3f} "
              f"({m['collision_positives']} crashes in {m['collision_samples']} steps).", "",
              "## Policies", "",
              "| method | return (95% CI) | crash rate (Wilson 95%) | arrival rate | steps | decision ms (median / p95) |",
              "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lo, hi = r["crash_ci"]
        lines.append(f"| {r['method']} | {r['return']:.2f} +- {r['return_ci']:.2f} | {r['crash_rate']:.2f} "
                     f"[{lo:.2f}, {hi:.2f}] | {r['arrival_rate']:.2f} | {r['steps']:.1f} | "
                     f"{r['latency_median_ms']:.1f} / {r['latency_p95_ms']:.1f} |")
    lines += ["", "![returns](returns.png)", ""]
    if gif:
        lines += ["One GNN-MPC episode (seed 10000):", "", "![gnn-mpc](gnn-mpc.gif)", ""]
    lines += ["Timings (s): " + ", ".join(f"{k} {v}" for k, v in result["timings_s"].items()), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m gnn_agent.driving", description=__doc__.split("\n\n")[0])
    d = Settings()
    p.add_argument("--scene", choices=sorted(SCENES), default=d.scene)
    p.add_argument("--out", required=True)
    p.add_argument("--data", default=None, help="folder for the recorded windows (default: --out)")
    for name in ("transitions", "test_transitions", "train_steps", "episodes", "horizon", "population", "iterations",
                 "seed"):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(d, name))
    p.add_argument("--crash-cost", type=float, default=d.crash_cost)
    p.add_argument("--methods", default=",".join(d.methods), help="comma-separated: random, idle, gnn-mpc")
    a = p.parse_args(argv)
    methods = tuple(x for x in a.methods.split(",") if x)
    bad = set(methods) - {"random", "idle", "gnn-mpc"}
    if bad:
        p.error(f"unknown methods {sorted(bad)}")
    settings = Settings(a.scene, a.transitions, a.test_transitions, a.train_steps, a.episodes, a.horizon,
                        a.population, a.iterations, a.crash_cost, methods, a.seed)
    run(settings, a.out, data_dir=a.data)
    return 0
