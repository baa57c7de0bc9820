"""Training of the pixel world model from frames, actions and rewards alone (docs/pixels.md).

Two stages, each resumable, and optional rounds of the joint objective:

1. The image model (:class:`~gnn_agent.models.perception.SlotEncoder`) on single
   frames, by reconstruction (pixel MSE plus blurred-image terms), into
   ``OUT/perception`` (``metrics.csv``, ``last.json`` + weights).
2. The states it infers from every training sequence (tracked positions,
   velocities from them and the actions) become the windows of the state GNN's trainer
   (:func:`~gnn_agent.training.trainer.train_windows`), with the recorded actions
   and the rewards as contact labels, into ``OUT/dynamics`` (the GNN's own
   ``metrics.csv``, checkpoints and ``--resume``).
3. With ``joint_rounds`` above 0, each round re-estimates the training states under the
   joint objective with the GNN fixed (:func:`smooth_states`: the image model's estimate and
   the dynamics' prediction, each a Gaussian, and the contact labels' likelihood), into
   ``OUT/joint-K/states.npz``, and trains the GNN stage again on them, into
   ``OUT/joint-K/dynamics`` with the stage's own loss (docs/pixels.md, "Joint objective").

The training path reads :class:`FrameData` only, which has no states: the true
states of the test split are loaded separately, by :func:`load_eval_states`,
for the evaluation rows (aligned position error, swap rate, velocity error),
and nothing they give feeds back into training or model selection.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as load_bytes
from safetensors.torch import save as save_bytes

from billiards_env import BilliardsConfig, datasets

from ..models.gnn import InteractionNetwork, contact_bce
from ..models.perception import (
    BALL_CONTACTS,
    REFINE_STEPS,
    PerceptionConfig,
    SlotEncoder,
    infer_states,
    reconstruction_loss,
)
from ..models.pixel import PIXEL_FORMAT, PIXEL_VERSION, index_ball_contacts
from ..options import nonnegative_float, nonnegative_int, open_unit_float, option, positive_float, positive_int
from ..storage import atomic_write, save_figure, sha256_bytes, write_blob, write_gif, write_json
from .checkpoint import CheckpointError, load_run
from .data import Windows
from .pixel_metrics import perception_metrics
from .trainer import BATCH_SEED_STRIDE, TrainConfig, train_windows

PERCEPTION_FORMAT = "gnn-agent-perception"
PERCEPTION_VERSION = 1
PERCEPTION_FIELDS = ["step", "lr", "loss", "test_recon", "pos_err", "pos_rmse", "swap_rate", "vel_err", "vel_err_fd", "sequences",
                     "train_seconds"]


@dataclass
class PixelConfig:
    perception_steps: int = option(1200, "optimizer steps of the image model (stage 1)", positive_int)
    perception_batch: int = option(32, "frames per image-model step", positive_int)
    perception_lr: float = option(3e-3, "peak learning rate of the image model (cosine decay)", positive_float)
    channels: int = option(16, "channels of the image model's CNN", positive_int)
    window: int = option(4, "half side (pixels) of the spatial softmax's window around each heatmap's peak "
                         "(0: the whole frame)", nonnegative_int)
    window_from: float = option(0.5, "fraction of the image-model steps after which the window is used",
                                nonnegative_float)
    refine_steps: int = option(REFINE_STEPS, "Adam steps refining each inferred position against its frame "
                               "through the renderer, at inference (0: the CNN's positions)", nonnegative_int)
    starts: int = option(3, "image-model starts (seeds SEED*STARTS+k): each trains --start-steps steps and the one "
                         "with the lowest test reconstruction loss goes on; a start that leaves a slot far from "
                         "every ball reconstructs worse (1: one run of --seed)", positive_int)
    start_steps: int = option(50, "steps of each start before the choice (with --starts above 1)", positive_int)
    eval_every: int = option(300, "image-model steps between evaluations", positive_int)
    eval_sequences: int = option(10, "test sequences of each perception evaluation", positive_int)
    joint_rounds: int = option(0, "rounds of the joint objective after the GNN stage: the training states "
                               "re-estimated under the trained GNN, then the GNN stage trained again on them",
                               nonnegative_int)
    joint_position_gain: float = option(0.9, "weight of the image model's positions against the dynamics' "
                                        "prediction in the joint objective, as a fusion gain g (the estimate's "
                                        "variance is the dynamics' times (1 - g) / g)", open_unit_float)
    joint_velocity_gain: float = option(0.5, "the same for the velocities", open_unit_float)
    joint_first_epochs: int | None = option(None, "epochs of the GNN stage that the first joint round smooths "
                                            "under, when --joint-rounds is above 0 (that stage only serves the "
                                            "round; every round's own stage trains --epochs; default: --epochs)",
                                            positive_int)
    ball_contacts: bool = option(BALL_CONTACTS, "estimate the other balls' velocities after a contact inside a "
                                 "step (with another ball or the ego) from the contact's physics weighed against the "
                                 "frames, where the frames' difference blends the velocities before and after it (the "
                                 "shipped continuous model's recipe; docs/pixels.md, \"Velocities\")")


@dataclass
class FrameData:
    """What the pixel model trains on: frames (N, T, H, W, 3) uint8, actions (N, T, A) with
    ``actions[:, t]`` leading to frame t, rewards (N, T) -- and no states."""

    images: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    config: BilliardsConfig
    ball_colors: str = "distinct"

    def contacts(self) -> np.ndarray:
        return (self.rewards < 0).astype(np.float32)


def load_frames(path: str | os.PathLike) -> FrameData:
    """A split's frames, actions and rewards (its states are dropped here)."""
    ds = datasets.load(path, images=True)
    if ds.images is None:
        raise ValueError(f"{path}: the dataset has no images (generate it without --no-images)")
    return FrameData(ds.images, ds.actions, ds.rewards[..., 0], ds.config, ds.metadata.get("ball_colors", "distinct"))


