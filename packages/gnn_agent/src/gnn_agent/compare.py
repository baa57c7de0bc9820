"""PPO vs MPC: collision rate against the environment samples each method used.

For each avoidance preset: PPO at several training budgets, GNN-MPC with GNNs
trained on datasets of several sizes (transitions = sequences x 100 steps, the
Monte-Carlo ego policy for discrete, random for continuous), random actions
(0 samples) and GT-MPC (the true simulator, no samples). From pixels, as STOVE
compared (the plan :data:`PIXELS`): PPO on stacked frames at several budgets
against MPC on the pixel world model trained on a dataset of frames. Every
method is evaluated on the same seeded episodes.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

from billiards_env import MAX_EPISODE_STEPS
from billiards_env.stats import CONFIDENCE, RateInterval, rate_interval, ratio_claim, separated, summary_interval

from .storage import atomic_write, save_figure, write_gif, write_json

PRESETS = ("avoid-continuous", "avoid-discrete")


@dataclass(frozen=True)
class Plan:
    """The budgets of one comparison. ``name`` is stored in ``rows.json`` with every field, so a
    rerun continues only the same plan; change a plan's figures and its name together."""

    name: str
    #: PPO budgets (env steps): snapshots of one run to the largest
    ppo: tuple[int, ...]
    #: GNN dataset sizes (transitions = sequences x MAX_EPISODE_STEPS)
    gnn: tuple[int, ...]
    #: seeded evaluation episodes per row
    episodes: int
    #: GNN training: gnn_epochs epochs of gnn_epoch_steps batches of 256, capped at gnn_minutes
    gnn_minutes: float
    gnn_epoch_steps: int
    #: GT-MPC's CEM budget
    gt_population: int
    gt_iterations: int
    gnn_epochs: int = 40
    #: random actions and GT-MPC rows
    baselines: bool = True
    #: PPO from pixels budgets (env steps; snapshots of one run, as ``ppo``)
    ppo_pixels: tuple[int, ...] = ()
    #: pixel world model dataset sizes (frames = sequences x MAX_EPISODE_STEPS) and its training: image-model
    #: steps, then GNN epochs x steps (batch 128) on the states inferred from those frames (the shipped
    #: distinct-colour model's recipe until its GNN stage moved to 1e5 frames, docs/pixels.md)
    pixel_frames: tuple[int, ...] = ()
    pixel_perception_steps: int = 500
    pixel_epochs: int = 20
    pixel_epoch_steps: int = 1000


QUICK = Plan("quick", ppo=(10_000, 30_000), gnn=(10_000, 30_000), episodes=10, gnn_minutes=0.5, gnn_epoch_steps=600,
             gt_population=16, gt_iterations=1)
#: trains the GNNs as long as `make pretrained` trains the shipped models
FULL = Plan("full", ppo=(20_000, 100_000, 300_000, 1_000_000), gnn=(10_000, 30_000, 100_000), episodes=100,
            gnn_minutes=10.0, gnn_epoch_steps=1000, gt_population=64, gt_iterations=3)
#: from pixels only: PPO on frames to 1e6 steps against the pixel model's MPC on 2e4 frames
PIXELS = Plan("pixels", ppo=(), gnn=(), episodes=100, gnn_minutes=10.0, gnn_epoch_steps=1000, gt_population=64,
              gt_iterations=3, baselines=False, ppo_pixels=(20_000, 100_000, 300_000, 1_000_000),
              pixel_frames=(20_000,))
#: methods whose rows have a sample budget
SAMPLED = ("ppo", "gnn-mpc", "ppo-pixels", "pixel-mpc")
#: how the report names them
LABELS = {"ppo": "PPO", "gnn-mpc": "GNN-MPC", "ppo-pixels": "PPO from pixels", "pixel-mpc": "pixel-MPC"}


@dataclass
class Row:
    preset: str
    method: str
    samples: int
    rate: float
    se: float
    seconds: float
    #: each evaluation episode's collision rate (empty in rows.json files written before they were kept)
    rates: list[float] = dataclasses.field(default_factory=list)

    #: evaluation episodes (0: not stored, as in older rows.json files; the report takes the plan's)
    episodes: int = 0

    @functools.cached_property
    def interval(self) -> RateInterval:
        """The rate's 95% interval (:func:`billiards_env.stats.rate_interval`); for a row stored without
        its episodes, :func:`billiards_env.stats.summary_interval` (``measured`` is then False)."""
        if self.rates:
            return rate_interval(self.rates, MAX_EPISODE_STEPS)
        return summary_interval(self.rate, self.se, self.episodes, MAX_EPISODE_STEPS)

    @property
    def measured(self) -> bool:
        return bool(self.rates)

    @property
    def name(self) -> str:
        return f"{self.method}@{self.samples:,}" if self.method in SAMPLED else self.method


