"""PPO vs MPC: collision rate against the environment samples each method used.

For each avoidance preset: PPO at several training budgets, GNN-MPC with GNNs
trained on datasets of several sizes (transitions = sequences x 100 steps, the
Monte-Carlo ego policy for discrete, random for continuous), random actions
(0 samples) and GT-MPC (the true simulator, no samples). Every method is
evaluated on the same seeded episodes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# GNN training: 40 epochs of gnn_epoch_steps batches of 256, capped at gnn_minutes (the full plan
# trains as long as `make pretrained` does for the shipped models)
QUICK = {"ppo": [10_000, 30_000], "gnn": [10_000, 30_000], "episodes": 10, "gnn_minutes": 0.5, "gt_population": 16,
         "gt_iterations": 1}  # gnn_epoch_steps: 600 (left out so that earlier quick runs continue)
FULL = {"ppo": [20_000, 100_000, 300_000, 1_000_000], "gnn": [10_000, 30_000, 100_000], "episodes": 100,
        "gnn_minutes": 10.0, "gnn_epoch_steps": 1000, "gt_population": 64, "gt_iterations": 3}
PRESETS = ("avoid-continuous", "avoid-discrete")


@dataclass
class Row:
    preset: str
    method: str
    samples: int
    rate: float
    se: float
    seconds: float


def _load_rows(path: Path, mode: dict) -> tuple[list[Row], float]:
    """Rows and elapsed seconds of an earlier, interrupted run of the same plan in this directory."""
    if not path.is_file():
        return [], 0.0
    saved = json.loads(path.read_text())
    if saved.get("mode") != mode:
        raise ValueError(f"{path.parent} holds a comparison with another plan or seed ({saved.get('mode')}); "
                         "use another --out or delete it")
    return [Row(**r) for r in saved["rows"]], float(saved.get("elapsed_s", 0.0))


def _save_rows(path: Path, mode: dict, rows: list[Row], elapsed: float) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps({"mode": mode, "elapsed_s": elapsed, "rows": [dataclasses.asdict(r) for r in rows]},
                              indent=1))
    os.replace(tmp, path)


def run_compare(out: str | os.PathLike, quick: bool = True, seed: int = 0, presets=PRESETS,
                log=print) -> Path:
    """Run the comparison into ``out``; rerunning after an interruption keeps the finished rows
    (``rows.json``) and continues the GNN training it was in (``train --resume``)."""
    from billiards_env import datasets, get_config
    from billiards_env.adapters import ego_action_space
    from billiards_env.cli import DEFAULT_DATA_POLICY, write_gif

    from . import SimulatorModel, load_model
    from .baselines.ppo import PPOPolicy, train_ppo
    from .evaluation import run_episodes
    from .extras import require
    from .policies import MPCPolicy, RandomPolicy
    from .training import TrainConfig, train

    require("ppo")  # before minutes of GNN rows, not at the first PPO row
    plan = QUICK if quick else FULL
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mode = {"quick": quick, "seed": seed, "plan": plan}
    rows_path = out / "rows.json"
    rows, elapsed_before = _load_rows(rows_path, mode)
    if rows:
        log(f"continuing {out}: {len(rows)} rows already measured ({rows_path})")
    else:  # the datasets and runs below are reused on a rerun: mark the directory with the plan now
        _save_rows(rows_path, mode, rows, 0.0)
    done = {(r.preset, r.method, r.samples) for r in rows}
    t_all = time.perf_counter() - elapsed_before
    eval_seed = 10_000 + seed  # evaluation episodes differ from every training seed
    episodes = plan["episodes"]

    def record(preset, method, samples, policy, seconds_before: float, t0: float):
        res = run_episodes(policy, preset, episodes, eval_seed, batch=10, record=True)
        r = Row(preset, method, samples, float(res.rates.mean()),
                float(res.rates.std(ddof=1) / math.sqrt(len(res.rates))),
                seconds_before + time.perf_counter() - t0)
        rows.append(r)
        _save_rows(rows_path, mode, rows, time.perf_counter() - t_all)
        write_gif(out / f"{preset}-{method}-{samples}.gif", res.frames)
        log(f"{preset:17s} {method:8s} samples {samples:>9,d}  collision rate {r.rate:.4f} +- {r.se:.4f} "
            f"({r.seconds:.0f} s)")

    for preset in presets:
        cfg = get_config(preset)
        if (preset, "random", 0) not in done:
            record(preset, "random", 0, RandomPolicy(ego_action_space(cfg), seed=seed), 0.0, time.perf_counter())
        if (preset, "gt-mpc", 0) not in done:
            record(preset, "gt-mpc", 0, MPCPolicy(SimulatorModel(cfg), "cem", seed=seed, horizon=10,
                                          population=plan["gt_population"], elites=min(8, plan["gt_population"] // 2),
                                          iterations=plan.get("gt_iterations", 3)), 0.0, time.perf_counter())
        for size in plan["gnn"]:
            if (preset, "gnn-mpc", size) in done:
                continue
            t0 = time.perf_counter()
            n_seq = max(1, size // 100)
            data = out / "data" / f"{preset}-{size}"
            policy_name = DEFAULT_DATA_POLICY[cfg.action_mode]
            for split, n in (("train", n_seq), ("test", max(20, n_seq // 5))):
                if not (data / f"{split}.npz").is_file():
                    ds = datasets.generate(preset, policy_name, n, 100, seed=seed, split=split, images=False,
                                           workers=2)
                    datasets.save(ds, data / f"{split}.npz")
            run = out / "runs" / f"{preset}-{size}"
            tc = TrainConfig(epochs=40, steps_per_epoch=plan.get("gnn_epoch_steps", 600), batch_size=256, rollout=1,
                             eval_windows=500, max_minutes=plan["gnn_minutes"], seed=seed)
            result = train(data, run, tc, resume=True, progress=False, gifs=0, log=lambda s: None)
            if result["interrupted"]:
                raise KeyboardInterrupt
            record(preset, "gnn-mpc", size, MPCPolicy(load_model(run), "cem", seed=seed, horizon=10), 0.0, t0)
        budgets = [b for b in plan["ppo"] if (preset, "ppo", b) not in done]
        if budgets:
            # one PPO run to the largest budget; the smaller budgets are its snapshots on the way
            run = out / "ppo" / preset
            top = max(plan["ppo"])
            final = run / "policy.json"
            if not (final.is_file() and json.loads(final.read_text())["timesteps"] >= top):
                final = train_ppo(preset, top, run, seed=seed, n_envs=2, eval_freq=max(top // 20, 2_000),
                                  checkpoint_freq=max(top // 10, 5_000), progress=False, snapshots=budgets,
                                  resume=True)
            for budget in budgets:
                path = final if budget == top else run / f"snapshot-{budget}.json"
                meta = json.loads(path.read_text())
                record(preset, "ppo", budget, PPOPolicy(path), float(meta.get("train_seconds", 0.0)),
                       time.perf_counter())
    return write_compare_report(rows, out, quick, time.perf_counter() - t_all)


def efficiency(rows: list[Row], preset: str) -> str:
    gnn = [r for r in rows if r.preset == preset and r.method == "gnn-mpc"]
    ppo = sorted((r for r in rows if r.preset == preset and r.method == "ppo"), key=lambda r: r.samples)
    if not gnn or not ppo:
        return "n/a"
    ref = max(gnn, key=lambda r: r.samples)
    match = next((r for r in ppo if r.rate <= ref.rate), None)
    if match is None:
        # the smallest dataset whose GNN-MPC already beats PPO's largest budget bounds the ratio
        last = ppo[-1]
        beat = min((r for r in gnn if r.rate < last.rate), key=lambda r: r.samples)
        return (f"PPO did not reach GNN-MPC@{ref.samples:,} ({ref.rate:.4f}) within {last.samples:,} samples; "
                f"GNN-MPC@{beat.samples:,} ({beat.rate:.4f}) already beats PPO@{last.samples:,} ({last.rate:.4f}): "
                f"ratio > {last.samples / beat.samples:.1f}x")
    return f"PPO needed {match.samples:,} samples to match GNN-MPC@{ref.samples:,}: {match.samples / ref.samples:.1f}x"


def write_compare_report(rows: list[Row], out: Path, quick: bool, seconds: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = sorted({r.preset for r in rows})
    fig, axes = plt.subplots(1, len(presets), figsize=(6 * len(presets), 4), squeeze=False)
    lines = ["# PPO vs MPC: collision rate against environment samples", "",
             f"Mode: {'quick' if quick else 'full'}; total wall time {seconds / 60:.1f} min on this machine. "
             "Collision rate: fraction of the 100 steps of an episode with an ego contact, mean and standard error "
             "over the same seeded evaluation episodes for every method. Samples: environment steps used to train "
             "(PPO) or in the GNN's dataset (GNN-MPC); random and GT-MPC use none.", "",
             "| preset | method | samples | collision rate | s.e. | wall time (s) |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.preset} | {r.method} | {r.samples:,} | {r.rate:.4f} | {r.se:.4f} | {r.seconds:.0f} |")
    lines += ["", "Sample efficiency (PPO samples needed to match GNN-MPC at its largest dataset):", ""]
    for ax, preset in zip(axes[0], presets):
        lines.append(f"- {preset}: {efficiency(rows, preset)}")
        for method, style in (("ppo", "o-"), ("gnn-mpc", "s-")):
            pts = sorted((r.samples, r.rate, r.se) for r in rows if r.preset == preset and r.method == method)
            if pts:
                x, y, e = map(np.array, zip(*pts))
                ax.errorbar(x, y, yerr=e, fmt=style, label=method, capsize=3)
        for method, style in (("random", "--"), ("gt-mpc", ":")):
            for r in rows:
                if r.preset == preset and r.method == method:
                    ax.axhline(r.rate, linestyle=style, color="gray", label=f"{method} ({r.rate:.3f})")
        ax.set(xscale="log", xlabel="environment samples", ylabel="collision rate", title=preset)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = out / ".comparison.png.tmp.png"
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, out / "comparison.png")
    lines += ["", "Plot: `comparison.png`; one GIF per method and budget: `PRESET-METHOD-SAMPLES.gif`.", ""]
    report = out / "report.md"
    (out / ".report.md.tmp").write_text("\n".join(lines))
    os.replace(out / ".report.md.tmp", report)
    return report
