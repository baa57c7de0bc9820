"""Evaluate policies on the Gymnasium view: collision rate and decision latency.

K environments run side by side; the policy gets their K observations in one
``predict`` call (one batched model call per planner iteration), so evaluation
scales with the batch rather than with Python loops.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from billiards_env import MAX_EPISODE_STEPS, BilliardsEnv, ego_action_space, get_config
from billiards_env.render import video_frames
from billiards_env.stats import CONFIDENCE, RateInterval, rate_interval, ratio_claim

from . import PRETRAINED, SimulatorModel, load_model, pretrained_path
from .planning import CEMConfig, MCTSConfig
from .policies import MPCPolicy, RandomPolicy
from .storage import atomic_write, save_figure, write_gif

#: evaluation environments are seeded with seed + EVAL_SEED_OFFSET (compare's episodes, PPO's
#: evaluation env), apart from every training seed
EVAL_SEED_OFFSET = 10_000
#: evaluation episodes per method unless said (the headline figures' number)
EPISODES = 100
#: the policies ``evaluate`` knows by name
POLICIES = ("gnn-mpc", "gt-mpc", "random", "ppo", "pixel-mpc")
#: the planners of the MPC policies, with the config each takes
PLANNERS: dict[str, type] = {"cem": CEMConfig, "mcts": MCTSConfig}


@dataclass
class EvalResult:
    method: str
    horizon: int | None
    rates: np.ndarray  # collision rate of each episode
    latencies: np.ndarray  # seconds per predict call
    batch: int
    frames: list[np.ndarray] = field(default_factory=list, repr=False)
    steps: int = MAX_EPISODE_STEPS  # steps per episode

    @property
    def interval(self) -> RateInterval:
        """The collision rate with its 95% interval (:func:`billiards_env.stats.rate_interval`)."""
        return rate_interval(self.rates, self.steps)

    @property
    def row(self) -> dict[str, Any]:
        r = self.rates
        lat = self.latencies * 1e3
        ci = self.interval
        return {
            "method": self.method,
            "horizon": "" if self.horizon is None else self.horizon,
            "episodes": len(r),
            "collision_rate": float(r.mean()),
            "ci_low": ci.low,
            "ci_high": ci.high,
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
    steps: int = MAX_EPISODE_STEPS,
    ball_policy: str = "passive",
    record: bool = False,
    method: str = "",
    horizon: int | None = None,
    label: str | None = None,
    progress: Callable[[int], None] | None = None,
    observation_type: str | None = None,
    ball_colors: str | None = None,
) -> EvalResult:
    """Episode e uses ``reset(seed=seed + e)``; ``record`` keeps the video frames of episode 0
    (:func:`billiards_env.render.video_frames`, labelled ``label``, by default the method, the
    horizon and the seed). Batches of ``batch`` episodes run in lockstep; ``progress`` is called after every
    lockstep step with the number of env steps it took (the batch's size). ``observation_type`` and
    ``ball_colors`` go to the envs; by default the observation is the policy's ``observation_type``
    attribute (pixel policies have one), else states, and the colours the policy's ``ball_colors``
    (a pixel policy's training frames), else distinct; a pixel policy is refused on other colours."""
    if observation_type is None:
        observation_type = getattr(policy, "observation_type", "state")
    trained_on = getattr(policy, "ball_colors", None)
    if ball_colors is None:
        ball_colors = trained_on or "distinct"
    elif trained_on not in (None, ball_colors):  # only pixel policies carry their colours
        raise ValueError(f"{type(policy).__name__} was trained on {trained_on!r} ball colours, the evaluation "
                         f"renders {ball_colors!r} (--ball-colors)")
    envs = [BilliardsEnv(preset, ball_policy=ball_policy, observation_type=observation_type, ball_colors=ball_colors)
            for _ in range(min(batch, episodes))]
    rates: list[float] = []
    latencies: list[float] = []
    trace: list[tuple[np.ndarray, bool]] = []
    for start in range(0, episodes, len(envs)):
        ids = list(range(start, min(start + len(envs), episodes)))
        active = envs[: len(ids)]
        policy.reset()
        obs = [env.reset(seed=seed + e)[0] for env, e in zip(active, ids)]
        if record and start == 0:
            trace.append((active[0].world.get_state()[:, :2], False))
        hits = np.zeros(len(ids))
        for _ in range(steps):
            t0 = time.perf_counter()
            actions, _ = policy.predict(np.stack(obs), deterministic=True)
            latencies.append(time.perf_counter() - t0)
            contact = np.zeros(len(ids), bool)
            for j, env in enumerate(active):
                obs[j], reward, _, _, _ = env.step(actions[j])
                contact[j] = reward < 0
            hits += contact
            if record and start == 0:
                trace.append((active[0].world.get_state()[:, :2], bool(contact[0])))
            if progress is not None:
                progress(len(ids))
        rates.extend(hits / steps)
    frames: list[np.ndarray] = []
    if trace:
        cfg = envs[0].config
        positions, contacts = zip(*trace)
        if label is None:
            label = method + (f" H={horizon}" if horizon is not None else "") + f", seed {seed}"
        frames = list(video_frames(np.stack(positions), cfg.radius, cfg.size, label=label,
                                   contacts=np.array(contacts), total_steps=steps))
    return EvalResult(method, horizon, np.array(rates), np.array(latencies), len(envs), frames, steps)


def write_report(results: list[EvalResult], out: str | os.PathLike, title: str) -> Path:
    """table.md, results.csv, collision_rates.png and one GIF per method, atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r.row for r in results]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write(out / "results.csv", buf.getvalue())
    lines = [f"# {title}", "", f"| method | horizon | episodes | collision rate | {CONFIDENCE:.0%} interval | std | s.e. | "
             "latency median (ms) | latency p95 (ms) | batch K | decisions/s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['horizon']} | {r['episodes']} | {r['collision_rate']:.4f} "
                     f"| [{r['ci_low']:.4f}, {r['ci_high']:.4f}] | {r['std']:.4f} | {r['se']:.4f} "
                     f"| {r['latency_median_ms']:.1f} | {r['latency_p95_ms']:.1f} | {r['batch']} "
                     f"| {r['decisions_per_s']:.0f} |")
    lines += ["", f"Collision rate: fraction of the {MAX_EPISODE_STEPS} steps of an episode with an ego contact (mean, "
              "std and standard error over episodes). Interval: a bootstrap over the episodes (contact steps within "
              "an episode are correlated; the episodes are independent), widened to contain the exact Clopper-Pearson "
              "interval on the count of contact steps, so that a rate of 0 still has an upper bound "
              "(`billiards_env.stats.rate_interval`, docs/design.md section 9). Latency: wall time of one predict call "
              "for K environments.", ""]
    if len(results) > 1:
        worst = max(results, key=lambda r: r.interval.rate)
        lines += [f"Against {_name(worst)} (the highest rate):", ""]
        lines += [f"- {_name(r)}: {ratio_claim(worst.interval, r.interval)}" for r in results if r is not worst]
        lines.append("")
    md = atomic_write(out / "table.md", "\n".join(lines))
    _plot(results, out / "collision_rates.png", title)
    for r in results:
        if r.frames:
            name = r.method + (f"-h{r.horizon}" if r.horizon is not None else "")
            write_gif(out / f"{name}.gif", r.frames)
    return md


def _name(result: EvalResult) -> str:
    return result.method + (f" H={result.horizon}" if result.horizon is not None else "")


def _plot(results: list[EvalResult], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plotting import interval_caption, plot_rates, rate_axis, rate_floor

    intervals = [r.interval for r in results]
    labels = [r.method + (f"\nH={r.horizon}" if r.horizon is not None else "") for r in results]
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(results)), 4))
    floor = rate_floor(intervals)
    plot_rates(ax, range(len(results)), intervals, floor, fmt="o", color="C0")
    for i, r in enumerate(intervals):
        text = f"{r.rate:.4f}" if r.rate > 0 else f"0 (upper end {r.high:.4f})"
        ax.annotate(text, (i, max(r.rate, floor)), xytext=(6, 0), textcoords="offset points", fontsize=7, va="center")
    ax.set_xticks(range(len(results)), labels, fontsize=8)
    ax.set_xlim(-0.5, len(results) - 0.3)
    rate_axis(ax, floor)
    ax.set_title(title, fontsize=9)
    fig.text(0.5, 0.01, interval_caption([len(r.rates) for r in results], CONFIDENCE), ha="center", va="bottom",
             fontsize=7, wrap=True)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    save_figure(fig, path)


def gnn_model(preset: str, source: str | os.PathLike | None = None):
    """The GNN a preset plans with: ``source`` (a run directory or checkpoint .json, or a shipped
    model's name), else the shipped model of the preset, else the one of its action mode (a GNN
    runs on any number of balls)."""
    mode = get_config(preset).action_mode
    source = str(source) if source else (preset if preset in PRETRAINED else f"avoid-{mode}")
    if source not in PRETRAINED and not Path(source).exists():
        raise ValueError(f"no GNN for preset {preset}: pass --model (a run directory or checkpoint .json)")
    model = load_model(pretrained_path(source) if source in PRETRAINED else source)
    if model.config.action_mode != mode:
        raise ValueError(f"model {source} was trained for {model.config.action_mode} actions, preset {preset} has {mode}")
    return model


def make_policy(name: str, preset: str, horizon: int = 10, *, seed: int = 0, ball_policy: str = "passive",
                planner: str = "cem", planner_config: CEMConfig | MCTSConfig | None = None,
                model: str | os.PathLike | None = None, ppo_model: str | os.PathLike | None = None,
                pixel_model: str | os.PathLike | None = None, ball_colors: str = "distinct"):
    """A policy of :data:`POLICIES` for ``preset``. MPC plans with ``planner`` configured by
    ``planner_config`` (its defaults if None), whose horizon (MCTS: tree depth) is ``horizon``;
    ``model`` is the GNN (see :func:`gnn_model`), ``ppo_model`` a policy.json of ``ppo train``,
    ``pixel_model`` a pixel model (default: the one shipped for the preset) trained on frames of
    ``ball_colors``."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose from {list(POLICIES)}")
    if name == "random":
        return RandomPolicy(ego_action_space(get_config(preset)), seed=seed)
    if name == "ppo":
        from .baselines.ppo import PPOPolicy

        if not ppo_model:
            raise ValueError("--policy ppo needs --ppo-model (a policy.json written by `gnn-agent ppo train`)")
        return PPOPolicy(ppo_model)
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; choose from {list(PLANNERS)}")
    config = planner_config if planner_config is not None else PLANNERS[planner]()
    config = dataclasses.replace(config, **{"depth" if planner == "mcts" else "horizon": horizon})
    if name == "pixel-mpc":
        from .models.pixel import load_pixel_model, shipped_pixel_name
        from .policies import PixelMPCPolicy

        pixel_model = pixel_model or shipped_pixel_name(preset, ball_colors)
        world = load_pixel_model(pixel_model)
        if world.config.action_mode != get_config(preset).action_mode:
            raise ValueError(f"pixel model {pixel_model} has {world.config.action_mode} actions, preset {preset} not")
        return PixelMPCPolicy(world, planner, seed=seed, **dataclasses.asdict(config))
    world = SimulatorModel(preset, ball_policy=ball_policy, seed=seed) if name == "gt-mpc" else gnn_model(preset, model)
    return MPCPolicy(world, planner, seed=seed, **dataclasses.asdict(config))


def evaluate_policies(methods: Sequence[str], preset: str, horizons: Sequence[int] = (10,), *, episodes: int = EPISODES,
                      seed: int = 0, batch: int = 10, ball_policy: str = "passive", gifs: bool = True,
                      progress: bool = False, log: Callable[[str], None] | None = None,
                      ball_colors: str = "distinct", **policy_options: Any) -> list[EvalResult]:
    """Run every method (the MPC ones at every horizon) on the same seeded episodes;
    ``policy_options`` go to :func:`make_policy`."""
    unknown = [m for m in methods if m not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policy {unknown}; choose from {list(POLICIES)}")
    if any(h < 1 for h in horizons):
        raise ValueError("horizons must be positive")
    results = []
    for method in methods:
        for h in ([None] if method in ("random", "ppo") else horizons):
            policy = make_policy(method, preset, h or 1, seed=seed, ball_policy=ball_policy, ball_colors=ball_colors,
                                 **policy_options)
            bar = _progress_bar(episodes * MAX_EPISODE_STEPS, f"{method} H={h or '-'}") if progress else None
            res = run_episodes(policy, preset, episodes, seed, batch=batch, ball_policy=ball_policy, record=gifs,
                               method=method, horizon=h, progress=bar.update if bar else None,
                               ball_colors=ball_colors)
            if bar:
                bar.close()
            if log is not None:
                r = res.row
                log(f"{method:8s} H={h if h else '-':>3} collision rate {r['collision_rate']:.4f} "
                    f"[{r['ci_low']:.4f}, {r['ci_high']:.4f}] "
                    f"latency {r['latency_median_ms']:.1f} ms (p95 {r['latency_p95_ms']:.1f}), "
                    f"{r['decisions_per_s']:.0f} decisions/s with K={r['batch']}")
            results.append(res)
    return results


def _progress_bar(total: int, desc: str):
    from tqdm import tqdm

    """Env steps of all episodes (episodes run in lockstep, so an episode count would sit at 0 until
    the whole batch ends)."""
    return tqdm(total=total, desc=desc, unit="step", leave=False)