def load_eval_states(path: str | os.PathLike) -> np.ndarray:
    """The true states (N, T, n, 4) of a split, for evaluation only."""
    return datasets.load(path, images=False).states


def inferred_windows(encoder: SlotEncoder, data: FrameData, ball_contacts: bool = BALL_CONTACTS) -> Windows:
    """Windows of the states the image model infers from ``data``'s frames. Frame 0 has no
    velocity of its own (it is frame 1's), so the windows start at frame 1: seq[j] is frame j+1 and
    the action leading from it to frame j+2 is actions[:, j+2]. The rewards say which steps had an
    ego contact, which stopped the ego (the env's rule), so the GNN learns from the ego's true
    stops rather than from those read off the frames, as acting must (docs/pixels.md, "Velocities")."""
    states = infer_states(encoder, data.images, data.actions, data.contacts() > 0, ball_contacts=ball_contacts)
    return Windows.from_arrays(states[:, 1:], data.actions[:, 2:], data.contacts()[:, 2:], data.config)


def _group_rms(x: torch.Tensor) -> torch.Tensor:
    """(..., n, 4) -> (n, 4): the RMS over everything but the ball and component, pooled over x and y,
    and over the other balls (the ego's own row first)."""
    ego = x[..., :1, :].pow(2).reshape(-1, 2, 2).mean((0, 2)).sqrt()
    others = x[..., 1:, :].pow(2).reshape(-1, 2, 2).mean((0, 2)).sqrt()
    rows = [ego.repeat_interleave(2)] + [others.repeat_interleave(2)] * (x.shape[-2] - 1)
    return torch.stack(rows).clamp_min(1e-6)


