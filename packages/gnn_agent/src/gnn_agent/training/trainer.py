"""Supervised training of the GNN dynamics on ground-truth states.

Loss: a K-step rollout from a window's first state with the recorded actions,
feeding predictions back in; per step, the squared state error in the loss's
units (:meth:`InteractionNetwork.loss_scale`) plus the contact BCE, averaged
over the K steps. With ``fuse_positions`` / ``fuse_velocities`` above 0 the state
fed to the next step is the prediction moved toward the window's state by those
fractions (STOVE's fusion of the dynamics' prediction with the observed state;
docs/pixels.md, "Dynamics"): for windows of inferred states, whose velocities
are noisy labels. Learning rate: cosine decay over the planned steps to
``LR_FLOOR`` of the peak, a function of the global step alone, so a resumed run
follows the same schedule. Batches of step k come from a generator seeded with
(seed, k), and the metrics rows travel in the checkpoint, so ``--resume``
reproduces the uninterrupted run's weights and ``metrics.csv``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from billiards_env import datasets
from billiards_env.render import video_frames

from ..models.gnn import MAX_HIDDEN, GNNConfig, InteractionNetwork, contact_bce, contact_probability
from ..options import (
    DEVICE_PATTERN,
    device,
    learning_rate,
    nonnegative_float,
    nonnegative_int,
    option,
    positive_float,
    positive_int,
    unit_float,
)
from ..storage import atomic_write, save_figure, write_gif
from .checkpoint import CheckpointError, load_first, load_optimizer, save_checkpoint
from .data import Windows, augment_symmetry
from .metrics import evaluate, rollout

CSV_FIELDS = ["epoch", "split", "step", "lr", "loss", "pos_err", "vel_err", "coll_bce", "coll_auc",
              "rmse_1", "rmse_5", "rmse_10", "rmse_20", "cv_rmse_1", "cv_rmse_10", "rmse_10_ego",
              "rmse_10_others", "train_seconds"]
#: the cosine schedule ends at this fraction of the peak learning rate
LR_FLOOR = 0.05
#: gradients are clipped to this global norm
GRAD_CLIP_NORM = 1.0
#: the batch generator of step k is seeded with seed * BATCH_SEED_STRIDE + k (a prime, so runs
#: with nearby seeds share no batch)
BATCH_SEED_STRIDE = 1_000_003
#: the evaluation windows are drawn with seed + EVAL_SEED_OFFSET, apart from the training batches
EVAL_SEED_OFFSET = 1


def hidden_width(text: str) -> int:
    value = positive_int(text)
    if value > MAX_HIDDEN:
        raise ValueError(f"must be <= {MAX_HIDDEN}, got {value}")
    return value


@dataclass
class TrainConfig:
    epochs: int = option(20, "epochs of --steps-per-epoch optimizer steps", positive_int)
    steps_per_epoch: int = option(300, "optimizer steps per epoch; each epoch ends with an evaluation and a "
                                  "checkpoint", positive_int)
    batch_size: int = option(128, "training windows per step", positive_int)
    rollout: int = option(4, "steps of the multi-step rollout loss", positive_int)
    fuse_positions: float = option(0.0, "fraction by which each rollout step's predicted positions move toward "
                                   "the window's before the next step (0: the free rollout, 1: the labels)",
                                   unit_float)
    fuse_velocities: float = option(0.0, "the same for the velocities", unit_float)
    noise: float = option(0.0, "input noise, in units of the loss's std", nonnegative_float)
    lr: float = option(2e-3, f"peak learning rate (cosine decay to {LR_FLOOR} of it)", learning_rate)
    hidden: int = option(128, "width of the network's layers", hidden_width)
    augment: bool = option(True, "map each training window through a random symmetry of the square box")
    contact_weight: float = option(1.0, "weight of the contact BCE in the loss", nonnegative_float)
    seed: int = option(0, "seed of the initial weights and of every batch", nonnegative_int)
    eval_windows: int = option(2000, "test windows of each evaluation (a quarter as many train windows)",
                               positive_int)
    max_minutes: float | None = option(None, "stop (with an evaluation and a checkpoint) after this many minutes "
                                       "of training", positive_float)
    device: str = option("cpu", "torch device: cpu, cuda, cuda:N or mps", device)
    threads: int | None = option(None, "torch CPU threads (default: torch's choice)", positive_int)

    def validate(self) -> None:
        for name in ("epochs", "steps_per_epoch", "batch_size", "rollout", "hidden", "eval_windows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.hidden > MAX_HIDDEN:
            raise ValueError(f"hidden must be <= {MAX_HIDDEN}, got {self.hidden}")
        if not (0 < self.lr <= 1 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be in (0, 1], got {self.lr}")
        for name in ("fuse_positions", "fuse_velocities"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
                raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        for name in ("noise", "contact_weight"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)}")
        if self.max_minutes is not None and not (self.max_minutes > 0 and math.isfinite(self.max_minutes)):
            raise ValueError(f"max_minutes must be > 0, got {self.max_minutes}")
        if self.threads is not None and (isinstance(self.threads, bool) or not isinstance(self.threads, int)
                                         or self.threads < 1):
            raise ValueError(f"threads must be a positive int, got {self.threads!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        if not isinstance(self.device, str) or not DEVICE_PATTERN.fullmatch(self.device):
            raise ValueError(f"device must be cpu, cuda, cuda:N or mps, got {self.device!r}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("--device cuda asked for, but torch sees no CUDA GPU")

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch

    def over_time(self, seconds: float) -> bool:
        return self.max_minutes is not None and seconds > 60 * self.max_minutes


class TrainingError(ValueError):
    """Training cannot go on (e.g. the loss is no longer finite)."""


def load_split(data_dir: str | os.PathLike, split: str) -> datasets.Dataset:
    return datasets.load(Path(data_dir) / f"{split}.npz", images=False)


def learning_rate_at(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * (LR_FLOOR + (1 - LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * min(step / cfg.total_steps, 1.0))))


def rollout_loss(net: InteractionNetwork, batch, cfg: TrainConfig, gen: torch.Generator | None = None):
    s0, actions, targets, contacts = batch
    std = net.loss_scale(s0.shape[1])
    if cfg.noise > 0:
        s0 = s0 + cfg.noise * std * torch.randn(s0.shape, generator=gen).to(s0.device)
    gain = None  # the free rollout; else the per-component fusion gains (positions, velocities)
    if cfg.fuse_positions > 0 or cfg.fuse_velocities > 0:
        gain = torch.tensor([cfg.fuse_positions] * 2 + [cfg.fuse_velocities] * 2).to(s0)
    s, loss_state, loss_contact = s0, 0.0, 0.0
    for k in range(actions.shape[1]):
        pred, log_nc = net.step(s, actions[:, k], contacts[:, k])
        loss_state = loss_state + (((pred - targets[:, k]) / std) ** 2).mean()
        loss_contact = loss_contact + contact_bce(log_nc, contacts[:, k])
        s = pred if gain is None else pred + gain * (targets[:, k] - pred)
    k = actions.shape[1]
    return (loss_state + cfg.contact_weight * loss_contact) / k


class _Writer:
    """metrics.csv (rewritten atomically from all rows each epoch) and optional TensorBoard."""

    def __init__(self, out: Path, tensorboard: bool) -> None:
        self.path = out / "metrics.csv"
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ValueError("--tensorboard needs the tensorboard package: pip install 'gnn-agent[tensorboard]'") from None
            self.tb = SummaryWriter(str(out / "tensorboard"))

    def write(self, rows: list[dict[str, Any]]) -> None:
        buf = io.StringIO(newline="")
        writer = csv.DictWriter(buf, CSV_FIELDS, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write(self.path, buf.getvalue())

    def log(self, row: dict[str, Any]) -> None:
        if self.tb is not None:
            for key, value in row.items():
                if key not in ("epoch", "split", "step") and isinstance(value, float) and math.isfinite(value):
                    self.tb.add_scalar(f"{row['split']}/{key}", value, row["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


class _Run:
    """One training run's network, optimizer and state, and the steps of :func:`train`."""

    def __init__(self, out: Path, data_dir, cfg: TrainConfig, train_w: Windows, test_w: Windows, resume: bool,
                 log: Callable[[str], None]) -> None:
        self.out, self.data_dir, self.train_w, self.test_w, self.log = out, data_dir, train_w, test_w, log
        #: evaluated_step: the step of the last finished end-of-epoch evaluation; metrics: its rows so far
        self.state: dict[str, Any] = {"global_step": 0, "best_test_loss": math.inf, "train_seconds": 0.0,
                                      "evaluated_step": 0, "metrics": []}
        self.cfg, self.net = self._resume(cfg) if resume else (None, None)
        if self.net is None:
            if resume:
                log(f"no checkpoint in {out}; starting a new run")
            self.cfg, self.net = cfg, self._new_network(cfg)
        self.device = torch.device(self.cfg.device)
        self.net.to(self.device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.cfg.lr)
        if self.state["global_step"] > 0:
            load_optimizer(self.source, self.optimizer)
        self.gen = torch.Generator()
        self.best_pending = False

    def _resume(self, cfg: TrainConfig) -> tuple[TrainConfig | None, InteractionNetwork | None]:
        candidates = [self.out / f"{name}.json" for name in ("last", "best") if (self.out / f"{name}.json").is_file()]
        if not candidates:
            return None, None
        net, meta, self.source = load_first(candidates)  # falls back to best if last is unusable
        saved = meta["state"]
        try:
            resumed = TrainConfig(**{**saved["train_config"], "max_minutes": cfg.max_minutes, "device": cfg.device})
            self.state.update({k: saved[k] for k in self.state})
        except (KeyError, TypeError) as exc:
            raise CheckpointError(f"{self.source}: no training state to resume from ({exc})") from None
        self.log(f"resuming {self.out} at step {self.state['global_step']} "
                 f"(epoch {self.state['global_step'] // resumed.steps_per_epoch})")
        return resumed, net

    def _new_network(self, cfg: TrainConfig) -> InteractionNetwork:
        torch.manual_seed(cfg.seed)
        model_cfg = GNNConfig(env=self.train_w.config.to_dict(), hidden=cfg.hidden,
                              action_dim=self.train_w.actions.shape[-1])
        with torch.no_grad():
            stats = self.train_w.stats(InteractionNetwork(model_cfg).targets)
        torch.manual_seed(cfg.seed)
        return InteractionNetwork(dataclasses.replace(model_cfg, **stats))

    # ------------------------------------------------------------------ steps
    def step(self) -> float:
        """One optimizer step; -> its loss. Raises TrainingError if the loss is not finite."""
        cfg, state = self.cfg, self.state
        self.net.train()
        self.gen.manual_seed(cfg.seed * BATCH_SEED_STRIDE + state["global_step"])
        batch = self.train_w.sample(cfg.batch_size, cfg.rollout, self.gen)
        if cfg.augment:
            batch = augment_symmetry(batch, self.train_w.config, self.gen)
        batch = [t.to(self.device) for t in batch]
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate_at(cfg, state["global_step"])
        loss = rollout_loss(self.net, batch, cfg, self.gen)
        if not torch.isfinite(loss):
            raise TrainingError(f"the loss became {loss.item()} at step {state['global_step'] + 1}: training "
                                f"diverged (try a smaller --lr than {cfg.lr}); the last checkpoint is kept")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), GRAD_CLIP_NORM)
        self.optimizer.step()
        state["global_step"] += 1
        return loss.item()

    def evaluation_due(self) -> bool:
        step = self.state["global_step"]
        at_end = step % self.cfg.steps_per_epoch == 0 or self.cfg.over_time(self.state["train_seconds"])
        return step > self.state["evaluated_step"] and at_end

    def end_epoch(self, writer: _Writer) -> dict[str, Any]:
        """Evaluate on both splits, log the rows, checkpoint best (if better) and last; -> the test row."""
        cfg, state = self.cfg, self.state
        step = state["global_step"]
        epoch = math.ceil(step / cfg.steps_per_epoch)
        self.net.cpu()
        rows = []
        for split, w, count in (("train", self.train_w, cfg.eval_windows // 4), ("test", self.test_w, cfg.eval_windows)):
            m = evaluate(self.net, w, count=count, seed=cfg.seed + EVAL_SEED_OFFSET)
            rows.append({"epoch": epoch, "split": split, "step": step, "lr": learning_rate_at(cfg, step - 1),
                         "train_seconds": round(state["train_seconds"], 1), **m})
        self.net.to(self.device)
        state["metrics"] = [*state["metrics"], *rows]
        state["evaluated_step"] = step
        writer.write(state["metrics"])
        for row in rows:
            writer.log(row)
        test = rows[-1]
        if test["loss"] < state["best_test_loss"]:
            state["best_test_loss"] = test["loss"]
            self.best_pending = True
            self.checkpoint("best")
            self.best_pending = False
        self.checkpoint("last")
        return test

    def checkpoint(self, name: str) -> None:
        save_checkpoint(self.out, name, self.net, self.optimizer,
                        {**self.state, "train_config": dataclasses.asdict(self.cfg), "data": str(self.data_dir)})

    def interrupted(self) -> None:
        """Ctrl-C: save what a resume needs (and a best checkpoint the interruption cut short)."""
        if self.best_pending:
            self.checkpoint("best")
        self.checkpoint("last")


def train(
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    cfg: TrainConfig | None = None,
    *,
    resume: bool = False,
    tensorboard: bool = False,
    progress: bool = True,
    gifs: int = 2,
    log: Callable[[str], None] = print,
    on_step: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Train on ``data_dir/{train,test}.npz``; write checkpoints and metrics to ``out_dir``.

    A run resumed from a checkpoint continues exactly as if never stopped, the
    metrics included (an evaluation that an interruption cut short is done
    first). ``on_step(global_step)`` is called after every optimizer step.
    Ctrl-C (KeyboardInterrupt) saves the last checkpoint first; a loss that is
    no longer finite raises :class:`TrainingError`. Returns the last test
    metrics plus ``interrupted`` and ``stopped_early`` flags.
    """
    cfg = cfg or TrainConfig()
    cfg.validate()
    train_w, test_w = Windows(load_split(data_dir, "train")), Windows(load_split(data_dir, "test"))
    return train_windows(train_w, test_w, out_dir, cfg, data_label=str(data_dir), resume=resume,
                         tensorboard=tensorboard, progress=progress, gifs=gifs, log=log, on_step=on_step)


def train_windows(
    train_w: Windows,
    test_w: Windows,
    out_dir: str | os.PathLike,
    cfg: TrainConfig | None = None,
    *,
    data_label: str = "",
    resume: bool = False,
    tensorboard: bool = False,
    progress: bool = True,
    gifs: int = 2,
    log: Callable[[str], None] = print,
    on_step: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """:func:`train` on windows already built (e.g. the pixel model's inferred states);
    ``data_label`` is recorded in the checkpoints as their data."""
    cfg = cfg or TrainConfig()
    cfg.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if train_w.config != test_w.config:
        raise ValueError("train and test splits come from different env configs")
    run = _Run(out, data_label, cfg, train_w, test_w, resume, log)
    cfg, state = run.cfg, run.state
    writer = _Writer(out, tensorboard)
    writer.write(state["metrics"])  # a resumed run's rows are those of its checkpoint
    bar = _progress_bar(cfg.total_steps, state["global_step"]) if progress else None
    interrupted = stopped_early = stepped = False
    t_start = time.perf_counter() - state["train_seconds"]
    try:
        while True:
            if run.evaluation_due():
                m = run.end_epoch(writer)
                if bar is None:
                    log(f"epoch {m['epoch']}: test loss {m['loss']:.4f}, 1-step {m['rmse_1']:.4f}, "
                        f"10-step {m.get('rmse_10', float('nan')):.3f}, AUC {m['coll_auc']:.4f}")
            if cfg.over_time(state["train_seconds"]):
                stopped_early = stepped  # (a resumed run that was over time already only evaluates)
                if stopped_early:
                    log(f"stopping: the {cfg.max_minutes} minute limit is reached")
                break
            if state["global_step"] >= cfg.total_steps:
                break
            loss, stepped = run.step(), True
            state["train_seconds"] = time.perf_counter() - t_start
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}")
            if on_step is not None:
                on_step(state["global_step"])
    except KeyboardInterrupt:
        interrupted = True
        run.interrupted()
        log(f"interrupted at step {state['global_step']}: checkpoint saved, continue with --resume")
    finally:
        if bar is not None:
            bar.close()
        writer.close()
    net = run.net.cpu().eval()
    if not interrupted:
        plot_curves(out / "metrics.csv", out / "curves.png")
        for i in range(min(gifs, test_w.n_sequences)):
            write_rollout_gif(net, test_w, i, out / f"rollout_{i}.gif")
    tests = [r for r in state["metrics"] if r["split"] == "test"]
    return {**(tests[-1] if tests else {}), "interrupted": interrupted, "stopped_early": stopped_early,
            "global_step": state["global_step"], "train_seconds": state["train_seconds"]}


def _progress_bar(total: int, initial: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="training", unit="step")


def _value_axis(ax, values: list[float]) -> None:
    """A log y axis with 1-2-5 tick labels where ``values`` span a decade or more, else a linear one
    (a log axis over less than a decade gets one or two tick labels)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    positive = [v for v in values if v > 0 and math.isfinite(v)]
    if positive and max(positive) / min(positive) >= 10:
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
    else:
        ax.yaxis.set_major_locator(MaxNLocator(6))


#: the contact-head AUC axis spans at least this much below 1, so that a flat 0.996-0.997 is drawn flat
AUC_AXIS_SPAN = 0.1


def plot_curves(csv_path: Path, png_path: Path) -> None:
    """curves.png from metrics.csv (nothing for an empty one): see :func:`curves_figure`."""
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    if rows:
        save_figure(curves_figure(rows), png_path)


def curves_figure(rows: list[dict[str, str]]):
    """The loss, the position RMSE against the constant-velocity baseline (measured on the same
    test windows), and the contact head's AUC, per epoch, from metrics.csv's rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    def column(r: list[dict], key: str) -> list[float]:
        return [float(x[key]) if x.get(key) else float("nan") for x in r]

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    losses, rmses, aucs = [], [], []
    for split, color in (("train", "C0"), ("test", "C1")):
        r = [x for x in rows if x["split"] == split]
        if not r:
            continue
        ep = [int(x["epoch"]) for x in r]
        losses += column(r, "loss")
        axes[0].plot(ep, column(r, "loss"), "o-", ms=3, color=color, label=split)
        axes[1].plot(ep, column(r, "rmse_1"), "o-", ms=3, color=color, label=f"{split} 1-step")
        rmses += column(r, "rmse_1")
        if r[0].get("rmse_10"):
            axes[1].plot(ep, column(r, "rmse_10"), "s--", ms=3, color=color, label=f"{split} 10-step")
            rmses += column(r, "rmse_10")
        aucs += column(r, "coll_auc")
        axes[2].plot(ep, column(r, "coll_auc"), "o-", ms=3, color=color, label=split)
        if split == "test":  # the baseline on the test windows (the same windows every epoch)
            for key, style in (("cv_rmse_1", ":"), ("cv_rmse_10", "-.")):
                if r[-1].get(key):
                    axes[1].plot(ep, column(r, key), style, color="gray",
                                 label=f"constant velocity {key.rsplit('_', 1)[1]}-step (test)")
                    rmses += column(r, key)
            last = r[-1]
            axes[2].annotate(f"test AUC {float(last['coll_auc']):.4f} (epoch {last['epoch']})",
                             (0.98, 0.04), xycoords="axes fraction", ha="right", fontsize=9)
    axes[0].set(title="loss", xlabel="epoch")
    _value_axis(axes[0], losses)
    axes[1].set(title="position RMSE (box units)", xlabel="epoch")
    _value_axis(axes[1], rmses)
    finite = [a for a in aucs if math.isfinite(a)]
    low = min([*finite, 1.0])
    axes[2].set(title="contact-head AUC", xlabel="epoch",
                ylim=(max(0.0, min(low - 0.01, 1.0 - AUC_AXIS_SPAN)), 1.0 + AUC_AXIS_SPAN / 50))
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_rollout_gif(net: InteractionNetwork, windows: Windows, index: int, path: Path, steps: int = 50,
                      size: int = 144) -> None:
    """Real (left) against predicted (right) rollout of one test sequence: video frames with the
    recorded contacts on the left and the predicted ones (probability > 0.5) on the right."""
    steps = min(steps, windows.length)
    s0 = windows.seq[index : index + 1, 0]
    pred, log_nc = rollout(net, s0, windows.actions[index : index + 1, :steps])
    cfg = windows.config
    real_contacts = np.concatenate([[False], windows.contacts[index, :steps].reshape(-1).numpy() > 0.5])
    pred_contacts = np.concatenate([[False], contact_probability(log_nc[0]).reshape(-1).numpy() > 0.5])
    real = video_frames(windows.seq[index, : steps + 1, :, :2].numpy(), cfg.radius, cfg.size, size, label="real",
                        contacts=real_contacts, total_steps=steps)
    fake = video_frames(torch.cat([s0, pred[0]]).numpy()[:, :, :2], cfg.radius, cfg.size, size,
                        label="GNN prediction", contacts=pred_contacts, total_steps=steps)
    sep = np.zeros((steps + 1, real.shape[1], 4, 3), np.uint8)
    write_gif(path, np.concatenate([real, sep, fake], axis=2), fps=10)
