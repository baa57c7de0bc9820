"""Supervised training of the GNN dynamics on ground-truth states.

Loss: a K-step rollout from a window's first state with the recorded actions,
feeding predictions back in; per step, the squared state error in units of the
one-step change's std plus the contact BCE, averaged over the K steps.
Learning rate: cosine decay over the planned steps, a function of the global
step alone, so a resumed run follows the same schedule.
"""

from __future__ import annotations

import csv
import dataclasses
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
from billiards_env.render import draw

from ..models.gnn import GNNConfig, InteractionNetwork, contact_bce
from .checkpoint import load_network, load_optimizer, read_meta, save_checkpoint
from .data import Windows, augment_symmetry
from .metrics import evaluate, rollout

CSV_FIELDS = ["epoch", "split", "step", "lr", "loss", "pos_err", "vel_err", "coll_bce", "coll_auc",
              "rmse_1", "rmse_5", "rmse_10", "rmse_20", "cv_rmse_1", "cv_rmse_10", "rmse_10_ego",
              "rmse_10_others", "train_seconds"]


@dataclass
class TrainConfig:
    epochs: int = 20
    steps_per_epoch: int = 300
    batch_size: int = 128
    rollout: int = 4
    noise: float = 0.0
    lr: float = 2e-3
    hidden: int = 128
    #: wall gaps on the nodes and time to contact on the edges (see GNNConfig)
    geometry_features: bool = True
    #: start the ego from its commanded velocity (see GNNConfig)
    ego_prior: bool = True
    #: messages only between balls within reach of each other (see GNNConfig)
    local_messages: bool = True
    #: free flight with wall bounces as the network's starting point (see GNNConfig)
    wall_prior: bool = True
    #: the ego stops at its first contact, gated by the contact head (see GNNConfig)
    ego_stop: bool = True
    #: map each training window through a random symmetry of the square box
    augment: bool = True
    contact_weight: float = 1.0
    seed: int = 0
    eval_windows: int = 2000
    max_minutes: float | None = None
    device: str = "cpu"
    threads: int | None = None

    def validate(self) -> None:
        for name in ("epochs", "steps_per_epoch", "batch_size", "rollout", "hidden", "eval_windows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not (self.noise >= 0 and math.isfinite(self.noise)):
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("--device cuda asked for, but torch sees no CUDA GPU")


def load_split(data_dir: str | os.PathLike, split: str) -> datasets.Dataset:
    return datasets.load(Path(data_dir) / f"{split}.npz", images=False)


def learning_rate(cfg: TrainConfig, step: int) -> float:
    total = cfg.epochs * cfg.steps_per_epoch
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(step / total, 1.0))))


def rollout_loss(net: InteractionNetwork, batch, cfg: TrainConfig, gen: torch.Generator | None = None):
    s0, actions, targets, contacts = batch
    std = net.loss_scale(s0.shape[1])
    if cfg.noise > 0:
        s0 = s0 + cfg.noise * std * torch.randn(s0.shape, generator=gen).to(s0.device)
    s, loss_state, loss_contact = s0, 0.0, 0.0
    for k in range(actions.shape[1]):
        s, log_nc = net.step(s, actions[:, k], contacts[:, k])
        loss_state = loss_state + (((s - targets[:, k]) / std) ** 2).mean()
        loss_contact = loss_contact + contact_bce(log_nc, contacts[:, k])
    k = actions.shape[1]
    return (loss_state + cfg.contact_weight * loss_contact) / k