def smooth_states(net: InteractionNetwork, windows: Windows, position_gain: float = 0.9, velocity_gain: float = 0.5,
                  *, chunk: int = 50, iterations: int = 50) -> tuple[Windows, dict[str, Any]]:
    """The training states that maximize the joint objective with the GNN ``net`` held fixed: per
    sequence, the states z_t (every frame's positions and velocities) maximizing

        -1/2 sum_t |(z_t - x_t) / s_obs|^2 - 1/2 sum_t |(z_t+1 - f(z_t, a_t, c_t)) / s_dyn|^2
        + sum_t log p(c_t | z_t, a_t)

    with x_t the image model's estimate (``windows.seq``), f the GNN's step with the recorded
    action and contact label, and the last term its contact head's likelihood of the labels. s_dyn
    is the RMS of the GNN's one-step residuals on the estimates (the ego and the other balls,
    positions and velocities apart); s_obs = s_dyn sqrt((1 - g) / g) with g the gains, so g is the
    fraction by which one fusion step (prediction to estimate) would move, as in the GNN stage's fused
    loss. The ego's velocity is held at its estimate: that is the env's action rule applied to the
    action (:func:`~gnn_agent.models.perception.velocity_step`), 0 at its contacts, not a reading of
    the frames. No state label enters: the frames' estimates, the actions and the rewards only.
    L-BFGS on ``chunk`` sequences at a time, on the CPU; -> the windows with the smoothed states,
    and the sigmas and objective before and after (per sequence)."""
    for name, g in (("position_gain", position_gain), ("velocity_gain", velocity_gain)):
        if not 0 < g < 1:
            raise ValueError(f"{name} must be strictly between 0 and 1, got {g}")
    seq, actions, contacts = windows.seq, windows.actions, windows.contacts
    n_seq, length, n, _ = seq.shape
    flags, training = [p.requires_grad for p in net.parameters()], net.training
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)

    def residual(z, act, con):
        pred, log_nc = net.step(z[:, :-1].reshape(-1, n, 4), act.reshape(-1, act.shape[-1]), con.reshape(-1))
        return z[:, 1:] - pred.reshape(z.shape[0], length - 1, n, 4), log_nc

    try:
        with torch.no_grad():
            s_dyn = _group_rms(residual(seq, actions, contacts)[0])
        gain = torch.tensor([position_gain] * 2 + [velocity_gain] * 2)
        s_obs = s_dyn * torch.sqrt((1 - gain) / gain)
        scale = s_obs.clone()  # z = x + scale * delta: unit scale for L-BFGS
        scale[0, 2:] = 0  # the ego's velocity is held
        out, before, after = seq.clone(), 0.0, 0.0
        for c0 in range(0, n_seq, chunk):
            part = slice(c0, min(n_seq, c0 + chunk))
            x, act, con = seq[part], actions[part], contacts[part]
            delta = torch.zeros_like(x, requires_grad=True)
            opt = torch.optim.LBFGS([delta], lr=1, max_iter=iterations, history_size=20,
                                    line_search_fn="strong_wolfe")
            objective = functools.partial(_joint_objective, residual, opt, x, act, con, delta, scale, s_dyn)
            before += objective().item()
            opt.step(objective)
            after += objective().item()
            out[part] = (x + scale * delta).detach()
    finally:
        for p, flag in zip(net.parameters(), flags):
            p.requires_grad_(flag)
        net.train(training)
    smoothed = Windows.from_arrays(out, actions, contacts, windows.config)
    return smoothed, {"s_dyn": s_dyn[:2].tolist(), "s_obs": s_obs[:2].tolist(),
                      "objective_before": before / n_seq, "objective_after": after / n_seq}


def _joint_objective(residual, opt, x, act, con, delta, scale, s_dyn) -> torch.Tensor:
    """L-BFGS's closure: the negative joint objective of the states ``x + scale * delta`` and its
    gradient in ``delta``."""
    opt.zero_grad()
    r, log_nc = residual(x + scale * delta, act, con)
    value = 0.5 * delta.pow(2).sum() + 0.5 * (r / s_dyn).pow(2).sum() + contact_bce(log_nc, con.reshape(-1)) * log_nc.numel()
    value.backward()
    return value.detach()


def _lr(cfg: PixelConfig, step: int) -> float:
    return cfg.perception_lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(step / cfg.perception_steps, 1.0))))


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, PERCEPTION_FIELDS, restval="", extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    atomic_write(path, buf.getvalue())


def save_perception(directory: Path, name: str, encoder: SlotEncoder, state: dict[str, Any]) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    weights, sha = write_blob(directory, name, ".safetensors", save_bytes(tensors))
    meta = {"format": PERCEPTION_FORMAT, "format_version": PERCEPTION_VERSION, "model": encoder.config.to_dict(),
            "files": {"weights": weights, "weights_sha256": sha}, "state": state}
    path = write_json(directory / f"{name}.json", meta)
    for old in directory.glob(f"{name}-*.safetensors"):
        if old.name != weights:
            old.unlink(missing_ok=True)
    return path


