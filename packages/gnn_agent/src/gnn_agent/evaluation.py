"""Evaluate policies on the Gymnasium view: collision rate and decision latency.

K environments run side by side; the policy gets their K observations in one
``predict`` call (one batched model call per planner iteration), so evaluation
scales with the batch rather than with Python loops.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from billiards_env import BilliardsEnv


@dataclass
class EvalResult:
    method: str
    horizon: int | None
    rates: np.ndarray  # collision rate of each episode
    latencies: np.ndarray  # seconds per predict call
    batch: int
    frames: list[np.ndarray] = field(default_factory=list, repr=False)

    @property
    def row(self) -> dict[str, Any]:
        r = self.rates
        lat = self.latencies * 1e3
        return {
            "method": self.method,
            "horizon": "" if self.horizon is None else self.horizon,
            "episodes": len(r),
            "collision_rate": float(r.mean()),
            "std": float(r.std(ddof=1)) if len(r) > 1 else float("nan"),
            "se": float(r.std(ddof=1) / np.sqrt(len(r))) if len(r) > 1 else float("nan"),
            "latency_median_ms": float(np.median(lat)),
            "latency_p95_ms": float(np.percentile(lat, 95)),
            "batch": self.batch,
            "decisions_per_s": float(self.batch / np.median(self.latencies)),
        }


def run_episodes(
    policy,
    preset: str,
    episodes: int,
    seed: int = 0,
    *,
    batch: int = 10,
    steps: int = 100,
    ball_policy: str = "passive",
    record: bool = False,
    method: str = "",
    horizon: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> EvalResult:
    """Episode e uses ``reset(seed=seed + e)``; ``record`` keeps the frames of episode 0."""
    envs = [BilliardsEnv(preset, ball_policy=ball_policy, render_mode="rgb_array" if record and i == 0 else None,
                         render_size=128) for i in range(min(batch, episodes))]
    rates: list[float] = []
    latencies: list[float] = []
    frames: list[np.ndarray] = []
    for start in range(0, episodes, len(envs)):
        ids = list(range(start, min(start + len(envs), episodes)))
        active = envs[: len(ids)]
        policy.reset()
        obs = [env.reset(seed=seed + e)[0] for env, e in zip(active, ids)]
        if record and start == 0:
            frames.append(active[0].render())
        hits = np.zeros(len(ids))
        for _ in range(steps):
            t0 = time.perf_counter()
            actions, _ = policy.predict(np.stack(obs), deterministic=True)
            latencies.append(time.perf_counter() - t0)
            for j, env in enumerate(active):
                obs[j], reward, _, _, _ = env.step(actions[j])
                hits[j] += reward < 0
            if record and start == 0:
                frames.append(active[0].render())
        rates.extend(hits / steps)
        if progress is not None:
            progress(len(ids))
    return EvalResult(method, horizon, np.array(rates), np.array(latencies), len(envs), frames)


def write_report(results: list[EvalResult], out: str | os.PathLike, title: str) -> Path:
    """table.md, results.csv, collision_rates.png and one GIF per method, atomically."""
    from billiards_env.cli import write_gif

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r.row for r in results]
    fields = list(rows[0])
    tmp = out / ".results.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, out / "results.csv")
    lines = [f"# {title}", "", "| method | horizon | episodes | collision rate | std | s.e. | latency median (ms) | "
             "latency p95 (ms) | batch K | decisions/s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['horizon']} | {r['episodes']} | {r['collision_rate']:.4f} | {r['std']:.4f} "
                     f"| {r['se']:.4f} | {r['latency_median_ms']:.1f} | {r['latency_p95_ms']:.1f} | {r['batch']} "
                     f"| {r['decisions_per_s']:.0f} |")
    lines += ["", "Collision rate: fraction of the 100 steps of an episode with an ego contact (mean, std and "
              "standard error over episodes). Latency: wall time of one predict call for K environments.", ""]
    md = out / "table.md"
    (out / ".table.md.tmp").write_text("\n".join(lines))
    os.replace(out / ".table.md.tmp", md)
    _plot(rows, out / "collision_rates.png", title)
    for r in results:
        if r.frames:
            name = r.method + (f"-h{r.horizon}" if r.horizon is not None else "")
            write_gif(out / f"{name}.gif", r.frames)
    return md


def _plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['method']}" + (f"\nH={r['horizon']}" if r["horizon"] != "" else "") for r in rows]
    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(rows)), 3.5))
    ax.bar(range(len(rows)), [r["collision_rate"] for r in rows], yerr=[r["se"] for r in rows], capsize=4)
    ax.set_xticks(range(len(rows)), labels, fontsize=8)
    ax.set(ylabel="collision rate", title=title)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