class _Writer:
    """metrics.csv (rewritten atomically each epoch) and optional TensorBoard."""

    def __init__(self, out: Path, keep_until_epoch: int, tensorboard: bool) -> None:
        self.path = out / "metrics.csv"
        self.rows: list[dict[str, Any]] = []
        if self.path.is_file():
            with open(self.path) as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["epoch"]) <= keep_until_epoch]
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ValueError("--tensorboard needs the tensorboard package: pip install 'gnn-agent[tensorboard]'") from None
            self.tb = SummaryWriter(str(out / "tensorboard"))

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append({k: row.get(k, "") for k in CSV_FIELDS})
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, CSV_FIELDS)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)
        if self.tb is not None:
            for key, value in row.items():
                if key not in ("epoch", "split", "step") and isinstance(value, float) and math.isfinite(value):
                    self.tb.add_scalar(f"{row['split']}/{key}", value, row["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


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

    Batches and noise of step k come from a generator seeded with (seed, k), so
    a run resumed from a checkpoint continues exactly as if never stopped.
    ``on_step(global_step)`` is called after every optimizer step. Ctrl-C
    (KeyboardInterrupt) saves the last checkpoint first. Returns the last test
    metrics plus ``interrupted`` and ``stopped_early`` flags.
    """
    cfg = cfg or TrainConfig()
    cfg.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    train_w, test_w = Windows(load_split(data_dir, "train")), Windows(load_split(data_dir, "test"))
    if train_w.config != test_w.config:
        raise ValueError("train and test splits come from different env configs")

    state: dict[str, Any] = {"global_step": 0, "best_test_loss": math.inf, "train_seconds": 0.0}
    if resume and (out / "last.json").is_file():
        net, meta = load_network(out / "last.json")
        saved = meta["state"]
        # runs saved before a feature existed were trained without it
        older = {"augment": False, "geometry_features": False, "ego_prior": False, "local_messages": False,
                 "wall_prior": False, "ego_stop": False}
        cfg = TrainConfig(**{**older, **saved["train_config"], "max_minutes": cfg.max_minutes, "device": cfg.device})
        state.update({k: saved[k] for k in ("global_step", "best_test_loss", "train_seconds")})
        log(f"resuming {out} at step {state['global_step']} (epoch {state['global_step'] // cfg.steps_per_epoch})")
    else:
        if resume:
            log(f"no checkpoint in {out}; starting a new run")
        torch.manual_seed(cfg.seed)
        model_cfg = GNNConfig(env=train_w.config.to_dict(), hidden=cfg.hidden, action_dim=train_w.actions.shape[-1],
                              geometry_features=cfg.geometry_features, ego_prior=cfg.ego_prior,
                              local_messages=cfg.local_messages, wall_prior=cfg.wall_prior, ego_stop=cfg.ego_stop)
        with torch.no_grad():
            stats = train_w.stats(InteractionNetwork(model_cfg).targets, free_ego_only=cfg.ego_stop)
        torch.manual_seed(cfg.seed)
        net = InteractionNetwork(dataclasses.replace(model_cfg, **stats))
    device = torch.device(cfg.device)
    net.to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    if state["global_step"] > 0:
        load_optimizer(out / "last.json", optimizer)
    gen = torch.Generator()

    def checkpoint(name: str) -> None:
        save_checkpoint(out, name, net, optimizer,
                        {**state, "train_config": dataclasses.asdict(cfg), "data": str(data_dir)})

    writer = _Writer(out, state["global_step"] // cfg.steps_per_epoch, tensorboard)
    total_steps = cfg.epochs * cfg.steps_per_epoch
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=state["global_step"], desc="training", unit="step")
    interrupted = stopped_early = False
    last_test: dict[str, Any] = {}
    t_start = time.perf_counter() - state["train_seconds"]
    done_already = cfg.max_minutes is not None and state["train_seconds"] > 60 * cfg.max_minutes
    try:
        while state["global_step"] < total_steps and not done_already:
            net.train()
            gen.manual_seed(cfg.seed * 1_000_003 + state["global_step"])
            batch = train_w.sample(cfg.batch_size, cfg.rollout, gen)
            if cfg.augment:
                batch = augment_symmetry(batch, train_w.config, gen)
            batch = [t.to(device) for t in batch]
            lr = learning_rate(cfg, state["global_step"])
            for group in optimizer.param_groups:
                group["lr"] = lr
            loss = rollout_loss(net, batch, cfg, gen)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            optimizer.step()
            state["global_step"] += 1
            state["train_seconds"] = time.perf_counter() - t_start
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss.item():.4f}")
            if on_step is not None:
                on_step(state["global_step"])
            over_time = cfg.max_minutes is not None and state["train_seconds"] > 60 * cfg.max_minutes
            if state["global_step"] % cfg.steps_per_epoch == 0 or over_time:
                epoch = math.ceil(state["global_step"] / cfg.steps_per_epoch)
                net.cpu()
                for split, w, count in (("train", train_w, cfg.eval_windows // 4), ("test", test_w, cfg.eval_windows)):
                    m = evaluate(net, w, count=count, seed=cfg.seed + 1)
                    row = {"epoch": epoch, "split": split, "step": state["global_step"], "lr": lr,
                           "train_seconds": round(state["train_seconds"], 1), **m}
                    writer.add(row)
                last_test = row
                net.to(device)
                if bar is None:
                    log(f"epoch {epoch}: test loss {m['loss']:.4f}, 1-step {m['rmse_1']:.4f}, "
                        f"10-step {m.get('rmse_10', float('nan')):.3f}, AUC {m['coll_auc']:.4f}")
                if m["loss"] < state["best_test_loss"]:
                    state["best_test_loss"] = m["loss"]
                    checkpoint("best")
                checkpoint("last")
                if over_time:
                    stopped_early = True
                    log(f"stopping: the {cfg.max_minutes} minute limit is reached")
                    break
    except KeyboardInterrupt:
        interrupted = True
        checkpoint("last")
        log(f"interrupted at step {state['global_step']}: checkpoint saved, continue with --resume")
    finally:
        if bar is not None:
            bar.close()
        writer.close()
    net.cpu().eval()
    if not interrupted:
        plot_curves(out / "metrics.csv", out / "curves.png")
        for i in range(min(gifs, test_w.n_sequences)):
            write_rollout_gif(net, test_w, i, out / f"rollout_{i}.gif")
    return {**last_test, "interrupted": interrupted, "stopped_early": stopped_early,
            "global_step": state["global_step"], "train_seconds": state["train_seconds"]}


def plot_curves(csv_path: Path, png_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for split in ("train", "test"):
        r = [x for x in rows if x["split"] == split]
        ep = [int(x["epoch"]) for x in r]
        axes[0].plot(ep, [float(x["loss"]) for x in r], label=split)
        axes[1].plot(ep, [float(x["rmse_1"]) for x in r], label=f"{split} 1-step")
        if r and r[0]["rmse_10"]:
            axes[1].plot(ep, [float(x["rmse_10"]) for x in r], "--", label=f"{split} 10-step")
        axes[2].plot(ep, [float(x["coll_auc"]) for x in r], label=split)
    axes[0].set(title="loss", xlabel="epoch", yscale="log")
    axes[1].set(title="position RMSE (box units)", xlabel="epoch", yscale="log")
    axes[2].set(title="contact-head AUC", xlabel="epoch")
    for ax in axes:
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = png_path.with_name(f".{png_path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png_path)


def write_rollout_gif(net: InteractionNetwork, windows: Windows, index: int, path: Path, steps: int = 50,
                      size: int = 96) -> None:
    """Real (left) against predicted (right) rollout of one test sequence."""
    import imageio.v3 as iio

    steps = min(steps, windows.length)
    s0 = windows.seq[index : index + 1, 0]
    pred, _ = rollout(net, s0, windows.actions[index : index + 1, :steps])
    cfg = windows.config
    real = draw(windows.seq[index, : steps + 1, :, :2].numpy(), cfg.radius, cfg.size, size)
    fake = draw(torch.cat([s0, pred[0]]).numpy()[:, :, :2], cfg.radius, cfg.size, size)
    sep = np.full((steps + 1, size, 2, 3), 128, np.uint8)
    frames = np.concatenate([real, sep, fake], axis=2)
    tmp = path.with_name(f".{path.name}.tmp.gif")
    iio.imwrite(tmp, frames, extension=".gif", duration=100, loop=0)
    os.replace(tmp, path)


def resume_config(out_dir: str | os.PathLike) -> dict[str, Any]:
    """The training config saved in a run directory's last checkpoint."""
    return read_meta(Path(out_dir) / "last.json")[1]["state"]["train_config"]