def load_perception(path: str | os.PathLike) -> tuple[SlotEncoder, dict[str, Any]]:
    path = Path(path)
    if path.is_dir():
        path = path / "last.json"
    try:
        meta = json.loads(path.read_text())
        if meta.get("format") != PERCEPTION_FORMAT or meta.get("format_version") != PERCEPTION_VERSION:
            raise CheckpointError(f"{path}: not a perception checkpoint of format {PERCEPTION_VERSION}")
        encoder = SlotEncoder(PerceptionConfig.from_dict(meta["model"]))
        weights = meta["files"]["weights"]
        if Path(weights).name != weights:
            raise CheckpointError(f"{path}: files.weights must be a file name beside the JSON")
        data = (path.parent / weights).read_bytes()
        if sha256_bytes(data) != meta["files"]["weights_sha256"]:
            raise CheckpointError(f"{path}: weights do not match their hash")
        encoder.load_state_dict(load_bytes(data))
    except CheckpointError:
        raise
    except (OSError, KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: unusable perception checkpoint ({exc})") from None
    return encoder.eval(), meta


@torch.no_grad()
def evaluate_perception(encoder: SlotEncoder, test: FrameData, test_states: np.ndarray | None,
                        sequences: int, ball_contacts: bool = BALL_CONTACTS) -> dict[str, float]:
    """Test reconstruction loss, and (with the true states) the perception metrics."""
    k = min(sequences, test.images.shape[0])
    frames = test.images[:k, :: max(1, test.images.shape[1] // 10)].reshape(-1, *test.images.shape[2:])
    _, recon = encoder(torch.as_tensor(frames))
    out = {"test_recon": float(reconstruction_loss(recon, encoder.to_float(torch.as_tensor(frames)).to(recon)))}
    if test_states is not None:
        out.update(perception_metrics(infer_states(encoder, test.images[:k], test.actions[:k],
                                                   ball_contacts=ball_contacts), test_states[:k]))
    return out


def train_perception(train: FrameData, test: FrameData, out: Path, cfg: PixelConfig, *,
                     test_states: np.ndarray | None = None, resume: bool = False, threads: int | None = None,
                     seed: int = 0, device: str = "cpu", log: Callable[[str], None] = print) -> SlotEncoder:
    """Stage 1: the image model on ``train``'s frames by reconstruction; evaluation rows on ``test``.
    It trains on ``device`` (the batches are drawn on the CPU, as on any device, so the steps are
    the same) and is returned there; its checkpoints are saved from the CPU."""
    out.mkdir(parents=True, exist_ok=True)
    if threads:
        torch.set_num_threads(threads)
    if resume and (out / "last.json").is_file():
        encoder, meta = load_perception(out / "last.json")
        if meta["state"].get("done"):
            log(f"image model in {out} is trained ({meta['state']['step']} steps); skipping stage 1")
            return encoder.to(device)
        log(f"image model in {out} was interrupted at step {meta['state']['step']}; stage 1 starts again")
    t0 = time.perf_counter()
    # with one start its seed is ``seed``, so a single run is what it was before starts existed
    seeds = [seed] if cfg.starts == 1 else [seed * cfg.starts + k for k in range(cfg.starts)]
    multi = len(seeds) > 1
    first = min(cfg.start_steps, cfg.perception_steps - 1) if multi else 0  # the chosen start's own rows follow
    starts = []
    for s in seeds:
        torch.manual_seed(s)
        encoder = SlotEncoder(PerceptionConfig(env=train.config.to_dict(), n_slots=train.config.n_balls,
                                               channels=cfg.channels, image_size=train.images.shape[2],
                                               window=cfg.window, refine_steps=cfg.refine_steps)).to(device)
        optimizer = torch.optim.Adam(encoder.parameters(), lr=cfg.perception_lr)
        losses = [_perception_step(encoder, optimizer, train, cfg, s, step, device) for step in range(first)]
        recon = evaluate_perception(encoder, test, None, cfg.eval_sequences)["test_recon"] if multi else 0.0
        starts.append((recon, s, encoder, optimizer, losses))
        if multi:
            log(f"perception start seed {s}: test recon {recon:.5f} after {first} steps")
    _, seed, encoder, optimizer, losses = min(starts, key=lambda c: c[0])  # the first of equals: seeds[0] alone
    chosen = {"start_seeds": seeds, "start_recon": [c[0] for c in starts], "seed": seed} if multi else {"seed": seed}
    del starts
    rows: list[dict[str, Any]] = []
    for step in range(first, cfg.perception_steps):
        losses.append(_perception_step(encoder, optimizer, train, cfg, seed, step, device))
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.perception_steps:
            encoder.windowed = True
            seconds = time.perf_counter() - t0
            row = {"step": step + 1, "lr": _lr(cfg, step), "loss": float(np.mean(losses)),
                   **evaluate_perception(encoder, test, test_states, cfg.eval_sequences, cfg.ball_contacts),
                   "train_seconds": round(seconds, 1)}
            losses = []
            rows.append(row)
            _write_rows(out / "metrics.csv", rows)
            log("perception step {step}: loss {loss:.5f}, test recon {test_recon:.5f}, position error "
                "{pe:.4f}, swaps {sw:.3f} ({s:.0f} s)".format(step=step + 1, loss=row["loss"],
                                                                test_recon=row["test_recon"],
                                                                pe=row.get("pos_err", float("nan")),
                                                                sw=row.get("swap_rate", float("nan")), s=seconds))
            save_perception(out, "last", encoder, {"step": step + 1, "done": step + 1 == cfg.perception_steps,
                                                   "train_config": dataclasses.asdict(cfg), "train_seconds": seconds,
                                                   **chosen})
            save_figure(perception_figure(rows), out / "curves.png")
    return encoder.eval()


def _perception_step(encoder: SlotEncoder, optimizer, train: FrameData, cfg: PixelConfig, seed: int, step: int,
                     device: str) -> float:
    """One image-model step: its batch depends on ``seed`` and ``step`` only, so a start that goes on
    continues exactly as one run would."""
    n_seq, length = train.images.shape[:2]
    encoder.train()
    encoder.windowed = step >= cfg.window_from * cfg.perception_steps
    gen = torch.Generator()
    gen.manual_seed(seed * BATCH_SEED_STRIDE + step)
    seq = torch.randint(0, n_seq, (cfg.perception_batch,), generator=gen).numpy()
    t = torch.randint(0, length, (cfg.perception_batch,), generator=gen).numpy()
    frames = torch.as_tensor(train.images[seq, t]).to(device)
    for group in optimizer.param_groups:
        group["lr"] = _lr(cfg, step)
    _, recon = encoder(frames)
    loss = reconstruction_loss(recon, encoder.to_float(frames))
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(encoder.parameters(), 1.0)
    optimizer.step()
    return loss.item()


def perception_figure(rows: list[dict[str, Any]]):
    """The image model's curves from its metrics rows: reconstruction losses, the aligned position
    error (and the velocity errors) against the targets' scale, and the identity-swap rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def column(key: str) -> list[float]:
        return [float(r[key]) if r.get(key) not in (None, "") else float("nan") for r in rows]

    step = column("step")
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot(step, column("loss"), "o-", label="train loss (mean since the last row)")
    axes[0].plot(step, column("test_recon"), "s-", label="test reconstruction loss")
    axes[0].set(yscale="log", title="reconstruction", xlabel="image-model step")
    axes[1].plot(step, column("pos_err"), "o-", label="aligned position error")
    axes[1].plot(step, column("vel_err"), "s-", label="velocity error vs the env's")
    axes[1].plot(step, column("vel_err_fd"), "^-", label="velocity error vs true positions' differences")
    axes[1].axhline(0.05, color="gray", ls="--", lw=1, label="0.05 (the issue's target)")
    axes[1].set(yscale="log", title="test sequences, box units (per step)", xlabel="image-model step")
    axes[2].plot(step, column("swap_rate"), "o-", color="C3")
    axes[2].set(ylim=(-0.05, 1.05), title="sequences with an identity swap", xlabel="image-model step")
    for ax in axes:
        ax.grid(alpha=0.3)
    for ax in axes[:2]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_pixel_gif(model, data: FrameData, index: int, path: str | os.PathLike, start: int = 2, steps: int = 30,
                    scale: int = 4) -> Path:
    """One test sequence as three panels: the real frames | the image model's reconstruction
    (its decoder drawing the states it infers from each frame) | the rollout (the GNN predicting
    from the state inferred at frame ``start`` with the recorded actions, drawn by the decoder)."""
    from PIL import Image, ImageDraw

    images = data.images[index : index + 1]
    steps = min(steps, images.shape[1] - 1 - start)
    states = model.infer(images, data.actions[index : index + 1])[0]  # (T, n, 4)
    recon = model.render(states[start : start + steps + 1])
    pred, _ = model.rollout(states[start][None], data.actions[index : index + 1, start + 1 : start + 1 + steps])
    rollout = model.render(np.concatenate([states[start][None], pred[0]]))
    real = images[0, start : start + steps + 1]
    frames = []
    for t, panels in enumerate(zip(real, recon, rollout)):
        big = [np.kron(p, np.ones((scale, scale, 1), np.uint8)) for p in panels]
        sep = np.full((big[0].shape[0], 3, 3), 255, np.uint8)
        row = np.concatenate([big[0], sep, big[1], sep, big[2]], axis=1)
        canvas = Image.new("RGB", (row.shape[1], row.shape[0] + 14), (255, 255, 255))
        canvas.paste(Image.fromarray(row), (0, 14))
        pen = ImageDraw.Draw(canvas)
        width = big[0].shape[1] + 3
        for k, text in enumerate(("real", "reconstructed", f"rollout +{t}")):
            pen.text((k * width + 2, 1), text, fill=(0, 0, 0))
        frames.append(np.asarray(canvas))
    write_gif(path, np.stack(frames), fps=5)
    return Path(path)


def train_pixel(data_dir: str | os.PathLike, out_dir: str | os.PathLike, cfg: PixelConfig | None = None,
                dynamics: TrainConfig | None = None, *, resume: bool = False, progress: bool = True, gifs: int = 2,
                log: Callable[[str], None] = print) -> dict[str, Any]:
    """Both stages on ``data_dir/{train,test}.npz`` into ``out_dir``; -> the dynamics' last test
    row plus ``perception`` (the image model's last evaluation row)."""
    cfg = cfg or PixelConfig()
    dynamics = dynamics or TrainConfig(epochs=10, steps_per_epoch=200)
    dynamics.validate()
    out, data = Path(out_dir), Path(data_dir)
    train, test = load_frames(data / "train.npz"), load_frames(data / "test.npz")
    if train.config != test.config:
        raise ValueError("train and test splits come from different env configs")
    test_states = load_eval_states(data / "test.npz")  # evaluation rows only
    _check_resumed_index(out, cfg, resume)
    encoder = train_perception(train, test, out / "perception", cfg, test_states=test_states, resume=resume,
                               threads=dynamics.threads, seed=dynamics.seed, device=dynamics.device, log=log)
    t0 = time.perf_counter()
    train_w, test_w = (inferred_windows(encoder, d, cfg.ball_contacts) for d in (train, test))
    log(f"inferred the states of {train.images.shape[0] + test.images.shape[0]} sequences "
        f"({time.perf_counter() - t0:.0f} s)")

    def stage(windows: Windows, dyn_dir: str, label: str, config: TrainConfig = dynamics) -> dict[str, Any]:
        # the index first: the model loads from the dynamics' checkpoints while it trains and after a stop
        write_json(out / "pixel.json", {"format": PIXEL_FORMAT, "format_version": PIXEL_VERSION,
                                        "perception": "perception/last.json", "dynamics": dyn_dir,
                                        "ball_colors": train.ball_colors, "ball_contacts": cfg.ball_contacts})
        return train_windows(windows, test_w, out / dyn_dir, config, data_label=f"{data} ({label})",
                             resume=resume, progress=progress, gifs=gifs, log=log)

    first = dynamics
    if cfg.joint_rounds and cfg.joint_first_epochs is not None:
        first = dataclasses.replace(dynamics, epochs=cfg.joint_first_epochs)
    result, dyn_dir, joint = stage(train_w, "dynamics", "inferred states", first), "dynamics", []
    for k in range(1, cfg.joint_rounds + 1):
        if result["interrupted"]:
            break
        # every round weighs the image model's own estimates (train_w), under the last round's GNN
        try:
            smoothed, info = _joint_states(out / f"joint-{k}", out / dyn_dir, train_w, cfg, resume, log)
        except KeyboardInterrupt:
            log(f"interrupted while smoothing the states of joint round {k}; continue with --resume")
            result = {**result, "interrupted": True}
            break
        dyn_dir = f"joint-{k}/dynamics"
        result = stage(smoothed, dyn_dir, f"states of joint round {k}")
        joint.append(info)
    if gifs and not result["interrupted"]:
        from ..models.pixel import load_pixel_model

        model = load_pixel_model(out)
        for i in range(min(gifs, test.images.shape[0])):
            write_pixel_gif(model, test, i, out / f"frames_{i}.gif")
    metrics = out / "perception" / "metrics.csv"  # absent where perception/ is an exported image model
    rows = list(csv.DictReader(metrics.read_text().splitlines())) if metrics.is_file() else []
    return {**result, "perception": rows[-1] if rows else {}, **({"joint": joint} if joint else {})}


def _check_resumed_index(out: Path, cfg: PixelConfig, resume: bool) -> None:
    """Refuse to resume GNN stages that were trained on states estimated otherwise than ``cfg`` asks."""
    index = out / "pixel.json"
    if not (resume and index.is_file() and (out / "dynamics").is_dir()):
        return
    was = index_ball_contacts(json.loads(index.read_text()))
    if was != cfg.ball_contacts:
        hint = "pass --ball-contacts" if was else "leave out --ball-contacts"
        raise ValueError(f"{out}: its GNN stages were trained on velocities estimated with ball_contacts={was}, this "
                         f"run asks for {cfg.ball_contacts}: {hint} to go on, or remove the run's dynamics/ (and "
                         "joint-*/) to train the GNN again on the image model kept")


def _joint_states(directory: Path, dyn_dir: Path, windows: Windows, cfg: PixelConfig, resume: bool,
                  log: Callable[[str], None]) -> tuple[Windows, dict[str, Any]]:
    """One round's training states: :func:`smooth_states` under the previous GNN (its best
    checkpoint, else its last), kept in ``directory/states.npz``; a resumed run reuses them, and
    refuses them if they were smoothed with other gains or under another checkpoint or step."""
    net, meta, used = load_run(dyn_dir)
    path = directory / "states.npz"
    source = {"gains": [cfg.joint_position_gain, cfg.joint_velocity_gain],
              "dynamics": used.relative_to(directory.parent).as_posix(),
              "dynamics_step": meta["state"].get("global_step")}
    if resume and path.is_file() and (directory / "states.json").is_file():
        info = json.loads((directory / "states.json").read_text())
        changed = {k: (info.get(k), v) for k, v in source.items() if info.get(k) != v}
        if changed:  # its GNN was trained on those states: both would have to be redone
            raise ValueError(f"{directory}: its states were smoothed with other settings ("
                             + ", ".join(f"{k} {a} against {b} now" for k, (a, b) in changed.items())
                             + "); remove the directory to redo the round")
        with np.load(path) as f:
            seq = f["seq"]
        log(f"joint round states from {path}")
        return Windows.from_arrays(seq, windows.actions, windows.contacts, windows.config), info
    t0 = time.perf_counter()
    smoothed, info = smooth_states(net, windows, *source["gains"])
    info = {**info, **source, "seconds": round(time.perf_counter() - t0, 1)}
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: np.savez(p, seq=smoothed.seq.numpy()))
    write_json(directory / "states.json", info)  # after the states: its presence says they are complete
    log("joint round: objective per sequence {b:.1f} -> {a:.1f} ({s:.0f} s)".format(
        b=info["objective_before"], a=info["objective_after"], s=info["seconds"]))
    return smoothed, info