def _load_rows(path: Path, mode: dict) -> tuple[list[Row], float]:
    """Rows and elapsed seconds of an earlier, interrupted run of the same plan in this directory."""
    if not path.is_file():
        return [], 0.0
    saved = json.loads(path.read_text())
    settings = saved.get("mode", {}).get("settings") if isinstance(saved.get("mode"), dict) else None
    if isinstance(settings, dict):  # a plan field added since: the directory ran with its default
        for f in dataclasses.fields(Plan):
            if f.name not in settings and f.default is not dataclasses.MISSING:
                settings[f.name] = json.loads(json.dumps(f.default))
    if saved.get("mode") != mode:
        raise ValueError(f"{path.parent} holds a comparison with another plan or seed ({saved.get('mode')}); "
                         "use another --out or delete it")
    return [Row(**r) for r in saved["rows"]], float(saved.get("elapsed_s", 0.0))


def _save_rows(path: Path, mode: dict, rows: list[Row], elapsed: float) -> None:
    write_json(path, {"mode": mode, "elapsed_s": elapsed, "rows": [dataclasses.asdict(r) for r in rows]})
    # (asdict leaves out the cached interval: rows.json keeps only what was measured)


class _Comparison:
    """The rows measured so far in ``out`` and the measurement of one more."""

    def __init__(self, out: Path, plan: Plan, seed: int, log) -> None:
        self.out, self.plan, self.seed, self.log = out, plan, seed, log
        # as rows.json stores it (tuples become lists), so that a rerun compares like with like
        self.mode = json.loads(json.dumps({"plan": plan.name, "seed": seed, "settings": dataclasses.asdict(plan)}))
        self.rows_path = out / "rows.json"
        self.rows, elapsed_before = _load_rows(self.rows_path, self.mode)
        if self.rows:
            log(f"continuing {out}: {len(self.rows)} rows already measured ({self.rows_path})")
        else:  # the datasets and runs below are reused on a rerun: mark the directory with the plan now
            _save_rows(self.rows_path, self.mode, self.rows, 0.0)
        self.t_all = time.perf_counter() - elapsed_before

    def done(self, preset: str, method: str, samples: int) -> bool:
        return any((r.preset, r.method, r.samples) == (preset, method, samples) for r in self.rows)

    def record(self, preset: str, method: str, samples: int, policy, seconds_before: float, t0: float) -> None:
        from . import evaluation

        label = f"{method}, {samples:,} samples" if method in SAMPLED else method
        res = evaluation.run_episodes(policy, preset, self.plan.episodes, evaluation.EVAL_SEED_OFFSET + self.seed,
                                      batch=10, record=True, label=label)
        r = Row(preset, method, samples, float(res.rates.mean()),
                float(res.rates.std(ddof=1) / math.sqrt(len(res.rates))), seconds_before + time.perf_counter() - t0,
                [float(x) for x in res.rates], len(res.rates))
        self.rows.append(r)
        _save_rows(self.rows_path, self.mode, self.rows, time.perf_counter() - self.t_all)
        write_gif(self.out / f"{preset}-{method}-{samples}.gif", res.frames)
        self.log(f"{preset:17s} {method:8s} samples {samples:>9,d}  collision rate {r.interval} ({r.seconds:.0f} s)")

    def baselines(self, preset: str) -> None:
        """Random actions and GT-MPC: no samples."""
        from billiards_env import ego_action_space, get_config

        from . import SimulatorModel
        from .policies import MPCPolicy, RandomPolicy

        cfg, plan = get_config(preset), self.plan
        if not self.done(preset, "random", 0):
            self.record(preset, "random", 0, RandomPolicy(ego_action_space(cfg), seed=self.seed), 0.0,
                        time.perf_counter())
        if not self.done(preset, "gt-mpc", 0):
            gt = MPCPolicy(SimulatorModel(cfg), "cem", seed=self.seed, horizon=10, population=plan.gt_population,
                           elites=min(8, plan.gt_population // 2), iterations=plan.gt_iterations)
            self.record(preset, "gt-mpc", 0, gt, 0.0, time.perf_counter())

    def _dataset(self, preset: str, name: str, steps: int, images: bool) -> Path:
        """``out/data/name`` with train (``steps`` / MAX_EPISODE_STEPS sequences of the preset's data
        policy) and test (a fifth, at least 20) splits, made unless already there."""
        from billiards_env import datasets, get_config
        from billiards_env.policies import DEFAULT_DATA_POLICY

        n_seq = max(1, steps // MAX_EPISODE_STEPS)
        data = self.out / "data" / name
        policy_name = DEFAULT_DATA_POLICY[get_config(preset).action_mode]
        for split, n in (("train", n_seq), ("test", max(20, n_seq // 5))):
            if not (data / f"{split}.npz").is_file():
                ds = datasets.generate(preset, policy_name, n, MAX_EPISODE_STEPS, seed=self.seed, split=split,
                                       images=images, workers=2)
                datasets.save(ds, data / f"{split}.npz")
        return data

    def gnn_row(self, preset: str, size: int) -> None:
        """GNN-MPC with a GNN trained on a dataset of ``size`` transitions (made and trained here)."""
        from . import load_model
        from .policies import MPCPolicy
        from .training import TrainConfig, train

        t0 = time.perf_counter()
        data = self._dataset(preset, f"{preset}-{size}", size, images=False)
        run = self.out / "runs" / f"{preset}-{size}"
        tc = TrainConfig(epochs=self.plan.gnn_epochs, steps_per_epoch=self.plan.gnn_epoch_steps, batch_size=256,
                         rollout=1, eval_windows=500, max_minutes=self.plan.gnn_minutes, seed=self.seed)
        result = train(data, run, tc, resume=True, progress=False, gifs=0, log=lambda s: None)
        if result["interrupted"]:
            raise KeyboardInterrupt
        self.record(preset, "gnn-mpc", size, MPCPolicy(load_model(run), "cem", seed=self.seed, horizon=10), 0.0, t0)

    def pixel_row(self, preset: str, frames: int) -> None:
        """MPC on a pixel world model trained on a dataset of ``frames`` frames (made and trained here)."""
        from .models.pixel import load_pixel_model
        from .policies import PixelMPCPolicy
        from .training import TrainConfig
        from .training.pixel_trainer import PixelConfig, train_pixel

        t0 = time.perf_counter()
        data = self._dataset(preset, f"{preset}-pixels-{frames}", frames, images=True)
        run = self.out / "runs" / f"{preset}-pixels-{frames}"
        plan = self.plan
        result = train_pixel(data, run, PixelConfig(perception_steps=plan.pixel_perception_steps),
                             TrainConfig(epochs=plan.pixel_epochs, steps_per_epoch=plan.pixel_epoch_steps,
                                         seed=self.seed), resume=True, progress=False, gifs=0, log=lambda s: None)
        if result["interrupted"]:
            raise KeyboardInterrupt
        policy = PixelMPCPolicy(load_pixel_model(run), "cem", seed=self.seed, horizon=10)
        self.record(preset, "pixel-mpc", frames, policy, 0.0, t0)

    def ppo_rows(self, preset: str, observation: str = "state") -> None:
        """PPO at every budget: one run to the largest, the smaller budgets its snapshots on the way
        (``observation="pixels"``: PPO from stacked frames, the rows ``ppo-pixels``)."""
        from .baselines.ppo import PPOPolicy, read_policy_meta, train_ppo

        method, plan_budgets = ("ppo", self.plan.ppo) if observation == "state" else ("ppo-pixels",
                                                                                      self.plan.ppo_pixels)
        budgets = [b for b in plan_budgets if not self.done(preset, method, b)]
        if not budgets:
            return
        run = self.out / method / preset
        top = max(plan_budgets)
        final = run / "policy.json"
        if not (final.is_file() and read_policy_meta(final)["timesteps"] >= top):
            final = train_ppo(preset, top, run, seed=self.seed, n_envs=2, eval_freq=max(top // 20, 2_000),
                              checkpoint_freq=max(top // 10, 5_000), progress=False, snapshots=budgets, resume=True,
                              observation=observation)
        for budget in budgets:
            path = final if budget == top else run / f"snapshot-{budget}.json"
            policy = PPOPolicy(path)
            self.record(preset, method, budget, policy, float(policy.meta["train_seconds"]), time.perf_counter())


def run_compare(out: str | os.PathLike, quick: bool = True, seed: int = 0, presets=PRESETS, log=print,
                plan: Plan | None = None) -> Path:
    """Run the comparison into ``out`` (``plan``: QUICK or FULL by ``quick``, or e.g. :data:`PIXELS`);
    rerunning after an interruption keeps the finished rows (``rows.json``) and continues the
    training it was in (``train --resume``, ``ppo train --resume``)."""
    from .extras import require

    require("ppo")  # before minutes of GNN rows, not at the first PPO row
    plan = plan or (QUICK if quick else FULL)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    comparison = _Comparison(out, plan, seed, log)
    for preset in presets:
        if plan.baselines:
            comparison.baselines(preset)
        for size in plan.gnn:
            if not comparison.done(preset, "gnn-mpc", size):
                comparison.gnn_row(preset, size)
        for frames in plan.pixel_frames:
            if not comparison.done(preset, "pixel-mpc", frames):
                comparison.pixel_row(preset, frames)
        comparison.ppo_rows(preset)
        comparison.ppo_rows(preset, "pixels")
    return write_compare_report(comparison.rows, out, plan, time.perf_counter() - comparison.t_all)


def efficiency(rows: list[Row], preset: str, model: str = "gnn-mpc", free: str = "ppo") -> str:
    """The sample-efficiency claim of a preset: how many PPO samples match GNN-MPC at its largest
    dataset, or by how much GNN-MPC beats PPO's largest budget. A claim that rests on a difference
    says "not resolved" where the two rates' intervals overlap. ``model``/``free``: the rows that
    play GNN-MPC and PPO (``"pixel-mpc"``/``"ppo-pixels"``: the claim from pixels)."""
    M, F = LABELS[model], LABELS[free]
    gnn = [r for r in rows if r.preset == preset and r.method == model]
    ppo = sorted((r for r in rows if r.preset == preset and r.method == free), key=lambda r: r.samples)
    if not gnn or not ppo:
        return "n/a"
    ref = max(gnn, key=lambda r: r.samples)
    match = next((i for i, r in enumerate(ppo) if r.rate <= ref.rate), None)
    if match is not None:
        found = ppo[match]
        text = (f"{F} needed {found.samples:,} samples to match {M}@{ref.samples:,} ({found.interval} vs "
                f"{ref.interval}): {found.samples / ref.samples:.1f}x")
        if match == 0:
            return text + f" (at most: {found.samples:,} is {F}'s smallest budget)"
        before = ppo[match - 1]
        if separated(before.interval, ref.interval) and before.rate > ref.rate:
            return text
        return (text + f"; not resolved: {F}@{before.samples:,} ({before.interval}) overlaps {M}@{ref.samples:,} "
                f"at 95%, so fewer {F} samples may match it")
    last = ppo[-1]
    text = f"{F} did not reach {M}@{ref.samples:,} ({ref.interval}) within {last.samples:,} samples; "
    # the smallest dataset whose model row resolvably beats the model-free row's largest budget bounds the ratio
    beat = [r for r in gnn if r.rate < last.rate and separated(r.interval, last.interval)]
    if not beat:
        return text + (f"not resolved: no {M} row's 95% interval lies below {F}@{last.samples:,}'s "
                       f"({last.interval})")
    first = min(beat, key=lambda r: r.samples)
    return (text + f"{M}@{first.samples:,} ({first.interval}) already beats {F}@{last.samples:,} "
            f"({last.interval}): ratio > {last.samples / first.samples:.1f}x")


def collision_claims(rows: list[Row], preset: str, free: str = "ppo",
                     models: tuple[str, ...] = ("gnn-mpc", "gt-mpc")) -> list[str]:
    """How many times fewer collisions GNN-MPC (each dataset) and GT-MPC have than PPO at its largest
    budget, each resolved or not (:func:`billiards_env.stats.ratio_claim`); ``free``/``models``:
    other rows in those roles (``"ppo-pixels"``/``("pixel-mpc",)``: from pixels)."""
    ppo = [r for r in rows if r.preset == preset and r.method == free]
    if not ppo:
        return []
    last = max(ppo, key=lambda r: r.samples)
    others = sorted((r for r in rows if r.preset == preset and r.method in models),
                    key=lambda r: (r.method, r.samples))
    return [f"{r.name} vs {last.name}: {ratio_claim(last.interval, r.interval)}" for r in others]


def write_compare_report(rows: list[Row], out: Path, plan: Plan, seconds: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plotting import interval_caption, plot_rates, rate_axis, rate_floor, samples_axis

    for r in rows:  # rows of an older rows.json: their episode count is the plan's
        if not r.episodes:
            r.episodes = len(r.rates) or plan.episodes
    presets = sorted({r.preset for r in rows})
    estimated = any(not r.measured for r in rows)
    fig, axes = plt.subplots(1, len(presets), figsize=(6.5 * len(presets), 5.4), squeeze=False)
    lines = ["# PPO vs MPC: collision rate against environment samples", "",
             f"Mode: {plan.name}; total wall time {seconds / 60:.1f} min on this machine. "
             f"Collision rate: fraction of the {MAX_EPISODE_STEPS} steps of an episode with an ego contact, mean over "
             f"the same seeded evaluation episodes for every method, with its {CONFIDENCE:.0%} interval: a bootstrap "
             "over the episodes, widened to contain the exact Clopper-Pearson interval on the count of contact steps "
             "(docs/design.md section 9), and the standard error. Samples: environment steps used to train "
             "(PPO, on states or frames) or in the world model's dataset (GNN-MPC: transitions of states; "
             "pixel-MPC: frames); random and GT-MPC use none.", "",
             f"| preset | method | samples | collision rate | {CONFIDENCE:.0%} interval | s.e. | episodes | "
             "wall time (s) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ci = r.interval
        mark = "" if r.measured else " *"
        lines.append(f"| {r.preset} | {r.method} | {r.samples:,} | {r.rate:.4f} | [{ci.low:.4f}, {ci.high:.4f}]{mark} "
                     f"| {r.se:.4f} | {r.episodes} | {r.seconds:.0f} |")
    if estimated:
        lines += ["", "\\* stored without its per-episode rates (an older rows.json): the interval is the mean "
                  "+- 1.96 s.e., widened to the exact binomial interval on the count of contact steps."]
    pixels = any(r.method in ("ppo-pixels", "pixel-mpc") for r in rows)
    lines += ["", "Sample efficiency (PPO samples needed to match GNN-MPC at its largest dataset" +
              ("; from pixels: PPO on frames against MPC on the pixel world model" if pixels else "") + "):", ""]
    claims = []
    floor = rate_floor([r.interval for r in rows])
    for ax, preset in zip(axes[0], presets):
        if any(r.preset == preset and r.method in ("ppo", "gnn-mpc") for r in rows):
            lines.append(f"- {preset}: {efficiency(rows, preset)}")
        if pixels:
            lines.append(f"- {preset}, from pixels: {efficiency(rows, preset, 'pixel-mpc', 'ppo-pixels')}")
        claims += [f"- {preset}, {c}" for c in collision_claims(rows, preset)]
        claims += [f"- {preset}, {c}" for c in collision_claims(rows, preset, "ppo-pixels", ("pixel-mpc",))]
        for method, fmt, color in (("ppo", "o-", "C0"), ("gnn-mpc", "s-", "C1"), ("ppo-pixels", "o--", "C3"),
                                   ("pixel-mpc", "s--", "C4")):
            pts = sorted((r for r in rows if r.preset == preset and r.method == method), key=lambda r: r.samples)
            if pts:
                plot_rates(ax, [r.samples for r in pts], [r.interval for r in pts], floor, fmt=fmt, color=color,
                           label=method)
        for method, style, color in (("random", "--", "gray"), ("gt-mpc", ":", "C2")):
            for r in rows:
                if r.preset == preset and r.method == method:
                    ci = r.interval
                    ax.axhspan(max(ci.low, floor), max(ci.high, floor), color=color, alpha=0.12, lw=0)
                    ax.axhline(max(r.rate, floor), linestyle=style, color=color,
                               label=f"{method}: {r.rate:.4f} [{ci.low:.4f}, {ci.high:.4f}]")
        ax.set(xlabel="environment samples (log scale)", title=preset)
        samples_axis(ax, [r.samples for r in rows if r.preset == preset])
        rate_axis(ax, floor)
        ax.grid(axis="x", alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    fig.text(0.5, 0.01, interval_caption([r.episodes for r in rows], CONFIDENCE)
             + (" Bands: the intervals of random and GT-MPC." if any(r.method in ("random", "gt-mpc") for r in rows)
                else "")
             + (" Rows stored without their episodes: mean +- 1.96 s.e., widened likewise." if estimated else ""),
             ha="center", va="bottom", fontsize=8, wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    save_figure(fig, out / "comparison.png")
    if claims:
        lines += ["", "Collision ratios against PPO at its largest budget (a ratio is resolved only where the two "
                  f"{CONFIDENCE:.0%} intervals are disjoint and neither rate is 0):", "", *claims]
    lines += ["", "Plot: `comparison.png`; one GIF per method and budget: `PRESET-METHOD-SAMPLES.gif`.", ""]
    return atomic_write(out / "report.md", "\n".join(lines))
